"""The suite's output files, all generated from one results dict, so no figure is typed by hand.

:mod:`bench.suite` builds the results dict (``results.json``'s content); :func:`write_outputs`
writes every file of one run into its folder, each atomically, and removes the files an earlier
run left that this one does not produce: ``results.md`` (:func:`render_markdown`: machine, peaks,
detector stages, bundles, hot path, end to end, feasibility, run-to-run spread), ``results.json``
(the same numbers and every raw sample), the PNG plots (:mod:`bench.plots`) and
``README-section.md`` (:func:`readme_section`: the short version for the project README, links
relative to the README's folder). The tables and sentences live in :mod:`bench.tables`, the
README block and ``edge-bench readme`` in :mod:`bench.readme`; the names callers imported from here
before that split are re-exported.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from bench.plots import accuracy_points, plot_accuracy, plot_e2e, plot_stages
from bench.readme import BEGIN, END, default_results_dir, replace_block, run, update_readme
from bench.tables import (by_model, e2e_tables, feasibility_table, fmt, headline, hotpath_table, isa_line, md_table,
                          peaks_table, pick_sentence, picks_table, size_text, stage_table)
from earlap.atomic import atomic_write_bytes, atomic_write_text

__all__ = [
    "BEGIN", "END", "OUTPUT_FILES", "atomic_write_bytes", "atomic_write_text", "fmt", "md_table", "render_markdown",
    "readme_section", "replace_block", "update_readme", "plot_stages", "plot_accuracy", "plot_e2e", "accuracy_points",
    "write_outputs", "stage_table", "feasibility_table", "hotpath_table", "e2e_tables", "picks_table", "pick_sentence",
    "peaks_table", "headline", "isa_line", "default_results_dir", "run",
]

OUTPUT_FILES = ("results.md", "results.json", "README-section.md", "latency_stages.png", "accuracy_latency.png", "e2e_rate_gap.png")


# ---------------------------------------------------------------------------------------------- the documents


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
        L += ["## Measured peaks", "", results["peaks"].get("method", ""), "", peaks_table(results["peaks"], labels), ""]
    st = results.get("stages") or {}
    if st.get("rows"):
        L += ["## Detector stages", "",
              "Side by side in one run. Speed-ups against the FP32 SiLU graph of the same model, size, threads and batch. "
              "'frame to output' adds the host conversion of letterboxed uint8 frames to float NCHW that float-input graphs "
              "need (image-input graphs do it inside). GMACs: convolution multiply-accumulates per run (all frames of the batch); "
              "% of peak against the measured peak of the graph's precision at that thread count.", ""]
        acc = any(r.get("map50") is not None for r in st["rows"])
        for (model, imgsz), rs in by_model(st["rows"]).items():
            pr = (st.get("prune") or {}).get(model)
            L += [f"### {model}, {size_text(imgsz)}", ""]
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
        for (model, imgsz), rs in by_model(rows).items():
            if (model, imgsz) == main:
                pick = [r for r in rs if r["threads"] == t and r["batch"] == 1]
                L += [f"Detector stages, {model} {size_text(imgsz)}, {results.get('thread_labels', {}).get(str(t), t)} threads, batch 1; "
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
