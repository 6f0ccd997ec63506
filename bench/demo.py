"""``edge-bench demo``: run the daemon demo (what ``make demo`` runs) and keep its summary as a
result of this machine, for the README's demo table.

    edge-bench demo [--duration 60] [--mode strict|best-effort] [--out DIR]

It runs ``python -m edge.demo --duration S`` in a child process (exactly the demo, its own
process, its own threads), reads the ``summary.json`` it wrote and stores it, with the command and
the machine (:mod:`bench.machine`), as ``bench/results/<machine-id>/demo.json`` (atomically; a
failed demo writes nothing). ``edge-bench readme`` renders every machine's ``demo.json`` into the
README's demo block.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from earlap.errors import UserError

SCHEMA = "earlap-demo-result"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds of demo (default 60, as make demo)")
    p.add_argument("--mode", choices=["strict", "best-effort"], default=None,
                   help="pass --mode to the demo (default: none, as make demo: strict, best-effort only if strict refuses)")
    p.add_argument("--out", metavar="DIR", help="results folder (default bench/results/<machine-id>/)")


def record(summary: dict, command: list[str], machine: dict, wall_s: float) -> dict:
    """The stored result: the demo's summary with what ran it and where."""
    return {"schema": SCHEMA, "version": 1, "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join(command), "wall_s": round(wall_s, 1), "machine": machine, "summary": summary}


def run(args) -> int:
    from bench.machine import machine_id, machine_info
    from earlap.atomic import atomic_write_text

    if not (args.duration > 0):
        raise UserError(f"--duration {args.duration}: must be a positive number of seconds")
    m = machine_info()
    out_dir = Path(args.out) if args.out else Path(__file__).resolve().parent / "results" / machine_id(m)
    with tempfile.TemporaryDirectory(prefix="edge-bench-demo-") as td:
        cmd = [sys.executable, "-m", "edge.demo", "--duration", f"{args.duration:g}", "--out", td]
        if args.mode:
            cmd += ["--mode", args.mode]
        shown = ["python", "-m", "edge.demo", "--duration", f"{args.duration:g}"] + (["--mode", args.mode] if args.mode else [])
        t0 = time.monotonic()
        proc = subprocess.run(cmd, check=False)
        wall = time.monotonic() - t0
        summary_path = Path(td) / "summary.json"
        if proc.returncode != 0 or not summary_path.is_file():
            raise UserError(f"the demo exited with status {proc.returncode} and wrote no summary; nothing was recorded "
                            "(run `python -m edge.demo` to see why)")
        summary = json.loads(summary_path.read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    dest = out_dir / "demo.json"
    atomic_write_text(dest, json.dumps(record(summary, shown, m, wall), indent=1, default=str) + "\n")
    print(f"recorded {dest}")
    return 0
