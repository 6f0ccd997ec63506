"""Measurements for the bundle's ``report.md``: onnxruntime CPU latency, graph evaluation, the table.

Latency is the median of ``runs`` timed runs after one warm-up, onnxruntime CPU provider with
``threads`` intra-op threads, batch 1, on a letterboxed frame in the graph's own input format (a
uint8-input graph is timed with its in-graph preprocessing; a float graph without the host-side
conversion), threads not spin-waiting. Timings on a shared machine are noisy: compare rows of one
report, not reports.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def graph_input(sess) -> tuple[str, str, tuple]:
    inp = sess.get_inputs()[0]
    fmt = "uint8_nhwc" if inp.type == "tensor(uint8)" else "float32_nchw"
    return inp.name, fmt, tuple(inp.shape)


NO_SPIN = {"session.intra_op.allow_spinning": "0"}


def latency_ms(onnx_path, runs: int = 10, threads: int = 2, options: dict | None = None, seed: int = 0) -> float | None:
    """Median latency in ms of one graph (None if ``runs`` is 0). Threads do not spin-wait unless
    ``options`` says so (on a shared machine spinning threads fight the other processes)."""
    from export.onnx_export import ort_session

    if runs <= 0:
        return None
    sess = ort_session(onnx_path, threads=threads, options=NO_SPIN if options is None else options)
    name, fmt, shape = graph_input(sess)
    rng = np.random.default_rng(seed)
    if fmt == "uint8_nhwc":
        x = rng.integers(0, 256, size=shape, dtype=np.uint8)
    else:
        x = rng.random(size=shape, dtype=np.float32)
    sess.run(None, {name: x})
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        sess.run(None, {name: x})
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def interleaved_latency(paths: dict[str, str | os.PathLike], runs: int = 10, threads: int = 2,
                        options: dict | None = None, seed: int = 0) -> dict[str, dict]:
    """Time several graphs side by side: one run of each in turn, ``runs`` rounds, so load from
    other processes hits every graph alike. Returns ``{name: {median_ms, min_ms, cpu_ms, runs, times_ms}}``
    (``cpu_ms``: process CPU time per run, all threads: what the run costs whatever the load;
    ``times_ms``: each round's wall time, in round order)."""
    from export.onnx_export import ort_session

    rng = np.random.default_rng(seed)
    frame = None
    items = []
    for name, p in paths.items():
        sess = ort_session(p, threads=threads, options=options)
        iname, fmt, shape = graph_input(sess)
        if frame is None:
            h, w = (shape[1], shape[2]) if fmt == "uint8_nhwc" else (shape[2], shape[3])
            frame = rng.integers(0, 256, size=(1, h, w, 3), dtype=np.uint8)
        x = frame if fmt == "uint8_nhwc" else np.ascontiguousarray(frame.transpose(0, 3, 1, 2), dtype=np.float32) / 255.0
        sess.run(None, {iname: x})
        items.append((name, sess, iname, x, []))
    cpu: dict[str, list] = {name: [] for name, *_ in items}
    for _ in range(runs):
        for name, sess, iname, x, ts in items:
            c0 = time.process_time()
            t0 = time.perf_counter()
            sess.run(None, {iname: x})
            ts.append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return {name: {"median_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * float(np.min(ts)),
                   "cpu_ms": 1e3 * float(np.median(cpu[name])), "runs": len(ts), "times_ms": [1e3 * t for t in ts]}
            for name, _, _, _, ts in items}


def onnx_predictor(onnx_path, input_format: str, channels: str, threads: int = 2, optimization: str = "all"):
    """A models.evaluate callable: uint8 BGR NHWC letterboxed batch -> decoded (B, N, 5 + nc)."""
    from export.onnx_export import INPUT_NAME, ort_session, to_graph_input

    sess = ort_session(onnx_path, threads=threads, optimization=optimization)

    def predict(x: np.ndarray) -> np.ndarray:
        outs = [sess.run(None, {INPUT_NAME: to_graph_input(x[i : i + 1], input_format, channels)})[0] for i in range(len(x))]
        return np.concatenate(outs, 0)

    return predict


def _fmt(v, spec: str, empty: str = "-") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return empty
    return format(v, spec)


def stages_table(stages: list[dict]) -> str:
    """The stage rows as Markdown; with a report split (``row["report"]``), its two columns too."""
    split = next((s["report"]["split"] for s in stages if s.get("report")), None)
    head = "| stage | act | params | GMACs | file | size (MB) | mAP50 | mAP50-95 |"
    rule = "|---|---|---:|---:|---|---:|---:|---:|"
    if split:
        head += f" {split} mAP50 | {split} mAP50-95 |"
        rule += "---:|---:|"
    rows = [head + " CPU latency (ms) |", rule + "---:|"]
    for s in stages:
        rep = s.get("report") or {}
        rows.append(
            f"| {s['stage']} | {s.get('act', '-')} | {_fmt(s.get('params'), ',')} | {_fmt(s.get('gmacs'), '.2f')} | "
            f"{s.get('file') or '-'} | {_fmt(s.get('size_mb'), '.2f')} | {_fmt(s.get('map50'), '.4f')} | "
            f"{_fmt(s.get('map50_95'), '.4f')} |"
            + (f" {_fmt(rep.get('map50'), '.4f')} | {_fmt(rep.get('map50_95'), '.4f')} |" if split else "")
            + f" {_fmt(s.get('latency_ms'), '.1f')} |"
        )
    return "\n".join(rows)


def render_report(info: dict) -> str:
    """``report.md`` text from the build's summary ``info`` (stages, settings, machine)."""
    lines = [f"# Export report: {info['title']}", ""]
    lines += [f"Built {info['created_utc']} by edge-export {info['tool_version']} from `{info['source']}` "
              f"(sha256 {info['source_sha256'][:16]}...).", ""]
    lines += ["## Stages", "", stages_table(info["stages"]), ""]
    lines += [
        f"Latency: onnxruntime {info.get('ort_version', '?')} CPU provider, {info.get('threads', 2)} threads (not spin-waiting), batch 1, "
        f"input {info['imgsz'][0]}x{info['imgsz'][1]}, median of {info.get('latency_runs', 0)} runs on {info.get('cpu', '?')}; "
        "torch stages are timed through a temporary FP32 ONNX export of that stage. "
        "mAP: " + (f"`{info['data']}` {info.get('split', 'val')} split, models.evaluate (COCO mAP)." if info.get("data") else "no --data given.")
        + (f" The {info['report_split']} columns: the same stages on the {info['report_split']} split, for reporting only "
           "(thresholds, INT8 precision and the --max-drop gate read val)." if info.get("report_split") else ""),
        "",
    ]
    if info.get("losses"):
        lines += ["## Where the mAP50 goes", "", "| step | mAP50 change (points) |", "|---|---:|"]
        for step, d in info["losses"]:
            lines.append(f"| {step} | {d:+.2f} |")
        lines.append("")
    lines += ["## Settings", ""]
    for k, v in info.get("settings", {}).items():
        lines.append(f"- **{k}**: {v}")
    lines.append("")
    if info.get("graphs"):
        lines += ["## Graphs", "", "| key | file | target | form | size | input | channels | right for | val mAP50 | layers kept float |",
                  "|---|---|---|---|---|---|---|---|---:|---|"]
        for key, g in info["graphs"].items():
            size = f"{g['width']}x{g['height']}" if g.get("width") else f"{info['imgsz'][0]}x{info['imgsz'][1]}"
            acc = g.get("accuracy")
            m = f"{acc['map50']:.4f}" + (" (Q/DQ reference)" if acc.get("evaluated_as") == "qdq-reference" else "") if acc else "-"
            lines.append(f"| {key} | {g['file']} | {g['target']} | {g.get('form') or g['precision']} | {size} | {g['input_format']} | "
                         f"{g['channels']} | {', '.join(g.get('isa') or []) or 'any'} | {m} | "
                         f"{'; '.join(g.get('fp32_layers') or []) or '-'} |")
        lines.append("")
    if info.get("notes"):
        lines += ["## Notes", ""] + [f"- {n}" for n in info["notes"]] + [""]
    return "\n".join(lines)
