"""What a run says about itself: the live snapshot (status line, ``/metrics``, ``/health``), the
CPU table and ``summary.json`` at the end, and its human-readable digest.

Everything here reads the daemon's parts (scheduler, intake, pipeline, detector, forwarder);
nothing changes them. ``summary.json``'s keys are documented in docs/daemon.md, "summary.json".
"""

from __future__ import annotations

import math
import time

import numpy as np

from edge.isa import host_info
from edge.metrics import rss_bytes

__all__ = ["SUMMARY_VERSION", "cpu_summary", "format_summary", "run_summary", "snapshot", "status_line"]

SUMMARY_VERSION = 1


def _pct(values, q) -> float | None:
    return round(float(np.percentile(values, q)), 3) if len(values) else None


def _finite(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def snapshot(d) -> dict:
    """Live state of the daemon ``d`` for the status line, /metrics and /health."""
    sched = d.scheduler
    now = time.monotonic()
    cams = {}
    stats = d.intake.stats if d.intake is not None else {}
    if sched is not None:
        states = sched.camera_states()
        for c, m in sched.monitors.items():
            st = stats.get(c, {})
            cams[c] = {
                "state": states[c],
                "active": 1 if states[c] == "active" else 0,
                "rate_hz": _finite(m.live_rate_hz(now)),
                "max_gap_ms": _finite(1e3 * m.max_gap_s) if m.count > 1 else None,
                "inferences": m.count,
                "misses": m.misses,
                "frames": st.get("items", 0),
                "bad_frames": st.get("bad", 0),
            }
    fw = d.forwarder
    errors = d.errors.snapshot()
    status = "ok"
    if cams:
        if not any(v["active"] for v in cams.values()):
            status = "failed"
        elif not all(v["active"] for v in cams.values()) or any(v["misses"] for v in cams.values()):
            status = "degraded"
    if fw is not None and fw.error is not None and status == "ok":
        status = "degraded"
    counts = d.pipeline.counts if d.pipeline is not None else None
    return {
        "status": status,
        "uptime_s": round(now - d.t_run0, 2) if d.t_run0 is not None else 0.0,
        "guarantee": d.analysis.guarantee if d.analysis else None,
        "cameras": cams,
        "detector": {"latency_ms": d.last_latency_ms},
        "stages": {} if counts is None else {"frames": counts.frames, "f1": counts.f1, "f2": counts.f2, "f3": counts.f3},
        "reports": 0 if counts is None else counts.reports,
        "outbox_pending": fw.pending_count if fw is not None else None,
        "forwarder": {"alive": fw.is_alive if fw else False, "link_up": fw.link_up if fw else False,
                      "enabled": fw is not None},
        "errors": errors,
    }


def link_summary(fw) -> dict | None:
    """The link's budget and what went on the wire: bytes per budget window (the largest and the
    whole run's, from the forwarder's send log) against the budget."""
    if fw is None:
        return None
    cfg, sends = fw.config, list(fw.sends)
    window = cfg.budget_window_s
    busiest, j, acc = 0, 0, 0
    for t, n in sends:  # the largest sum over any interval [t0, t0 + window) that starts at a send
        acc += n
        while sends[j][0] <= t - window:
            acc -= sends[j][1]
            j += 1
        busiest = max(busiest, acc)
    return {"secure": fw.config.curve is not None, "budget_bytes_per_s": cfg.budget_bytes_per_s,
            "budget_window_s": window, "bytes_sent": fw.stats["bytes_sent"], "messages_sent": len(sends),
            "busiest_window_bytes": busiest,
            "window_allowance_bytes": None if fw.budget is None else fw.budget.capacity}


def status_line(s: dict) -> str:
    """One line of a :func:`snapshot`."""
    parts = [f"t={s['uptime_s']:5.1f}s"]
    for c, m in s["cameras"].items():
        hz = m["rate_hz"]
        gap = m["max_gap_ms"]
        flag = "" if m["state"] == "active" else f"[{m['state']}]"
        parts.append(f"{c} {hz:4.1f}Hz/{gap or 0:3.0f}ms{flag}" if hz is not None else f"{c} --{flag}")
    lat = s["detector"]["latency_ms"]
    parts.append(f"det {lat:.1f}ms" if lat else "det --")
    st = s["stages"]
    parts.append(f"f1 {st.get('f1', 0)} f2 {st.get('f2', 0)} f3 {st.get('f3', 0)}")
    parts.append(f"reports {s['reports']}" + (f" (pending {s['outbox_pending']})" if s["outbox_pending"] is not None else ""))
    nerr = sum(s["errors"].values())
    if nerr:
        parts.append(f"errors {nerr}")
    return " | ".join(parts)


def cpu_summary(cpu: dict) -> dict:
    """The CPU table of a ``CpuMeter.snapshot()``: percent of one core per component."""
    wall = max(cpu["wall_s"], 1e-9)
    th = dict(cpu["threads"])
    sp = cpu["spans"]
    native = th.get("native", 0.0)  # onnxruntime's pool threads (and any other unregistered thread)
    onnx = native + sp.get("detector.onnx_caller", 0.0)
    total = cpu["process_s"]
    sources = {k: v for k, v in th.items() if k.startswith("source:")}
    src_total = sum(sources.values())
    sharp = sp.get("intake", 0.0)
    replay = max(0.0, src_total - sharp - sp.get("poses", 0.0))  # the drivers' (here: the simulator's) own work
    runtime = max(0.0, total - onnx)

    def pct(x):
        return round(100.0 * x / wall, 2)

    by = {
        "onnx_inference": pct(onnx),
        "frame_intake": pct(sharp),
        "pose_history": pct(sp.get("poses", 0.0)),
        "source_replay": pct(replay),
        "frame_conversion": pct(sp.get("convert", 0.0)),
        "detector_pre": pct(sp.get("detector.pre", 0.0)),
        "detector_post": pct(sp.get("detector.post", 0.0)),
        "scheduler": pct(max(0.0, th.get("inference", 0.0) - sum(sp.get(k, 0.0) for k in (
            "convert", "detector.pre", "detector.post", "detector.onnx_caller")))),
        "f2_color": pct(sp.get("f2", 0.0)),
        "range": pct(sp.get("range", 0.0)),
        "f3_reconciler": pct(sp.get("f3", 0.0)),
        "f4_comms": pct(sp.get("f4", 0.0)),
        "outbox": pct(sp.get("outbox", 0.0)),
        "pipeline_other": pct(max(0.0, th.get("pipeline", 0.0) - sum(sp.get(k, 0.0) for k in ("f2", "range", "f3", "f4", "outbox")))),
        "main_status": pct(th.get("main", 0.0)),
        "metrics_http": pct(th.get("metrics", 0.0)),
    }
    return {
        "method": "per-thread user+system CPU from /proc/self/task (kernel accounting) grouped by the component "
                  "each thread runs, thread_time spans inside threads, os.times for the process",
        "wall_s": round(wall, 3),
        "process_cpu_s": round(total, 3),
        "cores_used": round(total / wall, 3),
        "percent_of_one_core": by,
        "onnx_inference_pct": pct(onnx),
        "runtime_pct": pct(runtime),
        "runtime_excl_source_replay_pct": pct(max(0.0, runtime - replay)),
        "threads_s": {k: round(v, 3) for k, v in th.items()},
        "spans_s": {k: round(v, 3) for k, v in sp.items()},
    }


def run_summary(d, cpu: dict, flushed, stuck: list[str]) -> dict:
    """``summary.json`` of the finished run of the daemon ``d`` (docs/daemon.md, "summary.json")."""
    sched = d.scheduler.summary()
    stats = d.intake.stats
    cams = {}
    for c in d.cameras:
        m = dict(sched["cameras"][c])
        ss = stats.get(c, {})
        m["frames_received"] = ss.get("items", 0)
        m["frames_bad"] = ss.get("bad", 0)
        m["bad_reasons"] = ss.get("bad_reasons", {})
        m["stream_errors"] = ss.get("errors", 0)
        m["window"] = d.intake.windows[c].stats()
        cams[c] = m
    rc = d.rate_cfg
    bar_gap = 1e3 * (rc.period_s + rc.tolerance_s)
    held = all(
        (m["achieved_hz"] or 0) >= rc.hz and (m["max_gap_ms"] or math.inf) <= bar_gap for m in cams.values() if m["inferences"] > 1
    )
    f2d = np.asarray(d.f2d_latency)
    dl = np.asarray(d.det_latency)
    p = d.pipeline
    objects = p.f3.objects
    outbox_counts = None
    try:
        from edge.outbox import Outbox

        if d.outbox_path is not None:  # role detector: no outbox (the mapper's)
            with Outbox(d.outbox_path, jsonl_path=None) as ob:
                outbox_counts = ob.counts()
    except Exception as exc:  # the summary must still be written
        outbox_counts = {"error": str(exc)}
    streams = {}
    for r in d.runners:
        for s in r.streams:
            row = dict(stats.get(s.info.name, {}))
            row.update(s.stats)
            streams[s.info.name] = row
    src = [r.describe() for r in d.runners]
    mem = rss_bytes()
    cache_bytes = sum(int(x.get("cache_bytes", 0)) for x in src)
    c = p.counts
    solver = d.solver
    return {
        "schema": "earlap-run-summary",
        "version": SUMMARY_VERSION,
        "started_utc": d.started_utc,
        "duration_s": round(time.monotonic() - d.t_run0, 3),
        "stopped_by": d.stop_reason,
        "config": d.config_path,
        "host": host_info(),
        "mode": d.mode,
        "rate_hz": rc.hz,
        "bar": {"min_rate_hz": rc.hz, "max_gap_ms": round(bar_gap, 3)},
        "guarantee": d.analysis.guarantee,
        "guarantee_held": bool(d.analysis.guarantee and sched["deadline_misses"] == 0),
        "bar_met_by_every_camera": bool(held),
        "deadline_misses": sched["deadline_misses"],
        "cameras": cams,
        "latency_ms": {
            "frame_to_detection": {"p50": _pct(f2d, 50), "p99": _pct(f2d, 99), "max": _pct(f2d, 100), "n": int(f2d.size)},
            "detector_run": {"p50": _pct(dl, 50), "p99": _pct(dl, 99), "max": _pct(dl, 100), "n": int(dl.size)},
        },
        "stages": {
            "frames_inferred": c.frames,
            "f1_detections": c.f1,
            "f2_kept": c.f2,
            "f3_observations": c.f3,
            "f3_objects": len(objects),
            "f4_reports": c.reports,
            "f4_objects_reported": len(p.latest),
        },
        "waits": {k: w.to_dict() for k, w in p.waits.items()},
        "reconciler": {**p.f3.stats, "solver": "process" if solver is not None else "inline",
                       **({"solver_calls": solver.calls, "solver_fallbacks": solver.fallbacks} if solver else {})},
        "comms": dict(p.f4.stats),
        "role": d.role,
        "split": None if d.sender is None else d.sender.summary(),
        "reports": {"committed_this_run": c.reports, "outbox": outbox_counts,
                    "outbox_path": str(d.outbox_path), "forwarder_flushed": flushed,
                    "forwarder": dict(d.forwarder.stats) if d.forwarder else None,
                    "link": link_summary(d.forwarder)},
        "ros2_outputs": next((o.summary() for o in d.outputs if hasattr(o, "summary")), None),
        "ground_truth": d.gt_score.summary(p.latest) if d.gt_score is not None else None,
        "cpu": cpu_summary(cpu),
        "memory": {"rss_bytes": mem.get("VmRSS"), "rss_anon_bytes": mem.get("RssAnon"), "rss_file_bytes": mem.get("RssFile"),
                   "peak_rss_bytes": mem.get("VmHWM"), "synthetic_cache_bytes": cache_bytes or None},
        "plan": d.analysis.to_dict(),
        "scheduler": {k: v for k, v in sched.items() if k != "cameras"},
        "detector": d.detector.describe(),
        "batch_detector": d.batch_detector.describe() if getattr(d, "batch_detector", None) is not None else None,
        "ladder": d.ladder,
        "step_down": _step_down(d),
        "sources": src,
        "streams": streams,
        "errors": d.errors.snapshot(),
        "stuck_streams": stuck,
    }


def _step_down(d) -> dict | None:
    """The governor's record (edge.governor), with each step's graph and its val mAP50."""
    gov = getattr(d, "governor", None)
    if gov is None:
        return None
    out = gov.to_dict()
    for st in out["steps"]:
        det = d.fallbacks.get(st["to"])
        acc = None if det is None else det.graph.accuracy
        st["graph"] = None if det is None else det.graph_key
        bdet = getattr(d, "batch_fallbacks", {}).get(st["to"])
        if bdet is not None:
            st["batch_graph"] = bdet.graph_key
        st["map50"] = None if acc is None else round(acc.map50, 4)
    return out


def format_summary(s: dict) -> str:
    """A human-readable digest of summary.json."""
    lines = [f"run {s['duration_s']:.1f} s ({s['stopped_by']}), mode {s['mode']}, plan {s['plan']['plan']}, "
             f"guarantee {str(s['guarantee']).lower()}, held {str(s['guarantee_held']).lower()}, "
             f"deadline misses {s['deadline_misses']}"]
    lad, det = s.get("ladder"), s.get("detector") or {}
    if lad:
        cost = lad.get("map50_cost_points")
        lines.append(f"rung {lad['chosen']}: graph {lad['graph']}" + (f", val mAP50 {lad['map50']:.4f}" if lad.get("map50") is not None else "")
                     + (f" ({cost:.2f} points below the top rung)" if cost else "")
                     + f"; {len(lad['rungs'])} rung(s) tried" + (" (pinned)" if lad.get("pinned") else ""))
    for st in (s.get("step_down") or {}).get("steps", []):
        lines.append(f"stepped down at t={st['t_s']:.1f} s from rung {st['from']} to {st['to']} ({st['graph']}"
                     + (f" + {st['batch_graph']}" if st.get("batch_graph") else "")
                     + (f", val mAP50 {st['map50']:.4f}" if st.get("map50") is not None else "")
                     + f"): run p95 {st['p95_ms']:.1f} ms > allowed {st['allowed_ms']:.1f} ms")
    if det.get("selection"):
        lines.append(f"detector: {det['selection'].get('chosen')} ({det.get('form')}): {det['selection'].get('reason')}; "
                     f"CPU {det['selection'].get('host')}")
    lines.append(f"{'camera':14s} {'Hz':>6s} {'max gap ms':>10s} {'inferences':>10s} {'extra':>5s} {'stalls':>6s} {'bad frames':>10s}")
    for c, m in s["cameras"].items():
        hz = m["achieved_hz"]
        gap = m["max_gap_ms"]
        lines.append(f"{c:14s} {hz if hz is not None else float('nan'):6.2f} {gap if gap is not None else float('nan'):10.1f} "
                     f"{m['inferences']:10d} {m['extra_inferences']:5d} {m['stalls']:6d} {m['frames_bad']:10d}")
    lat = s["latency_ms"]["frame_to_detection"]
    lines.append(f"frame-to-detection latency p50 {lat['p50']} ms, p99 {lat['p99']} ms; detector run p50 "
                 f"{s['latency_ms']['detector_run']['p50']} ms")
    st = s["stages"]
    lines.append(f"stages: f1 {st['f1_detections']} -> f2 {st['f2_kept']} -> f3 {st['f3_observations']} observations / "
                 f"{st['f3_objects']} objects -> f4 {st['f4_reports']} reports ({st['f4_objects_reported']} objects)")
    gt = s.get("ground_truth")
    if gt:
        lines.append(f"ground truth: {gt['artifacts']} artifacts, {len(gt['seen_by_a_camera'])} seen, {len(gt['reported'])} reported "
                     f"({len(gt['exactly_one_report'])} exactly once, {len(gt['duplicates'])} duplicated, "
                     f"{len(gt['false_reports'])} false), median error {gt['median_error_m']} m; FP by stage {gt['false_positives_by_stage']}")
    c = s["cpu"]
    lines.append(f"cpu: {c['cores_used']:.2f} cores; onnx inference {c['onnx_inference_pct']} % of one core, runtime "
                 f"{c['runtime_pct']} % (without source replay {c['runtime_excl_source_replay_pct']} %)")
    if s["errors"]:
        lines.append(f"counted errors: {s['errors']}")
    return "\n".join(lines)
