"""Training speed on this machine, variants side by side in one run (issue 10: fp32 vs bf16 autocast vs
channels-last, one process of T threads vs N data-parallel processes).

Every variant is the demo recipe (yolov5n from the demo checkpoint's config, 640x384 crops of the
1280x768 letterboxed frames, cosine schedule, ``models/weights/demo-hyp.yaml``) for ``--epochs``
epochs over the first ``--images`` training images of ``--data`` (a list file in a scratch folder;
the dataset itself is not touched), started as ``python -m models.train`` in a fresh process, one
after the other, the whole list ``--rounds`` times in rotation so that a slow spell of the shared
machine falls on every variant. Figures are ``train_images_per_s`` of each run's ``results.csv``
(all processes' images of the LAST epoch: the first one carries the warm-up, the allocator's and
oneDNN's first-call costs) and its training losses per epoch (for the loss-curve comparison of bf16
against fp32: two fp32 seeds give the run-to-run noise that a bf16 run is measured against).

    python tools/train_speed.py --data /work/data/subt-v2/data.yaml \
        --out bench/results/<machine>/trainspeed.json [--docs docs/training.md]
    python tools/train_speed.py --out bench/results/<machine>/trainspeed.json --render --docs docs/training.md

It writes the JSON (machine, commands, every run's rows) and prints a Markdown table; nothing is
kept of the runs themselves (they go to a temporary folder). A variant the CPU cannot run (bf16
without AVX512-BF16/AMX) is recorded as skipped with the reason.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from earlap.errors import UserError

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# name -> (processes, torch threads per process, amp, channels_last, seed)
VARIANTS = {
    "fp32_contiguous": (1, 2, "off", False, 0),
    "fp32_channels_last": (1, 2, "off", True, 0),
    "bf16_contiguous": (1, 2, "bf16", False, 0),
    "bf16_channels_last": (1, 2, "bf16", True, 0),
    "fp32_channels_last_ddp2": (2, 1, "off", True, 0),
    "bf16_channels_last_ddp2": (2, 1, "bf16", True, 0),
    "fp32_channels_last_seed1": (1, 2, "off", True, 1),
    "bf16_channels_last_seed1": (1, 2, "bf16", True, 1),
}


def subset_yaml(data: Path, n: int, folder: Path) -> Path:
    """A data yaml over the first ``n`` training images (sorted) and 2 val images of ``data``."""
    d = yaml.safe_load(data.read_text())
    base = Path(d.get("path") or data.parent)
    if not base.is_absolute():
        base = (data.parent / base).resolve()

    def images(split: str) -> list[str]:
        p = base / d[split]
        if p.is_dir():
            return sorted(str(q) for q in p.glob("*.jpg"))
        return sorted(line.strip() for line in p.read_text().splitlines() if line.strip())

    train = images("train")
    if len(train) < n:
        raise UserError(f"--images {n}: {data} has only {len(train)} training images")
    (folder / "train.txt").write_text("\n".join(train[:n]) + "\n")
    (folder / "val.txt").write_text("\n".join(images("val")[:2]) + "\n")
    out = folder / "data.yaml"
    out.write_text(yaml.safe_dump({"path": str(folder), "train": "train.txt", "val": "val.txt",
                                   "nc": d["nc"], "names": d["names"]}))
    return out


def command(name: str, data: Path, run: Path, epochs: int, batch: int) -> list[str]:
    nproc, threads, amp, cl, seed = VARIANTS[name]
    cmd = [sys.executable, "-m", "models.train", "--data", str(data), "--cfg", "yolov5n",
           "--imgsz", "1280", "768", "--crop", "640", "384", "--epochs", str(epochs),
           "--schedule", "cosine", "--hyp", str(ROOT / "models/weights/demo-hyp.yaml"),
           "--val-images", "2", "--val-every", str(epochs), "--workers", "2", "--seed", str(seed),
           "--out", str(run), "--batch", str(batch // nproc), "--threads", str(threads), "--amp", amp,
           "--channels-last" if cl else "--no-channels-last"]
    if nproc > 1:
        cmd += ["--nproc", str(nproc)]
    return cmd


BEGIN, END = "<!-- trainspeed:begin -->", "<!-- trainspeed:end -->"


def table(result: dict) -> str:
    """The Markdown table (and loss check) of a trainspeed.json."""
    m = result["machine"]
    isa = ", ".join(result["isa"])
    lines = [f"Generated from `{result.get('path', 'trainspeed.json')}` (`python tools/train_speed.py ... --docs "
             f"docs/training.md`): {m['machine_id']} ({m['cpu']['model']}, {m['cpu']['logical_cpus']} vCPUs; {isa}), "
             f"{result['date']}; {result['images']} training images, {result['epochs']} epochs, global batch "
             f"{result['global_batch']}, images/s of the last epoch.", "",
             "| variant | processes x threads | amp | memory format | seed | images/s | vs fp32 channels-last seed 0 | "
             "train loss per epoch |", "|---|---|---|---|---:|---:|---:|---|"]
    base = result["summary"].get("fp32_channels_last", {}).get("images_per_s_median")
    for r in result["runs"]:
        fmt = "channels-last" if r["channels_last"] else "contiguous"
        head = f"| {r['variant']} | {r['processes']} x {r['threads']} | {r['amp']} | {fmt} | {r['seed']} |"
        if "images_per_s" not in r:
            lines.append(f"{head} {r.get('skipped') or r.get('error')} | | |")
            continue
        ratio = f"{r['images_per_s'] / base:.2f}" if base else ""
        losses = " / ".join(f"{e['train_loss']:.4f}" for e in r["epochs"])
        lines.append(f"{head} {r['images_per_s']:.2f} | {ratio} | {losses} |")
    lc = result.get("loss_check")
    if lc:
        lines += ["", "Largest difference of the per-epoch training loss: float32 seed 0 against seed 1 "
                  f"(the run-to-run noise) {lc['fp32_seed0_vs_seed1_max_abs']:.4f}; bf16 against float32, same seed: "
                  f"{lc['bf16_vs_fp32_same_seed_max_abs']:.4f} (seed 0)"
                  + (f", {lc['bf16_seed1_vs_fp32_seed1_max_abs']:.4f} (seed 1)"
                     if "bf16_seed1_vs_fp32_seed1_max_abs" in lc else "") + "."]
    return "\n".join(lines)


def write_block(doc: Path, result_path: Path) -> None:
    """Replace the block between the trainspeed markers of ``doc`` with the table of ``result_path``."""
    result = json.loads(Path(result_path).read_text())
    result["path"] = os.path.relpath(Path(result_path).resolve(), ROOT)
    text = Path(doc).read_text()
    if BEGIN not in text or END not in text:
        raise UserError(f"{doc}: no {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    Path(doc).write_text(f"{head}{BEGIN}\n{table(result)}\n{END}{tail}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, help="dataset yaml (required unless --render)")
    ap.add_argument("--out", type=Path, required=True, help="result JSON (with --render: the one to render)")
    ap.add_argument("--docs", type=Path, help="rewrite the trainspeed block of this Markdown file from the result")
    ap.add_argument("--render", action="store_true", help="measure nothing: rewrite --docs from the existing --out")
    ap.add_argument("--images", type=int, default=384)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16, help="global batch")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of: " + ", ".join(VARIANTS))
    a = ap.parse_args(argv)
    if a.render:
        if not a.docs:
            raise UserError("--render needs --docs FILE")
        write_block(a.docs, a.out)
        return 0
    if a.data is None:
        raise UserError("--data DATA.yaml is required to measure")
    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise UserError(f"--variants: unknown {', '.join(bad)} (known: {', '.join(VARIANTS)})")

    from bench.machine import machine_info
    from edge.isa import host_isa

    isa = host_isa()
    bf16_ok = bool({"avx512_bf16", "amx_bf16"} & set(isa))
    runs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="trainspeed-") as tmp:
        data = subset_yaml(a.data, a.images, Path(tmp))
        for r in range(a.rounds):
            for name in names:
                nproc, threads, amp, cl, seed = VARIANTS[name]
                rec = {"variant": name, "round": r, "processes": nproc, "threads": threads, "amp": amp,
                       "channels_last": cl, "seed": seed}
                if amp == "bf16" and not bf16_ok:
                    rec["skipped"] = "the CPU has neither AVX512-BF16 nor AMX"
                    runs.append(rec)
                    continue
                run = Path(tmp) / f"{name}-{r}"
                cmd = command(name, data, run, a.epochs, a.batch)
                rec["command"] = " ".join(cmd[1:])
                t0 = time.perf_counter()
                p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1"})
                rec["wall_s"] = time.perf_counter() - t0
                if p.returncode != 0:
                    rec["error"] = (p.stderr or p.stdout).strip().splitlines()[-1:]
                    print(f"{name}: failed: {rec['error']}", file=sys.stderr)
                    runs.append(rec)
                    continue
                with open(run / "results.csv") as f:
                    rows = list(csv.DictReader(f))
                rec["epochs"] = [{k: float(v) for k, v in row.items() if k in
                                  ("epoch", "train_loss", "train_box", "train_obj", "train_cls",
                                   "train_images_per_s", "epoch_s")} for row in rows]
                rec["images_per_s"] = rec["epochs"][-1]["train_images_per_s"]
                print(f"{name} (round {r}): {rec['images_per_s']:.2f} img/s, loss "
                      + " ".join(f"{e['train_loss']:.4f}" for e in rec["epochs"]), flush=True)
                runs.append(rec)

    summary = {}
    for name in names:
        got = [x["images_per_s"] for x in runs if x["variant"] == name and "images_per_s" in x]
        if got:
            summary[name] = {"images_per_s_median": statistics.median(got), "runs": len(got)}
    base = summary.get("fp32_channels_last", {}).get("images_per_s_median")
    for s in summary.values():
        s["vs_fp32_channels_last"] = s["images_per_s_median"] / base if base else None

    def losses(name):
        return next((x["epochs"] for x in runs if x["variant"] == name and "epochs" in x), None)

    loss_check = None
    f0, f1, b0 = losses("fp32_channels_last"), losses("fp32_channels_last_seed1"), losses("bf16_channels_last")
    if f0 and f1 and b0:
        loss_check = {
            "fp32_seed0_vs_seed1_max_abs": max(abs(x["train_loss"] - y["train_loss"]) for x, y in zip(f0, f1)),
            "bf16_vs_fp32_same_seed_max_abs": max(abs(x["train_loss"] - y["train_loss"]) for x, y in zip(b0, f0)),
        }
        b1 = losses("bf16_channels_last_seed1")
        if b1:
            loss_check["bf16_seed1_vs_fp32_seed1_max_abs"] = max(
                abs(x["train_loss"] - y["train_loss"]) for x, y in zip(b1, f1))
    result = {"what": "training images/s per variant (last epoch), the demo recipe on a subset; see "
                      "tools/train_speed.py", "command": "python tools/train_speed.py " + " ".join(
                          sys.argv[1:] if argv is None else argv),
              "images": a.images, "epochs": a.epochs, "global_batch": a.batch, "rounds": a.rounds,
              "isa": sorted(isa), "machine": machine_info(), "date": time.strftime("%Y-%m-%d %H:%M %Z"),
              "runs": runs, "summary": summary, "loss_check": loss_check}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = a.out.with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps(result, indent=1) + "\n")
    tmp_out.replace(a.out)
    print()
    print(table(result))
    if a.docs:
        write_block(a.docs, a.out)
    return 0


if __name__ == "__main__":
    from earlap.errors import run_cli

    raise SystemExit(run_cli(main))  # a UserError (a missing split, a bad file) is one line, exit 2
