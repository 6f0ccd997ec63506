"""A model's training curve from its run folders: JSON (the data) and PNG (the plot), and whether it is flat.

One or more ``edge-models train`` run folders, in the order they trained the model (a fine-tune
that starts from the previous run's ``best.pt`` continues its curve: its epochs are numbered on
from the previous run's last). From each folder's ``results.csv`` (one row per epoch) and
``args.yaml`` (the recipe): per epoch the validation mAP50 / mAP50-95 (where validated), the
training loss and the learning rate. *Flat* (issue 10): the best val mAP50 of the last
``--window`` epochs gains less than ``--flat-points`` points over the best before them.

    python tools/training_curve.py --run ~/.cache/earlap/runs/demo-v5 \\
        --json docs/figures/demo-model-curve.json --png docs/figures/demo-model-curve.png

Both files are written atomically; the JSON holds this command.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

from earlap.errors import UserError, run_cli

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SCHEMA = "earlap-training-curve"


def _num(v):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def read_run(run: Path) -> tuple[dict, list[dict]]:
    """(recipe, rows) of one run folder; SystemExit with one line when it is not one."""
    import yaml

    res, args = run / "results.csv", run / "args.yaml"
    for p in (res, args):
        if not p.is_file():
            raise UserError(f"{run}: no {p.name}; give an edge-models train run folder")
    a = yaml.safe_load(args.read_text()) or {}
    with res.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "epoch" not in rows[0] or "val_map50" not in rows[0]:
        raise UserError(f"{res}: no epoch rows with val_map50; is it an edge-models train results.csv?")
    recipe = {k: a.get(k) for k in ("cfg", "imgsz", "crop", "optimizer", "lr0", "schedule", "batch", "seed", "epochs", "amp",
                                    "device")}
    recipe["data"] = (a.get("data") or {}).get("yaml")
    recipe["parent"] = a.get("parent")
    recipe["hyp"] = a.get("hyp")  # the run's hyperparameters (warm-up, nominal batch, augmentation)
    out = []
    for r in rows:
        out.append({"epoch": int(float(r["epoch"])), "val_map50": _num(r.get("val_map50")),
                    "val_map50_95": _num(r.get("val_map50_95")), "train_loss": _num(r.get("train_loss")),
                    "lr": _num(r.get("lr_weights")), "epoch_s": _num(r.get("epoch_s")),
                    "amp": r.get("amp") or None})  # the precision the epoch trained in (None: not recorded)
    return recipe, out


def flatness(rows: list[dict], window: int, points: float) -> dict:
    """Best val mAP50 in the last ``window`` epochs against the best before them."""
    val = [(r["global_epoch"], r["val_map50"]) for r in rows if r["val_map50"] is not None]
    if not val:
        return {"window": window, "points": points, "flat": False, "reason": "no validated epoch"}
    last = val[-1][0]
    recent = [m for e, m in val if e > last - window]
    before = [m for e, m in val if e <= last - window]
    if not before:
        return {"window": window, "points": points, "flat": False,
                "reason": f"validated up to epoch {last} only: the window of {window} epochs needs a validated epoch before it"}
    gain = 100.0 * (max(recent) - max(before))
    return {"window": window, "points": points, "last_epoch": last, "best_before": max(before), "best_recent": max(recent),
            "gain_points": round(gain, 3), "flat": gain < points}


def plot(d: dict) -> bytes:
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5.5), dpi=100)
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    rows = d["rows"]
    v = [r for r in rows if r["val_map50"] is not None]
    ax.plot([r["global_epoch"] for r in v], [r["val_map50"] for r in v], "o-", label="val mAP50")
    ax.plot([r["global_epoch"] for r in v], [r["val_map50_95"] for r in v], "s-", label="val mAP50-95")
    for run in d["runs"][1:]:
        ax.axvline(run["first_epoch"] - 0.5, color="grey", lw=0.8, ls=":")
        ax2.axvline(run["first_epoch"] - 0.5, color="grey", lw=0.8, ls=":")
    # epochs trained in reduced precision (results.csv's amp column), shaded and named
    for prec in sorted({r.get("amp") for r in rows} - {None, "off"}):
        eps = [r["global_epoch"] for r in rows if r.get("amp") == prec]
        for k, e in enumerate(eps):
            for a in (ax, ax2):
                a.axvspan(e - 0.5, e + 0.5, color="C2", alpha=0.08, lw=0, label=f"{prec} autocast" if a is ax and k == 0 else None)
    f = d["flat"]
    ax.set_title(f"{d['title']}: " + ("flat" if f["flat"] else "not flat") +
                 (f" ({f['gain_points']:+.2f} points in the last {f['window']} epochs)" if "gain_points" in f else ""))
    ax.set_ylabel("mAP")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax2.plot([r["global_epoch"] for r in rows], [r["train_loss"] for r in rows], "-", color="C3")
    ax2.set_ylabel("train loss")
    ax2.set_xlabel("epoch")
    ax2.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", action="append", type=Path, required=True, help="a run folder (repeat, in training order)")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--png", type=Path)
    ap.add_argument("--title", default="demo model")
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--flat-points", type=float, default=0.5)
    a = ap.parse_args(argv)
    if a.window < 1:
        raise UserError(f"--window {a.window}: must be >= 1")
    from earlap.atomic import atomic_write_bytes, atomic_write_text, json_safe

    runs, rows, offset = [], [], 0
    for run in a.run:
        recipe, rs = read_run(run)
        runs.append({"run": run.name, "first_epoch": offset + 1, "epochs": len(rs), **recipe})
        for r in rs:
            rows.append({"global_epoch": offset + r["epoch"], "run": run.name, **r})
        offset += max(r["epoch"] for r in rs)
    d = {"schema": SCHEMA, "version": 1, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
         "command": "python tools/training_curve.py " + " ".join(argv if argv is not None else sys.argv[1:]),
         "title": a.title, "runs": runs, "rows": rows, "flat": flatness(rows, a.window, a.flat_points)}
    for p in (a.json, a.png):
        if p is not None and not p.parent.is_dir():
            raise UserError(f"{p}: folder {p.parent} does not exist")
    atomic_write_text(a.json, json.dumps(json_safe(d), indent=1) + "\n")
    if a.png is not None:
        atomic_write_bytes(a.png, plot(d))
    f = d["flat"]
    print(f"{len(rows)} epochs from {len(runs)} run(s); " + (f"last {f['window']} epochs gained {f['gain_points']:+.2f} points: "
          + ("flat" if f["flat"] else "not flat") if "gain_points" in f else f["reason"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))  # a bad run folder or flag is one line, exit 2
