"""bench.stats against numpy and hand-computed cases."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.stats import clean, compare_runs, median_of_repeats, percentile, percentiles, spread, summarize

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=1, max_size=60), st.floats(min_value=0, max_value=100))
def test_percentile_matches_numpy_linear(xs, q):
    ref = float(np.percentile(np.asarray(xs, np.float64), q))
    assert percentile(xs, q) == pytest.approx(ref, rel=1e-12, abs=1e-9)


def test_percentiles_hand_computed():
    # 1..11: rank (n-1) q / 100 -> p50 = 6, p90 = 10, p99 = 10.9
    p = percentiles(range(1, 12))
    assert p == {"p50": 6.0, "p90": 10.0, "p99": pytest.approx(10.9)}
    assert percentile([3.0], 99) == 3.0
    assert percentile([1, 2], 25) == 1.25


def test_spread_and_summary():
    xs = list(range(1, 12))
    assert spread(xs) == pytest.approx((10 - 2) / 6)
    assert spread([4.0, 4.0, 4.0]) == 0.0
    s = summarize([5.0, 1.0, 3.0])
    assert (s["p50"], s["min"], s["max"], s["mean"], s["n"]) == (3.0, 1.0, 5.0, 3.0, 3)


def test_median_of_repeats():
    assert median_of_repeats([[1, 2, 3], [10, 20, 30], [4, 5, 6]]) == 5.0
    assert median_of_repeats([[7.0]]) == 7.0


def test_non_finite_samples_are_ignored_and_empty_is_an_error():
    assert clean([1.0, math.nan, 2.0, math.inf]) == [1.0, 2.0]
    assert percentile([1.0, math.nan, 3.0], 50) == 2.0
    for bad in ([], [math.nan], [math.inf, -math.inf]):
        with pytest.raises(ValueError):
            percentile(bad, 50)
        with pytest.raises(ValueError):
            summarize(bad)
    with pytest.raises(ValueError):
        median_of_repeats([])


@pytest.mark.parametrize("q", [-1, 100.5, 1000])
def test_percentile_outside_range(q):
    with pytest.raises(ValueError):
        percentile([1, 2, 3], q)


def test_compare_runs_hand_computed():
    before = {"a": 10.0, "b": 20.0, "c": 0.0, "e": 5.0, "f": None}
    after = {"a": 11.0, "b": 17.0, "d": 5.0, "e": math.nan, "f": 3.0}
    r = compare_runs(before, after)
    assert r["n"] == 2
    assert r["diffs"] == {"a": pytest.approx(0.1), "b": pytest.approx(-0.15)}
    assert r["median_abs"] == pytest.approx(0.125)
    assert r["max_abs"] == pytest.approx(0.15) and r["max_key"] == "b"


def test_compare_runs_nothing_in_common():
    r = compare_runs({"a": 1.0}, {"b": 1.0})
    assert r["n"] == 0 and r["median_abs"] is None and r["max_key"] is None
