"""The link budget measured on the demo: bytes on the wire per window against S_b.

    python -m bench.linkbench [--budget 2000] [--window 60] [--duration 180] [--flush 30]

Runs ``edge receive`` (a separate process, the base) and ``edge run`` on the demo config
(edge/config/demo.yaml: the synthetic rig, the demo bundle) with the transport on, a link budget
of ``--budget`` bytes/s over ``--window`` s windows, and ``--flush`` s of delivery at the end,
each as a real process over TCP on localhost. Recorded: the robot's bytes sent (every message,
resends included) and the busiest window of its send log against the window's allowance; the
base's bytes received per minute of the run (from ``received.jsonl``); per object its latest
committed version, the version the base holds, its state in the outbox and its priority; whether
every object is at the base at its latest version or still pending. The result goes to
``bench/results/<machine-id>/link.json`` (atomically) and a summary to stdout.

Timing does not matter here (the figures are bytes), so the machine may be busy; the daemon runs
best-effort so that a loaded machine does not refuse its rate plan.
"""

from __future__ import annotations

import argparse
import json
import socket
import sqlite3
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import yaml

from earlap.atomic import atomic_write_text
from earlap.errors import UserError

__all__ = ["run", "main"]


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _edge() -> str:
    return str(Path(sys.executable).parent / "edge")


def _outbox_rows(db: Path) -> list[dict]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        rows = con.execute("SELECT object_id, version, state, priority FROM reports").fetchall()
    finally:
        con.close()
    return [{"object_id": o, "version": v, "state": s, "priority": p} for o, v, s, p in rows]


def run(budget: float, window: float, duration: float, flush: float, work: Path) -> dict:
    import edge

    if not budget > 0 or not window > 0 or not duration > 0 or flush < 0:
        raise UserError("--budget, --window and --duration must be > 0, --flush >= 0")
    demo = Path(edge.__file__).parent / "config" / "demo.yaml"
    cfg = yaml.safe_load(demo.read_text())
    port = _free_port()
    ep = f"tcp://127.0.0.1:{port}"
    cfg["mode"] = "best-effort"
    cfg["transport"] = {"enabled": True, "endpoint": ep, "budget_bytes_per_s": budget, "budget_window_s": window,
                        "flush_timeout_s": flush}
    work.mkdir(parents=True, exist_ok=True)
    conf = work / "daemon.yaml"
    conf.write_text(yaml.safe_dump(cfg, sort_keys=False))
    base, robot = work / "base", work / "robot"
    rx = subprocess.Popen([_edge(), "receive", "--bind", ep, "--out", str(base)], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    try:
        d = subprocess.run([_edge(), "run", "--config", str(conf), "--duration", str(duration), "--out", str(robot),
                            "--no-status", "--no-metrics"], capture_output=True, text=True)
        if d.returncode != 0:
            raise RuntimeError(f"edge run failed ({d.returncode}): {d.stderr[-3000:]}")
    finally:
        rx.terminate()
        rx_out, rx_err = rx.communicate(timeout=60)
    summary = json.loads((robot / "summary.json").read_text())
    link = summary["reports"]["link"]
    log = [json.loads(s) for s in (base / "received.jsonl").read_text().splitlines()] if (base / "received.jsonl").exists() else []
    t_first = min((e["time"] for e in log), default=0.0)
    per_minute: dict[int, int] = {}
    for e in log:  # minutes of the run counted from the first message that reached the base
        m = int((e["time"] - t_first) // 60)
        per_minute[m] = per_minute.get(m, 0) + int(e["bytes"])
    busiest_base, j, acc = 0, 0, 0
    for e in log:  # the base's own count: the most bytes it received in any window of the budget's length
        acc += int(e["bytes"])
        while log[j]["time"] <= e["time"] - window:
            acc -= int(log[j]["bytes"])
            j += 1
        busiest_base = max(busiest_base, acc)
    rows = _outbox_rows(robot / "outbox.db")
    latest: dict[str, dict] = {}
    for r in rows:
        if r["object_id"] not in latest or r["version"] > latest[r["object_id"]]["version"]:
            latest[r["object_id"]] = r
    at_base = {}
    for p in base.glob("*/*.json"):
        h = json.loads(p.read_text())
        at_base[h["object_id"]] = int(h["version"])
    objects = sorted(({"object_id": o, "latest_version": r["version"], "base_version": at_base.get(o),
                       "state": r["state"], "priority": round(float(r["priority"]), 4)} for o, r in latest.items()),
                     key=lambda x: -x["priority"])
    return {
        "schema": "earlap-link", "version": 1, "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "budget_bytes_per_s": budget, "budget_window_s": window, "duration_s": duration, "flush_timeout_s": flush,
        "window_allowance_bytes": link["window_allowance_bytes"],
        "robot": {"bytes_sent": link["bytes_sent"], "messages_sent": link["messages_sent"],
                  "busiest_window_bytes": link["busiest_window_bytes"],
                  "forwarder": summary["reports"]["forwarder"], "flushed": summary["reports"]["forwarder_flushed"],
                  "reports_committed": summary["reports"]["committed_this_run"],
                  "outbox": summary["reports"]["outbox"], "mode": summary.get("mode"), "rate_hz": summary.get("rate_hz")},
        "base": {"bytes_per_minute": [per_minute.get(m, 0) for m in range(max(per_minute) + 1)] if per_minute else [],
                 "busiest_window_bytes": busiest_base, "messages": len(log), "summary": json.loads(rx_out.strip().splitlines()[-1]) if rx_out.strip() else None},
        "objects": objects,
        "every_object_at_base_or_pending": all(o["base_version"] == o["latest_version"] or o["state"] == "pending"
                                               for o in objects),
        "objects_at_latest_version": sum(o["base_version"] == o["latest_version"] for o in objects),
        "objects_pending": sum(o["state"] == "pending" for o in objects),
    }


def main(argv=None) -> int:
    from bench.machine import machine_info

    p = argparse.ArgumentParser(prog="python -m bench.linkbench", description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", type=float, default=2000.0, help="link budget, bytes/s (default 2000)")
    p.add_argument("--window", type=float, default=60.0, help="budget window, s (default 60)")
    p.add_argument("--duration", type=float, default=180.0, help="daemon run, s (default 180)")
    p.add_argument("--flush", type=float, default=30.0, help="delivery at shutdown, s (default 30)")
    p.add_argument("--out", default=None, help="result JSON (default bench/results/<machine-id>/link.json)")
    a = p.parse_args(argv)
    info = machine_info()
    with tempfile.TemporaryDirectory(prefix="edge-link-") as tmp:
        res = run(a.budget, a.window, a.duration, a.flush, Path(tmp))
    res["command"] = "python -m bench.linkbench " + " ".join(argv if argv is not None else sys.argv[1:])
    res["machine"] = info
    out = Path(a.out) if a.out else Path(__file__).parent / "results" / info["machine_id"] / "link.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(res, indent=1) + "\n")
    r = res["robot"]
    print(f"budget {a.budget:.0f} B/s x {a.window:.0f} s = {res['window_allowance_bytes']:.0f} B per window; "
          f"busiest window {r['busiest_window_bytes']} B (at the base {res['base']['busiest_window_bytes']} B); sent {r['bytes_sent']} B in {r['messages_sent']} messages; "
          f"base per minute {res['base']['bytes_per_minute']}; objects {len(res['objects'])}: "
          f"{res['objects_at_latest_version']} at their latest version, {res['objects_pending']} pending")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from earlap.errors import run_cli

    sys.exit(run_cli(main))
