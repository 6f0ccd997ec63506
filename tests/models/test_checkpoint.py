"""Checkpoints: upstream .pt equality, the allowlist (payloads never run), project format, state_dicts, bad input."""

from __future__ import annotations

import copy
import io
import os
import pathlib
import pickle
import subprocess
import zipfile

import numpy as np
import pytest
import torch
from torch import nn

import models
from earlap.errors import UserError
from models import common
from models.checkpoint import CKPT_FORMAT
from models.payload import Inert, read_payload

FIX = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "upstream"
UPSTREAM = ["p5_train", "p6_stripped"]


def _one_line(exc_info) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg and msg
    return msg


# ----------------------------------------------------------------------------- upstream checkpoints

# What "equal to upstream's output" can mean across CPUs. The fixtures are upstream's float32 output
# on the machine that made them; another CPU's float32 kernels (AVX2 vs AVX-512, oneDNN vs native,
# block sizes, threads) round differently, so bits or a fixed 1e-4 px cannot be the bound (a
# Skylake-SP was 0.036 px off on values up to 2,500 px). The reference is instead our model run in
# float64 on the same weights (exact to ~1e-16 next to float32), and every float32 output, upstream's
# and ours, unfused and fused, must lie within float32 rounding of it, element by element:
#
# * the head's logits r carry a float32 error |dr| <= delta = 2**-14 * max|r| of their level (1024 u,
#   u = 2**-24: 10 of float32's 24 bits). Derivation: a conv output is a dot product of K <= 432
#   terms (9 x 48 here), rounded in some order; its error grows like sqrt(K) u of sum|w x| (the
#   probabilistic form of Higham's gamma_K bound), and the < 80 convolutions on a path add these
#   like a random walk: sqrt(80 * 432) u ~ 190 u, times a few for cancellation (sum|w x| > |r|).
#   Measured on this AVX2 Zen 2 with several kernels (oneDNN and native, 1 and 2 threads,
#   channels_last, BatchNorm fused): 13-36 u * max|r|, under 4 % of delta;
# * the decode is exact algebra on sigma(r): xy = (2 sigma - 0.5 + g) s, wh = 4 sigma^2 a, scores
#   sigma; a logit error reaches the output times its derivative, |dxy| <= 2 s sigma' delta,
#   |dwh| <= 8 a sigma sigma' delta, |dscore| <= sigma' delta, with sigma, sigma' at their largest
#   over [r - delta, r + delta];
# * the decode's own float32 operations (a sigmoid of a few ulp, squared for w, h): <= 16 u |y|;
#   and float32 may flush a result below its smallest normal, t = 2**-126, to zero (sigma of a
#   logit under -87, or the (2 sigma)^2 in wh before it is scaled by a): t, and a t for w, h.
#
# Most of these random-weight logits are in the hundreds, so most outputs are saturated (sigma' ~ 0)
# and are held to a few ulp: that is what makes small bugs visible. Checked by hand against this
# bound (largest error / bound over the elements, P5 and P6): one anchor 0.1 % off 1e3, 5 % off
# 5e4; an anchor's w and h swapped 3e5; Detect's x and y channels swapped 8e5; a stride 0.1 % off
# 1e3; BatchNorm eps 1e-5 for 1e-3 in the first layer 19 (P6) and 171 (P5); BGR input, a C3 missing
# a bottleneck, SiLU for ReLU or back: sigmoids flip, > 1e30. Legitimate float32 runs here
# (upstream's files, ours, fused, channels_last, without oneDNN): at most 0.22 of it.
U32 = 2.0 ** -24
TINY32 = 2.0 ** -126
LOGIT_BITS_LOST = 10


def _float64_reference(m, x):
    """Our model on the same weights in float64: the decoded rows (N, 5 + nc) and the raw logits per level."""
    m64 = copy.deepcopy(m).double()
    with torch.no_grad():
        dec, raw = m64(x.double())
    return dec[0].numpy(), [r[0].numpy() for r in raw]


def _float32_bound(m, raw64, y64):
    """Per-element bound on |float32 decoded - exact decoded| (the derivation above)."""
    det = m.model[-1]
    parts = []
    for i, r in enumerate(raw64):  # (na, ny, nx, 5 + nc)
        delta = 2.0 ** LOGIT_BITS_LOST * U32 * float(np.abs(r).max())
        e = np.exp(-np.maximum(np.abs(r) - delta, 0.0))
        dsig = e / (1 + e) ** 2  # largest sigma' over [r - delta, r + delta]
        with np.errstate(over="ignore"):
            sig = 1 / (1 + np.exp(-(r + delta)))  # largest sigma there
        s = float(det.stride[i])
        a = (det.anchors[i].double() * s).numpy().reshape(-1, 1, 1, 2)
        b = np.empty_like(r)
        b[..., :2] = 2 * s * dsig[..., :2] * delta
        b[..., 2:4] = 8 * a * sig[..., 2:4] * dsig[..., 2:4] * delta
        b[..., 4:] = dsig[..., 4:] * delta
        b[..., 2:4] += a * TINY32
        parts.append(b.reshape(-1, r.shape[-1]))
    return np.concatenate(parts) + 16 * U32 * np.abs(y64) + TINY32


def _assert_within_float32(y, y64, bound, what):
    y = np.asarray(y, np.float64).reshape(y64.shape)
    err = np.abs(y - y64)
    worst = np.unravel_index(int(np.argmax(err - bound)), err.shape)
    assert np.all(err <= bound), (f"{what}: row {worst[0]} column {worst[1]} is {float(y[worst])!r}, exact {float(y64[worst])!r}: "
                                  f"{err[worst]:.3g} off, float32 rounding allows {bound[worst]:.3g}")


@pytest.mark.parametrize("tag", UPSTREAM)
def test_upstream_checkpoint_equals_upstream_output(tag):
    m = models.load_model(FIX / f"{tag}.pt")
    assert not m.training
    assert all(p.dtype == torch.float32 for p in m.parameters())
    assert all(b.dtype == torch.float32 for k, b in m.state_dict().items() if b.is_floating_point())
    x = torch.from_numpy(np.load(FIX / f"{tag}_input.npy"))
    ref = np.load(FIX / f"{tag}_output.npy")
    with torch.no_grad():
        y = m(x)[0].numpy()
    assert y.shape == ref.shape
    y64, raw64 = _float64_reference(m, x)
    bound = _float32_bound(m, raw64, y64)
    _assert_within_float32(ref, y64, bound, f"upstream's float32 output ({tag}_output.npy)")
    _assert_within_float32(y, y64, bound, "our float32 output")
    # fuse() is an identity in exact arithmetic and one more rounding of each weight in float32:
    # upstream's fused output and ours (folded in float64) stay within the same bound
    ref_fused = np.load(FIX / f"{tag}_output_fused.npy")
    with torch.no_grad():
        yf = m.fuse()(x)[0].numpy()
    _assert_within_float32(ref_fused, y64, bound, f"upstream's fused output ({tag}_output_fused.npy)")
    _assert_within_float32(yf, y64, bound, "our fused output")


def test_upstream_metadata_names_act_and_ema_preference():
    ck = models.load_checkpoint(FIX / "p5_train.pt")
    m = ck.model
    assert ck.kind == "upstream" and ck.provenance["key"] == "ema" and ck.epoch == 2
    assert m.nc == 7 and m.act == "silu" and m.names == [f"artifact{i}" for i in range(7)]
    assert (m.cfg["depth"], m.cfg["width"]) == (0.33, 0.0625)
    # the file's 'model' differs from its 'ema', and what we loaded is the EMA
    payload = read_payload(FIX / "p5_train.pt")
    assert isinstance(payload["model"], Inert) and payload["model"].qualname == "models.yolo.DetectionModel"
    key = "model.0.conv.weight"
    ema_w = payload["ema"].get("_modules")["model"].get("_modules")["0"].get("_modules")["conv"].get("_parameters")["weight"]
    mod_w = payload["model"].get("_modules")["model"].get("_modules")["0"].get("_modules")["conv"].get("_parameters")["weight"]
    assert ema_w.dtype == torch.float16 and not torch.equal(ema_w, mod_w)
    assert torch.equal(m.state_dict()[key], ema_w.float())

    p6 = models.load_checkpoint(FIX / "p6_stripped.pt")
    assert p6.provenance["key"] == "model" and p6.epoch == -1  # strip_optimizer: ema None, model = EMA
    assert p6.model.act == "relu" and not any(isinstance(x, nn.SiLU) for x in p6.model.modules())
    assert p6.model.nc == 3 and p6.model.stride.tolist() == [8, 16, 32, 64]
    np.testing.assert_allclose(p6.model.cfg["anchors"][3], [[300, 400], [500, 260], [620, 540]])


def _rename_globals(src: pathlib.Path, dst: pathlib.Path, old: bytes, new: bytes) -> None:
    """Copy a torch zip checkpoint with module names in its pickle rewritten (GLOBAL 'module\\nname')."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename.endswith("data.pkl"):
                assert b"c" + old in data
                data = data.replace(b"c" + old, b"c" + new)
            zout.writestr(item, data)


def test_fcakyon_package_prefix(tmp_path):
    dst = tmp_path / "pip.pt"
    _rename_globals(FIX / "p5_train.pt", dst, b"models.", b"yolov5.models.")
    payload = read_payload(dst)
    assert payload["ema"].qualname == "yolov5.models.yolo.DetectionModel"
    m = models.load_model(dst)
    x = torch.from_numpy(np.load(FIX / "p5_train_input.npy"))
    with torch.no_grad():
        y = m(x)[0].numpy()
    y64, raw64 = _float64_reference(m, x)
    bound = _float32_bound(m, raw64, y64)  # see the derivation above test_upstream_checkpoint_equals_upstream_output
    _assert_within_float32(np.load(FIX / "p5_train_output.npy"), y64, bound, "upstream's float32 output")
    _assert_within_float32(y, y64, bound, "our float32 output")


def test_upstream_nc_mismatch_and_cfg_mismatch():
    with pytest.raises(UserError, match="nc=7") as exc:
        models.load_model(FIX / "p5_train.pt", nc=80)
    assert "p5_train.pt" in _one_line(exc)
    with pytest.raises(UserError, match="not yolov5n6") as exc:
        models.load_model(FIX / "p5_train.pt", cfg="yolov5n6")
    _one_line(exc)


def test_upstream_unsupported_layer_is_refused(tmp_path):
    dst = tmp_path / "focus.pt"
    _rename_globals(FIX / "p5_train.pt", dst, b"models.common\nConv\n", b"models.common\nFocus\n")
    with pytest.raises(UserError, match="Focus") as exc:
        models.load_model(dst)
    _one_line(exc)


# --------------------------------------------------------------------------------------- allowlist

class _SystemPayload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalPayload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({str(self.marker)!r}, 'w').close()",))


class _PopenPayload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (subprocess.Popen, (["touch", str(self.marker)],))


class _SneakyModule(nn.Module):
    """A module subclass that is not on the allowlist (its class would run code on unpickling)."""


@pytest.mark.parametrize("kind,name", [
    ("system", os.system.__module__ + ".system"),
    ("eval", "builtins.eval"),
    ("popen", "subprocess.Popen"),
    ("module", __name__ + "._SneakyModule"),
])
def test_allowlist_refuses_payloads_and_they_never_run(tmp_path, kind, name):
    marker = tmp_path / "ran"
    payload = {"system": _SystemPayload, "eval": _EvalPayload, "popen": _PopenPayload}.get(kind)
    obj = payload(marker) if payload else _SneakyModule()
    path = tmp_path / f"{kind}.pt"
    # hidden where upstream keeps its model, next to real tensors
    torch.save({"epoch": 1, "model": obj, "ema": None, "w": torch.ones(3)}, path)
    with pytest.raises(UserError) as exc:
        models.load_model(path)
    msg = _one_line(exc)
    assert f"'{name}'" in msg and str(path) in msg and "allowlist" in msg
    assert not marker.exists()


def test_the_payload_is_live_with_an_unrestricted_loader(tmp_path):
    """Guard for the test above: the same file does run its payload under plain pickle loading."""
    marker = tmp_path / "ran"
    path = tmp_path / "p.pt"
    torch.save({"model": _SystemPayload(marker)}, path)
    with pytest.raises(UserError):
        models.load_model(path)
    assert not marker.exists()
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_inert_standins_never_call_anything(tmp_path):
    """An allowlisted upstream class name given constructor args only records them."""
    marker = tmp_path / "ran"
    body = (b"\x80\x02cmodels.common\nConv\nq\x00X" + len(f"touch {marker}").to_bytes(4, "little")
            + f"touch {marker}".encode() + b"\x85R.")
    path = tmp_path / "inert.pt"
    buf = io.BytesIO()
    torch.save({"x": 1}, buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as zin, zipfile.ZipFile(path, "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, body if item.filename.endswith("data.pkl") else zin.read(item.filename))
    got = read_payload(path)
    assert isinstance(got, Inert) and got.args == (f"touch {marker}",)
    assert not marker.exists()
    with pytest.raises(UserError, match="Conv, not a YOLOv5 detection model"):
        models.load_model(path)


# ------------------------------------------------------------------------------ project checkpoints

def _random_bn(m, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for b in m.modules():
            if isinstance(b, nn.BatchNorm2d):
                b.running_mean.copy_(torch.randn(b.num_features, generator=g) * 0.3)
                b.running_var.copy_(torch.rand(b.num_features, generator=g) + 0.3)


def test_project_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    m = models.build_model("yolov5n", nc=3, act="relu", names=["drill", "rope", "helmet"],
                           anchors=[[5, 6, 9, 8, 12, 20], [20, 30, 40, 30, 35, 60], [70, 50, 90, 110, 200, 180]])
    _random_bn(m, 1)
    opt = torch.optim.SGD(m.parameters(), lr=1e-3, momentum=0.9)
    m.train()
    sum(r.mean() for r in m(torch.rand(1, 3, 64, 64))).backward()
    opt.step()
    state = {"optimizer": opt.state_dict(), "ema": {k: v.clone() for k, v in m.state_dict().items()},
             "rng": torch.get_rng_state(), "np_rng": np.random.default_rng(0).bit_generator.state, "lr": [0.01, 0.005]}
    path = tmp_path / "run" / "last.pt"
    path.parent.mkdir()
    models.save_checkpoint(m, path, provenance={"data": "synth/data.yaml", "command": "edge-models train ..."},
                           train_state=state, epoch=4)
    assert sorted(os.listdir(path.parent)) == ["last.pt"]  # no temp file left behind
    ck = models.load_checkpoint(path)
    got = ck.model
    assert ck.kind == "project" and ck.epoch == 4
    assert ck.provenance["data"] == "synth/data.yaml" and ck.provenance["source"] == "project"
    assert got.names == ["drill", "rope", "helmet"] and got.act == "relu" and got.cfg == m.cfg
    for (k1, v1), (k2, v2) in zip(m.state_dict().items(), got.state_dict().items()):
        assert k1 == k2 and torch.equal(v1.float() if v1.is_floating_point() else v1, v2), k1
    osd = ck.train_state["optimizer"]
    assert osd["param_groups"] == opt.state_dict()["param_groups"]
    for i, st in opt.state_dict()["state"].items():
        assert torch.equal(osd["state"][i]["momentum_buffer"], st["momentum_buffer"])
    assert torch.equal(ck.train_state["rng"], state["rng"]) and ck.train_state["lr"] == [0.01, 0.005]
    m.eval()
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        y = m(x)[0]
        assert torch.isfinite(y).all() and torch.equal(y, got(x)[0])
    # a project checkpoint knows its config: cfg/nc are checked, not needed
    with pytest.raises(UserError, match="nc=3"):
        models.load_model(path, nc=7)
    assert models.load_model(path, cfg="yolov5n", nc=3).nc == 3


def test_project_checkpoint_of_a_channel_pruned_model(tmp_path):
    torch.manual_seed(1)
    m = models.build_model("yolov5n", nc=2)
    # prune the hidden channels of one bottleneck (model.2.m.0: cv1 8 -> 5 outputs, cv2 inputs 8 -> 5)
    b = m.model[2].m[0]
    keep = torch.tensor([0, 2, 3, 5, 7])
    with torch.no_grad():
        conv1 = nn.Conv2d(b.cv1.conv.in_channels, 5, 1, bias=False)
        conv1.weight.copy_(b.cv1.conv.weight[keep])
        bn1 = nn.BatchNorm2d(5, eps=1e-3, momentum=0.03)
        conv2 = nn.Conv2d(5, b.cv2.conv.out_channels, 3, 1, 1, bias=False)
        conv2.weight.copy_(b.cv2.conv.weight[:, keep])
    b.cv1.conv, b.cv1.bn, b.cv2.conv = conv1, bn1, conv2
    path = tmp_path / "pruned.pt"
    models.save_checkpoint(m, path)
    got = models.load_model(path)
    assert got.state_dict()["model.2.m.0.cv1.conv.weight"].shape[0] == 5
    m.eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(m(x)[0], got(x)[0])


def test_save_records_the_activation_really_used(tmp_path):
    m = models.build_model("yolov5n", nc=2)  # SiLU ...
    for c in m.modules():
        if isinstance(c, common.Conv):
            c.act = nn.ReLU()  # ... swapped after build (what the export tool does)
    models.save_checkpoint(m, tmp_path / "relu.pt")
    got = models.load_model(tmp_path / "relu.pt")
    assert got.act == "relu" and not any(isinstance(x, nn.SiLU) for x in got.modules())
    m.model[0].act = nn.SiLU()
    with pytest.raises(UserError, match="all-SiLU or all-ReLU"):
        models.save_checkpoint(m, tmp_path / "mixed.pt")


def test_save_is_atomic_and_refuses_fused(tmp_path):
    m = models.build_model("yolov5n", nc=2)
    path = tmp_path / "a.pt"
    models.save_checkpoint(m, path, provenance={"v": 1})
    before = path.read_bytes()
    with pytest.raises(Exception):
        models.save_checkpoint(m, path, train_state={"bad": lambda: 0})  # cannot be pickled
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["a.pt"]
    with pytest.raises(UserError, match="fuse"):
        models.save_checkpoint(m.fuse(), tmp_path / "b.pt")
    with pytest.raises(UserError, match="does not exist"):
        models.save_checkpoint(models.build_model("yolov5n", nc=2), tmp_path / "nope" / "c.pt")
    assert sorted(os.listdir(tmp_path)) == ["a.pt"]


# ------------------------------------------------------------------------------------- state_dicts

def test_bare_state_dict(tmp_path):
    torch.manual_seed(2)
    m = models.build_model("yolov5s6", nc=4, width=0.0625)
    _random_bn(m, 3)
    path = tmp_path / "sd.pt"
    torch.save(m.half().state_dict(), path)
    cfg = dict(m.cfg)
    got = models.load_model(path, cfg=cfg, nc=4)
    assert all(p.dtype == torch.float32 for p in got.parameters())
    assert models.load_model(path, cfg=cfg).nc == 4  # nc inferred from the Detect convolutions
    m.float().eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(m(x)[0], got(x)[0])
    torch.save({"state_dict": m.state_dict()}, tmp_path / "wrapped.pt")
    assert models.load_model(tmp_path / "wrapped.pt", cfg=cfg).nc == 4


def test_bare_state_dict_errors(tmp_path):
    path = tmp_path / "sd.pt"
    torch.save(models.build_model("yolov5n", nc=7).state_dict(), path)
    with pytest.raises(UserError, match="config name") as exc:
        models.load_model(path)
    assert "yolov5n6" in _one_line(exc)
    with pytest.raises(UserError, match="unknown config name 'yolov5q'") as exc:
        models.load_model(path, cfg="yolov5q", nc=7)
    _one_line(exc)
    with pytest.raises(UserError, match="model.24.m.0.weight") as exc:
        models.load_model(path, cfg="yolov5n", nc=3)
    assert str(path) in _one_line(exc)
    with pytest.raises(UserError, match="another shape") as exc:
        models.load_model(path, cfg="yolov5s", nc=7)
    assert "model.0.conv.weight" in _one_line(exc)
    with pytest.raises(UserError, match="anchors|missing|unexpected") as exc:
        models.load_model(path, cfg="yolov5n6", nc=7)
    _one_line(exc)


# --------------------------------------------------------------------------------------- bad files

def test_bad_files(tmp_path):
    cases = {}
    cases["missing"] = (tmp_path / "missing.pt", "does not exist")
    (tmp_path / "dir.pt").mkdir()
    cases["dir"] = (tmp_path / "dir.pt", "is a directory")
    (tmp_path / "text.pt").write_text("hello, not a checkpoint\n")
    cases["text"] = (tmp_path / "text.pt", "not a zip archive")
    (tmp_path / "legacy.pt").write_bytes(pickle.dumps({"a": 1}, protocol=2))
    cases["legacy"] = (tmp_path / "legacy.pt", "legacy")
    data = (FIX / "p5_train.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    cases["truncated"] = (tmp_path / "truncated.pt", "corrupt|not a zip")
    with zipfile.ZipFile(tmp_path / "nopkl.pt", "w") as z:
        z.writestr("archive/other.txt", "x")
    cases["nopkl"] = (tmp_path / "nopkl.pt", "without data.pkl")
    broken = bytearray(data)
    pos = broken.find(b"data.pkl") + 200
    broken[pos:pos + 64] = b"\x00" * 64  # damage the pickle stream itself
    (tmp_path / "damaged.pt").write_bytes(bytes(broken))
    cases["damaged"] = (tmp_path / "damaged.pt", "corrupt")
    torch.save({"hello": "world", "n": 3}, tmp_path / "other.pt")
    cases["other"] = (tmp_path / "other.pt", "not a YOLOv5 checkpoint")
    for name, (path, match) in cases.items():
        with pytest.raises(UserError, match=match) as exc:
            models.load_model(path)
        msg = _one_line(exc)
        assert str(path) in msg, name


def test_project_checkpoint_with_wrong_format_fields(tmp_path):
    path = tmp_path / "x.pt"
    torch.save({"format": CKPT_FORMAT, "state_dict": {}}, path)
    with pytest.raises(UserError, match="lacks 'cfg'"):
        models.load_model(path)
    m = models.build_model("yolov5n", nc=2)
    cfg = dict(m.cfg, act="gelu")
    torch.save({"format": CKPT_FORMAT, "cfg": cfg, "state_dict": m.state_dict()}, path)
    with pytest.raises(UserError, match="act") as exc:
        models.load_model(path)
    assert str(path) in _one_line(exc)
