"""The export chain with and without distillation, reported on the test split (issue 10).

Runs ``edge-export build`` twice on one checkpoint with the same options, seed and data, once
with distilled recovery fine-tunes (``--distill``, the default) and once on the labels alone
(``--no-distill``), each with ``--report-split test``: every stage (original SiLU, pruned,
pruned + fine-tune, ReLU, ReLU + fine-tune, FP32 ONNX, each INT8 graph) is evaluated on val
(what the build chooses on) and on test (for reporting only). Writes ``--out`` (JSON, atomically)
with both stage tables, the fine-tunes' per-epoch val mAP50 (what each epoch recovered), the
machine and this command; the README's accuracy block is generated from it (``edge-bench readme``).

    python tools/distill_study.py --weights models/weights/demo-yolov5n.pt \\
        --data /work/data/subt-v2/data.yaml --epochs 2 --work ~/.cache/earlap/study \\
        --out bench/results/<machine>/distill_study.json

Only the main input size is built (no ladder, no batch graphs), with the cpu form ``--cpu-form``
and the tensorrt form; the bundles stay in ``--work`` (default: a temporary folder, removed).
A variant whose bundle is already in ``--work`` (from an interrupted study) is read, not rebuilt.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SCHEMA = "earlap-distill-study"
VARIANTS = (("distilled", True), ("labels only", False))


def build_options(a, distill: bool):
    from export.options import BuildOptions

    return BuildOptions(
        imgsz=tuple(a.imgsz), prune_size=a.prune_size, relu=True, data=str(a.data), epochs=a.epochs, batch=a.batch,
        crop=tuple(a.crop), distill=distill, workers=a.workers, amp=a.amp, val_images=a.val_images,
        report_split="test", report_images=a.test_images, max_drop=100.0, int8=True, calib=str(a.data),
        calib_images=a.calib_images, cpu_forms=[a.cpu_form], image_input=True, channels="bgr",
        latency_runs=0, threads=a.threads, seed=a.seed)


def variant_record(name: str, distill: bool, bundle_dir: Path) -> dict:
    """What the study keeps of one build: its options and the stage rows (val and test mAP, the
    fine-tunes' epochs), from its bundle.json."""
    from edge.bundle import load_bundle

    info = load_bundle(bundle_dir, verify=False).info
    rows = []
    for r in info.stages:
        row = {"stage": r["stage"], "kind": r["kind"], "act": r.get("act"), "params": r.get("params"),
               "file": r.get("file"), "val": {"map50": r.get("map50"), "map50_95": r.get("map50_95")},
               "test": {k: r["report"][k] for k in ("images", "map50", "map50_95")} if r.get("report") else None}
        if r.get("finetune"):
            row["finetune"] = r["finetune"]
        rows.append(row)
    prov = info.provenance
    return {"name": name, "distill": distill, "build_seconds": prov.get("build_seconds"),
            "finetune": prov.get("finetune"), "source": prov.get("source"), "stages": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path, help="the study's JSON")
    ap.add_argument("--work", type=Path, help="keep the two bundles here (default: a temporary folder)")
    ap.add_argument("--epochs", type=int, default=2, help="recovery fine-tune epochs per stage (default 2)")
    ap.add_argument("--imgsz", nargs=2, type=int, default=(1280, 768), metavar=("W", "H"))
    ap.add_argument("--crop", nargs=2, type=int, default=(640, 384), metavar=("W", "H"))
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--prune-size", type=float, default=0.225)
    ap.add_argument("--val-images", type=int, default=200)
    ap.add_argument("--test-images", type=int, default=None, help="first N test images (default all)")
    ap.add_argument("--calib-images", type=int, default=128)
    ap.add_argument("--cpu-form", default="u8s8", choices=("u8s8", "u8s8_rr", "u8u8", "s8s8"))
    ap.add_argument("--amp", default="off", choices=("off", "bf16"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from bench.machine import machine_info
    from earlap.atomic import atomic_write_text, json_safe
    from earlap.errors import UserError
    from export.build import build
    from models.data import load_data_config

    for p, what in ((a.weights, "--weights"), (a.data, "--data")):
        if not p.is_file():
            print(f"{what} {p}: no such file", file=sys.stderr)
            return 2
    if not a.out.parent.is_dir():
        print(f"--out {a.out}: folder {a.out.parent} does not exist", file=sys.stderr)
        return 2
    try:
        if "test" not in load_data_config(a.data).splits:
            print(f"--data {a.data}: no test split (edge-models synth --test N makes one)", file=sys.stderr)
            return 2
    except UserError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    t0 = time.time()
    tmp = None
    work = a.work
    if work is None:
        tmp = work = Path(tempfile.mkdtemp(prefix="distill-study-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        variants = []
        for name, distill in VARIANTS:
            out = work / ("distilled" if distill else "labels-only")
            if not (out / "bundle.json").is_file():
                print(f"[{name}] building {out}", flush=True)
                build(a.weights, out, build_options(a, distill), command="tools/distill_study.py (export.build.build)")
            else:
                print(f"[{name}] {out} exists: read, not rebuilt", flush=True)
            variants.append(variant_record(name, distill, out))
        result = {
            "schema": SCHEMA, "version": 1, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "command": "python tools/distill_study.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": machine_info(), "weights": str(a.weights), "data": str(a.data),
            "options": build_options(a, True).model_dump(mode="json", exclude={"distill"}),
            "what": ("edge-export build twice on one checkpoint, same seed and data: distilled recovery fine-tunes "
                     "and labels only; every stage on val (the build chooses on it) and test (reporting only)"),
            "variants": variants, "duration_s": round(time.time() - t0, 1),
        }
        atomic_write_text(a.out, json.dumps(json_safe(result), indent=1) + "\n")
        print(f"wrote {a.out} ({result['duration_s']:.0f} s)")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
