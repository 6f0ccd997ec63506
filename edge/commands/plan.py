"""``edge plan``: measure the detector and print the rate-scheduling analysis, start nothing.

    edge plan [--config daemon.yaml] [--cameras N] [--mode strict|best-effort] [--json]

The number of cameras comes from the config (``cameras``, else the cameras the sources name;
a synthetic source: the rig's; a bag without a ``cameras`` map: the rig's cameras that have a
topic) unless ``--cameras`` says. Sources are not opened (no rendering, no devices). Exit 0 when
the plan is feasible, 1 when it is not.
"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="YAML", help="daemon.yaml (default: the synthetic demo)")
    p.add_argument("--cameras", type=int, metavar="N", help="plan for N cameras instead of the config's")
    p.add_argument("--mode", choices=["strict", "best-effort"], help="override the config's mode")
    p.add_argument("--json", action="store_true", help="print the analysis as JSON")


def camera_names(cfg, rig) -> list[str]:
    if cfg.cameras is not None:
        return list(cfg.cameras)
    names: list[str] = []
    for s in cfg.sources:
        kind = s.kind
        if kind == "synthetic":
            names += list(s.cameras) if s.cameras is not None else list(rig.cameras)
        elif kind in ("opencv", "folder"):
            names.append(s.camera)
        elif kind == "bag":
            names += list(s.cameras) if s.cameras is not None else [n for n, c in rig.cameras.items() if c.topic]
    return list(dict.fromkeys(names))


def run(args) -> int:
    from calib import load_rig
    from earlap.errors import UserError
    from edge.commands.run import load
    from edge.config import resolve_path
    from edge.bundle import load_bundle
    from edge.rateplan import (InfeasiblePlan, batch_maker, choose_rung, intake_load_for, make_detector, nv12_conversion_ms,
                               rung_order, sample_frames)

    cfg, cdir, cpath = load(args)
    rig = load_rig(resolve_path(cfg.rig, cdir))
    names = camera_names(cfg, rig)
    if args.cameras is not None:
        if args.cameras < 1:
            raise UserError(f"--cameras {args.cameras}: need at least 1")
        names = [names[i % len(names)] if names else list(rig.cameras)[i % len(rig.cameras)] for i in range(args.cameras)]
    if not names:
        raise UserError(f"{cpath}: no cameras to plan for; list cameras or give --cameras N")
    bad = [n for n in names if n not in rig.cameras]
    if bad:
        raise UserError(f"{cpath}: cameras {bad} are not in the rig (it has {', '.join(rig.cameras)})")
    bundle = resolve_path(cfg.bundle, cdir)
    if not bundle.exists():
        raise UserError(f"bundle {bundle} does not exist; build one with edge-export build, or fix bundle in the config")
    b = load_bundle(bundle, verify=True)
    rungs = rung_order(b, cfg.detector.graph)
    rc = cfg.rate
    formats = {getattr(s, "format", "bgr") for s in cfg.sources}  # the source configs that have a pixel format
    m = rig.cameras[names[0]].model
    conv_ms = nv12_conversion_ms(m.width, m.height) if "nv12" in formats else 0.0
    rate_cfg = rc.model_copy(update={"overhead_ms": rc.overhead_ms + conv_ms})
    mode = args.mode or cfg.mode
    lines: list[str] = [f"rate plan: conversion {conv_ms:.2f} ms + allowance {rc.overhead_ms:.2f} ms per inference; "
                        f"{len(rungs)} rung(s) in {b.root}"]
    first = make_detector(cfg, b.root, rungs[0][0])
    choice = None
    try:
        try:
            choice = choose_rung(rungs, first, lambda size: make_detector(cfg, b.root, size), sample_frames(rig, names, len(names)),
                                 rate_cfg, mode, pinned=cfg.detector.graph is not None, echo=lines.append,
                                 load=intake_load_for(rig, names, cfg, formats={n: next(iter(formats)) for n in names}
                                                      if len(formats) == 1 else None),
                                 make_batch_detector=batch_maker(cfg, b))
        except InfeasiblePlan as exc:
            choice = exc.choice
        analysis, detector = choice.analysis, choice.detector
        described = detector.describe()
        if choice.batch_detector is not None:
            described["batch_graph"] = choice.batch_detector.describe()
    finally:
        first.close()
        if choice is not None and choice.detector is not first:
            choice.detector.close()
        if choice is not None and choice.batch_detector is not None:
            choice.batch_detector.close()
    if args.json:
        print(json.dumps({**analysis.to_dict(), "ladder": choice.ladder, "detector": described}, indent=1))
    else:
        print("\n".join(lines))
    return 0 if analysis.feasible else 1
