"""``edge-export sensitivity``: which convolutions cost accuracy in INT8, and the fewest to keep in float.

For every Conv node the quantizer quantizes (:func:`export.quantize.quantizable_convs`) two INT8
variants of the same graph (same ranges, target, form and precision as the INT8 graph under study)
are made with onnxruntime's own options: the layer **left in float** (``nodes_to_exclude``, the
mechanism of ``--int8-first-conv fp32``: :attr:`export.quantize.Precision.fp32_layers`) and the layer
**alone quantized** (``nodes_to_quantize``). Each runs on a few calibration frames against the FP32
graph; the error is :func:`output_error` (class confidences, where detections live). This is the
cheap screen: one quantization and a few runs per variant. The layers are ranked by how much error
leaving them in float removes (``gain`` = all-INT8 error - error with that layer float; the alone
error breaks ties and is reported beside it). Only the ``top`` K of that ranking get the expensive
measurement, val mAP50 with the layer in float.

:func:`choose_fp32_layers` is the ``auto:POINTS`` search of ``--fp32-layers`` (``edge-export build``
and this command): greedy along the ranking (add the next layer until the INT8 graph's val mAP50 is
within POINTS x 0.01 of the FP32 graph's), then one pass that drops every chosen layer the target
holds without. Greedy, so not a proof of the global minimum: no chosen layer can be dropped alone,
and no shorter prefix of the ranking meets the target.

The source is a bundle (its FP32 graph, its ranges from ``tensorrt/ort/calibration.json`` and its
cpu graph's precision: the all-INT8 variant is the bundle's cpu graph, which is checked) or a
checkpoint (exported and calibrated here). Results: ``sensitivity.json``, ``sensitivity.md`` and
``sensitivity.png`` (matplotlib, the bench extra, where installed) in ``--out`` (default
``BUNDLE/sensitivity``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator

from earlap.errors import OptionError, UserError

log = logging.getLogger("export.sensitivity")

#: a row counts for the output error where either graph gives some class a confidence >= this (the
#: robot's per-class thresholds are ~0.2-0.5; rows far below every threshold never become detections)
CONF_FLOOR = 0.01
#: what :func:`output_error` measures, in one line (tables and JSON)
METRIC = ("mean |confidence difference| (objectness x class score, every class) vs the FP32 graph, over the rows "
          f"where either graph scores a class >= {CONF_FLOOR}")
#: calibration frames each screen variant runs on
SCREEN_IMAGES = 4
#: layers of the ranking whose val mAP50 is measured
DEFAULT_TOP = 4
#: ``auto``: layers of the ranking the greedy search tries at most
AUTO_MAX_LAYERS = 8


# --------------------------------------------------------------------------------------------- errors
def output_error(y: np.ndarray, ref: np.ndarray, floor: float = CONF_FLOOR) -> float:
    """How far a decoded output ``y`` (B, N, 5 + nc) is from ``ref``: the mean absolute difference
    of the class confidences (objectness x class score) over the rows where either scores some
    class >= ``floor``, every class of those rows. 0 for equal outputs (or nothing above the floor)."""
    cy = y[..., 4:5].astype(np.float64) * y[..., 5:]
    cr = ref[..., 4:5].astype(np.float64) * ref[..., 5:]
    live = (cy.max(-1) >= floor) | (cr.max(-1) >= floor)
    if not live.any():
        return 0.0
    return float(np.abs(cy[live] - cr[live]).mean())


def parse_fp32_layers(text) -> float | list[str] | None:
    """``--fp32-layers``: ``auto:POINTS`` (POINTS > 0, a float), or a comma list of Conv node names;
    None for nothing. ValueError (one line, without the flag) otherwise."""
    if text is None:
        return None
    if not isinstance(text, str):
        names = [str(t).strip() for t in text if str(t).strip()]
        if not names:
            raise ValueError("give auto:POINTS or Conv node names, e.g. /model.2/cv1/conv/Conv")
        return list(dict.fromkeys(names))
    t = text.strip()
    if t.lower().startswith("auto"):
        _, sep, arg = t.partition(":")
        if not sep or not arg.strip():
            raise ValueError(f"{text!r}: give auto:POINTS, e.g. auto:0.5 (mAP50 points x 0.01 from FP32)")
        try:
            p = float(arg)
        except ValueError:
            raise ValueError(f"{text!r}: POINTS {arg!r} is not a number; e.g. auto:0.5") from None
        if not np.isfinite(p) or p <= 0:
            raise ValueError(f"{text!r}: POINTS must be a number > 0, e.g. auto:0.5")
        return p
    names = [n.strip() for n in t.split(",") if n.strip()]
    if not names:
        raise ValueError(f"{text!r}: give auto:POINTS or Conv node names, e.g. /model.2/cv1/conv/Conv")
    return list(dict.fromkeys(names))


# --------------------------------------------------------------------------------------------- screen
def _session(proto_or_path, threads: int, exact: bool):
    from export.onnx_export import ort_session

    src = proto_or_path.SerializeToString() if hasattr(proto_or_path, "SerializeToString") else proto_or_path
    return ort_session(src, threads=threads, optimization="all" if exact else "disable")


def _run(sess, xs) -> np.ndarray:
    return np.concatenate([sess.run(None, {"images": x})[0] for x in xs], 0)


def screen(core, ranges, spec, frames, *, layers=None, modes=("float", "alone"), act: str = "relu", threads: int = 2,
           exact: bool = True, progress: bool = True) -> dict:
    """The cheap screen: for each layer (default every quantizable Conv of ``spec``'s precision),
    the :func:`output_error` on ``frames`` (letterboxed uint8 BGR) of the INT8 graph of ``spec``
    with that layer left in float (``float``) and with it alone quantized (``alone``), against the
    FP32 core. ``exact`` False: Q/DQ evaluated as float arithmetic (the form may saturate here).
    Returns ``{"all_int8_error", "images", "rows": [...], "ranking": [layer, ...]}``."""
    import onnx
    from tqdm import tqdm

    from export import pipeline
    from export import quantize as qz
    from export.onnx_export import to_graph_input

    core = Path(core)
    proto = onnx.load(str(core))
    prec = spec.precision or qz.Precision()
    layers = list(layers) if layers is not None else [n for n in qz.quantizable_convs(proto, prec) if n not in prec.fp32_layers]
    xs = [to_graph_input(f[None], "float32_nchw", spec.channels) for f in frames]
    ref = _run(_session(str(core), threads, True), xs)
    fspec = dataclasses.replace(spec, image_input=False)
    base = _run(_session(pipeline.quantize(fspec, core, ranges, act=act), threads, exact), xs)
    all_err = output_error(base, ref)
    rows = []
    bar = tqdm(total=len(layers) * len(modes), desc="sensitivity screen", unit="graph", disable=not progress, leave=False,
               file=sys.stderr)
    for i, name in enumerate(layers):
        row = {"layer": name, "order": i}
        if "float" in modes:
            p = dataclasses.replace(prec, fp32_layers=prec.fp32_layers + (name,))
            y = _run(_session(pipeline.quantize(dataclasses.replace(fspec, precision=p), core, ranges, act=act), threads, exact), xs)
            row["float_error"] = output_error(y, ref)
            row["gain"] = all_err - row["float_error"]
            bar.update()
        if "alone" in modes:
            y = _run(_session(pipeline.quantize(fspec, core, ranges, act=act, nodes_to_quantize=[name]), threads, exact), xs)
            row["alone_error"] = output_error(y, ref)
            bar.update()
        rows.append(row)
    bar.close()
    return {"all_int8_error": all_err, "images": len(frames), "metric": METRIC,
            "rows": rows, "ranking": rank(rows)}


def rank(rows) -> list[str]:
    """Layers, most sensitive first: the error leaving it in float removes (``gain``), then its
    error when alone quantized (rows without a measure count as 0)."""
    return [r["layer"] for r in sorted(rows, key=lambda r: (-r.get("gain", 0.0), -r.get("alone_error", 0.0), r["order"]))]


# --------------------------------------------------------------------------------------------- auto
def within(map50: float, ref_map50: float, points: float) -> bool:
    """``map50`` at most ``points`` x 0.01 below ``ref_map50``."""
    return 100.0 * (ref_map50 - map50) <= points + 1e-9


def choose_fp32_layers(order, map50_of: Callable[[tuple], float], ref_map50: float, points: float,
                       max_layers: int = AUTO_MAX_LAYERS) -> dict:
    """The ``auto:POINTS`` search: the fewest layers of ``order`` (most sensitive first) to keep in
    float so that ``map50_of(layers)`` (val mAP50 of the INT8 graph with ``layers`` float) is within
    ``points`` of ``ref_map50``. Greedy: the first prefix of ``order`` (at most ``max_layers`` long)
    that meets the target, then each of its layers is dropped where the target holds without it.
    Returns ``{"layers", "map50", "met", "trials": [{"layers", "map50"}, ...]}``; when no prefix
    meets it, ``met`` is False and ``layers`` the most accurate set tried."""
    memo: dict[frozenset, float] = {}
    trials = []
    rank_of = {n: i for i, n in enumerate(order)}

    def f(layers) -> float:
        key = frozenset(layers)
        if key not in memo:
            ordered = tuple(sorted(key, key=rank_of.get))
            memo[key] = float(map50_of(ordered))
            trials.append({"layers": list(ordered), "map50": memo[key]})
        return memo[key]

    chosen: list[str] = []
    if within(f(()), ref_map50, points):
        return {"layers": [], "map50": memo[frozenset()], "met": True, "trials": trials}
    met = False
    for name in list(order)[:max_layers]:
        chosen.append(name)
        if within(f(chosen), ref_map50, points):
            met = True
            break
    if not met:
        best = max(trials, key=lambda t: (t["map50"], -len(t["layers"])))
        return {"layers": best["layers"], "map50": best["map50"], "met": False, "trials": trials}
    for name in list(chosen):  # the drop pass: a layer the target holds without goes
        rest = [n for n in chosen if n != name]
        if len(rest) < len(chosen) and within(f(rest), ref_map50, points):
            chosen = rest
    return {"layers": chosen, "map50": f(chosen), "met": True, "trials": trials}


def auto_fp32_layers(core, ranges, spec, frames, *, points: float, ref_map50: float, map50_of, act: str = "relu",
                     threads: int = 2, exact: bool = True, max_layers: int = AUTO_MAX_LAYERS, progress: bool = True,
                     layers=None) -> dict:
    """``--fp32-layers auto:POINTS`` for the INT8 graph of ``spec``: nothing when it is already
    within ``points`` of ``ref_map50``, else the screen (``float`` mode) ranks the layers and
    :func:`choose_fp32_layers` walks the ranking with ``map50_of`` (the caller's val evaluation).
    Returns choose_fp32_layers' dict plus ``screen`` (None when not needed)."""
    from export import quantize as qz

    memo = {}

    def m(layers):
        key = tuple(layers)
        if key not in memo:
            memo[key] = float(map50_of(key))
        return memo[key]

    base = m(())
    if within(base, ref_map50, points):
        return {"layers": [], "map50": base, "met": True, "trials": [{"layers": [], "map50": base}], "screen": None}
    sc = screen(core, ranges, spec, frames, layers=layers, modes=("float",), act=act, threads=threads, exact=exact,
                progress=progress)
    prec = spec.precision or qz.Precision()
    res = choose_fp32_layers(sc["ranking"], lambda ls: m(tuple(prec.fp32_layers) + tuple(ls)), ref_map50, points,
                             max_layers=max_layers)
    res["screen"] = {k: v for k, v in sc.items() if k != "ranking"}
    return res


# --------------------------------------------------------------------------------------------- the command
class SensitivityOptions(BaseModel):
    """What ``edge-export sensitivity`` does (docs/export.md, "sensitivity"); a flag per field."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    data: str
    out: str | None = None
    calib: str | None = None
    calib_images: int = 64
    imgsz: tuple[int, int] = (1280, 768)
    cfg: str | None = None
    nc: int | None = None
    form: str | None = None
    top: int = DEFAULT_TOP
    screen_images: int = SCREEN_IMAGES
    modes: str = "float,alone"
    layers: str | None = None
    val_images: int | None = None
    fp32_layers: str | None = None
    latency_runs: int = 20
    threads: int = 2
    workers: int = 2

    @model_validator(mode="after")
    def _check(self):
        from export.quantize import CPU_FORMS

        for name, low in (("top", 0), ("screen_images", 1), ("calib_images", 1), ("latency_runs", 0), ("threads", 1),
                          ("workers", 0)):
            if getattr(self, name) < low:
                raise OptionError("{%s} {v}: must be >= {low}" % name, name, v=getattr(self, name), low=low)
        if self.val_images is not None and self.val_images < 1:
            raise OptionError("{val_images} {v}: must be >= 1", "val_images", v=self.val_images)
        if self.form is not None and self.form not in CPU_FORMS:
            raise OptionError("{form} {v!r}: give a cpu INT8 form: {forms}", "form", v=self.form, forms=", ".join(CPU_FORMS))
        modes = [m.strip() for m in self.modes.split(",") if m.strip()]
        if not modes or set(modes) - {"float", "alone"}:
            raise OptionError("{modes} {v!r}: give float, alone or float,alone", "modes", v=self.modes)
        try:
            fl = parse_fp32_layers(self.fp32_layers)
        except ValueError as exc:
            raise OptionError("{fp32_layers} {why}", "fp32_layers", why=exc) from None
        if isinstance(fl, list):
            raise OptionError("{fp32_layers}: this command takes auto:POINTS only (names go to edge-export build)", "fp32_layers")
        return self


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="BUNDLE_OR_WEIGHTS", help="a bundle folder (edge-export build) or a checkpoint")
    p.add_argument("--data", required=True, metavar="DATA.yaml", help="dataset: val split for mAP50 (and train split for calibration)")
    p.add_argument("--out", metavar="DIR", help="where the table, JSON and plot go (default BUNDLE/sensitivity; required for weights)")
    p.add_argument("--top", type=int, default=DEFAULT_TOP, metavar="K",
                   help=f"val mAP50 only for the K layers the screen ranks highest (default {DEFAULT_TOP}; 0: none)")
    p.add_argument("--screen-images", type=int, default=SCREEN_IMAGES, metavar="N",
                   help=f"calibration frames each screen variant runs on (default {SCREEN_IMAGES})")
    p.add_argument("--modes", default="float,alone", metavar="LIST",
                   help="screen variants: float (the layer left in float), alone (only the layer quantized) (default both)")
    p.add_argument("--layers", metavar="NAME,...", help="screen only these Conv nodes (default every quantizable one)")
    p.add_argument("--form", metavar="FORM", help="cpu INT8 form studied (default: the bundle's cpu graph's form, or "
                                                  "u8s8_rr where that is not exact on this CPU; u8s8_rr for weights)")
    p.add_argument("--val-images", type=int, metavar="N", help="mAP50 on the first N val images (default: as the bundle was evaluated; all)")
    p.add_argument("--fp32-layers", metavar="auto:POINTS",
                   help="also choose the fewest layers keeping the INT8 graph within POINTS of FP32, write that graph and time it against all-INT8")
    p.add_argument("--latency-runs", type=int, default=20, metavar="N", help="interleaved timed runs for --fp32-layers (default 20)")
    p.add_argument("--calib", metavar="DIR|DATA.yaml", help="calibration images for weights (default --data's train split)")
    p.add_argument("--calib-images", type=int, default=64, metavar="N", help="calibration images for weights (default 64)")
    p.add_argument("--imgsz", type=int, nargs=2, metavar=("W", "H"), default=[1280, 768], help="input size for weights (default 1280 768)")
    p.add_argument("--cfg", metavar="NAME", help="model config for a bare state_dict")
    p.add_argument("--nc", type=int, metavar="N", help="number of classes for a bare state_dict")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")
    p.add_argument("--workers", type=int, default=2, help="data loading threads (default 2)")


@dataclasses.dataclass
class _Source:
    kind: str  # bundle | weights
    core: Path
    ranges: Path
    spec: object  # export.pipeline.GraphSpec of the INT8 graph studied
    act: str
    imgsz: tuple[int, int]
    names: list[str]
    calib_frames: np.ndarray
    val_images: int | None
    bundle_graph: Path | None = None
    bundle_map50: dict | None = None
    info: dict = dataclasses.field(default_factory=dict)


def _bundle_source(root: Path, opts: SensitivityOptions, work: Path) -> _Source:
    import onnx
    from onnxruntime.quantization import CalibrationMethod
    from onnxruntime.quantization.calibrate import TensorData, TensorsData, save_tensors_data

    from edge.bundle import load_bundle
    from edge.isa import exact_forms, host_isa
    from export import pipeline
    from export import quantize as qz
    from export.calibration import list_calibration_images, load_letterboxed
    from export.onnx_export import detach_image_input, read_metadata, save_onnx

    b = load_bundle(root, verify=True)
    graphs = b.info.graphs
    if "reference" not in graphs or "cpu" not in graphs:
        raise UserError(f"{root}: the bundle has no reference and cpu graphs (it has {', '.join(graphs)}); build it with --int8")
    ref, cpu = graphs["reference"], graphs["cpu"]
    proto = onnx.load(str(b.path(ref)))
    md = read_metadata(proto)
    core = work / "core.onnx"
    save_onnx(detach_image_input(proto), core)
    cal = root / "tensorrt" / "ort" / "calibration.json"
    qrec = dict(cpu.quantization or {})
    label = str(qrec.get("calibration", "MinMax"))
    method = {"MinMax": CalibrationMethod.MinMax, "Entropy": CalibrationMethod.Entropy,
              "Distribution": CalibrationMethod.Distribution}.get(label, CalibrationMethod.Percentile)
    ranges = work / "ranges.json"
    if not cal.is_file():
        raise UserError(f"{cal}: missing; the bundle's ranges are needed (rebuild the bundle with --int8)")
    raw = json.loads(cal.read_text())
    save_tensors_data(TensorsData(method, {k: TensorData(lowest=np.array(v["lowest"]["data"], np.float32).reshape(()),
                                                          highest=np.array(v["highest"]["data"], np.float32).reshape(()))
                                           for k, v in raw.items()}), ranges)
    here = set(exact_forms(host_isa()))
    forms = [g.form for g in graphs.values() if g.target == "cpu" and g.width in (None, cpu.width) and g.height in (None, cpu.height)]
    form = opts.form or (cpu.form if cpu.form in here else next((f for f in forms if f in here), "u8s8_rr"))
    prec = qz.Precision(qrec.get("first_conv", "int8"), qrec.get("detect", "int8-float-out"), tuple(qrec.get("fp32_layers", ())))
    per_channel = "per-tensor" not in str(qrec.get("weights", ""))
    spec = pipeline.GraphSpec("bundle", "cpu", form, image_input=ref.input_format == "uint8_nhwc", per_channel=per_channel,
                              precision=prec, channels=ref.channels)
    prov = b.info.provenance or {}
    calib = (prov.get("calibration") or {}).get("source") or opts.data
    w, h = int(ref.width or b.info.input.width), int(ref.height or b.info.input.height)
    files = list_calibration_images(calib, opts.screen_images)
    frames, _ = load_letterboxed(files, (w, h))
    same = [k for k, g in graphs.items() if g.target == "cpu" and g.form == form and (g.width, g.height) == (cpu.width, cpu.height)]
    acc = {k: graphs[k].accuracy for k in ["reference"] + same if graphs[k].accuracy}
    val = opts.val_images or (ref.accuracy.images if ref.accuracy else None)
    return _Source("bundle", core, ranges, spec, md.get("act", "relu"), (w, h), list(b.info.model.names), frames, val,
                   bundle_graph=b.path(graphs[same[0]]) if same else None,
                   bundle_map50={k: a.map50 for k, a in acc.items()},
                   info={"bundle": str(root), "graph": same[0] if same else None, "ranges": str(cal.relative_to(root))})


def _weights_source(path: Path, opts: SensitivityOptions, work: Path) -> _Source:
    from edge.isa import exact_forms, host_isa
    from export import pipeline
    from export import quantize as qz
    from export.calibration import list_calibration_images, load_letterboxed
    from export.onnx_export import check_imgsz

    model = pipeline.load(path, cfg=opts.cfg, nc=opts.nc).eval()
    imgsz = check_imgsz(model, opts.imgsz)
    core = pipeline.core_file(model, work / "core.onnx", imgsz)
    files = list_calibration_images(opts.calib or opts.data, opts.calib_images)
    frames, _ = load_letterboxed(files, imgsz)
    ranges = pipeline.calibrate(core, frames, work / "ranges.json", act=str(model.act))
    here = set(exact_forms(host_isa()))
    form = opts.form or ("u8s8" if "u8s8" in here else "u8s8_rr")
    spec = pipeline.GraphSpec("weights", "cpu", form, image_input=True, precision=qz.Precision())
    idx = np.unique(np.linspace(0, len(frames) - 1, min(opts.screen_images, len(frames))).round().astype(int))
    return _Source("weights", core, ranges, spec, str(model.act), imgsz, list(model.names), frames[idx], opts.val_images,
                   info={"weights": str(path), "calibration_images": len(frames)})


def _evaluator(src: _Source, data, opts: SensitivityOptions, work: Path, exact: bool, timings: dict):
    """``map50_of(layers)``: val mAP50 of the studied INT8 graph with ``layers`` also in float (the
    FP32 graph for ``None``), each graph made and evaluated once."""
    from export import pipeline

    memo: dict = {}

    def graph(layers) -> Path:
        spec = src.spec
        if layers is None:
            spec = dataclasses.replace(spec, target="fp32")
        else:
            spec = dataclasses.replace(spec, precision=dataclasses.replace(spec.precision, fp32_layers=spec.precision.fp32_layers + tuple(layers)))
        tag = "fp32" if layers is None else spec.precision.tag()
        return pipeline.graph_file(spec, work / f"graph-{tag}.onnx", src.core, src.ranges, act=src.act)

    def map50_of(layers):
        key = None if layers is None else tuple(layers)
        if key not in memo:
            t0 = time.perf_counter()
            p = graph(key)
            ev = pipeline.evaluate_graph(p, data, src.imgsz, input_format=src.spec.input_format, channels=src.spec.channels,
                                         names=src.names, threads=opts.threads, workers=opts.workers, max_images=src.val_images,
                                         progress=True, optimization="all" if (exact or key is None) else "disable")
            memo[key] = float(ev.map50)
            timings.setdefault("evaluations", []).append({"layers": "fp32" if key is None else list(key),
                                                          "seconds": round(time.perf_counter() - t0, 1)})
            log.info("val mAP50 %s: %.4f", "FP32" if key is None else f"{len(key)} float layer(s) {list(key)}", memo[key])
        return memo[key]

    map50_of.graph = graph
    return map50_of


def sensitivity(source, opts: SensitivityOptions, *, command: str | None = None) -> Path:
    """Run the sweep on ``source`` (bundle folder or checkpoint); returns the folder written."""
    import shutil
    import tempfile

    from edge.isa import exact_forms, host_isa
    from export.report import interleaved_latency
    from models.data import load_data_config

    t_start = time.time()
    source = Path(source)
    is_bundle = source.is_dir() and (source / "bundle.json").is_file()
    if not is_bundle and not source.is_file():
        raise OptionError("{source} " + f"{source}: neither a bundle folder (with bundle.json) nor a checkpoint file", "source")
    if opts.out is None and not is_bundle:
        raise OptionError("{out}: give the folder for the results (a checkpoint has no bundle to write into)", "out")
    out = Path(opts.out) if opts.out else source / "sensitivity"
    if not out.parent.exists():
        raise OptionError("{out} " + f"{out}: its parent folder does not exist; create it first", "out")
    data = load_data_config(opts.data)
    data.images("val")
    auto = parse_fp32_layers(opts.fp32_layers)
    work = Path(tempfile.mkdtemp(prefix="edge-sensitivity-"))
    timings: dict = {}
    try:
        src = (_bundle_source if is_bundle else _weights_source)(source, opts, work)
        exact = src.spec.cpu_form in set(exact_forms(host_isa()))
        log.info("sensitivity of the %s graph (cpu %s, %s) at %dx%d", src.kind, src.spec.cpu_form,
                 "fused" if exact else "Q/DQ reference", *src.imgsz)
        modes = tuple(m.strip() for m in opts.modes.split(",") if m.strip())
        t0 = time.perf_counter()
        layers = None
        if opts.layers:
            import onnx

            from export import quantize as qz

            layers = [n.strip() for n in opts.layers.split(",") if n.strip()]
            known = qz.quantizable_convs(onnx.load(str(src.core)), src.spec.precision)
            bad = [n for n in layers if n not in known]
            if bad:
                raise OptionError("{layers} " + f"{bad[0]!r}: not a quantizable Conv node of the graph (e.g. {known[1]!r})", "layers")
        sc = screen(src.core, src.ranges, src.spec, src.calib_frames, layers=layers, modes=modes, act=src.act,
                    threads=opts.threads, exact=exact)
        timings["screen_s"] = round(time.perf_counter() - t0, 1)
        check = None
        if src.bundle_graph is not None:  # the all-INT8 variant made here is the bundle's own cpu graph
            check = _same_as_bundle(src, exact, opts.threads)
        map50_of = _evaluator(src, data, opts, work, exact, timings)
        t0 = time.perf_counter()
        evaluated = {}
        fp32_map = int8_map = None
        top = sc["ranking"][: opts.top]
        if top or auto is not None:
            fp32_map, int8_map = map50_of(None), map50_of(())
            for name in top:
                evaluated[name] = map50_of((name,))
        timings["map_s"] = round(time.perf_counter() - t0, 1)
        auto_res = None
        if auto is not None:
            t0 = time.perf_counter()
            auto_res = choose_fp32_layers(sc["ranking"], map50_of, fp32_map, auto)
            base = map50_of.graph(())
            chosen = map50_of.graph(tuple(auto_res["layers"]))
            lat = interleaved_latency({"all-INT8": base, "auto": chosen, "FP32": map50_of.graph(None)},
                                      runs=opts.latency_runs, threads=opts.threads) if opts.latency_runs else {}
            auto_res.update(points=auto, latency=lat)
            timings["auto_s"] = round(time.perf_counter() - t0, 1)
        result = _result(src, sc, evaluated, fp32_map, int8_map, auto_res, check, opts, exact, command, timings,
                         time.time() - t_start)
        _write(out, result, auto_res, map50_of if auto_res else None)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    log.info("sensitivity written to %s in %.0f s", out, time.time() - t_start)
    return out


def _same_as_bundle(src: _Source, exact: bool, threads: int) -> dict:
    """The all-INT8 graph made here against the bundle's cpu graph of that form, on the screen frames."""
    from export import pipeline
    from export.onnx_export import to_graph_input

    mine = pipeline.make_graph(src.spec, src.core, src.ranges, act=src.act)
    xs = [to_graph_input(f[None], src.spec.input_format, src.spec.channels) for f in src.calib_frames]
    a = _run(_session(mine, threads, exact), xs)
    b = _run(_session(str(src.bundle_graph), threads, exact), xs)
    return {"graph": src.info.get("graph"), "max_abs_diff": float(np.abs(a - b).max()), "output_error": output_error(a, b)}


def _result(src, sc, evaluated, fp32_map, int8_map, auto_res, check, opts, exact, command, timings, seconds) -> dict:
    import onnxruntime

    from edge.isa import host_isa
    from export.report import cpu_name

    rows = []
    pos = {n: i + 1 for i, n in enumerate(sc["ranking"])}
    for r in sorted(sc["rows"], key=lambda r: pos[r["layer"]]):
        row = {"rank": pos[r["layer"]], **{k: v for k, v in r.items() if k != "order"}, "graph_order": r["order"]}
        if r["layer"] in evaluated:
            row["map50_float"] = evaluated[r["layer"]]
            row["map50_gain_points"] = 100.0 * (evaluated[r["layer"]] - int8_map)
        rows.append(row)
    load = os.getloadavg()
    prec = src.spec.precision
    return {
        "what": "per-layer INT8 sensitivity: each quantizable Conv left in float (and alone quantized), output error on "
                "calibration frames and val mAP50 for the top of the ranking",
        "command": command, "source": src.info, "kind": src.kind, "imgsz": list(src.imgsz), "target": "cpu",
        "form": src.spec.cpu_form, "evaluated_as": "fused" if exact else "qdq-reference",
        "precision": {"first_conv": prec.first_conv, "detect": prec.detect, "fp32_layers": list(prec.fp32_layers)},
        "screen": {"images": sc["images"], "metric": sc["metric"], "conf_floor": CONF_FLOOR,
                   "all_int8_error": sc["all_int8_error"], "modes": [m for m in ("float", "alone") if any(m + "_error" in r for r in rows)],
                   "layers": len(rows)},
        "val_images": src.val_images, "top": opts.top, "threads": opts.threads, "fp32_map50": fp32_map, "int8_map50": int8_map,
        "bundle_map50": src.bundle_map50, "bundle_check": check, "rows": rows,
        "auto": auto_res, "seconds": {**{k: v for k, v in timings.items() if k != "evaluations"}, "total": round(seconds, 1)},
        "evaluations": timings.get("evaluations", []),
        "cpu": cpu_name(), "isa": sorted(host_isa()), "cores": os.cpu_count(), "load_average_at_end": [round(x, 2) for x in load],
        "ort_version": onnxruntime.__version__, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def render_markdown(res: dict) -> str:
    """The ranked table (and the auto choice) of a :func:`sensitivity` result."""
    s = res["screen"]
    L = [f"# INT8 sensitivity: {res['source'].get('bundle') or res['source'].get('weights')}", "",
         f"cpu form {res['form']} ({res['evaluated_as']}), {res['imgsz'][0]}x{res['imgsz'][1]}, first conv "
         f"{res['precision']['first_conv']}, Detect {res['precision']['detect']}. Screen: {s['metric']}; "
         f"{s['images']} calibration frames; all-INT8 error {s['all_int8_error']:.5f}. "
         f"mAP50 on {res['val_images'] or 'all'} val images for the top {res['top']}: FP32 "
         f"{_f(res['fp32_map50'])}, all-INT8 {_f(res['int8_map50'])}.", "",
         "| rank | layer | error removed in float | error with it float | error alone quantized | val mAP50 with it float | points vs all-INT8 |",
         "|---:|---|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        L.append(f"| {r['rank']} | `{r['layer']}` | {_f(r.get('gain'), '.5f')} | {_f(r.get('float_error'), '.5f')} | "
                 f"{_f(r.get('alone_error'), '.5f')} | {_f(r.get('map50_float'))} | {_f(r.get('map50_gain_points'), '+.2f')} |")
    a = res.get("auto")
    if a:
        L += ["", f"`--fp32-layers auto:{a['points']:g}`: {len(a['layers'])} layer(s) in float "
                  f"({', '.join('`' + n + '`' for n in a['layers']) or 'none'}), val mAP50 {a['map50']:.4f} "
                  f"({'within' if a['met'] else 'NOT within'} {a['points']:g} points of FP32 {res['fp32_map50']:.4f}); "
                  f"{len(a['trials'])} sets evaluated."]
        if a.get("latency"):
            lat = a["latency"]
            b = lat["all-INT8"]["median_ms"]
            L += ["", "| graph | median ms | min ms | CPU ms per run | vs all-INT8 |", "|---|---:|---:|---:|---:|"]
            L += [f"| {k} | {v['median_ms']:.1f} | {v['min_ms']:.1f} | {v['cpu_ms']:.1f} | {v['median_ms'] / b:.2f}x |" for k, v in lat.items()]
    sec = res["seconds"]
    L += ["", f"Seconds: screen {sec.get('screen_s')}, mAP {sec.get('map_s')}, total {sec['total']} "
              f"({res['cpu']}, {res['cores']} cores, load average at the end {res['load_average_at_end']})."]
    return "\n".join(L) + "\n"


def _f(v, spec=".4f"):
    return "-" if v is None else format(v, spec)


def plot(res: dict, path: Path) -> bool:
    """Bars per layer in graph order (error removed in float, error alone quantized); False where
    matplotlib (the bench extra) is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.info("matplotlib not installed (pip install .[bench]): no plot")
        return False
    rows = sorted(res["rows"], key=lambda r: r["graph_order"])
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(8, 0.22 * len(rows)), 4.2))
    if any("gain" in r for r in rows):
        ax.bar(x - 0.2, [r.get("gain", 0) for r in rows], 0.4, label="error removed when left in float")
    if any("alone_error" in r for r in rows):
        ax.bar(x + 0.2, [r.get("alone_error", 0) for r in rows], 0.4, label="error when alone quantized")
    for i, r in enumerate(rows):
        if "map50_float" in r:
            ax.annotate(f"{r['map50_gain_points']:+.1f}", (i, max(r.get("gain", 0), r.get("alone_error", 0))),
                        ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [r["layer"].replace("/Conv", "").strip("/") for r in rows], rotation=90, fontsize=6)
    ax.set_ylabel("confidence error vs FP32")
    ax.set_title(f"INT8 sensitivity per Conv (cpu {res['form']}); labels: val mAP50 points gained in float")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return True


def _write(out: Path, res: dict, auto_res, map50_of) -> None:
    """Write the results into ``out`` (made if absent; files replaced atomically)."""
    import shutil

    from earlap.atomic import atomic_write_text, json_safe

    out.mkdir(exist_ok=True)
    if auto_res is not None and map50_of is not None:
        dst = out / f"int8_cpu_{res['form']}_fp32-auto.onnx"
        shutil.copyfile(map50_of.graph(tuple(auto_res["layers"])), dst.with_name(dst.name + ".tmp"))
        os.replace(dst.with_name(dst.name + ".tmp"), dst)
        res["auto"]["graph"] = dst.name
    res["plot"] = "sensitivity.png" if plot(res, out / "sensitivity.png") else None
    atomic_write_text(out / "sensitivity.json", json.dumps(json_safe(res), indent=1) + "\n")
    atomic_write_text(out / "sensitivity.md", render_markdown(res))


def run(args) -> int:
    fields = SensitivityOptions.model_fields
    kw = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    if "imgsz" in kw:
        kw["imgsz"] = tuple(kw["imgsz"])
    try:
        opts = SensitivityOptions(**kw)
        sensitivity(args.source, opts, command="edge-export sensitivity " + " ".join(sys.argv[2:]))
    except OptionError as exc:
        raise exc.spelled({"source": "BUNDLE_OR_WEIGHTS"}) from None
    return 0
