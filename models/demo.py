"""``edge-models demo``: synthesize a small held-out val set and evaluate the committed demo model on it.

Steps: check that the demo checkpoint exists (``models/weights/demo-yolov5n.pt``, or
``--weights``); render ``--images`` synthetic SubT frames with ``edge-models synth`` (a seed the
demo model was not trained on) into a temporary folder, or into ``--out DIR`` to keep them;
evaluate at the network size (frames are letterboxed, as on the robot); print the per-class table (precision, recall, F1 at the F1-optimal thresholds t_l,
AP50, AP50-95). With ``--out`` the dataset and ``eval.json`` stay in DIR.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

from earlap.errors import UserError

log = logging.getLogger(__name__)

DEMO_WEIGHTS = Path(__file__).resolve().parent / "weights" / "demo-yolov5n.pt"
DEMO_SEED = 20240917  # not a training seed: the demo set is held out


def add_arguments(p) -> None:
    p.add_argument("--out", metavar="DIR", default=None,
                   help="keep the synthetic set and eval.json in DIR (a new folder)")
    p.add_argument("--weights", metavar="PT", default=None, help=f"model to evaluate (default {DEMO_WEIGHTS.name})")
    p.add_argument("--images", type=int, default=100, help="synthetic val images (default 100)")
    p.add_argument("--imgsz", nargs=2, type=int, metavar=("W", "H"), default=None,
                   help="network input size (default: the model's, else 1280 768)")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="synthesis seed")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")


def synthesize(out: Path, n_val: int, seed: int) -> Path:
    """Render a val set at the cameras' native size with ``edge-models synth``; returns its data.yaml."""
    from models.cli import main as models_main

    argv = ["synth", "--out", str(out), "--train", "0", "--val", str(n_val), "--seed", str(seed)]
    rc = models_main(argv)
    if rc != 0:
        raise UserError(f"'edge-models {' '.join(argv)}' failed (exit {rc}); see its message above")
    yml = out / "data.yaml"
    if not yml.is_file():
        raise UserError(f"edge-models synth wrote no {yml}; check the synth command")
    return yml


def run(args) -> int:
    weights = Path(args.weights) if args.weights else DEMO_WEIGHTS
    if not weights.is_file():
        raise UserError(f"demo model {weights} is missing; train it (docs/training.md, 'Demo model') or pass --weights")
    if args.images <= 0:
        raise UserError(f"--images must be positive, got {args.images}")

    import torch

    import models
    from models.evaluate import DEFAULT_IMGSZ, check_imgsz, evaluate, file_sha256, model_imgsz

    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    model = models.load_model(weights)
    imgsz = tuple(args.imgsz) if args.imgsz else (model_imgsz(model) or DEFAULT_IMGSZ)
    check_imgsz(model, imgsz, "--imgsz")
    if args.out and Path(args.out).exists():
        raise UserError(f"--out {args.out}: already exists; choose a new folder")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="edge-demo-") as tmp:
        root = Path(args.out) if args.out else Path(tmp) / "data"
        print(f"synthesizing {args.images} held-out images (seed {args.seed}) in {root}")
        yml = synthesize(root, args.images, args.seed)
        t1 = time.perf_counter()
        print(f"evaluating {weights.name} ({model.cfg.get('name', '?')}, {model.nc} classes)")
        print(f"evaluating at {imgsz[0]}x{imgsz[1]}")
        res = evaluate(model, yml, imgsz=imgsz, batch=4)
        res.provenance["weights"] = {"path": str(weights), "sha256": file_sha256(weights)}
        if getattr(model, "provenance", None):
            res.provenance["training"] = model.provenance
        if args.out:
            res.write_json(root / "eval.json")
    print(res.table())
    print(f"mAP50 {res.map50:.3f}  mAP50-95 {res.map:.3f} on {res.n_images} synthetic images "
          f"(synth {t1 - t0:.0f} s, eval {time.perf_counter() - t1:.0f} s)")
    if args.out:
        print(f"wrote {Path(args.out) / 'eval.json'} (thresholds t_l per class)")
    return 0
