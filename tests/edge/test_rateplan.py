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


class ScriptedDetector:
    """A detector on a clock of its own: run ``k`` (counted over every call) of a batch of ``n``
    takes ``dur(k, n)`` seconds of that clock, so the measurement is exact and machine-free."""

    def __init__(self, dur):
        self.dur, self.t, self.k = dur, 0.0, 0
        self.width, self.height = 64, 64

    def detect(self, frames):
        self.t += self.dur(self.k, len(frames))
        self.k += 1
        return [None] * len(frames)


def _measure(monkeypatch, det, **rate):
    import functools

    import edge.rateplan as rp
    from edge.feasibility import measure_latency

    monkeypatch.setattr(rp, "measure_latency", functools.partial(measure_latency, clock=lambda: det.t))
    return rp.measure_rung(det, FRAMES, 5, RateConfig(**rate), "strict")


# the calls of measure_rung, in order: the screen (batch 1: 2 warm-ups + 5 runs, calls 0-6; batch 5:
# 7-13), the measurement (batch 1: 14-43; batch 5: 44-73) and, when it happens, the second one
# (batch 1: 74-103; batch 5: 104-133)
def test_a_burst_in_the_measurement_does_not_hand_the_run_to_the_batch_plan(monkeypatch):
    """Round robin at 25 ms a run but 3 runs of its 30 at 50 ms (a burst of steal time): p95 50 ms,
    5 x 51 ms > the 169.8 ms budget, while the batch (140 ms) fits. Its median fits, so it is
    measured again; the second measurement, without the burst, keeps round robin."""
    burst = {20, 30, 40}
    det = ScriptedDetector(lambda k, n: 0.140 if n == 5 else (0.050 if k in burst else 0.025))
    a = _measure(monkeypatch, det)
    assert det.k == 134 and a.remeasured and a.to_dict()["remeasured"] is True
    assert a.chosen == "round_robin" and a.feasible
    assert a.options["round_robin"].latency.bound == pytest.approx(0.025)
    assert any("measured twice" in line for line in a.lines())
    # without the second measurement the same numbers choose the batch plan
    from edge.feasibility import LatencyStats, analyze
    first = {1: LatencyStats(1, [0.050 if k in burst else 0.025 for k in range(14, 44)]), 5: LatencyStats(5, [0.140] * 30)}
    assert analyze(first, 5, RateConfig(), "strict").chosen == "batch"


def test_a_rung_too_slow_in_its_median_or_feasible_at_once_is_measured_once(monkeypatch):
    slow = ScriptedDetector(lambda k, n: 0.040 * n)  # median 5 x 41 ms > budget: no second look
    a = _measure(monkeypatch, slow)
    assert slow.k == 74 and not a.remeasured and not a.feasible
    fast = ScriptedDetector(lambda k, n: 0.020 * n)
    a = _measure(monkeypatch, fast)
    assert fast.k == 74 and not a.remeasured and a.feasible and a.chosen == "round_robin"
    # both measurements with the burst: still infeasible round robin, the lower p95 of the two kept
    burst = ScriptedDetector(lambda k, n: 0.200 if n == 5 else (0.050 if k % 10 == 0 else 0.025))
    a = _measure(monkeypatch, burst)
    assert burst.k == 134 and a.remeasured and not a.options["round_robin"].feasible
