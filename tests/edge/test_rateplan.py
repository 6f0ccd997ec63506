"""The start-up measurement under the intake's load (edge.rateplan.IntakeLoad, choose_rung(load=...))."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from edge.feasibility import RateConfig
from edge.rateplan import InfeasiblePlan, IntakeLoad, choose_rung


class FakeDetector:
    """A detector whose run takes ``ms`` and that records whether the load's threads were running."""

    def __init__(self, ms: float, load: IntakeLoad | None = None):
        self.ms, self.load = ms, load
        self.width, self.height = 64, 64
        self.graph = SimpleNamespace(accuracy=None, form=None, precision="fp32")
        self.graph_key, self.selection = "g", {}
        self.under_load: list[bool] = []
        self.closed = False

    def detect(self, frames):
        if self.load is not None:
            self.under_load.append(all(t.is_alive() for t in self.load._threads) and bool(self.load._threads))
        time.sleep(self.ms * len(frames) / 1e3)  # a batch of N costs N runs
        return [None] * len(frames)

    def close(self):
        self.closed = True


FRAMES = [SimpleNamespace(camera=c) for c in ("a", "b", "c", "d", "e")]


def test_intake_load_scores_frames_at_most_at_the_camera_rate_and_stops():
    load = IntakeLoad([(64, 48, "bgr", 40.0), (64, 48, "gray", 40.0)], "fast", nice=0)
    t0 = time.monotonic()
    with load:
        time.sleep(0.3)
        threads = list(load._threads)
        assert all(t.is_alive() for t in threads)
    elapsed = time.monotonic() - t0
    assert not any(t.is_alive() for t in threads)
    # never faster than the camera's rate (a frame per period, the first one period after start)
    assert all(0 <= n <= 40.0 * elapsed + 1 for n in load.scored)
    d = load.describe()
    assert d["cameras"] == 2 and d["frames_scored"] == sum(load.scored) and d["rate_hz"] == [40.0]


@pytest.mark.parametrize("cam", [(0, 48, "bgr", 25.0), (64, 48, "nv12", 25.0), (64, 48, "bgr", 0.0)])
def test_intake_load_refuses_a_bad_camera(cam):
    with pytest.raises(ValueError, match="intake load: bad camera"):
        IntakeLoad([cam])


def test_choose_rung_measures_under_the_load_and_records_it():
    load = IntakeLoad([(64, 48, "bgr", 25.0)] * 5, "fast", nice=0)
    det = FakeDetector(1.0, load)
    choice = choose_rung([((64, 64), 0.5)], det, lambda size: None, FRAMES, RateConfig(warmup_runs=0, measure_runs=5),
                         "strict", echo=lambda line: None, load=load)
    assert det.under_load and all(det.under_load)  # every measured run had the load beside it
    assert choice.analysis.feasible and choice.size == (64, 64)
    assert choice.ladder["intake_load"]["cameras"] == 5
    assert not any(t.is_alive() for t in load._threads)  # stopped once the choice is made


def test_strict_refusal_under_load_keeps_the_closest_rung_and_stops_the_load():
    load = IntakeLoad([(64, 48, "bgr", 25.0)], "fast", nice=0)
    det = FakeDetector(40.0, load)  # 5 x 40 ms > the 170 ms budget of a 5 Hz period, in either plan
    with pytest.raises(InfeasiblePlan, match="infeasible on every rung") as exc:
        choose_rung([((64, 64), None)], det, lambda size: None, FRAMES, RateConfig(warmup_runs=0, measure_runs=5),
                    "strict", echo=lambda line: None, load=load)
    assert exc.value.choice.detector is det and exc.value.choice.ladder["intake_load"]["cameras"] == 1
    assert not any(t.is_alive() for t in load._threads)


def test_a_detector_of_a_batch_the_bundle_lacks_is_one_line(tmp_path):
    import sys
    from pathlib import Path

    from earlap.errors import UserError
    from edge.detector import Detector

    sys.path.insert(0, str(Path(__file__).parent))
    from _daemon_kit import fixture_bundle

    root = fixture_bundle(tmp_path, batches=(5,), conv_channels=0)
    det = Detector(root, batch=5, warmup=False)
    try:
        assert det.batch == 5 and det.graph_key == "fp32_b5" and [r["key"] for r in det.selection["candidates"]] == ["fp32_b5"]
    finally:
        det.close()
    with pytest.raises(UserError, match=r"no graph for target 'cpu' of batch 3 at 320x192 .*--graph-batch") as e:
        Detector(root, batch=3)
    assert "\n" not in str(e.value)
    with pytest.raises(UserError, match="detector batch must be >= 1"):
        Detector(root, batch=0)


def test_batch_maker_opens_a_batch_detector_only_where_the_rung_has_one(tmp_path):
    import sys
    from pathlib import Path

    from edge.bundle import load_bundle
    from edge.rateplan import batch_maker

    sys.path.insert(0, str(Path(__file__).parent))
    from _daemon_kit import fixture_bundle

    root = fixture_bundle(tmp_path, batches=(5,), conv_channels=0, ladder=[(160, 96)])
    cfg = SimpleNamespace(detector=SimpleNamespace(graph=None, target="cpu", providers=None, threads=1, allow_fallback=False,
                                                   backend="ort", iou=None, max_det=None), thresholds=None)
    make = batch_maker(cfg, load_bundle(root))
    assert make((320, 192), 1) is None and make((320, 192), 4) is None  # batch 1: the plain detector; 4: none in the bundle
    det = make((160, 96), 5)
    try:
        assert det.batch == 5 and det.graph_key == "fp32_160x96_b5"
    finally:
        det.close()
    cfg.detector.graph = "fp32"
    assert make((320, 192), 5) is None  # a pinned graph is the only one run
