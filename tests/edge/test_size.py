"""Size score g_size: hand-computed boxes through pinhole (plain and distorted) and fisheye models."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.camera import FisheyeCamera, PinholeCamera
from edge.artifacts import ARTIFACTS, artifact
from edge.size import NO_RANGE_SCORE, box_metric_size, size_score

F = 1000.0
CAM = PinholeCamera(1280, 800, F, F, 639.5, 399.5, [0, 0, 0, 0, 0])  # optical axis at the continuous centre (640, 400)


def centred_box(width_m, height_m, d, f=F, cx=640.0, cy=400.0):
    """A box centred on the optical axis for an object width x height at range d (hand-computed:
    an edge ray at angle phi has x = f tan(phi), and tan(phi) = (w/2)/d for our range convention)."""
    hx, hy = f * width_m / (2 * d), f * height_m / (2 * d)
    return [cx - hx, cy - hy, cx + hx, cy + hy]


def test_metric_size_by_hand():
    w, h = box_metric_size([640 - 100, 400 - 50, 640 + 100, 400 + 50], 8.0, CAM)
    assert w == pytest.approx(2 * 8.0 * 100 / F, rel=1e-9) and h == pytest.approx(2 * 8.0 * 50 / F, rel=1e-9)
    assert all(math.isnan(v) for v in box_metric_size([0, 0, 10, 10], math.nan, CAM))


@pytest.mark.parametrize("name", [a.name for a in ARTIFACTS])
@pytest.mark.parametrize("d", [1.5, 5.0, 20.0])
def test_exact_class_size_scores_one(name, d):
    a, b, c = artifact(name).size_m
    assert size_score(name, centred_box(a, b, d), d, CAM) == pytest.approx(1.0)
    assert size_score(name, centred_box(b, a, d), d, CAM) == pytest.approx(1.0)  # orientation does not matter
    assert size_score(name, centred_box(b, c, d), d, CAM) == pytest.approx(1.0)  # seen end-on
    assert size_score(artifact(name).index, centred_box(a, b, d), d, CAM) == pytest.approx(1.0)


def test_noise_within_the_band_costs_nothing():
    a, b, _ = artifact("backpack").size_m
    for s in (0.8, 1.0, 1.15):
        assert size_score("backpack", centred_box(a * s, b * s, 6.0), 6.0, CAM) == pytest.approx(1.0)
    # a 20 % range error is the same as a 20 % size error
    assert size_score("backpack", centred_box(a, b, 6.0), 7.2, CAM) == pytest.approx(1.0)


@pytest.mark.parametrize("name", ["backpack", "helmet", "survivor", "drill"])
def test_three_times_too_big_or_small_scores_low(name):
    a, b, _ = artifact(name).size_m
    d = 5.0
    assert size_score(name, centred_box(3 * a, 3 * b, d), d, CAM) < 0.2
    assert size_score(name, centred_box(a / 3, b / 3, d), d, CAM) < 0.2
    assert size_score(name, centred_box(2 * a, 2 * b, d), d, CAM) > 0.5


def test_monotone_falloff():
    a, b, _ = artifact("survivor").size_m
    up = [size_score("survivor", centred_box(a * s, b * s, 4.0), 4.0, CAM) for s in np.linspace(1, 6, 40)]
    down = [size_score("survivor", centred_box(a / s, b / s, 4.0), 4.0, CAM) for s in np.linspace(1, 6, 40)]
    for seq in (up, down):
        assert all(x >= y - 1e-12 for x, y in zip(seq, seq[1:]))
        assert seq[0] == pytest.approx(1.0) and seq[-1] < 0.01


def test_classes_are_told_apart_by_size():
    a, b, _ = artifact("drill").size_m
    drill = centred_box(a, b, 5.0)
    assert size_score("drill", drill, 5.0, CAM) == pytest.approx(1.0)
    assert size_score("survivor", drill, 5.0, CAM) < 0.1
    a, b, _ = artifact("survivor").size_m
    assert size_score("drill", centred_box(a, b, 5.0), 5.0, CAM) < 0.1
    # Neighbouring sizes are only mildly penalized (the tolerance is for noisy range and boxes).
    a, b, _ = artifact("backpack").size_m
    assert 0.5 < size_score("survivor", centred_box(a, b, 5.0), 5.0, CAM) < 0.9


@pytest.mark.parametrize("rng_m", [math.nan, math.inf, 0.0, -3.0])
def test_no_range_is_neutral(rng_m):
    box = centred_box(0.45, 0.33, 5.0)
    assert size_score("backpack", box, rng_m, CAM) == NO_RANGE_SCORE == 1.0
    assert size_score("backpack", box, rng_m, CAM, no_range=0.5) == 0.5


def test_non_finite_box_is_neutral_and_unknown_label_raises():
    assert size_score("drill", [np.nan, 0, 10, 10], 3.0, CAM) == NO_RANGE_SCORE
    assert size_score("drill", [100, 100, 90, 120], 3.0, CAM) == NO_RANGE_SCORE  # inverted
    assert size_score("drill", [100, 100, 100, 120], 3.0, CAM) == 0.0  # zero width: no object is that thin
    with pytest.raises(KeyError):
        size_score("toaster", [0, 0, 10, 10], 3.0, CAM)
    with pytest.raises(KeyError):
        size_score(7, [0, 0, 10, 10], 3.0, CAM)


def test_truncated_box_keeps_only_the_upper_bound():
    a, b, c = artifact("survivor").size_m
    d = 3.0
    full = centred_box(a, b, d)
    # Cut at the left image border: only 30 % of the width is visible.
    cut = [0.0, full[1], 0.3 * (full[2] - full[0]), full[3]]
    # The same sliver in the middle of the image is too narrow for a survivor...
    mid = [600.0, full[1], 600.0 + cut[2], full[3]]
    assert size_score("survivor", mid, d, CAM) < 0.9
    # ...but at the border it may be a truncated survivor.
    assert size_score("survivor", cut, d, CAM) == pytest.approx(1.0)
    # Too big stays too big, truncated or not.
    assert size_score("drill", [0.0, 0.0, 1280.0, 800.0], d, CAM) < 0.01


@pytest.mark.parametrize("model", [
    PinholeCamera(1280, 800, 640.0, 640.0, 639.6, 401.1, [-0.0553, 0.0647, -0.00047, 0.00061, -0.0208]),
    PinholeCamera(1280, 800, 600.0, 610.0, 650.0, 390.0, [-0.25, 0.08, 0.001, -0.001, -0.01]),
    FisheyeCamera(1280, 800, 400.0, 400.0, 640.0, 400.0, [0.02, -0.01, 0.003, -0.001]),
])
@pytest.mark.parametrize("off_axis", [0.0, 0.5])
def test_distortion_is_undone(model, off_axis):
    """Project an object's edge midpoints through a distorted model; the score undoes the lens."""
    a, b, _ = artifact("backpack").size_m
    d = 4.0
    # Object centre direction, possibly off-axis; its edges are at +-a/2, +-b/2 perpendicular to it.
    centre = np.array([off_axis, -0.2 * off_axis, 1.0])
    centre /= np.linalg.norm(centre)
    right = np.cross([0.0, 1.0, 0.0], centre)
    right /= np.linalg.norm(right)
    down = np.cross(centre, right)
    # Edge midpoints at the range d from the camera along rays spanning the angular size.
    half_w, half_h = math.atan(a / (2 * d)), math.atan(b / (2 * d))
    pts = [d * (math.cos(t) * centre + math.sin(t) * axis) for t, axis in
           ((-half_w, right), (half_w, right), (-half_h, down), (half_h, down))]
    uv = model.project(np.array(pts)) + 0.5  # calib pixels -> continuous box frame
    cx, cy = uv[:, 0].mean(), uv[:, 1].mean()
    box = [uv[0, 0], uv[2, 1], uv[1, 0], uv[3, 1]]
    # The midpoints of this box's edges are (almost) the projected points: the metric size comes back.
    w, h = box_metric_size(box, d, model)
    assert w == pytest.approx(a, rel=0.03) and h == pytest.approx(b, rel=0.03)
    assert size_score("backpack", box, d, model) == pytest.approx(1.0)
    del cx, cy


@settings(max_examples=80, deadline=None)
@given(x1=st.floats(-100, 1300), y1=st.floats(-100, 900), w=st.floats(0, 1500), h=st.floats(0, 1000),
       d=st.floats(0.01, 200), k=st.integers(0, 6))
def test_always_in_unit_interval(x1, y1, w, h, d, k):
    s = size_score(k, [x1, y1, x1 + w, y1 + h], d, CAM)
    assert 0.0 <= s <= 1.0
