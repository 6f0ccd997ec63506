"""The suite's output: Markdown tables, JSON, PNG plots, the README section, and ``edge-bench readme``.

Everything is generated from one results dict (``results.json``'s content, :func:`bench.suite`
builds it), so the README's figures are never typed by hand:

* ``results.md``: every table (machine, peaks, detector stages, bundles, hot path, end to end,
  feasibility, run-to-run spread);
* ``results.json``: the same numbers and every raw sample;
* ``latency_stages.png`` (per-frame p50 of each stage, p90 whiskers), ``accuracy_latency.png``
  (only when a dataset was given), ``e2e_rate_gap.png`` (per-camera rate in a sliding 2-s window
  and every gap between detections, over the run);
* ``README-section.md``: the short version for the project README, links relative to the repo
  root. ``edge-bench readme`` (or ``edge-bench run --readme README.md``) rewrites the block between
  ``<!-- bench:begin -->`` and ``<!-- bench:end -->`` in a README with it, atomically.

Plots use matplotlib's object API with the Agg canvas (no pyplot, no global backend switch).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
from pathlib import Path

from earlap.atomic import atomic_write_bytes, atomic_write_text
from earlap.errors import UserError

__all__ = [
    "BEGIN", "END", "atomic_write_bytes", "atomic_write_text", "fmt", "md_table", "render_markdown", "readme_section",
    "replace_block", "update_readme", "plot_stages", "plot_accuracy", "plot_e2e", "write_outputs", "stage_table",
    "feasibility_table", "hotpath_table", "e2e_tables", "picks_table", "pick_sentence", "isa_line", "add_arguments", "run",
]

BEGIN = "<!-- bench:begin -->"
END = "<!-- bench:end -->"
OUTPUT_FILES = ("results.md", "results.json", "README-section.md", "latency_stages.png", "accuracy_latency.png", "e2e_rate_gap.png")


# ---------------------------------------------------------------------------------------------- writing


# ---------------------------------------------------------------------------------------------- markdown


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


def _size(imgsz) -> str:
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
        body.append([p["model"], _size(p["imgsz"]), p.get("threads_label", p["threads"]), p["batch"], f"**{p['stage']}**", p.get("form"),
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
        body.append([r["model"], _size(r["imgsz"]), fmt(r.get("gmacs"), ".1f"), fmt(rr.get("median_ms")), fmt(rr.get("worst_ms")),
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


def _peaks_table(peaks: dict, labels: dict) -> str:
    threads = sorted({int(t) for p in ("fp32", "int8") for t in (peaks.get(p) or {})})
    body = [[labels.get(str(t), labels.get(t, str(t))), fmt((peaks["fp32"]).get(t, peaks["fp32"].get(str(t))), ".0f"),
             fmt((peaks["int8"]).get(t, peaks["int8"].get(str(t))), ".0f")] for t in threads]
    return md_table(["threads", "fp32 GMAC/s", "int8 GMAC/s"], body)


def _group(rows: list[dict]) -> dict:
    out: dict = {}
    for r in rows:
        out.setdefault((r["model"], tuple(r["imgsz"])), []).append(r)
    return out


def headline(results: dict) -> list[str]:
    """The sentences that matter: the export's speed ratio (issue 3) and the largest feasible model."""
    out = []
    rows = (results.get("stages") or {}).get("rows") or []
    labels = results.get("thread_labels", {})
    for (model, imgsz), rs in _group(rows).items():
        t = max(r["threads"] for r in rs)
        pick = {r["stage"]: r for r in rs if r["threads"] == t and r["batch"] == 1}
        if "fp32-silu" in pick:
            for st in ("int8-cpu", "int8-cpu-img"):
                if st in pick and pick[st].get("speedup"):
                    r = pick[st]
                    caveat = " (not exact on this CPU: U8S8 may saturate without VNNI)" if r.get("exact_here") is False else ""
                    out.append(f"{model} {_size(imgsz)}, {labels.get(str(t), t)} threads, batch 1: {r['label']} runs "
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
                   f"{_size(big['imgsz'])}** ({big['plan']}, {big['busy_ms']:.0f} of {big['budget_ms']:.0f} ms per period).")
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
    s = (f"{p['model']} {_size(p['imgsz'])}, {p.get('threads_label', p['threads'])} threads, batch {p['batch']}, on {isa} "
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


def render_markdown(results: dict) -> str:
    """``results.md``: every table of the run."""
    m = results["machine"]
    from bench.machine import describe

    labels = results.get("thread_labels", {})
    L = [f"# edge-bench results: `{m['machine_id']}`", ""]
    L += [f"- machine: {describe(m)}",
          f"- run: {results['created_utc']}, `{results['command']}`, mode **{results['mode']}**, {results['duration_s']:.0f} s",
          *([f"- {isa_line(results)}"] if isa_line(results) else []),
          f"- weights: {results['settings'].get('weights_note')}",
          f"- onnxruntime CPU provider, spinning off, one inter-op thread; OpenCV hot path on one thread; seeds fixed "
          f"({results['settings'].get('seed')}); p50/p90/p99 over interleaved rounds after one warm-up run.", ""]
    for h in headline(results):
        L += [h, ""]
    if results.get("peaks"):
        L += ["## Measured peaks", "", results["peaks"].get("method", ""), "", _peaks_table(results["peaks"], labels), ""]
    st = results.get("stages") or {}
    if st.get("rows"):
        L += ["## Detector stages", "",
              "Side by side in one run. Speed-ups against the FP32 SiLU graph of the same model, size, threads and batch. "
              "'frame to output' adds the host conversion of letterboxed uint8 frames to float NCHW that float-input graphs "
              "need (image-input graphs do it inside). GMACs: convolution multiply-accumulates per run (all frames of the batch); "
              "% of peak against the measured peak of the graph's precision at that thread count.", ""]
        acc = any(r.get("map50") is not None for r in st["rows"])
        for (model, imgsz), rs in _group(st["rows"]).items():
            pr = (st.get("prune") or {}).get(model)
            L += [f"### {model}, {_size(imgsz)}", ""]
            if pr:
                L += [f"Pruning: {pr['achieved']:.1%} of {pr['params_before']:,} parameters removed (target {pr['target']:.1%}, "
                      f"round_to {pr['round_to']}, ratio {pr['ratio']}).", ""]
            L += [stage_table(rs, acc), ""]
        if st.get("picks"):
            L += ["## What the Detector would pick here", "",
                  "Per model, threads and batch: the fastest of the pruned + ReLU FP32 image-input graph and the INT8 image-input "
                  "forms that are exact on this CPU's instruction sets (as `edge.detector`'s cpu target chooses; a form that may "
                  "saturate here is timed above but never picked). 'pruning + ReLU' = FP32 SiLU / that FP32 graph; 'INT8 over "
                  "FP32' = that FP32 graph / the fastest exact INT8 form (both ratios of p50s); 'median of rounds' = the median "
                  "over the interleaved rounds of FP32 SiLU's time / the pick's in the same round, which load that changes "
                  "from round to round does not move; the ceiling is what INT8 itself can give per "
                  "multiply-accumulate on this kernel class (without VNNI an int8 MAC costs three AVX2/AVX-512 instructions per "
                  "32/64 lanes where VNNI needs one: 4/3), memory traffic not counted.", "",
                  picks_table(st["picks"]), ""]
    if results.get("bundles"):
        L += ["## Bundles", "", "Every graph of the given bundles at its static batch; speed-ups against the bundle's own FP32 graph.", "",
              stage_table(results["bundles"], any(r.get("map50") is not None for r in results["bundles"])), ""]
        if results.get("bundle_picks"):
            L += ["The bundle graph the Detector would pick here (its accuracy check against the FP32 graph not applied):", "",
                  picks_table(results["bundle_picks"]), ""]
    if results.get("hotpath"):
        L += ["## Hot path", "", "Per call, one thread; '% of one core on the robot' = p50 x calls per second (5 cameras x 25 Hz "
              "frames for sharpness, 10 Hz scans, 25 inferences per second for detector pre/post).", "",
              hotpath_table(results["hotpath"]), ""]
    e = results.get("e2e")
    if e:
        L += ["## End to end: the daemon on the synthetic rig", "",
              f"Bundle `{e['bundle']}`{' (random weights: no detections pass f1, so f2-f4 are idle)' if e.get('random_weights') else ''}; "
              f"{e.get('duration_s')} s, mode {e.get('mode')}.", "", e2e_tables(e), ""]
    feas = results.get("feasibility") or {}
    if feas.get("rows"):
        r0 = feas["rows"][0]
        L += ["## Feasibility: which model and input hold 5 cameras x 5 Hz", "",
              f"The deployable graph (pruned + ReLU, INT8 cpu form, uint8 image input) of each model and size, run by the "
              f"Detector with all cores; latency from the scheduler's `measure_latency`, feasibility from its `analyze` "
              f"({r0['cameras']} cameras at {r0['rate_hz']:g} Hz, overhead {r0['overhead_ms']:.2f} ms per inference incl. the "
              f"measured NV12 conversion {feas.get('conversion_ms', 0):.2f} ms). Rows by GMACs per frame.", "",
              feasibility_table(feas["rows"]), ""]
    prev = results.get("previous_run")
    if prev and prev.get("n"):
        L += ["## Run-to-run spread", "",
              f"Against the previous run in this folder ({prev.get('previous_created_utc')}): {prev['n']} matching p50 figures, "
              f"median |difference| {100 * prev['median_abs']:.1f} %, largest {100 * prev['max_abs']:.1f} % ({prev['max_key']}).", ""]
    if results.get("notes"):
        L += ["## Notes", ""] + [f"- {n}" for n in results["notes"]] + [""]
    plots = [p for p in ("latency_stages.png", "accuracy_latency.png", "e2e_rate_gap.png") if p in results.get("plots", [])]
    if plots:
        L += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    return "\n".join(L)


def readme_section(results: dict, results_dir: str | os.PathLike, relative_to: str | os.PathLike) -> str:
    """The README block: headline, the default model's stage table at all threads / batch 1,
    the hot path, feasibility, the e2e line and the plots; links relative to ``relative_to`` (the README's folder)."""
    rel = Path(os.path.relpath(Path(results_dir).resolve(), Path(relative_to).resolve())).as_posix()
    m = results["machine"]
    from bench.machine import describe

    L = [f"### Benchmarks on `{m['machine_id']}` ({results['mode']} run, {results['created_utc']})", "",
         f"{describe(m)}. Generated by `{results['command']}`; every table: [{rel}/results.md]({rel}/results.md).", ""]
    if isa_line(results):
        L += [isa_line(results)[0].upper() + isa_line(results)[1:] + ".", ""]
    L += [f"- {h}" for h in headline(results)]
    L.append("")
    st = results.get("stages") or {}
    rows = st.get("rows") or []
    if rows:
        t = max(r["threads"] for r in rows)
        main = rows[0]["model"], tuple(rows[0]["imgsz"])
        for (model, imgsz), rs in _group(rows).items():
            if (model, imgsz) == main:
                pick = [r for r in rs if r["threads"] == t and r["batch"] == 1]
                L += [f"Detector stages, {model} {_size(imgsz)}, {results.get('thread_labels', {}).get(str(t), t)} threads, batch 1; "
                      f"weights: {results['settings'].get('weights_note')}.", "",
                      stage_table(pick, any(r.get("map50") is not None for r in pick)), ""]
        picks = [p for p in st.get("picks") or [] if p["batch"] == 1 and p["threads"] == t]
        if picks:
            L += ["What the Detector would pick on this CPU (fastest of the FP32 image-input graph and the INT8 forms exact here), "
                  "batch 1:", "", picks_table(picks), ""]
    if results.get("hotpath"):
        L += ["Hot path per call, one thread (ours in bold; '% of one core' at the robot's call rates):", "",
              hotpath_table(results["hotpath"]), ""]
    feas = results.get("feasibility") or {}
    if feas.get("rows"):
        L += ["Feasibility of 5 cameras x 5 Hz (the scheduler's own arithmetic on measured latencies):", "",
              feasibility_table(feas["rows"]), ""]
    e = results.get("e2e")
    if e:
        hz = [m.get("achieved_hz") for m in e["cameras"].values() if m.get("achieved_hz") is not None]
        gaps = [m.get("max_gap_ms") for m in e["cameras"].values() if m.get("max_gap_ms") is not None]
        cpu = e.get("cpu") or {}
        L += [f"End to end (daemon, synthetic rig, {e.get('duration_s')} s): per-camera rate {fmt(min(hz) if hz else None, '.2f')}-"
              f"{fmt(max(hz) if hz else None, '.2f')} Hz, largest gap {fmt(max(gaps) if gaps else None, '.0f')} ms, runtime work "
              f"{fmt(cpu.get('runtime_excl_source_replay_pct'), '.1f')} % of one core besides inference.", ""]
    prev = results.get("previous_run")
    if prev and prev.get("n"):
        L += [f"Run-to-run spread against the previous run: median {100 * prev['median_abs']:.1f} %, largest "
              f"{100 * prev['max_abs']:.1f} % over {prev['n']} p50 figures.", ""]
    for p in ("latency_stages.png", "accuracy_latency.png", "e2e_rate_gap.png"):
        if p in results.get("plots", []):
            L.append(f"![{p}]({rel}/{p})")
    return "\n".join(L).rstrip() + "\n"


# ---------------------------------------------------------------------------------------------- README


def replace_block(text: str, block: str, where: str = "README.md") -> str:
    """``text`` with everything between the bench markers replaced by ``block``."""
    from bench.blocks import replace_named_block

    return replace_named_block(text, "bench", block, where)


def update_readme(readme: str | os.PathLike, block: str) -> None:
    """Rewrite the marked block of ``readme`` atomically (nothing changes on an error)."""
    p = Path(readme)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"--readme {p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"--readme {p}: cannot read it ({exc})") from None
    new = replace_block(text, block, str(p))
    if new != text:
        atomic_write_text(p, new)


# ---------------------------------------------------------------------------------------------- plots


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def plot_stages(rows: list[dict]) -> bytes:
    """Per-frame p50 (p90 whisker) of every stage, one panel per model/size, one bar per threads x batch."""
    import numpy as np

    groups = _group(rows)
    fig = _figure(10, 2.2 + 2.6 * len(groups))
    for i, ((model, imgsz), rs) in enumerate(groups.items()):
        ax = fig.add_subplot(len(groups), 1, i + 1)
        stages = list(dict.fromkeys(r["stage"] for r in rs))
        labels = {r["stage"]: r["label"] for r in rs}
        configs = sorted({(r["threads"], r["batch"]) for r in rs})
        hbar = 0.8 / max(len(configs), 1)
        for j, (t, b) in enumerate(configs):
            ys, xs, errs = [], [], []
            for k, s in enumerate(stages):
                r = next((r for r in rs if r["stage"] == s and r["threads"] == t and r["batch"] == b), None)
                if r is None:
                    continue
                ys.append(k + (j - (len(configs) - 1) / 2) * hbar)
                xs.append(r["p50_ms"] / b)
                errs.append(max(0.0, (r["p90_ms"] - r["p50_ms"]) / b))
            tl = r.get("threads_label", t) if rs else t
            ax.barh(ys, xs, height=hbar * 0.9, xerr=[[0.0] * len(errs), errs], capsize=2, label=f"{tl} thread(s), batch {b}")
        ax.set_yticks(np.arange(len(stages)))
        ax.set_yticklabels([labels[s] for s in stages], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("ms per frame (p50; whisker to p90)")
        ax.set_title(f"{model}, {_size(imgsz)}", fontsize=10)
        ax.grid(axis="x", alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def plot_accuracy(points: list[dict]) -> bytes:
    """mAP50 against per-frame latency: ``points`` = [{"label", "latency_ms", "map50"}]."""
    fig = _figure(7, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    for p in points:
        ax.scatter([p["latency_ms"]], [p["map50"]], s=30)
        ax.annotate(p["label"], (p["latency_ms"], p["map50"]), fontsize=7, xytext=(4, 3), textcoords="offset points")
    ax.set_xlabel("latency ms per frame (p50, batch 1, all threads)")
    ax.set_ylabel("mAP50")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def plot_e2e(e: dict) -> bytes:
    """Per-camera rate (sliding 2-s window) and every gap between detections over the run."""
    fig = _figure(10, 6)
    ax1 = fig.add_subplot(2, 1, 1)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    bar = e.get("bar") or {}
    for cam, s in (e.get("series") or {}).items():
        ax1.plot(s["window_t"], s["rate_hz"], drawstyle="steps-mid", lw=1, label=cam)
        ax2.plot(s["gap_t"], s["gap_ms"], lw=0.8, marker=".", ms=2, label=cam)
    if bar.get("min_rate_hz"):
        ax1.axhline(bar["min_rate_hz"], color="k", ls="--", lw=0.8)
    if bar.get("max_gap_ms"):
        ax2.axhline(bar["max_gap_ms"], color="k", ls="--", lw=0.8)
    ax1.set_ylabel("detections/s (2-s window)")
    ax2.set_ylabel("gap between detections (ms)")
    ax2.set_xlabel("time since start (s)")
    ax1.set_title(f"daemon on the synthetic rig: {e.get('bundle', '')}"[:110], fontsize=9)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=7, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    fig.tight_layout()
    return _png(fig)


def accuracy_points(results: dict) -> list[dict]:
    pts = []
    for key in ("stages", "bundles"):
        rows = results.get(key) or []
        rows = rows.get("rows", []) if isinstance(rows, dict) else rows
        if not rows:
            continue
        t = max(r["threads"] for r in rows)
        for r in rows:
            if r.get("map50") is not None and r["batch"] == 1 and r["threads"] == t:
                pts.append({"label": f"{r['model']} {r['stage']}", "latency_ms": r["p50_ms"], "map50": r["map50"]})
    return pts


# ---------------------------------------------------------------------------------------------- all outputs


def write_outputs(results: dict, out_dir: str | os.PathLike, repo_root: str | os.PathLike) -> list[Path]:
    """Write every output file into ``out_dir`` (each atomically; files of an earlier run that this
    run does not produce are removed, so the folder is always one run). Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, bytes] = {}
    stage_rows = (results.get("stages") or {}).get("rows") or []
    if stage_rows:
        files["latency_stages.png"] = plot_stages(stage_rows)
    pts = accuracy_points(results)
    if pts:
        files["accuracy_latency.png"] = plot_accuracy(pts)
    if results.get("e2e") and results["e2e"].get("series"):
        files["e2e_rate_gap.png"] = plot_e2e(results["e2e"])
    results["plots"] = [k for k in files if k.endswith(".png")]
    files["results.md"] = render_markdown(results).encode()
    files["README-section.md"] = readme_section(results, out, repo_root).encode()
    files["results.json"] = (json.dumps(results, indent=1, default=_json_default) + "\n").encode()
    written = []
    for name, data in files.items():
        atomic_write_bytes(out / name, data, make_parents=True)
        written.append(out / name)
    for name in OUTPUT_FILES:
        if name not in files and (out / name).exists():
            (out / name).unlink()
    return written


def _json_default(v):
    try:
        import numpy as np

        if isinstance(v, np.generic):
            return v.item()
        if isinstance(v, np.ndarray):
            return v.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(v, Path):
        return str(v)
    return str(v)


# ---------------------------------------------------------------------------------------------- command


def default_results_dir() -> Path:
    from bench.machine import machine_info

    return Path(__file__).resolve().parent / "results" / machine_info()["machine_id"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", metavar="DIR", help="a results folder of edge-bench run (default: bench/results/<this machine's id>)")
    p.add_argument("--readme", metavar="FILE", default=None,
                   help=f"the README whose '{BEGIN}' ... '{END}' block is rewritten (default: the project's README.md)")


def run(args) -> int:
    """Rewrite the README's generated blocks: the benchmarks (from --results, default this machine's
    results; left as they are when this machine has none and no --results is given), the demo
    bundle's ladder and every machine's demo run (bench.blocks)."""
    from bench.blocks import readme_blocks, update_blocks

    readme = Path(args.readme) if args.readme else Path(__file__).resolve().parents[1] / "README.md"
    if args.results:
        dirs = [Path(args.results)]
        if not (dirs[0] / "results.json").is_file():
            raise UserError(f"--results {dirs[0]}: no results.json there; run 'edge-bench run' first (or give another folder)")
    else:  # every machine's full run, newest first: the README states its figures per machine
        dirs = [p.parent for p in sorted(default_results_dir().parent.glob("*/results.json"))]
    sections = []
    for d in dirs:
        rj = d / "results.json"
        try:
            results = json.loads(rj.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{rj}: not readable JSON ({exc}); rerun 'edge-bench run'") from None
        sections.append((results.get("created_utc", ""), readme_section(results, d, readme.parent)))
    if sections:
        sections.sort(key=lambda t: t[0], reverse=True)
        update_readme(readme, "\n".join(text for _, text in sections))
        print(f"updated the bench block of {readme} from {len(sections)} machine(s)")
    else:
        print(f"no benchmark results under {default_results_dir().parent}: the bench block is left as it is")
    if not readme.is_file():
        raise UserError(f"--readme {readme}: no such file")
    changed = update_blocks(readme, readme_blocks(readme))
    print(f"{'updated' if changed else 'checked'} the ladder and demo blocks of {readme}")
    if not args.readme:  # the project's own docs too (a --readme elsewhere is another tree's)
        from bench.blocks import DOCS_BLOCKS, ROOT

        for rel, blocks in DOCS_BLOCKS.items():
            changed = update_blocks(ROOT / rel, blocks())
            print(f"{'updated' if changed else 'checked'} the generated blocks of {rel}")
    return 0
