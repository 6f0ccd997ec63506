"""Frame windows: sharpest (ties: newest), take clears, ages out, bounded, out of order, threads, bad input."""

import math
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.sharpness import frame_stats
from edge.window import FrameWindow, WindowEntry


def img(k):
    return np.full((4, 4), k, np.uint8)


def test_best_is_sharpest_and_take_clears():
    w = FrameWindow(capacity=8, max_age_s=1.0)
    for seq, s in enumerate([3.0, 9.0, 1.0, 4.0]):
        assert w.push(img(seq), s, 100.0 + seq, 10.0 + 0.04 * seq, seq)
    best = w.best()
    assert isinstance(best, WindowEntry) and best.seq == 1 and best.sharpness == 9.0 and best.brightness == 101.0
    assert len(w) == 4  # best() keeps the window
    taken = w.take_best()
    assert taken.seq == 1 and len(w) == 0 and w.best() is None and w.take_best() is None
    st_ = w.stats()
    assert st_["taken"] == 1 and st_["consumed"] == 4 and st_["held"] == 0 and st_["pushed"] == 4


def test_ties_go_to_the_newest():
    w = FrameWindow(capacity=4, max_age_s=1.0)
    w.push(img(0), 5.0, 0, 1.00, 7)
    w.push(img(1), 5.0, 0, 1.08, 9)
    w.push(img(2), 5.0, 0, 1.04, 8)
    assert w.best().seq == 9
    w2 = FrameWindow(capacity=4, max_age_s=1.0)
    w2.push(img(0), 5.0, 0, 1.0, 3)
    w2.push(img(1), 5.0, 0, 1.0, 4)  # same stamp: the larger sequence number
    assert w2.best().seq == 4


def test_old_frames_age_out_relative_to_the_newest():
    w = FrameWindow(capacity=16, max_age_s=0.2)
    w.push(img(0), 100.0, 0, 0.00, 0)  # sharp but old
    w.push(img(1), 1.0, 0, 0.10, 1)
    assert w.best().seq == 0
    w.push(img(2), 2.0, 0, 0.25, 2)  # 0.00 is now older than 0.25 - 0.2
    assert w.best().seq == 2 and len(w) == 2
    assert w.stats()["aged"] == 1
    # A stopped camera: best(now=...) drops what is older than now - max_age.
    assert w.best(now=0.32).seq == 2 and len(w) == 1
    assert w.take_best(now=10.0) is None and len(w) == 0


def test_memory_is_bounded_and_slots_reused():
    w = FrameWindow(capacity=5, max_age_s=100.0)
    frames = [img(k % 250) for k in range(1000)]
    for k, f in enumerate(frames):
        w.push(f, float(k % 17), 0, 0.001 * k, k)
        assert len(w) <= 5
    held = w.frames()
    assert len(held) == 5 and [f.seq for f in held] == [995, 996, 997, 998, 999]  # the oldest is replaced
    assert len(w._slots) == 5
    assert w.stats()["evicted"] == 995


def test_out_of_order_within_max_age_is_kept():
    w = FrameWindow(capacity=4, max_age_s=0.5)
    w.push(img(0), 1.0, 0, 10.0, 0)
    assert w.push(img(1), 7.0, 0, 9.8, 1)  # late but within max_age: kept
    assert w.best().seq == 1
    assert not w.push(img(2), 9.0, 0, 9.3, 2)  # older than newest - max_age: rejected as late
    assert w.stats()["late"] == 1 and w.best().seq == 1
    # Full window: a frame older than everything held is the one dropped.
    w.push(img(3), 1.0, 0, 10.1, 3)
    w.push(img(4), 1.0, 0, 10.2, 4)
    assert len(w) == 4
    assert not w.push(img(5), 50.0, 0, 9.75, 5)
    assert [f.seq for f in w.frames()] == [1, 0, 3, 4]


def test_clock_jump_backwards_resets_after_a_run_of_late_frames():
    w = FrameWindow(capacity=4, max_age_s=0.5, reset_after=3)
    w.push(img(0), 1.0, 0, 1000.0, 0)
    assert not w.push(img(1), 1.0, 0, 1.00, 1)
    assert not w.push(img(2), 1.0, 0, 1.04, 2)
    assert w.push(img(3), 1.0, 0, 1.08, 3)  # third in a row: the clock restarted
    assert [f.seq for f in w.frames()] == [3] and w.stats()["clock_resets"] == 1
    assert w.push(img(4), 1.0, 0, 1.12, 4) and len(w) == 2


def test_future_frame_ages_everything_else_out():
    w = FrameWindow(capacity=4, max_age_s=0.5)
    w.push(img(0), 9.0, 0, 1.0, 0)
    w.push(img(1), 1.0, 0, 100.0, 1)
    assert [f.seq for f in w.frames()] == [1]


@pytest.mark.parametrize("args", [
    (math.nan, 0.0, 1.0, 0), (1.0, math.inf, 1.0, 0), (1.0, 0.0, math.nan, 0), (1.0, 0.0, "soon", 0), (1.0, 0.0, 1.0, None)])
def test_bad_values_are_counted_not_raised(args):
    w = FrameWindow()
    assert not w.push(img(0), *args)
    assert w.stats()["bad"] == 1 and len(w) == 0


def test_offer_scores_and_counts_bad_frames():
    rng = np.random.default_rng(0)
    w = FrameWindow(capacity=4, max_age_s=1.0)
    sharp = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    flat = np.full((60, 80, 3), 90, np.uint8)
    assert w.offer(sharp, 0.0, 0) and w.offer(flat, 0.04, 1)
    for bad in (None, np.zeros((60, 80), np.float32), np.zeros((2, 2), np.uint8), np.zeros((60, 80, 2), np.uint8)):
        assert not w.offer(bad, 0.08, 2)
    best = w.best()
    assert best.seq == 0 and best.image is sharp
    assert best.sharpness == frame_stats(sharp).sharpness and best.brightness == frame_stats(sharp).brightness
    s = w.stats()
    assert s["bad"] == 4 and s["bad_none"] == 1 and s["bad_dtype"] == 1 and s["bad_size"] == 1 and s["bad_shape"] == 1


@pytest.mark.parametrize("kw", [dict(capacity=0), dict(capacity=2.5), dict(max_age_s=0), dict(max_age_s=math.nan),
                                dict(reset_after=0)])
def test_constructor_rejects(kw):
    with pytest.raises(ValueError):
        FrameWindow(**kw)


def test_camera_thread_pushes_while_scheduler_takes():
    w = FrameWindow(capacity=6, max_age_s=0.3)
    n = 4000
    taken = []
    stop = threading.Event()

    def camera():
        for k in range(n):
            w.push(k, float((k * 7919) % 101), 0.0, 0.04 * k, k)
        stop.set()

    def scheduler():
        while not stop.is_set():
            f = w.take_best()
            if f is not None:
                taken.append(f)
        f = w.take_best()
        if f is not None:
            taken.append(f)

    threads = [threading.Thread(target=camera), threading.Thread(target=scheduler)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seqs = [f.seq for f in taken]
    assert len(set(seqs)) == len(seqs)  # no frame is handed out twice
    s = w.stats()
    assert s["pushed"] == n and s["held"] == 0
    # Every pushed frame was consumed, aged out or evicted: nothing leaks.
    assert s["consumed"] + s["aged"] + s["evicted"] == n


@settings(max_examples=60, deadline=None)
@given(events=st.lists(st.tuples(st.floats(0, 10), st.floats(0, 5), st.booleans()), min_size=1, max_size=60),
       capacity=st.integers(1, 6), max_age=st.floats(0.05, 3.0))
def test_against_a_simple_model(events, capacity, max_age):
    """Property: whatever the order, the window holds at most `capacity` frames, none older than the
    newest stamp minus max_age, and best() is the max by (sharpness, stamp, seq) of what it holds."""
    w = FrameWindow(capacity=capacity, max_age_s=max_age, reset_after=10**9)
    newest = -math.inf
    for seq, (stamp, sharp, take) in enumerate(events):
        w.push(None, sharp, 0.0, stamp, seq)
        newest = max(newest, stamp)
        held = w.frames()
        assert len(held) <= capacity
        assert all(f.stamp >= newest - max_age for f in held)
        b = w.take_best() if take else w.best()
        if held:
            assert (b.sharpness, b.stamp, b.seq) == max((f.sharpness, f.stamp, f.seq) for f in held)
        else:
            assert b is None
        if take:
            assert len(w) == 0
