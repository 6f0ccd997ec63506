"""The no-config demo: the synthetic 5-camera rig + LiDAR + the committed demo bundle, for a
bounded time, then the summary. What ``make demo`` runs::

    python -m edge.demo [--duration 60] [--out DIR] [--config demo.yaml] [--mode ...]

The first run renders the synthetic route into the cache (minutes; see docs/daemon.md), later
runs replay it. Strict mode by default; when this machine's measured plan is infeasible the demo
says so and runs best-effort instead (``--mode strict`` refuses, as on a robot). Exit 0 when the
run completed; the bar (>= 5 Hz per camera, no gap above
220 ms) is in the printed digest and summary.json.
"""

from __future__ import annotations

import argparse
import sys

from earlap.errors import run_cli


def main(argv=None) -> int:
    def _main(argv):
        p = argparse.ArgumentParser(prog="edge-demo", description=__doc__.split("\n\n")[0])
        p.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds to run (default 60)")
        p.add_argument("--out", metavar="DIR", help="output folder (default ./edge-out/<time>)")
        p.add_argument("--config", metavar="YAML", help="another daemon.yaml (default: edge/config/demo.yaml)")
        p.add_argument("--mode", choices=["strict", "best-effort"], help="override the config's mode")
        p.add_argument("--status", dest="status", action="store_true", default=None, help="force the live status line")
        args = p.parse_args(argv)
        from earlap.cli import configure_logging

        configure_logging()
        import logging

        from edge.commands import run as run_cmd
        from edge.rateplan import InfeasiblePlan

        ns = argparse.Namespace(role="all", config=args.config, duration=args.duration, out=args.out, mode=args.mode,
                                log_format=None, status=args.status, metrics_port=None, no_metrics=False)
        try:
            return run_cmd.run(ns)
        except InfeasiblePlan as exc:
            if args.mode is not None:  # a mode the user asked for is kept: strict refuses
                raise
            # The demo must run on whatever machine it is tried on; a robot's daemon.yaml keeps strict.
            logging.getLogger("edge.demo").warning(
                "this machine's measured plan cannot guarantee the rate (%s); the demo runs in best-effort mode "
                "instead (guarantee: false in the summary). --mode strict refuses, as a robot's config would.", exc)
            ns.mode = "best-effort"
            return run_cmd.run(ns)

    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
