"""edge.color (f2): against a float64 numpy HSV reference and hand-computed boxes; bad input."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from edge.artifacts import ARTIFACTS, BY_NAME
from edge.color import ColorFilter, ColorFilterConfig, shrunk_pixel_box

RED = (0, 0, 255)  # BGR
GRAY = (128, 128, 128)
FE = BY_NAME["fire_extinguisher"].index  # red mask, beta 3


def ref_hsv(bgr: np.ndarray) -> np.ndarray:
    """OpenCV's 8-bit BGR->HSV in float64 numpy (H = hue/2 in 0..179, S, V in 0..255)."""
    x = bgr.astype(np.float64)
    b, g, r = x[..., 0], x[..., 1], x[..., 2]
    v = np.max(x, axis=-1)
    mn = np.min(x, axis=-1)
    diff = v - mn
    s = np.where(v > 0, diff * 255.0 / np.where(v > 0, v, 1), 0.0)
    d = np.where(diff > 0, diff, 1)
    h = np.where(v == r, 60 * (g - b) / d, np.where(v == g, 120 + 60 * (b - r) / d, 240 + 60 * (r - g) / d))
    h = np.where(diff > 0, h, 0.0)
    h = np.where(h < 0, h + 360, h)
    H = np.floor(h / 2 + 0.5)
    H = np.where(H >= 180, H - 180, H)
    return np.stack([H, np.floor(s + 0.5), v], axis=-1)


def ref_fraction(image, box, ranges, shrink):
    """Reference p: pixel centres (j + 0.5) inside the shrunk box, float64 mask from ref_hsv."""
    H, W = image.shape[:2]
    x1, y1, x2, y2 = box
    w, h = x2 - x1, y2 - y1
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    inside = (jj >= x1 + shrink * w) & (jj < x2 - shrink * w) & (ii >= y1 + shrink * h) & (ii < y2 - shrink * h)
    hsv = ref_hsv(image)
    m = np.zeros((H, W), bool)
    for lo, hi in ranges:
        if lo[0] <= hi[0]:
            hm = (hsv[..., 0] >= lo[0]) & (hsv[..., 0] <= hi[0])
        else:
            hm = (hsv[..., 0] >= lo[0]) | (hsv[..., 0] <= hi[0])
        m |= hm & (hsv[..., 1] >= lo[1]) & (hsv[..., 1] <= hi[1]) & (hsv[..., 2] >= lo[2]) & (hsv[..., 2] <= hi[2])
    return float(m[inside].mean())


def test_reference_hsv_matches_opencv_on_primaries():
    import cv2

    img = np.array([[RED, (0, 255, 0), (255, 0, 0), GRAY, (0, 128, 255), (255, 255, 0)]], np.uint8)
    np.testing.assert_array_equal(ref_hsv(img), cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(float))


def test_hand_cases_half_and_quarter():
    img = np.zeros((100, 100, 3), np.uint8)
    img[:] = GRAY
    img[:, :50] = RED
    f = ColorFilter(ColorFilterConfig(shrink=0.0))
    assert f.fraction(img, (0, 0, 100, 100), FE) == pytest.approx(0.5)
    assert f.score(img, (0, 0, 100, 100), FE) == 1.0  # min(3 * 0.5, 1)
    # box over x 25..125 (clipped at 100): red columns 25..49 of the 75 in the image
    assert f.fraction(img, (25, 0, 125, 100), FE) == pytest.approx(25 / 75)
    img[:, :] = GRAY
    img[:50, :50] = RED
    assert f.fraction(img, (0, 0, 100, 100), FE) == pytest.approx(0.25)
    assert f.score(img, (0, 0, 100, 100), FE) == pytest.approx(0.75)
    # a helmet (white mask) in the all-red quarter scores 0; the mid-gray (V 128, S 0) counts as white
    assert f.score(img, (0, 0, 50, 50), BY_NAME["helmet"].index) == 0.0
    assert f.fraction(img, (0, 0, 100, 100), BY_NAME["helmet"].index) == pytest.approx(0.75)


def test_shrink_margin_excludes_the_border():
    img = np.zeros((100, 100, 3), np.uint8)
    img[:] = RED
    img[10:90, 10:90] = GRAY  # a 10-px red frame around a gray centre
    assert ColorFilter(ColorFilterConfig(shrink=0.1)).fraction(img, (0, 0, 100, 100), FE) == 0.0
    assert ColorFilter(ColorFilterConfig(shrink=0.0)).fraction(img, (0, 0, 100, 100), FE) == pytest.approx(0.36)
    assert shrunk_pixel_box((0, 0, 100, 100), 0.1, 100, 100) == (10, 10, 90, 90)
    # a sub-pixel box keeps the pixel under its centre
    assert shrunk_pixel_box((10.2, 20.2, 10.6, 20.4), 0.1, 100, 100) == (10, 20, 11, 21)


@pytest.mark.parametrize("seed", range(4))
def test_random_images_match_the_float64_reference(seed):
    rng = np.random.default_rng(seed)
    # smooth-ish colour fields so that every mask gets hits and misses
    small = rng.integers(0, 256, size=(12, 16, 3), dtype=np.uint8)
    import cv2

    img = cv2.resize(small, (160, 120), interpolation=cv2.INTER_LINEAR)
    img = np.clip(img.astype(int) + rng.integers(-20, 21, size=img.shape), 0, 255).astype(np.uint8)
    cfg = ColorFilterConfig(shrink=0.15)
    f = ColorFilter(cfg)
    for a in ARTIFACTS:
        for _ in range(5):
            x1, y1 = rng.uniform(-10, 140), rng.uniform(-10, 100)
            box = (x1, y1, x1 + rng.uniform(4, 80), y1 + rng.uniform(4, 60))
            if shrunk_pixel_box(box, 0.15, 160, 120) is None:
                continue
            ranges = [(lo, hi) for lo, hi in cfg.classes[a.name].hsv_ranges]
            # the reference counts over the unclipped box; clip it the same way for the comparison
            bx = (max(box[0], 0), max(box[1], 0), min(box[2], 160), min(box[3], 120))
            pb = shrunk_pixel_box(box, 0.15, 160, 120)
            sub = img[pb[1]:pb[3], pb[0]:pb[2]]
            p_ref = ref_fraction(sub, (0, 0, sub.shape[1], sub.shape[0]), ranges, 0.0)
            p = f.fraction(img, box, a.index)
            assert abs(p - p_ref) <= 0.01, (a.name, box, bx, p, p_ref)
            assert f.score(img, box, a.index) == pytest.approx(min(a.beta * p, 1.0))


def test_reference_box_geometry_matches():
    # the float64 reference's own pixel selection (centres inside the shrunk box) on a whole image
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    f = ColorFilter(ColorFilterConfig(shrink=0.2))
    ranges = [((0, 0, 0), (179, 255, 127))]  # V <= 127: about half the pixels
    cfg = ColorFilterConfig(shrink=0.2, classes={"cube": {"hsv_ranges": ranges, "beta": 2.0}})
    f = ColorFilter(cfg)
    for box in [(3.3, 4.7, 51.2, 40.9), (0, 0, 80, 60), (10.5, 10.5, 20.5, 30.5)]:
        p_ref = ref_fraction(img, box, ranges, 0.2)
        assert f.fraction(img, box, BY_NAME["cube"].index) == pytest.approx(p_ref, abs=1e-12)


def test_hue_wraparound_range():
    cfg = ColorFilterConfig(shrink=0.0, classes={"cube": {"hsv_ranges": [((170, 50, 50), (10, 255, 255))], "beta": 1.0}})
    f = ColorFilter(cfg)
    import cv2

    hsv = np.array([[[175, 200, 200], [5, 200, 200], [90, 200, 200], [12, 200, 200]]], np.uint8)
    img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    got = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)[0, :, 0]
    expect = np.mean([(h >= 170 or h <= 10) for h in got])
    assert f.fraction(img, (0, 0, 4, 1), BY_NAME["cube"].index) == pytest.approx(expect)
    assert expect == pytest.approx(0.5)


def test_large_box_is_subsampled_accurately():
    img = np.zeros((800, 1280, 3), np.uint8)
    img[:] = GRAY
    img[:, :640] = RED
    f = ColorFilter(ColorFilterConfig(shrink=0.0, max_pixels=10_000))
    assert abs(f.fraction(img, (0, 0, 1280, 800), FE) - 0.5) < 0.01


def test_apply_keeps_by_confidence_times_color_score():
    img = np.zeros((100, 200, 3), np.uint8)
    img[:] = GRAY
    img[:, :100] = RED
    f = ColorFilter(ColorFilterConfig(shrink=0.0))
    boxes = [(0, 0, 100, 100), (100, 0, 200, 100), (80, 0, 120, 100), (80, 0, 120, 100)]
    classes = [FE, FE, FE, FE]
    # g_col: 1 (all red), 0 (gray), min(3 * 0.5, 1) = 1, and the same box with a lower score
    scores = [0.3, 0.9, 0.5, 0.2]
    t = np.full(len(ARTIFACTS), 0.25)
    res = f.apply(img, boxes, scores, classes, t)
    np.testing.assert_allclose(res.g_col, [1.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(res.p, [1.0, 0.0, 0.5, 0.5])
    assert res.keep.tolist() == [True, False, True, False]
    img[:, 80:95] = GRAY  # box 3 now has 5/40 red columns: p = 0.125, g = 0.375
    res = f.apply(img, boxes[2:3], [0.7], [FE], t)
    assert res.g_col[0] == pytest.approx(0.375)
    assert res.keep[0] == (0.7 * 0.375 >= 0.25)
    assert f.stats["kept"] == 3 and f.stats["dropped"] == 2


def test_disabled_filter_and_gray_images_pass_with_score_one():
    img = np.full((50, 50, 3), 128, np.uint8)
    res = ColorFilter(ColorFilterConfig(enabled=False)).apply(img, [(0, 0, 50, 50)], [0.5], [FE], [0.4] * 7)
    assert res.g_col[0] == 1.0 and res.keep[0]
    f = ColorFilter()
    gray = np.full((50, 50), 128, np.uint8)
    res = f.apply(gray, [(0, 0, 50, 50)], [0.5], [FE], [0.4] * 7)
    assert res.g_col[0] == 1.0 and math.isnan(res.p[0]) and f.stats["gray"] == 1


def test_bad_boxes_and_labels_are_counted_and_rejected():
    img = np.zeros((50, 50, 3), np.uint8)
    img[:] = RED
    f = ColorFilter()
    res = f.apply(img, [(np.nan, 0, 10, 10), (60, 60, 80, 80), (10, 10, 5, 20), (0, 0, 50, 50)], [0.9] * 4, [FE, FE, FE, 99], [0.1] * 7)
    assert res.keep.tolist() == [False, False, False, False]
    assert f.stats["bad_box"] == 3 and f.stats["bad_label"] == 1
    assert res.g_col[:3].tolist() == [0.0, 0.0, 0.0]
    empty = f.apply(img, np.zeros((0, 4)), [], [], [0.1] * 7)
    assert empty.keep.shape == (0,)


def test_config_overrides_and_validation():
    cfg = ColorFilterConfig(classes={"drill": {"hsv_ranges": [((0, 0, 0), (179, 255, 255))], "beta": 2.0}})
    assert cfg.classes["drill"].beta == 2.0
    assert cfg.classes["helmet"].beta == BY_NAME["helmet"].beta  # others keep their defaults
    assert set(cfg.classes) == set(BY_NAME)
    for bad in (
        {"classes": {"dril": {"hsv_ranges": [((0, 0, 0), (10, 255, 255))], "beta": 2}}},
        {"classes": {"drill": {"hsv_ranges": [((0, 200, 0), (10, 100, 255))], "beta": 2}}},
        {"classes": {"drill": {"hsv_ranges": [((0, 0, 0), (180, 255, 255))], "beta": 2}}},
        {"classes": {"drill": {"hsv_ranges": [], "beta": 2}}},
        {"classes": {"drill": {"hsv_ranges": [((0, 0, 0), (10, 255, 255))], "beta": 0}}},
        {"shrink": 0.5},
        {"bogus": 1},
    ):
        with pytest.raises(ValidationError):
            ColorFilterConfig(**bad)
