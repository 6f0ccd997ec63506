"""Stepping down the ladder while running, when the computer gets slower than it was at start.

The start-up plan (``edge.rateplan``) is a measurement of a few seconds; the run is hours on a robot
whose computer throttles when it gets hot, whose other processes come and go, or (a VM) whose host
gets busier. When the detector's own run time no longer fits the slot the plan gave it, every slot
starts later than the last, the gaps grow past the bar and stay there; the one thing the daemon can
do that keeps the guarantee is to run a cheaper graph. :class:`RungGovernor` watches the run
latency and says when, and to which of the lower rungs, to step:

- the *allowed* run time is what the plan's arithmetic allows one run: ``budget / runs per period -
  overhead`` (round robin: the period's budget over N cameras; the same numbers that made the plan
  feasible, so the rule at run time is the rule at start);
- the latencies of the last ``window`` runs are judged in non-overlapping blocks of ``window``
  runs: a block whose 95th percentile exceeds the allowed time is a *strike*, a block within it
  clears the strikes; ``strikes`` strikes in a row step down (one slow moment is not a slower
  machine: with the defaults it takes 2 x 25 runs, 2 s at 5 cameras x 5 Hz);
- except in a rung's first ``probation`` blocks (default 4: the first 4 s at 5 cameras x 5 Hz),
  where one strike steps: those blocks test the start-up measurement itself (taken in seconds,
  before the pipeline, the replay and the outputs ran beside it), or for a lower rung the
  assumption that it fits, and every block spent on a rung that does not fit costs deadlines;
- a step goes to the next lower rung; after a step the blocks start again, so a rung that is still
  too slow is left after the same test; from the lowest rung there is nowhere to go, and the
  governor says so once (the summary's ``step_down`` record and the deadline misses say the rest).

It never steps up again within a run: a throttled computer seldom recovers in minutes, and a
detector that flips between rungs would flip the accuracy the base sees with it. Pure logic over
the numbers it is given (no clock, no threads): the daemon calls :meth:`observe` after each run on
its inference thread and swaps the detector when it returns a rung.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["RungGovernor", "RungStep"]


@dataclass
class RungStep:
    """One step down: when (run index and the caller's time), from which rung to which, and the
    block's p95 against the allowed run time."""

    run: int
    t_s: float | None
    from_rung: str
    to_rung: str
    p95_ms: float
    allowed_ms: float
    probation: bool = False  # one strike in the rung's first blocks

    def to_dict(self) -> dict:
        return {"run": self.run, "t_s": None if self.t_s is None else round(self.t_s, 3), "from": self.from_rung,
                "to": self.to_rung, "p95_ms": round(self.p95_ms, 3), "allowed_ms": round(self.allowed_ms, 3),
                "probation": self.probation}


@dataclass
class RungGovernor:
    """See the module doc. ``rungs``: the names of the rung in use and of those below it, in the
    order to step (``rungs[0]`` is the one running); ``allowed_s``: one run's allowed time."""

    rungs: list[str]
    allowed_s: float
    window: int = 25
    strikes: int = 2
    probation: int = 4
    steps: list[RungStep] = field(default_factory=list)
    _block: list[float] = field(default_factory=list)
    _strikes: int = 0
    _runs: int = 0
    _at: int = 0
    _rung_blocks: int = 0  # blocks judged on the current rung
    exhausted: bool = False
    # every block's p95 while the run is young (how the run time settles after the start-up
    # measurement: summary.json's step_down.blocks), then only counted
    keep_blocks: int = 120
    blocks: list[tuple] = field(default_factory=list)
    n_blocks: int = 0
    worst_block_ms: float = 0.0

    def __post_init__(self):
        if not self.rungs:
            raise ValueError("the governor needs the rung in use")
        if not (self.allowed_s > 0 and math.isfinite(self.allowed_s)):
            raise ValueError(f"allowed run time must be a positive number of seconds, got {self.allowed_s}")
        if self.window < 5 or self.strikes < 1 or self.probation < 0:
            raise ValueError(f"window must be >= 5 runs, strikes >= 1 and probation >= 0 blocks (got {self.window}, "
                             f"{self.strikes}, {self.probation})")

    @property
    def current(self) -> str:
        return self.rungs[self._at]

    def observe(self, latency_s: float, t_s: float | None = None) -> str | None:
        """One run's latency (seconds). Returns the rung to switch to now, else None."""
        self._runs += 1
        if not math.isfinite(latency_s):
            return None
        self._block.append(float(latency_s))
        if len(self._block) < self.window:
            return None
        p95 = float(np.percentile(self._block, 95))
        self._block = []
        self.n_blocks += 1
        self.worst_block_ms = max(self.worst_block_ms, 1e3 * p95)
        if len(self.blocks) < self.keep_blocks:
            self.blocks.append((self._runs, None if t_s is None else round(t_s, 3), round(1e3 * p95, 3), self.current))
        self._rung_blocks += 1
        if p95 <= self.allowed_s:
            self._strikes = 0
            return None
        self._strikes += 1
        on_probation = self._rung_blocks <= self.probation
        if self._strikes < self.strikes and not on_probation:
            return None
        self._strikes = 0
        if self._at + 1 >= len(self.rungs):
            self.exhausted = True
            return None
        step = RungStep(self._runs, t_s, self.rungs[self._at], self.rungs[self._at + 1], 1e3 * p95, 1e3 * self.allowed_s,
                        on_probation)
        self._at += 1
        self._rung_blocks = 0
        self.steps.append(step)
        return self.current

    def to_dict(self) -> dict:
        return {"rungs": list(self.rungs), "running": self.current, "allowed_ms": round(1e3 * self.allowed_s, 3),
                "window": self.window, "strikes": self.strikes, "probation": self.probation, "steps": [s.to_dict() for s in self.steps],
                "exhausted": self.exhausted, "runs": self._runs,
                "blocks": [{"run": r, "t_s": t, "p95_ms": p, "rung": g} for r, t, p, g in self.blocks],
                "blocks_total": self.n_blocks, "worst_block_p95_ms": round(self.worst_block_ms, 3)}
