"""Detection metrics: COCO mAP (pycocotools or faster-coco-eval), matching, F1-optimal thresholds.

Ground truth per image: (n, 5) ``cls x1 y1 x2 y2``; detections per image: (m, 6)
``x1 y1 x2 y2 conf cls`` (what :func:`models.evaluate.detections` returns: the robot's post-processing), both in the same pixels.

* mAP50 and mAP50-95 are COCO's (IoU 0.50:0.95, area all, 100 detections per image), computed
  by pycocotools or faster-coco-eval; AP is never computed here by hand.
* The paper's f1 filter: for each class l, the confidence threshold t_l that maximizes the
  F-score on validation data, with detections matched to ground truth at IoU 0.5 the way COCO
  matches them (highest confidence first, each takes the unmatched ground-truth box of its class
  with the highest IoU >= 0.5).
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass

import numba
import numpy as np

BACKENDS = ("auto", "pycocotools", "faster-coco-eval")


# ---------------------------------------------------------------------------------------------
# COCO mAP


@dataclass(frozen=True)
class CocoResult:
    map50: float
    map: float  # mAP50-95
    ap50: np.ndarray  # (nc,) per class; nan for a class without ground truth
    ap: np.ndarray  # (nc,) AP50-95 per class
    backend: str


def _coco_dicts(gts, dets, nc):
    images = [{"id": i + 1, "width": 1, "height": 1} for i in range(len(gts))]
    cats = [{"id": k + 1, "name": str(k)} for k in range(nc)]
    anns, dts = [], []
    for i, g in enumerate(gts):
        for row in np.asarray(g, np.float64).reshape(-1, 5):
            w, h = row[3] - row[1], row[4] - row[2]
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": int(row[0]) + 1,
                         "bbox": [row[1], row[2], w, h], "area": w * h, "iscrowd": 0})
    for i, d in enumerate(dets):
        for row in np.asarray(d, np.float64).reshape(-1, 6):
            w, h = row[2] - row[0], row[3] - row[1]
            dts.append({"id": len(dts) + 1, "image_id": i + 1, "category_id": int(row[5]) + 1,
                        "bbox": [row[0], row[1], w, h], "area": w * h, "iscrowd": 0, "score": row[4]})
    gt = {"images": images, "categories": cats, "annotations": anns}
    dt = {"images": images, "categories": cats, "annotations": dts}
    return gt, dt


def _resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown COCO backend {backend!r}; one of {', '.join(BACKENDS)}")
    if backend == "auto":
        try:
            import faster_coco_eval  # noqa: F401

            return "faster-coco-eval"
        except ImportError:
            return "pycocotools"
    return backend


def _quiet(*args, **kwargs) -> None:
    pass


def coco_map(gts, dets, nc: int, backend: str = "auto") -> CocoResult:
    """COCO bbox mAP of ``dets`` against ``gts`` (lists over the same images)."""
    if len(gts) != len(dets):
        raise ValueError(f"{len(gts)} ground-truth images but {len(dets)} detection images")
    backend = _resolve_backend(backend)
    gt_d, dt_d = _coco_dicts(gts, dets, nc)
    n_gt = np.bincount([a["category_id"] - 1 for a in gt_d["annotations"]], minlength=nc)[:nc]
    nan = np.full(nc, np.nan)
    if not gt_d["annotations"]:
        return CocoResult(float("nan"), float("nan"), nan, nan.copy(), backend)
    if not dt_d["annotations"]:
        z = np.where(n_gt > 0, 0.0, np.nan)
        return CocoResult(0.0, 0.0, z, z.copy(), backend)
    with contextlib.redirect_stdout(io.StringIO()):
        if backend == "pycocotools":
            from pycocotools.coco import COCO
            from pycocotools.cocoeval import COCOeval

            cg, cd = COCO(), COCO()
            cg.dataset, cd.dataset = gt_d, dt_d
            cg.createIndex()
            cd.createIndex()
            ev = COCOeval(cg, cd, "bbox")
        else:
            from faster_coco_eval import COCO, COCOeval_faster

            quiet = _quiet
            cg, cd = COCO(gt_d, print_function=quiet), COCO(dt_d, print_function=quiet)
            ev = COCOeval_faster(cg, cd, "bbox", print_function=quiet)
        ev.params.catIds = list(range(1, nc + 1))
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = np.asarray(ev.eval["precision"])  # (T, R, K, A, M); -1 where undefined
    p_all = prec[:, :, :, 0, -1]  # area 'all', maxDets 100
    ap = np.full(nc, np.nan)
    ap50 = np.full(nc, np.nan)
    for k in range(nc):
        if n_gt[k] == 0:
            continue
        pk = p_all[:, :, k]
        ap[k] = pk[pk > -1].mean() if (pk > -1).any() else 0.0
        p50 = pk[0]
        ap50[k] = p50[p50 > -1].mean() if (p50 > -1).any() else 0.0
    stats = np.asarray(ev.stats, np.float64)
    return CocoResult(float(max(stats[1], 0.0)), float(max(stats[0], 0.0)), ap50, ap, backend)


# ---------------------------------------------------------------------------------------------
# matching at one IoU


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU (len(a), len(b)) of xyxy boxes, float64."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(2)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


@numba.njit(nogil=True, cache=True)
def _greedy_match(iou: np.ndarray, thr: float) -> np.ndarray:
    """Rows (detections, best first) each take the free column with the highest IoU >= thr."""
    nd, ng = iou.shape
    taken = np.zeros(ng, np.bool_)
    tp = np.zeros(nd, np.bool_)
    for d in range(nd):
        best, best_g = thr, -1
        for g in range(ng):
            if not taken[g] and iou[d, g] >= best:
                best, best_g = iou[d, g], g
        if best_g >= 0:
            taken[best_g] = True
            tp[d] = True
    return tp


@dataclass(frozen=True)
class Matches:
    """Every detection of a dataset, flagged true/false positive at one IoU threshold."""

    tp: np.ndarray  # (M,) bool
    conf: np.ndarray  # (M,) float64
    cls: np.ndarray  # (M,) int64
    n_gt: np.ndarray  # (nc,) ground-truth boxes per class
    n_img: np.ndarray  # (nc,) images holding the class


def match_detections(gts, dets, nc: int, iou_thr: float = 0.5) -> Matches:
    """Match detections to ground truth per image and class (COCO's greedy rule, one IoU)."""
    tps, confs, clss = [], [], []
    n_gt = np.zeros(nc, np.int64)
    n_img = np.zeros(nc, np.int64)
    for g, d in zip(gts, dets):
        g = np.asarray(g, np.float64).reshape(-1, 5)
        d = np.asarray(d, np.float64).reshape(-1, 6)
        gc = g[:, 0].astype(np.int64)
        n_gt += np.bincount(gc, minlength=nc)[:nc]
        n_img[np.unique(gc)] += 1
        if len(d) == 0:
            continue
        d = d[np.argsort(-d[:, 4], kind="stable")]
        dc = d[:, 5].astype(np.int64)
        iou = box_iou(d[:, :4], g[:, 1:5])
        iou[dc[:, None] != gc[None, :]] = 0.0  # class-aware
        tps.append(_greedy_match(iou, float(iou_thr)))
        confs.append(d[:, 4])
        clss.append(dc)
    if tps:
        return Matches(np.concatenate(tps), np.concatenate(confs), np.concatenate(clss), n_gt, n_img)
    return Matches(np.zeros(0, bool), np.zeros(0), np.zeros(0, np.int64), n_gt, n_img)


# ---------------------------------------------------------------------------------------------
# F-optimal thresholds


@dataclass(frozen=True)
class Operating:
    """One class's operating point at its threshold."""

    threshold: float
    precision: float
    recall: float
    f1: float  # the F-score (F1 unless beta != 1)
    tp: int
    n_det: int  # detections kept at the threshold
    n_gt: int


def best_threshold(tp: np.ndarray, conf: np.ndarray, n_gt: int, floor: float = 0.0, beta: float = 1.0) -> Operating:
    """The confidence threshold maximizing the F-score of one class.

    Keeping the detections with ``conf >= t`` gives precision and recall; only thresholds at
    the detections' own confidences change them, so those are searched. Among equal maxima the
    lowest threshold wins (recall first). The returned threshold is the midpoint between the
    chosen confidence and the next lower one (``floor`` below the last), so ``conf >= t`` and
    ``conf > t`` keep the same detections on this data.
    """
    if n_gt <= 0:
        raise ValueError("no ground truth for this class: the threshold is undefined")
    order = np.argsort(-conf, kind="stable")
    c = np.asarray(conf, np.float64)[order]
    t = np.asarray(tp, bool)[order]
    if len(c) == 0:
        return Operating(float(floor), 0.0, 0.0, 0.0, 0, 0, int(n_gt))
    ctp = np.cumsum(t)
    # Only the last detection of a run of equal confidences is a valid cut.
    last = np.r_[c[1:] != c[:-1], True]
    idx = np.nonzero(last)[0]
    k = idx + 1  # detections kept
    p = ctp[idx] / k
    r = ctp[idx] / n_gt
    b2 = beta * beta
    denom = b2 * p + r
    f = np.where(denom > 0, (1 + b2) * p * r / np.where(denom > 0, denom, 1), 0.0)
    best = np.flatnonzero(f == f.max())[-1]  # ties: the lowest threshold
    i = idx[best]
    if f[best] == 0:  # nothing matches: keep everything (recall first)
        i, best = len(c) - 1, len(idx) - 1
    nxt = c[i + 1] if i + 1 < len(c) else float(floor)
    thr = (c[i] + nxt) / 2 if nxt < c[i] else c[i]
    return Operating(float(thr), float(p[best]), float(r[best]), float(f[best]), int(ctp[i]), int(i + 1), int(n_gt))


def f1_thresholds(m: Matches, floor: float = 0.0, beta: float = 1.0) -> tuple[list[Operating | None], Operating | None]:
    """Per class (None where the class has no ground truth) and pooled over all classes."""
    per = []
    for k in range(len(m.n_gt)):
        sel = m.cls == k
        per.append(best_threshold(m.tp[sel], m.conf[sel], int(m.n_gt[k]), floor, beta) if m.n_gt[k] > 0 else None)
    total = int(m.n_gt.sum())
    pooled = best_threshold(m.tp, m.conf, total, floor, beta) if total > 0 else None
    return per, pooled


def operating_point(m: Matches, thresholds: np.ndarray) -> tuple[float, float, float]:
    """Precision, recall and F1 over all classes when class k keeps ``conf >= thresholds[k]``."""
    keep = m.conf >= np.asarray(thresholds, np.float64)[m.cls] if len(m.cls) else np.zeros(0, bool)
    tp = int(m.tp[keep].sum())
    nd = int(keep.sum())
    ng = int(m.n_gt.sum())
    p = tp / nd if nd else 0.0
    r = tp / ng if ng else 0.0
    return p, r, (2 * p * r / (p + r) if p + r > 0 else 0.0)
