"""The rate guarantee's arithmetic: its configuration (:class:`RateConfig`), the start-up latency
measurement (:func:`measure_latency`, :class:`LatencyStats`) and the feasibility analysis of the
round-robin and batch plans (:func:`analyze` -> :class:`PlanAnalysis`, with the options that would
make an infeasible plan fit). Pure functions of measured numbers: the scheduler (``edge.scheduler``)
runs the plan, ``edge.rateplan`` chooses the ladder's rung with it, ``edge-bench`` tabulates it.

The guarantee, and what it rests on (:func:`analyze`): at start the detector's latency is
measured for each plan (``measure_runs``, default 30 runs after a warm-up); the plan is feasible
when::

    runs per period x (p95 of the measured latency + overhead)  <=  T x (1 - margin)

(round robin: N runs of batch 1; batch: one run of N frames). The 95th percentile of 30 runs, not
their maximum: one outlier among them (a page fault, another process taking a core for a moment)
must not flip a plan from feasible to refused, and the margin (10 % of the period) plus the jitter
tolerance absorb the rare run above it. Then every camera's gap between two consecutive
detections stays below ``1/rate + jitter tolerance`` (default tolerance: 10 % of the period,
20 ms at 5 Hz) while the latency stays near the measured p95. In ``strict`` mode an infeasible plan is refused with the options that would make it
fit; in ``best-effort`` mode the table is stretched to what the detector can do, every camera
gets an equal share and the analysis says ``guarantee: false``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["BOUND_PERCENTILE", "PLANS", "ExtraConfig", "LatencyStats", "PlanAnalysis", "PlanOption", "RateConfig", "analyze",
           "measure_latency"]

PLANS = ("round_robin", "batch")
BOUND_PERCENTILE = 95.0


# ----------------------------------------------------------------------------------------------
# configuration


class ExtraConfig(BaseModel):
    """Spare capacity for cameras that see something."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(True, description="give spare detector time to cameras that see something")
    hold_s: float = Field(1.0, ge=0, description="a camera stays interesting this long after mark_interest")
    min_interval_s: float = Field(0.0, ge=0, description="no extra inference sooner than this after the camera's last one")


class RateConfig(BaseModel):
    """The rate guarantee: ``rate.*`` in daemon.yaml."""

    model_config = ConfigDict(extra="forbid")
    hz: float = Field(5.0, gt=0, le=100, description="inferences per second per camera that are guaranteed")
    margin: float = Field(0.1, ge=0, lt=0.9, description="fraction of the period kept free for latency variation")
    headroom: float = Field(0.06, ge=0, le=0.5, description="schedule this much faster than hz: the achieved rate is >= hz and "
                            "the gap bar (1/hz + tolerance) leaves room for the latency variation of a loaded machine")
    jitter_tolerance_ms: float | None = Field(
        None, ge=0, description="allowed excess of a gap over 1/hz; null: 10 % of the period (20 ms at 5 Hz)"
    )
    plan: Literal["auto", "round_robin", "batch"] = Field("auto", description="auto: round robin when it fits, else the batch plan if it has more slack")
    overhead_ms: float = Field(1.0, ge=0, description="per inference, beyond the measured detector latency (frame conversion, hand-off)")
    warmup_runs: int = Field(2, ge=0, description="detector runs discarded before measuring")
    measure_runs: int = Field(30, ge=1, description="detector runs measured per plan (feasibility uses their 95th percentile)")
    stall_after_s: float = Field(0.3, gt=0, description="a camera with no frame for this long leaves the cycle")
    intake_load: bool = Field(True, description="measure the plan while the intake's own per-frame work (every camera's "
                              "sharpness at its frame rate, at the intake threads' priority) runs beside it (edge.rateplan.IntakeLoad)")
    intake_load_hz: float = Field(25.0, gt=0, le=240, description="frame rate the intake load assumes for a camera "
                                  "whose stream does not state its own")
    step_down: bool = Field(True, description="while running, step down to the next lower rung of the ladder when the "
                            "detector's run time no longer fits the plan (edge.governor; never back up within a run)")
    step_down_window: int = Field(25, ge=5, description="runs per block the governor judges by their 95th percentile")
    step_down_strikes: int = Field(2, ge=1, description="blocks in a row over the allowed run time before a step down")
    step_down_probation: int = Field(4, ge=0, description="a rung's first blocks, where one block over the allowed run "
                                     "time steps down (they test the start-up measurement; 0: off)")
    extra: ExtraConfig = Field(default_factory=ExtraConfig)

    @property
    def period_s(self) -> float:
        return 1.0 / self.hz

    @property
    def sched_period_s(self) -> float:
        return 1.0 / (self.hz * (1.0 + self.headroom))

    @property
    def tolerance_s(self) -> float:
        return (0.1 * self.period_s) if self.jitter_tolerance_ms is None else self.jitter_tolerance_ms / 1000.0


# ----------------------------------------------------------------------------------------------
# measuring and analysing plans


@dataclass
class LatencyStats:
    """Wall-clock latencies of one kind of detector run (seconds)."""

    frames: int  # frames per run
    samples: list[float]

    @property
    def median(self) -> float:
        return float(np.median(self.samples)) if self.samples else math.nan

    @property
    def p90(self) -> float:
        return float(np.percentile(self.samples, 90)) if self.samples else math.nan

    @property
    def worst(self) -> float:
        return float(max(self.samples)) if self.samples else math.nan

    @property
    def bound(self) -> float:
        """What feasibility is judged on: the 95th percentile (linear interpolation) of the runs."""
        return float(np.percentile(self.samples, BOUND_PERCENTILE)) if self.samples else math.nan

    def to_dict(self) -> dict:
        return {
            "frames": self.frames,
            "runs": len(self.samples),
            "median_ms": round(1e3 * self.median, 3),
            "p90_ms": round(1e3 * self.p90, 3),
            "p95_ms": round(1e3 * self.bound, 3),
            "worst_ms": round(1e3 * self.worst, 3),
        }


def measure_latency(detect: Callable[[list], Any], frames: Sequence, sizes: Sequence[int], *, warmup: int = 2,
                    runs: int = 8, clock: Callable[[], float] = time.perf_counter) -> dict[int, LatencyStats]:
    """Time ``detect(frames[:n])`` for each ``n`` in ``sizes`` (``warmup`` discarded runs, then
    ``runs`` measured ones). ``frames`` needs at least ``max(sizes)`` entries (repeat one if needed)."""
    out = {}
    for n in sorted(set(int(s) for s in sizes)):
        if n < 1 or n > len(frames):
            raise ValueError(f"cannot measure batches of {n} with {len(frames)} sample frames")
        batch = list(frames[:n])
        for _ in range(warmup):
            detect(batch)
        samples = []
        for _ in range(runs):
            t0 = clock()
            detect(batch)
            samples.append(clock() - t0)
        out[n] = LatencyStats(n, samples)
    return out


@dataclass
class PlanOption:
    """One plan's feasibility: ``runs x (p95 latency + overhead) <= budget``."""

    name: str
    runs_per_period: int
    frames_per_run: int
    latency: LatencyStats
    overhead_s: float
    busy_s: float  # runs x (p95 + overhead)
    budget_s: float  # T x (1 - margin)
    feasible: bool

    @property
    def slack_s(self) -> float:
        return self.budget_s - self.busy_s

    def line(self) -> str:
        lat = self.latency
        return (
            f"{self.name:11s}: {self.runs_per_period} run(s) x (p95 {1e3 * lat.bound:.1f} ms "
            f"[median {1e3 * lat.median:.1f}, worst {1e3 * lat.worst:.1f} of {len(lat.samples)}, batch of {self.frames_per_run}]"
            f" + overhead {1e3 * self.overhead_s:.1f} ms)"
            f" = {1e3 * self.busy_s:.1f} ms per period; budget {1e3 * self.budget_s:.1f} ms -> "
            + ("feasible" if self.feasible else "INFEASIBLE")
            + f" (slack {1e3 * self.slack_s:+.1f} ms)"
        )

    def to_dict(self) -> dict:
        return {
            "runs_per_period": self.runs_per_period,
            "frames_per_run": self.frames_per_run,
            "latency": self.latency.to_dict(),
            "overhead_ms": round(1e3 * self.overhead_s, 3),
            "busy_ms": round(1e3 * self.busy_s, 3),
            "budget_ms": round(1e3 * self.budget_s, 3),
            "slack_ms": round(1e3 * self.slack_s, 3),
            "feasible": self.feasible,
        }


@dataclass
class PlanAnalysis:
    """What :func:`analyze` found: the options, the chosen plan and whether the rate is guaranteed."""

    cameras: int
    rate_hz: float
    period_s: float
    sched_period_s: float
    margin: float
    tolerance_s: float
    mode: str
    options: dict[str, PlanOption]
    chosen: str
    feasible: bool
    advice: list[str] = field(default_factory=list)
    # set by edge.rateplan.measure_rung: round robin was measured twice (its first measurement was
    # infeasible, its median fitting), and each plan kept the measurement with the lower p95
    remeasured: bool = False

    @property
    def guarantee(self) -> bool:
        return self.feasible

    @property
    def plan(self) -> PlanOption:
        return self.options[self.chosen]

    @property
    def slot_s(self) -> float:
        """Length of one slot of the table the scheduler runs (stretched when infeasible)."""
        opt = self.plan
        nominal = self.sched_period_s / opt.runs_per_period
        if self.feasible:
            return nominal
        # best effort: the detector's pace, with the margin, equal shares
        return max(nominal, (opt.latency.bound + opt.overhead_s) / max(1.0 - self.margin, 0.1))

    @property
    def effective_rate_hz(self) -> float:
        return 1.0 / (self.slot_s * self.plan.runs_per_period)

    def lines(self) -> list[str]:
        out = [
            f"cameras {self.cameras}, rate {self.rate_hz:g} Hz (period {1e3 * self.period_s:.1f} ms, scheduled every "
            f"{1e3 * self.sched_period_s:.1f} ms), margin {100 * self.margin:.0f} %, jitter tolerance {1e3 * self.tolerance_s:.0f} ms "
            f"(largest allowed gap {1e3 * (self.period_s + self.tolerance_s):.0f} ms)"
        ]
        for name in PLANS:
            if name in self.options:
                mark = "*" if name == self.chosen else " "
                out.append(f" {mark} {self.options[name].line()}")
        if self.remeasured:
            out.append("measured twice (round robin's first p95 did not fit, its median did): each plan's lower p95 kept")
        if self.feasible:
            out.append(f"plan: {self.chosen}; guarantee: true ({self.rate_hz:g} Hz on each of {self.cameras} cameras)")
        else:
            out.append(
                f"plan: {self.chosen}; guarantee: false; mode {self.mode}: "
                + (
                    f"runs equal shares at about {self.effective_rate_hz:.2f} Hz per camera"
                    if self.mode == "best-effort"
                    else "refuses to start"
                )
            )
            out += [f"  option: {a}" for a in self.advice]
        return out

    def to_dict(self) -> dict:
        return {
            "cameras": self.cameras,
            "rate_hz": self.rate_hz,
            "period_ms": round(1e3 * self.period_s, 3),
            "sched_period_ms": round(1e3 * self.sched_period_s, 3),
            "margin": self.margin,
            "jitter_tolerance_ms": round(1e3 * self.tolerance_s, 3),
            "max_gap_allowed_ms": round(1e3 * (self.period_s + self.tolerance_s), 3),
            "mode": self.mode,
            "plan": self.chosen,
            "feasible": self.feasible,
            "guarantee": self.guarantee,
            "effective_rate_hz": round(self.effective_rate_hz, 4),
            "options": {k: v.to_dict() for k, v in self.options.items()},
            "advice": list(self.advice),
            "remeasured": self.remeasured,
        }


def _advice(n: int, cfg: RateConfig, opt: PlanOption, input_wh: tuple[int, int] | None) -> list[str]:
    budget = opt.budget_s
    per = opt.latency.bound + opt.overhead_s
    out = []
    if opt.runs_per_period == n:  # round robin: each camera costs one run
        need = budget / n - opt.overhead_s
        if need <= 0:
            out.append(
                f"smaller model: cannot help alone: the overhead of {1e3 * opt.overhead_s:.1f} ms per inference already exceeds "
                f"a camera's share of the period ({1e3 * budget / n:.1f} ms); lower rate.overhead_ms or the frame conversion cost"
            )
        else:
            out.append(
                f"smaller model: a detector with p95 latency <= {1e3 * need:.1f} ms (now {1e3 * opt.latency.bound:.1f} ms), "
                "e.g. a pruned or smaller INT8 bundle (edge-export build), or a bundle with a ladder (edge-export build --ladder)"
            )
        frac = max(need, 0) / opt.latency.bound if opt.latency.bound > 0 else 0
        if input_wh and frac > 0:
            w, h = input_wh
            s = math.sqrt(frac)
            out.append(
                f"smaller input: latency scales about with pixels, so about {int(w * s) // 32 * 32}x{int(h * s) // 32 * 32} "
                f"instead of {w}x{h} (re-export the bundle with --imgsz)"
            )
        fit = int(budget // per) if per > 0 else 0
        out.append(f"fewer cameras: at most {fit} fit at {cfg.hz:g} Hz")
    else:
        out.append(f"smaller model: a batch of {n} within {1e3 * (budget - opt.overhead_s):.1f} ms (now {1e3 * opt.latency.bound:.1f} ms)")
        out.append("fewer cameras or a smaller input (latency scales about with pixels and batch)")
    max_rate = (1.0 - cfg.margin) / (opt.runs_per_period * per * (1.0 + cfg.headroom)) if per > 0 else math.inf
    out.append(f"lower rate: at most {math.floor(max_rate * 100) / 100:.2f} Hz per camera with {n} cameras")
    out.append("or run in best-effort mode (--mode best-effort): equal shares, guarantee: false")
    return out


def _auto_plan(options: dict[str, PlanOption]) -> str:
    """Round robin whenever it is feasible; the batch plan only when round robin is not and the
    batch has more slack. Why: in round robin a camera's gap varies with *one* run's latency, in a
    batch with the whole batch's, and a long run on all cores absorbs the other threads' work
    during it. Measured on a Zen 5 (docs/daemon.md, "Choosing the plan"): a real batch-5 graph with
    22.6 ms more slack than round robin at start-up missed the 220 ms bar 36 times in 60 s, round
    robin 3 times in 40 s. (Until 2026-12-24 the batch plan was taken when it saved more than the
    jitter tolerance a period.)"""
    rr, bt = options.get("round_robin"), options.get("batch")
    if rr is None:
        return "batch"
    if bt is None or rr.feasible:
        return "round_robin"
    return "batch" if bt.slack_s > rr.slack_s else "round_robin"


def analyze(latency: Mapping[int, LatencyStats], n_cameras: int, cfg: RateConfig, mode: str = "strict",
            input_wh: tuple[int, int] | None = None) -> PlanAnalysis:
    """Feasibility of each measurable plan for ``n_cameras`` (see the module doc).

    ``latency[1]`` (batch 1) gives the round-robin plan, ``latency[n_cameras]`` the batch plan.
    ``auto``: :func:`_auto_plan` (round robin whenever it is feasible, else batch if it has more
    slack); with none feasible, the one with the least deficit.
    """
    if n_cameras < 1:
        raise ValueError("the scheduler needs at least one camera")
    if mode not in ("strict", "best-effort"):
        raise ValueError(f"mode must be 'strict' or 'best-effort', got {mode!r}")
    T = cfg.sched_period_s
    budget = T * (1.0 - cfg.margin)
    overhead = cfg.overhead_ms / 1000.0
    options: dict[str, PlanOption] = {}
    if 1 in latency:
        lat = latency[1]
        busy = n_cameras * (lat.bound + overhead)
        options["round_robin"] = PlanOption("round_robin", n_cameras, 1, lat, overhead, busy, budget, busy <= budget)
    if n_cameras > 1 and n_cameras in latency:
        lat = latency[n_cameras]
        busy = lat.bound + n_cameras * overhead
        options["batch"] = PlanOption("batch", 1, n_cameras, lat, n_cameras * overhead, busy, budget, busy <= budget)
    if not options:
        raise ValueError(f"no latency measured for batch 1 or batch {n_cameras}")
    if cfg.plan != "auto":
        if cfg.plan not in options:
            raise ValueError(f"plan {cfg.plan!r} was not measured (measured: {', '.join(options)})")
        chosen = cfg.plan
    else:
        chosen = _auto_plan(options)
    opt = options[chosen]
    advice = [] if opt.feasible else _advice(n_cameras, cfg, opt, input_wh)
    return PlanAnalysis(n_cameras, cfg.hz, cfg.period_s, T, cfg.margin, cfg.tolerance_s, mode, options, chosen,
                        opt.feasible, advice)
