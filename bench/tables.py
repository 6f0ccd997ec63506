"""The Markdown pieces of the suite's output: cells, tables and the sentences that state a result.

Each function turns one part of a results dict (``results.json``'s content, built by
:mod:`bench.suite`) into Markdown text and nothing else: no files, no plots. :func:`fmt` and
:func:`md_table` are the primitives; the stage, pick, hot-path, feasibility, end-to-end and peaks
tables, :func:`isa_line`, :func:`headline` and :func:`pick_sentence` are what
:mod:`bench.report` puts together into ``results.md`` and the README section. Results written by
earlier versions (no ISA record, rows without the INT8-form columns) render with ``-`` cells.
"""

from __future__ import annotations

import math

__all__ = ["fmt", "md_table", "size_text", "by_model", "stage_table", "picks_table", "isa_line", "hotpath_table",
           "feasibility_table", "e2e_tables", "peaks_table", "headline", "pick_sentence"]


def fmt(v, spec: str = ".1f", empty: str = "-") -> str:
    """``format(v, spec)``, or ``empty`` for None / NaN / inf; bools as yes/no."""
    if v is None:
        return empty
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and not math.isfinite(v):
        return empty
    try:
        return format(v, spec)
    except (TypeError, ValueError):
        return str(v)


def md_table(headers: list[str], rows: list[list], align: str | None = None) -> str:
    """A GitHub Markdown table; ``align`` one char per column (``l`` or ``r``; default: first
    column left, the rest right). Cells are converted with ``str``; ``|`` is escaped."""
    n = len(headers)
    align = align or ("l" + "r" * (n - 1))
    if len(align) != n:
        raise ValueError(f"align has {len(align)} columns, headers {n}")
    for r in rows:
        if len(r) != n:
            raise ValueError(f"row has {len(r)} cells, headers {n}: {r}")

    def cell(c) -> str:
        return str(c).replace("|", "\\|").replace("\n", " ")

    out = ["| " + " | ".join(cell(h) for h in headers) + " |",
           "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|"]
    out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def size_text(imgsz) -> str:
    """An input size as ``WxH``."""
    return f"{imgsz[0]}x{imgsz[1]}"


def _x(v, spec: str = ".2f") -> str:
    """A ratio as ``1.23x`` (``-`` when unknown)."""
    return fmt(v, spec) + ("x" if v is not None and isinstance(v, (int, float)) and math.isfinite(v) else "")


def stage_table(rows: list[dict], accuracy: bool = False) -> str:
    """The detector-stage table (rows of :func:`bench.stages.stage_rows`): the INT8 forms side by
    side, whether each is exact on the instruction sets the run had, and the Detector's pick
    (rows of results written before these columns existed show ``-``)."""
    headers = ["stage", "INT8 form", "exact here", "pick", "threads", "batch", "p50 ms", "p90 ms", "p99 ms", "frames/s",
               "frame to output ms", "speed-up", "speed-up frame to output", "GMACs", "GMAC/s", "% of peak", "params", "MB"]
    if accuracy:
        headers += ["mAP50", "mAP50-95"]
    body = []
    for r in rows:
        line = [r["label"], r.get("form") or "-", fmt(r.get("exact_here")), "**pick**" if r.get("pick") else "",
                r.get("threads_label", r["threads"]), r["batch"], fmt(r["p50_ms"]), fmt(r["p90_ms"]), fmt(r["p99_ms"]),
                fmt(r["throughput_fps"], ".2f"), fmt(r["frame_to_output_ms"]), fmt(r.get("speedup"), ".2f") + ("x" if r.get("speedup") else ""),
                fmt(r.get("speedup_frame_to_output"), ".2f") + ("x" if r.get("speedup_frame_to_output") else ""),
                fmt(r["gmacs"], ".1f"), fmt(r["gmac_s"], ".0f"), fmt(r.get("pct_of_peak"), ".0f"),
                fmt(r["params"], ","), fmt(r["file_mb"], ".1f")]
        if accuracy:
            line += [fmt(r.get("map50"), ".4f"), fmt(r.get("map50_95"), ".4f")]
        body.append(line)
    return md_table(headers, body, "llll" + "r" * (len(headers) - 4))


def picks_table(picks: list[dict]) -> str:
    """Per model, size, threads and batch: what the Detector's cpu target would run here
    (:func:`bench.stages.detector_picks`) and where its speed-up comes from."""
    body = []
    for p in picks:
        fastest = p.get("fastest_int8_stage")
        if fastest:
            fastest = f"{fastest} ({fmt(p.get('fastest_int8_p50_ms'))} ms{'' if p.get('fastest_int8_exact') else ', not exact here'})"
        body.append([p["model"], size_text(p["imgsz"]), p.get("threads_label", p["threads"]), p["batch"], f"**{p['stage']}**", p.get("form"),
                     fmt(p["p50_ms"]), fmt(p.get("baseline_p50_ms")), _x(p.get("speedup")), _x(p.get("speedup_paired")),
                     _x(p.get("speedup_frame_to_output")),
                     _x(p.get("prune_relu_speedup")), f"{_x(p.get('int8_speedup'))} ({p.get('best_int8_form') or '-'})",
                     _x(p.get("int8_ceiling")), fastest or "-", ", ".join(p.get("not_exact_here") or []) or "-"])
    return md_table(["model", "input", "threads", "batch", "Detector pick", "form", "p50 ms", "FP32 SiLU p50 ms", "speed-up",
                     "speed-up, median of rounds", "speed-up frame to output", "pruning + ReLU (FP32)", "INT8 over FP32 (best exact form)", "INT8 ceiling per MAC",
                     "fastest INT8 of any form", "timed, not exact here"], body, "llrrllrrrrrrrrll")


def isa_line(results: dict) -> str | None:
    """One sentence: the instruction sets the run had and what they mean for INT8 (None for
    results written before they were recorded)."""
    isa = results.get("host_isa")
    if isa is None:
        return None
    text = results.get("isa_text") or " ".join(isa)
    forced = results.get("isa_override")
    return (f"instruction sets: {text}; onnxruntime's INT8 kernel class here: `{results.get('int8_kernel')}`; INT8 forms exact "
            f"here: {', '.join(results.get('exact_forms') or []) or 'none'}"
            + (f" (EARLAP_ISA={forced} replaced the detected set; the timings are this CPU's)" if forced else ""))


def hotpath_table(rows: list[dict]) -> str:
    body = []
    for r in rows:
        name = f"**{r['method']}**" if r["ours"] else r["method"]
        body.append([r["group"], name, fmt(r["p50_ms"], ".2f"), fmt(r["p90_ms"], ".2f"), r["runs"],
                     fmt(r.get("speedup_vs_baseline"), ".1f") + "x", fmt(r["core_pct_on_robot"], ".1f")])
    return md_table(["work", "method (ours in bold)", "p50 ms", "p90 ms", "runs", "vs baseline", "% of one core on the robot"],
                    body, "llrrrrr")


def feasibility_table(rows: list[dict]) -> str:
    body = []
    for r in rows:
        rr = r["options"].get("round_robin", {})
        bt = r["options"].get("batch", {})
        body.append([r["model"], size_text(r["imgsz"]), fmt(r.get("gmacs"), ".1f"), fmt(rr.get("median_ms")), fmt(rr.get("worst_ms")),
                     fmt(bt.get("median_ms")), r["plan"], fmt(r["busy_ms"]), fmt(r["budget_ms"]), fmt(r["slack_ms"], "+.1f"),
                     fmt(r["max_rate_hz"], ".2f"), "**yes**" if r["feasible"] else "no"])
    return md_table(["model", "input", "GMACs", "batch 1 median ms", "batch 1 worst ms", f"batch {rows[0]['cameras'] if rows else 'N'} median ms",
                     "plan", "busy ms / period", "budget ms", "slack ms", "max Hz per camera", "holds"],
                    body, "llrrrrlrrrrl")


def e2e_tables(e: dict) -> str:
    cams = e["cameras"]
    body = [[c, fmt(m.get("achieved_hz"), ".2f"), fmt(m.get("max_gap_ms"), ".0f"), m.get("inferences"), m.get("deadline_misses"),
             m.get("frames_received")] for c, m in cams.items()]
    parts = [md_table(["camera", "achieved Hz", "largest gap ms", "inferences", "deadline misses", "frames received"], body)]
    lat = e.get("latency_ms") or {}
    f2d, det = lat.get("frame_to_detection", {}), lat.get("detector_run", {})
    parts.append("")
    parts.append(f"Frame-to-detection latency p50 {fmt(f2d.get('p50'))} ms, p99 {fmt(f2d.get('p99'))} ms; detector run p50 "
                 f"{fmt(det.get('p50'))} ms, p99 {fmt(det.get('p99'))} ms. Plan {e.get('plan')}, guarantee "
                 f"{fmt(e.get('guarantee'))}, bar (>= {fmt((e.get('bar') or {}).get('min_rate_hz'), 'g')} Hz, gap <= "
                 f"{fmt((e.get('bar') or {}).get('max_gap_ms'), '.0f')} ms) met by every camera: {fmt(e.get('bar_met_by_every_camera'))}.")
    cpu = e.get("cpu") or {}
    by = cpu.get("percent_of_one_core") or {}
    if by:
        parts += ["", md_table(["component", "% of one core"], [[k, fmt(v, ".2f")] for k, v in by.items()])]
        parts += ["", f"Cores used {fmt(cpu.get('cores_used'), '.2f')}; ONNX inference {fmt(cpu.get('onnx_inference_pct'), '.1f')} % "
                      f"of one core; the runtime's own work {fmt(cpu.get('runtime_pct'), '.1f')} % "
                      f"({fmt(cpu.get('runtime_excl_source_replay_pct'), '.1f')} % without the simulator's replay)."]
    st = e.get("stages") or {}
    if st:
        parts += ["", f"Stages: {st.get('frames_inferred')} frames inferred, f1 {st.get('f1_detections')} detections -> f2 "
                      f"{st.get('f2_kept')} -> f3 {st.get('f3_observations')} observations / {st.get('f3_objects')} objects -> f4 "
                      f"{st.get('f4_reports')} reports."]
    return "\n".join(parts)


def peaks_table(peaks: dict, labels: dict) -> str:
    """The measured fp32 and int8 peaks (GMAC/s) per thread count."""
    threads = sorted({int(t) for p in ("fp32", "int8") for t in (peaks.get(p) or {})})
    body = [[labels.get(str(t), labels.get(t, str(t))), fmt((peaks["fp32"]).get(t, peaks["fp32"].get(str(t))), ".0f"),
             fmt((peaks["int8"]).get(t, peaks["int8"].get(str(t))), ".0f")] for t in threads]
    return md_table(["threads", "fp32 GMAC/s", "int8 GMAC/s"], body)


def by_model(rows: list[dict]) -> dict:
    """Stage rows grouped by (model, input size), in first-seen order."""
    out: dict = {}
    for r in rows:
        out.setdefault((r["model"], tuple(r["imgsz"])), []).append(r)
    return out


def headline(results: dict) -> list[str]:
    """The sentences that matter: the export's speed ratio (issue 3) and the largest feasible model."""
    out = []
    rows = (results.get("stages") or {}).get("rows") or []
    labels = results.get("thread_labels", {})
    for (model, imgsz), rs in by_model(rows).items():
        t = max(r["threads"] for r in rs)
        pick = {r["stage"]: r for r in rs if r["threads"] == t and r["batch"] == 1}
        if "fp32-silu" in pick:
            for st in ("int8-cpu", "int8-cpu-img"):
                if st in pick and pick[st].get("speedup"):
                    r = pick[st]
                    caveat = " (not exact on this CPU: U8S8 may saturate without VNNI)" if r.get("exact_here") is False else ""
                    out.append(f"{model} {size_text(imgsz)}, {labels.get(str(t), t)} threads, batch 1: {r['label']} runs "
                               f"**{r['speedup']:.2f}x** faster than the FP32 SiLU graph ({r['p50_ms']:.1f} vs "
                               f"{pick['fp32-silu']['p50_ms']:.1f} ms; frame to output {r['speedup_frame_to_output']:.2f}x){caveat}.")
        p = next((p for p in (results.get("stages") or {}).get("picks") or []
                  if p["model"] == model and tuple(p["imgsz"]) == imgsz and p["threads"] == t and p["batch"] == 1), None)
        if p is not None:
            out.append(pick_sentence(p, results))
    feas = results.get("feasibility") or {}
    big = feas.get("largest")
    if big:
        out.append(f"Largest model/input that holds {big['cameras']} cameras x {big['rate_hz']:g} Hz here: **{big['model']} at "
                   f"{size_text(big['imgsz'])}** ({big['plan']}, {big['busy_ms']:.0f} of {big['budget_ms']:.0f} ms per period).")
    elif feas.get("rows"):
        out.append(f"No measured model/input holds {feas['rows'][0]['cameras']} cameras x {feas['rows'][0]['rate_hz']:g} Hz on this machine.")
    return out


def pick_sentence(p: dict, results: dict | None = None) -> str:
    """The Detector's pick on this host as a sentence: its speed-up over FP32 SiLU, what pruning +
    ReLU and INT8 each give, and the INT8 ceiling of this kernel class."""
    results = results or {}
    from edge.isa import ISA_NAMES

    names = p.get("host_isa") or results.get("host_isa") or []
    isa = " ".join(sorted(names, key=lambda n: ISA_NAMES.index(n) if n in ISA_NAMES else len(ISA_NAMES))) or "this CPU"
    s = (f"{p['model']} {size_text(p['imgsz'])}, {p.get('threads_label', p['threads'])} threads, batch {p['batch']}, on {isa} "
         f"(INT8 kernel `{p.get('int8_kernel')}`): the Detector would pick **{p['stage']}** ({p.get('form')}), ")
    if p.get("speedup"):
        paired = f"median of per-round ratios {_x(p['speedup_paired'])}; " if p.get("speedup_paired") else ""
        s += (f"**{p['speedup']:.2f}x** faster than the FP32 SiLU graph ({p['p50_ms']:.1f} vs {fmt(p.get('baseline_p50_ms'))} ms; "
              f"{paired}frame to output {_x(p.get('speedup_frame_to_output'))})")
    else:
        s += f"{p['p50_ms']:.1f} ms"
    parts = []
    if p.get("prune_relu_speedup"):
        parts.append(f"pruning + ReLU give {p['prune_relu_speedup']:.2f}x (FP32 SiLU against {p.get('fp32_stage')})")
    if p.get("int8_speedup"):
        parts.append(f"INT8 {p['int8_speedup']:.2f}x over that FP32 graph in its best exact form ({p.get('best_int8_form')})")
    if p.get("int8_ceiling"):
        parts.append(f"against an instruction-level ceiling of {p['int8_ceiling']:.2f}x per MAC from INT8 on this kernel class")
    if parts:
        s += ": " + "; ".join(parts)
    if p.get("fastest_int8_stage") and not p.get("fastest_int8_exact"):
        s += (f". The fastest INT8 graph, {p['fastest_int8_stage']} ({fmt(p.get('fastest_int8_p50_ms'))} ms), is not exact here "
              "and is not a candidate")
    return s + "."
