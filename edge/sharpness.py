"""Frame sharpness (variance of the Laplacian of the luma) and brightness (mean luma), in one pass.

The image selector of the paper ranks every camera frame by the variance of its 3x3 Laplacian
and infers only the sharpest frame of each camera's window; the comms filter keeps the
brightest frame too. Both numbers come out of one numba pass over the image, row by row, that
reads each pixel once:

* luma exactly as ``cv2.cvtColor(..., COLOR_BGR2GRAY)`` computes it for uint8 (OpenCV's
  fixed point: ``Y = (3735 B + 19235 G + 9798 R + 16384) >> 15``), one row at a time into a
  three-row ring, with the row's sum;
* the Laplacian with OpenCV's ``ksize=1`` kernel ``[0 1 0; 1 -4 1; 0 1 0]`` and
  ``BORDER_REFLECT_101`` (``cv2.Laplacian``'s default), in int16, and its sum of squares in int32
  per row segment (at most 2048 pixels, so no overflow) and int64 per frame; its sum telescopes
  to the row sums and the end pixels, so the variance is exact integer arithmetic until one
  final division.

The two loops are separate on purpose: fused, the mix of 32-bit luma and 16-bit Laplacian
lanes halves the vector width, and a second reduction next to the sum of squares keeps LLVM
from using pmaddwd for it (measured on an AVX2 Zen 2: fast mode 1.35x faster apart, same
results bit for bit; docs/hotpath.md).

``mode="full"`` equals ``cv2.Laplacian(gray, cv2.CV_64F).var()`` to float64 rounding (about
1e-15 relative) and the mean equals ``gray.mean()``. ``mode="fast"`` is the cheap mode: the same
full-resolution Laplacian evaluated on bands of 8 consecutive rows out of every 16 (interior rows
only; 10 luma rows are computed per band), so it costs a bit more than half. It estimates the
same statistic from a subsample of rows (no rescaling: its values are comparable with the full
mode's); tests/edge/test_sharpness.py checks that it ranks real photographs blurred by motion and
defocus kernels plus noise like the full mode (Spearman >= 0.99 per photograph and pooled).
Evaluating the Laplacian on a half-resolution image is *not* such a mode: it ranks the same
photographs with a Spearman coefficient as low as 0.6.

The kernels are ``nogil``: camera threads score frames while inference runs.

Accepted images (all uint8, any size >= 3x3): ``gray``/``y`` (H, W) or (H, W, 1); ``bgr``/``rgb``
(H, W, 3); ``bgra``/``rgba`` (H, W, 4). ``layout="auto"`` takes 2-D as gray, 3 channels as BGR
and 4 as BGRA (OpenCV's convention). C-contiguous buffers are read in place; other strides are
copied first. YUV buffers: :func:`y_plane` returns the Y plane of NV12, NV21, I420, YV12 (a
view) and YUYV, UYVY (a strided view, copied when scored). Anything else raises
:class:`FrameError` (a ``ValueError``) with a one-line reason, which the frame window counts.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from edge.types import FrameError

__all__ = [
    "FrameStats",
    "LAYOUTS",
    "MODES",
    "frame_stats",
    "laplacian_variance",
    "luma",
    "y_plane",
]

# OpenCV's fixed-point BGR->gray coefficients for 8-bit images (shift 15, round half up):
# verified over all 2**24 colours against cv2.cvtColor in the tests.
_CB, _CG, _CR = 3735, 19235, 9798
_SHIFT_ROUND = 16384
# Row segments of at most this many pixels keep int32 sums exact: 2048 * (4*255)**2 < 2**31.
_SEG = 2048

LAYOUTS = ("auto", "bgr", "rgb", "bgra", "rgba", "gray", "y")
_CHANNELS = {"bgr": 3, "rgb": 3, "bgra": 4, "rgba": 4, "gray": 1, "y": 1}


class FrameStats(NamedTuple):
    sharpness: float  # variance of the 3x3 Laplacian of the luma
    brightness: float  # mean luma, 0..255


i16 = np.int16
i32 = np.int32


@numba.njit(nogil=True, cache=True, inline="always")
def _luma_px(p0, p1, p2, w0, w1, w2):
    return i16(i32(i32(i32(p0) * w0) + i32(i32(p1) * w1) + i32(i32(i32(p2) * w2) + i32(_SHIFT_ROUND))) >> 15)


@numba.njit(nogil=True, cache=True, inline="always")
def _luma_row(src, row, out, width, nch, w0, w1, w2):
    """The luma of one image row into out (int16); returns the row's sum (a loop of its own: a
    reduction beside the luma products narrows their vectors)."""
    fr = src[row]
    step = np.uint64(nch)  # unsigned indices: no wrap-around checks, so LLVM vectorizes
    for j in range(width):
        k = np.uint64(j) * step
        out[j] = _luma_px(fr[k], fr[k + np.uint64(1)], fr[k + np.uint64(2)], w0, w1, w2)
    return _row_sum(out, width)


@numba.njit(nogil=True, cache=True, inline="always")
def _row_sum(row, width):
    """Sum of a luma row (uint8 or int16), int32 per segment."""
    total = np.int64(0)
    for j0 in range(0, width, _SEG):
        part = i32(0)
        for j in range(np.uint64(j0), np.uint64(min(j0 + _SEG, width))):
            part = i32(part + i32(row[j]))
        total += part
    return total


@numba.njit(nogil=True, cache=True, inline="always")
def _lap_row(up, cur, dn, ru, rc, rd, width, acc):
    """Accumulate the Laplacian sum, sum of squares and luma sum of one row into acc (int64[3]).

    ru, rc, rd: the sums of the rows up, cur and dn. The interior Laplacian telescopes:
    sum_j (up_j + dn_j + c_(j-1) + c_(j+1) - 4 c_j) over j = 1..W-2 is ru + rd - 2 rc less the
    end terms below, so the loop accumulates only the squares: alone in its loop, the int16
    products of that reduction become pmaddwd (16 lanes on AVX2) instead of 32-bit multiplies."""
    last = width - 1
    acc[0] += (ru + rd - 2 * rc - np.int64(up[0]) - np.int64(up[last]) - np.int64(dn[0]) - np.int64(dn[last])
               + 3 * (np.int64(cur[0]) + np.int64(cur[last])) - np.int64(cur[1]) - np.int64(cur[last - 1]))
    acc[2] += rc
    # Interior squares, in segments short enough for exact int32 sums. Slices make every index
    # provably non-negative, which lets LLVM vectorize (no wrap-around checks).
    for j0 in range(1, width - 1, _SEG):
        j1 = min(j0 + _SEG, width - 1)
        u = up[j0:j1]
        d = dn[j0:j1]
        cl = cur[j0 - 1 : j1 - 1]
        cc = cur[j0:j1]
        cr = cur[j0 + 1 : j1 + 1]
        ss = i32(0)
        for k in range(j1 - j0):
            lap = i16(i16(i16(u[k] + d[k]) + i16(cl[k] + cr[k])) - i16(cc[k] * i16(4)))
            ss = i32(ss + i32(i32(lap) * i32(lap)))
        acc[1] += ss
    # Border columns, BORDER_REFLECT_101: column -1 is column 1, column W is column W-2.
    lap0 = np.int64(up[0]) + np.int64(dn[0]) + 2 * np.int64(cur[1]) - 4 * np.int64(cur[0])
    lap1 = np.int64(up[last]) + np.int64(dn[last]) + 2 * np.int64(cur[last - 1]) - 4 * np.int64(cur[last])
    acc[0] += lap0 + lap1
    acc[1] += lap0 * lap0 + lap1 * lap1


@numba.njit(nogil=True, cache=True, inline="always")
def _ensure_row(src, r, ring, tag, rsum, width, nch, w0, w1, w2):
    """Make sure ring slot r % 3 holds the luma of image row r (each row is computed once) and
    rsum[slot] its sum."""
    slot = r % 3
    if tag[slot] != r:
        rsum[slot] = _luma_row(src, r, ring[slot], width, nch, w0, w1, w2)
        tag[slot] = r
    return slot


@numba.njit(nogil=True, cache=True, inline="always")
def _finish(acc, n):
    mean = acc[0] / n
    var = acc[1] / n - mean * mean
    return max(var, 0.0), acc[2] / n


@numba.njit(nogil=True, cache=True, inline="always")
def _stats(src, height, width, nch, w0, w1, w2, band, period):
    """Colour body: src is (H, W*nch) uint8 C-contiguous, luma goes through a three-row ring.

    band == 0: every row, borders reflected (exact). Otherwise rows 1 + m*period + (0..band-1).
    Each luma row is computed once (a loop of its own), then the Laplacian rows read the ring.
    """
    ring = np.empty((3, width), np.int16)
    tag = np.full(3, -1, np.int64)  # which image row each ring slot holds
    rsum = np.zeros(3, np.int64)
    acc = np.zeros(3, np.int64)
    n_rows = 0
    for start in range(0 if band == 0 else 1, height - 1 if band else height, period):
        for i in range(start, min(start + max(band, 1), height - (1 if band else 0))):
            # BORDER_REFLECT_101: row -1 is row 1, row H is row H-2.
            r_up = i - 1 if i > 0 else 1
            r_dn = i + 1 if i < height - 1 else height - 2
            su = _ensure_row(src, r_up, ring, tag, rsum, width, nch, w0, w1, w2)
            sc = _ensure_row(src, i, ring, tag, rsum, width, nch, w0, w1, w2)
            sd = _ensure_row(src, r_dn, ring, tag, rsum, width, nch, w0, w1, w2)
            _lap_row(ring[su], ring[sc], ring[sd], rsum[su], rsum[sc], rsum[sd], width, acc)
            n_rows += 1
    return _finish(acc, n_rows * width)


@numba.njit(nogil=True, cache=True)
def _stats_gray(src, band, period):
    """Gray / Y body: the rows of src are the luma, read in place (their sums cached by row)."""
    height, width = src.shape
    acc = np.zeros(3, np.int64)
    tag = np.full(3, -1, np.int64)
    rsum = np.zeros(3, np.int64)
    n_rows = 0
    for start in range(0 if band == 0 else 1, height - 1 if band else height, period):
        for i in range(start, min(start + max(band, 1), height - (1 if band else 0))):
            r_up = i - 1 if i > 0 else 1
            r_dn = i + 1 if i < height - 1 else height - 2
            for r in (r_up, i, r_dn):
                if tag[r % 3] != r:
                    rsum[r % 3] = _row_sum(src[r], width)
                    tag[r % 3] = r
            _lap_row(src[r_up], src[i], src[r_dn], rsum[r_up % 3], rsum[i % 3], rsum[r_dn % 3], width, acc)
            n_rows += 1
    return _finish(acc, n_rows * width)


# One kernel per channel order with the weights as literals: LLVM then packs the products into
# VNNI dot products (runtime weights cost twice the time).
@numba.njit(nogil=True, cache=True)
def _stats_bgr(src, width, band, period):
    return _stats(src, src.shape[0], width, 3, i32(_CB), i32(_CG), i32(_CR), band, period)


@numba.njit(nogil=True, cache=True)
def _stats_rgb(src, width, band, period):
    return _stats(src, src.shape[0], width, 3, i32(_CR), i32(_CG), i32(_CB), band, period)


@numba.njit(nogil=True, cache=True)
def _stats_bgra(src, width, band, period):
    return _stats(src, src.shape[0], width, 4, i32(_CB), i32(_CG), i32(_CR), band, period)


@numba.njit(nogil=True, cache=True)
def _stats_rgba(src, width, band, period):
    return _stats(src, src.shape[0], width, 4, i32(_CR), i32(_CG), i32(_CB), band, period)


@numba.njit(nogil=True, cache=True)
def _luma_rows(src, width, nch, w0, w1, w2, out):
    for r in range(src.shape[0]):
        _luma_row(src, r, out[r], width, nch, i32(w0), i32(w1), i32(w2))


_KERNELS = {"bgr": _stats_bgr, "rgb": _stats_rgb, "bgra": _stats_bgra, "rgba": _stats_rgba}


def _check(image, layout: str):
    """Validate and normalise: returns (2-D C-contiguous uint8 rows, width, layout)."""
    if image is None:
        raise FrameError("no image (None)", "none")
    if not isinstance(image, np.ndarray):
        raise FrameError(f"image is a {type(image).__name__}, expected a numpy uint8 array", "type")
    if image.dtype != np.uint8:
        raise FrameError(f"image dtype is {image.dtype}, expected uint8", "dtype")
    if layout not in LAYOUTS:
        raise FrameError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}", "layout")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        nch = 1
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        nch = image.shape[2]
    else:
        raise FrameError(f"image shape {image.shape}: expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)", "shape")
    if layout == "auto":
        layout = {1: "gray", 3: "bgr", 4: "bgra"}[nch]
    if _CHANNELS[layout] != nch:
        raise FrameError(f"layout {layout!r} needs {_CHANNELS[layout]} channel(s), image has {nch} (shape {image.shape})", "layout")
    h, w = image.shape[:2]
    if h < 3 or w < 3:
        raise FrameError(f"image {w}x{h} is too small: sharpness needs at least 3x3 pixels", "size")
    if not image.flags.c_contiguous:
        image = np.ascontiguousarray(image)
    if nch == 1:
        return image, w, "gray"
    return image.reshape(h, w * nch), w, layout


MODES = ("full", "fast")
# The fast mode's row sample: bands of 8 consecutive rows every 16 rows (10 luma rows computed
# per 8 Laplacian rows). Chosen on the ranking test (tests/edge/test_sharpness.py): single rows
# every k-th row and half-resolution images rank real blurred photographs worse at equal cost.
FAST_BAND, FAST_PERIOD = 8, 16


def _sample(mode) -> tuple[int, int]:
    if mode == "full":
        return 0, 1
    if mode == "fast":
        return FAST_BAND, FAST_PERIOD
    if isinstance(mode, tuple) and len(mode) == 2 and all(isinstance(v, (int, np.integer)) for v in mode):
        band, period = int(mode[0]), int(mode[1])
        if 1 <= band <= period:
            return band, period
    raise ValueError(f"mode must be 'full', 'fast' or (band, period) with 1 <= band <= period, got {mode!r}")


def frame_stats(image, layout: str = "auto", mode="full") -> FrameStats:
    """Sharpness (variance of the Laplacian of the luma) and brightness (mean luma) in one pass.

    ``mode="full"`` is exact: equals ``cv2.Laplacian(gray, cv2.CV_64F).var()`` and ``gray.mean()``.
    ``mode="fast"`` evaluates the same full-resolution Laplacian on bands of 8 rows out of every
    16 (interior rows only) and so costs a bit more than half; ``(band, period)`` picks another
    sample. Raises :class:`FrameError` for an image it cannot score.
    """
    band, period = _sample(mode)
    src, w, layout = _check(image, layout)
    if layout == "gray":
        var, mean = _stats_gray(src, band, period)
    else:
        var, mean = _KERNELS[layout](src, w, band, period)
    return FrameStats(float(var), float(mean))


def laplacian_variance(image, layout: str = "auto", mode="full") -> float:
    """The variance of the 3x3 Laplacian of the luma (see :func:`frame_stats`)."""
    return frame_stats(image, layout, mode).sharpness


def luma(image, layout: str = "auto") -> np.ndarray:
    """The (H, W) uint8 luma, bit-exact with ``cv2.cvtColor(image, COLOR_BGR2GRAY)`` (or RGB2GRAY...)."""
    src, w, layout = _check(image, layout)
    if layout == "gray":
        return src
    w0, w1, w2 = (_CB, _CG, _CR) if layout.startswith("bgr") else (_CR, _CG, _CB)
    out = np.empty((src.shape[0], w), np.int16)
    _luma_rows(src, w, len(layout), w0, w1, w2, out)
    return out.astype(np.uint8)


_YUV_FORMATS = ("nv12", "nv21", "i420", "yv12", "yuyv", "uyvy")


def y_plane(buffer, width: int, height: int, fmt: str = "nv12") -> np.ndarray:
    """The Y (luma) plane of a YUV frame, as an (H, W) uint8 view of ``buffer``.

    ``buffer`` is the raw frame as a uint8 array of any shape with ``buffer.size`` bytes:
    planar 4:2:0 (``nv12``, ``nv21``, ``i420``, ``yv12``: the Y plane is the first
    ``width*height`` bytes, rows unpadded) or packed 4:2:2 (``yuyv``/``yuy2``-order, ``uyvy``:
    ``2*width*height`` bytes, Y is every other byte: a strided view, copied when scored).
    Raises :class:`FrameError` if the buffer has the wrong size or type.
    """
    if buffer is None or not isinstance(buffer, np.ndarray) or buffer.dtype != np.uint8:
        raise FrameError(f"YUV buffer must be a uint8 numpy array, got {type(buffer).__name__}", "yuv")
    if fmt not in _YUV_FORMATS:
        raise FrameError(f"unknown YUV format {fmt!r}; expected one of {', '.join(_YUV_FORMATS)}", "yuv")
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise FrameError(f"YUV frame size {width}x{height} must be positive", "yuv")
    flat = buffer.reshape(-1) if buffer.flags.c_contiguous else np.ascontiguousarray(buffer).reshape(-1)
    if fmt in ("yuyv", "uyvy"):
        need = 2 * width * height
        if flat.size != need:
            raise FrameError(f"{fmt} {width}x{height} needs {need} bytes, buffer has {flat.size}", "yuv")
        return flat.reshape(height, width, 2)[:, :, 0 if fmt == "yuyv" else 1]
    if width % 2 or height % 2:
        raise FrameError(f"{fmt} needs an even width and height, got {width}x{height}", "yuv")
    need = width * height * 3 // 2
    if flat.size != need:
        raise FrameError(f"{fmt} {width}x{height} needs {need} bytes, buffer has {flat.size}", "yuv")
    return flat[: width * height].reshape(height, width)
