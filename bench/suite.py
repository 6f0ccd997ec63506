"""``edge-bench run``: the whole CPU benchmark suite in one command, side by side in one run.

Parts (``--parts``, default all): ``stages`` (every export stage of each model, threads x batch,
:mod:`bench.stages`), ``hotpath`` (:mod:`bench.hotpath`), ``feasibility`` (model x input size
against 5 cameras x 5 Hz, :mod:`bench.e2e`) and ``e2e`` (the daemon on the synthetic rig). The
peaks (:mod:`bench.peaks`) are measured whenever stages or bundles are timed. Graphs are built
once per run into a temporary folder (``--cache DIR`` keeps and reuses them); results go to
``bench/results/<machine-id>/`` (``--quick``: ``.../quick/``), written only at the end, each file
atomically, so a failed or interrupted run leaves the previous results as they were.

The run records the instruction sets it ran on (``host_isa``, the INT8 kernel class and the INT8
forms exact there, :func:`bench.stages.isa_record`) and, per stage model, threads and batch, the
graph the Detector's cpu target would pick on this CPU (:func:`bench.stages.detector_picks`).

Presets: the full suite (YOLOv5m6, s and n at 1280x768; threads 1, 2, all; batch 1 and 5;
feasibility for n, s, m6 at 640x384, 960x576, 1280x768; a 60 s daemon run) and ``--quick``
(YOLOv5n only, batch 1, feasibility at 640x384 and 1280x768, a 10 s daemon run). Both time every
stage (all INT8 forms, U8S8 with 7-bit weights included). Every list can be overridden.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from earlap.errors import UserError

log = logging.getLogger(__name__)

PARTS = ("stages", "hotpath", "feasibility", "e2e")

PRESETS = {
    "full": {
        "models": "yolov5m6,yolov5s,yolov5n", "threads": "1,2,all", "batch": "1,5",
        "feasibility_models": "yolov5n,yolov5s,yolov5m6", "feasibility_sizes": "640x384,960x576,1280x768",
        "budget": 8.0, "min_runs": 3, "max_runs": 30, "hot_repeats": 30, "plan_runs": 8,
        "e2e_duration": 60.0, "route_s": None, "route_m": None, "eval_images": None,
    },
    "quick": {
        "models": "yolov5n", "threads": "1,all", "batch": "1",
        "feasibility_models": "yolov5n", "feasibility_sizes": "640x384,1280x768",
        "budget": 3.0, "min_runs": 3, "max_runs": 10, "hot_repeats": 10, "plan_runs": 5,
        "e2e_duration": 10.0, "route_s": 8.0, "route_m": 4.0, "eval_images": 20,
    },
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="the fast look (YOLOv5n, batch 1, short daemon run; <= 3 min)")
    p.add_argument("--out", metavar="DIR", help="results folder (default bench/results/<machine-id>/, --quick: .../quick/)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma list of: {', '.join(PARTS)} (default all)")
    g = p.add_argument_group("detector stages")
    g.add_argument("--models", help="model configs for the stage tables (full: yolov5m6,yolov5s,yolov5n; quick: yolov5n)")
    g.add_argument("--weights", metavar="PT", help="stages from this checkpoint instead of random-weight --models")
    g.add_argument("--nc", type=int, default=7, help="classes of random-weight models (default 7)")
    g.add_argument("--imgsz", type=int, nargs=2, default=[1280, 768], metavar=("W", "H"), help="stage input size (default 1280 768)")
    from bench.stages import STAGES

    g.add_argument("--stages", help=f"comma list of stages (default all: {','.join(STAGES)})")
    g.add_argument("--threads", help="comma list of onnxruntime thread counts, 'all' = every usable core (full: 1,2,all; quick: 1,all)")
    g.add_argument("--batch", help="comma list of batch sizes (full: 1,5; quick: 1)")
    g.add_argument("--prune-size", type=float, default=0.225, help="parameter fraction pruned (default 0.225)")
    g.add_argument("--round-to", type=int, default=32, help="pruned channel multiple (default 32)")
    g.add_argument("--data", metavar="DATA.yaml", help="dataset: adds mAP columns (val split) and calibrates INT8 on its train images")
    g.add_argument("--eval-images", type=int, metavar="N", help="evaluate on the first N val images (full: all; quick: 20)")
    g.add_argument("--calib-images", type=int, default=2, metavar="N", help="INT8 calibration frames (default 2; ranges do not change latency)")
    g.add_argument("--bundle", action="append", default=[], metavar="DIR", help="also time (and with --data evaluate) this bundle's graphs; repeatable")
    g = p.add_argument_group("timing")
    g.add_argument("--budget", type=float, metavar="S", help="seconds of timed rounds per threads x batch setting (full 8, quick 3)")
    g.add_argument("--min-runs", type=int, help="at least this many rounds per setting (default 3)")
    g.add_argument("--max-runs", type=int, help="at most this many rounds per setting (full 30, quick 10)")
    g.add_argument("--hot-repeats", type=int, help="hot-path calls timed per method (full 30, quick 10)")
    g = p.add_argument_group("feasibility and end to end")
    g.add_argument("--feasibility-models", help="models of the feasibility table (full: yolov5n,yolov5s,yolov5m6; quick: yolov5n)")
    g.add_argument("--feasibility-sizes", help="input sizes WxH (full: 640x384,960x576,1280x768; quick: 640x384,1280x768)")
    g.add_argument("--cameras", type=int, default=5, help="cameras sharing the detector (default 5)")
    g.add_argument("--plan-runs", type=int, help="detector runs measured per plan, as the daemon's rate.measure_runs (full 8, quick 5)")
    g.add_argument("--e2e-duration", type=float, metavar="S", help="daemon run length (full 60, quick 10)")
    g.add_argument("--e2e-bundle", metavar="DIR", help="bundle for the daemon run (default: the demo bundle if present, else the "
                                                      "largest feasible random-weight graph)")
    g.add_argument("--route-s", type=float, help="synthetic route cycle in seconds (full: the demo's route, 60 s; quick 8; it loops)")
    g = p.add_argument_group("output")
    g.add_argument("--cache", metavar="DIR", help="keep the built graphs here and reuse them in later runs (default: a temporary folder)")
    g.add_argument("--seed", type=int, default=0, help="seed of weights, frames and calibration (default 0)")
    g.add_argument("--machine-id", help="results folder name (default: bench.machine's stable id)")
    g.add_argument("--readme", metavar="FILE", help="also rewrite the '<!-- bench:begin -->' block of this README")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")


# ---------------------------------------------------------------------------------------------- parsing


def parse_list(text: str, flag: str) -> list[str]:
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise UserError(f"{flag} {text!r}: give a comma-separated list")
    return items


def parse_threads(text: str, cores: int) -> tuple[list[int], dict[str, str]]:
    """``"1,2,all"`` -> sorted unique counts and their labels (``all`` = ``cores``)."""
    out, labels = [], {}
    for t in parse_list(text, "--threads"):
        if t == "all":
            n = cores
        else:
            try:
                n = int(t)
            except ValueError:
                raise UserError(f"--threads {text!r}: {t!r} is neither a number nor 'all'") from None
            if n < 1:
                raise UserError(f"--threads {text!r}: thread counts must be >= 1")
        if n not in out:
            out.append(n)
        if t == "all":
            labels[str(n)] = f"{n} (all)"
    out.sort()
    for n in out:
        labels.setdefault(str(n), str(n))
    return out, labels


def parse_ints(text: str, flag: str) -> list[int]:
    out = []
    for t in parse_list(text, flag):
        try:
            n = int(t)
        except ValueError:
            raise UserError(f"{flag} {text!r}: {t!r} is not a whole number") from None
        if n < 1:
            raise UserError(f"{flag} {text!r}: values must be >= 1")
        if n not in out:
            out.append(n)
    return sorted(out)


def parse_sizes(text: str, flag: str = "--feasibility-sizes") -> list[tuple[int, int]]:
    out = []
    for t in parse_list(text, flag):
        try:
            w, h = (int(v) for v in t.lower().split("x"))
        except ValueError:
            raise UserError(f"{flag} {text!r}: {t!r} is not WxH (e.g. 1280x768)") from None
        if w <= 0 or h <= 0:
            raise UserError(f"{flag} {text!r}: sizes must be positive")
        if (w, h) not in out:
            out.append((w, h))
    return out


def settings_from(args, cores: int) -> dict:
    """Every setting of the run, validated (UserError before any work)."""
    from bench.stages import STAGES

    preset = PRESETS["quick" if args.quick else "full"]
    s = {"mode": "quick" if args.quick else "full", "seed": args.seed, "nc": args.nc, "cameras": args.cameras}
    s["parts"] = parse_list(args.parts, "--parts")
    bad = [x for x in s["parts"] if x not in PARTS]
    if bad:
        raise UserError(f"--parts: unknown {', '.join(bad)}; use some of {', '.join(PARTS)}")
    s["models"] = parse_list(args.models or preset["models"], "--models")
    s["stages"] = parse_list(args.stages, "--stages") if args.stages else list(STAGES)
    bad = [x for x in s["stages"] if x not in STAGES]
    if bad:
        raise UserError(f"--stages: unknown {', '.join(bad)}; use some of {', '.join(STAGES)}")
    s["threads"], s["thread_labels"] = parse_threads(args.threads or preset["threads"], cores)
    s["batch"] = parse_ints(args.batch or preset["batch"], "--batch")
    s["imgsz"] = (int(args.imgsz[0]), int(args.imgsz[1]))
    s["feasibility_models"] = parse_list(args.feasibility_models or preset["feasibility_models"], "--feasibility-models")
    s["feasibility_sizes"] = parse_sizes(args.feasibility_sizes or preset["feasibility_sizes"])
    for key, flag in (("budget", "--budget"), ("min_runs", "--min-runs"), ("max_runs", "--max-runs"), ("hot_repeats", "--hot-repeats"),
                      ("plan_runs", "--plan-runs"), ("e2e_duration", "--e2e-duration"), ("route_s", "--route-s"), ("eval_images", "--eval-images")):
        v = getattr(args, key)
        s[key] = preset[key] if v is None else v
        if s[key] is not None and s[key] <= 0:
            raise UserError(f"{flag} {v}: must be positive")
    s["route_m"] = None if s["route_s"] is None else (preset["route_m"] or 30.0) * s["route_s"] / (preset["route_s"] or 60.0)
    if s["max_runs"] < s["min_runs"]:
        raise UserError(f"--max-runs {s['max_runs']} is below --min-runs {s['min_runs']}")
    if args.cameras < 1:
        raise UserError(f"--cameras {args.cameras}: must be >= 1")
    if not 0.0 < args.prune_size < 1.0:
        raise UserError(f"--prune-size {args.prune_size}: must be in (0, 1), a fraction to remove")
    if args.round_to < 1:
        raise UserError(f"--round-to {args.round_to}: must be >= 1")
    if args.calib_images < 1:
        raise UserError(f"--calib-images {args.calib_images}: must be >= 1")
    s.update({"prune_size": args.prune_size, "round_to": args.round_to, "calib_images": args.calib_images})
    for flag, path in (("--weights", args.weights), ("--data", args.data), ("--e2e-bundle", args.e2e_bundle)):
        if path and not Path(path).exists():
            raise UserError(f"{flag} {path}: does not exist")
    for b in args.bundle:
        if not (Path(b) / "bundle.json").is_file():
            raise UserError(f"--bundle {b}: no bundle.json there; give a folder edge-export build wrote")
    if args.e2e_bundle and not (Path(args.e2e_bundle) / "bundle.json").is_file():
        raise UserError(f"--e2e-bundle {args.e2e_bundle}: no bundle.json there; give a folder edge-export build wrote")
    if args.readme and not Path(args.readme).is_file():
        raise UserError(f"--readme {args.readme}: no such file")
    s.update({"weights": args.weights, "data": args.data, "bundles": list(args.bundle), "e2e_bundle": args.e2e_bundle})
    s["weights_note"] = (f"from {args.weights} (pruned stages without recovery fine-tune)" if args.weights
                         else "random He-normal weights (latency does not depend on them; accuracy columns would be meaningless)")
    return s


def check_models(s: dict) -> None:
    """Config names known and input sizes valid for every model, before any work."""
    import models
    from export.onnx_export import check_imgsz

    known = models.known_names()
    for flag, names in (("--models", s["models"] if "stages" in s["parts"] and not s["weights"] else []),
                        ("--feasibility-models", s["feasibility_models"] if "feasibility" in s["parts"] else [])):
        for n in names:
            if n not in known and not n.endswith((".yaml", ".yml")):
                raise UserError(f"{flag}: unknown model {n!r}; known: {', '.join(known)}")
    sizes = []
    if "stages" in s["parts"]:
        sizes += [(m, s["imgsz"], "--imgsz") for m in ([None] if s["weights"] else s["models"])]
    if "feasibility" in s["parts"]:
        sizes += [(m, z, "--feasibility-sizes") for m in s["feasibility_models"] for z in s["feasibility_sizes"]]
    cache = {}
    for m, z, flag in sizes:
        if m not in cache:
            cache[m] = models.load_model(s["weights"]) if m is None else models.build_model(m, nc=s["nc"])
        try:
            check_imgsz(cache[m], z)
        except UserError as exc:
            raise UserError(f"{flag} {z[0]}x{z[1]} for {m or s['weights']}: {exc}") from None


def check_bundles(s: dict) -> None:
    """Every --bundle loads (schema, hashes); the daemon's bundle has catalogue classes. Before any work."""
    from edge.artifacts import BY_NAME
    from edge.bundle import load_bundle

    for b in s["bundles"]:
        load_bundle(b)
    if "e2e" in s["parts"] and s["e2e_bundle"]:
        info = load_bundle(s["e2e_bundle"]).info
        unknown = [n for n in info.model.names if n not in BY_NAME]
        if unknown:
            raise UserError(f"--e2e-bundle {s['e2e_bundle']}: classes {unknown} are not in the artifact catalogue "
                            f"({', '.join(BY_NAME)}); the daemon's filters need catalogue classes")


# ---------------------------------------------------------------------------------------------- the run


class _Echo:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", file=sys.stderr, flush=True)


def run_stages(s: dict, builders: dict, peaks: dict, progress: bool, echo, isa=None) -> dict:
    from bench.stages import detector_picks, host_conversion_ms, random_frames, stage_rows, time_interleaved

    measured, accuracy, host = [], {}, {}
    w, h = s["imgsz"]
    frames = random_frames(max(s["batch"]), w, h, seed=s["seed"])
    for name, b in builders.items():
        if name not in s["stage_models"]:
            continue
        for bs in s["batch"]:
            graphs = {st: b.graph(st, (w, h), bs) for st in s["stages"]}
            echo(f"{b.cfg} {w}x{h} batch {bs}: {len(graphs)} graphs built")
            host[((w, h), bs)] = host_conversion_ms(frames[:bs])
            for t in s["threads"]:
                tm = time_interleaved({st: g.path for st, g in graphs.items()}, t, frames[:bs], budget_s=s["budget"],
                                      min_runs=s["min_runs"], max_runs=s["max_runs"], progress=progress,
                                      desc=f"{b.cfg} {t} thread(s) batch {bs}")
                for st, g in graphs.items():
                    measured.append((g, t, tm[st]))
                echo(f"{b.cfg} {t} thread(s) batch {bs}: " + ", ".join(f"{st} {tm[st]['p50']:.1f}" for st in graphs) + " ms (p50)")
            if s["data"] and bs == 1:
                for st, g in graphs.items():
                    accuracy[(b.cfg, (w, h), st)] = evaluate_graph(g.path, g.input_format, g.channels, s, (w, h), progress)
                    echo(f"{b.cfg} {st}: mAP50 {accuracy[(b.cfg, (w, h), st)]['map50']:.4f}")
    labels = {int(k): v for k, v in s["thread_labels"].items()}
    rows = stage_rows(measured, peaks, host, labels, accuracy, isa=isa)
    picks = detector_picks(rows, isa)
    for p in picks:
        echo(f"{p['model']} {p['threads']} thread(s) batch {p['batch']}: the Detector would pick {p['stage']} ({p['form']}, "
             f"{p['p50_ms']:.1f} ms, {p['speedup'] or float('nan'):.2f}x fp32-silu)")
    return {"rows": rows, "picks": picks, "host_conversion_ms": {f"{k[0][0]}x{k[0][1]} b{k[1]}": v for k, v in host.items()},
            "prune": {b.cfg: b.prune_info for b in builders.values() if b.prune_info},
            "build_s": {b.cfg: {k: round(v, 2) for k, v in b.build_s.items()} for b in builders.values()},
            "samples_ms": {f"{g.cfg} {g.stage} t{t} b{g.batch}": tm["samples_ms"] for g, t, tm in measured},
            "random_weights": not s["weights"]}


def evaluate_graph(path, input_format: str, channels: str, s: dict, imgsz, progress: bool) -> dict:
    from export.report import onnx_predictor
    from models.evaluate import evaluate

    pred = onnx_predictor(path, input_format, channels, threads=max(s["threads"]))
    r = evaluate(pred, s["data"], imgsz=tuple(imgsz), input_format="uint8_nhwc_bgr", max_images=s["eval_images"], progress=progress)
    return {"map50": r.map50, "map50_95": r.map, "images": r.n_images}


def run_bundles(s: dict, peaks: dict, progress: bool, echo, isa=None) -> list[dict]:
    """Every graph of every --bundle at each thread count, side by side (graphs of one static batch
    and input size together; a ladder rung at its own size). Speed-ups against the bundle's own
    FP32 graph (key ``reference``)."""
    from bench.stages import BuiltGraph, host_conversion_ms, random_frames, stage_rows, time_interleaved
    from edge.bundle import load_bundle

    measured, accuracy, host = [], {}, {}
    for d in s["bundles"]:
        bundle = load_bundle(d)
        info = bundle.info
        name = f"bundle:{Path(d).name}"
        main = (info.input.width, info.input.height)
        graphs = {}
        for key, ge in info.graphs.items():
            imgsz = (ge.width, ge.height) if ge.width else main  # a ladder rung has its own size
            form = ge.form if ge.form not in (None, "fp32") else None
            if form == "trt_s8s8":
                form = "s8s8"  # how the CPU runs it (bench.stages.STAGE_FORMS)
            elif form is None and ge.precision == "int8":
                form = "s8s8" if ge.target == "tensorrt" else "u8s8"  # schema-1 bundles: the cpu graph is U8S8
            graphs[key] = BuiltGraph(key, name, imgsz, ge.batch, bundle.path(ge), ge.precision, ge.input_format, ge.channels,
                                     info.model.params, info.model.gmacs, info.model.act,
                                     f"{key} ({ge.target}, {ge.precision}, {ge.input_format})", form=form,
                                     deployable=ge.target in ("cpu", "reference"), isa=list(ge.isa) if ge.isa else [])
        for nb, imgsz in sorted({(g.batch, g.imgsz) for g in graphs.values()}):
            group = {k: g for k, g in graphs.items() if (g.batch, g.imgsz) == (nb, imgsz)}
            frames = random_frames(nb, *imgsz, seed=s["seed"])
            host[(imgsz, nb)] = host_conversion_ms(frames)
            for t in s["threads"]:
                tm = time_interleaved({k: g.path for k, g in group.items()}, t, frames, budget_s=s["budget"], min_runs=s["min_runs"],
                                      max_runs=s["max_runs"], progress=progress, desc=f"{name} {t} thread(s) batch {nb}")
                measured += [(g, t, tm[k]) for k, g in group.items()]
        if s["data"]:
            for k, g in graphs.items():
                accuracy[(name, g.imgsz, k)] = evaluate_graph(g.path, g.input_format, g.channels, s, g.imgsz, progress)
        echo(f"{name}: {len(graphs)} graphs timed")
    labels = {int(k): v for k, v in s["thread_labels"].items()}
    return stage_rows(measured, peaks, host, labels, accuracy, baseline="reference", isa=isa)


def _default_out(s: dict, mid: str) -> Path:
    base = Path(__file__).resolve().parent / "results" / mid
    return base / "quick" if s["mode"] == "quick" else base


def _previous(out: Path) -> dict | None:
    try:
        return json.loads((out / "results.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def p50_index(results: dict) -> dict[str, float]:
    """Every p50 figure of a results dict by a stable key (for run-to-run comparison)."""
    idx = {}
    for r in (results.get("stages") or {}).get("rows", []):
        idx[f"stage {r['model']} {r['imgsz'][0]}x{r['imgsz'][1]} {r['stage']} t{r['threads']} b{r['batch']}"] = r["p50_ms"]
    for r in results.get("hotpath") or []:
        idx[f"hot {r['group']} / {r['method']}"] = r["p50_ms"]
    for r in (results.get("feasibility") or {}).get("rows", []):
        for plan, o in r["options"].items():
            idx[f"feasibility {r['model']} {r['imgsz'][0]}x{r['imgsz'][1]} {plan}"] = o["median_ms"]
    for k, v in ((results.get("peaks") or {}).get("fp32") or {}).items():
        idx[f"peak fp32 t{k}"] = 1.0 / v if v else None
    for k, v in ((results.get("peaks") or {}).get("int8") or {}).items():
        idx[f"peak int8 t{k}"] = 1.0 / v if v else None
    return idx


def _command_line() -> str:
    import shlex

    if sys.argv and Path(sys.argv[0]).name == "edge-bench":
        return shlex.join(["edge-bench"] + sys.argv[1:])
    return "edge-bench run (called from Python)"


def run(args) -> int:
    from bench.machine import machine_info

    t_start = time.perf_counter()
    echo = _Echo()
    progress = not args.no_progress
    info = machine_info()
    cores = info["usable_cpus"] or os.cpu_count() or 1
    s = settings_from(args, cores)
    mid = args.machine_id or info["machine_id"]
    out = Path(args.out) if args.out else _default_out(s, mid)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"--out {out}: not a writable folder ({exc.strerror}); choose another") from None
    if s["data"]:
        from models.data import load_data_config

        load_data_config(s["data"])  # a bad data.yaml fails here, before any work
    check_models(s)
    check_bundles(s)
    previous = _previous(out)
    echo(f"edge-bench {s['mode']} on {mid}; parts {', '.join(s['parts'])}; results to {out}")

    tmp = None
    if args.cache:
        work = Path(args.cache)
        work.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="edge-bench-")
        work = Path(tmp.name)
    notes = []
    from bench.stages import isa_record
    from edge.isa import host_isa

    isa = host_isa()  # what the Detector would go by here (EARLAP_ISA overrides it; recorded)
    results: dict = {
        "schema": "earlap-bench", "version": 1, "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": _command_line(),
        "mode": s["mode"], "machine": {**info, "machine_id": mid}, "thread_labels": s["thread_labels"],
        **isa_record(),  # host_isa, int8_kernel, exact_forms, isa_text, isa_override
        "settings": {k: v for k, v in s.items() if k not in ("thread_labels",)},
    }
    echo(f"instruction sets: {results['isa_text']}" + (f" (EARLAP_ISA={results['isa_override']}; timings are this CPU's)"
                                                      if results["isa_override"] else ""))
    try:
        from bench.stages import GraphBuilder

        builders: dict[str, GraphBuilder] = {}

        def builder(cfg: str | None) -> GraphBuilder:
            key = cfg or "weights"
            if key not in builders:
                builders[key] = GraphBuilder(cfg or "custom", work / key, nc=s["nc"], weights=None if cfg else s["weights"],
                                             prune_size=s["prune_size"], round_to=s["round_to"], seed=s["seed"],
                                             calib_images=s["calib_images"], data=s["data"], progress=progress, echo=echo)
            return builders[key]

        s["stage_models"] = []
        if "stages" in s["parts"]:
            for m in ([None] if s["weights"] else s["models"]):
                builder(m)
                s["stage_models"].append(m or "weights")
        peaks = None
        if "stages" in s["parts"] or s["bundles"]:
            from bench.peaks import measure_peaks

            echo("measuring fp32 and int8 peaks")
            peaks = measure_peaks(s["threads"], runs=7 if s["mode"] == "full" else 5, seed=s["seed"], log=echo)
            results["peaks"] = peaks
        if "stages" in s["parts"]:
            results["stages"] = run_stages(s, builders, peaks, progress, echo, isa)
        if s["bundles"]:
            from bench.stages import detector_picks

            results["bundles"] = run_bundles(s, peaks, progress, echo, isa)
            results["bundle_picks"] = detector_picks(results["bundles"], isa, baseline="reference", fp32_fallback=None)
        if "hotpath" in s["parts"]:
            from bench.hotpath import run_hotpath

            echo("hot path")
            results["hotpath"] = run_hotpath(repeats=s["hot_repeats"], progress=progress)
        if "feasibility" in s["parts"]:
            from bench.e2e import largest_feasible, measure_feasibility

            fb = {m: builder(m) for m in s["feasibility_models"]}
            echo(f"feasibility: {', '.join(fb)} x {', '.join(f'{w}x{h}' for w, h in s['feasibility_sizes'])}")
            bn = [s["imgsz"]] if s["cameras"] in s["batch"] and s["cameras"] > 1 else []
            feas = measure_feasibility(fb, s["feasibility_sizes"], work, n_cameras=s["cameras"], batch_n_sizes=bn,
                                       runs=s["plan_runs"], progress=progress, echo=echo)
            feas["largest"] = largest_feasible(feas["rows"])
            if not bn:
                notes.append(f"feasibility: only the round-robin plan was measured (no batch-{s['cameras']} graphs in this run; "
                             f"add {s['cameras']} to --batch for the batch plan at {s['imgsz'][0]}x{s['imgsz'][1]})")
            elif any(tuple(z) != tuple(s["imgsz"]) for z in s["feasibility_sizes"]):
                notes.append(f"feasibility: the batch-{s['cameras']} plan was measured at {s['imgsz'][0]}x{s['imgsz'][1]} "
                             "(the stage size) only; the other sizes have the round-robin plan")
            results["feasibility"] = feas
        if "e2e" in s["parts"]:
            results["e2e"] = run_e2e(s, builder, results.get("feasibility"), work, progress, echo, notes)
    finally:
        if tmp is not None:
            tmp.cleanup()
    results["duration_s"] = time.perf_counter() - t_start
    if previous:
        from bench.stats import compare_runs

        cmp = compare_runs(p50_index(previous), p50_index(results))
        cmp["previous_created_utc"] = previous.get("created_utc")
        results["previous_run"] = cmp
    if not s["weights"] and "stages" in s["parts"]:
        notes.append("stage graphs have random weights: latency is what they measure (it does not depend on the values)")
    results["notes"] = notes
    from bench.report import readme_section, update_readme, write_outputs

    repo_root = Path(__file__).resolve().parents[1]
    written = write_outputs(results, out, repo_root)
    if args.readme:
        update_readme(args.readme, readme_section(results, out, Path(args.readme).resolve().parent))
        echo(f"rewrote the bench block of {args.readme}")
    echo(f"done in {results['duration_s']:.0f} s: " + ", ".join(p.name for p in written) + f" in {out}")
    print((out / "results.md").read_text())
    return 0


def run_e2e(s: dict, builder, feas: dict | None, work: Path, progress: bool, echo, notes: list) -> dict:
    from bench.e2e import builder_bundle, demo_bundle_path, e2e_result, run_daemon

    random_weights = False
    if s["e2e_bundle"]:
        bundle = Path(s["e2e_bundle"])
    elif demo_bundle_path() is not None:
        bundle = demo_bundle_path()
    else:
        pick = (feas or {}).get("largest")
        if pick is None and feas and feas.get("rows"):
            pick = min(feas["rows"], key=lambda r: r["utilization"])
        if pick is not None:
            cfg, imgsz = pick["model"], tuple(pick["imgsz"])
        else:
            cfg, imgsz = s["feasibility_models"][0], s["imgsz"]
        from bench.stages import host_int8_stage

        b = builder(cfg)
        g = b.graph(host_int8_stage(), imgsz, 1)
        bundle = builder_bundle(b, g, work / f"e2e-bundle-{b.tag}-{g.stage}-{imgsz[0]}x{imgsz[1]}")
        random_weights = True
        notes.append(f"e2e: no demo bundle (edge/bundles/demo) yet; the daemon ran a random-weight {cfg} {imgsz[0]}x{imgsz[1]} "
                     "INT8 image-input bundle (no detection passes f1: rates, gaps and CPU shares only)")
    echo(f"end to end: the daemon for {s['e2e_duration']:g} s on the synthetic rig with {bundle}")
    from bench.e2e import demo_source

    source = demo_source(s["route_s"], s["route_m"], s["seed"])
    r = source["route"]
    echo(f"synthetic route {r['length_m']:g} m / {r['duration_s']:g} s (rendered into the daemon's cache on first use)")
    with tempfile.TemporaryDirectory(prefix="edge-bench-e2e-") as td:  # a fresh outbox every run, --cache or not
        run = run_daemon(bundle, Path(td), s["e2e_duration"], source=source, progress=progress)
    return e2e_result(run, str(bundle) if not random_weights else f"random-weight {bundle.name}", random_weights)
