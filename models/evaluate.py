"""``edge-models eval``: COCO mAP, per-class precision/recall and the F1-optimal thresholds t_l.

Python::

    from models.evaluate import evaluate
    r = evaluate(model, "data.yaml", imgsz=(1280, 768))          # a torch model
    r = evaluate(lambda x: sess.run(None, {"images": x})[0], "data.yaml", imgsz=(1280, 768))
    print(r.table()); r.thresholds   # {class name: t_l}

A callable receives a batch of letterboxed images and returns decoded predictions
(B, N, 5 + nc) (``cx cy w h obj cls...`` in input pixels, sigmoid scores). By default the batch
is float32 (B, 3, H, W) RGB in [0, 1] (upstream's network input); with
``input_format="uint8_nhwc_bgr"`` it is the letterboxed uint8 (B, H, W, 3) BGR frames (for graphs
that do their own preprocessing). Boxes are mapped back to source-image pixels and compared
with the labels there.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from earlap.atomic import atomic_write_text  # noqa: F401 (re-exported for train)
from earlap.errors import UserError
from models import metrics as mt
from models.data import DataConfig, YoloDataset, BatchLoader, load_data_config
from edge.postprocess import postprocess

log = logging.getLogger(__name__)

INPUT_FORMATS = ("float_nchw_rgb", "uint8_nhwc_bgr")
DEFAULT_IMGSZ = (1280, 768)
SCHEMA = "earlap.eval/1"


# ---------------------------------------------------------------------------------------------
# small helpers shared with train


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


from earlap.atomic import json_safe as _json_safe  # noqa: E402  (one implementation: strict JSON)


# ---------------------------------------------------------------------------------------------
# results


@dataclass
class ClassResult:
    name: str
    n_images: int
    n_labels: int
    ap50: float
    ap: float  # AP50-95
    threshold: float
    threshold_source: str  # "f1": this class's optimum; "pooled": no labels, the all-class optimum
    precision: float
    recall: float
    f1: float


@dataclass
class EvalResult:
    names: list[str]
    n_images: int
    map50: float
    map: float  # mAP50-95
    per_class: list[ClassResult] = field(default_factory=list)
    precision: float = float("nan")  # all classes, each at its threshold
    recall: float = float("nan")
    f1: float = float("nan")
    pooled_threshold: float | None = None
    settings: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)

    @property
    def thresholds(self) -> dict[str, float]:
        """{class name: t_l}: keep a detection of class l when its confidence is >= t_l."""
        return {c.name: c.threshold for c in self.per_class}

    @property
    def fitness(self) -> float:
        """Checkpoint selection score (upstream's): 0.1 mAP50 + 0.9 mAP50-95."""
        return 0.1 * _nz(self.map50) + 0.9 * _nz(self.map)

    def to_dict(self) -> dict:
        return _json_safe({
            "schema": SCHEMA,
            "map50": self.map50,
            "map50_95": self.map,
            "thresholds": self.thresholds,
            "per_class": {
                c.name: {
                    "n_images": c.n_images, "n_labels": c.n_labels, "ap50": c.ap50, "ap50_95": c.ap,
                    "threshold": c.threshold, "threshold_source": c.threshold_source,
                    "precision": c.precision, "recall": c.recall, "f1": c.f1,
                }
                for c in self.per_class
            },
            "all": {"precision": self.precision, "recall": self.recall, "f1": self.f1,
                    "pooled_threshold": self.pooled_threshold},
            "n_images": self.n_images,
            "settings": self.settings,
            "provenance": self.provenance,
            "timing": self.timing,
        })

    def write_json(self, path: str | os.PathLike) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n", make_parents=True)

    def table(self) -> str:
        head = f"{'class':<20}{'images':>8}{'labels':>8}{'P':>8}{'R':>8}{'F1':>8}{'t':>8}{'AP50':>8}{'AP50-95':>9}"
        rows = [head]
        n_lab = sum(c.n_labels for c in self.per_class)
        rows.append(f"{'all':<20}{self.n_images:>8}{n_lab:>8}{_f(self.precision)}{_f(self.recall)}{_f(self.f1)}"
                    f"{'':>8}{_f(self.map50)}{_f(self.map, 9)}")
        for c in self.per_class:
            t = _f(c.threshold) if c.threshold_source == "f1" else f"{c.threshold:>7.3f}*"
            rows.append(f"{c.name[:19]:<20}{c.n_images:>8}{c.n_labels:>8}{_f(c.precision)}{_f(c.recall)}{_f(c.f1)}"
                        f"{t}{_f(c.ap50)}{_f(c.ap, 9)}")
        if any(c.threshold_source != "f1" for c in self.per_class):
            rows.append("* no labels of this class in the split: the pooled all-class threshold is used")
        return "\n".join(rows)


def _nz(x: float) -> float:
    return 0.0 if x is None or not math.isfinite(x) else float(x)


def _f(x, w: int = 8) -> str:
    return f"{'-':>{w}}" if x is None or not math.isfinite(x) else f"{x:>{w}.3f}"


# ---------------------------------------------------------------------------------------------
# prediction


def torch_predictor(model) -> Callable[[np.ndarray], np.ndarray]:
    """Wrap a torch detection model as a callable float32 NCHW batch -> decoded (B, N, 5 + nc)."""
    import torch

    def predict(x: np.ndarray):
        with torch.inference_mode():
            p = next(model.parameters())
            out = model(torch.from_numpy(x).to(p.device, p.dtype))
        if isinstance(out, (tuple, list)):
            out = out[0]
        return out.float().cpu().numpy()

    return predict


#: candidates per image entering NMS: the robot's cap (edge.detector's max_candidates)
MAX_CANDIDATES = 30000


def detections(output: np.ndarray, conf: float, iou: float, max_det: int, max_candidates: int = MAX_CANDIDATES) -> np.ndarray:
    """One image's decoded (N, 5 + nc) output -> (n, 6) ``x1 y1 x2 y2 conf cls`` in network-input
    pixels, highest first: the robot's post-processing (``edge.postprocess.postprocess``: score
    ``obj * cls`` strictly above ``conf`` for every class, multi-label as upstream's val, the robot's
    candidate cap, class-aware NMS), so a mAP measured here is the mAP of what the robot keeps."""
    nc = output.shape[-1] - 5
    thr = np.full(nc, conf, np.float32)
    boxes, scores, classes = postprocess(output, thr, None, iou=iou, max_det=max_det, multi_label=True,
                                         max_candidates=max_candidates)
    out = np.empty((len(scores), 6), np.float32)
    out[:, :4], out[:, 4], out[:, 5] = boxes, scores, classes
    return out


def predict_dataset(predict: Callable, dataset: YoloDataset, *, batch: int = 8, workers: int = 2, conf: float = 0.001,
                    iou: float = 0.6, max_det: int = 300, input_format: str = "float_nchw_rgb",
                    progress: bool = True, desc: str = "eval"):
    """Run ``predict`` over ``dataset``; returns (ground truth, detections) per image in source pixels."""
    from tqdm import tqdm

    if input_format not in INPUT_FORMATS:
        raise ValueError(f"input_format must be one of {INPUT_FORMATS}, got {input_format!r}")
    loader = BatchLoader(dataset, batch, shuffle=False, workers=workers)
    gts, dets = [], []
    t_pred = t_nms = 0.0
    for b in tqdm(loader, desc=desc, unit="batch", disable=not progress, leave=False, file=sys.stderr):
        if input_format == "float_nchw_rgb":
            x = b.images.astype(np.float32) * np.float32(1 / 255)
        else:
            x = np.ascontiguousarray(b.images[:, ::-1].transpose(0, 2, 3, 1))
        t0 = time.perf_counter()
        out = predict(x)
        t1 = time.perf_counter()
        if hasattr(out, "detach"):
            out = out.detach().float().cpu().numpy()
        out = np.asarray(out, np.float32)
        if out.ndim != 3 or out.shape[0] != len(b) or out.shape[2] != dataset.nc + 5:
            raise UserError(f"the model returned shape {tuple(out.shape)} for a batch of {len(b)}; expected "
                            f"({len(b)}, N, {dataset.nc + 5}) decoded predictions (nc={dataset.nc})")
        per = [detections(o, conf, iou, max_det) for o in out]
        t_nms += time.perf_counter() - t1
        t_pred += t1 - t0
        for s, d in zip(b.samples, per):
            g = s.geometry
            lb = dataset.labels[s.index]
            gt = np.empty((len(lb), 5), np.float64)
            gt[:, 0] = lb[:, 0]
            gt[:, 1] = (lb[:, 1] - lb[:, 3] / 2) * g.src_w
            gt[:, 2] = (lb[:, 2] - lb[:, 4] / 2) * g.src_h
            gt[:, 3] = (lb[:, 1] + lb[:, 3] / 2) * g.src_w
            gt[:, 4] = (lb[:, 2] + lb[:, 4] / 2) * g.src_h
            d = d.copy()
            d[:, :4] = g.to_source(d[:, :4])
            gts.append(gt)
            dets.append(d)
    n = max(len(dataset), 1)
    return gts, dets, {"predict_ms_per_image": 1e3 * t_pred / n, "nms_ms_per_image": 1e3 * t_nms / n}


def score(gts, dets, names, *, thresholds: bool = True, conf_floor: float = 0.0, beta: float = 1.0,
          backend: str = "auto") -> EvalResult:
    """Metrics of detections against ground truth (both per image, in the same pixels)."""
    nc = len(names)
    coco = mt.coco_map(gts, dets, nc, backend)
    res = EvalResult(list(names), len(gts), coco.map50, coco.map)
    res.settings["backend"] = coco.backend
    m = mt.match_detections(gts, dets, nc, 0.5)
    if not thresholds:
        res.per_class = [ClassResult(names[k], int(m.n_img[k]), int(m.n_gt[k]), float(coco.ap50[k]), float(coco.ap[k]),
                                     float("nan"), "none", float("nan"), float("nan"), float("nan")) for k in range(nc)]
        return res
    per, pooled = mt.f1_thresholds(m, conf_floor, beta)
    fallback = pooled.threshold if pooled is not None else max(conf_floor, 0.25)
    res.pooled_threshold = None if pooled is None else pooled.threshold
    for k in range(nc):
        op = per[k]
        if op is None:
            res.per_class.append(ClassResult(names[k], int(m.n_img[k]), 0, float("nan"), float("nan"), float(fallback),
                                             "pooled", float("nan"), float("nan"), float("nan")))
        else:
            res.per_class.append(ClassResult(names[k], int(m.n_img[k]), int(m.n_gt[k]), float(coco.ap50[k]),
                                             float(coco.ap[k]), op.threshold, "f1", op.precision, op.recall, op.f1))
    res.precision, res.recall, res.f1 = mt.operating_point(m, np.array([c.threshold for c in res.per_class]))
    return res


def evaluate(model_or_callable, data, *, split: str = "val", imgsz: tuple[int, int] | None = None, batch: int = 8,
             conf: float = 0.001, iou: float = 0.6, max_det: int = 300, workers: int = 2, thresholds: bool = True,
             beta: float = 1.0, backend: str = "auto", input_format: str = "float_nchw_rgb", progress: bool = True,
             names=None, max_images: int | None = None, device: str = "auto") -> EvalResult:
    """Evaluate a torch model or a prediction callable on a split of a dataset.

    ``data``: a data.yaml path, a :class:`~models.data.DataConfig`, or a ready
    :class:`~models.data.YoloDataset` (then ``split``/``imgsz`` are taken from it).
    ``imgsz`` (W, H): the network input; default 1280x768. ``conf``/``iou``: the NMS settings
    for mAP (low confidence, as upstream's val). ``thresholds``: also search t_l (F-beta optimal,
    ``beta`` = 1 is the paper's F1). ``device`` (``auto|cpu|cuda|cuda:N``; auto: CUDA if
    available): where a torch model runs (it is moved back afterwards; a callable runs where it
    runs). Returns an :class:`EvalResult`.
    """
    t0 = time.perf_counter()
    if isinstance(data, YoloDataset):
        ds, cfg = data, None
    else:
        cfg = data if isinstance(data, DataConfig) else load_data_config(data)
        files = cfg.images(split)
        if max_images:
            files = files[: int(max_images)]
        ds = YoloDataset(files, cfg.nc, tuple(imgsz or DEFAULT_IMGSZ), source=f"{cfg.yaml_path} [{split}]")
    if names is None:
        names = list(cfg.names) if cfg is not None else getattr(model_or_callable, "names", None)
        names = list(names) if names is not None else [f"class{i}" for i in range(ds.nc)]
    if len(names) != ds.nc:
        raise UserError(f"{len(names)} class names for a dataset with nc={ds.nc}; they must agree")
    model_nc = getattr(model_or_callable, "nc", None)
    if model_nc is not None and int(model_nc) != ds.nc:
        raise UserError(f"the model has nc={model_nc} but the dataset has nc={ds.nc}; evaluate on a dataset with "
                        f"the model's classes")
    restore = home = dev = None
    if hasattr(model_or_callable, "parameters") and hasattr(model_or_callable, "eval"):
        if input_format != "float_nchw_rgb":
            raise ValueError("a torch model takes input_format='float_nchw_rgb'")
        check_imgsz(model_or_callable, ds.imgsz, "--imgsz")
        from models.distributed import resolve_device

        dev = resolve_device(device)
        first = next(iter(model_or_callable.parameters()), None)
        home = first.device if first is not None else None
        restore = model_or_callable.training
        model_or_callable.eval()
        if home is not None and home != dev:
            model_or_callable.to(dev)
        predict = torch_predictor(model_or_callable)
    elif callable(model_or_callable):
        predict = model_or_callable
    else:
        raise TypeError(f"expected a torch model or a callable, got {type(model_or_callable).__name__}")
    try:
        gts, dets, timing = predict_dataset(predict, ds, batch=batch, workers=workers, conf=conf, iou=iou,
                                            max_det=max_det, input_format=input_format, progress=progress)
    finally:
        if restore:
            model_or_callable.train()
        if home is not None and home != dev:
            model_or_callable.to(home)
    res = score(gts, dets, names, thresholds=thresholds, conf_floor=conf, beta=beta, backend=backend)
    res.settings.update({"split": split, "imgsz": list(ds.imgsz), "conf": conf, "iou": iou, "max_det": max_det,
                         "beta": beta, "iou_match": 0.5, "input_format": input_format})
    if cfg is not None:
        res.provenance["data"] = {"yaml": str(cfg.yaml_path), "sha256": cfg.sha256}
    timing["total_s"] = time.perf_counter() - t0
    res.timing = timing
    return res


# ---------------------------------------------------------------------------------------------
# command


def add_arguments(p) -> None:
    p.add_argument("--weights", required=True, metavar="PT", help="checkpoint: upstream .pt or the project's own")
    p.add_argument("--data", required=True, metavar="DATA.yaml", help="dataset description (upstream YOLO format)")
    p.add_argument("--imgsz", nargs=2, type=int, metavar=("W", "H"), default=None,
                   help="network input size (default: the checkpoint's training size, else 1280 768)")
    p.add_argument("--split", default="val", choices=("train", "val", "test"), help="which split (default val)")
    p.add_argument("--json", metavar="OUT.json", help="write thresholds, per-class metrics and provenance here")
    p.add_argument("--conf", type=float, default=0.001, help="confidence floor for mAP (default 0.001)")
    p.add_argument("--iou", type=float, default=0.6, help="NMS IoU threshold (default 0.6)")
    p.add_argument("--max-det", type=int, default=300, help="detections kept per image (default 300)")
    p.add_argument("--batch", type=int, default=8, help="images per forward pass (default 8)")
    p.add_argument("--workers", type=int, default=2, help="image loading threads (default 2)")
    p.add_argument("--beta", type=float, default=1.0, help="F-beta for the thresholds (default 1: the paper's F1)")
    p.add_argument("--backend", default="auto", choices=mt.BACKENDS,
                   help="COCO implementation (default auto: faster-coco-eval if installed, else pycocotools)")
    p.add_argument("--max-images", type=int, default=None, help="evaluate only the first N images of the split")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--device", default="auto", help="auto (CUDA if available, else CPU), cpu, cuda or cuda:N")


def _check_args(args) -> None:
    if not 0.0 <= args.conf < 1.0:
        raise UserError(f"--conf must be in [0, 1), got {args.conf}")
    if not 0.0 < args.iou <= 1.0:
        raise UserError(f"--iou must be in (0, 1], got {args.iou}")
    if args.batch <= 0 or args.max_det <= 0 or args.workers < 0:
        raise UserError("--batch and --max-det must be positive and --workers >= 0")
    if args.beta <= 0:
        raise UserError(f"--beta must be positive, got {args.beta}")
    if args.imgsz is not None and min(args.imgsz) <= 0:
        raise UserError(f"--imgsz {args.imgsz[0]} {args.imgsz[1]}: both must be positive")


def check_imgsz(model, imgsz, flag: str = "--imgsz") -> None:
    """The input must be a multiple of the model's largest stride (32 for P5, 64 for P6)."""
    s = int(max(float(v) for v in model.stride))
    if any(int(v) % s for v in imgsz):
        raise UserError(f"{flag} {imgsz[0]} {imgsz[1]}: both must be multiples of the model's stride {s}")


def model_imgsz(model) -> tuple[int, int] | None:
    """The input size a checkpoint was trained for (its provenance), if recorded."""
    prov = getattr(model, "provenance", None) or {}
    sz = prov.get("imgsz") if isinstance(prov, dict) else None
    if isinstance(sz, (list, tuple)) and len(sz) == 2:
        return int(sz[0]), int(sz[1])
    return None


def run(args) -> int:
    import torch

    import models
    from models.distributed import resolve_device

    _check_args(args)
    device = resolve_device(args.device)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    data = load_data_config(args.data)
    model = models.load_model(args.weights)
    imgsz = tuple(args.imgsz) if args.imgsz else (model_imgsz(model) or DEFAULT_IMGSZ)
    check_imgsz(model, imgsz, "--imgsz")
    log.info("evaluating %s on %s [%s] at %dx%d", args.weights, args.data, args.split, *imgsz)
    res = evaluate(model, data, split=args.split, imgsz=imgsz, batch=args.batch, conf=args.conf, iou=args.iou,
                   max_det=args.max_det, workers=args.workers, beta=args.beta, backend=args.backend,
                   max_images=args.max_images, device=str(device))
    res.provenance["weights"] = {"path": str(args.weights), "sha256": file_sha256(args.weights)}
    model_prov = getattr(model, "provenance", None)
    if isinstance(model_prov, dict) and model_prov:
        res.provenance["training"] = model_prov
    print(res.table())
    print(f"mAP50 {_nz(res.map50):.4f}  mAP50-95 {_nz(res.map):.4f}  ({res.n_images} images, "
          f"{res.timing['predict_ms_per_image']:.1f} ms/image model, {res.timing['nms_ms_per_image']:.1f} ms/image NMS)")
    if args.json:
        res.write_json(args.json)
        print(f"wrote {args.json}")
    return 0
