"""daemon.yaml: validation, one-line errors with file/key/line, defaults, documentation coverage."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from earlap.errors import UserError
from edge.config import DaemonConfig, demo_config_path, example_config_path, load_config, parse_config, resolve_path
from edge.sources.synthetic import SyntheticConfig

ROOT = Path(__file__).resolve().parents[2]
MIN = """\
version: 1
rig: rig.yaml
bundle: bundles/demo
sources:
  - kind: synthetic
"""


def err(text: str) -> str:
    with pytest.raises(UserError) as e:
        parse_config(text, "d.yaml")
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


def test_minimal_config_has_the_documented_defaults():
    c = parse_config(MIN)
    assert c.mode == "strict" and c.rate.hz == 5.0 and c.rate.margin == 0.1 and c.rate.headroom == 0.06
    assert c.rate.tolerance_s == pytest.approx(0.02)  # 10 % of 200 ms
    assert c.rate.sched_period_s == pytest.approx(1 / 5.3)
    assert c.window.capacity == 8 and c.window.sharpness == "fast"
    assert c.detector.target == "cpu" and c.metrics.host == "127.0.0.1"
    assert c.transport.enabled is False and c.transport.endpoint == "tcp://127.0.0.1:5599"
    assert c.filters.reconciler.d_min_m == 0.5 and c.filters.comms.min_observations == 2
    s = c.sources[0]
    assert isinstance(s, SyntheticConfig) and s.camera_hz == 25.0 and s.key_every == 7 and s.route.duration_s == 60.0


def test_packaged_configs_are_valid():
    for p in (example_config_path(), demo_config_path()):
        c = load_config(p)
        assert isinstance(c, DaemonConfig)
    demo = load_config(demo_config_path())
    assert demo.bundle == "pkg:edge/bundles/demo" and demo.sources[0].kind == "synthetic"
    assert resolve_path(demo.rig, Path("/nowhere")).is_file()  # pkg: resolves inside the installed package


def test_robot_id_goes_into_the_comms_filter():
    c = parse_config(MIN + "robot_id: husky_2\n")
    assert c.filters.comms.robot_id == "husky_2"
    assert "robot_id" in err(MIN + "robot_id: 'bad id!'\n")


@pytest.mark.parametrize(
    "text, key, line, words",
    [
        (MIN + "rate:\n  hz: 5\n  margn: 0.2\n", "rate.margn", 8, "unknown key"),
        (MIN + "rate:\n  hz: -1\n", "rate.hz", 7, "greater than 0"),
        (MIN + "mode: fast\n", "mode", 6, "strict"),
        (MIN.replace("rig: rig.yaml\n", ""), "rig", None, "required key is missing"),
        (MIN + "    key_every: zero\n", "sources[0].key_every", 6, "integer"),
        (MIN + "    faults: [{target: front, kind: stall, start_s: 5, end_s: 2}]\n", "sources[0].faults[0]", 6, "end_s"),
        (MIN + "    faults: [{target: front, kind: dropout}]\n", "sources[0].faults[0]", 6, "lidar"),
        (MIN + "thresholds: {helmet: 1.5}\n", "thresholds", 6, "[0, 1]"),
        (MIN + "filters:\n  reconciler:\n    d_mim_m: 1\n", "filters.reconciler.d_mim_m", 8, "unknown key"),
        (MIN + "filters:\n  color:\n    classes: {toaster: {hsv_ranges: [[[0,0,0],[1,1,1]]], beta: 2}}\n", "filters.color", 7, "toaster"),
        (MIN + "metrics: {port: 70000}\n", "metrics.port", 6, "65535"),
        (MIN + "transport: {enabled: true, window: 0}\n", "transport.window", 6, "greater than or equal to 1"),
    ],
)
def test_bad_values_are_one_line_with_key_and_line(text, key, line, words):
    msg = err(text)
    assert msg.startswith("d.yaml"), msg
    assert f"key {key}" in msg, msg
    if line is not None:
        assert msg.startswith(f"d.yaml:{line}:"), msg
    assert words in msg, msg


def test_unknown_source_kind():
    msg = err(MIN.replace("kind: synthetic", "kind: webcam"))
    assert "sources[0]" in msg and "webcam" in msg and "synthetic, opencv, folder or bag" in msg


def test_source_variants_validate_their_keys():
    ok = parse_config(MIN + "  - {kind: opencv, camera: front, uri: 0}\n  - {kind: folder, camera: rear_left, path: imgs}\n"
                      "  - {kind: bag, path: run.bag}\n")
    assert [s.kind for s in ok.sources] == ["synthetic", "opencv", "folder", "bag"]
    assert "sources[1].camera" in err(MIN + "  - {kind: opencv, uri: 0}\n")
    assert "sources[1].fps" in err(MIN + "  - {kind: opencv, camera: front, uri: 0, fps: 0}\n")
    assert "sources[1].stamp_from" in err(MIN + "  - {kind: folder, camera: front, path: x, stamp_from: exif}\n")
    assert "sources[1].speed" in err(MIN + "  - {kind: bag, path: x, speed: -1}\n")


def test_yaml_syntax_empty_and_wrong_shapes():
    msg = err("version: 1\nrate: {hz: 5\n")
    assert msg.startswith("d.yaml:") and "not valid YAML" in msg
    assert "empty" in err("")
    assert "mapping" in err("- a\n- b\n")
    assert "sources" in err(MIN.replace("sources:\n  - kind: synthetic\n", "sources: []\n"))


def test_load_config_file_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "d.yaml"
    p.write_text(MIN + "rate: {hz: 0}\n")
    with pytest.raises(UserError) as e:
        load_config(p)
    assert str(e.value).startswith(f"{p}:6: key rate.hz")


def test_resolve_path(tmp_path):
    assert resolve_path("a/b.yaml", tmp_path) == tmp_path / "a" / "b.yaml"
    assert resolve_path("/abs/x", tmp_path) == Path("/abs/x")
    assert resolve_path("~/x", tmp_path) == Path.home() / "x"
    assert resolve_path("pkg:calib/rigs/d455x5.yaml", tmp_path) == ROOT / "calib" / "rigs" / "d455x5.yaml"
    with pytest.raises(UserError, match="no installed package"):
        resolve_path("pkg:no_such_pkg_xyz/a", tmp_path)


def _keys(model: type[BaseModel], prefix="") -> set[str]:
    out = set()
    for name, f in model.model_fields.items():
        out.add(prefix + name)
        ann = f.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            out |= _keys(ann, prefix + name + ".")
    return out


def _yaml_keys(d, prefix="") -> set[str]:
    out = set()
    if isinstance(d, dict):
        for k, v in d.items():
            out.add(prefix + str(k))
            out |= _yaml_keys(v, prefix + str(k) + ".")
    return out


def test_the_example_documents_every_key():
    example = yaml.safe_load(example_config_path().read_text())
    have = _yaml_keys(example)
    want = {k for k in _keys(DaemonConfig) if not k.startswith("sources")}
    # per-class dictionaries are open maps (documented with an example), not fixed keys
    want = {k for k in want if not k.startswith("filters.color.classes.")}
    missing = sorted(want - have)
    assert not missing, f"daemon.example.yaml lacks {missing}"
    syn = _yaml_keys(example["sources"][0])
    missing = sorted(_keys(SyntheticConfig) - syn)
    assert not missing, f"the example's synthetic source lacks {missing}"
    # and the commented source kinds list their keys too
    text = example_config_path().read_text()
    from edge.sources.bag import BagConfig
    from edge.sources.folder import FolderConfig
    from edge.sources.opencv import OpenCVConfig

    for model in (OpenCVConfig, FolderConfig, BagConfig):
        for k in model.model_fields:
            assert f"#   {k}:" in text or f"# - {k}:" in text, (model.__name__, k)


def test_docs_describe_every_section():
    doc = (ROOT / "docs" / "daemon.md").read_text()
    for k in DaemonConfig.model_fields:
        assert f"`{k}`" in doc, k
