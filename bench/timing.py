"""Timing ONNX graphs side by side on onnxruntime's CPU provider, as the daemon runs them: every
graph gets its own session (``export.onnx_export.ort_session``: intra-op threads = the thread
count, one inter-op thread, spinning off), one warm-up run, then rounds in which each graph runs
once in turn, so load from other processes hits every graph alike; the number of rounds fits a
time budget between ``min_runs`` and ``max_runs``, and each graph's samples come back with their
p50/p90/p99 (:func:`time_interleaved`). Also the host conversion a float-input graph pays
(:func:`host_conversion_ms`) and the camera-like random frames the stage tables time and
calibrate with (:func:`random_frames`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.stats import summarize

__all__ = ["random_frames", "session", "time_interleaved", "host_conversion_ms"]


def random_frames(n: int, w: int, h: int, seed: int = 0) -> np.ndarray:
    """(n, h, w, 3) uint8 smooth random BGR frames (camera-like statistics, fixed seed)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        small = rng.integers(0, 256, (max(h // 16, 2), max(w // 16, 2), 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        noise = rng.integers(-6, 7, img.shape, dtype=np.int16)
        out[i] = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    return out


def session(path, threads: int):
    """An onnxruntime CPU session as the daemon opens one (``ort_session``: the robot's session
    options, spinning off; setting it again here only made onnxruntime warn for every session)."""
    from export.onnx_export import ort_session

    return ort_session(path, threads=int(threads))


def _inputs(sess, frames_u8: np.ndarray):
    """The graph's input name and tensor for letterboxed uint8 BGR frames (B, H, W, 3)."""
    from export.onnx_export import to_graph_input

    inp = sess.get_inputs()[0]
    fmt = "uint8_nhwc" if inp.type == "tensor(uint8)" else "float32_nchw"
    return inp.name, to_graph_input(frames_u8, fmt, "bgr")


def time_interleaved(graphs: dict[str, Path], threads: int, frames_u8: np.ndarray, *, budget_s: float = 10.0,
                     min_runs: int = 3, max_runs: int = 30, progress: bool = False, desc: str = "") -> dict[str, dict]:
    """Time several graphs side by side (the module doc says how). ``frames_u8``: (B, H, W, 3) uint8
    letterboxed BGR frames, B = the graphs' batch. Returns ``{name: {"samples_ms": [...], **summary}}``."""
    from tqdm import tqdm

    if min_runs < 1 or max_runs < min_runs:
        raise ValueError(f"need 1 <= min_runs <= max_runs, got {min_runs}, {max_runs}")
    items = []
    warm = 0.0
    for name, p in graphs.items():
        sess = session(p, threads)
        iname, x = _inputs(sess, frames_u8)
        t0 = time.perf_counter()
        sess.run(None, {iname: x})
        warm += time.perf_counter() - t0
        items.append((name, sess, iname, x, []))
    rounds = int(min(max_runs, max(min_runs, budget_s // max(warm, 1e-6))))
    for _ in tqdm(range(rounds), desc=desc or f"{threads} thread(s), batch {len(frames_u8)}", disable=not progress, leave=False):
        for name, sess, iname, x, ts in items:
            t0 = time.perf_counter()
            sess.run(None, {iname: x})
            ts.append(1e3 * (time.perf_counter() - t0))
    out = {}
    for name, sess, _, _, ts in items:
        out[name] = {"samples_ms": [round(t, 4) for t in ts], **summarize(ts)}
    del items
    return out


def host_conversion_ms(frames_u8: np.ndarray, runs: int = 15) -> float:
    """Median ms of the host route a float-input graph needs: uint8 BGR NHWC frames -> float32 NCHW RGB / 255."""
    from export.onnx_export import to_graph_input

    to_graph_input(frames_u8, "float32_nchw", "rgb")
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        to_graph_input(frames_u8, "float32_nchw", "rgb")
        ts.append(1e3 * (time.perf_counter() - t0))
    return summarize(ts)["p50"]
