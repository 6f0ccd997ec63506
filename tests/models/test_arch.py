"""The YOLOv5 architecture: shapes equal upstream's, strict round trips, decode, fuse, activations, config, info."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest
import torch
from torch import nn

import models
from earlap.errors import UserError
from models import common
from models import config as cfgmod
from models.payload import read_payload
from models.info import count_macs, format_info, model_info

FIX = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "upstream"
NAMES = ["yolov5n", "yolov5s", "yolov5m", "yolov5l", "yolov5x", "yolov5n6", "yolov5s6", "yolov5m6", "yolov5l6", "yolov5x6"]


@pytest.fixture(scope="module")
def upstream_shapes():
    return json.loads((FIX / "shapes.json").read_text())["models"]


def test_known_names():
    assert models.known_names() == NAMES


# ------------------------------------------------------------------- upstream shapes, round trips

@pytest.mark.parametrize("name", NAMES)
def test_state_dict_matches_upstream_and_round_trips_strictly(name, upstream_shapes, monkeypatch):
    torch.manual_seed(0)
    src = models.build_model(name, nc=7)  # real initialization: the tensors to round-trip
    # The other two instances only need shapes (and receive src's tensors): skip the costly conv init.
    monkeypatch.setattr(nn.Conv2d, "reset_parameters", lambda self: None)
    for nc, m in ((7, src), (80, models.build_model(name, nc=80))):
        ref = upstream_shapes[f"{name}/nc{nc}"]
        sd = m.state_dict()
        assert list(sd) == list(ref["keys"]) or sorted(sd) == sorted(ref["keys"])
        assert {k: list(v.shape) for k, v in sd.items()} == ref["keys"]
        assert sum(p.numel() for p in m.parameters()) == ref["params"]
        assert m.stride.tolist() == ref["stride"]
    # strict round trip into a fresh instance: every tensor comes back
    dst = models.build_model(name, nc=7)
    dst.load_state_dict(src.state_dict(), strict=True)
    for (k1, v1), (k2, v2) in zip(src.state_dict().items(), dst.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2), k1


def test_state_dict_key_names_are_upstreams():
    sd = models.build_model("yolov5n", nc=7).state_dict()
    for key in ("model.0.conv.weight", "model.0.bn.running_mean", "model.0.bn.num_batches_tracked",
                "model.2.m.0.cv1.conv.weight", "model.2.cv3.bn.bias", "model.9.cv2.conv.weight",
                "model.24.m.0.weight", "model.24.m.2.bias", "model.24.anchors"):
        assert key in sd, key
    assert not any("stride" in k for k in sd)  # stride is not in upstream's state_dict either


# ------------------------------------------------------------------------------- strides, anchors

def test_strides_and_anchors_in_stride_units():
    m = models.build_model("yolov5s6", nc=7)
    assert m.stride.tolist() == [8.0, 16.0, 32.0, 64.0]
    px = np.array([[19, 27, 44, 40, 38, 94], [96, 68, 86, 152, 180, 137], [140, 301, 303, 264, 238, 542],
                   [436, 615, 739, 380, 925, 792]], dtype=np.float64).reshape(4, 3, 2)
    np.testing.assert_array_equal(m.detect.anchors.numpy(), (px / np.array([8, 16, 32, 64])[:, None, None]).astype(np.float32))
    p5 = models.build_model("yolov5n", nc=7)
    np.testing.assert_array_equal(p5.detect.anchors[2].numpy() * 32, [[116, 90], [156, 198], [373, 326]])


def test_anchor_order_is_flipped_to_follow_strides():
    big_first = [[[116, 90], [156, 198], [373, 326]], [[30, 61], [62, 45], [59, 119]], [[10, 13], [16, 30], [33, 23]]]
    m = models.build_model("yolov5n", nc=2, anchors=big_first)
    got_px = (m.detect.anchors * m.stride.view(-1, 1, 1)).numpy()
    np.testing.assert_allclose(got_px, np.array(big_first[::-1], dtype=np.float32))
    assert m.cfg["anchors"] == [[[float(v) for v in a] for a in lvl] for lvl in big_first[::-1]]


def test_custom_anchors_any_na_and_nc():
    anchors = [[4, 5, 8, 10], [16, 20, 30, 32], [60, 50, 100, 120]]  # flat rows, 2 anchors per level
    m = models.build_model("yolov5n", nc=1, anchors=anchors).eval()
    assert (m.detect.na, m.detect.no, m.nc) == (2, 6, 1)
    assert m.detect.m[0].out_channels == 2 * 6
    y, raw = m(torch.rand(1, 3, 64, 96))
    assert y.shape == (1, 2 * (8 * 12 + 4 * 6 + 2 * 3), 6)
    assert [tuple(r.shape) for r in raw] == [(1, 2, 8, 12, 6), (1, 2, 4, 6, 6), (1, 2, 2, 3, 6)]
    assert m.cfg["anchors"] == [[[4.0, 5.0], [8.0, 10.0]], [[16.0, 20.0], [30.0, 32.0]], [[60.0, 50.0], [100.0, 120.0]]]


def test_detect_bias_init_like_upstream():
    nc = 7
    m = models.build_model("yolov5s", nc=nc)
    det = m.detect
    for conv, s in zip(det.m, (8, 16, 32)):
        b = conv.bias.detach().view(det.na, -1).double()
        bound = 1 / math.sqrt(conv.in_channels)  # PyTorch's default bias init is U(-bound, bound)
        assert torch.all((b[:, 4] - math.log(8 / (640 / s) ** 2)).abs() <= bound + 1e-6)
        assert torch.all((b[:, 5:] - math.log(0.6 / (nc - 0.99))).abs() <= bound + 1e-6)
        assert torch.all(b[:, :4].abs() <= bound + 1e-6)


def test_batchnorm_settings_like_upstream_training():
    bns = [m for m in models.build_model("yolov5n", nc=7).modules() if isinstance(m, nn.BatchNorm2d)]
    assert bns and all(b.eps == 1e-3 and b.momentum == 0.03 for b in bns)


def test_build_leaves_batchnorm_statistics_untouched():
    m = models.build_model("yolov5n", nc=7)
    for b in (x for x in m.modules() if isinstance(x, nn.BatchNorm2d)):
        assert torch.equal(b.running_mean, torch.zeros_like(b.running_mean))
        assert torch.equal(b.running_var, torch.ones_like(b.running_var))
        assert int(b.num_batches_tracked) == 0


# ------------------------------------------------------------------------------------- decode

def _randomize_bn(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for b in model.modules():
            if isinstance(b, nn.BatchNorm2d):
                n = b.num_features
                b.weight.copy_(torch.rand(n, generator=g) + 0.5)
                b.bias.copy_(torch.randn(n, generator=g) * 0.2)
                b.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
                b.running_var.copy_(torch.rand(n, generator=g) + 0.3)


def _numpy_decode(raw: list[np.ndarray], anchors_px: np.ndarray, strides) -> np.ndarray:
    """The v6+ decode written independently, in float64, loop by loop."""
    out = []
    for r, anc, s in zip(raw, anchors_px, strides):
        bs, na, ny, nx, no = r.shape
        sig = 1.0 / (1.0 + np.exp(-r.astype(np.float64)))
        dec = np.empty_like(sig)
        for a in range(na):
            for iy in range(ny):
                for ix in range(nx):
                    p = sig[:, a, iy, ix]
                    dec[:, a, iy, ix, 0] = (2 * p[:, 0] - 0.5 + ix) * s
                    dec[:, a, iy, ix, 1] = (2 * p[:, 1] - 0.5 + iy) * s
                    dec[:, a, iy, ix, 2] = (2 * p[:, 2]) ** 2 * anc[a, 0]
                    dec[:, a, iy, ix, 3] = (2 * p[:, 3]) ** 2 * anc[a, 1]
                    dec[:, a, iy, ix, 4:] = p[:, 4:]
        out.append(dec.reshape(bs, na * ny * nx, no))
    return np.concatenate(out, 1)


@pytest.mark.parametrize("name,imgsz", [("yolov5n", (96, 64)), ("yolov5n6", (128, 64))])
def test_decode_matches_independent_float64(name, imgsz):
    torch.manual_seed(1)
    m = models.build_model(name, nc=3)
    _randomize_bn(m)
    m.eval()
    x = torch.rand(2, 3, imgsz[1], imgsz[0])
    with torch.no_grad():
        y, raw = m(x)
    anchors_px = np.array(m.cfg["anchors"], dtype=np.float64)
    strides = [8, 16, 32, 64][: len(raw)]
    ref = _numpy_decode([r.numpy() for r in raw], anchors_px, strides)
    assert y.shape == ref.shape
    np.testing.assert_allclose(y.numpy(), ref, rtol=2e-6, atol=2e-5)


def test_train_eval_export_outputs_agree():
    torch.manual_seed(2)
    m = models.build_model("yolov5n", nc=7)
    _randomize_bn(m)
    x = torch.rand(1, 3, 64, 64)
    m.eval()
    with torch.no_grad():
        y, raw = m(x)
        m.export = True
        y_exp = m(x)
        m.export = False
    assert isinstance(y_exp, torch.Tensor) and torch.equal(y_exp, y)
    m.train()
    for mod in m.modules():  # keep BN in eval so train-mode raw equals eval-mode raw
        if isinstance(mod, nn.BatchNorm2d):
            mod.eval()
    with torch.no_grad():
        raw_train = m(x)
    assert isinstance(raw_train, list) and len(raw_train) == 3
    for a, b in zip(raw_train, raw):
        assert torch.equal(a, b)


# ----------------------------------------------------------------------------------------- fuse

@pytest.mark.parametrize("name", ["yolov5n", "yolov5n6"])
def test_fuse_keeps_outputs(name):
    torch.manual_seed(3)
    m = models.build_model(name, nc=5)
    _randomize_bn(m, seed=4)
    m.double().eval()
    x = torch.rand(1, 3, 64, 64, dtype=torch.float64)
    with torch.no_grad():
        before, raw_before = m(x)
        m.fuse()
        after, raw_after = m(x)
    assert not any(isinstance(b, nn.BatchNorm2d) for b in m.modules())
    assert all(c.conv.bias is not None for c in m.modules() if isinstance(c, common.Conv))
    assert float((after - before).abs().max()) < 1e-5
    for a, b in zip(raw_after, raw_before):
        assert float((a - b).abs().max()) < 1e-9


def test_fuse_float32_close():
    torch.manual_seed(5)
    m = models.build_model("yolov5n", nc=5)
    _randomize_bn(m, seed=6)
    m.eval()
    x = torch.rand(1, 3, 96, 96)
    with torch.no_grad():
        before = m(x)[0]
        after = m.fuse()(x)[0]
    np.testing.assert_allclose(after.numpy(), before.numpy(), rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------------- activations

def test_act_relu_leaves_no_silu_and_is_per_instance():
    relu = models.build_model("yolov5n", nc=7, act="relu")
    silu = models.build_model("yolov5n", nc=7)  # built after: nothing leaked from the first
    convs = [c for c in relu.modules() if isinstance(c, common.Conv)]
    assert not any(isinstance(x, nn.SiLU) for x in relu.modules())
    assert all(isinstance(c.act, nn.ReLU) for c in convs)
    assert all(isinstance(c.act, nn.SiLU) for c in silu.modules() if isinstance(c, common.Conv))
    assert relu.act == "relu" and relu.cfg["act"] == "relu" and silu.act == "silu"
    assert len({id(c.act) for c in convs}) == len(convs)  # one module per conv, never a shared global
    assert not hasattr(common.Conv, "default_act")


def test_unknown_activation_is_refused():
    with pytest.raises(UserError, match="act"):
        models.build_model("yolov5n", nc=7, act="gelu")


# ---------------------------------------------------------------------------------------- config

def test_scaling_rules_hand_computed():
    assert [cfgmod.scale_repeats(n, 0.33) for n in (1, 3, 6, 9)] == [1, 1, 2, 3]
    assert [cfgmod.scale_repeats(n, 0.67) for n in (3, 6, 9)] == [2, 4, 6]
    assert [cfgmod.scale_repeats(n, 1.33) for n in (3, 6, 9)] == [4, 8, 12]
    assert [cfgmod.make_divisible(c * 0.25, 8) for c in (64, 128, 1024)] == [16, 32, 256]
    assert cfgmod.make_divisible(64 * 0.0625, 8) == 8 and cfgmod.make_divisible(768 * 0.75, 8) == 576


def test_upstream_yaml_dict_converts_to_our_table():
    payload = read_payload(FIX / "p5_train.pt")
    up_yaml = payload["ema"].get("yaml")
    ours = cfgmod.from_upstream_yaml(up_yaml)
    builtin = cfgmod.resolve("yolov5s")
    assert ours["layers"] == builtin["layers"] and ours["anchors"] == builtin["anchors"]
    assert (ours["depth"], ours["width"], ours["nc"], ours["name"]) == (0.33, 0.0625, 7, "custom")
    p6 = read_payload(FIX / "p6_stripped.pt")["model"].get("yaml")
    conv = cfgmod.from_upstream_yaml(p6)
    assert conv["layers"] == cfgmod.resolve("yolov5s6")["layers"] and conv["act"] == "relu"
    # the multiples of a built-in config give its name back
    up_yaml = dict(up_yaml, width_multiple=0.5)
    assert cfgmod.from_upstream_yaml(up_yaml)["name"] == "yolov5s"


def test_upstream_yaml_with_unsupported_module_is_refused():
    d = {"nc": 80, "depth_multiple": 0.33, "width_multiple": 0.5, "anchors": [[10, 13, 16, 30, 33, 23]],
         "backbone": [[-1, 1, "Focus", [64, 3]]], "head": [[[0], 1, "Detect", ["nc", "anchors"]]]}
    with pytest.raises(UserError, match="layer 0.*Focus"):
        cfgmod.from_upstream_yaml(d)


def test_user_yaml_file_in_resolved_form(tmp_path):
    f = tmp_path / "tiny.yaml"
    f.write_text(
        "name: tiny\ndepth: 1.0\nwidth: 1.0\nnc: 2\n"
        "anchors: [[[8, 8], [16, 16]], [[32, 32], [64, 64]]]\n"
        "layers:\n"
        "  - [-1, 1, Conv, {out: 8, k: 3, s: 2}]\n"
        "  - [-1, 1, Conv, {out: 16, k: 3, s: 2}]\n"
        "  - [-1, 1, Conv, {out: 16, k: 3, s: 2}]\n"
        "  - [[1, 2], 1, Detect, {}]\n")
    m = models.build_model(str(f)).eval()
    assert m.stride.tolist() == [4.0, 8.0] and m.nc == 2 and m.cfg["name"] == "tiny"
    y, raw = m(torch.rand(1, 3, 32, 32))
    assert y.shape == (1, 2 * 64 + 2 * 16, 7)
    fam = models.build_model(f"{cfgmod.CFG_DIR / 'yolov5-p5.yaml'}:yolov5n", nc=3)
    assert fam.cfg["layers"] == cfgmod.resolve("yolov5n")["layers"]


@pytest.mark.parametrize("body,match", [
    ("layers: [[-1, 1, Conv, {out: 8}]]", "depth: missing"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]]]\nlayers: [[-1, 1, Conv, {out: 8}], [[0], 1, Detect, {}]]\nnc: 0", "nc"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]]]\nlayers: [[-1, 1, Foo, {}], [[0], 1, Detect, {}]]", r"layers\[0\]: unknown module 'Foo'"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]]]\nlayers: [[3, 1, Conv, {out: 8}], [[0], 1, Detect, {}]]", r"layers\[0\] from"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]]]\nlayers: [[-1, 1, Conv, {k: 3}], [[0], 1, Detect, {}]]", "needs 'out'"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]]]\nlayers: [[-1, 1, Conv, {out: 8, q: 1}], [[0], 1, Detect, {}]]", "unknown argument"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]], [[9, 9]]]\nlayers: [[-1, 1, Conv, {out: 8}], [[0], 1, Detect, {}]]", "levels"),
    ("depth: 1\nwidth: 1\nanchors: [[8, 8, 9]]\nlayers: [[-1, 1, Conv, {out: 8}], [[0], 1, Detect, {}]]", "even"),
    ("depth: 1\nwidth: 1\nanchors: [[[8, 8]]]\nlayers: [[-1, 1, Conv, {out: 8}]]", "last layer must be Detect"),
    ("depth: 1\nwidth: [1\n", "line"),
])
def test_bad_config_files_name_file_and_key(tmp_path, body, match):
    f = tmp_path / "bad.yaml"
    f.write_text(body + "\n")
    with pytest.raises(UserError, match=match) as exc:
        models.build_model(str(f))
    msg = str(exc.value)
    assert str(f) in msg and "\n" not in msg


def test_unknown_config_name_lists_known():
    with pytest.raises(UserError) as exc:
        models.build_model("yolov5q", nc=7)
    msg = str(exc.value)
    assert "yolov5q" in msg and all(n in msg for n in NAMES) and "\n" not in msg


@pytest.mark.parametrize("nc", [0, -3, "7", 2.5, True])
def test_bad_nc(nc):
    with pytest.raises(UserError, match="nc"):
        models.build_model("yolov5n", nc=nc)


def test_bad_names_and_anchors():
    with pytest.raises(UserError, match="class names"):
        models.build_model("yolov5n", nc=2, names=["a"])
    with pytest.raises(UserError, match="anchors"):
        models.build_model("yolov5n", nc=2, anchors=[[10, 13, 16, 30, 33, 23]])  # 1 level for 3 outputs
    with pytest.raises(UserError, match="anchors"):
        models.build_model("yolov5n", nc=2, anchors=[[10, -13], [1, 2], [3, 4]])


def test_names_default_and_given():
    assert models.build_model("yolov5n", nc=2).names == ["class0", "class1"]
    assert models.build_model("yolov5n", nc=2, names={0: "drill", 1: "rope"}).names == ["drill", "rope"]


# ------------------------------------------------------------------------------------------ info

def _tiny(tmp_path, k=3, s=2):
    f = tmp_path / "tiny.yaml"
    f.write_text(
        "depth: 1.0\nwidth: 1.0\nnc: 1\nanchors: [[[8, 8]]]\n"
        f"layers:\n  - [-1, 1, Conv, {{out: 8, k: {k}, s: {s}}}]\n  - [-1, 1, Conv, {{out: 16, k: 1, s: 2}}]\n"
        "  - [[1], 1, Detect, {}]\n")
    return models.build_model(str(f))


def test_macs_hand_computed(tmp_path):
    m = _tiny(tmp_path)
    # 64x64 input: conv0 3->8 k3 s2 -> 32x32; conv1 8->16 k1 s2 -> 16x16; detect 16->1*(5+1) k1 at 16x16
    expected = 32 * 32 * 8 * 3 * 9 + 16 * 16 * 16 * 8 + 16 * 16 * 6 * 16
    total, _ = count_macs(m, torch.zeros(1, 3, 64, 64))
    assert total == expected
    info = model_info(m, (64, 64))
    assert info.macs == expected
    assert [r.macs for r in info.rows] == [32 * 32 * 8 * 27, 16 * 16 * 16 * 8, 16 * 16 * 6 * 16]
    assert [r.params for r in info.rows] == [8 * 27 + 16, 16 * 8 + 32, 16 * 6 + 6]
    assert info.params == sum(p.numel() for p in m.parameters())
    assert [r.out_shape for r in info.rows] == [(8, 32, 32), (16, 16, 16), (256, 6)]


def test_info_on_yolov5s_is_upstreams_order_of_magnitude():
    m = models.build_model("yolov5s", nc=80)
    info = model_info(m, (320, 320))
    assert info.params == 7235389
    # conv MACs scale with the input area; upstream prints 16.5 GFLOPs (~ 2 x MACs) for yolov5s at 640
    assert 8.0e9 < 4 * info.macs < 8.4e9
    assert info.outputs == (6300, 85)
    text = format_info(info)
    assert "GMACs" in text and "SPPF" in text and "6300x85" in text
    assert m.training  # left as it was


def test_info_command(tmp_path, capsys):
    from models import cli

    out = tmp_path / "info.json"
    rc = cli.main(["info", "--cfg", "yolov5n", "--nc", "7", "--imgsz", "320", "256", "--act", "relu", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "yolov5n: nc=7, act=relu, input 320x256" in text and "C3" in text
    data = json.loads(out.read_text())
    assert data["params"] == sum(p.numel() for p in models.build_model("yolov5n", nc=7).parameters())
    assert len(data["rows"]) == 25
    rc = cli.main(["info", "--weights", str(FIX / "p6_stripped.pt"), "--imgsz", "128", "64"])
    assert rc == 0 and "act=relu" in capsys.readouterr().out


@pytest.mark.parametrize("argv,match", [
    (["info", "--cfg", "yolov5n", "--imgsz", "300", "256"], "multiples of 32"),
    (["info", "--cfg", "yolov5n6", "--imgsz", "352", "256"], "multiples of 64"),
    (["info", "--imgsz", "320", "256"], "--cfg"),
    (["info", "--cfg", "nope"], "unknown config name"),
    (["info", "--weights", "/nonexistent/x.pt"], "does not exist"),
])
def test_info_command_bad_input(argv, match, capsys):
    from models import cli

    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err and "Traceback" not in err
