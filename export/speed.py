"""``edge-export speed``: the export's CPU speed figure, side by side in one run (random weights).

Builds, from one randomly initialized model (He-normal convolutions, so activations stay O(1) as
in a trained network; latency does not depend on the values):

* ``fp32-silu``   the unpruned SiLU FP32 graph, float NCHW input: what upstream's export gives (the
                  baseline);
* ``fp32-relu``   the same with ReLU;
* ``cpu-relu``    unpruned ReLU, the ``cpu`` INT8 form (U8S8 QDQ);
* ``cpu-pruned``  pruned (``--prune-size``, ``--round-to``) + ReLU, ``cpu`` INT8, float input;
* ``cpu-pruned-img``  the same with the uint8 image input (first QuantizeLinear folded away);
* ``cpu-pruned-pt``   per-tensor weight scales instead of per-channel;
* ``cpu-pruned-img-pt``  image input and per-tensor weight scales;
* ``cpu-pruned-img-d8``  image input, Detect output convs fully int8 (``--int8-detect int8``);
* ``trt-pruned``  the ``tensorrt`` INT8 form, run on the CPU (for reference: not what it is for);

then times them interleaved (one run of each in turn, ``--runs`` rounds) with ``--threads``
onnxruntime threads, and prints/writes a Markdown table: graph-only latency and "frame to output"
latency (float-input graphs pay the host conversion of a letterboxed uint8 frame to float NCHW,
measured the same way).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from earlap.errors import UserError

VARIANTS = ("fp32-silu", "fp32-relu", "cpu-relu", "cpu-pruned", "cpu-pruned-img", "cpu-pruned-pt", "cpu-pruned-img-pt",
            "cpu-pruned-img-d8", "trt-pruned")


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
    p.add_argument("--spin", action="store_true",
                   help="let onnxruntime's threads spin-wait (its default; off here: on a loaded machine spinning threads fight the other processes)")
    p.add_argument("--seed", type=int, default=0)


def _he_init(model, seed: int) -> None:
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                fan_in = m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * (2.0 / fan_in) ** 0.5)


def build_variants(names, cfg, nc, imgsz, work: Path, prune_size, round_to, calib_images, seed, log=print) -> dict:
    import models
    from export import quantize as qz
    from export.activation import swap_to_relu
    from export.calibration import CalibrationReader
    from export.onnx_export import attach_image_input, export_core, prepare_for_export, save_onnx
    from export.prune import count_params, prune_to_target

    w, h = imgsz
    base = models.build_model(cfg, nc=nc, act="silu")
    _he_init(base, seed)
    base.eval()
    relu, _ = swap_to_relu(base)
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(calib_images, h, w, 3), dtype=np.uint8)
    info = {"params_unpruned": count_params(base)}
    paths = {}
    pruned = None

    def core(model, tag):
        p = work / f"{tag}-core.onnx"
        if not p.exists():
            save_onnx(export_core(prepare_for_export(model), imgsz), p)
        return p

    def quant(model, tag, target, per_channel=True, precision=None):
        c = core(model, tag)
        cache = work / f"{tag}-ranges.json"
        if not cache.exists():
            qz.calibration_cache(c, CalibrationReader(frames), cache, qz.OP_TYPES)
        return qz.quantize_core(c, None, target, cache, precision or qz.Precision(), per_channel_cpu=per_channel)

    for name in names:
        t0 = time.time()
        p = work / f"{name}.onnx"
        if name.endswith("pruned") or "pruned-" in name:
            if pruned is None:
                res = prune_to_target(relu, size=prune_size, round_to=round_to, progress=False)
                pruned = res.model.eval()
                info["pruned"] = res.as_dict()
        if not p.exists():
            if name == "fp32-silu":
                save_onnx(export_core(prepare_for_export(base), imgsz), p)
            elif name == "fp32-relu":
                save_onnx(export_core(prepare_for_export(relu), imgsz), p)
            elif name == "cpu-relu":
                save_onnx(quant(relu, "relu", "cpu"), p)
            elif name == "cpu-pruned":
                save_onnx(quant(pruned, "pruned", "cpu"), p)
            elif name == "cpu-pruned-img":
                save_onnx(attach_image_input(quant(pruned, "pruned", "cpu"), fold_first_q=True), p)
            elif name == "cpu-pruned-pt":
                save_onnx(quant(pruned, "pruned", "cpu", per_channel=False), p)
            elif name == "cpu-pruned-img-pt":
                save_onnx(attach_image_input(quant(pruned, "pruned", "cpu", per_channel=False), fold_first_q=True), p)
            elif name == "cpu-pruned-img-d8":
                q = quant(pruned, "pruned", "cpu", precision=qz.Precision("int8", "int8"))
                save_onnx(attach_image_input(q, fold_first_q=True), p)
            elif name == "trt-pruned":
                save_onnx(quant(pruned, "pruned", "tensorrt"), p)
            else:
                raise UserError(f"--variants: unknown variant {name!r}; known: {', '.join(VARIANTS)}")
        paths[name] = p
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


def run(args) -> int:
    from export.onnx_export import ort_session
    from export.report import interleaved_latency

    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        raise UserError(f"--variants: unknown {bad}; known: {', '.join(VARIANTS)}")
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
        if args.out:
            from earlap.atomic import atomic_write_text

            atomic_write_text(Path(args.out), text)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0
