"""Statistics of timing samples: percentiles, median of repeats, spread, run-to-run comparison.

Everything here is plain Python on small lists (a benchmark has tens of samples, not millions),
so the definitions are explicit and testable against numpy:

* :func:`percentile` is the linear-interpolation percentile (numpy's default ``method="linear"``):
  the ``q``-th percentile of sorted ``x[0..n-1]`` sits at rank ``(n - 1) * q / 100``.
* :func:`summarize` gives the numbers the suite's tables print: p50/p90/p99, min, max, mean and
  the spread of the samples.
* :func:`spread` is the robust relative spread ``(p90 - p10) / p50``: on a shared machine a few
  samples are slow (another process got the core), so min/max say little and the inner 80 % of
  the samples is what is stable.
* :func:`median_of_repeats` is the median of per-repeat medians (one median per repeated block of
  runs), the figure a table should show when a measurement is repeated.
* :func:`compare_runs` compares two result sets key by key (the same row in two runs of the suite)
  and gives the relative differences, their median and the largest: the run-to-run spread the
  README states.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

__all__ = ["percentile", "percentiles", "summarize", "spread", "median_of_repeats", "compare_runs", "clean"]


def clean(samples: Iterable[float]) -> list[float]:
    """The finite samples as floats; ValueError if there are none."""
    out = []
    for s in samples:
        v = float(s)
        if math.isfinite(v):
            out.append(v)
    if not out:
        raise ValueError("no finite samples")
    return out


def percentile(samples: Iterable[float], q: float) -> float:
    """Linear-interpolation percentile, ``q`` in [0, 100] (numpy's default method)."""
    if not 0.0 <= float(q) <= 100.0:
        raise ValueError(f"percentile {q} is outside [0, 100]")
    x = sorted(clean(samples))
    rank = (len(x) - 1) * float(q) / 100.0
    lo = math.floor(rank)
    hi = min(lo + 1, len(x) - 1)
    frac = rank - lo
    return x[lo] + (x[hi] - x[lo]) * frac


def percentiles(samples: Iterable[float], qs: Sequence[float] = (50, 90, 99)) -> dict[str, float]:
    """``{"p50": ..., "p90": ..., "p99": ...}`` for the given ``qs``."""
    x = clean(samples)
    return {f"p{q:g}": percentile(x, q) for q in qs}


def spread(samples: Iterable[float]) -> float:
    """Relative spread ``(p90 - p10) / p50`` (0 for identical samples)."""
    x = clean(samples)
    med = percentile(x, 50)
    if med == 0:
        return 0.0 if percentile(x, 90) == percentile(x, 10) else math.inf
    return (percentile(x, 90) - percentile(x, 10)) / abs(med)


def median_of_repeats(repeats: Iterable[Iterable[float]]) -> float:
    """Median of the per-repeat medians (each repeat a block of samples)."""
    meds = [percentile(r, 50) for r in repeats]
    if not meds:
        raise ValueError("no repeats")
    return percentile(meds, 50)


def summarize(samples: Iterable[float]) -> dict:
    """p50, p90, p99, min, max, mean, spread and n of ``samples`` (all floats, same unit)."""
    x = clean(samples)
    return {
        **percentiles(x),
        "min": min(x),
        "max": max(x),
        "mean": sum(x) / len(x),
        "spread": spread(x),
        "n": len(x),
    }


def compare_runs(before: Mapping[str, float], after: Mapping[str, float]) -> dict:
    """Relative differences ``(after - before) / before`` on the keys both runs have.

    Returns ``{"n": keys compared, "median_abs": median |diff|, "max_abs": largest |diff|,
    "max_key": its key, "diffs": {key: diff}}``; ``n == 0`` (and None figures) when nothing matches.
    Keys whose value is missing, non-finite or not positive in either run are skipped.
    """
    diffs = {}
    for k, b in before.items():
        a = after.get(k)
        if a is None or b is None:
            continue
        a, b = float(a), float(b)
        if not (math.isfinite(a) and math.isfinite(b)) or b <= 0 or a <= 0:
            continue
        diffs[k] = (a - b) / b
    if not diffs:
        return {"n": 0, "median_abs": None, "max_abs": None, "max_key": None, "diffs": {}}
    absd = {k: abs(v) for k, v in diffs.items()}
    kmax = max(absd, key=absd.get)
    return {"n": len(diffs), "median_abs": percentile(absd.values(), 50), "max_abs": absd[kmax], "max_key": kmax,
            "diffs": diffs}
