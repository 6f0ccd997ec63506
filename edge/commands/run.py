"""``edge run``: the on-robot daemon (no config: the synthetic demo).

    edge run [--config daemon.yaml] [--role all|detector|mapper] [--duration S] [--out DIR]
             [--mode strict|best-effort] [--log-format text|json] [--status | --no-status] [--metrics-port N]

Everything is validated before anything starts (one-line error, exit 2); the rate plan is
measured and printed; strict mode refuses an infeasible plan (exit 2). At the end
``DIR/summary.json`` and a digest on stdout. SIGINT / SIGTERM stop gracefully (outbox flushed).

``--role detector`` runs the cameras, the detector, f1, f2, the pose and the LiDAR range and sends
each observation (with the crop f4 may attach) over ``split.transport``: ZeroMQ to
``split.endpoint`` (zmq, the default) or the ROS 2 topic ``split.topic`` (ros2, the ``[ros2]``
extra); ``--role mapper`` receives them and runs f3, f4, the outbox and the forwarder, until the
detector's end message (the paper's two computers; ``--role all``, the default, is one process).
"""

from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="YAML", help="daemon.yaml (default: the synthetic demo, edge/config/demo.yaml)")
    p.add_argument("--role", choices=["all", "detector", "mapper"], default="all",
                   help="all (one process, default), detector (up to the observations, sent over split.transport: "
                        "zmq to split.endpoint or ros2 on split.topic) or mapper (f3, f4, outbox and link, from them)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--out", metavar="DIR", help="outbox, logs and summary.json (default: ./edge-out/<time>)")
    p.add_argument("--mode", choices=["strict", "best-effort"], help="override the config's mode")
    p.add_argument("--log-format", choices=["text", "json"], help="override logging.format (json: one object per line)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--status", dest="status", action="store_true", default=None, help="live status line on stderr")
    g.add_argument("--no-status", dest="status", action="store_false", help="no live status line")
    p.add_argument("--metrics-port", type=int, metavar="N", help="override metrics.port (0: any free port)")
    p.add_argument("--no-metrics", action="store_true", help="do not serve /metrics and /health")


def default_out() -> Path:
    return Path("edge-out") / datetime.now().strftime("%Y%m%d-%H%M%S")


def load(args):
    """(config, config_dir, config_path) for --config, or the demo's."""
    from edge.config import demo_config_path, load_config

    path = Path(args.config).expanduser() if args.config else demo_config_path()
    cfg = load_config(path)
    update = {}
    if getattr(args, "log_format", None):
        update["logging"] = cfg.logging.model_copy(update={"format": args.log_format})
    if getattr(args, "metrics_port", None) is not None:
        if not 0 <= args.metrics_port <= 65535:
            from earlap.errors import UserError

            raise UserError(f"--metrics-port {args.metrics_port}: must be 0..65535")
        update["metrics"] = cfg.metrics.model_copy(update={"port": args.metrics_port})
    if getattr(args, "no_metrics", False):
        update["metrics"] = cfg.metrics.model_copy(update={"enabled": False})
    if update:
        cfg = cfg.model_copy(update=update)
    return cfg, path.resolve().parent, str(path)


def run(args) -> int:
    from edge.daemon import Daemon
    from edge.runreport import format_summary

    cfg, cdir, cpath = load(args)
    out = Path(args.out).expanduser() if args.out else default_out()
    if args.role != "all" and cfg.split.transport == "ros2":  # before the sources open: what to install, in one line
        from edge.sources.ros2msg import import_rclpy

        import_rclpy("split.transport ros2")
    if args.role == "mapper":
        import json

        from edge.mapper import run_mapper

        if args.duration is not None and not args.duration > 0:
            from earlap.errors import UserError

            raise UserError(f"--duration must be a positive number of seconds, got {args.duration}")
        s = run_mapper(cfg, cdir, out, duration_s=args.duration)
        print(json.dumps({k: s[k] for k in ("role", "stopped_by", "split", "stages")}))
        print(f"summary: {out / 'summary.json'}")
        return 0
    d = Daemon(cfg, cdir, out, duration_s=args.duration, mode=args.mode, status=args.status, config_path=cpath,
               role=args.role)
    d.open()
    try:
        d.plan(echo=lambda line: print(line, file=sys.stderr))
    except BaseException:
        d.close()
        raise
    summary = d.run()
    print(format_summary(summary))
    print(f"summary: {out / 'summary.json'}")
    return 0
