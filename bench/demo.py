"""``edge-bench demo``: run the daemon demo (what ``make demo`` runs) and keep its summary as a
result of this machine, for the README's demo table.

    edge-bench demo [--duration 60] [--mode strict|best-effort] [--out DIR]

It runs ``python -m edge.demo --duration S`` in a child process (exactly the demo, its own
process, its own threads), reads the ``summary.json`` it wrote and stores it, with the command and
the machine (:mod:`bench.machine`), as ``bench/results/<machine-id>/demo.json`` (atomically; a
failed demo writes nothing). ``edge-bench readme`` renders every machine's ``demo.json`` into the
README's demo block. The library call is ``run(DemoOptions(duration=..., mode=..., out=...))``
(:mod:`bench.options`).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from bench.options import DemoOptions
from earlap.errors import UserError

SCHEMA = "earlap-demo-result"


def record(summary: dict, command: list[str], machine: dict, wall_s: float) -> dict:
    """The stored result: the demo's summary with what ran it and where."""
    return {"schema": SCHEMA, "version": 1, "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join(command), "wall_s": round(wall_s, 1), "machine": machine, "summary": summary}


def run(opts: DemoOptions) -> int:
    """Run the demo as ``opts`` asks and record its summary (nothing when the demo fails)."""
    from bench.machine import machine_id, machine_info
    from earlap.atomic import atomic_write_text

    m = machine_info()
    out_dir = opts.out or Path(__file__).resolve().parent / "results" / machine_id(m)
    with tempfile.TemporaryDirectory(prefix="edge-bench-demo-") as td:
        demo = ["--duration", f"{opts.duration:g}"] + (["--mode", opts.mode] if opts.mode else [])
        cmd = [sys.executable, "-m", "edge.demo", *demo, "--out", td]
        shown = ["python", "-m", "edge.demo", *demo]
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
