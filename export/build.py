"""``edge-export build``: a checkpoint in, a verified deployment bundle out. It composes
export.pipeline's stages (load -> channel pruning -> recovery fine-tune -> SiLU->ReLU -> recovery
fine-tune -> FP32 ONNX -> INT8 for ``cpu`` and ``tensorrt``, per input size of the ladder), records
each in the stage table (export.stagetable: mAP with ``--data``, the ``--max-drop`` gate), chooses
the INT8 precision, and writes the bundle (graphs, TensorRT files, report.md, bundle.json) into a
temporary folder beside ``--out`` that is renamed at the end: a build that fails leaves nothing at
``--out``. docs/export.md describes the stages and the options.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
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
from earlap.errors import OptionError
from edge.bundle import file_entry, load_bundle, sha256_file
from edge.isa import exact_forms, form_isa, host_isa
from export import bundle as bw
from export import pipeline
from export import quantize as qz
from export import tensorrt as trt
from export.calibration import list_calibration_images, load_letterboxed
from export.onnx_export import check_imgsz, full_check, metadata, save_onnx, set_metadata, tool_version
from export.options import DEFAULT_IMGSZ, BuildOptions, for_cli, options_from_args
from export.prune import count_macs, count_params
from export.report import cpu_name, render_report
from export.stagetable import StageTable, accuracy, check_drop, losses
from models.data import load_data_config
from models.distributed import AMP_MODES, resolve_amp, resolve_device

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
    p.add_argument("--graph-batch", default="", metavar="N,...",
                   help="also write every graph of every rung at these static batch sizes (e.g. 5: one run for five "
                        "cameras; the daemon's batch plan runs it); the batch-1 graphs are always written. (--batch is "
                        "the fine-tune's batch)")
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
    t.add_argument("--lr0", type=float, metavar="LR",
                   help="fine-tune learning rate (SGD, cosine over the fine-tune; default 0.002: export.pipeline.recovery_recipe)")
    t.add_argument("--distill", action=argparse.BooleanOptionalAction, default=True,
                   help="the fine-tunes also learn the unpruned original's head outputs (models.distill; default on)")
    t.add_argument("--distill-weight", type=float, default=1.0, metavar="W",
                   help="weight of the distillation loss against the label loss (default 1.0)")
    t.add_argument("--workers", type=int, default=2, metavar="K", help="data loading threads (default 2)")
    t.add_argument("--device", default="auto",
                   help="fine-tunes and torch evaluations: auto (CUDA if available, else CPU), cpu, cuda or cuda:N "
                        "(the ONNX graphs run on the CPU)")
    t.add_argument("--amp", default="auto", choices=AMP_MODES,
                   help="fine-tune mixed precision: auto (as edge-models train's: fp16 on CUDA), off, fp16 (CUDA), "
                        "bf16 (AVX512-BF16/AMX CPUs)")
    t.add_argument("--val-images", type=int, metavar="N", help="evaluate on the first N val images only")
    t.add_argument("--report-split", default="auto", metavar="SPLIT",
                   help="also evaluate every stage and graph on this split, for reporting only (nothing is chosen on it): "
                        "auto (test when the dataset has one; default), none, or a split name of the dataset other than "
                        "train and val")
    t.add_argument("--report-images", type=int, metavar="N", help="report on the first N images of that split only (default all)")
    t.add_argument("--max-drop", type=float, metavar="POINTS", help="fail if a deliverable stage's mAP50 is more than POINTS (x100) below the original's")
    q = p.add_argument_group("INT8")
    q.add_argument("--int8", action="store_true", help="also write INT8 graphs (MinMax calibration unless --calibrate)")
    q.add_argument("--calib", metavar="DIR|DATA.yaml", help="calibration images: a folder, or a dataset (its train split)")
    q.add_argument("--calib-images", type=int, default=64, metavar="N", help="calibration images used, spread over the list (default 64)")
    q.add_argument("--calibrate", default="minmax", metavar="METHOD",
                   help="calibrator of both INT8 targets and the TensorRT cache: minmax (the paper's), entropy, "
                        "percentile[:P] (P in (0, 100], default 99.999) or distribution (default minmax)")
    q.add_argument("--targets", default="cpu,tensorrt", metavar="LIST", help="INT8 targets: cpu, tensorrt or both (default cpu,tensorrt)")
    q.add_argument("--int8-first-conv", choices=["auto", "int8", "fp32"], default="auto",
                   help="precision of the first convolution; auto: measured with --data (else int8) (default auto)")
    q.add_argument("--int8-detect", choices=["auto", "int8", "int8-float-out", "fp32"], default="auto",
                   help="Detect output convs: int8, int8 inputs/weights with float outputs, or fp32; auto: measured with --data "
                        "(else int8-float-out) (default auto)")
    q.add_argument("--int8-tolerance", type=float, default=0.5, metavar="POINTS",
                   help="auto precision: the fastest choice whose cpu INT8 mAP50 is within POINTS (x100) of the FP32 graph's (default 0.5)")
    q.add_argument("--fp32-layers", metavar="auto:POINTS|NAME,...",
                   help="more Conv layers kept in float (ONNX node names, e.g. /model.2/cv1/conv/Conv), or auto:POINTS: the fewest "
                        "that bring each cpu graph within POINTS (x100) of the FP32 graph's val mAP50 (greedy along "
                        "edge-export sensitivity's ranking; needs --data)")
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
    o.add_argument("--dla-core", metavar="N",
                   help="optional: build the TensorRT engines for DLA core N of a Jetson Xavier/Orin (trtexec --useDLACore=N; "
                        "recorded in bundle.json's tensorrt.dla); default: the GPU")
    o.add_argument("--no-gpu-fallback", dest="gpu_fallback", action="store_false", default=True,
                   help="with --dla-core: no --allowGPUFallback, so a layer the DLA cannot run fails the engine build "
                        "(default: such layers run on the GPU)")
    o.add_argument("--latency-runs", type=int, default=10, metavar="N", help="timed CPU runs per stage for report.md (0: skip; default 10)")
    o.add_argument("--threads", type=int, default=2, help="onnxruntime threads for latency and evaluation (default 2)")
    o.add_argument("--save-checkpoint", action="store_true", help="also write the final torch model as model.pt (project checkpoint)")
    o.add_argument("--seed", type=int, default=0, help="fine-tune seed (default 0)")


def check_inputs(out: Path, opts: BuildOptions) -> dict:
    """What the options point at (the output folder, the device and its precision, the dataset, the
    calibration images), checked before any work; the options themselves were checked when they
    were made. ``device``/``amp``: what the fine-tunes and torch evaluations run on and with
    (models.distributed: a device this machine lacks, or a precision it cannot run, is a UserError)."""
    if out.exists():
        raise OptionError("{out} " + str(out) + ": already exists; give a new folder (builds never overwrite a bundle)", "out")
    if not out.parent.exists():
        raise OptionError("{out} " + str(out) + f": parent folder {out.parent} does not exist; create it first", "out")
    device = resolve_device(opts.device)
    amp = resolve_amp(opts.amp, device) or "off"
    if opts.channels == "bgr" and not opts.image_input:
        log.info("channels bgr without image_input: the float graphs take BGR planes")
    data, report = None, None
    if opts.data:
        data = load_data_config(opts.data)
        data.images("val")
        if opts.epochs:
            data.images("train")
        report = opts.report_split
        if report == "auto":
            report = "test" if "test" in data.splits else None
        elif report == "none":
            report = None
        if report is not None:
            if report not in data.splits:
                raise OptionError("{report_split} " + f"{report}: {opts.data} has no such split (it has "
                                  f"{', '.join(data.splits)})", "report_split")
            data.images(report)
    calib = list_calibration_images(opts.calib, opts.calib_images) if opts.int8 else None
    return {"data": data, "calib": calib, "device": str(device), "amp": amp, "report_split": report}


# --------------------------------------------------------------------------------------------------
# fastest first: what a candidate keeps in float costs time on both targets
_CANDIDATES = [("int8", "int8"), ("int8", "int8-float-out"), ("fp32", "int8-float-out"), ("fp32", "fp32")]


def _choose_precision(opts, stages: StageTable, make, work: Path, input_format: str, names, ref_map50, exact: bool = True):
    """The INT8 precision (first conv, Detect convs): as given, or with ``auto`` and ``--data`` the
    fastest candidate whose cpu-graph (U8S8) mAP50 is within ``--int8-tolerance`` points of the FP32
    graph's; ``exact`` False (U8S8 may saturate on this CPU): evaluated as the Q/DQ reference.
    Returns (Precision, search rows, {target: graph already made})."""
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


def _check_fp32_names(model, names, imgsz) -> None:
    """``--fp32-layers NAME,...`` against the Conv nodes of the model's graph, before any work (an
    FP32 core at the smallest input: the node names do not depend on the size, pruning or the swap)."""
    s = int(max(model.stride))
    core = pipeline.core_graph(model, (s, s))
    convs = qz.quantizable_convs(core, qz.Precision("int8", "int8"))
    missing = [n for n in names if n not in convs]
    if missing:
        raise OptionError("{fp32_layers} " + f"{missing[0]!r}: the graph has no such Conv node; names look like {convs[1]!r} "
                          "(edge-export sensitivity lists them all)", "fp32_layers")


def _auto_fp32_layers(opts, stages: StageTable, make, work: Path, input_format: str, names, ref_map50, precision, form,
                      core_path, cache, frames, act, exact: bool, base_map50: float | None = None):
    """``--fp32-layers auto:POINTS`` for the cpu graph of ``form``: the layers export.sensitivity's
    greedy search keeps in float (``base_map50``: that graph's mAP50 without any, where the
    precision search measured it already). Returns (Precision, record)."""
    from export import sensitivity as sens

    def map50_of(layers):
        if not layers and base_map50 is not None:
            return base_map50
        prec = dataclasses.replace(precision, fp32_layers=precision.fp32_layers + tuple(layers))
        path = work / "candidate.onnx"
        save_onnx(make("cpu", prec, form), path)
        ev = stages.eval_graph(path, input_format, opts.channels, names, optimization="all" if exact else "disable")
        log.info("--fp32-layers auto, cpu %s: %d float layer(s): mAP50 %.4f (FP32 graph %.4f)", form, len(layers), ev.map50, ref_map50)
        return float(ev.map50)

    idx = np.unique(np.linspace(0, len(frames) - 1, min(sens.SCREEN_IMAGES, len(frames))).round().astype(int))
    spec = pipeline.GraphSpec("final", "cpu", form, per_channel=not opts.cpu_per_tensor, precision=precision, channels=opts.channels)
    res = sens.auto_fp32_layers(core_path, cache, spec, frames[idx], points=opts.fp32_auto, ref_map50=ref_map50, map50_of=map50_of,
                                act=act, exact=exact, threads=opts.threads)
    rec = {"form": form, "points": opts.fp32_auto, "layers": res["layers"], "map50": res["map50"], "met": res["met"],
           "trials": res["trials"], "search": "greedy along the screen's ranking, then a drop pass (export.sensitivity)"}
    if res["screen"] is not None:
        rec["screen_images"] = res["screen"]["images"]
        rec["ranking"] = [r["layer"] for r in sorted(res["screen"]["rows"], key=lambda r: -r["gain"])][: sens.AUTO_MAX_LAYERS]
    return dataclasses.replace(precision, fp32_layers=precision.fp32_layers + tuple(res["layers"])), rec


def _probe(path: Path):
    """The graph's output on a fixed input (to prove a rewrite changed nothing)."""
    from export.onnx_export import ort_session
    from export.report import graph_input

    sess = ort_session(path, threads=1)
    name, fmt, shape = graph_input(sess)
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, shape, dtype=np.uint8) if fmt == "uint8_nhwc" else rng.random(shape, dtype=np.float32)
    return sess.run(None, {name: x})[0]


def _model_stages(model, opts: BuildOptions, data, work: Path, stages: StageTable, notes: list, teacher, device: str = "auto",
                  amp: str = "auto"):
    """The torch stages, a row each: pruning (+ fine-tune), the swap (+ fine-tune); the --max-drop
    gate after each; the fine-tunes on ``device`` with ``amp``. Returns (model, pruning record, modules swapped)."""
    def tune(m, tag):
        rec: dict = {}
        m = pipeline.finetune(m, data, imgsz=opts.imgsz, epochs=opts.epochs, work=work, tag=tag, batch=opts.batch,
                              crop=opts.crop, workers=opts.workers, seed=opts.seed, val_images=opts.val_images,
                              lr0=opts.lr0, teacher=teacher, distill_weight=opts.distill_weight, device=device, amp=amp,
                              record=rec)
        return m, rec

    stages.add_torch("original", model, checked=False)
    prune_info = None
    if opts.prune_size is not None or opts.prune_macs is not None:
        res = pipeline.prune(model, size=opts.prune_size, macs=opts.prune_macs, round_to=opts.round_to, importance=opts.importance)
        prune_info = res.as_dict()
        prune_info["channels"] = res.channels
        model = res.model
        stages.add_torch("pruned", model, checked=not opts.epochs and not opts.relu, report=not opts.epochs)
        if res.achieved - res.target > 0.02:
            notes.append(f"pruning removed {res.achieved:.1%} of the {res.by} for a target of {res.target:.1%}: "
                         f"with round_to {opts.round_to} the steps are coarse on this model")
        if opts.epochs:
            model, rec = tune(model, "pruning")
            stages.add_torch("pruned + fine-tune", model, checked=not opts.relu, finetune=rec)
        check_drop(stages, opts.max_drop)
    n_swapped = 0
    if opts.relu:
        model, n_swapped = pipeline.swap(model)
        stages.add_torch("ReLU", model, checked=not opts.epochs, report=not opts.epochs)
        if opts.epochs:
            model, rec = tune(model, "relu")
            stages.add_torch("ReLU + fine-tune", model, checked=True, finetune=rec)
        check_drop(stages, opts.max_drop)
    return model, prune_info, n_swapped


def _batch_graphs(opts: BuildOptions, model, size, imgsz, rung_made, tmp: Path, work: Path, graphs: dict, engines: list,
                  made_by: dict, ranges) -> None:
    """``--graph-batch N``: every graph the rung made, again at static batch N, from a batch-N core
    with the batch-1 ranges (the same tensor names: export.pipeline.calibrate). Not evaluated again:
    each is run on N different frames against its batch-1 graph run N times (:func:`_same_per_image`)
    and carries that graph's accuracy, saying so. The TensorRT one is linted and gets an engine line."""
    if not opts.graph_batch:
        return
    sfx = bw.rung_suffix(size, imgsz)
    for n in opts.graph_batch:
        core_n = pipeline.core_file(model, work / f"core{sfx}-b{n}.onnx", size, batch=n, channels=opts.channels, opset=opts.opset)
        for key1, spec, md in rung_made:
            one = graphs[key1]
            proto = pipeline.make_graph(spec, core_n, ranges, act=model.act)
            set_metadata(proto, md or metadata(model, size, one["input_format"], opts.channels))
            key, fname = f"{key1}_b{n}", one["file"][: -len(".onnx")] + f"_b{n}.onnx"
            save_onnx(proto, tmp / fname)
            full_check(tmp / fname)
            diff = _same_per_image(tmp / one["file"], tmp / fname, n)
            entry = bw.graph_entry(tmp, key, file=fname, target=one["target"], size=size, form=one.get("form"),
                                   isa=one.get("isa"), input_format=one["input_format"], channels=one["channels"],
                                   quantization=one.get("quantization"), fp32_layers=one.get("fp32_layers"))
            entry["batch"] = n
            if one.get("accuracy"):
                entry["accuracy"] = {**one["accuracy"], "measured_on": key1, "per_image_max_rel_diff": diff}
            if one.get("thresholds"):
                entry["thresholds"] = dict(one["thresholds"])
            if one.get("report"):
                entry["report"] = {**one["report"], "measured_on": key1}
            graphs[key] = entry
            if spec.target == "tensorrt":
                lint = pipeline.lint_tensorrt(proto, opts.trt_version)  # raises on a violation; the record is the main graph's
                made_by["lint"] = {**lint, **made_by["lint"], "also": sorted({*made_by["lint"].get("also", []), key})}
                engines.append({"name": f"tensorrt_b{n}", "onnx": fname, "explicit": True, "int8": True,
                                "fp32_layers": one.get("quantization", {}).get("fp32_convs", [])})
            log.info("batch-%d graph %s: per-image outputs equal to %s's within %.2g", n, fname, one["file"], diff)


def _same_per_image(one_path: Path, n_path: Path, n: int) -> float:
    """The batch-``n`` graph on ``n`` different frames against the batch-1 graph on each: the largest
    difference relative to the output's magnitude; raises when it is not a float32 rounding
    difference (a batch graph that mixes images, or drops one)."""
    from export.onnx_export import ort_session
    from export.report import graph_input

    s1, sn = ort_session(one_path, threads=1), ort_session(n_path, threads=1)
    name, fmt, shape1 = graph_input(s1)
    rng = np.random.default_rng(0)
    shape = (n, *shape1[1:])
    x = rng.integers(0, 256, shape, dtype=np.uint8) if fmt == "uint8_nhwc" else rng.random(shape, dtype=np.float32)
    out_n = sn.run(None, {graph_input(sn)[0]: x})[0]
    out_1 = np.concatenate([s1.run(None, {name: x[i : i + 1]})[0] for i in range(n)])
    scale = max(1.0, float(np.abs(out_1).max()))
    diff = float(np.abs(out_n.astype(np.float64) - out_1).max()) / scale
    if not diff <= 1e-4:  # float32 kernels of another batch size differ by a few ulp, never by this
        raise RuntimeError(f"{n_path.name}: batch-{n} outputs differ from {one_path.name}'s per image by {diff:.3g} of their "
                           "magnitude; the batch graph is wrong")
    return diff


def _graphs(model, opts: BuildOptions, calib_images, imgsz, tmp: Path, work: Path, stages: StageTable, notes: list) -> dict:
    """The graphs, rung by rung (the main input size first): the FP32 graph (checked against torch),
    then with --int8 the ranges and each target's and form's graph (export.pipeline), each evaluated
    and entered; at the main size the precision choice, the TensorRT graph (linted) and the
    TensorRT/onnxruntime calibration files. Returns graphs, files, engines and the records."""
    params, gmacs = count_params(model), count_macs(model, imgsz) / 1e9
    input_format = "uint8_nhwc" if opts.image_input else "float32_nchw"
    rungs = [imgsz] + [check_imgsz(model, r) for r in opts.ladder]
    exact_here = set(exact_forms(host_isa()))
    made_by = {"graphs": {}, "files": {}, "engines": [], "lint": {}, "int8_choice": None, "calibration": None, "export": None}
    graphs, files, engines = made_by["graphs"], made_by["files"], made_by["engines"]
    # the one model of the build; the graph's channel order is the build's
    base_spec = pipeline.GraphSpec("final", image_input=opts.image_input, per_channel=not opts.cpu_per_tensor,
                                   channels=opts.channels)
    precision = None
    prec_of: dict = {}
    # the layers TensorRT keeps in float (both engines): the tensorrt graph's, else the first cpu form's
    trt_convs: list[str] = []
    (tmp / "tensorrt").mkdir()
    for ri, size in enumerate(rungs):
        main = ri == 0
        label = "" if main else f" {size[0]}x{size[1]}"
        key, fname = bw.graph_key("reference", None, size, imgsz)
        core_path = work / f"core{bw.rung_suffix(size, imgsz)}.onnx"
        e = pipeline.export_checked(model, tmp / fname, size, core_path=core_path, image_input=opts.image_input,
                                    channels=opts.channels, opset=opts.opset)
        made_by["export"] = made_by["export"] or e  # the main rung's export (its core feeds the TensorRT cache)
        row = stages.add_graph("FP32 ONNX" + label, tmp / fname, input_format, opts.channels, model.names, params, gmacs,
                               imgsz=size, checked=main)
        graphs[key] = bw.graph_entry(tmp, key, file=fname, target="reference", size=size, form="fp32",
                                     input_format=input_format, channels=opts.channels, **accuracy(stages, row))
        # what this rung made, for its batch-N twins: (key, spec, metadata)
        rung_made = [(key, dataclasses.replace(base_spec, target="fp32"), None)]
        if main:
            check_drop(stages, opts.max_drop)
        if not opts.int8:
            _batch_graphs(opts, model, size, imgsz, rung_made, tmp, work, graphs, engines, made_by, None)
            continue
        frames, bad = load_letterboxed(calib_images, size)
        if main:
            made_by["calibration"] = {"source": str(opts.calib), "images": int(len(frames)), "skipped": len(bad),
                                      "method": qz.calibrator_label(opts.calibrate),
                                      "letterbox": "edge.letterbox (pad 114, linear)"}
        method_tag = "" if opts.calibrate == "minmax" else "-" + opts.calibrate.replace(":", "-")
        cache = work / f"ranges{bw.rung_suffix(size, imgsz)}{method_tag}.json"
        log.info("calibrating on %d images at %dx%d (%s)", len(frames), size[0], size[1], qz.calibrator_label(opts.calibrate))
        pipeline.calibrate(core_path, frames, cache, channels=opts.channels, act=model.act, method=opts.calibrate)

        def make(target, prec, form="u8s8", core_path=core_path, cache=cache):
            spec = dataclasses.replace(base_spec, target=target, cpu_form=form, precision=prec)
            return pipeline.make_graph(spec, core_path, cache, act=model.act)

        made = {}
        if main:
            precision, search, made = _choose_precision(opts, stages, make, work, input_format, model.names,
                                                        ref_map50=row["map50"], exact=("u8s8" in exact_here))
            if opts.fp32_names:
                precision = dataclasses.replace(precision, fp32_layers=tuple(opts.fp32_names))
                made = {}  # the candidates were made without the list
            made_by["int8_choice"] = {"first_conv": precision.first_conv, "detect": precision.detect, "search": search,
                                      "tolerance_points": opts.int8_tolerance}
            if opts.fp32_names:
                made_by["int8_choice"]["fp32_layers"] = list(opts.fp32_names)
            if search:
                notes.append("INT8 precision chosen by measurement (cpu graph mAP50 on the val split): " + "; ".join(
                    f"first conv {c['first_conv']}, Detect {c['detect']}: {c['map50']:.4f}" for c in search)
                    + f" -> first conv {precision.first_conv}, Detect {precision.detect}")
            # per cpu form: the layers --fp32-layers auto keeps in float (the tensorrt graph and the
            # ladder take their form's, tensorrt the first form's); otherwise one precision for all
            prec_of = {f: precision for f in opts.cpu_forms}
            if opts.fp32_auto is not None:
                made_by["int8_choice"]["fp32_layers_auto"] = []
                measured = next((c["map50"] for c in search if (c["first_conv"], c["detect"]) == (precision.first_conv, precision.detect)),
                                None)  # the precision search's graph: the u8s8 form, evaluated as below
                for f in opts.cpu_forms:
                    prec_of[f], rec = _auto_fp32_layers(opts, stages, make, work, input_format, model.names, row["map50"], precision,
                                                        f, core_path, cache, frames, model.act, exact=f in exact_here,
                                                        base_map50=measured if f == "u8s8" else None)
                    made_by["int8_choice"]["fp32_layers_auto"].append(rec)
                    notes.append(f"--fp32-layers auto:{opts.fp32_auto:g}, cpu {f}: {len(rec['layers'])} layer(s) kept in float "
                                 f"({', '.join(rec['layers']) or 'none'}): mAP50 {rec['map50']:.4f} against FP32 {row['map50']:.4f}"
                                 + ("" if rec["met"] else " (NOT within: the most accurate set tried)"))
                if any(prec_of[f] != precision for f in opts.cpu_forms):
                    made = {}
        md = metadata(model, size, input_format, opts.channels)
        jobs = [("cpu", f) for f in opts.cpu_forms] if "cpu" in opts.targets else []
        if main and "tensorrt" in opts.targets:
            jobs.append(("tensorrt", None))
        for target, form in jobs:
            gprec = prec_of[form] if form else prec_of[opts.cpu_forms[0]] if "cpu" in opts.targets else precision
            q = (made.get(target) if form in (None, "u8s8") else None) or make(target, gprec, form or "u8s8")
            desc = qz.describe(target, gprec, len(frames), base_spec.per_channel, form or "u8s8", opts.calibrate,
                               fp32_convs=qz.float_convs(e["core"], gprec))
            set_metadata(q, {**md, "quantization": json.dumps(desc)})
            gkey, gname = bw.graph_key(target, form, size, imgsz)
            path = tmp / gname
            save_onnx(q, path)
            full_check(path)
            if target == "tensorrt":
                made_by["lint"] = pipeline.lint_tensorrt(q, opts.trt_version)
                engines.append({"name": "tensorrt", "onnx": path.name, "explicit": True, "int8": True,
                                "fp32_layers": desc.get("fp32_convs", [])})
            exact = target == "tensorrt" or form in exact_here
            stage = f"INT8 {target}" + ("" if form in (None, "u8s8") else f" {form}") + label
            grow = stages.add_graph(stage, path, input_format, opts.channels, model.names, params, gmacs,
                                    imgsz=size, checked=main, exact_here=exact)
            graphs[gkey] = bw.graph_entry(
                tmp, gkey, file=gname, target=target, size=size, form=form or "trt_s8s8",
                isa=form_isa(form) if form else None, input_format=input_format, channels=opts.channels,
                quantization=desc, fp32_layers=qz.fp32_layers(e["core"], gprec), **accuracy(stages, grow))
            if target == "tensorrt":
                trt_convs = desc.get("fp32_convs", [])
            rung_made.append((gkey, dataclasses.replace(base_spec, target=target, cpu_form=form or "u8s8", precision=gprec),
                              {**md, "quantization": json.dumps(desc)}))
        _batch_graphs(opts, model, size, imgsz, rung_made, tmp, work, graphs, engines, made_by, cache)
        if main:
            if "tensorrt" not in opts.targets:
                trt_convs = qz.float_convs(e["core"], prec_of.get(opts.cpu_forms[0], precision))
            check_drop(stages, opts.max_drop)
            # TensorRT implicit-INT8 calibration cache for the FP32 graph, and onnxruntime's tables.
            ranges = qz.trt_cache_ranges(qz.load_ranges(cache), e["core"], precision)
            rename = {"images": "images_nchw"} if opts.image_input else {}
            trt.write_trt_cache(ranges, tmp / "tensorrt" / "fp32.calib", opts.trt_version, rename=rename)
            trt.write_ort_tables(cache, tmp / "tensorrt" / "ort")
            files["tensorrt_calibration_cache"] = "tensorrt/fp32.calib"
            for name in ("calibration.json", "calibration.flatbuffers", "calibration.cache"):
                files[f"ort_{name.replace('.', '_')}"] = f"tensorrt/ort/{name}"
            engines.append({"name": "reference", "onnx": "fp32.onnx", "explicit": False, "int8": True, "calib": "tensorrt/fp32.calib",
                            "fp32_layers": trt_convs})
    if not opts.int8:
        engines.append({"name": "reference", "onnx": "fp32.onnx", "explicit": False, "int8": False})
    if len(rungs) > 1 or len(opts.cpu_forms) > 1 or opts.graph_batch:
        _share_weights(tmp, graphs, files, notes)
    if opts.dla_core is not None:
        held = sorted({n for e in engines for n in e.get("fp32_layers") or ()})
        notes.append(f"TensorRT engines for DLA core {opts.dla_core}, " + (
            "layers the DLA cannot run on the GPU (--allowGPUFallback)" if opts.gpu_fallback else
            "no GPU fallback" + (f": the {len(held)} layer(s) held in FP32 ({', '.join(held)}) cannot run on the DLA "
                                 "(FP16/INT8 only), so the engine build will fail; rebuild without --no-gpu-fallback" if held else "")))
        if held and not opts.gpu_fallback:
            log.warning("--dla-core %d --no-gpu-fallback: %d layer(s) held in FP32 cannot run on the DLA; the engine build "
                        "on the Jetson will fail", opts.dla_core, len(held))
    trt.write_build_script(tmp / "tensorrt" / "build_engine.sh", engines, opts.workspace_mib, dla_core=opts.dla_core,
                           gpu_fallback=opts.gpu_fallback)
    files["tensorrt_build_script"] = "tensorrt/build_engine.sh"
    return made_by


def _share_weights(tmp: Path, graphs: dict, files: dict, notes: list) -> None:
    """The cpu and reference graphs keep their weights once, in the bundle's weights file; each
    rewritten graph is checked to compute what it computed before, bit for bit."""
    shared = [g["file"] for g in graphs.values() if g["target"] != "tensorrt"]
    before = {f: _probe(tmp / f) for f in shared}
    info_w = bw.share_weights(tmp, shared)
    for f in shared:
        if not np.array_equal(_probe(tmp / f), before[f]):
            raise AssertionError(f"{f} changed when its weights moved to {bw.WEIGHTS_FILE}")
    for g in graphs.values():
        if g["file"] in shared:
            g.update(file_entry(tmp, g["file"]))
    files["weights"] = bw.WEIGHTS_FILE
    notes.append(f"weights shared by the {len(shared)} cpu/reference graphs: {info_w['tensors']} tensors in "
                 f"{bw.WEIGHTS_FILE}; {info_w['bytes_before'] / 1e6:.1f} MB -> {info_w['bytes_after'] / 1e6:.1f} MB")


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
    model = pipeline.load(weights, cfg=opts.cfg, nc=opts.nc)
    imgsz = check_imgsz(model, opts.imgsz)
    # the unpruned original teaches the recovery fine-tunes (its own copy: pruning works in place)
    teacher = copy.deepcopy(model).eval() if opts.epochs and opts.distill else None
    if data is not None and data.nc != model.nc:
        raise OptionError("{data} " + f"{opts.data}: {data.nc} classes but the model has nc={model.nc}; give the model's dataset", "data")
    if data is not None:
        model.names = list(data.names)
    source_sha = sha256_file(weights)
    original_act = model.act
    if opts.fp32_names:
        _check_fp32_names(model, opts.fp32_names, imgsz)

    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    work = Path(tempfile.mkdtemp(prefix="edge-export-work-"))
    device, amp = checked["device"], checked["amp"]
    stages = StageTable(imgsz, opts.threads, opts.latency_runs, data, opts.val_images, opts.workers, work, progress=True,
                        device=device, report_split=checked["report_split"], report_images=opts.report_images)
    notes: list[str] = []
    try:
        model, prune_info, n_swapped = _model_stages(model, opts, data, work, stages, notes, teacher, device, amp)
        model.eval()
        params, gmacs = count_params(model), count_macs(model, imgsz) / 1e9
        stages.act = str(model.act)
        made = _graphs(model, opts, checked["calib"], imgsz, tmp, work, stages, notes)
        graphs, files, exp = made["graphs"], made["files"], made["export"]
        calib_info, int8_choice = made["calibration"], made["int8_choice"]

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
            "data": str(opts.data) if opts.data else None, "split": "val", "report_split": stages.report_split,
            "losses": losses(stages.rows),
            "settings": _settings(opts, prune_info, n_swapped, calib_info, int8_choice, device=device, amp=amp),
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
            "finetune": {"epochs": opts.epochs, "batch": opts.batch, "crop": opts.crop, "seed": opts.seed,
                         "device": device, "amp": amp, **_recipe_record(opts),
                         "distill": {"teacher": "the unpruned original (SiLU)", "weight": opts.distill_weight} if teacher is not None else None}
            if opts.epochs else None,
            "calibration": calib_info,
            "int8_precision": int8_choice,
            "export": {"exporter": "torchscript", "opset": opts.opset, "onnx_vs_torch": exp["diff"], "image_input": opts.image_input,
                       "channels": opts.channels},
            "lint": made["lint"],
            "thresholds_from": thr_from if ev is not None else None,
            "map50": {r["stage"]: r["map50"] for r in stages.rows},
            "map50_95": {r["stage"]: r["map50_95"] for r in stages.rows},
            "report_split": stages.report_split,
            "build_seconds": round(time.time() - t_start, 1),
        }
        bw.write(tmp, model=bw.model_info(model, params, gmacs), imgsz=imgsz, graphs=graphs, thresholds=thresholds,
                 files=files, provenance=json_safe(provenance), stages=json_safe(stages.rows), tool_version=tool_version(),
                 selection={"max_drop_points": float(opts.int8_tolerance)},
                 # GPU bundles carry no tensorrt key: a robot runtime older than the key still reads them
                 tensorrt=None if opts.dla_core is None else bw.tensorrt_section(opts.dla_core, opts.gpu_fallback))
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


def _recipe_record(opts) -> dict:
    """The recovery fine-tunes' schedule (export.pipeline.recovery_recipe), for the provenance."""
    return pipeline.recipe_record(pipeline.recovery_recipe(opts.epochs, opts.batch, opts.lr0))


def _settings(opts, prune_info, n_swapped, calib_info, int8_choice, *, device: str, amp: str) -> dict:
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
        r = _recipe_record(opts)
        s["fine-tune"] = (f"{opts.epochs} epochs per recovery stage, batch {opts.batch}" + (f", crops {opts.crop[0]}x{opts.crop[1]}" if opts.crop else "")
                          + f", SGD lr0 {r['lr0']:g} {r['schedule']} to {r['lrf']:g} x, warm-up {r['warmup_epochs']:g} epoch(s)"
                          + (f", distilled from the original (weight {opts.distill_weight:g})" if opts.distill else ", no distillation")
                          + f", on {device} (amp {amp})")
    if calib_info:
        s["calibration"] = f"{calib_info['method']} over {calib_info['images']} letterboxed images from {calib_info['source']}"
        s["INT8 targets"] = ", ".join(targets)
        s["INT8 cpu forms"] = ",".join(opts.cpu_forms)
        if int8_choice:
            how = "measured" if int8_choice["search"] else "given"
            s["INT8 precision"] = f"first conv {int8_choice['first_conv']}, Detect convs {int8_choice['detect']} ({how})"
            if int8_choice.get("fp32_layers"):
                s["INT8 fp32 layers"] = ", ".join(int8_choice["fp32_layers"]) + " (--fp32-layers)"
            for rec in int8_choice.get("fp32_layers_auto", []):
                s[f"INT8 fp32 layers, cpu {rec['form']}"] = (", ".join(rec["layers"]) or "none") + f" (auto:{rec['points']:g})"
    return s


def run(args) -> int:
    """``edge-export build``: the flags are the options (export.options), errors spelled as flags."""
    opts = options_from_args(args)
    try:
        build(args.weights, args.out, opts, command="edge-export build " + " ".join(sys.argv[2:]))
    except OptionError as exc:
        raise for_cli(exc) from None
    return 0
