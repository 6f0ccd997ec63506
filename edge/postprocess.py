"""Decoded YOLOv5 output -> detections: f1's per-class thresholds, class-aware NMS, boxes in source pixels.

The graph's output is (B, N, 5 + nc) per image: cx, cy, w, h in network-input pixels, the
objectness and the per-class probabilities (sigmoid already applied, as upstream's export). The
score of class j is ``obj * cls_j`` (upstream). Steps per image:

1. one numba pass: rows whose objectness is above the lowest class threshold (score <= obj, so no
   row below it can pass anything) get their class scores; a candidate is kept when its score is
   strictly above its class threshold t_l (the paper's f1). Rows with non-finite values are skipped.
   Single-label (default, upstream's ``detect.py``): the best-scoring class of the row; multi-label:
   every class above its threshold (upstream's ``val.py``).
2. at most ``max_candidates`` highest scores go on (bounds the NMS time on a pathological frame).
3. class-aware NMS with ``cv2.dnn.NMSBoxesBatched`` at the bundle's IoU, keeping ``max_det``.
4. boxes mapped back to source pixels with the frame's letterbox and clipped to the image; a box
   that lies entirely in the padding (zero area after clipping) is dropped.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from edge.letterbox import Letterbox


@numba.njit(nogil=True, cache=True)
def _count_rows(out, tmin):
    n = 0
    for i in range(out.shape[0]):
        if out[i, 4] > tmin:
            n += 1
    return n


@numba.njit(nogil=True, cache=True)
def _decode(out, thresholds, tmin, multi_label, boxes, scores, classes):
    """Fill ``boxes`` (xywh top-left, input px), ``scores``, ``classes``; return how many."""
    nc = thresholds.shape[0]
    k = 0
    for i in range(out.shape[0]):
        obj = out[i, 4]
        if not obj > tmin:  # also false for NaN
            continue
        cx = out[i, 0]
        cy = out[i, 1]
        w = out[i, 2]
        h = out[i, 3]
        if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(w) and np.isfinite(h) and np.isfinite(obj)):
            continue
        if not (w > 0.0 and h > 0.0):
            continue
        if multi_label:
            for j in range(nc):
                s = obj * out[i, 5 + j]
                if s > thresholds[j]:
                    boxes[k, 0] = cx - 0.5 * w
                    boxes[k, 1] = cy - 0.5 * h
                    boxes[k, 2] = w
                    boxes[k, 3] = h
                    scores[k] = s
                    classes[k] = j
                    k += 1
        else:
            best = -1
            bs = np.float32(-1.0)
            for j in range(nc):
                s = obj * out[i, 5 + j]
                if s > bs:  # NaN never wins
                    bs = s
                    best = j
            if best >= 0 and bs > thresholds[best]:
                boxes[k, 0] = cx - 0.5 * w
                boxes[k, 1] = cy - 0.5 * h
                boxes[k, 2] = w
                boxes[k, 3] = h
                scores[k] = bs
                classes[k] = best
                k += 1
    return k


def candidates(output: np.ndarray, thresholds: np.ndarray, multi_label: bool = False):
    """Step 1 for one image's (N, 5 + nc) output: (boxes xywh-top-left (K, 4), scores (K,), classes (K,))."""
    out = np.ascontiguousarray(output, dtype=np.float32)
    thr = np.ascontiguousarray(thresholds, dtype=np.float32)
    if out.ndim != 2 or out.shape[1] != 5 + thr.shape[0]:
        raise ValueError(f"output must be (N, 5 + {thr.shape[0]}), got {out.shape}")
    tmin = np.float32(thr.min())
    rows = _count_rows(out, tmin)
    cap = rows * (thr.shape[0] if multi_label else 1)
    boxes = np.empty((cap, 4), np.float32)
    scores = np.empty(cap, np.float32)
    classes = np.empty(cap, np.int32)
    k = _decode(out, thr, tmin, bool(multi_label), boxes, scores, classes)
    return boxes[:k], scores[:k], classes[:k]


def _nms_once(boxes_xywh, scores, classes, iou) -> np.ndarray:
    keep = cv2.dnn.NMSBoxesBatched(boxes_xywh, scores, classes, 0.0, float(iou))
    keep = np.asarray(keep, dtype=np.int64).reshape(-1)
    return keep[np.argsort(-scores[keep], kind="stable")] if keep.size else keep


def nms(
    boxes_xywh: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou: float, max_det: int, chunk: int | None = None
) -> np.ndarray:
    """Class-aware NMS (``cv2.dnn.NMSBoxesBatched``): indices kept, highest score first, at most ``max_det``.

    OpenCV compares each candidate with every box kept so far (of any class), so one call on n
    candidates that mostly survive costs O(n^2): 3 s for 30000 on this CPU. Beyond ``chunk``
    candidates (default ``max(1024, 4 * max_det)``) the candidates go in score order, a chunk at a
    time, together with the boxes kept so far, and stop once ``max_det`` are kept. That is exactly
    greedy NMS: the kept boxes outrank every later candidate and never suppress each other, and a
    later candidate can only be suppressed by a higher-scoring kept box.
    """
    n = scores.shape[0]
    if n == 0:
        return np.zeros((0,), np.int64)
    chunk = max(1024, 4 * max_det) if chunk is None else max(1, int(chunk))
    if n <= chunk:
        return _nms_once(boxes_xywh, scores, classes, iou)[:max_det]
    order = np.argsort(-scores, kind="stable")
    kept = np.zeros((0,), np.int64)
    for start in range(0, n, chunk):
        idx = np.concatenate([kept, order[start : start + chunk]])
        kept = idx[_nms_once(boxes_xywh[idx], scores[idx], classes[idx], iou)]
        if kept.shape[0] >= max_det:
            break
    return kept[:max_det]


def postprocess(
    output: np.ndarray,
    thresholds: np.ndarray,
    geometry: Letterbox | None,
    iou: float = 0.45,
    max_det: int = 300,
    multi_label: bool = False,
    max_candidates: int = 30000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's (N, 5 + nc) output -> (boxes xyxy float32 (K, 4) in source px, scores (K,), classes int32 (K,)).

    With ``geometry=None`` boxes stay in network-input pixels (not clipped).
    """
    boxes, scores, classes = candidates(output, thresholds, multi_label)
    if scores.shape[0] > max_candidates:
        top = np.argpartition(-scores, max_candidates - 1)[:max_candidates]
        boxes, scores, classes = boxes[top], scores[top], classes[top]
    keep = nms(boxes, scores, classes, iou, max_det)
    b = boxes[keep]
    xyxy = np.empty_like(b)
    xyxy[:, :2] = b[:, :2]
    xyxy[:, 2:] = b[:, :2] + b[:, 2:]
    scores, classes = scores[keep], classes[keep]
    if geometry is not None:
        xyxy = geometry.to_source(xyxy, clip=True)
        ok = (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
        if not ok.all():
            xyxy, scores, classes = xyxy[ok], scores[ok], classes[ok]
    return xyxy.astype(np.float32, copy=False), scores.astype(np.float32, copy=False), classes.astype(np.int32, copy=False)
