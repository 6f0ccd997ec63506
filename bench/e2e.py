"""End to end: the daemon on the synthetic rig, and the feasibility table (model x input size).

**The run** (:func:`run_daemon`): ``edge.daemon.Daemon`` exactly as ``edge run`` starts it, on the
synthetic 5-camera rig (``calib/rigs/d455x5.yaml``: 1280x800 at 25 Hz, NV12, a 10 Hz LiDAR,
odometry) with a bundle, in best-effort mode (so that an infeasible plan still runs and its
``guarantee: false`` is measured, not refused), metrics and transport off, for ``duration_s``.
From its ``summary.json``: per-camera achieved rate and largest gap, frame-to-detection latency,
deadline misses, CPU share by component. Each detection's completion time per camera is also
recorded (the daemon's result hook), giving the rate and gap over time for the plot.

**Feasibility** (:func:`measure_feasibility`, :func:`feasibility_rows`): for each model and input
size, the deployable graph (pruned + ReLU, INT8 cpu form, uint8 image input) is written into a
bundle and loaded by ``edge.detector.Detector`` with all cores, as the daemon does; its latency
is measured with the scheduler's own ``measure_latency`` for batch 1 (round robin) and, where a
batch-N graph was built, batch N (one batch per period), and the scheduler's ``analyze`` decides
feasibility: ``runs per period x (worst latency + overhead) <= period x (1 - margin)`` with the
daemon's defaults (5 Hz, margin 10 %, headroom 6 %, overhead 1 ms + the measured NV12 -> BGR
conversion). The largest feasible row (most GMACs per frame) is "the largest model/input that
holds 5 cameras x 5 Hz" on this machine.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from pathlib import Path

import numpy as np

from bench.stats import summarize

log = logging.getLogger(__name__)

__all__ = [
    "make_bundle", "builder_bundle", "demo_bundle_path", "demo_source", "daemon_config", "run_daemon", "e2e_result",
    "rate_and_gap_series", "measure_plan_latency", "conversion_ms", "feasibility_rows", "max_rate_hz", "largest_feasible",
    "measure_feasibility",
]


# ---------------------------------------------------------------------------------------------- bundles


def demo_bundle_path() -> Path | None:
    """The committed demo bundle (``edge/bundles/demo``), if there is one."""
    from edge.config import resolve_path

    try:
        p = resolve_path("pkg:edge/bundles/demo", Path("."))
    except Exception:  # noqa: BLE001 - no such package data
        return None
    return p if (p / "bundle.json").is_file() else None


def make_bundle(graph, model, root: Path, thresholds: float = 0.25) -> Path:
    """A bundle (``export.bundle``'s writer) holding one built graph as its ``cpu`` graph.

    ``graph``: a :class:`bench.stages.BuiltGraph`; ``model``: the torch model it came from (for
    strides and anchors). Class names are the artifact catalogue's (the daemon's filters need them).
    """
    from edge.artifacts import ARTIFACTS
    from export import bundle as xb
    from export.onnx_export import tool_version

    root = Path(root)
    if (root / "bundle.json").is_file():
        return root
    tmp = root.with_name(root.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    from bench.stages import STAGE_FORMS
    from edge.isa import form_isa

    shutil.copyfile(graph.path, tmp / xb.GRAPH_FILES["cpu"])
    form = STAGE_FORMS.get(graph.stage, "u8s8")
    entry = xb.graph_entry(tmp, "cpu", input_format=graph.input_format, channels=graph.channels, form=form,
                           isa=form_isa(form), quantization={"form": form, "note": "edge-bench: random weights, latency only"})
    entry["batch"] = int(graph.batch)
    info = xb.model_info(model, graph.params, graph.gmacs)
    names = [a.name for a in ARTIFACTS][: info["nc"]]
    if len(names) < info["nc"]:
        names += [f"class{i}" for i in range(len(names), info["nc"])]
    info["names"] = names
    xb.write(tmp, model=info, imgsz=graph.imgsz, graphs={"cpu": entry}, thresholds={n: float(thresholds) for n in names},
             files={}, provenance={"source": "edge-bench", "weights": "random He-normal" if not graph.extra.get("weights") else graph.extra["weights"]},
             stages=[], tool_version=tool_version())
    if root.exists():
        shutil.rmtree(root)
    tmp.rename(root)
    return root


def builder_bundle(builder, graph, root: Path) -> Path:
    """:func:`make_bundle` for a graph of a :class:`bench.stages.GraphBuilder` (its ReLU model gives
    strides and anchors); an existing bundle at ``root`` (a reused cache) is taken as it is."""
    root = Path(root)
    if (root / "bundle.json").is_file():
        return root
    return make_bundle(graph, builder.model("relu"), root)


# ---------------------------------------------------------------------------------------------- the run


def _daemon_class():
    from edge.daemon import Daemon

    class RecordingDaemon(Daemon):
        """The daemon, plus each detection's completion time per camera (for the plots)."""

        def on_result(self, cam, *args, **kwargs):
            self.bench_events.append((cam, time.monotonic()))
            return super().on_result(cam, *args, **kwargs)

    return RecordingDaemon


def demo_source(route_s: float | None = None, route_m: float | None = None, seed: int | None = None) -> dict:
    """The demo's synthetic source (``edge/config/demo.yaml``), optionally on another route
    (``route_s``: cycle seconds, ``route_m``: one-way length) or seed."""
    from edge.config import demo_config_path, load_config
    from edge.sources.synthetic import SyntheticConfig

    demo = load_config(demo_config_path())
    src = next((x for x in demo.sources if isinstance(x, SyntheticConfig)), None) or SyntheticConfig()
    d = src.model_dump(mode="json")
    if route_s is not None:
        d["route"]["duration_s"] = float(route_s)
    if route_m is not None:
        d["route"]["length_m"] = float(route_m)
    if seed is not None:
        d["seed"] = int(seed)
    return d


def daemon_config(bundle: Path, source: dict | None = None, *, mode: str = "best-effort", threads: int | None = None,
                  hz: float = 5.0) -> dict:
    """The daemon.yaml (as a dict) of the benchmark run: ``source`` (default: the demo's) on the
    D455 x5 rig, metrics, transport and the status line off."""
    return {
        "version": 1, "robot_id": "bench", "rig": "pkg:calib/rigs/d455x5.yaml", "bundle": str(bundle), "mode": mode,
        "detector": {"target": "cpu", "threads": threads}, "rate": {"hz": float(hz)}, "sources": [source or demo_source()],
        "metrics": {"enabled": False}, "transport": {"enabled": False}, "status": {"enabled": False},
        "logging": {"level": "warning"},
    }


def run_daemon(bundle: Path, out_dir: Path, duration_s: float, *, source: dict | None = None, progress: bool = True) -> dict:
    """Run the daemon; returns ``{"summary": summary.json, "events": {camera: [t, ...]}, "config": ...}``."""
    import yaml

    from edge.config import parse_config

    cfg_dict = daemon_config(bundle, source)
    cfg = parse_config(yaml.safe_dump(cfg_dict), "edge-bench daemon config")
    root = logging.getLogger()
    saved = (list(root.handlers), root.level)
    cls = _daemon_class()
    d = cls(cfg, Path("."), Path(out_dir), duration_s=duration_s, mode="best-effort", status=False, progress=progress,
            install_signals=False)
    d.bench_events = []
    try:
        d.open()
        d.plan(echo=lambda line: log.info("%s", line))
        t0 = time.monotonic()
        summary = d.run()
    finally:
        for h in list(root.handlers):
            if h not in saved[0]:
                root.removeHandler(h)
                h.close()
        for h in saved[0]:
            if h not in root.handlers:
                root.addHandler(h)
        root.setLevel(saved[1])
    events: dict[str, list[float]] = {c: [] for c in d.cameras}
    for cam, t in d.bench_events:
        events.setdefault(cam, []).append(round(t - t0, 4))
    return {"summary": summary, "events": events, "config": cfg_dict}


def rate_and_gap_series(times: list[float], window_s: float = 2.0, step_s: float = 0.25, end_s: float | None = None) -> dict:
    """Per-camera series from completion times (seconds): the rate in a sliding ``window_s`` window
    (detections in ``(t - window_s, t]`` / ``window_s``, every ``step_s`` from ``window_s`` on) and
    every gap between consecutive detections (at the later detection's time)."""
    if window_s <= 0 or step_s <= 0:
        raise ValueError("window_s and step_s must be positive")
    t = np.sort(np.asarray(list(times), float))
    if t.size == 0:
        return {"window_t": [], "rate_hz": [], "gap_t": [], "gap_ms": []}
    end = float(end_s if end_s is not None else t[-1])
    grid = np.arange(window_s, end + 1e-9, step_s)
    counts = np.searchsorted(t, grid, side="right") - np.searchsorted(t, grid - window_s, side="right")
    gaps = np.diff(t)
    return {"window_t": grid.round(3).tolist(), "rate_hz": (counts / window_s).round(3).tolist(),
            "gap_t": t[1:].round(3).tolist(), "gap_ms": (1e3 * gaps).round(2).tolist()}


def e2e_result(run: dict, bundle_desc: str, random_weights: bool) -> dict:
    """The compact e2e record the tables and JSON keep."""
    s = run["summary"]
    cams = {}
    for c, m in s["cameras"].items():
        cams[c] = {"achieved_hz": m.get("achieved_hz"), "max_gap_ms": m.get("max_gap_ms"), "inferences": m.get("inferences"),
                   "deadline_misses": m.get("deadline_misses"), "frames_received": m.get("frames_received"),
                   "extra_inferences": m.get("extra_inferences")}
    series = {c: rate_and_gap_series(ts, end_s=s.get("duration_s")) for c, ts in run["events"].items()}
    cpu = s.get("cpu", {})
    return {
        "bundle": bundle_desc, "random_weights": random_weights, "duration_s": s.get("duration_s"),
        "mode": s.get("mode"), "plan": s.get("plan", {}).get("plan"), "guarantee": s.get("guarantee"),
        "bar": s.get("bar"), "bar_met_by_every_camera": s.get("bar_met_by_every_camera"),
        "deadline_misses": s.get("deadline_misses"), "cameras": cams, "latency_ms": s.get("latency_ms"),
        "cpu": {"cores_used": cpu.get("cores_used"), "percent_of_one_core": cpu.get("percent_of_one_core"),
                "onnx_inference_pct": cpu.get("onnx_inference_pct"), "runtime_pct": cpu.get("runtime_pct"),
                "runtime_excl_source_replay_pct": cpu.get("runtime_excl_source_replay_pct")},
        "stages": s.get("stages"), "detector": s.get("detector"), "plan_analysis": s.get("plan"),
        "series": series,
    }


# ---------------------------------------------------------------------------------------------- feasibility


def sample_frames(n: int, w: int = 1280, h: int = 800, seed: int = 0) -> list:
    """Camera-sized smooth random BGR frames, as the daemon's own plan measurement uses."""
    from bench.stages import random_frames

    return list(random_frames(n, w, h, seed))


def measure_plan_latency(bundle_b1: Path, bundle_bn: Path | None, n_cameras: int, *, threads: int | None = None,
                         warmup: int = 2, runs: int = 8, frame_size=(1280, 800)) -> dict:
    """Latency of the Detector on the bundles, as the daemon's plan measures it:
    ``{1: LatencyStats, n: LatencyStats}`` (n only with a batch-n bundle)."""
    from edge.detector import Detector
    from edge.feasibility import measure_latency

    frames = sample_frames(max(n_cameras, 1), *frame_size)
    out = {}
    det = Detector(bundle_b1, target="cpu", threads=threads, spinning=False)
    try:
        out.update(measure_latency(det.detect, frames, [1], warmup=warmup, runs=runs))
    finally:
        det.close()
    if bundle_bn is not None and n_cameras > 1:
        det = Detector(bundle_bn, target="cpu", threads=threads, spinning=False)
        try:
            out.update(measure_latency(det.detect, frames, [n_cameras], warmup=warmup, runs=runs))
        finally:
            det.close()
    return out


def conversion_ms(frame_size=(1280, 800)) -> float:
    """The per-inference NV12 -> BGR conversion the daemon adds to the overhead (its own measurement)."""
    from edge.rateplan import nv12_conversion_ms

    return nv12_conversion_ms(*frame_size)


def feasibility_rows(measured: list[dict], n_cameras: int = 5, rate_cfg=None, extra_overhead_ms: float = 0.0) -> list[dict]:
    """One row per measured model/input: the scheduler's analysis of each plan.

    ``measured``: ``[{"model", "imgsz": (W, H), "gmacs", "latency": {batch: LatencyStats}}]``.
    ``rate_cfg``: an ``edge.feasibility.RateConfig`` (default: the daemon's defaults);
    ``extra_overhead_ms`` is added to its per-inference overhead (the frame conversion).
    """
    from edge.feasibility import RateConfig, analyze

    rc = rate_cfg or RateConfig()
    if extra_overhead_ms:
        rc = rc.model_copy(update={"overhead_ms": rc.overhead_ms + float(extra_overhead_ms)})
    rows = []
    for m in measured:
        a = analyze(m["latency"], n_cameras, rc, "strict", tuple(m["imgsz"]))
        opts = {}
        for name, o in a.options.items():
            opts[name] = {"median_ms": 1e3 * o.latency.median, "worst_ms": 1e3 * o.latency.worst, "busy_ms": 1e3 * o.busy_s,
                          "budget_ms": 1e3 * o.budget_s, "slack_ms": 1e3 * o.slack_s, "feasible": bool(o.feasible),
                          "frames_per_run": o.frames_per_run, "runs_per_period": o.runs_per_period}
        chosen = a.options[a.chosen]
        rows.append({
            "model": m["model"], "imgsz": list(m["imgsz"]), "gmacs": m.get("gmacs"), "cameras": n_cameras, "rate_hz": rc.hz,
            "plan": a.chosen, "feasible": bool(a.feasible), "busy_ms": 1e3 * chosen.busy_s, "budget_ms": 1e3 * chosen.budget_s,
            "slack_ms": 1e3 * chosen.slack_s, "utilization": chosen.busy_s / chosen.budget_s if chosen.budget_s > 0 else math.inf,
            "max_rate_hz": max_rate_hz(chosen, rc), "options": opts, "advice": list(a.advice),
            "overhead_ms": rc.overhead_ms,
        })
    rows.sort(key=lambda r: (r.get("gmacs") or 0.0, r["model"]), reverse=True)
    return rows


def max_rate_hz(option, rc) -> float:
    """The highest per-camera rate this plan would still hold (the same arithmetic, solved for the rate)."""
    per_period = option.busy_s
    if per_period <= 0:
        return math.inf
    return (1.0 - rc.margin) / (per_period * (1.0 + rc.headroom))


def largest_feasible(rows: list[dict]) -> dict | None:
    """The feasible row with the most GMACs per frame (ties: the larger input), or None."""
    ok = [r for r in rows if r["feasible"]]
    if not ok:
        return None
    return max(ok, key=lambda r: (r.get("gmacs") or 0.0, r["imgsz"][0] * r["imgsz"][1]))


def measure_feasibility(builders: dict, sizes: list[tuple[int, int]], work: Path, *, n_cameras: int = 5,
                        batch_n_sizes=(), threads: int | None = None, runs: int = 8, progress: bool = False, echo=print) -> dict:
    """Build (once), bundle and measure the deployable graph of every model x size; the batch plan
    (a batch-``n_cameras`` graph) is measured at the sizes in ``batch_n_sizes``. Returns
    ``{"rows": feasibility_rows(...), "measured": [...], "conversion_ms": ...}``."""
    from tqdm import tqdm

    from bench.stages import host_int8_stage

    conv = conversion_ms()
    measured = []
    stage = host_int8_stage()  # what the Detector runs on this CPU (U8S8 only where it is exact)
    combos = [(cfg, s) for cfg in builders for s in sizes]
    for cfg, (w, h) in tqdm(combos, desc="feasibility", disable=not progress, leave=False):
        b = builders[cfg]
        g1 = b.graph(stage, (w, h), 1)
        b1 = builder_bundle(b, g1, work / f"bundle-{b.tag}-{stage}-{w}x{h}-b1")
        bn = None
        if (w, h) in {tuple(z) for z in batch_n_sizes} and n_cameras > 1:
            gn = b.graph(stage, (w, h), n_cameras)
            bn = builder_bundle(b, gn, work / f"bundle-{b.tag}-{stage}-{w}x{h}-b{n_cameras}")
        lat = measure_plan_latency(b1, bn, n_cameras, threads=threads, runs=runs)
        measured.append({"model": b.cfg, "imgsz": (w, h), "gmacs": g1.gmacs, "latency": lat, "stage": stage})
        echo(f"feasibility {b.cfg} {w}x{h}: batch 1 median {1e3 * lat[1].median:.1f} ms, worst {1e3 * lat[1].worst:.1f} ms"
             + (f"; batch {n_cameras} median {1e3 * lat[n_cameras].median:.1f} ms" if n_cameras in lat else ""))
    rows = feasibility_rows(measured, n_cameras, extra_overhead_ms=conv)
    samples = [{"model": m["model"], "imgsz": list(m["imgsz"]),
                "latency_ms": {str(k): [round(1e3 * s, 3) for s in v.samples] for k, v in m["latency"].items()},
                "summary_ms": {str(k): summarize([1e3 * s for s in v.samples]) for k, v in m["latency"].items()}}
               for m in measured]
    return {"rows": rows, "measured": samples, "conversion_ms": conv}
