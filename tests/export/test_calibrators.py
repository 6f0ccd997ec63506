"""``--calibrate``: MinMax (the default, unchanged), Entropy, Percentile[:P] and Distribution ranges,
the INT8 graphs made from them, the TensorRT cache written from them, and the option's errors."""

from __future__ import annotations

import cv2
import numpy as np
import onnx
import pytest

from earlap.errors import OptionError
from export import pipeline
from export import quantize as qz
from export import tensorrt as trt
from export.calibration import CalibrationReader
from export.onnx_export import export_core, ort_session, prepare_for_export, save_onnx, to_graph_input

IMGSZ = (96, 64)
METHODS = ("minmax", "entropy", "percentile:99.999", "percentile:99", "distribution")


@pytest.fixture(scope="module")
def calibrated(make_tiny_model, tmp_path_factory):
    """The tiny ReLU core and its ranges by every method over the same 4 frames."""
    from export.activation import swap_to_relu

    d = tmp_path_factory.mktemp("calibrators")
    model, _ = swap_to_relu(make_tiny_model())
    core = d / "core.onnx"
    save_onnx(export_core(prepare_for_export(model.eval()), IMGSZ), core)
    rng = np.random.default_rng(0)
    frames = np.stack([cv2.GaussianBlur(rng.integers(0, 256, (IMGSZ[1], IMGSZ[0], 3), dtype=np.uint8), (0, 0), 2)
                       for _ in range(4)])
    bins, qz.ENTROPY_BINS = qz.ENTROPY_BINS, 256  # onnxruntime's threshold search is slow; 256 bins: ~25 s here
    try:
        caches = {m: pipeline.calibrate(core, frames, d / f"ranges-{m.replace(':', '-')}.json", method=m) for m in METHODS}
    finally:
        qz.ENTROPY_BINS = bins
    return core, frames, caches, d


def test_parse_calibrator():
    assert qz.parse_calibrator("MinMax") == "minmax"
    assert qz.parse_calibrator("percentile") == f"percentile:{qz.DEFAULT_PERCENTILE:g}" == "percentile:99.999"
    assert qz.parse_calibrator("percentile:99.9") == "percentile:99.9"
    assert qz.parse_calibrator("percentile:100") == "percentile:100"
    assert [qz.calibrator_label(m) for m in METHODS] == ["MinMax", "Entropy", "Percentile 99.999", "Percentile 99",
                                                         "Distribution"]
    for bad in ("kl", "percentile:0", "percentile:100.5", "percentile:-1", "percentile:x", "entropy:2", ""):
        with pytest.raises(ValueError):
            qz.parse_calibrator(bad)


def test_cache_records_the_method(calibrated):
    _, _, caches, _ = calibrated
    want = {"minmax": "MinMax", "entropy": "Entropy", "percentile:99.999": "Percentile", "percentile:99": "Percentile",
            "distribution": "Distribution"}
    for m, path in caches.items():
        assert qz.cache_method(path).name == want[m]


@pytest.mark.parametrize("method", METHODS)
def test_every_method_makes_ranges_and_valid_int8_graphs(calibrated, method):
    core, frames, caches, _ = calibrated
    ranges = qz.load_ranges(caches[method])
    mm = qz.load_ranges(caches["minmax"])
    assert set(ranges) == set(mm) and "images" in ranges
    assert all(np.isfinite(lo) and np.isfinite(hi) and lo <= hi for lo, hi in ranges.values())
    x = to_graph_input(frames[:1], "float32_nchw", "rgb")
    ref = ort_session(core).run(None, {"images": x})[0]
    for target in qz.TARGETS:
        q = qz.quantize_core(core, None, target, caches[method])
        onnx.checker.check_model(q, full_check=True)
        assert sum(n.op_type == "QuantizeLinear" for n in q.graph.node) > 10
        y = ort_session(q.SerializeToString()).run(None, {"images": x})[0]
        assert y.shape == ref.shape and np.isfinite(y).all()


@pytest.mark.parametrize("method", ["entropy", "percentile:99.999", "percentile:99"])
def test_histogram_ranges_lie_within_minmax_and_differ(calibrated, method):
    """Entropy and percentile clip: every range inside MinMax's (histogram bin edges are float32,
    hence the one-ulp-scale tolerance), and some strictly inside; 99.999 % of the few thousand values
    of a tensor here is all of them, so that one only has to stay inside."""
    _, _, caches, _ = calibrated
    mm = qz.load_ranges(caches["minmax"])
    r = qz.load_ranges(caches[method])
    for k, (lo, hi) in r.items():
        tol = 1e-6 * max(1.0, abs(mm[k][0]), abs(mm[k][1]))
        assert mm[k][0] - tol <= lo and hi <= mm[k][1] + tol, (k, (lo, hi), mm[k])
    narrower = [k for k in r if r[k][1] - r[k][0] < 0.99 * (mm[k][1] - mm[k][0])]
    need = {"entropy": 1, "percentile:99.999": 0, "percentile:99": len(r) // 4}[method]
    assert len(narrower) >= need, f"{method}: only {len(narrower)} of {len(r)} ranges narrower than MinMax"


def test_lower_percentile_clips_more(calibrated):
    _, _, caches, _ = calibrated
    r999, r99 = qz.load_ranges(caches["percentile:99.999"]), qz.load_ranges(caches["percentile:99"])
    assert all(r99[k][1] <= r999[k][1] + 1e-6 * max(1.0, abs(r999[k][1])) for k in r99)
    assert sum(r99[k][1] < r999[k][1] for k in r99) >= len(r99) // 2


def test_distribution_is_minmax_for_int8(calibrated):
    """onnxruntime's Distribution calibrator gives an INT8 range only through its histogram's span,
    clipped to the values seen: MinMax's range."""
    _, _, caches, _ = calibrated
    mm, dist = qz.load_ranges(caches["minmax"]), qz.load_ranges(caches["distribution"])
    for k in mm:
        assert dist[k] == pytest.approx(mm[k], rel=1e-5, abs=1e-6)


def test_default_is_minmax_byte_identical(calibrated, tmp_path):
    """Not passing the method and passing minmax make the same cache and the same graphs, bit for bit."""
    from export.options import BuildOptions

    core, frames, caches, _ = calibrated
    plain = tmp_path / "plain.json"
    qz.calibration_cache(core, CalibrationReader(frames), plain, qz.OP_TYPES)
    assert plain.read_bytes() == caches["minmax"].read_bytes()
    assert qz.cache_method(plain).name == "MinMax"
    for target in qz.TARGETS:
        a = pipeline.make_graph(pipeline.GraphSpec("m", target=target), core, plain)
        b = pipeline.make_graph(pipeline.GraphSpec("m", target=target), core, caches["minmax"])
        assert a.SerializeToString() == b.SerializeToString()
    assert BuildOptions().calibrate == "minmax"
    assert qz.describe("cpu", qz.Precision(), 4)["calibration"] == "MinMax"
    assert qz.describe("tensorrt", qz.Precision(), 4, calibrator="percentile:99.9")["calibration"] == "Percentile 99.9"


def test_trt_cache_is_written_from_the_chosen_ranges(calibrated, tmp_path):
    core, _, caches, _ = calibrated
    proto = onnx.load(str(core))
    scales = {}
    for m in ("minmax", "percentile:99"):
        ranges = qz.trt_cache_ranges(qz.load_ranges(caches[m]), proto, qz.Precision())
        p = tmp_path / f"{m.replace(':', '-')}.calib"
        trt.write_trt_cache(ranges, p)
        header, scales[m] = trt.parse_cache(p.read_text())
        assert header.startswith("TRT-")
        for k, (lo, hi) in ranges.items():
            assert scales[m][k] == pytest.approx(max(abs(lo), abs(hi)) / 127, rel=1e-6)
    assert scales["minmax"] != scales["percentile:99"]


@pytest.mark.parametrize("value, why", [
    ("kl", "unknown method 'kl'"),
    ("percentile:0", "must be in (0, 100]"),
    ("percentile:120", "must be in (0, 100]"),
    ("percentile:abc", "is not a number"),
])
def test_bad_values_name_the_option(value, why):
    from export.options import BuildOptions

    with pytest.raises(OptionError) as e:
        BuildOptions(int8=True, calib="X", calibrate=value)
    msg = str(e.value)
    assert msg.startswith("calibrate ") and why in msg and "\n" not in msg
    assert str(e.value.spelled()).startswith("--calibrate ")
    with pytest.raises(OptionError, match="^calibrate is only used with int8"):
        BuildOptions(calibrate="entropy")
    assert BuildOptions(int8=True, calib="X", calibrate="Percentile").calibrate == "percentile:99.999"


@pytest.mark.parametrize("extra, message", [
    (["--int8", "--calib", "X", "--calibrate", "kl"], "--calibrate 'kl': unknown method"),
    (["--int8", "--calib", "X", "--calibrate", "percentile:0"], "--calibrate 'percentile:0': percentile 0 must be in (0, 100]"),
    (["--calibrate", "entropy"], "--calibrate is only used with --int8"),
])
def test_cli_bad_calibrate_exits_2_with_one_line(tiny_ckpt, tmp_path, capsys, extra, message):
    from export.cli import main

    out = tmp_path / "b"
    assert main(["build", str(tiny_ckpt), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()
