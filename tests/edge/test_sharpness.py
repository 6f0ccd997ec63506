"""Sharpness and brightness against OpenCV, the fast mode's ranking on real photographs, nogil, bad input."""

import sys
import threading

import cv2
import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge import sharpness as S
from edge.sharpness import frame_stats, laplacian_variance, luma, y_plane
from edge.types import FrameError


def reference(gray):
    return cv2.Laplacian(gray, cv2.CV_64F).var(), gray.mean()


def rel(a, b):
    return abs(a - b) / max(abs(b), 1e-300)


def textured(rng, h, w, c=3, sigma=1.0):
    img = rng.integers(0, 256, (h, w, c) if c > 1 else (h, w), dtype=np.uint8)
    return cv2.GaussianBlur(img, (0, 0), sigma) if sigma else img


# ---- luma: bit-exact with cvtColor over every colour ------------------------------------------
@pytest.mark.parametrize("layout,code", [("bgr", cv2.COLOR_BGR2GRAY), ("rgb", cv2.COLOR_RGB2GRAY)])
def test_luma_matches_cvtcolor_for_all_colours(layout, code):
    v = np.arange(256, dtype=np.uint8)
    a, b, c = np.meshgrid(v, v, v, indexing="ij")
    img = np.stack([a, b, c], axis=-1).reshape(4096, 4096, 3)
    assert np.array_equal(luma(img, layout), cv2.cvtColor(img, code))


@pytest.mark.parametrize("layout,code", [("bgra", cv2.COLOR_BGRA2GRAY), ("rgba", cv2.COLOR_RGBA2GRAY)])
def test_luma_four_channels(layout, code):
    img = np.random.default_rng(1).integers(0, 256, (64, 97, 4), dtype=np.uint8)
    assert np.array_equal(luma(img, layout), cv2.cvtColor(img, code))


# ---- full resolution equals cv2.Laplacian(CV_64F).var() ---------------------------------------
@pytest.mark.parametrize("shape", [(768, 1280), (800, 1280), (3, 3), (3, 17), (17, 3), (5, 2049), (4, 4100), (31, 2050)])
def test_full_mode_equals_opencv(shape):
    rng = np.random.default_rng(shape[0] * 7 + shape[1])
    img = textured(rng, *shape, sigma=1.2 if min(shape) > 8 else 0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    var_ref, mean_ref = reference(gray)
    s = frame_stats(img)
    assert rel(s.sharpness, var_ref) < 1e-9
    assert rel(s.brightness, mean_ref) < 1e-12
    assert laplacian_variance(img) == s.sharpness


@pytest.mark.parametrize("layout,code", [
    ("bgr", cv2.COLOR_BGR2GRAY), ("rgb", cv2.COLOR_RGB2GRAY), ("bgra", cv2.COLOR_BGRA2GRAY), ("rgba", cv2.COLOR_RGBA2GRAY)])
def test_layouts(layout, code):
    rng = np.random.default_rng(3)
    img = textured(rng, 120, 161, c=len(layout))
    var_ref, mean_ref = reference(cv2.cvtColor(img, code))
    s = frame_stats(img, layout)
    assert rel(s.sharpness, var_ref) < 1e-9 and rel(s.brightness, mean_ref) < 1e-12


def test_gray_y_and_single_channel_are_the_same():
    rng = np.random.default_rng(4)
    gray = textured(rng, 200, 333, c=1)
    var_ref, mean_ref = reference(gray)
    for image, layout in [(gray, "auto"), (gray, "gray"), (gray, "y"), (gray[:, :, None], "auto")]:
        s = frame_stats(image, layout)
        assert rel(s.sharpness, var_ref) < 1e-9 and rel(s.brightness, mean_ref) < 1e-12


def test_no_overflow_at_the_largest_laplacian():
    # A 0/255 checkerboard makes |L| = 1020 at every interior pixel: the int32 row sums must not wrap.
    h, w = 9, 4100
    board = ((np.add.outer(np.arange(h), np.arange(w)) % 2) * 255).astype(np.uint8)
    var_ref, mean_ref = reference(board)
    s = frame_stats(board)
    assert var_ref > 1e6
    assert rel(s.sharpness, var_ref) < 1e-12 and rel(s.brightness, mean_ref) < 1e-12
    img = np.repeat(board[:, :, None], 3, axis=2)
    assert rel(frame_stats(img).sharpness, var_ref) < 1e-12


def test_constant_image_has_zero_sharpness():
    s = frame_stats(np.full((50, 60, 3), 77, np.uint8))
    assert s.sharpness == 0.0 and s.brightness == 77.0


def test_non_contiguous_views():
    rng = np.random.default_rng(5)
    big = textured(rng, 300, 400)
    for view in (big[10:210, 30:330], big[::2, ::3], big[:, :, ::-1]):
        gray = cv2.cvtColor(np.ascontiguousarray(view), cv2.COLOR_BGR2GRAY)
        assert rel(frame_stats(view).sharpness, reference(gray)[0]) < 1e-9


@settings(max_examples=40, deadline=None)
@given(h=st.integers(3, 40), w=st.integers(3, 40), seed=st.integers(0, 2**31 - 1), color=st.booleans())
def test_random_small_images(h, w, seed, color):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h, w, 3) if color else (h, w), dtype=np.uint8)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if color else img
    var_ref, mean_ref = reference(gray)
    s = frame_stats(img)
    assert abs(s.sharpness - var_ref) <= 1e-9 * max(var_ref, 1.0)
    assert abs(s.brightness - mean_ref) <= 1e-12 * max(mean_ref, 1.0)


def test_fast_mode_samples_bands_of_rows():
    # The fast mode is the full-resolution Laplacian on rows 1+16m .. 8+16m (interior only).
    rng = np.random.default_rng(6)
    img = textured(rng, 333, 257)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    lap = cv2.Laplacian(gray, cv2.CV_64F)
    rows = [i for s in range(1, 332, 16) for i in range(s, min(s + 8, 332))]
    s = frame_stats(img, mode="fast")
    assert rel(s.sharpness, lap[rows].var()) < 1e-9
    assert rel(s.brightness, gray[rows].mean()) < 1e-12
    assert rel(frame_stats(img, mode=(1, 1)).sharpness, lap[1:-1].var()) < 1e-9



@pytest.mark.parametrize("shape", [(40, 3), (37, 2049), (21, 2050), (9, 4100)])
@pytest.mark.parametrize("mode", [(1, 1), (2, 3), (3, 5), (8, 16)])
@pytest.mark.parametrize("color", [False, True])
def test_row_samples_equal_opencv_rows(shape, mode, color):
    # The interior Laplacian sum comes from row sums (it telescopes); every sample of rows and
    # every width across the 2048-pixel segments must still give OpenCV's numbers.
    rng = np.random.default_rng(shape[1] + 7 * mode[0] + mode[1])
    img = rng.integers(0, 256, (*shape, 3) if color else shape, dtype=np.uint8)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if color else img
    lap = cv2.Laplacian(gray, cv2.CV_64F)
    band, period = mode
    h = shape[0]
    rows = [i for s in range(1, h - 1, period) for i in range(s, min(s + band, h - 1))]
    got = frame_stats(img, mode=mode)
    assert rel(got.sharpness, lap[rows].var()) < 1e-9
    assert rel(got.brightness, gray[rows].mean()) < 1e-12

# ---- YUV ------------------------------------------------------------------------------------
def test_y_planes():
    rng = np.random.default_rng(7)
    h, w = 48, 64
    y = textured(rng, h, w, c=1)
    chroma = rng.integers(0, 256, h * w // 2, dtype=np.uint8)
    planar = np.concatenate([y.ravel(), chroma])
    for fmt in ("nv12", "nv21", "i420", "yv12"):
        plane = y_plane(planar, w, h, fmt)
        assert np.array_equal(plane, y) and np.shares_memory(plane, planar)
        assert frame_stats(plane, "y") == frame_stats(y)
    packed_yuyv = np.stack([y, rng.integers(0, 256, (h, w), dtype=np.uint8)], axis=-1)
    packed_uyvy = packed_yuyv[:, :, ::-1].copy()
    assert np.array_equal(y_plane(packed_yuyv, w, h, "yuyv"), y)
    assert np.array_equal(y_plane(packed_uyvy.reshape(-1), w, h, "uyvy"), y)
    assert frame_stats(y_plane(packed_yuyv, w, h, "yuyv")) == frame_stats(y)
    # NV12 as OpenCV's VideoCapture delivers it: a (H*3/2, W) array.
    assert np.array_equal(y_plane(planar.reshape(h * 3 // 2, w), w, h), y)


@pytest.mark.parametrize("args", [
    (np.zeros(100, np.uint8), 8, 8, "nv12"), (np.zeros(96, np.uint8), 8, 8, "yuv444"),
    (np.zeros(96, np.float32), 8, 8, "nv12"), (None, 8, 8, "nv12"), (np.zeros(96, np.uint8), 7, 8, "i420"),
    (np.zeros(10, np.uint8), 8, 8, "yuyv"), (np.zeros(96, np.uint8), 0, 8, "nv12")])
def test_y_plane_rejects(args):
    with pytest.raises(FrameError) as err:
        y_plane(*args)
    assert err.value.reason == "yuv"


# ---- bad input --------------------------------------------------------------------------------
@pytest.mark.parametrize("image,layout,reason", [
    (None, "auto", "none"),
    ([[1, 2, 3]] * 3, "auto", "type"),
    (np.zeros((10, 10), np.float32), "auto", "dtype"),
    (np.zeros((10, 10), np.uint16), "auto", "dtype"),
    (np.zeros((10,), np.uint8), "auto", "shape"),
    (np.zeros((2, 10, 10, 3), np.uint8), "auto", "shape"),
    (np.zeros((10, 10, 2), np.uint8), "auto", "shape"),
    (np.zeros((10, 10, 5), np.uint8), "auto", "shape"),
    (np.zeros((10, 10, 3), np.uint8), "gray", "layout"),
    (np.zeros((10, 10), np.uint8), "bgr", "layout"),
    (np.zeros((10, 10, 3), np.uint8), "hsv", "layout"),
    (np.zeros((2, 10), np.uint8), "auto", "size"),
    (np.zeros((10, 2, 3), np.uint8), "auto", "size"),
    (np.zeros((0, 0), np.uint8), "auto", "size"),
    (np.zeros((0, 10, 3), np.uint8), "auto", "size"),
])
def test_bad_frames_raise_badframe_with_a_reason(image, layout, reason):
    with pytest.raises(FrameError) as err:
        frame_stats(image, layout)
    assert err.value.reason == reason
    assert isinstance(err.value, ValueError) and "\n" not in str(err.value)


@pytest.mark.parametrize("mode", ["half", (0, 4), (5, 4), 2, (1.5, 4)])
def test_bad_mode(mode):
    with pytest.raises(ValueError):
        frame_stats(np.zeros((10, 10), np.uint8), mode=mode)


# ---- nogil: camera threads score frames while others run --------------------------------------
def _partial_output_seen(kernel, src, width, out):
    """Run ``kernel`` (which fills ``out`` row by row) on another thread; True if this thread saw
    ``out`` half written, i.e. ran Python code while the kernel was in the middle of its work.
    A kernel that holds the GIL can never be seen half way. No clocks involved."""
    out[:] = -1
    state = {"done": False}

    def worker():
        kernel(src, width, 3, S._CB, S._CG, S._CR, out)
        state["done"] = True

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-4)
    try:
        t = threading.Thread(target=worker)
        t.start()
        partial = False
        while not state["done"]:
            if out[0, 0] != -1 and out[-1, -1] == -1:
                partial = True
        t.join()
    finally:
        sys.setswitchinterval(old)
    assert out[-1, -1] != -1
    return partial


def test_kernels_release_the_gil():
    h, w = 3000, 6000
    src = textured(np.random.default_rng(8), h, w, sigma=0).reshape(h, w * 3)
    out = np.empty((h, w), np.int16)
    with_gil = numba.njit(nogil=False)(S._luma_rows.py_func)
    with_gil(src[:4], w, 3, S._CB, S._CG, S._CR, out[:4])  # compile first
    S._luma_rows(src[:4], w, 3, S._CB, S._CG, S._CR, out[:4])
    assert not any(_partial_output_seen(with_gil, src, w, out) for _ in range(2))  # the control
    assert any(_partial_output_seen(S._luma_rows, src, w, out) for _ in range(5))
    # The scoring kernels share the luma code and carry the same flag.
    for kernel in (S._stats_gray, S._stats_bgr, S._stats_rgb, S._stats_bgra, S._stats_rgba, S._luma_rows):
        assert kernel.targetoptions.get("nogil") is True


def test_two_threads_score_concurrently_with_serial_results():
    rng = np.random.default_rng(9)
    frames = [textured(rng, 400, 640, sigma=s) for s in (0.5, 1.0, 2.0, 3.0)]
    serial = [frame_stats(f) for f in frames]
    results = {}

    def work(k):
        results[k] = [frame_stats(f) for f in frames for _ in range(5)][::5]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results[0] == serial and results[1] == serial


# ---- the fast mode ranks real photographs like the full mode ----------------------------------
def _photographs():
    import matplotlib.cbook as cbook
    import skimage.data as data

    photos = []
    for name in ("astronaut", "coffee", "chelsea", "rocket", "camera", "brick", "grass", "gravel",
                 "moon", "coins", "hubble_deep_field", "immunohistochemistry", "clock", "page", "text"):
        im = getattr(data, name)()
        photos.append(np.ascontiguousarray(cv2.cvtColor(im[..., :3], cv2.COLOR_RGB2BGR) if im.ndim == 3 else im))
    photos.append(cv2.imread(str(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False))))
    return photos


def _motion_kernel(length, angle):
    k = np.zeros((length, length), np.float32)
    k[length // 2, :] = 1
    M = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle, 1.0)
    k = cv2.warpAffine(k, M, (length, length))
    return k / k.sum()


def _disk_kernel(r):
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    k = (x * x + y * y <= r * r + 0.5).astype(np.float32)
    return k / k.sum()


def _blurred_variants(photo, rng):
    kernels = [None] + [_motion_kernel(n, a) for n in (3, 5, 9, 15, 25) for a in (0, 30, 90, 135)]
    kernels += [_disk_kernel(r) for r in (1, 2, 3, 5, 8)]
    for k in kernels:
        b = photo if k is None else cv2.filter2D(photo, -1, k, borderType=cv2.BORDER_REFLECT_101)
        yield b
        yield np.clip(b + rng.normal(0, 3.0, b.shape), 0, 255).astype(np.uint8)  # sensor noise


def test_fast_mode_ranks_blurred_photographs_like_full_resolution():
    from scipy.stats import spearmanr

    rng = np.random.default_rng(0)
    full_all, fast_all, half_all, per_photo, per_photo_half = [], [], [], [], []
    for photo in _photographs():
        full, fast, half = [], [], []
        for img in _blurred_variants(photo, rng):
            full.append(frame_stats(img).sharpness)
            fast.append(frame_stats(img, mode="fast").sharpness)
            g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            small = cv2.resize(g, (g.shape[1] // 2, g.shape[0] // 2), interpolation=cv2.INTER_AREA)
            half.append(frame_stats(small).sharpness)
        per_photo.append(spearmanr(full, fast)[0])
        per_photo_half.append(spearmanr(full, half)[0])
        full_all += full
        fast_all += fast
        half_all += half
    assert len(per_photo) == 16 and len(full_all) == 16 * 52
    assert min(per_photo) >= 0.99, per_photo
    assert spearmanr(full_all, fast_all)[0] >= 0.99
    # Half resolution is no such cheap mode (the module doc says so): it reorders blurs.
    assert min(per_photo_half) < 0.9
