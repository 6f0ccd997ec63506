"""``edge-export speed``: the export's CPU speed figure, side by side in one run. From one
randomly initialized model (export.pipeline's He-normal weights: latency does not depend on the
values) it makes the graphs of :data:`VARIANTS` (name -> export.pipeline.GraphSpec: unpruned SiLU
FP32 as upstream exports it, the baseline; ReLU; the pruned ReLU model in the ``cpu`` INT8 form
with per-channel or per-tensor weights, float or image input, Detect fully int8; the ``tensorrt``
form for reference) through export.pipeline, times them interleaved with onnxruntime and prints a
Markdown table of graph-only and "frame to output" latency (docs/export.md, "speed").
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from earlap.errors import UserError
from export.pipeline import GraphSpec
from export.quantize import Precision

#: variant name -> the graph. Models: ``silu`` (unpruned, as built), ``relu`` (unpruned, swapped),
#: ``pruned`` (the ReLU model pruned with ``--prune-size``/``--round-to``); float NCHW RGB input
#: unless ``image_input`` (uint8 NHWC; the cpu forms' first QuantizeLinear folded away).
VARIANTS: dict[str, GraphSpec] = {
    "fp32-silu": GraphSpec("silu"),
    "fp32-relu": GraphSpec("relu"),
    "cpu-relu": GraphSpec("relu", "cpu"),
    "cpu-pruned": GraphSpec("pruned", "cpu"),
    "cpu-pruned-img": GraphSpec("pruned", "cpu", image_input=True),
    "cpu-pruned-pt": GraphSpec("pruned", "cpu", per_channel=False),
    "cpu-pruned-img-pt": GraphSpec("pruned", "cpu", image_input=True, per_channel=False),
    "cpu-pruned-img-d8": GraphSpec("pruned", "cpu", image_input=True, precision=Precision("int8", "int8")),
    "trt-pruned": GraphSpec("pruned", "tensorrt"),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cfg", default="yolov5m6", help="model config (default yolov5m6)")
    p.add_argument("--nc", type=int, default=7, help="classes (default 7)")
    p.add_argument("--imgsz", type=int, nargs=2, default=[1280, 768], metavar=("W", "H"), help="input (default 1280 768)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--runs", type=int, default=10, help="timed rounds (default 10)")
    p.add_argument("--prune-size", type=float, default=0.225, help="parameter fraction removed (default 0.225)")
    p.add_argument("--round-to", type=int, default=32, help="channel multiple (default 32)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of: {', '.join(VARIANTS)} (the first is the baseline)")
    p.add_argument("--calib-images", type=int, default=4, help="random calibration frames (default 4)")
    p.add_argument("--work", metavar="DIR", help="keep the graphs here (reused when present)")
    p.add_argument("--out", metavar="FILE.md", help="also write the table to this file")
    p.add_argument("--json", metavar="FILE.json",
                   help="also write the measurement (every variant's medians, CPU time per run, the speed-ups, the machine, the command)")
    p.add_argument("--spin", action="store_true",
                   help="let onnxruntime's threads spin-wait (its default; off here: on a loaded machine spinning threads fight the other processes)")
    p.add_argument("--seed", type=int, default=0)


def check_variants(names) -> list[str]:
    """The variant names, each one of :data:`VARIANTS` (else a one-line UserError naming the first unknown one)."""
    names = list(names)
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        what = f"unknown variant {bad[0]!r}" if bad else "no variants given"
        raise UserError(f"--variants: {what}; known: {', '.join(VARIANTS)}")
    return names


def build_variants(names, cfg, nc, imgsz, work: Path, prune_size, round_to, calib_images, seed, log=print) -> dict:
    """The graphs of the variants ``names`` in ``work`` (reused when present), made by
    ``export.pipeline.model_graph`` from one random model; returns ``{"paths": {name: Path},
    "info": {"params_unpruned", "pruned"?}}``."""
    from export import pipeline
    from export.prune import count_params

    names = check_variants(names)
    w, h = imgsz
    base = pipeline.random_model(cfg, nc, seed)
    relu, _ = pipeline.swap(base)
    family = {"silu": base, "relu": relu}
    info = {"params_unpruned": count_params(base)}
    if any(VARIANTS[n].model == "pruned" for n in names):
        res = pipeline.prune(relu, size=prune_size, round_to=round_to, progress=False)
        family["pruned"] = res.model.eval()
        info["pruned"] = res.as_dict()
    frames = np.random.default_rng(seed).integers(0, 256, size=(calib_images, h, w, 3), dtype=np.uint8)
    paths = {}
    for name in names:
        t0 = time.time()
        spec = VARIANTS[name]
        paths[name] = pipeline.model_graph(spec, family[spec.model], (w, h), work, frames=frames, path=work / f"{name}.onnx")
        log(f"built {name} ({time.time() - t0:.0f} s)")
    return {"paths": paths, "info": info}


def host_preprocess_ms(w: int, h: int, runs: int = 20) -> float:
    """Median ms of the numpy route: letterboxed uint8 BGR frame -> float32 NCHW RGB / 255."""
    from export.onnx_export import to_graph_input

    x = np.random.default_rng(0).integers(0, 256, size=(1, h, w, 3), dtype=np.uint8)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        to_graph_input(x, "float32_nchw", "rgb")
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def table(res: dict, pre_ms: float, base: str, meta: dict) -> str:
    import onnxruntime

    from export.report import cpu_name

    b = res[base]["median_ms"]
    b_e2e = b + (pre_ms if res[base]["float_input"] else 0.0)
    rows = [
        f"{meta['cfg']}, {meta['nc']} classes, {meta['imgsz'][0]}x{meta['imgsz'][1]}, onnxruntime {onnxruntime.__version__} CPU, "
        f"{meta['threads']} threads (spinning {'on' if meta.get('spin') else 'off'}), {cpu_name()}, {meta['runs']} interleaved rounds, "
        "random He-initialized weights.",
        "",
        "| graph | median ms | min ms | speed-up | frame to output ms | speed-up |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, r in res.items():
        e2e = r["median_ms"] + (pre_ms if r["float_input"] else 0.0)
        rows.append(f"| {name} | {r['median_ms']:.1f} | {r['min_ms']:.1f} | {b / r['median_ms']:.2f}x | {e2e:.1f} | {b_e2e / e2e:.2f}x |")
    rows += ["", f"Host conversion of a letterboxed uint8 frame to float NCHW (numpy): {pre_ms:.1f} ms (paid by float-input graphs).",
             "CPU time per run (all threads, the load-independent cost): " +
             ", ".join(f"{k} {v['cpu_ms']:.0f} ms ({res[base]['cpu_ms'] / v['cpu_ms']:.2f}x)" for k, v in res.items()) + "."]
    if "pruned" in meta:
        pr = meta["pruned"]
        rows.append(f"Pruning: {pr['achieved']:.1%} of {meta['params_unpruned']:,} parameters removed (target {pr['target']:.1%}, "
                    f"ratio {pr['ratio']:.4f}, round_to {pr['round_to']}).")
    return "\n".join(rows) + "\n"


def record(res: dict, pre_ms: float, base: str, meta: dict, argv: list[str]) -> dict:
    """The JSON record of one ``speed`` run: what ``table`` prints, as numbers, with the machine and the command."""
    import datetime
    import os
    import platform

    import onnxruntime

    from edge.isa import describe as describe_isa
    from edge.isa import host_isa
    from export.report import cpu_name

    b, b_cpu = res[base]["median_ms"], res[base]["cpu_ms"]
    b_e2e = b + (pre_ms if res[base]["float_input"] else 0.0)
    variants = {}
    for name, r in res.items():
        e2e = r["median_ms"] + (pre_ms if r["float_input"] else 0.0)
        variants[name] = {"median_ms": round(r["median_ms"], 3), "min_ms": round(r["min_ms"], 3), "cpu_ms": round(r["cpu_ms"], 3),
                          "float_input": bool(r["float_input"]), "frame_to_output_ms": round(e2e, 3),
                          "speedup": round(b / r["median_ms"], 4), "speedup_cpu_time": round(b_cpu / r["cpu_ms"], 4),
                          "speedup_frame_to_output": round(b_e2e / e2e, 4),
                          # the same round's baseline over this graph, per round: load that came and went hit both alike
                          "speedup_median_of_rounds": round(float(np.median(np.divide(res[base]["times_ms"], r["times_ms"]))), 4),
                          "times_ms": [round(t, 3) for t in r["times_ms"]]}
    return {
        "what": "edge-export speed: the export's graph variants timed interleaved (random weights); speed-ups against the first",
        "command": "edge-export speed " + " ".join(argv),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": {"cpu": cpu_name(), "arch": platform.machine(), "usable_cpus": len(os.sched_getaffinity(0)),
                    "isa": sorted(host_isa()), "isa_line": describe_isa(host_isa()), "onnxruntime": onnxruntime.__version__},
        "baseline": base, "host_preprocess_ms": round(pre_ms, 3),
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in meta.items()},
        "variants": variants,
    }


def run(args) -> int:
    from export.onnx_export import ort_session
    from export.report import interleaved_latency

    names = check_variants(v.strip() for v in args.variants.split(",") if v.strip())
    if args.runs < 1:
        raise UserError("--runs must be >= 1")
    w, h = args.imgsz
    tmp = None
    if args.work:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="edge-export-speed-")
        work = Path(tmp.name)
    try:
        built = build_variants(names, args.cfg, args.nc, (w, h), work, args.prune_size, args.round_to, args.calib_images, args.seed)
        opts = {"session.intra_op.allow_spinning": "1" if args.spin else "0"}
        res = interleaved_latency(built["paths"], runs=args.runs, threads=args.threads, options=opts)
        for name, p in built["paths"].items():
            s = ort_session(p, threads=1)
            res[name]["float_input"] = s.get_inputs()[0].type != "tensor(uint8)"
        pre = host_preprocess_ms(w, h)
        meta = {"cfg": args.cfg, "nc": args.nc, "imgsz": (w, h), "threads": args.threads, "runs": args.runs,
                "spin": args.spin, **built["info"]}
        text = table(res, pre, names[0], meta)
        print(text)
        from earlap.atomic import atomic_write_json, atomic_write_text

        if args.out:
            atomic_write_text(Path(args.out), text)
        if args.json:
            atomic_write_json(Path(args.json), record(res, pre, names[0], meta, sys.argv[2:]))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0
