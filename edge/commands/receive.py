"""``edge receive --bind ADDR --out DIR``: a minimal base-station receiver.

Binds a ZeroMQ ROUTER socket, stores every report it receives (the latest version per object, as
JSON + JPEGs, written atomically) under ``DIR/<robot_id>/``, acknowledges each one after it is on
disk, refuses malformed messages (counted, logged, never fatal), and logs every message to
``DIR/received.jsonl``. With ``--key BASE.key_secret --allow KEYS_DIR`` only robots whose public
keys are in KEYS_DIR get in (CurveZMQ, :mod:`edge.linkauth`); without them it warns that the link
is plain text. Stops on SIGINT/SIGTERM or after ``--duration`` seconds and prints a summary.
"""

from __future__ import annotations

import json
import logging
import signal
import threading

from earlap.errors import UserError

log = logging.getLogger("edge.receive")


def add_arguments(p) -> None:
    p.add_argument("--bind", default="tcp://127.0.0.1:5599",
                   help="ZeroMQ endpoint to bind (default tcp://127.0.0.1:5599; tcp://0.0.0.0:PORT for all interfaces)")
    p.add_argument("--out", required=True, help="directory to store reports in (created if absent)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (default 0: run until interrupted)")
    p.add_argument("--key", metavar="BASE.key_secret", default=None,
                   help="the base's secret key (edge keys): accept only CURVE clients listed in --allow")
    p.add_argument("--allow", metavar="KEYS_DIR", default=None,
                   help="folder of the robots' public keys (NAME.key; NAME is the robot id its reports must carry)")
    p.add_argument("--max-message-mb", type=float, default=16.0,
                   help="largest message accepted, MiB (ZeroMQ drops the connection of a sender that exceeds it)")


def run(args) -> int:
    from edge.receiver import Receiver

    if args.duration < 0:
        raise UserError(f"--duration {args.duration}: must be >= 0 (0 = until interrupted)")
    if not args.max_message_mb > 0:
        raise UserError(f"--max-message-mb {args.max_message_mb}: must be > 0")
    if "://" not in args.bind:
        raise UserError(f"--bind {args.bind!r}: not a ZeroMQ endpoint; give e.g. tcp://127.0.0.1:5599")
    stop = threading.Event()

    def _on_signal(signum, frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Receiver(args.bind, args.out, max_message_bytes=int(args.max_message_mb * (1 << 20)),
                      secret_key=args.key, allow=args.allow) as rx:
            log.info("receiving on %s into %s (%d objects already stored)", args.bind, args.out, len(rx.latest))
            rx.serve(stop, duration_s=args.duration or None)
            print(json.dumps({"bind": args.bind, "out": str(args.out), "objects": len(rx.latest), **rx.stats}))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0
