"""``edge-models synth``: render a synthetic SubT artifact dataset in upstream YOLO format.

    edge-models synth --out DIR --train N --val M [--test T] [--imgsz W H] [--seed S] [--workers K]
                      [--rig RIG] [--camera NAME ...] [--no-progress]

Images come from :mod:`sim` (the renderer the daemon's synthetic cameras reuse) through the
rig's camera models; see docs/sim.md for the world, the scene distribution and the layout of DIR.
Everything is written into a temporary folder beside DIR and renamed at the end: a failed or
interrupted run leaves nothing behind. This module imports no torch.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import calib
from earlap.errors import UserError

DEFAULT_RIG = Path(calib.__file__).resolve().parent / "rigs" / "d455x5.yaml"
MAX_IMAGES = 10_000_000
MIN_SIDE, MAX_SIDE = 32, 8192


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (must not exist)")
    p.add_argument("--train", type=int, required=True, metavar="N", help="number of training images")
    p.add_argument("--val", type=int, required=True, metavar="M", help="number of validation images")
    p.add_argument("--test", type=int, default=0, metavar="T",
                   help="number of test images (default 0): rendered in worlds of their own (the split index seeds "
                        "every passage), so test never shares a passage with train or val; for reporting only")
    p.add_argument("--imgsz", type=int, nargs=2, metavar=("W", "H"), default=None,
                   help="image size (default: the camera's native size, 1280 800 for the D455 rig); "
                        "the intrinsics are scaled to it")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (default 0): image i of a split depends "
                                                      "only on (seed, split, i)")
    p.add_argument("--workers", type=int, default=None, metavar="K",
                   help="render processes (default: all cores)")
    p.add_argument("--rig", default=None, metavar="RIG", help=f"rig file (default: {DEFAULT_RIG.name})")
    p.add_argument("--camera", action="append", default=None, metavar="NAME",
                   help="render through this rig camera (repeatable; default: every camera of the rig, "
                        "one chosen at random per image)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _check_count(name: str, n: int) -> int:
    if n < 0 or n > MAX_IMAGES:
        raise UserError(f"--{name} {n}: must be a number of images within 0..{MAX_IMAGES}")
    return n


def run(args) -> int:
    from calib import load_rig
    from models.simdata import synthesize

    n_train = _check_count("train", args.train)
    n_val = _check_count("val", args.val)
    n_test = _check_count("test", args.test)
    if n_train + n_val + n_test == 0:
        raise UserError("--train 0 --val 0 --test 0: nothing to render; ask for at least one image")
    if args.seed < 0:
        raise UserError(f"--seed {args.seed}: must be >= 0")
    workers = (os.cpu_count() or 1) if args.workers is None else args.workers
    if workers < 1 or workers > 1024:
        raise UserError(f"--workers {workers}: must be within 1..1024")
    out = Path(args.out)
    if out.exists():
        raise UserError(f"--out {out}: already exists; choose a new folder (nothing was written)")
    parent = out.resolve().parent
    if not parent.is_dir():
        raise UserError(f"--out {out}: its parent folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise UserError(f"--out {out}: cannot write in {parent}; choose a writable place")
    rig_path = Path(args.rig) if args.rig else DEFAULT_RIG
    rig = load_rig(rig_path)  # a UserError naming the file, key and line if it is bad
    names = args.camera or list(rig.cameras)
    if not names:
        raise UserError(f"--rig {rig_path}: the rig has no cameras; add one (docs/calib.md)")
    unknown = [n for n in names if n not in rig.cameras]
    if unknown:
        raise UserError(f"--camera {unknown[0]}: not in {rig_path} (cameras: {', '.join(rig.cameras)})")
    names = list(dict.fromkeys(names))
    native = {(rig.cameras[n].model.width, rig.cameras[n].model.height) for n in names}
    if args.imgsz is None:
        if len(native) != 1:
            raise UserError(f"--rig {rig_path}: cameras {', '.join(names)} have different sizes {sorted(native)}; "
                            "pass --imgsz W H or pick cameras of one size with --camera")
        (W, H), = native
    else:
        W, H = args.imgsz
        if not (MIN_SIDE <= W <= MAX_SIDE and MIN_SIDE <= H <= MAX_SIDE):
            raise UserError(f"--imgsz {W} {H}: each side must be within {MIN_SIDE}..{MAX_SIDE} pixels")
    cameras = {}
    for n in names:
        m = rig.cameras[n].model
        cameras[n] = m if (m.width, m.height) == (W, H) else m.scaled(W, H)
    try:
        summary = synthesize(out, {"train": n_train, "val": n_val, "test": n_test}, cameras, rig, seed=args.seed, workers=workers,
                             progress=not args.no_progress,
                             extra_info={"rig_file": str(rig_path)})
    except FileExistsError:
        raise UserError(f"--out {out}: appeared while rendering; nothing was written, choose a new folder") from None
    sp = summary["splits"]
    per = [f"{s}: {v['images']} images, {v['labels']} labels" for s, v in sp.items() if v["images"]]
    ms = [v["cpu_ms_per_image_median"] for v in sp.values() if v["cpu_ms_per_image_median"] is not None]
    print(f"wrote {out}: {'; '.join(per)}; {W}x{H}; median {max(ms):.0f} ms/image per core; "
          f"{summary['wall_s']:.0f} s with {workers} worker(s)")
    return 0
