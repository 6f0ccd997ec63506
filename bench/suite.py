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

The library call is ``run(SuiteOptions(...))`` (:mod:`bench.options`: one field per flag,
validated; :meth:`~bench.options.SuiteOptions.settings` resolves the presets into the typed
:class:`~bench.options.SuiteSettings` that every function here takes). Problems found here, before
any work (unknown model names, sizes a model cannot take, bundles that do not load, an unwritable
results folder), are :class:`~earlap.errors.OptionError` too; :mod:`bench.cli` spells them as flags.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from bench.options import PARTS, PRESETS, SuiteOptions, SuiteSettings
from earlap.errors import OptionError, UserError

__all__ = ["PARTS", "PRESETS", "SuiteOptions", "check_bundles", "check_models", "p50_index", "run"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- checks before any work


def check_models(s: SuiteSettings) -> None:
    """Config names known and input sizes valid for every model, before any work (the options
    cannot check these without building the models)."""
    import models
    from export.onnx_export import check_imgsz

    known = models.known_names()
    for name, names in (("models", s.models if "stages" in s.parts and not s.weights else []),
                        ("feasibility_models", s.feasibility_models if "feasibility" in s.parts else [])):
        for n in names:
            if n not in known and not n.endswith((".yaml", ".yml")):
                raise OptionError("{%s}: unknown model {n!r}; known: {known}" % name, name, n=n, known=", ".join(known))
    sizes = []
    if "stages" in s.parts:
        sizes += [(m, s.imgsz, "imgsz") for m in ([None] if s.weights else s.models)]
    if "feasibility" in s.parts:
        sizes += [(m, z, "feasibility_sizes") for m in s.feasibility_models for z in s.feasibility_sizes]
    cache = {}
    for m, z, name in sizes:
        if m not in cache:
            cache[m] = models.load_model(s.weights) if m is None else models.build_model(m, nc=s.nc)
        try:
            check_imgsz(cache[m], z)
        except UserError as exc:
            raise OptionError("{%s} {w}x{h} for {model}: {why}" % name, name, w=z[0], h=z[1], model=m or s.weights,
                              why=exc) from None


def check_bundles(s: SuiteSettings) -> None:
    """Every bundle loads (schema, hashes); the daemon's bundle has catalogue classes. Before any work."""
    from edge.artifacts import BY_NAME
    from edge.bundle import load_bundle

    for b in s.bundles:
        load_bundle(b)
    if "e2e" in s.parts and s.e2e_bundle:
        info = load_bundle(s.e2e_bundle).info
        unknown = [n for n in info.model.names if n not in BY_NAME]
        if unknown:
            raise OptionError("{e2e_bundle} {path}: classes {unknown} are not in the artifact catalogue ({known}); the "
                              "daemon's filters need catalogue classes", "e2e_bundle", path=s.e2e_bundle, unknown=unknown,
                              known=", ".join(BY_NAME))


# ---------------------------------------------------------------------------------------------- the run


class _Echo:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", file=sys.stderr, flush=True)


def run_stages(s: SuiteSettings, builders: dict, stage_models: list[str], peaks: dict, progress: bool, echo, isa=None) -> dict:
    """Every stage graph of the ``stage_models`` builders, timed at each threads x batch setting."""
    from bench.stages import detector_picks, host_conversion_ms, random_frames, stage_rows, time_interleaved

    measured, accuracy, host = [], {}, {}
    w, h = s.imgsz
    frames = random_frames(max(s.batch), w, h, seed=s.seed)
    for name, b in builders.items():
        if name not in stage_models:
            continue
        for bs in s.batch:
            graphs = {st: b.graph(st, (w, h), bs) for st in s.stages}
            echo(f"{b.cfg} {w}x{h} batch {bs}: {len(graphs)} graphs built")
            host[((w, h), bs)] = host_conversion_ms(frames[:bs])
            for t in s.threads:
                tm = time_interleaved({st: g.path for st, g in graphs.items()}, t, frames[:bs], budget_s=s.budget,
                                      min_runs=s.min_runs, max_runs=s.max_runs, progress=progress,
                                      desc=f"{b.cfg} {t} thread(s) batch {bs}")
                for st, g in graphs.items():
                    measured.append((g, t, tm[st]))
                echo(f"{b.cfg} {t} thread(s) batch {bs}: " + ", ".join(f"{st} {tm[st]['p50']:.1f}" for st in graphs) + " ms (p50)")
            if s.data and bs == 1:
                for st, g in graphs.items():
                    accuracy[(b.cfg, (w, h), st)] = evaluate_graph(g.path, g.input_format, g.channels, s, (w, h), progress)
                    echo(f"{b.cfg} {st}: mAP50 {accuracy[(b.cfg, (w, h), st)]['map50']:.4f}")
    labels = {int(k): v for k, v in s.thread_labels.items()}
    rows = stage_rows(measured, peaks, host, labels, accuracy, isa=isa)
    picks = detector_picks(rows, isa)
    for p in picks:
        echo(f"{p['model']} {p['threads']} thread(s) batch {p['batch']}: the Detector would pick {p['stage']} ({p['form']}, "
             f"{p['p50_ms']:.1f} ms, {p['speedup'] or float('nan'):.2f}x fp32-silu)")
    return {"rows": rows, "picks": picks, "host_conversion_ms": {f"{k[0][0]}x{k[0][1]} b{k[1]}": v for k, v in host.items()},
            "prune": {b.cfg: b.prune_info for b in builders.values() if b.prune_info},
            "build_s": {b.cfg: {k: round(v, 2) for k, v in b.build_s.items()} for b in builders.values()},
            "samples_ms": {f"{g.cfg} {g.stage} t{t} b{g.batch}": tm["samples_ms"] for g, t, tm in measured},
            "random_weights": not s.weights}


def evaluate_graph(path, input_format: str, channels: str, s: SuiteSettings, imgsz, progress: bool) -> dict:
    from export.report import onnx_predictor
    from models.evaluate import evaluate

    pred = onnx_predictor(path, input_format, channels, threads=max(s.threads))
    r = evaluate(pred, s.data, imgsz=tuple(imgsz), input_format="uint8_nhwc_bgr", max_images=s.eval_images, progress=progress)
    return {"map50": r.map50, "map50_95": r.map, "images": r.n_images}


def run_bundles(s: SuiteSettings, peaks: dict, progress: bool, echo, isa=None) -> list[dict]:
    """Every graph of every bundle at each thread count, side by side (graphs of one static batch
    and input size together; a ladder rung at its own size). Speed-ups against the bundle's own
    FP32 graph (key ``reference``)."""
    from bench.stages import BuiltGraph, host_conversion_ms, random_frames, stage_rows, time_interleaved
    from edge.bundle import load_bundle

    measured, accuracy, host = [], {}, {}
    for d in s.bundles:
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
            frames = random_frames(nb, *imgsz, seed=s.seed)
            host[(imgsz, nb)] = host_conversion_ms(frames)
            for t in s.threads:
                tm = time_interleaved({k: g.path for k, g in group.items()}, t, frames, budget_s=s.budget, min_runs=s.min_runs,
                                      max_runs=s.max_runs, progress=progress, desc=f"{name} {t} thread(s) batch {nb}")
                measured += [(g, t, tm[k]) for k, g in group.items()]
        if s.data:
            for k, g in graphs.items():
                accuracy[(name, g.imgsz, k)] = evaluate_graph(g.path, g.input_format, g.channels, s, g.imgsz, progress)
        echo(f"{name}: {len(graphs)} graphs timed")
    labels = {int(k): v for k, v in s.thread_labels.items()}
    return stage_rows(measured, peaks, host, labels, accuracy, baseline="reference", isa=isa)


def _default_out(s: SuiteSettings, mid: str) -> Path:
    base = Path(__file__).resolve().parent / "results" / mid
    return base / "quick" if s.mode == "quick" else base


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


def run(opts: SuiteOptions) -> int:
    """``edge-bench run``: the suite as ``opts`` asks, results written into ``opts.out`` (default
    ``bench/results/<machine-id>/``); a bad option is an :class:`~earlap.errors.OptionError`
    naming it, raised before any work."""
    from bench.machine import machine_info

    t_start = time.perf_counter()
    echo = _Echo()
    progress = opts.progress
    info = machine_info()
    cores = info["usable_cpus"] or os.cpu_count() or 1
    s = opts.settings(cores)
    mid = opts.machine_id or info["machine_id"]
    out = opts.out or _default_out(s, mid)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise OptionError("{out} {path}: not a writable folder ({why}); choose another", "out", path=out, why=exc.strerror) from None
    if s.data:
        from models.data import load_data_config

        load_data_config(s.data)  # a bad data.yaml fails here, before any work
    check_models(s)
    check_bundles(s)
    previous = _previous(out)
    echo(f"edge-bench {s.mode} on {mid}; parts {', '.join(s.parts)}; results to {out}")

    tmp = None
    if opts.cache:
        work = opts.cache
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
        "mode": s.mode, "machine": {**info, "machine_id": mid}, "thread_labels": s.thread_labels,
        **isa_record(),  # host_isa, int8_kernel, exact_forms, isa_text, isa_override
        "settings": s.record(),
    }
    echo(f"instruction sets: {results['isa_text']}" + (f" (EARLAP_ISA={results['isa_override']}; timings are this CPU's)"
                                                      if results["isa_override"] else ""))
    try:
        from bench.stages import GraphBuilder

        builders: dict[str, GraphBuilder] = {}

        def builder(cfg: str | None) -> GraphBuilder:
            key = cfg or "weights"
            if key not in builders:
                weights = None if cfg or s.weights is None else str(s.weights)
                builders[key] = GraphBuilder(cfg or "custom", work / key, nc=s.nc, weights=weights,
                                             prune_size=s.prune_size, round_to=s.round_to, seed=s.seed, calib_images=s.calib_images,
                                             data=None if s.data is None else str(s.data), progress=progress, echo=echo)
            return builders[key]

        stage_models = []
        if "stages" in s.parts:
            for m in ([None] if s.weights else s.models):
                builder(m)
                stage_models.append(m or "weights")
        peaks = None
        if "stages" in s.parts or s.bundles:
            from bench.peaks import measure_peaks

            echo("measuring fp32 and int8 peaks")
            peaks = measure_peaks(s.threads, runs=7 if s.mode == "full" else 5, seed=s.seed, log=echo)
            results["peaks"] = peaks
        if "stages" in s.parts:
            results["stages"] = run_stages(s, builders, stage_models, peaks, progress, echo, isa)
        if s.bundles:
            from bench.stages import detector_picks

            results["bundles"] = run_bundles(s, peaks, progress, echo, isa)
            results["bundle_picks"] = detector_picks(results["bundles"], isa, baseline="reference", fp32_fallback=None)
        if "hotpath" in s.parts:
            from bench.hotpath import run_hotpath

            echo("hot path")
            results["hotpath"] = run_hotpath(repeats=s.hot_repeats, progress=progress)
        if "feasibility" in s.parts:
            from bench.e2e import largest_feasible, measure_feasibility

            fb = {m: builder(m) for m in s.feasibility_models}
            echo(f"feasibility: {', '.join(fb)} x {', '.join(f'{w}x{h}' for w, h in s.feasibility_sizes)}")
            bn = [s.imgsz] if s.cameras in s.batch and s.cameras > 1 else []
            feas = measure_feasibility(fb, s.feasibility_sizes, work, n_cameras=s.cameras, batch_n_sizes=bn,
                                       runs=s.plan_runs, progress=progress, echo=echo)
            feas["largest"] = largest_feasible(feas["rows"])
            if not bn:
                notes.append(f"feasibility: only the round-robin plan was measured (no batch-{s.cameras} graphs in this run; "
                             f"add {s.cameras} to --batch for the batch plan at {s.imgsz[0]}x{s.imgsz[1]})")
            elif any(tuple(z) != tuple(s.imgsz) for z in s.feasibility_sizes):
                notes.append(f"feasibility: the batch-{s.cameras} plan was measured at {s.imgsz[0]}x{s.imgsz[1]} "
                             "(the stage size) only; the other sizes have the round-robin plan")
            results["feasibility"] = feas
        if "e2e" in s.parts:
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
    if not s.weights and "stages" in s.parts:
        notes.append("stage graphs have random weights: latency is what they measure (it does not depend on the values)")
    results["notes"] = notes
    from bench.report import readme_section, update_readme, write_outputs

    repo_root = Path(__file__).resolve().parents[1]
    written = write_outputs(results, out, repo_root)
    if opts.readme:
        update_readme(opts.readme, readme_section(results, out, opts.readme.resolve().parent))
        echo(f"rewrote the bench block of {opts.readme}")
    echo(f"done in {results['duration_s']:.0f} s: " + ", ".join(p.name for p in written) + f" in {out}")
    print((out / "results.md").read_text())
    return 0


def run_e2e(s: SuiteSettings, builder, feas: dict | None, work: Path, progress: bool, echo, notes: list) -> dict:
    from bench.e2e import builder_bundle, demo_bundle_path, e2e_result, run_daemon

    random_weights = False
    if s.e2e_bundle:
        bundle = Path(s.e2e_bundle)
    elif demo_bundle_path() is not None:
        bundle = demo_bundle_path()
    else:
        pick = (feas or {}).get("largest")
        if pick is None and feas and feas.get("rows"):
            pick = min(feas["rows"], key=lambda r: r["utilization"])
        if pick is not None:
            cfg, imgsz = pick["model"], tuple(pick["imgsz"])
        else:
            cfg, imgsz = s.feasibility_models[0], s.imgsz
        from bench.stages import host_int8_stage

        b = builder(cfg)
        g = b.graph(host_int8_stage(), imgsz, 1)
        bundle = builder_bundle(b, g, work / f"e2e-bundle-{b.tag}-{g.stage}-{imgsz[0]}x{imgsz[1]}")
        random_weights = True
        notes.append(f"e2e: no demo bundle (edge/bundles/demo) yet; the daemon ran a random-weight {cfg} {imgsz[0]}x{imgsz[1]} "
                     "INT8 image-input bundle (no detection passes f1: rates, gaps and CPU shares only)")
    echo(f"end to end: the daemon for {s.e2e_duration:g} s on the synthetic rig with {bundle}")
    from bench.e2e import demo_source

    source = demo_source(s.route_s, s.route_m, s.seed)
    r = source["route"]
    echo(f"synthetic route {r['length_m']:g} m / {r['duration_s']:g} s (rendered into the daemon's cache on first use)")
    with tempfile.TemporaryDirectory(prefix="edge-bench-e2e-") as td:  # a fresh outbox every run, --cache or not
        run = run_daemon(bundle, Path(td), s.e2e_duration, source=source, progress=progress)
    return e2e_result(run, str(bundle) if not random_weights else f"random-weight {bundle.name}", random_weights)
