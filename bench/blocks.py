"""The README blocks generated from committed result files (never typed by hand).

* ``ladder``: the demo bundle's graphs, rung by rung, from ``edge/bundles/demo/bundle.json`` (what
  each graph is, which CPUs it is right for, its val mAP50 and its CPU latency at build time);
* ``demo``: one row per machine that ran the daemon demo, from ``bench/results/*/demo.json``
  (written by ``edge-bench demo``): the rung the plan chose and what it cost in mAP50, the rate
  and largest gap per camera, the guarantee;
* ``accuracy``: the export chain's stages with and without distillation, on the test split, from
  ``bench/results/*/distill_study.json`` (``tools/distill_study.py``);
* ``jitter`` (docs/daemon.md): per machine, ``bench/results/*/jitter.json`` (``edge-bench jitter``):
  the f3 solver and scheduling headroom variants, their run-time distribution and largest gaps.

Each block sits between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->`` in the README;
``edge-bench readme`` rewrites them (tests/bench check that the committed README is what the
committed files give).
"""

from __future__ import annotations

import json
from pathlib import Path

from earlap.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
DEMO_BUNDLE = ROOT / "edge" / "bundles" / "demo"
RESULTS = Path(__file__).resolve().parent / "results"


def markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def replace_named_block(text: str, name: str, block: str, where: str = "README.md") -> str:
    """``text`` with the ``name`` block's content replaced by ``block``."""
    begin, end = markers(name)
    b, e = text.find(begin), text.find(end)
    if b < 0 or e < 0:
        raise UserError(f"{where}: no '{begin}' ... '{end}' markers; add both lines where the {name} block goes")
    if text.count(begin) > 1 or text.count(end) > 1:
        raise UserError(f"{where}: the {name} markers appear more than once; keep one of each")
    if e < b:
        raise UserError(f"{where}: '{end}' comes before '{begin}'; put the begin marker first")
    return text[: b + len(begin)] + "\n" + block.strip("\n") + "\n" + text[e:]


def _f(v, spec=".4f", empty="-"):
    return empty if v is None else format(v, spec)


def ladder_block(bundle_dir: str | Path = DEMO_BUNDLE, relative_to: str | Path = ROOT) -> str:
    """The rungs and graphs of a bundle, from its bundle.json."""
    import os

    from edge.bundle import load_bundle

    b = load_bundle(bundle_dir, verify=False)
    info = b.info
    rel = Path(os.path.relpath(Path(bundle_dir).resolve(), Path(relative_to).resolve())).as_posix()
    splits = sorted({g.accuracy.split for g in info.graphs.values() if g.accuracy})
    n_img = sorted({g.accuracy.images for g in info.graphs.values() if g.accuracy})
    L = [f"Generated from [{rel}/bundle.json]({rel}/bundle.json) (`edge-bench readme`). mAP50 on the "
         f"{'/'.join(splits) or '-'} split ({'/'.join(map(str, n_img)) or '-'} frames) through each graph at its own input "
         "size. \"Q/DQ reference\": the build machine could not run that form exactly (U8S8 without VNNI), so its mAP is "
         "that of the graph's Q/DQ arithmetic, what a CPU it is right for computes. Latencies: the benchmark block below "
         "(the build's own timings, in report.md, ran beside other work). A batch-N graph carries the accuracy of its "
         "batch-1 graph (\"of `KEY`\"), whose outputs it was checked to equal image by image at the build.", ""]
    reps = [g.report for g in info.graphs.values() if g.report is not None]
    rsplit = reps[0].split if reps else None
    if rsplit:
        L[0] += (f" The {rsplit} columns: the same graph on the {rsplit} split ({'/'.join(map(str, sorted({r.images for r in reps})))} "
                 "frames), for reporting only (nothing is chosen on it).")
    L.append("| rung | graph | batch | form | right for | val mAP50 | mAP50-95 |" + (f" {rsplit} mAP50 | {rsplit} mAP50-95 |" if rsplit else ""))
    L.append("|---|---|---:|---|---|---:|---:|" + ("---:|---:|" if rsplit else ""))
    for size in b.rungs():
        for key, g in b.graphs_at(size).items():
            acc = g.accuracy
            m = _f(acc.map50 if acc else None) + (" (Q/DQ reference)" if acc and acc.evaluated_as == "qdq-reference" else "")
            if acc and acc.measured_on and acc.measured_on != key:
                m += f" (of `{acc.measured_on}`)"
            row = (f"| {size[0]}x{size[1]} | `{key}` | {g.batch} | {g.form or g.precision} | {', '.join(g.isa) or 'any CPU'} "
                   f"| {m} | {_f(acc.map50_95 if acc else None)} |")
            if rsplit:
                r = g.report
                row += f" {_f(r.map50 if r else None)} | {_f(r.map50_95 if r else None)} |"
            L.append(row)
    return "\n".join(L) + "\n"


def _load_results(name: str, schema: str, command: str, results_dir: str | Path) -> list[dict]:
    """Every machine's ``bench/results/<machine>/NAME``, each with ``_machine_id``."""
    out = []
    for p in sorted(Path(results_dir).glob(f"*/{name}")):
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{p}: not readable JSON ({exc}); rerun {command} on that machine") from None
        if d.get("schema") != schema:
            raise UserError(f"{p}: not an {command} result (schema {d.get('schema')!r})")
        d["_machine_id"] = p.parent.name
        out.append(d)
    return out


def load_demo_results(results_dir: str | Path = RESULTS) -> list[dict]:
    return _load_results("demo.json", "earlap-demo-result", "edge-bench demo", results_dir)


def demo_block(results: list[dict]) -> str:
    """One row per machine: what `make demo` did there."""
    if not results:
        return "No demo result recorded yet (`edge-bench demo`).\n"
    L = ["Generated from `bench/results/<machine>/demo.json` (`edge-bench demo`, which runs exactly what `make demo` runs, "
         "then `edge-bench readme`). Bar: >= 5.0 Hz on every camera, no gap above 220 ms, in strict mode.", "",
         "| machine | CPU (INT8 kernel) | date | mode | rung chosen (graph, val mAP50); steps down | mAP50 cost at start | Hz per camera | largest gap | "
         "deadline misses | guarantee held |",
         "|---|---|---|---|---|---:|---|---:|---:|---|"]
    for d in results:
        s = d["summary"]
        host = s.get("host") or {}
        lad = s.get("ladder") or {}
        cams = s["cameras"].values()
        hz = [c["achieved_hz"] for c in cams if c.get("achieved_hz") is not None]
        gaps = [c["max_gap_ms"] for c in cams if c.get("max_gap_ms") is not None]
        rung = f"{lad.get('chosen', '-')} (`{lad.get('graph', '-')}`, {_f(lad.get('map50'))})"
        for st in (s.get("step_down") or {}).get("steps", []):  # stepped down while running
            rung += f"; at {st['t_s']:.1f} s to {st['to']} (`{st['graph']}`, {_f(st.get('map50'))})"
        cost = lad.get("map50_cost_points")
        L.append(f"| `{d['_machine_id']}` | {host.get('cpu', '?')}: {' '.join(host.get('isa', []))} ({host.get('int8_kernel', '?')}) | "
                 f"{d['created_utc'][:10]} | {s['mode']} | {rung} | {_f(cost, '.2f')} points | "
                 f"{_f(min(hz) if hz else None, '.2f')}-{_f(max(hz) if hz else None, '.2f')} | {_f(max(gaps) if gaps else None, '.0f')} ms | "
                 f"{s['deadline_misses']} | {str(bool(s.get('guarantee_held'))).lower()} |")
    L.append("")
    for d in results:
        s = d["summary"]
        lad = s.get("ladder") or {}
        tried = "; ".join(f"{r['size']} {r['graph']} busy {r['busy_ms']:.0f} / budget {r['budget_ms']:.0f} ms "
                          f"{'feasible' if r['feasible'] else 'infeasible'}" for r in lad.get("rungs", []))
        sel = (s.get("detector") or {}).get("selection") or {}
        L.append(f"- `{d['_machine_id']}` (`{d['command']}`): rungs tried: {tried or '-'}; detector: {sel.get('chosen', '-')}, "
                 f"{sel.get('reason', '-')}.")
    return "\n".join(L) + "\n"


def load_jitter_results(results_dir: str | Path = RESULTS) -> list[dict]:
    return _load_results("jitter.json", "earlap-jitter", "edge-bench jitter", results_dir)


def jitter_block(results: list[dict]) -> str:
    """Per machine: each jitter variant's runs, in the order they ran (interleaved repeats)."""
    from bench.jitter import table

    if not results:
        return "No `edge-bench jitter` result committed yet.\n"
    L = ["Generated from `bench/results/<machine>/jitter.json` (`edge-bench jitter`, then `edge-bench readme`). "
         "Each row is one run of the demo daemon (strict, 5 Hz x 5 cameras); the variants ran interleaved. "
         "Bar: no gap above 220 ms."]
    for d in results:
        cpu = (d.get("machine") or {}).get("cpu") or {}
        name = cpu.get("model") or cpu.get("brand") or "?"
        L += ["", f"`{d['_machine_id']}` ({name}), {d['created_utc'][:10]}, `{d['command']}`:", "", table(d["rows"])]
    return "\n".join(L) + "\n"


def load_distill_studies(results_dir: str | Path = RESULTS) -> list[dict]:
    return _load_results("distill_study.json", "earlap-distill-study", "python tools/distill_study.py", results_dir)


_STUDY_ROWS = ("original", "pruned + fine-tune", "ReLU + fine-tune", "FP32 ONNX")


def accuracy_block(studies: list[dict]) -> str:
    """Per study (``tools/distill_study.py``): the stages of the export chain on the test split, distilled
    fine-tunes beside labels-only ones, and what each fine-tune epoch recovered on val."""
    if not studies:
        return "No distillation study committed yet (`python tools/distill_study.py`, then `edge-bench readme`).\n"
    L = []
    for d in sorted(studies, key=lambda d: d["created_utc"], reverse=True):
        mid, o = d["_machine_id"], d["options"]
        vs = d["variants"]
        n_test = next((r["test"]["images"] for r in vs[0]["stages"] if r.get("test")), None)
        L += [f"Generated from `bench/results/{mid}/distill_study.json` (`{d['command']}`, then `edge-bench readme`), "
              f"{d['created_utc'][:10]}: `{d['weights']}` through `edge-export build` twice with the same options, seed "
              f"and data, the recovery fine-tunes distilled from the unpruned SiLU original or trained on the labels "
              f"alone ({o['epochs']} epoch(s) per stage, batch {o['batch']}"
              + (f", crops {o['crop'][0]}x{o['crop'][1]}" if o.get("crop") else "") + f", seed {o['seed']}, amp {o['amp']}; "
              f"pruning -{100 * o['prune_size']:.1f} % of the parameters; MinMax INT8 over {o['calib_images']} train frames). "
              f"mAP on the test split ({n_test} frames rendered in worlds of their own; reporting only: the builds "
              f"chose their checkpoints, thresholds and INT8 precision on the first {o['val_images']} val frames) at "
              f"{o['imgsz'][0]}x{o['imgsz'][1]}. Builds took "
              + " and ".join(f"{v['build_seconds']:.0f} s" for v in vs if v.get("build_seconds")) + ".", ""]
        head = "| stage |" + "".join(f" {v['name']}: test mAP50 | mAP50-95 | vs original, points |" for v in vs)
        L += [head, "|---|" + "---:|---:|---:|" * len(vs)]
        by = [{r["stage"]: r for r in v["stages"]} for v in vs]
        names = [r["stage"] for r in vs[0]["stages"]
                 if r["stage"] in _STUDY_ROWS or r["stage"].startswith("INT8 ")]
        for name in names:
            cells = []
            for b in by:
                r, ref = b.get(name), b.get("original")
                t = (r or {}).get("test") or {}
                base = (ref or {}).get("test") or {}
                delta = (100.0 * (t["map50"] - base["map50"]) if t.get("map50") is not None and base.get("map50") is not None
                         and name != "original" else None)
                cells.append(f" {_f(t.get('map50'))} | {_f(t.get('map50_95'))} | {_f(delta, '+.2f', '')} |")
            label = "original (SiLU)" if name == "original" else name
            L.append(f"| {label} |" + "".join(cells))
        L += ["", f"What each recovery fine-tune epoch recovered (val mAP50, first {o['val_images']} frames; \"before\": "
                  "the model the fine-tune started from):", ""]
        n_ep = max((len(r["finetune"]["epochs"]) for v in vs for r in v["stages"] if r.get("finetune")), default=0)
        L += ["| fine-tune | variant | before |" + "".join(f" epoch {i + 1} |" for i in range(n_ep)) + " kept (best) |",
              "|---|---|---:|" + "---:|" * (n_ep + 1)]
        for stage, start in (("pruned + fine-tune", "pruned"), ("ReLU + fine-tune", "ReLU")):
            for v, b in zip(vs, by):
                r = b.get(stage)
                if not r or not r.get("finetune"):
                    continue
                eps = r["finetune"]["epochs"]
                L.append(f"| {stage} | {v['name']} | {_f((b.get(start) or {}).get('val', {}).get('map50'))} |"
                         + "".join(f" {_f(e.get('val_map50'))} |" for e in eps)
                         + "".join(" |" for _ in range(n_ep - len(eps))) + f" epoch {r['finetune']['best_epoch']} |")
        L.append("")
    return "\n".join(L)


DEMO_MODEL_EVAL = ROOT / "models" / "weights" / "demo-yolov5n.test.json"
DEMO_MODEL_CURVE = ROOT / "docs" / "figures" / "demo-model-curve.json"


def demo_model_block(eval_json: str | Path = DEMO_MODEL_EVAL, curve_json: str | Path = DEMO_MODEL_CURVE,
                     relative_to: str | Path = ROOT) -> str:
    """The demo model's accuracy on the test split, from its committed ``edge-models eval --json``
    (per class AP50 and AP50-95; no thresholds: those are fitted on val), and its training curve
    when one is committed (``tools/training_curve.py``)."""
    import os

    p = Path(eval_json)
    if not p.is_file():
        return f"No test-split evaluation of the demo model committed yet (`{p.name}`).\n"
    d = json.loads(p.read_text())
    rel = lambda q: Path(os.path.relpath(Path(q).resolve(), Path(relative_to).resolve())).as_posix()  # noqa: E731
    st, prov = d.get("settings", {}), d.get("provenance", {})
    w = (prov.get("weights") or {}).get("path", "the demo model")
    size = st.get("imgsz")
    n_lab = sum(c["n_labels"] for c in d["per_class"].values())
    L = [f"Generated from [{rel(p)}]({rel(p)}) (`edge-models eval --weights {w} --data DATA.yaml --split test --json "
         f"{rel(p)}`, then `edge-bench readme`): the {d['n_images']} frames of the test split ({n_lab} labelled "
         f"artifacts), rendered in worlds of their own; nothing was chosen on them"
         + (f"; {size[0]}x{size[1]}" if size else "") + ".", "",
         "| class | labels | AP50 | AP50-95 |", "|---|---:|---:|---:|",
         f"| **all** | {n_lab} | **{d['map50']:.4f}** | **{d['map50_95']:.4f}** |"]
    for name, c in d["per_class"].items():
        L.append(f"| {name} | {c['n_labels']} | {_f(c['ap50'])} | {_f(c['ap50_95'])} |")
    cp = Path(curve_json)
    if cp.is_file():
        c = json.loads(cp.read_text())
        f = c["flat"]
        png = cp.with_suffix(".png")
        L += ["", f"Training curve: [{rel(cp)}]({rel(cp)}) (`{c['command']}`): {len(c['rows'])} epochs in "
                  f"{len(c['runs'])} run(s); " + (f"the last {f['window']} epochs gained {f['gain_points']:+.2f} mAP50 points "
                  f"on val ({'flat' if f['flat'] else 'not flat'}: the bar is {f['points']:g})" if "gain_points" in f
                  else f["reason"]) + "."]
        if png.is_file():
            L += ["", f"![training curve]({rel(png)})"]
    return "\n".join(L) + "\n"


def update_blocks(readme: str | Path, blocks: dict[str, str]) -> bool:
    """Rewrite the named blocks of ``readme`` that it has markers for, atomically; True if it changed."""
    from earlap.atomic import atomic_write_text

    p = Path(readme)
    text = p.read_text(encoding="utf-8")
    new = text
    for name, block in blocks.items():
        if markers(name)[0] not in new and markers(name)[1] not in new:
            continue  # a README without this block (another project's, a test's)
        new = replace_named_block(new, name, block, str(p))
    if new != text:
        atomic_write_text(p, new)
    return new != text


def readme_blocks(readme: str | Path = ROOT / "README.md") -> dict[str, str]:
    """Every generated block of the project README, from the committed files."""
    rel = Path(readme).resolve().parent
    return {"ladder": ladder_block(DEMO_BUNDLE, rel), "demo": demo_block(load_demo_results()),
            "accuracy": accuracy_block(load_distill_studies()),
            "demomodel": demo_model_block(DEMO_MODEL_EVAL, DEMO_MODEL_CURVE, rel)}


def calibrators_block(results_dir: str | Path = RESULTS) -> str:
    """Per machine: the ``--calibrate`` methods' calibration time and their mAP50 per INT8 target,
    from ``calibrators_time.json`` and ``calibrators_map50.json`` (each holds its command and the
    script that made it)."""
    L = []
    for tp in sorted(Path(results_dir).glob("*/calibrators_time.json")):
        mid = tp.parent.name
        t = json.loads(tp.read_text())
        L += [f"`{mid}`: seconds of calibration alone per method, {t['model']} ({t.get('act', '')}) at "
              f"{t['imgsz'][0]}x{t['imgsz'][1]}, {t['images']} train images; {t['conditions']}. "
              f"From `bench/results/{mid}/calibrators_time.json` (its `command` and `script`).", "",
              "| `--calibrate` | seconds | ranges narrower than MinMax's | peak RSS so far, MiB |", "|---|---|---|---|"]
        L += [f"| `{r['method']}` | {r['seconds']:.1f} | {r['narrower_than_minmax']} of {r['tensors']} | {r['max_rss_mib']} |"
              for r in t["rows"]]
        mp = tp.parent / "calibrators_map50.json"
        if mp.exists():
            m = json.loads(mp.read_text())
            fp32 = next((r["map50"] for r in m["rows"] if r.get("graph") == "fp32"), None)
            by = {}
            for r in m["rows"]:
                if "calibrate" in r:
                    by.setdefault(r["calibrate"], {})[r["target"]] = r["map50"]
            L += ["", f"{m['what']}; {m['model']}; {m['precision']}; FP32 graph {fp32:.4f}. "
                      f"From `bench/results/{mid}/calibrators_map50.json` (its `command` and `script`).", "",
                  "| `--calibrate` | cpu mAP50 | tensorrt mAP50 |", "|---|---|---|"]
            L += [f"| `{k}` | {v.get('cpu', float('nan')):.4f} | {v.get('tensorrt', float('nan')):.4f} |" for k, v in by.items()]
        L.append("")
    for tp in sorted(Path(results_dir).glob("*/calibrators_test.json")):  # tools/calibrator_table.py
        mid = tp.parent.name
        t = json.loads(tp.read_text())
        L += [f"`{mid}`: {t['what']}; {t['weights']} ({t['act']}) at {t['imgsz'][0]}x{t['imgsz'][1]}, ranges from "
              f"{t['calibration']}; {t['precision']}; {t['evaluation']}; {t['duration_s']:.0f} s in all. From "
              f"`bench/results/{mid}/calibrators_test.json` (`{t['command']}`).", "", calibrators_test_table(t), ""]
    return "\n".join(L) if L else "No calibrator measurement committed yet.\n"


def calibrators_test_table(t: dict) -> str:
    """The Markdown table of a ``tools/calibrator_table.py`` result (``calibrators_test.json``)."""
    L = ["| `--calibrate` | target | form | mAP50 | vs FP32, points | mAP50-95 | calibration s |",
         "|---|---|---|---:|---:|---:|---:|"]
    for r in t["rows"]:
        if "graph" in r:
            L.append(f"| (FP32) | | fp32 | {r['map50']:.4f} | | {r['map50_95']:.4f} | |")
        else:
            L.append(f"| `{r['calibrate']}` | {r['target']} | {r['form']} | {r['map50']:.4f} | "
                     f"{r['points_vs_fp32']:+.2f} | {r['map50_95']:.4f} | {r['calibration_s']:.1f} |")
    return "\n".join(L)


def sensitivity_block(results_dir: str | Path = RESULTS, rows: int = 12) -> str:
    """Per machine: ``edge-export sensitivity``'s ranked table (the first ``rows`` of the ranking and
    every layer whose mAP50 was measured), its ``--fp32-layers auto`` choice and that graph's latency
    against all-INT8, from ``sensitivity.json`` (the command's own output, with its command)."""
    L = []
    for sp in sorted(Path(results_dir).glob("*/sensitivity*.json")):  # sensitivity[_FORM].json
        mid = sp.parent.name
        r = json.loads(sp.read_text())
        sc, sec = r["screen"], r["seconds"]
        src = r["source"].get("bundle") or r["source"].get("weights")
        L += [f"`{mid}`: `{r['command']}` on `{src}` (cpu {r['form']}, {r['evaluated_as']}, {r['imgsz'][0]}x{r['imgsz'][1]}, "
              f"first conv {r['precision']['first_conv']}, Detect {r['precision']['detect']}): {sc['layers']} quantizable "
              f"convolutions, screen on {sc['images']} calibration frames ({', '.join(sc['modes'])}); all-INT8 error "
              f"{sc['all_int8_error']:.5f}; val mAP50 on {r['val_images']} images: FP32 {r['fp32_map50']:.4f}, all-INT8 "
              f"{r['int8_map50']:.4f}. {sec['total']:.0f} s in all (screen {sec['screen_s']:.0f} s, mAP {sec['map_s']:.0f} s"
              + (f", auto {sec['auto_s']:.0f} s" if "auto_s" in sec else "") + f"; load average at the end "
              f"{r['load_average_at_end'][0]:.1f} on {r['cores']} cores). From `bench/results/{mid}/{sp.name}`.", "",
              "| rank | layer | error removed in float | error alone quantized | val mAP50 with it float | points vs all-INT8 |",
              "|---:|---|---:|---:|---:|---:|"]
        for row in r["rows"]:
            if row["rank"] <= rows or "map50_float" in row:
                L.append(f"| {row['rank']} | `{row['layer']}` | {_f(row.get('gain'), '.5f')} | {_f(row.get('alone_error'), '.5f')} | "
                         f"{_f(row.get('map50_float'))} | {_f(row.get('map50_gain_points'), '+.2f')} |")
        n_more = sum(1 for row in r["rows"] if row["rank"] > rows and "map50_float" not in row)
        if n_more:
            L.append(f"| | ({n_more} more in the file) | | | | |")
        if sp.with_suffix(".png").exists():
            L += ["", f"![per-layer sensitivity](../bench/results/{mid}/{sp.with_suffix('.png').name})"]
        a = r.get("auto")
        if a:
            L += ["", f"`--fp32-layers auto:{a['points']:g}`: {len(a['layers'])} layer(s) kept in float "
                      f"({', '.join('`' + n + '`' for n in a['layers']) or 'none'}): val mAP50 {a['map50']:.4f} against FP32 "
                      f"{r['fp32_map50']:.4f} ({'within' if a['met'] else 'NOT within'} {a['points']:g} points; "
                      f"{len(a['trials'])} sets evaluated: " + "; ".join(
                          f"{len(t['layers'])} float: {t['map50']:.4f}" for t in a["trials"]) + ")."]
            lat = a.get("latency") or {}
            if lat:
                b = lat["all-INT8"]
                L += ["", f"Latency, interleaved in one process ({next(iter(lat.values()))['runs']} runs each, "
                          f"{r.get('threads', 2)} threads):", "",
                      "| graph | median ms | min ms | CPU ms per run | median vs all-INT8 | CPU vs all-INT8 |",
                      "|---|---:|---:|---:|---:|---:|"]
                L += [f"| {k} | {v['median_ms']:.1f} | {v['min_ms']:.1f} | {v['cpu_ms']:.1f} | {v['median_ms'] / b['median_ms']:.2f}x | "
                      f"{v['cpu_ms'] / b['cpu_ms']:.2f}x |" for k, v in lat.items()]
        L.append("")
    return "\n".join(L) if L else "No sensitivity measurement committed yet.\n"


DOCS_BLOCKS = {"docs/daemon.md": lambda: {"jitter": jitter_block(load_jitter_results())},
               "docs/export.md": lambda: {"calibrators": calibrators_block(), "sensitivity": sensitivity_block()}}
"""The generated blocks of the docs, by file (relative to the repository)."""
