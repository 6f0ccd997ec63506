"""edge.governor.RungGovernor: when the run steps down the ladder, on latencies given by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.governor import RungGovernor

ALLOWED = 0.030  # 30 ms per run


def feed(gov, latencies, t0=0.0):
    """Every switch the governor asks for, as (index of the run, rung)."""
    out = []
    for i, x in enumerate(latencies):
        r = gov.observe(x, t0 + 0.04 * i)
        if r is not None:
            out.append((i, r))
    return out


def test_latencies_within_the_allowed_time_never_step():
    gov = RungGovernor(["960x576", "640x384"], ALLOWED, window=25, strikes=2, probation=0)
    rng = np.random.default_rng(0)
    assert feed(gov, list(rng.uniform(0.010, 0.029, 1000))) == []
    assert gov.current == "960x576" and gov.steps == [] and not gov.exhausted


def test_one_outlier_per_block_is_not_a_slower_machine():
    # 24 runs of 20 ms and one of 200 ms per block: the block's p95 (linear interpolation over 25
    # runs: between the 23rd and 24th smallest) is 20 ms
    block = [0.020] * 24 + [0.200]
    gov = RungGovernor(["a", "b"], ALLOWED, window=25, strikes=2, probation=0)
    assert feed(gov, block * 20) == []


def test_a_slow_block_between_good_ones_clears_its_strike():
    gov = RungGovernor(["a", "b"], ALLOWED, window=25, strikes=2, probation=0)
    slow, good = [0.040] * 25, [0.020] * 25
    assert feed(gov, (slow + good) * 10) == []


def test_two_slow_blocks_in_a_row_step_to_the_next_rung_then_the_last():
    gov = RungGovernor(["1280x768", "960x576", "640x384"], ALLOWED, window=25, strikes=2, probation=0)
    lat = [0.020] * 30 + [0.045] * 50   # runs 30..79 slow: blocks end at runs 24, 49, 74 (index)
    switches = feed(gov, lat)
    # block 2 (runs 25-49) has 20 slow runs of 25: p95 45 ms, strike 1; block 3 (50-74): strike 2 -> step
    assert switches == [(74, "960x576")]
    st = gov.steps[0]
    assert (st.run, st.from_rung, st.to_rung) == (75, "1280x768", "960x576")
    assert st.p95_ms == pytest.approx(45.0) and st.allowed_ms == pytest.approx(30.0)
    assert st.t_s == pytest.approx(0.04 * 74)
    # still too slow on the next rung: the same test again, in blocks that begin at the step (the
    # first holds the 5 slow runs after it, 75-79, and the first 20 here)
    more = feed(gov, [0.035] * 50, t0=10.0)
    assert more == [(44, "640x384")] and gov.current == "640x384"
    # nowhere left: reported, never an index out of range
    assert feed(gov, [0.035] * 100) == [] and gov.exhausted
    d = gov.to_dict()
    assert d["running"] == "640x384" and [s["to"] for s in d["steps"]] == ["960x576", "640x384"]


def test_a_rung_s_first_blocks_step_on_one_strike():
    """Probation: the first blocks on a rung test the start-up measurement (or, below it, the
    assumption that the rung fits): one slow block there steps; after them, two in a row."""
    slow, good = [0.040] * 25, [0.020] * 25
    gov = RungGovernor(["1280x768", "960x576", "640x384"], ALLOWED, window=25, strikes=2, probation=4)
    assert feed(gov, slow) == [(24, "960x576")]
    assert gov.steps[0].probation is True and gov.to_dict()["steps"][0]["probation"] is True
    # the new rung is on probation too: 3 good blocks, then a slow 4th steps at once
    assert feed(gov, good * 3 + slow) == [(99, "640x384")]
    gov = RungGovernor(["a", "b"], ALLOWED, window=25, strikes=2, probation=4)
    # past probation (4 good blocks), a slow block between good ones is one strike, cleared again
    assert feed(gov, good * 4 + (slow + good) * 5) == []
    assert feed(gov, slow * 2) == [(49, "b")] and gov.steps[0].probation is False
    assert gov.to_dict()["probation"] == 4


def test_not_finite_latencies_are_not_judged():
    gov = RungGovernor(["a", "b"], ALLOWED, window=5, strikes=1, probation=0)
    assert feed(gov, [math.nan, math.inf] * 10) == []
    assert feed(gov, [0.050] * 5) == [(4, "b")]


@pytest.mark.parametrize("kw", [dict(rungs=[]), dict(allowed_s=0.0), dict(allowed_s=math.nan), dict(window=4),
                                dict(strikes=0), dict(probation=-1)])
def test_bad_settings_are_refused(kw):
    args = dict(rungs=["a"], allowed_s=ALLOWED) | kw
    with pytest.raises(ValueError):
        RungGovernor(**args)


def test_the_young_run_s_blocks_are_kept_for_the_summary_then_only_counted():
    gov = RungGovernor(["1280x768", "960x576"], ALLOWED, window=25, strikes=2, probation=0, keep_blocks=3)
    # block 1: 20 ms; blocks 2 and 3: 45 ms -> the step after block 3; block 4 on the lower rung
    feed(gov, [0.020] * 25 + [0.045] * 50 + [0.010] * 25 + [0.012] * 25)
    d = gov.to_dict()
    assert [(b["run"], b["p95_ms"], b["rung"]) for b in d["blocks"]] == [(25, 20.0, "1280x768"), (50, 45.0, "1280x768"),
                                                                          (75, 45.0, "1280x768")]
    assert d["blocks"][1]["t_s"] == pytest.approx(0.04 * 49)
    assert d["blocks_total"] == 5 and d["worst_block_p95_ms"] == pytest.approx(45.0)
    assert gov.current == "960x576"
