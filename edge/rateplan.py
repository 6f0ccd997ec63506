"""The start-up decision: which rung of the bundle's ladder to run, and with which rate plan.

:func:`choose_rung` measures the detector of each rung, most accurate first
(:func:`rung_order`), on frames of the cameras' size (:func:`sample_frames`), analyses the round
robin and batch plans (``edge.feasibility.analyze``: p95 of 30 runs against the period's budget,
after a 5-run screen that drops a rung whose median is already far over it) and keeps the first
rung whose plan is feasible; strict mode refuses (:class:`InfeasiblePlan`) when none is, best
effort takes the one with the least deficit. The choice and what it costs in val mAP50 against
the top rung are printed and returned for the run summary (docs/daemon.md, "Choosing a rung").

The measurement runs under the load the run will add to it (:class:`IntakeLoad`, ``rate.intake_load``):
on a 2-core computer the 2-thread inference stretches whenever the camera threads take a core, so
a latency measured on an idle machine promises more than the run can keep (docs/daemon.md,
"Measured under the intake's load").
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from earlap.errors import UserError
from edge.feasibility import PlanAnalysis, analyze, measure_latency

__all__ = ["InfeasiblePlan", "IntakeLoad", "RungChoice", "batch_maker", "choose_rung", "make_detector", "measure_rung", "nv12_conversion_ms", "rung_order",
           "sample_frames"]

SCREEN_RUNS = 5


class InfeasiblePlan(UserError):
    """Strict mode refused to start: the measured rate plan does not fit (the message has the
    options). ``choice``: the closest rung (:class:`RungChoice`; its detector is the caller's to close)."""

    choice: "RungChoice | None" = None


def make_detector(cfg, bundle_root, size, graph: str | None = None, batch: int | None = None,
                  pin_reason: str | None = None):
    """The detector of one rung of the bundle, with the daemon config's ``detector`` settings
    (``graph``: this bundle key instead of the config's choice, ``pin_reason`` why; ``batch``: among
    the rung's graphs of that static batch)."""
    from edge.detector import Detector

    d = cfg.detector
    return Detector(bundle_root, target=d.target, providers=d.providers, threads=d.threads, spinning=False,
                    allow_fallback=d.allow_fallback, backend=d.backend, thresholds=cfg.thresholds or None,
                    iou=d.iou, max_det=d.max_det, graph=graph or d.graph, size=size, verify=False, batch=batch,
                    pin_reason=pin_reason if graph else None)


def batch_maker(cfg, bundle) -> Callable:
    """``make(size, n)``: the detector of the rung's batch-``n`` graphs when the bundle has them
    (``edge-export build --graph-batch n``), else None (the batch plan is then n batch-1 runs)."""
    from edge.graphselect import batches_at

    def make(size, n):
        if n < 2 or cfg.detector.graph is not None or n not in batches_at(bundle, size):
            return None
        return make_detector(cfg, bundle.root, size, batch=n)

    return make


def rung_order(bundle, pinned: str | None = None) -> list[tuple[tuple[int, int], float | None]]:
    """The rungs to try, most accurate first: ``[(size, val mAP50 of its fp32 graph or None)]``.
    A pinned graph leaves only its own rung."""
    if pinned is not None:
        if pinned not in bundle.info.graphs:
            raise UserError(f"bundle {bundle.root}: no graph {pinned!r} (it has: {', '.join(bundle.info.graphs)}); "
                            "fix detector.graph in the config")
        g = bundle.info.graphs[pinned]
        return [(bundle.size(g), None if g.accuracy is None else g.accuracy.map50)]
    out = []
    for size in bundle.rungs():  # largest first
        ref = next((g for g in bundle.graphs_at(size).values() if g.target == "reference" and g.accuracy), None)
        out.append((size, None if ref is None else ref.accuracy.map50))
    if all(m is not None for _, m in out):
        out.sort(key=lambda r: -r[1])
    return out


def sample_frames(rig, cameras: list[str], n: int) -> list:
    """Smooth random BGR frames of the cameras' sizes (what the plan measurement runs on), half of
    them read-only (both kinds of buffer the sources hand out)."""
    import cv2

    from edge.types import Frame

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        m = rig.cameras[cameras[i % len(cameras)]].model
        small = rng.integers(0, 256, (max(m.height // 16, 2), max(m.width // 16, 2), 3), dtype=np.uint8)
        img = cv2.resize(small, (m.width, m.height))
        img.flags.writeable = i % 2 == 0
        out.append(Frame(cameras[i % len(cameras)], img))
    return out


def nv12_conversion_ms(width: int, height: int) -> float:
    """Measured cost of one NV12 -> BGR conversion at a camera's size (median of 7)."""
    import cv2

    y = np.full((height, width), 100, np.uint8)
    uv = np.full((height // 2, width // 2, 2), 128, np.uint8)
    cv2.cvtColorTwoPlane(y, uv, cv2.COLOR_YUV2BGR_NV12)
    samples = []
    for _ in range(7):
        t0 = time.perf_counter()
        cv2.cvtColorTwoPlane(y, uv, cv2.COLOR_YUV2BGR_NV12)
        samples.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(samples))


class IntakeLoad:
    """The intake's own work, run beside the start-up measurement: per camera a thread that scores a
    frame of the camera's size and layout with the daemon's sharpness mode (``edge.sharpness.frame_stats``,
    what :meth:`edge.intake.Intake.take` does with every arriving frame) at the camera's frame rate,
    at the intake threads' priority (``threads.intake_nice``). A context manager; it adds what the
    runtime itself will do per frame, not a driver's or a simulator's cost.

    ``cameras``: ``(width, height, layout, rate_hz)`` per camera, layout ``bgr`` or ``gray`` (the Y plane
    of an NV12 camera is what is scored). After exit, ``scored``: frames scored per camera,
    ``seconds``: how long the load ran."""

    def __init__(self, cameras: list[tuple[int, int, str, float]], sharpness: str = "fast", nice: int = 10):
        for w, h, layout, hz in cameras:
            if not (w > 0 and h > 0 and hz > 0) or layout not in ("bgr", "gray"):
                raise ValueError(f"intake load: bad camera (width {w}, height {h}, layout {layout!r}, rate {hz} Hz)")
        self.cameras = list(cameras)
        self.sharpness = sharpness
        self.nice = int(nice)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.scored = [0] * len(self.cameras)
        self.seconds = 0.0
        self._t0 = 0.0

    def _pump(self, i: int, image: np.ndarray, layout: str, hz: float) -> None:
        from edge.intake import lower_priority
        from edge.sharpness import frame_stats

        lower_priority(self.nice)
        period = 1.0 / hz
        due = time.monotonic() + period * i / max(1, len(self.cameras))  # the cameras' frames spread over a period
        while not self._stop.is_set():
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
            frame_stats(image, layout, self.sharpness)
            self.scored[i] += 1
            due += period
            if due < time.monotonic() - period:  # fell behind (a slow machine): skip, as a camera's driver would drop
                due = time.monotonic()

    def __enter__(self) -> "IntakeLoad":
        import cv2

        rng = np.random.default_rng(1)
        for i, (w, h, layout, hz) in enumerate(self.cameras):
            shape = (h, w, 3) if layout == "bgr" else (h, w)
            small = rng.integers(0, 256, (max(h // 16, 2), max(w // 16, 2)) + shape[2:], dtype=np.uint8)
            image = np.ascontiguousarray(cv2.resize(small, (w, h)).reshape(shape))
            t = threading.Thread(target=self._pump, args=(i, image, layout, float(hz)), name=f"intake-load:{i}", daemon=True)
            self._threads.append(t)
        self._t0 = time.monotonic()
        for t in self._threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self.seconds = time.monotonic() - self._t0

    def describe(self) -> dict:
        return {"cameras": len(self.cameras), "sharpness": self.sharpness, "nice": self.nice,
                "rate_hz": sorted({float(c[3]) for c in self.cameras}), "frames_scored": int(sum(self.scored)),
                "seconds": round(self.seconds, 3)}


def intake_load_for(rig, cameras: list[str], cfg, rates: dict[str, float] | None = None,
                    formats: dict[str, str] | None = None) -> IntakeLoad | None:
    """The :class:`IntakeLoad` of a daemon config (None when ``rate.intake_load`` is off): the rig's
    camera sizes, each camera's nominal rate (``rates``, else ``rate.intake_load_hz``) and pixel
    format (``formats``: nv12 and gray are scored as a Y plane)."""
    rc = cfg.rate
    if not rc.intake_load:
        return None
    cams = []
    for name in cameras:
        m = rig.cameras[name].model
        fmt = (formats or {}).get(name, "bgr")
        hz = (rates or {}).get(name) or rc.intake_load_hz
        cams.append((int(m.width), int(m.height), "gray" if fmt in ("nv12", "gray", "mono8") else "bgr", float(hz)))
    return IntakeLoad(cams, cfg.window.sharpness, cfg.threads.intake_nice)


def measure_rung(det, frames, n: int, rate_cfg, mode: str, screen_runs: int = SCREEN_RUNS,
                 batch_det=None) -> PlanAnalysis:
    """The rung's plan analysis. A screen of a few runs first: a rung whose *median* latency
    already needs 25 % more than the budget cannot fit, and is not measured further. The batch
    plan is measured on ``batch_det`` (a detector of the rung's batch-``n`` graph) when given, else
    as ``n`` frames through ``det`` (its batch-1 graph run ``n`` times)."""

    def latency(warmup, runs):
        if batch_det is None or n == 1:
            return measure_latency(det.detect, frames, sorted({1, n}), warmup=warmup, runs=runs)
        out = measure_latency(det.detect, frames, [1], warmup=warmup, runs=runs)
        out.update(measure_latency(batch_det.detect, frames, [n], warmup=warmup, runs=runs))
        return out

    quick = analyze(latency(rate_cfg.warmup_runs, min(screen_runs, rate_cfg.measure_runs)), n, rate_cfg, mode,
                    (det.width, det.height))
    need = min(o.busy_s - o.runs_per_period * (o.latency.bound - o.latency.median) for o in quick.options.values())
    if rate_cfg.measure_runs <= screen_runs or need > 1.25 * quick.plan.budget_s:
        return quick
    lat = latency(0, rate_cfg.measure_runs)
    full = analyze(lat, n, rate_cfg, mode, (det.width, det.height))
    rr = full.options.get("round_robin")
    if rr is None or rr.feasible or rr.runs_per_period * (rr.latency.median + rr.overhead_s) > rr.budget_s:
        return full
    # Round robin's tail did not fit but its median did: measure once more and keep, per plan, the
    # lower p95. A burst of a few seconds on a shared host (steal time, another process) must not
    # decide the run, least of all hand it to the batch plan, whose gaps vary with whole-batch
    # latencies; a rung that really does not fit fails both, and one that fits only in the better
    # of the two is what the governor's probation tests in the run's first blocks.
    again = latency(0, rate_cfg.measure_runs)
    lat = {k: min(lat[k], again[k], key=lambda m: m.bound) for k in lat}
    best = analyze(lat, n, rate_cfg, mode, (det.width, det.height))
    best.remeasured = True
    return best


@dataclass
class RungChoice:
    """What :func:`choose_rung` decided: the detector to run (the others are closed), its plan
    analysis, and the ``ladder`` record of the run summary."""

    detector: object
    analysis: PlanAnalysis
    ladder: dict
    size: tuple[int, int] = (0, 0)
    batch_detector: object | None = None  # the batch-N graph's, when the batch plan runs on one


def choose_rung(rungs, first_detector, make_detector: Callable, frames: list, rate_cfg, mode: str, *,
                pinned: bool = False, echo=print, load: IntakeLoad | None = None,
                make_batch_detector: Callable | None = None) -> RungChoice:
    """Measure rung by rung (``rungs`` from :func:`rung_order`; ``first_detector`` is the top
    rung's, already open; ``make_detector(size)`` opens another) and keep the first feasible one
    (module doc). The detectors of the other rungs tried are closed; the chosen one and
    ``first_detector`` are the caller's. Raises :class:`InfeasiblePlan` in strict mode when none is.
    ``load``: run the measurements under this :class:`IntakeLoad` (recorded in the ladder record).
    ``make_batch_detector(size, n)``: the rung's batch-``n`` detector or None (:func:`batch_maker`);
    kept in the choice only when the batch plan is the one chosen."""
    n = len(frames)  # one per camera
    with load if load is not None else contextlib.nullcontext():
        choice = _choose(rungs, first_detector, make_detector, frames, rate_cfg, mode, pinned, echo, n, make_batch_detector)
    if load is not None:
        choice.ladder["intake_load"] = load.describe()
    if not choice.analysis.feasible and mode == "strict":
        analysis, size = choice.analysis, choice.size
        opts = "; ".join(analysis.advice)
        exc = InfeasiblePlan(f"strict mode: the rate plan is infeasible on every rung of the bundle ({len(choice.ladder['rungs'])} tried; "
                             f"closest {size[0]}x{size[1]}, {analysis.chosen}: "
                             f"{1e3 * analysis.plan.busy_s:.1f} ms per period > budget {1e3 * analysis.plan.budget_s:.1f} ms); "
                             f"options: {opts}")
        exc.choice = choice
        raise exc
    return choice


def _choose(rungs, first_detector, make_detector, frames, rate_cfg, mode, pinned, echo, n, make_batch) -> RungChoice:
    tried = []
    chosen = None
    det, bdet = first_detector, None
    try:
        for i, (size, _) in enumerate(rungs):
            bdet = None
            det = first_detector if i == 0 else make_detector(size)
            bdet = make_batch(size, n) if make_batch is not None else None
            opt = measure_rung(det, frames, n, rate_cfg, mode, batch_det=bdet)
            tried.append((size, det, opt, bdet))
            acc = det.graph.accuracy
            echo(f"rung {size[0]}x{size[1]}: graph {det.graph_key} ({det.graph.form or det.graph.precision}"
                 + (f", val mAP50 {acc.map50:.4f}" if acc else "") + f"); {det.selection.get('reason', '')}"
                 + (f"; batch plan on its batch-{bdet.batch} graph {bdet.graph_key}" if bdet is not None else ""))
            for line in opt.lines():
                echo("  " + line)
            if opt.feasible:
                chosen = tried[-1]
                break
    except BaseException:  # release every detector opened here, the ones being measured too
        opened = {id(d): d for t in tried for d in (t[1], t[3]) if d is not None}
        for d in (det, bdet):
            if d is not None:
                opened[id(d)] = d
        for d in opened.values():
            if d is not first_detector:
                d.close()
        raise
    if chosen is None:  # best effort: the rung closest to fitting
        chosen = max(tried, key=lambda t: t[2].plan.slack_s)
    size, det, analysis, bdet = chosen
    if bdet is not None and analysis.chosen != "batch":
        bdet = None  # round robin runs the batch-1 graph: the batch graph is closed below
    for _, d, _, b in tried:
        if d is not det and d is not first_detector:
            d.close()
        if b is not None and b is not bdet:
            b.close()
    top = rungs[0][1]
    acc = det.graph.accuracy
    cost = None if top is None or acc is None else 100.0 * (top - acc.map50)
    ladder = {
        "rungs": [{"size": f"{s[0]}x{s[1]}", "graph": d.graph_key, "form": d.graph.form or d.graph.precision,
                   "map50": None if d.graph.accuracy is None else round(d.graph.accuracy.map50, 4),
                   "feasible": o.feasible, "busy_ms": round(1e3 * o.plan.busy_s, 2), "budget_ms": round(1e3 * o.plan.budget_s, 2),
                   "plan": o.chosen, "batch_graph": None if b is None else b.graph_key}
                  for s, d, o, b in tried],
        "untried": [f"{s[0]}x{s[1]}" for s, _ in rungs[len(tried):]],
        "chosen": f"{size[0]}x{size[1]}", "graph": det.graph_key, "map50": None if acc is None else round(acc.map50, 4),
        "map50_cost_points": None if cost is None else round(cost, 2),
        "pinned": pinned,
        "batch_graph": None if bdet is None else bdet.graph_key,
    }
    what = f"rung {size[0]}x{size[1]} ({det.graph_key}" + (f", val mAP50 {acc.map50:.4f}" if acc else "") + ")"
    if cost is not None and len(rungs) > 1:
        what += f", {cost:.2f} mAP50 points below the top rung" if cost > 0 else ", the top rung"
    if bdet is not None:
        what += f"; the batch plan runs its batch-{bdet.batch} graph {bdet.graph_key}"
    echo(("chosen: " if analysis.feasible else "no rung fits; closest: ") + what)
    return RungChoice(det, analysis, ladder, size, bdet)
