"""The rule by which :func:`edge.graphselect.pick_fastest` keeps a graph, on scripted timings.

The timing-based tests in test_detector.py see real medians of tens of microseconds, where which
graphs are within 5 % of the fastest is decided by noise; here every run of a graph takes exactly
the time it is scripted to take (``time.perf_counter`` advanced by the fake runner), so each case
of the rule is checked where it is known: the fastest wins, a more accurate graph within 5 % of it
wins instead, the fp32 graph wins a tie of accuracy, a graph 6 % slower does not win on accuracy.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import edge.graphselect as gs


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _Runner:
    def __init__(self, clock, seconds):
        self.clock, self.seconds, self.closed, self.runs = clock, list(seconds), False, 0

    def run(self, x):
        # the warm-ups and each timed run take the next scripted time (the last one repeats)
        self.clock.t += self.seconds[min(self.runs, len(self.seconds) - 1)]
        self.runs += 1

    def close(self):
        self.closed = True


def _entry(precision, map50):
    acc = None if map50 is None else SimpleNamespace(map50=map50)
    return SimpleNamespace(input_format="float32_nchw", precision=precision, accuracy=acc)


def _pick(monkeypatch, graphs, runs=5):
    """graphs: key -> (precision, map50, seconds per run (one value, or one per run))."""
    clock = _Clock()
    monkeypatch.setattr(gs.time, "perf_counter", clock)
    runners = {}

    def open_graph(key):
        precision, map50, sec = graphs[key]
        runners[key] = _Runner(clock, sec if isinstance(sec, list) else [sec])
        return _entry(precision, map50), runners[key], ((1, 3, 8, 8), (1, 10, 6))

    selection = {"candidates": [{"key": k, "precision": graphs[k][0], "form": k} for k in graphs]}
    entry, runner, _ = gs.pick_fastest(list(graphs), open_graph, runs, selection)
    chosen = next(k for k, r in runners.items() if r is runner)
    assert entry.precision == graphs[chosen][0]
    assert [k for k, r in runners.items() if not r.closed] == [chosen]  # the others are closed
    status = {r["key"]: r["status"] for r in selection["candidates"]}
    return chosen, status, selection


def test_the_fastest_wins_when_no_other_is_within_the_tie(monkeypatch):
    chosen, status, sel = _pick(monkeypatch, {
        "reference": ("fp32", 0.50, 0.010), "cpu": ("int8", 0.499, 0.005), "cpu_u8u8": ("int8", 0.498, 0.006)})
    assert chosen == "cpu"
    assert status == {"reference": "slower", "cpu": "chosen", "cpu_u8u8": "slower"}
    assert sel["reason"] == "fastest on this CPU (2.00x the fp32 graph)"
    assert {r["key"]: r["median_ms"] for r in sel["candidates"]} == {"reference": 10.0, "cpu": 5.0, "cpu_u8u8": 6.0}


def test_a_more_accurate_graph_within_the_tie_wins(monkeypatch):
    # fp32 at 1.04x the fastest INT8 form: as fast within noise, and more accurate
    chosen, status, sel = _pick(monkeypatch, {
        "reference": ("fp32", 0.50, 0.0104), "cpu": ("int8", 0.499, 0.010), "cpu_u8u8": ("int8", 0.498, 0.0102)})
    assert chosen == "reference"
    assert status == {"reference": "chosen", "cpu": "as fast, less accurate", "cpu_u8u8": "as fast, less accurate"}
    assert sel["reason"] == "as fast as the fastest within 5 % and more accurate"


def test_just_outside_the_tie_the_faster_wins(monkeypatch):
    # the case CI met at 1.05x: just over the tie factor is slower, whatever the accuracy
    tie = gs.SPEED_TIE
    chosen, status, _ = _pick(monkeypatch, {
        "reference": ("fp32", 0.50, 0.010 * tie * 1.001), "cpu": ("int8", 0.499, 0.010)})
    assert (chosen, status["reference"]) == ("cpu", "slower")
    chosen, status, _ = _pick(monkeypatch, {
        "reference": ("fp32", 0.50, 0.010 * tie * 0.999), "cpu": ("int8", 0.499, 0.010)})
    assert (chosen, status["cpu"]) == ("reference", "as fast, less accurate")


def test_equal_accuracy_goes_to_fp32_then_to_the_faster(monkeypatch):
    chosen, _, _ = _pick(monkeypatch, {"reference": ("fp32", 0.50, 0.0103), "cpu": ("int8", 0.50, 0.010)})
    assert chosen == "reference"  # exact everywhere
    chosen, status, _ = _pick(monkeypatch, {"cpu": ("int8", 0.499, 0.0103), "cpu_u8u8": ("int8", 0.499, 0.010)})
    assert (chosen, status["cpu"]) == ("cpu_u8u8", "as fast, less accurate")


def test_a_graph_without_a_recorded_accuracy_ranks_below_every_measured_one(monkeypatch):
    chosen, _, _ = _pick(monkeypatch, {"reference": ("fp32", 0.30, 0.0102), "cpu": ("int8", None, 0.010)})
    assert chosen == "reference"


def test_the_median_not_the_mean_decides(monkeypatch):
    # one run of five stalled (load on the host): the median of the other is still the fastest
    # (two warm-ups first, so the first two scripted times are not timed)
    chosen, _, sel = _pick(monkeypatch, {
        "reference": ("fp32", 0.50, [0.02, 0.02, 0.02, 0.02, 0.02, 0.02, 0.02]),
        "cpu": ("int8", 0.499, [0.01, 0.01, 0.01, 0.5, 0.01, 0.01, 0.01])})
    assert chosen == "cpu"
    assert {r["key"]: r["median_ms"] for r in sel["candidates"]}["cpu"] == pytest.approx(10.0)


def test_a_failure_while_timing_closes_every_opened_graph(monkeypatch):
    opened = []

    class Boom(_Runner):
        def run(self, x):
            raise RuntimeError("session died")

    def open_graph(key):
        r = Boom(_Clock(), [0.01]) if key == "cpu" else _Runner(_Clock(), [0.01])
        opened.append(r)
        return _entry("fp32" if key == "reference" else "int8", 0.5), r, ((1, 3, 8, 8), (1, 10, 6))

    with pytest.raises(RuntimeError, match="session died"):
        gs.pick_fastest(["reference", "cpu"], open_graph, 3, {"candidates": []})
    assert len(opened) == 2 and all(r.closed for r in opened)


def test_the_timing_input_has_the_graphs_dtype(monkeypatch):
    seen = {}

    class Spy(_Runner):
        def run(self, x):
            seen.setdefault(self.key, (x.dtype, x.shape, float(x.flat[0])))
            super().run(x)

    def open_graph(key):
        r = Spy(_Clock(), [0.01])
        r.key = key
        e = _entry("int8" if key == "u8" else "fp32", 0.5)
        if key == "u8":
            e.input_format = "uint8_nhwc"
            return e, r, ((1, 8, 8, 3), (1, 10, 6))
        return e, r, ((1, 3, 8, 8), (1, 10, 6))

    gs.pick_fastest(["f32", "u8"], open_graph, 2, {"candidates": []})
    assert seen["u8"] == (np.dtype(np.uint8), (1, 8, 8, 3), 114.0)
    assert seen["f32"][0] == np.float32 and seen["f32"][1] == (1, 3, 8, 8)
    assert seen["f32"][2] == pytest.approx(114 / 255.0)
