"""``edge-bench jitter``: what stretches the gaps of the rate guarantee, measured on the daemon demo.

    edge-bench jitter [--duration 40] [--repeats 2] [--variants inline:0.02,process:0.02,process:0.06]

Each variant runs the demo daemon (the synthetic rig, the demo bundle, strict mode, round robin)
for ``--duration`` seconds: ``SOLVER:HEADROOM``, where SOLVER is where f3 solves its factor
graphs (``inline`` in the pipeline thread, ``process`` in the worker process) and HEADROOM the
rate plan's scheduling headroom. Recorded per run: every regular slot's detector-run time
(median, p95, p99, max), every camera's largest gap and the deadline misses (gaps above the
220 ms bar), and the time of each f3 update as the pipeline thread sees it. Variants run
interleaved (one run of each per repeat), so load that comes and goes hits all alike. The result
is ``bench/results/<machine-id>/jitter.json`` (atomically) and a table on stdout.

Why these two knobs: gtsam's Python binding holds the GIL for a whole optimization (so the
inference thread cannot hand over its result meanwhile), and a camera's gap is the scheduling
period plus the change of the detector's latency from one of its runs to the next, which on a
loaded 2-core machine varies by more than the 20 ms the bar allows beyond the period.

The library call is ``run(JitterOptions(duration=..., repeats=..., variants=...))`` (:mod:`bench.options`).
"""

from __future__ import annotations

import logging
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from bench.options import JitterOptions


def _pct(a, q):
    return round(float(np.percentile(a, q)), 2) if len(a) else None


def _timed(fn, sink: list):
    """``fn`` that appends each call's wall time (ms) to ``sink``."""
    def timed(*args):
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            sink.append(1e3 * (time.perf_counter() - t0))

    return timed


def run_once(solver: str, headroom: float, duration_s: float, out_dir: Path) -> dict:
    """One demo run with the variant; returns its measurements."""
    import edge.reconciler as rec
    from edge.config import demo_config_path, load_config
    from edge.daemon import Daemon
    from edge.rateplan import InfeasiblePlan

    cfg = load_config(demo_config_path())
    cfg = cfg.model_copy(update={
        "rate": cfg.rate.model_copy(update={"plan": "round_robin", "headroom": headroom}),
        "filters": cfg.filters.model_copy(update={"reconciler_solver": solver}),
        "metrics": cfg.metrics.model_copy(update={"enabled": False}),
    })
    f3_ms: list[float] = []
    orig = rec.Reconciler.update
    timed = _timed(orig, f3_ms)
    runs: list[float] = []
    d = Daemon(cfg, demo_config_path().parent, out_dir, duration_s=duration_s, status=False, progress=False,
               install_signals=False)
    rec.Reconciler.update = timed
    try:
        d.open()
        try:
            d.plan(echo=lambda line: None)
        except InfeasiblePlan:  # a variant the start-up measurement refused: a row that says so
            a = d.analysis
            d.close()
            return {"solver": solver, "headroom": headroom, "infeasible": True, "graph": d.detector.graph_key,
                    "busy_ms": round(1e3 * a.plan.busy_s, 2), "budget_ms": round(1e3 * a.plan.budget_s, 2)}
        d.detect = _timed(d.detect, runs)  # the scheduler is built in run() and calls this instance's detect
        s = d.run()
    finally:
        rec.Reconciler.update = orig
    gaps = {c: m["max_gap_ms"] for c, m in s["cameras"].items()}
    return {
        "solver": solver, "headroom": headroom, "duration_s": s["duration_s"], "graph": s["detector"]["graph_key"],
        "run_ms": {"median": _pct(runs, 50), "p95": _pct(runs, 95), "p99": _pct(runs, 99), "max": _pct(runs, 100),
                   "n": len(runs)},
        "f3_update_ms": {"median": _pct(f3_ms, 50), "p99": _pct(f3_ms, 99), "max": _pct(f3_ms, 100), "n": len(f3_ms)},
        "max_gap_ms": gaps, "largest_gap_ms": max(v for v in gaps.values() if v is not None),
        "min_rate_hz": min(m["achieved_hz"] for m in s["cameras"].values() if m["achieved_hz"] is not None),
        "deadline_misses": s["deadline_misses"],
    }


def table(rows: list[dict]) -> str:
    lines = ["| solver | headroom | graph | run ms median / p95 / p99 / max | f3 update ms p99 / max | largest gap ms | "
             "min Hz | deadline misses |", "|---|---:|---|---|---|---:|---:|---:|"]
    for r in rows:
        if r.get("infeasible"):
            lines.append(f"| {r['solver']} | {r['headroom']:.2f} | {r['graph']} | refused at start: busy {r['busy_ms']} ms "
                         f"per period > budget {r['budget_ms']} ms | - | - | - | - |")
            continue
        m, f = r["run_ms"], r["f3_update_ms"]
        lines.append(f"| {r['solver']} | {r['headroom']:.2f} | {r['graph']} | {m['median']} / {m['p95']} / {m['p99']} / {m['max']} | "
                     f"{f['p99']} / {f['max']} | {r['largest_gap_ms']:.1f} | {r['min_rate_hz']:.2f} | {r['deadline_misses']} |")
    return "\n".join(lines)


def run(opts: JitterOptions) -> int:
    """Every variant of ``opts`` ``opts.repeats`` times, interleaved; writes jitter.json."""
    import tempfile

    from bench.machine import machine_id, machine_info
    from earlap.atomic import atomic_write_json

    logging.getLogger("edge").setLevel(logging.WARNING)
    m = machine_info()
    out_dir = opts.out or Path(__file__).resolve().parent / "results" / machine_id(m)
    rows = []
    with tempfile.TemporaryDirectory(prefix="edge-bench-jitter-") as td:
        for k in range(opts.repeats):
            for i, (solver, hr) in enumerate(opts.variants):
                r = run_once(solver, hr, opts.duration, Path(td) / f"{k}-{i}")
                r["repeat"] = k
                rows.append(r)
                if r.get("infeasible"):
                    print(f"{solver}:{hr:g} repeat {k}: refused at start (busy {r['busy_ms']} > budget {r['budget_ms']} ms)", flush=True)
                    continue
                print(f"{solver}:{hr:g} repeat {k}: largest gap {r['largest_gap_ms']:.1f} ms, runs p99 {r['run_ms']['p99']} ms, "
                      f"f3 max {r['f3_update_ms']['max']} ms", flush=True)
    result = {"schema": "earlap-jitter", "version": 1, "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "command": f"edge-bench jitter --duration {opts.duration:g} --repeats {opts.repeats} --variants {opts.variants_text}",
              "machine": m, "rows": rows}
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / "jitter.json", result)
    print(table(rows))
    print(f"wrote {out_dir / 'jitter.json'}")
    return 0
