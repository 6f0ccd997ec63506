"""Decoded YOLOv5 output to detections: confidence filter, then class-aware NMS (OpenCV).

Input: decoded predictions (bs, N, 5 + nc), rows ``cx cy w h obj cls_0 .. cls_{nc-1}`` in input
pixels with sigmoid scores (the eval-mode/export output of :mod:`models`). A detection's
confidence is ``obj * cls``. Output per image: (n, 6) float32 ``x1 y1 x2 y2 conf cls``, sorted
by confidence, at most ``max_det`` rows. NMS is ``cv2.dnn.NMSBoxesBatched`` (boxes of different
classes never suppress each other); no torchvision.
"""

from __future__ import annotations

import cv2
import numpy as np

# Candidates per image going into NMS (highest confidence first). OpenCV's NMS costs
# O(candidates x kept): 30000 candidates (upstream's cap) of a barely trained model take seconds per
# image, 3000 a few tens of milliseconds; with at most max_det (300) boxes kept, the boxes beyond
# the 3000 best could only matter in a scene with thousands of distinct objects.
MAX_NMS = 3000


def _as_numpy(pred) -> np.ndarray:
    if hasattr(pred, "detach"):  # torch tensor, without importing torch here
        pred = pred.detach().float().cpu().numpy()
    return np.asarray(pred, dtype=np.float32)


def nms_image(pred: np.ndarray, conf_thres: float = 0.25, iou_thres: float = 0.45, max_det: int = 300,
              multi_label: bool = False, agnostic: bool = False, max_nms: int = MAX_NMS) -> np.ndarray:
    """One image's decoded rows (N, 5 + nc) -> (n, 6) ``x1 y1 x2 y2 conf cls``.

    ``multi_label``: a box may appear once per class whose confidence passes ``conf_thres``
    (what mAP evaluation uses); otherwise each box takes its best class. ``max_nms``: how many
    of the most confident candidates enter NMS.
    """
    nc = pred.shape[1] - 5
    x = pred[pred[:, 4] > conf_thres]
    if len(x) == 0:
        return np.zeros((0, 6), np.float32)
    scores = x[:, 5:] * x[:, 4:5] if nc > 0 else x[:, 4:5]
    if multi_label and nc > 1:
        i, j = np.nonzero(scores > conf_thres)
        conf, cls, rows = scores[i, j], j, i
    else:
        cls = scores.argmax(1)
        conf = scores[np.arange(len(x)), cls]
        rows = np.nonzero(conf > conf_thres)[0]
        conf, cls = conf[rows], cls[rows]
    if len(rows) == 0:
        return np.zeros((0, 6), np.float32)
    if len(rows) > max_nms:
        top = np.argpartition(-conf, max_nms)[:max_nms]
        rows, conf, cls = rows[top], conf[top], cls[top]
    xywh = x[rows, :4].astype(np.float64)
    tlwh = xywh.copy()
    tlwh[:, :2] -= xywh[:, 2:] / 2
    cls_ids = np.zeros_like(cls) if agnostic else cls
    keep = cv2.dnn.NMSBoxesBatched(tlwh, conf.astype(np.float32), cls_ids.astype(np.int32), float(conf_thres),
                                   float(iou_thres))
    keep = np.asarray(keep, np.int64).reshape(-1)
    keep = keep[np.argsort(-conf[keep], kind="stable")][:max_det]
    out = np.empty((len(keep), 6), np.float32)
    out[:, 0:2] = tlwh[keep, :2]
    out[:, 2:4] = tlwh[keep, :2] + tlwh[keep, 2:]
    out[:, 4] = conf[keep]
    out[:, 5] = cls[keep]
    return out


def non_max_suppression(pred, conf_thres: float = 0.25, iou_thres: float = 0.45, max_det: int = 300,
                        multi_label: bool = False, agnostic: bool = False,
                        max_nms: int = MAX_NMS) -> list[np.ndarray]:
    """Batch version of :func:`nms_image`: (bs, N, 5 + nc) -> list of (n, 6) arrays."""
    p = _as_numpy(pred)
    if p.ndim != 3 or p.shape[2] < 5:
        raise ValueError(f"expected decoded predictions (bs, N, 5+nc), got shape {p.shape}")
    return [nms_image(p[i], conf_thres, iou_thres, max_det, multi_label, agnostic, max_nms) for i in range(len(p))]
