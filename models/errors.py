"""``edge-models errors``: where a detector's mAP50 goes.

mAP says how good a detector is, not what to change. This breakdown (in the spirit of TIDE,
Bolya et al. 2020, "A General Toolbox for Identifying Object Detection Errors") says which
mistakes cost the points, on one split:

* every detection, best first per image, is one of: ``tp``; ``duplicate`` (IoU >= 0.5 with a box
  of its class that a better detection already took); ``wrong_class`` (IoU >= 0.5 with a box of
  another class); ``localization`` (IoU 0.1-0.5 with a box of its class); ``both`` (IoU 0.1-0.5
  with a box of another class only); ``below_label_rule`` (on an artifact that is in view but that
  the dataset's labelling rules left out: under 25 % visible or under 8 px; synthetic sets record
  them); ``background`` (nothing of any class within IoU 0.1);
* each error kind's **ceiling**: the mAP50 with only that kind fixed (background, duplicate,
  below-label-rule and both detections dropped, wrong classes relabelled, mislocalized boxes
  snapped to their box): how many points that kind costs, computed by the same COCO code as
  ``edge-models eval``. The kinds overlap, so ceilings do not add up;
* the **size ceilings**: mAP50 without the labels (and the detections on them) under 16 px or
  over 200 px (geometric-mean side), with recall per size band at the F1-optimal thresholds;
* the tally at those thresholds (what the robot would report), per class and kind, and, where
  the synthetic metadata has the scene (``meta/<split>.jsonl`` next to ``data.yaml``), which
  distractor each background detection is on (the distractor's 3D box projected with the pinhole
  camera of the frame; lens distortion and occlusion ignored, so an attribution is a good guess,
  not a label).

Train-split numbers beside val ones say whether a model underfits (both low: capacity or
training) or overfits (train high, val low: data).
"""

from __future__ import annotations

import json
import logging
import os
from collections import Counter

import numpy as np

from earlap.errors import UserError
from models import metrics as mt
from models.meta import load_meta, project_objects

log = logging.getLogger(__name__)

KINDS = ("tp", "duplicate", "wrong_class", "localization", "both", "below_label_rule", "background")
FG_IOU, BG_IOU = 0.5, 0.1
SMALL_PX, LARGE_PX = 16.0, 200.0
SIZE_BANDS = ((0.0, 16.0), (16.0, 32.0), (32.0, 64.0), (64.0, 200.0), (200.0, float("inf")))
ATTRIBUTE_IOU = 0.2  # a background detection is put on the distractor whose projected box overlaps it most, at least this


def classify(gts, dets, rejected=None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per image: each detection's kind (index into :data:`KINDS`) and the ground-truth row it
    concerns (-1 for ``background`` / ``below_label_rule``). ``gts[i]``: (n, 5) cls x1 y1 x2 y2;
    ``dets[i]``: (m, 6) x1 y1 x2 y2 score cls, any order (classified best first, COCO's greedy
    rule: a detection takes the free box of its class it overlaps most, at IoU >= 0.5);
    ``rejected[i]``: (k, 4) boxes of artifacts the labels left out, or None."""
    if len(gts) != len(dets):
        raise ValueError(f"{len(gts)} ground-truth images but {len(dets)} detection images")
    kinds, refs = [], []
    for i, (g, d) in enumerate(zip(gts, dets)):
        g = np.asarray(g, np.float64).reshape(-1, 5)
        d = np.asarray(d, np.float64).reshape(-1, 6)
        kind = np.full(len(d), KINDS.index("background"), np.int64)
        ref = np.full(len(d), -1, np.int64)
        rej = None if rejected is None else np.asarray(rejected[i], np.float64).reshape(-1, 4)
        if len(d):
            iou = mt.box_iou(d[:, :4], g[:, 1:5])
            same = d[:, 5:6].astype(np.int64) == g[None, :, 0].astype(np.int64)
            taken = np.zeros(len(g), bool)
            r_iou = mt.box_iou(d[:, :4], rej).max(1) if rej is not None and len(rej) else np.zeros(len(d))
            for j in np.argsort(-d[:, 4], kind="stable"):
                s = np.where(same[j], iou[j], 0.0)
                o = np.where(same[j], 0.0, iou[j])
                free = np.where(taken, 0.0, s)
                if free.size and free.max() >= FG_IOU:
                    k = int(np.argmax(free))
                    taken[k] = True
                    kind[j], ref[j] = KINDS.index("tp"), k
                elif s.size and s.max() >= FG_IOU:
                    kind[j], ref[j] = KINDS.index("duplicate"), int(np.argmax(s))
                elif o.size and o.max() >= FG_IOU:
                    kind[j], ref[j] = KINDS.index("wrong_class"), int(np.argmax(o))
                elif s.size and s.max() >= BG_IOU:
                    kind[j], ref[j] = KINDS.index("localization"), int(np.argmax(s))
                elif r_iou[j] >= FG_IOU:
                    kind[j] = KINDS.index("below_label_rule")
                elif o.size and o.max() >= BG_IOU:
                    kind[j], ref[j] = KINDS.index("both"), int(np.argmax(o))
        kinds.append(kind)
        refs.append(ref)
    return kinds, refs


def fix(gts, dets, kinds, refs, what: str) -> list[np.ndarray]:
    """The detections with one error kind fixed (see the module docstring)."""
    k = KINDS.index(what)
    out = []
    for g, d, kd, rf in zip(gts, dets, kinds, refs):
        g = np.asarray(g, np.float64).reshape(-1, 5)
        d = np.asarray(d, np.float64).reshape(-1, 6).copy()
        sel = kd == k
        if what == "wrong_class":
            d[sel, 5] = g[rf[sel], 0]
        elif what == "localization":
            d[sel, :4] = g[rf[sel], 1:5]
        else:
            d = d[~sel]
        out.append(d)
    return out


def _side(boxes: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.sqrt(np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None))


def without_sizes(gts, dets, keep) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Ground truth whose side passes ``keep``, and the detections minus those on the others
    (IoU >= 0.5 with a removed box of any class): as if those objects were not in the set."""
    g2, d2 = [], []
    for g, d in zip(gts, dets):
        g = np.asarray(g, np.float64).reshape(-1, 5)
        d = np.asarray(d, np.float64).reshape(-1, 6)
        ok = keep(_side(g[:, 1:5]))
        gone = g[~ok, 1:5]
        if len(gone) and len(d):
            d = d[mt.box_iou(d[:, :4], gone).max(1) < FG_IOU]
        g2.append(g[ok])
        d2.append(d)
    return g2, d2


def map50(gts, dets, nc: int, backend: str = "auto") -> float:
    return float(mt.coco_map(gts, dets, nc, backend).map50)


# ---------------------------------------------------------------------------------------------
# synthetic scene metadata


# ---------------------------------------------------------------------------------------------
# the breakdown


def breakdown(gts, dets, names, *, thresholds=None, meta=None, backend: str = "auto") -> dict:
    """The whole report as a dict (see the module docstring). ``thresholds``: per-class score
    thresholds for the tally (default: the F1-optimal ones of these detections)."""
    nc = len(names)
    rejected = None
    if meta is not None:
        rejected = [np.array([r["box_xyxy"] for r in (m or {}).get("rejected", [])], np.float64).reshape(-1, 4)
                    for m in meta]
    kinds, refs = classify(gts, dets, rejected)
    base = map50(gts, dets, nc, backend)
    ceilings = {}
    for what in KINDS[1:]:
        if what == "below_label_rule" and rejected is None:
            continue
        ceilings[f"no_{what}"] = map50(gts, fix(gts, dets, kinds, refs, what), nc, backend)
    ceilings[f"without_labels_under_{SMALL_PX:g}px"] = map50(*without_sizes(gts, dets, lambda s: s >= SMALL_PX), nc, backend)
    ceilings[f"without_labels_over_{LARGE_PX:g}px"] = map50(*without_sizes(gts, dets, lambda s: s <= LARGE_PX), nc, backend)

    if thresholds is None:
        ops, _ = mt.f1_thresholds(mt.match_detections(gts, dets, nc, FG_IOU))
        thresholds = [op.threshold if op is not None else 1.0 for op in ops]
    thr = np.asarray(thresholds, np.float64)
    if thr.shape != (nc,):
        raise ValueError(f"{thr.shape[0] if thr.ndim else 1} thresholds for {nc} classes")

    tally = {n: Counter() for n in names}
    bands = [{"side_px": [lo, None if hi == float("inf") else hi], "labels": 0, "found": 0} for lo, hi in SIZE_BANDS]
    on = Counter()
    for i, (g, d, kd, rf) in enumerate(zip(gts, dets, kinds, refs)):
        g = np.asarray(g, np.float64).reshape(-1, 5)
        d = np.asarray(d, np.float64).reshape(-1, 6)
        dc = d[:, 5].astype(np.int64)
        above = d[:, 4] >= thr[dc] if len(d) else np.zeros(0, bool)
        for j in np.where(above)[0]:
            tally[names[dc[j]]][KINDS[kd[j]]] += 1
        found = np.zeros(len(g), bool)
        found[rf[above & (kd == KINDS.index("tp"))]] = True
        for k in np.where(~found)[0]:
            tally[names[int(g[k, 0])]]["missed"] += 1
        side = _side(g[:, 1:5])
        for b, (lo, hi) in zip(bands, SIZE_BANDS):
            inb = (side >= lo) & (side < hi)
            b["labels"] += int(inb.sum())
            b["found"] += int((inb & found).sum())
        if meta is not None and meta[i] is not None:
            bg = np.where(above & (kd == KINDS.index("background")))[0]
            objs = project_objects(meta[i]) if len(bg) else []
            for j in bg:
                best, who = ATTRIBUTE_IOU, "nothing known"
                if objs:
                    ious = mt.box_iou(d[j:j + 1, :4], np.stack([b for _, b in objs]))[0]
                    if ious.max() >= best:
                        who = objs[int(np.argmax(ious))][0]
                on[f"{who} -> {names[dc[j]]}"] += 1
    for b in bands:
        b["recall"] = b["found"] / b["labels"] if b["labels"] else None
    n_labels = int(sum(len(np.asarray(g).reshape(-1, 5)) for g in gts))
    return {
        "schema": "earlap.errors/1",
        "images": len(gts), "labels": n_labels, "map50": base,
        "ceilings": ceilings,
        "gain": {k: v - base for k, v in ceilings.items()},
        "thresholds": {n: float(t) for n, t in zip(names, thr)},
        "at_thresholds": {n: {k: int(tally[n][k]) for k in (*KINDS, "missed")} for n in names},
        "size_bands": bands,
        "background_on": dict(on.most_common()) if meta is not None else None,
        "settings": {"fg_iou": FG_IOU, "bg_iou": BG_IOU, "attribute_iou": ATTRIBUTE_IOU},
    }


def table(rep: dict) -> str:
    """Markdown tables of a :func:`breakdown`."""
    lines = [f"{rep['images']} images, {rep['labels']} labels, mAP50 {rep['map50']:.4f}", "",
             "| fixed | mAP50 | gain (points) |", "|---|---:|---:|"]
    for k, v in sorted(rep["ceilings"].items(), key=lambda kv: -kv[1]):
        lines.append(f"| {k} | {v:.4f} | {100 * (v - rep['map50']):+.1f} |")
    lines += ["", "At the F1-optimal thresholds (what the robot reports):", "",
              "| class | " + " | ".join(KINDS) + " | missed |", "|---|" + "---:|" * (len(KINDS) + 1)]
    for n, c in rep["at_thresholds"].items():
        lines.append(f"| {n} | " + " | ".join(str(c[k]) for k in (*KINDS, "missed")) + " |")
    lines += ["", "| label side px | labels | found | recall |", "|---|---:|---:|---:|"]
    for b in rep["size_bands"]:
        lo, hi = b["side_px"]
        r = "-" if b["recall"] is None else f"{b['recall']:.3f}"
        lines.append(f"| {lo:g}-{'' if hi is None else f'{hi:g}'} | {b['labels']} | {b['found']} | {r} |")
    if rep.get("background_on"):
        lines += ["", "Background detections, by the distractor they are on (projected boxes, a guess):", "",
                  "| on -> reported as | n |", "|---|---:|"]
        lines += [f"| {k} | {v} |" for k, v in rep["background_on"].items()]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# command


def add_arguments(p) -> None:
    p.add_argument("--weights", required=True, metavar="PT", help="checkpoint: upstream .pt or the project's own")
    p.add_argument("--data", required=True, metavar="DATA.yaml", help="dataset description (upstream YOLO format)")
    p.add_argument("--split", default="val", choices=("train", "val", "test"),
                   help="which split (default val; train beside val tells underfitting from overfitting)")
    p.add_argument("--imgsz", nargs=2, type=int, metavar=("W", "H"), default=None,
                   help="network input size (default: the checkpoint's training size, else 1280 768)")
    p.add_argument("--every", type=int, default=1, metavar="K", help="every K-th image of the split (default 1: all)")
    p.add_argument("--max-images", type=int, default=None, metavar="N", help="at most N images (after --every)")
    p.add_argument("--json", metavar="OUT.json", help="write the breakdown here")
    p.add_argument("--batch", type=int, default=8, help="images per forward pass (default 8)")
    p.add_argument("--workers", type=int, default=2, help="image loading threads (default 2)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--device", default="auto", help="auto (CUDA if available, else CPU), cpu, cuda or cuda:N")


def run(args) -> int:
    if args.every < 1:
        raise UserError(f"--every must be at least 1, got {args.every}")
    if args.max_images is not None and args.max_images < 1:
        raise UserError(f"--max-images must be positive, got {args.max_images}")
    if args.batch <= 0 or args.workers < 0:
        raise UserError("--batch must be positive and --workers >= 0")
    import torch

    import models
    from earlap.atomic import atomic_write_text, json_safe
    from models.data import YoloDataset, load_data_config
    from models.distributed import resolve_device
    from models.evaluate import DEFAULT_IMGSZ, check_imgsz, file_sha256, model_imgsz, predict_dataset, torch_predictor

    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    cfg = load_data_config(args.data)
    files = cfg.images(args.split)[:: args.every]
    if args.max_images:
        files = files[: args.max_images]
    if not files:
        raise UserError(f"{args.data}: no images in split {args.split!r}")
    model = models.load_model(args.weights)
    if int(model.nc) != cfg.nc:
        raise UserError(f"the model has nc={model.nc} but {args.data} has nc={cfg.nc}")
    imgsz = tuple(args.imgsz) if args.imgsz else (model_imgsz(model) or DEFAULT_IMGSZ)
    check_imgsz(model, imgsz, "--imgsz")
    dev = resolve_device(args.device)
    model.eval().to(dev)
    ds = YoloDataset(files, cfg.nc, imgsz, source=f"{cfg.yaml_path} [{args.split}]")
    log.info("errors of %s on %s [%s]: %d images at %dx%d", args.weights, args.data, args.split, len(files), *imgsz)
    gts, dets, _ = predict_dataset(torch_predictor(model), ds, batch=args.batch, workers=args.workers, desc="errors")
    meta = load_meta(cfg.yaml_path, args.split, files)
    rep = breakdown(gts, dets, list(cfg.names), meta=meta)
    rep["provenance"] = {"weights": {"path": str(args.weights), "sha256": file_sha256(args.weights)},
                         "data": {"yaml": str(cfg.yaml_path), "sha256": cfg.sha256}, "split": args.split,
                         "every": args.every, "imgsz": list(imgsz), "metadata": meta is not None}
    print(table(rep))
    if args.json:
        atomic_write_text(args.json, json.dumps(json_safe(rep), indent=2) + "\n", make_parents=True)
        print(f"wrote {args.json}")
    return 0
