"""``edge-export verify DIR``: re-check a bundle as the robot would, then compare what each graph detects.

1. ``bundle.json`` against the schema and every file against its sha256 (:func:`edge.bundle.load_bundle`;
   a tampered or missing file is a one-line error, exit 2);
2. each graph's metadata (class names, image size, input format) and I/O shapes against ``bundle.json``;
3. every graph run on the same letterboxed frames: by default the first ``--max-images`` val frames
   of the dataset the bundle was built with (its ``provenance``), or ``--images DIR|DATA.yaml``;
   with no frames with objects at hand, one smooth synthetic frame, and only step 2 is checked;
4. each non-reference graph's **detections** (the robot's post-processing: per-class thresholds
   t_l, class-aware NMS) matched against those of its rung's fp32 graph at the same thresholds
   (:func:`compare_detections`: same class, IoU >= 0.5, greedy by score), and gated on recall and
   precision of the confident detections (score more than 0.05 above t_l: one nearer its
   threshold may fall on either side without anything being wrong) (>= 0.9), the median IoU of the
   matched boxes (>= 0.9) and the mean |score difference| (<= 0.05). A graph whose form is not exact on this CPU (U8S8
   without VNNI) is run as its Q/DQ reference (optimizations off: Q/DQ as float arithmetic), what
   a CPU it is right for computes.

The gates are chosen so that a broken graph cannot pass: an all-zero output detects nothing
(recall 0); a graph whose class channels are shuffled matches no detection of the right class
(recall ~0); a graph whose boxes are 10 % off in scale leaves the matched IoU near 0.8 and below
(tests/export/test_verify.py builds all three). Exit 1 if a check fails.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from earlap.errors import UserError

#: the gates of a graph's detections against its fp32 graph's
MIN_RECALL = 0.9
MIN_PRECISION = 0.9
MIN_MEDIAN_IOU = 0.9
MAX_SCORE_DIFF = 0.05
MATCH_IOU = 0.5


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", metavar="DIR", help="bundle folder written by edge-export build")
    p.add_argument("--images", metavar="DIR|DATA.yaml",
                   help="frames to compare on: a folder of images, or a dataset (its val split); default: the "
                        "dataset in the bundle's provenance, if it is here")
    p.add_argument("--image", metavar="FILE", help="one image to compare on (instead of --images)")
    p.add_argument("--max-images", type=int, default=16, metavar="N", help="frames used at most (default 16)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")


def expected_rows(strides, na: int, w: int, h: int) -> int:
    return int(sum(na * (h // s) * (w // s) for s in strides))


def _iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of ``a`` (n, 4) xyxy with every box of ``b`` (m, 4), float64."""
    a = a.astype(np.float64)[:, None, :]
    b = b.astype(np.float64)[None, :, :]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-12)


@dataclass
class Comparison:
    """Matched detections of a graph against its reference, over a set of frames.

    Only *confident* detections count: a score above its class threshold t_l by more than the
    margin (``MAX_SCORE_DIFF``). A detection within the margin of its threshold may legitimately be
    in one list and not the other (its score moved by less than the margin), so it may match but
    is never counted missing."""

    ref: int  # confident reference detections
    test: int  # confident detections of the graph
    ref_matched: int
    test_matched: int
    median_iou: float
    score_diff: float  # mean |score difference| of the matched pairs

    @property
    def recall(self) -> float:
        return self.ref_matched / self.ref if self.ref else 1.0

    @property
    def precision(self) -> float:
        return self.test_matched / self.test if self.test else 1.0

    def failures(self) -> list[str]:
        out = []
        if self.recall < MIN_RECALL:
            out.append(f"recall {self.recall:.3f} < {MIN_RECALL}")
        if self.precision < MIN_PRECISION:
            out.append(f"precision {self.precision:.3f} < {MIN_PRECISION}")
        if self.ref_matched and self.median_iou < MIN_MEDIAN_IOU:
            out.append(f"median IoU {self.median_iou:.3f} < {MIN_MEDIAN_IOU}")
        if self.ref_matched and self.score_diff > MAX_SCORE_DIFF:
            out.append(f"mean |score diff| {self.score_diff:.3f} > {MAX_SCORE_DIFF}")
        return out

    def line(self) -> str:
        if not self.ref and not self.test:
            return "no confident detection in either (nothing to compare)"
        return (f"{self.ref_matched}/{self.ref} confident reference detections matched (recall {self.recall:.3f}, "
                f"precision {self.precision:.3f} of {self.test}), median IoU {self.median_iou:.3f}, "
                f"mean |score diff| {self.score_diff:.4f}")


def compare_detections(ref: list, test: list, thresholds, margin: float = MAX_SCORE_DIFF,
                       iou_min: float = MATCH_IOU) -> Comparison:
    """``ref``/``test``: per frame ``(boxes xyxy (n, 4), scores (n,), classes (n,))``, made with the
    thresholds lowered by ``margin``. Each reference detection, highest score first, takes the
    unmatched test detection of its class with the largest IoU, if that IoU is >= ``iou_min``;
    recall and precision count the confident detections (score > t_l + margin) only."""
    if len(ref) != len(test):
        raise ValueError(f"{len(ref)} reference frames but {len(test)} test frames")
    thr = np.asarray(thresholds, np.float64)
    n_ref = n_test = r_hit = t_hit = 0
    ious, diffs = [], []
    for (rb, rs, rc), (tb, ts, tc) in zip(ref, test):
        rs, ts = np.asarray(rs, np.float64), np.asarray(ts, np.float64)
        rc, tc = np.asarray(rc, np.int64), np.asarray(tc, np.int64)
        r_conf = rs > thr[rc] + margin if len(rs) else np.zeros(0, bool)
        t_conf = ts > thr[tc] + margin if len(ts) else np.zeros(0, bool)
        n_ref += int(r_conf.sum())
        n_test += int(t_conf.sum())
        if not len(rs) or not len(ts):
            continue
        iou = _iou_matrix(np.asarray(rb), np.asarray(tb))
        iou[rc[:, None] != tc[None, :]] = -1.0  # another class never matches
        used = np.zeros(len(ts), bool)
        for i in np.argsort(-rs, kind="stable"):
            row = np.where(used, -1.0, iou[i])
            j = int(np.argmax(row))
            if row[j] < iou_min:
                continue
            used[j] = True
            r_hit += int(r_conf[i])
            t_hit += int(t_conf[j])
            if r_conf[i] or t_conf[j]:
                ious.append(row[j])
                diffs.append(abs(rs[i] - ts[j]))
    return Comparison(n_ref, n_test, r_hit, t_hit, float(np.median(ious)) if ious else 0.0,
                      float(np.mean(diffs)) if diffs else 0.0)


def detections_of(outputs: list[np.ndarray], thresholds: np.ndarray, geoms, iou: float, max_det: int) -> list:
    """The robot's detections of each frame's (rows, 5 + nc) output, in source pixels."""
    from edge.postprocess import postprocess

    return [postprocess(o, thresholds, g, iou=iou, max_det=max_det) for o, g in zip(outputs, geoms)]


def load_frames(bundle, images: str | None, image: str | None, max_images: int) -> tuple[list, str]:
    """Source images (BGR) to compare on, and where they came from."""
    import cv2

    if max_images < 1:
        raise UserError(f"--max-images {max_images}: must be >= 1")
    if image:
        img = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if img is None:
            raise UserError(f"--image {image}: cannot be read as an image; give a .jpg/.png file")
        return [img], str(image)
    src = images
    if src is None:  # the dataset the bundle was built with, if it is on this machine
        prov = bundle.info.provenance if isinstance(bundle.info.provenance, dict) else {}
        data = prov.get("data")
        if data is None:  # bundles before the key: the command line it records
            parts = str(prov.get("command", "")).split()
            if "--data" in parts and parts.index("--data") + 1 < len(parts):
                data = parts[parts.index("--data") + 1]
        if data and Path(data).is_file():
            src = data
    if src is None:
        rng = np.random.default_rng(0)
        w, h = bundle.info.input.width, bundle.info.input.height
        return [cv2.GaussianBlur(rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8), (0, 0), 3)], "synthetic"
    p = Path(src)
    if p.is_file() and p.suffix.lower() in (".yaml", ".yml"):
        from models.data import load_data_config

        files = list(load_data_config(p).images("val"))[:max_images]
    elif p.is_dir():
        from export.calibration import IMAGE_SUFFIXES

        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)[:max_images]
    else:
        raise UserError(f"--images {src}: neither a folder of images nor a data.yaml")
    imgs = [im for im in (cv2.imread(str(f), cv2.IMREAD_COLOR) for f in files) if im is not None]
    if not imgs:
        raise UserError(f"--images {src}: no image could be read")
    return imgs, f"{src} ({len(imgs)} frames)"


def verify(root, images: str | None = None, threads: int = 2, image: str | None = None,
           max_images: int = 16) -> tuple[bool, list[str]]:
    """Returns (ok, report lines)."""
    import onnx

    from edge.bundle import load_bundle
    from edge.isa import exact_forms, host_isa
    from edge.letterbox import letterbox
    from export.onnx_export import INPUT_NAME, ort_session, read_metadata, to_graph_input

    b = load_bundle(root, verify=True)
    info = b.info
    lines = [f"{root}: schema {info.schema_} v{info.schema_version}, {len(info.graphs)} graph(s), "
             f"{len(info.files)} other file(s): sha256 ok"]
    sources, where = load_frames(b, images, image, max_images)
    with_objects = where != "synthetic"
    lines.append(f"frames: {where}" + ("" if with_objects else " (no frames with objects: detections not compared; "
                                                              "give --images)"))
    ok = True
    nc = info.model.nc
    na = len(info.model.anchors_px[0])
    exact_here = set(exact_forms(host_isa()))
    outs: dict[str, list] = {}
    geoms: dict[tuple, list] = {}
    refs = {}  # rung size -> key of its fp32 graph
    for key, g in info.graphs.items():
        w, h = b.size(g)
        if (w, h) not in geoms:
            boxes = [letterbox(im, w, h) for im in sources]
            geoms[(w, h)] = ([bx[0] for bx in boxes], [bx[1] for bx in boxes])
        frames, _ = geoms[(w, h)]
        n_rows = expected_rows(info.model.strides, na, w, h)
        if g.target == "reference" and g.batch == 1:
            refs[(w, h)] = key
        bn = g.batch
        path = b.path(g)
        md = read_metadata(onnx.load(str(path), load_external_data=False))
        problems = []
        if md.get("names") and json.loads(md["names"]) != list(info.model.names):
            problems.append("class names differ from bundle.json")
        if md.get("imgsz") and json.loads(md["imgsz"]) != [w, h]:
            problems.append(f"imgsz {md['imgsz']} differs from bundle.json {w}x{h}")
        if md.get("input_format") and md["input_format"] != g.input_format:
            problems.append(f"input_format {md['input_format']} differs from bundle.json {g.input_format}")
        reference_mode = g.target == "cpu" and g.form is not None and g.form in ("u8s8", "u8s8_rr", "u8u8", "s8s8") \
            and g.form not in exact_here
        sess = ort_session(path, threads=threads, optimization="disable" if reference_mode else "all")
        inp = sess.get_inputs()[0]
        want = [bn, h, w, 3] if g.input_format == "uint8_nhwc" else [bn, 3, h, w]
        if list(inp.shape) != want or inp.name != g.input_name:
            problems.append(f"input {inp.name} {inp.shape}, expected {g.input_name} {want}")
        ys = []
        if not problems:
            for i in range(0, len(frames), bn):  # a batch-N graph: N frames per run, the last run padded
                chunk = list(frames[i : i + bn])
                used = len(chunk)
                chunk += [chunk[-1]] * (bn - used)
                y = sess.run(None, {INPUT_NAME: to_graph_input(np.stack(chunk), g.input_format, g.channels)})[0]
                if list(y.shape) != [bn, n_rows, nc + 5]:
                    problems.append(f"output shape {list(y.shape)}, expected [{bn}, {n_rows}, {nc + 5}]")
                    break
                if not np.all(np.isfinite(y)):
                    problems.append("output has non-finite values")
                    break
                ys.extend(y[:used])
        if problems:
            ok = False
            lines.append(f"  {key:12s} {g.file}: FAIL: " + "; ".join(problems))
        else:
            outs[key] = ys
            note = " (run as its Q/DQ reference: not exact on this CPU)" if reference_mode else ""
            lines.append(f"  {key:12s} {g.file}: {g.form or g.precision} {g.input_format} {g.channels}: runs on "
                         f"{len(ys)} frame(s), output [{bn}, {n_rows}, {nc + 5}]{note}")
    if not with_objects:
        return ok, lines
    for key, ys in outs.items():
        g = info.graphs[key]
        size = b.size(g)
        rk = refs.get(size)
        if rk is None or rk == key or rk not in outs:
            continue
        ref_g = info.graphs[rk]
        thr = np.array([(ref_g.thresholds or info.thresholds).get(n, 0.25) for n in info.model.names], np.float32)
        low = np.clip(thr - MAX_SCORE_DIFF, 0.0, 1.0)  # the margin: see Comparison
        gs = geoms[size][1]
        c = compare_detections(detections_of(outs[rk], low, gs, info.nms.iou, info.nms.max_det),
                               detections_of(ys, low, gs, info.nms.iou, info.nms.max_det), thr)
        bad = c.failures()
        ok = ok and not bad
        lines.append(f"  {key:12s} vs {rk}: {c.line()}: " + ("ok" if not bad else "FAIL (" + "; ".join(bad) + ")"))
    return ok, lines


def run(args) -> int:
    root = Path(args.bundle)
    ok, lines = verify(root, args.images, args.threads, args.image, args.max_images)
    print("\n".join(lines))
    print("verify: ok" if ok else "verify: FAILED")
    return 0 if ok else 1
