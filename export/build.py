"""``edge-export build``: a checkpoint in, a verified deployment bundle out.

Stages (each optional, in this order): load -> channel pruning -> recovery fine-tune -> SiLU->ReLU
-> recovery fine-tune -> FP32 ONNX -> INT8 (MinMax) for ``cpu`` and ``tensorrt``. With ``--data``
every stage is evaluated (mAP50, mAP50-95); ``--max-drop`` fails the build when a deliverable stage
lost more mAP50 points than allowed. Everything is written into a temporary folder beside
``--out`` and renamed at the end: a build that fails leaves nothing at ``--out``.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import models
from earlap.atomic import atomic_write_text, default_file_mode, json_safe
from edge.bundle import file_entry, load_bundle, sha256_file
from edge.isa import exact_forms, form_isa, host_isa
from export import bundle as bw
from export import quantize as qz
from export import tensorrt as trt
from export.activation import swap_to_relu
from export.calibration import CalibrationReader, list_calibration_images, load_letterboxed
from export.lint import lint_model
from export.onnx_export import (attach_image_input, check_imgsz, export_fp32, full_check, metadata, save_onnx, set_metadata,
                                tool_version)
from earlap.errors import OptionError, UserError
from export.options import DEFAULT_IMGSZ, BuildOptions, for_cli, options_from_args
from export.prune import count_macs, count_params, prune_to_target
from export.report import cpu_name, render_report
from models.data import load_data_config

log = logging.getLogger("export.build")

# --------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("weights", metavar="WEIGHTS", help="checkpoint: upstream .pt, project checkpoint, or a state_dict (with --cfg/--nc)")
    p.add_argument("--out", required=True, metavar="DIR", help="bundle folder to create (must not exist)")
    p.add_argument("--cfg", metavar="NAME", help="model config for a bare state_dict (yolov5n ... yolov5x6 or a YAML)")
    p.add_argument("--nc", type=int, metavar="N", help="number of classes for a bare state_dict")
    p.add_argument("--imgsz", type=int, nargs=2, metavar=("W", "H"), default=list(DEFAULT_IMGSZ),
                   help="static network input, multiples of the largest stride (default 1280 768)")
    p.add_argument("--ladder", default="", metavar="WxH,...",
                   help="also write the fp32 and cpu graphs at these smaller input sizes (rungs the daemon may choose "
                        "to hold its rate on a slower CPU), e.g. 960x576,640x384")
    g = p.add_argument_group("pruning")
    mx = g.add_mutually_exclusive_group()
    mx.add_argument("--prune-size", type=float, metavar="R", help="remove this fraction of the parameters (e.g. 0.225)")
    mx.add_argument("--prune-macs", type=float, metavar="R", help="remove this fraction of the MACs")
    g.add_argument("--round-to", type=int, default=32, metavar="K", help="pruned channel counts are multiples of K (default 32)")
    g.add_argument("--importance", choices=["l2", "bn"], default="l2", help="channel importance: l2 weight norm (default) or bn scale")
    p.add_argument("--relu", action="store_true", help="replace SiLU with ReLU everywhere")
    t = p.add_argument_group("evaluation and recovery fine-tune")
    t.add_argument("--data", metavar="DATA.yaml", help="dataset: evaluate every stage on its val split, fine-tune on its train split")
    t.add_argument("--epochs", type=int, default=0, metavar="E", help="recovery fine-tune epochs after pruning and after the swap (default 0: none)")
    t.add_argument("--batch", type=int, default=8, metavar="B", help="fine-tune batch size (default 8)")
    t.add_argument("--crop", type=int, nargs=2, metavar=("W", "H"), help="fine-tune on native-scale crops of this size (faster on CPUs)")
    t.add_argument("--lr0", type=float, metavar="LR", help="fine-tune initial learning rate (default: models' default)")
    t.add_argument("--distill", action=argparse.BooleanOptionalAction, default=True,
                   help="the fine-tunes also learn the unpruned original's head outputs (models.distill; default on)")
    t.add_argument("--distill-weight", type=float, default=1.0, metavar="W",
                   help="weight of the distillation loss against the label loss (default 1.0)")
    t.add_argument("--workers", type=int, default=2, metavar="K", help="data loading threads (default 2)")
    t.add_argument("--val-images", type=int, metavar="N", help="evaluate on the first N val images only")
    t.add_argument("--max-drop", type=float, metavar="POINTS", help="fail if a deliverable stage's mAP50 is more than POINTS (x100) below the original's")
    q = p.add_argument_group("INT8")
    q.add_argument("--int8", action="store_true", help="also write INT8 graphs (MinMax calibration)")
    q.add_argument("--calib", metavar="DIR|DATA.yaml", help="calibration images: a folder, or a dataset (its train split)")
    q.add_argument("--calib-images", type=int, default=64, metavar="N", help="calibration images used, spread over the list (default 64)")
    q.add_argument("--targets", default="cpu,tensorrt", metavar="LIST", help="INT8 targets: cpu, tensorrt or both (default cpu,tensorrt)")
    q.add_argument("--int8-first-conv", choices=["auto", "int8", "fp32"], default="auto",
                   help="precision of the first convolution; auto: measured with --data (else int8) (default auto)")
    q.add_argument("--int8-detect", choices=["auto", "int8", "int8-float-out", "fp32"], default="auto",
                   help="Detect output convs: int8, int8 inputs/weights with float outputs, or fp32; auto: measured with --data "
                        "(else int8-float-out) (default auto)")
    q.add_argument("--int8-tolerance", type=float, default=0.5, metavar="POINTS",
                   help="auto precision: the fastest choice whose cpu INT8 mAP50 is within POINTS (x100) of the FP32 graph's (default 0.5)")
    q.add_argument("--cpu-per-tensor", action="store_true", help="cpu target: per-tensor weight scales (default per-channel)")
    q.add_argument("--cpu-forms", default="u8s8,u8s8_rr", metavar="LIST",
                   help="INT8 forms of the cpu graph: u8s8 (fastest with VNNI), u8s8_rr (7-bit weights: exact without VNNI), "
                        "u8u8, s8s8 (default u8s8,u8s8_rr; docs/export.md has the measurements)")
    o = p.add_argument_group("graph")
    o.add_argument("--image-input", action="store_true", help="graphs take uint8 NHWC letterboxed frames (cast/scale/transpose inside)")
    o.add_argument("--channels", choices=["rgb", "bgr"], default="rgb", help="channel order the graphs take; bgr folds the swap into the first conv (default rgb)")
    o.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17; TensorRT 8.5 reads up to 17) (default 17)")
    o.add_argument("--trt-version", choices=["8.5", "10"], default="8.5", help="TensorRT rule set for lint and the cache header (default 8.5)")
    o.add_argument("--workspace-mib", type=int, default=2048, help="TensorRT builder workspace in the build script (default 2048)")
    o.add_argument("--latency-runs", type=int, default=10, metavar="N", help="timed CPU runs per stage for report.md (0: skip; default 10)")
    o.add_argument("--threads", type=int, default=2, help="onnxruntime threads for latency and evaluation (default 2)")
    o.add_argument("--save-checkpoint", action="store_true", help="also write the final torch model as model.pt (project checkpoint)")
    o.add_argument("--seed", type=int, default=0, help="fine-tune seed (default 0)")


def check_inputs(out: Path, opts: BuildOptions) -> dict:
    """What the options point at (the output folder, the dataset, the calibration images), checked
    before any work; the options themselves were checked when they were made."""
    if out.exists():
        raise OptionError("{out} " + str(out) + ": already exists; give a new folder (builds never overwrite a bundle)", "out")
    if not out.parent.exists():
        raise OptionError("{out} " + str(out) + f": parent folder {out.parent} does not exist; create it first", "out")
    if opts.channels == "bgr" and not opts.image_input:
        log.info("channels bgr without image_input: the float graphs take BGR planes")
    data = None
    if opts.data:
        data = load_data_config(opts.data)
        data.images("val")
        if opts.epochs:
            data.images("train")
    calib = list_calibration_images(opts.calib, opts.calib_images) if opts.int8 else None
    return {"data": data, "calib": calib}


# --------------------------------------------------------------------------------------------------
class _Stages:
    def __init__(self, imgsz, threads, runs, data, val_images, workers, work: Path, progress: bool):
        self.rows: list[dict] = []
        self.imgsz = imgsz
        self.threads = threads
        self.runs = runs
        self.data = data
        self.val_images = val_images
        self.workers = workers
        self.work = work
        self.progress = progress
        self.evals: dict[str, object] = {}
        self.act = None  # activation of the exported model (graph rows)

    def eval_torch(self, model):
        from models.evaluate import evaluate

        if self.data is None:
            return None
        return evaluate(model, self.data, imgsz=self.imgsz, batch=4, workers=self.workers, thresholds=False,
                        progress=self.progress, max_images=self.val_images)

    def eval_graph(self, path, input_format, channels, names, imgsz=None, optimization: str = "all"):
        """mAP of a graph on val at ``imgsz`` (default the main size). ``optimization="disable"``
        evaluates Q/DQ as float arithmetic: what the graph computes on a CPU where its form is exact."""
        from export.report import onnx_predictor
        from models.evaluate import evaluate

        if self.data is None:
            return None
        pred = onnx_predictor(path, input_format, channels, threads=self.threads, optimization=optimization)
        return evaluate(pred, self.data, imgsz=tuple(imgsz or self.imgsz), batch=4, workers=self.workers, thresholds=True,
                        input_format="uint8_nhwc_bgr", progress=self.progress, max_images=self.val_images, names=names)

    def torch_latency(self, model):
        from export.onnx_export import export_core, prepare_for_export, save_onnx
        from export.report import latency_ms

        if self.runs <= 0:
            return None
        p = self.work / "latency.onnx"
        save_onnx(export_core(prepare_for_export(model), self.imgsz), p)
        try:
            return latency_ms(p, self.runs, self.threads)
        finally:
            p.unlink(missing_ok=True)

    def add_torch(self, name: str, model, checked: bool):
        from export.prune import count_macs, count_params

        t0 = time.time()
        ev = self.eval_torch(model)
        row = {
            "stage": name, "kind": "torch", "act": str(model.act), "params": count_params(model),
            "gmacs": count_macs(model, self.imgsz) / 1e9, "file": None,
            "size_mb": count_params(model) * 4 / 1e6,
            "map50": None if ev is None else float(ev.map50), "map50_95": None if ev is None else float(ev.map),
            "latency_ms": self.torch_latency(model), "checked": bool(checked),
        }
        self.rows.append(row)
        self.evals[name] = ev
        log.info("stage %-28s params %s  mAP50 %s  mAP50-95 %s  latency %s ms  (%.0fs)", name, f"{row['params']:,}",
                 _f4(row["map50"]), _f4(row["map50_95"]), _f1(row["latency_ms"]), time.time() - t0)
        return row

    def add_graph(self, name: str, path: Path, input_format, channels, names, params, gmacs, *, imgsz=None,
                  checked: bool = True, exact_here: bool = True):
        from export.report import latency_ms

        t0 = time.time()
        ev = self.eval_graph(path, input_format, channels, names, imgsz, "all" if exact_here else "disable")
        row = {
            "stage": name, "kind": "onnx", "act": self.act, "params": params, "gmacs": gmacs, "file": path.name,
            "size_mb": path.stat().st_size / 1e6,
            "map50": None if ev is None else float(ev.map50), "map50_95": None if ev is None else float(ev.map),
            "latency_ms": latency_ms(path, self.runs, self.threads), "checked": bool(checked),
            "imgsz": list(imgsz or self.imgsz), "evaluated_as": "fused" if exact_here else "qdq-reference",
        }
        self.rows.append(row)
        self.evals[name] = ev
        log.info("stage %-28s %s  %.2f MB  mAP50 %s  mAP50-95 %s  latency %s ms  (%.0fs)", name, path.name, row["size_mb"],
                 _f4(row["map50"]), _f4(row["map50_95"]), _f1(row["latency_ms"]), time.time() - t0)
        return row


def _f4(v):
    return "-" if v is None else f"{v:.4f}"


def _f1(v):
    return "-" if v is None else f"{v:.1f}"


def _check_drop(stages: _Stages, max_drop: float | None) -> None:
    if max_drop is None or not stages.rows or stages.rows[0]["map50"] is None:
        return
    ref = stages.rows[0]["map50"]
    for row in stages.rows[1:]:
        if not row["checked"] or row["map50"] is None:
            continue
        drop = 100.0 * (ref - row["map50"])
        if drop > max_drop:
            raise UserError(
                f"stage '{row['stage']}' has mAP50 {row['map50']:.4f}, {drop:.2f} points below the original's {ref:.4f} "
                f"(--max-drop {max_drop:g}); no bundle written: fine-tune longer (--epochs), prune less, or keep layers in float"
            )


def _losses(rows: list[dict]) -> list[tuple[str, float]]:
    """mAP50 change of each step, in points (the main input size; other rungs trade accuracy for speed
    by design and are not export losses)."""
    main = next((r["imgsz"] for r in rows if r.get("imgsz")), None)
    rows = [r for r in rows if r.get("imgsz") in (None, main)]
    out = []
    by = {r["stage"]: r for r in rows}
    prev = None
    for r in rows:
        if r["map50"] is None:
            continue
        if r["kind"] == "onnx" and r["stage"] != "FP32 ONNX":
            base = by.get("FP32 ONNX")
            if base and base["map50"] is not None:
                out.append((f"{r['stage']} vs FP32 ONNX", 100.0 * (r["map50"] - base["map50"])))
            continue
        if prev is not None:
            out.append((f"{prev['stage']} -> {r['stage']}", 100.0 * (r["map50"] - prev["map50"])))
        prev = r
    if rows and rows[0]["map50"] is not None:
        for r in rows[1:]:
            if r["kind"] == "onnx" and r["map50"] is not None and r["stage"] != "FP32 ONNX":
                out.append((f"original -> {r['stage']} (total)", 100.0 * (r["map50"] - rows[0]["map50"])))
    return out


# fastest first: what a candidate keeps in float costs time on both targets
_CANDIDATES = [("int8", "int8"), ("int8", "int8-float-out"), ("fp32", "int8-float-out"), ("fp32", "fp32")]


def _choose_precision(opts, stages: "_Stages", make, work: Path, input_format: str, names, ref_map50, exact: bool = True):
    """The INT8 precision (first conv, Detect convs): as given, or with ``auto`` and ``--data`` the
    fastest candidate whose cpu-graph (U8S8) mAP50 is within ``--int8-tolerance`` points of the FP32
    graph's; ``exact`` False (U8S8 may saturate on this CPU): evaluated as the Q/DQ reference.
    Returns (Precision, search rows, {target: graph already made})."""
    from export import quantize as qz
    from export.onnx_export import save_onnx

    fc, det = opts.int8_first_conv, opts.int8_detect
    cands = [c for c in _CANDIDATES if fc in ("auto", c[0]) and det in ("auto", c[1])]
    if not cands:  # e.g. --int8-detect int8 --int8-first-conv fp32
        cands = [(fc, det)]
    if stages.data is None or ref_map50 is None or len(cands) == 1:
        first = cands[0] if len(cands) == 1 else ("int8" if fc == "auto" else fc, "int8-float-out" if det == "auto" else det)
        return qz.Precision(*first), [], {}
    search = []
    best = None
    for c in cands:
        prec = qz.Precision(*c)
        g = make("cpu", prec)
        path = work / "candidate.onnx"
        save_onnx(g, path)
        ev = stages.eval_graph(path, input_format, opts.channels, names, optimization="all" if exact else "disable")
        row = {"first_conv": c[0], "detect": c[1], "map50": float(ev.map50), "map50_95": float(ev.map)}
        search.append(row)
        log.info("INT8 precision candidate: first conv %s, Detect %s: mAP50 %.4f (FP32 graph %.4f)", c[0], c[1], ev.map50, ref_map50)
        if best is None or row["map50"] > best[1]["map50"]:
            best = (prec, row, g)
        if 100.0 * (ref_map50 - row["map50"]) <= opts.int8_tolerance:
            return prec, search, {"cpu": g} if "cpu" in opts.targets else {}
    return best[0], search, {"cpu": best[2]} if "cpu" in opts.targets else {}


def _accuracy(stages: "_Stages", row: dict) -> dict:
    """``accuracy`` and ``thresholds`` of a graph entry from its stage row (nothing without --data)."""
    ev = stages.evals.get(row["stage"])
    if ev is None:
        return {}
    acc = {"split": "val", "images": int(ev.n_images), "map50": float(ev.map50), "map50_95": float(ev.map),
           "evaluated_as": row.get("evaluated_as", "fused")}
    return {"accuracy": acc, "thresholds": dict(ev.thresholds)}


def _probe(path: Path):
    """The graph's output on a fixed input (to prove a rewrite changed nothing)."""
    from export.onnx_export import ort_session
    from export.report import graph_input

    sess = ort_session(path, threads=1)
    name, fmt, shape = graph_input(sess)
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, shape, dtype=np.uint8) if fmt == "uint8_nhwc" else rng.random(shape, dtype=np.float32)
    return sess.run(None, {name: x})[0]


def _finetune(model, opts, data, work: Path, tag: str, teacher=None):
    from models.train import train

    for p in model.parameters():  # a model that came out of an EMA has requires_grad off
        p.requires_grad_(True)
    kw = {}
    if opts.lr0 is not None:
        kw["lr0"] = opts.lr0
    if teacher is not None:
        kw.update(teacher=teacher, distill_weight=opts.distill_weight)
    res = train(model, data, imgsz=tuple(opts.imgsz), epochs=opts.epochs, out=work / f"finetune-{tag}", batch=opts.batch,
                crop=tuple(opts.crop) if opts.crop else None, workers=opts.workers, seed=opts.seed,
                final_eval=False, val_images=opts.val_images, progress=True,
                provenance={"stage": f"edge-export recovery fine-tune after {tag}"}, **kw)
    return res.model


def build(weights, out, opts: BuildOptions | None = None, *, command: str | None = None) -> Path:
    """Build the bundle of checkpoint ``weights`` into the new folder ``out`` (module doc); ``command``:
    the command line to record in the provenance (the CLI's)."""
    t_start = time.time()
    opts = opts or BuildOptions()
    out = Path(out)
    checked = check_inputs(out, opts)
    data = checked["data"]
    if not Path(weights).is_file():
        raise OptionError("{weights} " + str(weights) + ": no such file", "weights")
    model = models.load_model(weights, cfg=opts.cfg, nc=opts.nc)
    imgsz = check_imgsz(model, opts.imgsz)
    # the unpruned original teaches the recovery fine-tunes (its own copy: pruning works in place)
    teacher = copy.deepcopy(model).eval() if opts.epochs and opts.distill else None
    if data is not None and data.nc != model.nc:
        raise OptionError("{data} " + f"{opts.data}: {data.nc} classes but the model has nc={model.nc}; give the model's dataset", "data")
    if data is not None:
        model.names = list(data.names)
    source_sha = sha256_file(weights)
    original_act = model.act

    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    work = Path(tempfile.mkdtemp(prefix="edge-export-work-"))
    stages = _Stages(imgsz, opts.threads, opts.latency_runs, data, opts.val_images, opts.workers, work, progress=True)
    notes: list[str] = []
    try:
        stages.add_torch("original", model, checked=False)
        prune_info = None
        if opts.prune_size is not None or opts.prune_macs is not None:
            res = prune_to_target(model, size=opts.prune_size, macs=opts.prune_macs, round_to=opts.round_to,
                                  importance=opts.importance)
            prune_info = res.as_dict()
            prune_info["channels"] = res.channels
            model = res.model
            stages.add_torch("pruned", model, checked=not opts.epochs and not opts.relu)
            if res.achieved - res.target > 0.02:
                notes.append(f"pruning removed {res.achieved:.1%} of the {res.by} for a target of {res.target:.1%}: "
                             f"with round_to {opts.round_to} the steps are coarse on this model")
            if opts.epochs:
                model = _finetune(model, opts, data, work, "pruning", teacher)
                stages.add_torch("pruned + fine-tune", model, checked=not opts.relu)
            _check_drop(stages, opts.max_drop)
        n_swapped = 0
        if opts.relu:
            model, n_swapped = swap_to_relu(model)
            stages.add_torch("ReLU", model, checked=not opts.epochs)
            if opts.epochs:
                model = _finetune(model, opts, data, work, "relu", teacher)
                stages.add_torch("ReLU + fine-tune", model, checked=True)
            _check_drop(stages, opts.max_drop)
        model.eval()
        params, gmacs = count_params(model), count_macs(model, imgsz) / 1e9
        stages.act = str(model.act)

        # ---- the graphs, rung by rung (the main input size first) -------------------------------
        input_format = "uint8_nhwc" if opts.image_input else "float32_nchw"
        rungs = [imgsz] + [check_imgsz(model, r) for r in opts.ladder]
        cpu_forms = opts.cpu_forms
        exact_here = set(exact_forms(host_isa()))
        graphs: dict = {}
        files: dict[str, str] = {}
        lint_report = {}
        int8_choice = None
        calib_info = None
        precision = None
        (tmp / "tensorrt").mkdir()
        engines = []
        exp = None
        for ri, size in enumerate(rungs):
            label = "" if ri == 0 else f" {size[0]}x{size[1]}"
            key, fname = bw.graph_key("reference", None, size, imgsz)
            fp32_path = tmp / fname
            e = export_fp32(model, fp32_path, size, image_input=opts.image_input, channels=opts.channels, opset=opts.opset)
            exp = exp or e  # the main rung's export (its core feeds the TensorRT cache and the report)
            core_path = work / f"core{bw.rung_suffix(size, imgsz)}.onnx"
            save_onnx(e["core"], core_path)
            row = stages.add_graph("FP32 ONNX" + label, fp32_path, input_format, opts.channels, model.names, params, gmacs,
                                   imgsz=size, checked=ri == 0)
            graphs[key] = bw.graph_entry(tmp, key, file=fname, target="reference", size=size, form="fp32",
                                         input_format=input_format, channels=opts.channels,
                                         **_accuracy(stages, row))
            if ri == 0:
                _check_drop(stages, opts.max_drop)
            if not opts.int8:
                continue
            frames, bad = load_letterboxed(checked["calib"], size)
            if ri == 0:
                calib_info = {"source": str(opts.calib), "images": int(len(frames)), "skipped": len(bad), "method": "MinMax",
                              "letterbox": "edge.letterbox (pad 114, linear)"}
            reader = CalibrationReader(frames, input_format="float32_nchw", channels=opts.channels)
            cache = work / f"ranges{bw.rung_suffix(size, imgsz)}.json"
            op_types = qz.OP_TYPES if model.act == "relu" else qz.OP_TYPES_SILU
            log.info("calibrating on %d images at %dx%d (MinMax)", len(frames), size[0], size[1])
            qz.calibration_cache(core_path, reader, cache, op_types)
            per_channel = not opts.cpu_per_tensor

            def make(target, prec, form="u8s8", core_path=core_path, cache=cache, op_types=op_types):
                g = qz.quantize_core(core_path, None, target, cache, prec, op_types=op_types, per_channel_cpu=per_channel,
                                     form=form)
                fold = target == "cpu" and form != "s8s8"
                return attach_image_input(g, fold_first_q=fold) if opts.image_input else g

            made = {}
            if ri == 0:
                precision, search, made = _choose_precision(opts, stages, make, work, input_format, model.names,
                                                            ref_map50=row["map50"], exact=("u8s8" in exact_here))
                int8_choice = {"first_conv": precision.first_conv, "detect": precision.detect, "search": search,
                               "tolerance_points": opts.int8_tolerance}
                if search:
                    notes.append("INT8 precision chosen by measurement (cpu graph mAP50 on the val split): " + "; ".join(
                        f"first conv {c['first_conv']}, Detect {c['detect']}: {c['map50']:.4f}" for c in search)
                        + f" -> first conv {precision.first_conv}, Detect {precision.detect}")
            md = metadata(model, size, input_format, opts.channels)
            jobs = [("cpu", f) for f in cpu_forms] if "cpu" in opts.targets else []
            if ri == 0 and "tensorrt" in opts.targets:
                jobs.append(("tensorrt", None))
            for target, form in jobs:
                q = (made.get(target) if form in (None, "u8s8") else None) or make(target, precision, form or "u8s8")
                desc = qz.describe(target, precision, len(frames), per_channel, form or "u8s8")
                set_metadata(q, {**md, "quantization": json.dumps(desc)})
                gkey, gname = bw.graph_key(target, form, size, imgsz)
                path = tmp / gname
                save_onnx(q, path)
                full_check(path)
                if target == "tensorrt":
                    problems = lint_model(q, trt_version=opts.trt_version)
                    if problems:  # our own output must pass our own lint: a bug otherwise
                        raise AssertionError("the tensorrt graph fails lint: " + "; ".join(map(str, problems[:5])))
                    lint_report = {"trt_version": opts.trt_version, "violations": 0}
                    engines.append({"name": "tensorrt", "onnx": path.name, "explicit": True, "int8": True})
                exact = target == "tensorrt" or form in exact_here
                stage = f"INT8 {target}" + ("" if form in (None, "u8s8") else f" {form}") + label
                grow = stages.add_graph(stage, path, input_format, opts.channels, model.names, params, gmacs,
                                        imgsz=size, checked=ri == 0, exact_here=exact)
                graphs[gkey] = bw.graph_entry(
                    tmp, gkey, file=gname, target=target, size=size, form=form or "trt_s8s8",
                    isa=form_isa(form) if form else None, input_format=input_format, channels=opts.channels,
                    quantization=desc, fp32_layers=qz.fp32_layers(e["core"], precision), **_accuracy(stages, grow))
            if ri == 0:
                _check_drop(stages, opts.max_drop)
                # TensorRT implicit-INT8 calibration cache for the FP32 graph, and onnxruntime's tables.
                ranges = qz.trt_cache_ranges(qz.load_ranges(cache), e["core"], precision)
                rename = {"images": "images_nchw"} if opts.image_input else {}
                trt.write_trt_cache(ranges, tmp / "tensorrt" / "fp32.calib", opts.trt_version, rename=rename)
                trt.write_ort_tables(cache, tmp / "tensorrt" / "ort")
                files["tensorrt_calibration_cache"] = "tensorrt/fp32.calib"
                for name in ("calibration.json", "calibration.flatbuffers", "calibration.cache"):
                    files[f"ort_{name.replace('.', '_')}"] = f"tensorrt/ort/{name}"
                engines.append({"name": "reference", "onnx": "fp32.onnx", "explicit": False, "int8": True, "calib": "tensorrt/fp32.calib"})
        if not opts.int8:
            engines.append({"name": "reference", "onnx": "fp32.onnx", "explicit": False, "int8": False})
        if len(rungs) > 1 or len(cpu_forms) > 1:
            shared = [g["file"] for g in graphs.values() if g["target"] != "tensorrt"]
            before = {f: _probe(tmp / f) for f in shared}
            info_w = bw.share_weights(tmp, shared)
            for f in shared:  # the rewritten graphs compute what they computed before, bit for bit
                if not np.array_equal(_probe(tmp / f), before[f]):
                    raise AssertionError(f"{f} changed when its weights moved to {bw.WEIGHTS_FILE}")
            for g in graphs.values():
                if g["file"] in shared:
                    g.update(file_entry(tmp, g["file"]))
            files["weights"] = bw.WEIGHTS_FILE
            notes.append(f"weights shared by the {len(shared)} cpu/reference graphs: {info_w['tensors']} tensors in "
                         f"{bw.WEIGHTS_FILE}; {info_w['bytes_before'] / 1e6:.1f} MB -> {info_w['bytes_after'] / 1e6:.1f} MB")
        trt.write_build_script(tmp / "tensorrt" / "build_engine.sh", engines, opts.workspace_mib)
        files["tensorrt_build_script"] = "tensorrt/build_engine.sh"

        if opts.save_checkpoint:
            models.save_checkpoint(model, tmp / "model.pt", provenance={"source_sha256": source_sha, "built_by": "edge-export build"})
            files["checkpoint"] = "model.pt"

        # ---- thresholds, report, bundle.json -----------------------------------------------------
        thr_from = next((k for k in ("cpu", "tensorrt", "reference") if k in graphs), "reference")
        stage_of = {"cpu": "INT8 cpu", "tensorrt": "INT8 tensorrt", "reference": "FP32 ONNX"}
        ev = stages.evals.get(stage_of[thr_from])
        thresholds = dict(ev.thresholds) if ev is not None else {}
        import onnxruntime

        info = {
            "title": f"{model.cfg.get('name', 'custom')} ({model.nc} classes) -> {out.name}",
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "tool_version": tool_version(), "source": str(weights), "source_sha256": source_sha,
            "stages": stages.rows, "imgsz": imgsz, "threads": opts.threads, "latency_runs": opts.latency_runs,
            "cpu": cpu_name(), "ort_version": onnxruntime.__version__,
            "data": str(opts.data) if opts.data else None, "split": "val",
            "losses": _losses(stages.rows),
            "settings": _settings(opts, prune_info, n_swapped, calib_info, int8_choice),
            "graphs": graphs, "notes": notes + [f"onnxruntime vs torch (FP32): {exp['diff']}"],
        }
        atomic_write_text(tmp / "report.md", render_report(info))
        files["report"] = "report.md"
        provenance = {
            "source": {"path": str(weights), "sha256": source_sha, "act": original_act},
            "command": command,
            "options": opts.model_dump(mode="json"),
            "data": str(Path(opts.data).resolve()) if opts.data else None,
            "pruning": prune_info,
            "relu": {"swapped_modules": n_swapped} if opts.relu else None,
            "finetune": {"epochs": opts.epochs, "batch": opts.batch, "crop": opts.crop, "lr0": opts.lr0, "seed": opts.seed,
                         "distill": {"teacher": "the unpruned original (SiLU)", "weight": opts.distill_weight} if teacher is not None else None}
            if opts.epochs else None,
            "calibration": calib_info,
            "int8_precision": int8_choice,
            "export": {"exporter": "torchscript", "opset": opts.opset, "onnx_vs_torch": exp["diff"], "image_input": opts.image_input,
                       "channels": opts.channels},
            "lint": lint_report,
            "thresholds_from": thr_from if ev is not None else None,
            "map50": {r["stage"]: r["map50"] for r in stages.rows},
            "map50_95": {r["stage"]: r["map50_95"] for r in stages.rows},
            "build_seconds": round(time.time() - t_start, 1),
        }
        bw.write(tmp, model=bw.model_info(model, params, gmacs), imgsz=imgsz, graphs=graphs, thresholds=thresholds,
                 files=files, provenance=_json_clean(provenance), stages=_json_clean(stages.rows), tool_version=tool_version(),
                 selection={"max_drop_points": float(opts.int8_tolerance)})
        load_bundle(tmp, verify=True)  # what the robot will do
        os.chmod(tmp, default_file_mode(executable=True))
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    log.info("bundle written to %s in %.0f s", out, time.time() - t_start)
    return out


def _settings(opts, prune_info, n_swapped, calib_info, int8_choice=None) -> dict:
    targets = opts.targets
    s = {"imgsz": f"{opts.imgsz[0]}x{opts.imgsz[1]}", "input": "uint8 NHWC (in-graph preprocessing)" if opts.image_input else "float32 NCHW",
         "channels": opts.channels}
    if prune_info:
        s["pruning"] = (f"{prune_info['by']} target -{prune_info['target']:.1%}, achieved -{prune_info['achieved']:.2%} "
                        f"(uniform ratio {prune_info['ratio']:.4f}, importance {prune_info['importance']}, round_to {prune_info['round_to']})")
    if opts.ladder:
        rungs = ",".join(f"{w}x{h}" for w, h in opts.ladder)
        s["ladder"] = f"{opts.imgsz[0]}x{opts.imgsz[1]} (main), {rungs}: fp32 and cpu graphs at each; tensorrt at the main size"
    if opts.relu:
        s["activation"] = f"SiLU -> ReLU ({n_swapped} modules)"
    if opts.epochs:
        s["fine-tune"] = (f"{opts.epochs} epochs per recovery stage, batch {opts.batch}" + (f", crops {opts.crop[0]}x{opts.crop[1]}" if opts.crop else "")
                          + (f", distilled from the original (weight {opts.distill_weight:g})" if opts.distill else ", no distillation"))
    if calib_info:
        s["calibration"] = f"MinMax over {calib_info['images']} letterboxed images from {calib_info['source']}"
        s["INT8 targets"] = ", ".join(targets)
        s["INT8 cpu forms"] = ",".join(opts.cpu_forms)
        if int8_choice:
            how = "measured" if int8_choice["search"] else "given"
            s["INT8 precision"] = f"first conv {int8_choice['first_conv']}, Detect convs {int8_choice['detect']} ({how})"
    return s


def _json_clean(obj):
    return json_safe(obj)


def run(args) -> int:
    """``edge-export build``: the flags are the options (export.options), errors spelled as flags."""
    opts = options_from_args(args)
    try:
        build(args.weights, args.out, opts, command="edge-export build " + " ".join(sys.argv[2:]))
    except OptionError as exc:
        raise for_cli(exc) from None
    return 0
