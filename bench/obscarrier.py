"""What carrying observations between the two computers costs, and what a burst loses:
``python -m bench.obscarrier [--burst N] [--hz HZ --seconds S] [--repeats R] [--out FILE]``.

For each carrier of ``split.transport`` (``zmq``: :mod:`edge.obswire`, ``ros2``: :mod:`edge.obsros2`,
both on this one machine, ROS 2 with localhost-only discovery and Fast DDS's default transports):
a mapper process (:class:`edge.mapper.Mapper` on the carrier's receiver, f3/f4 replaced by a
no-op, so only the carrier and the loss accounting run) and, in this process, the carrier's real
sender (:func:`edge.obswire.make_sender`) sending one observation (:func:`one_observation`; its
JPEG crop cut once, so the crop's encoding, the same for both carriers, is not in the figures)
with ``send_prepared``:

* **paced**: ``--hz`` observations per second for ``--seconds`` (the daemon sends a detection
  batch's observations at a time, a few tens to hundreds a second);
* **burst**: ``--burst`` observations back to back, as fast as the sender goes (more than
  ``split.depth`` (1000) in flight before the mapper acknowledges them: what keep-last does then).

Per run: the sender process's CPU per observation (``time.process_time`` around the sends, all
its threads: encoding the header JSON, the carrier's own threads (ZeroMQ's I/O thread, Fast DDS's
and the rclpy executor's), so at a paced rate it includes what those threads spend per second
whatever the rate), the wall time, what the mapper received, what it counted
as ``lost`` (gaps in the numbers, the shortfall against the end message) and the sender's
``dropped``. The machine is not reserved (the load average is recorded).
Writes ``bench/results/<machine id>/obscarrier.json`` (``--out`` to change).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _mapper_main(spec_json: str) -> int:
    """The mapper process: a Mapper on the carrier's receiver, nothing behind it."""
    from types import SimpleNamespace

    from edge.config import SplitSection
    from edge.mapper import Mapper
    from edge.obswire import make_receiver

    split = SplitSection.model_validate(json.loads(spec_json))
    receiver = make_receiver(split)
    pipe = SimpleNamespace(reconcile=lambda observed: None, commit=lambda outbox, force=False: [])
    m = Mapper(receiver, pipe, None, commit_interval_s=1e9)
    print("ready", flush=True)
    try:
        end = m.run(duration_s=600)
    finally:
        m.close()
    print(json.dumps({"end": end, **m.stats, **receiver.describe()}), flush=True)
    return 0


def one_observation():
    """One observation as the detector sends it: a 1280x800 frame of blurred noise (docs/pipeline.md
    sizes f4's crops on such frames), a 120x160 box, the crop cut by f4's own code
    (:func:`edge.comms.prepare_crop`, the default CommsConfig), every numeric field set."""
    import cv2
    import numpy as np

    from edge.comms import CommsConfig, prepare_crop
    from edge.observation import Observation

    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur(rng.integers(0, 256, (800, 1280, 3), dtype=np.uint8), (0, 0), 2.0)
    ray = np.array([0.1, -0.05, 0.99]) / np.linalg.norm([0.1, -0.05, 0.99])
    T = np.eye(4)
    T[:3, 3] = (3.25, -1.5, 0.4)
    obs = Observation(camera="front", stamp=1712345678.123456, label=2, confidence=0.8731, g_col=0.91, g_size=0.77,
                      range_m=6.42, range_spread_m=0.18, range_points=57,
                      box=np.array([600.5, 350.25, 720.75, 510.0], np.float32), ray_camera=ray, ray_base=ray[[2, 0, 1]],
                      ray_world=ray[[2, 0, 1]], T_world_base=T, T_base_camera=np.eye(4), image=img, seq=4242,
                      sharpness=123.4, brightness=97.5, size_range_m=6.1)
    comms = CommsConfig()
    return dataclasses.replace(obs, crop=prepare_crop(comms, obs), image=None), comms


def run_one(transport: str, kind: str, n: int, hz: float | None, obs, comms, k: int) -> dict:
    from edge.config import SplitSection
    from edge.obswire import encode_observation, make_sender

    domain = 10 + (os.getpid() + 37 * k) % 200
    split = SplitSection(transport=transport, endpoint=f"tcp://127.0.0.1:{_port()}",
                         topic=f"/earlap/bench_{os.getpid()}_{k}", domain_id=domain, end_timeout_s=60.0)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    mp = subprocess.Popen([sys.executable, "-m", "bench.obscarrier", "--mapper", split.model_dump_json()],
                          stdout=subprocess.PIPE, text=True, cwd=str(ROOT), env=env)
    try:
        assert mp.stdout.readline().strip() == "ready"
        sender = make_sender(split, comms)
        if transport == "ros2":  # discovery first: the paced run measures sending, not waiting for a match
            t_wait = time.monotonic() + 20
            while sender.pub.get_subscription_count() == 0 and time.monotonic() < t_wait:
                time.sleep(0.05)
        else:
            time.sleep(0.5)
        load0 = os.getloadavg()[0]
        period = 1.0 / hz if hz else 0.0
        c0, t0 = time.process_time(), time.monotonic()
        nxt = t0
        for _ in range(n):
            sender.send_prepared(obs)
            if period:
                nxt += period
                dt = nxt - time.monotonic()
                if dt > 0:
                    time.sleep(dt)
        cpu, wall = time.process_time() - c0, time.monotonic() - t0
        sender.close()
        out = json.loads(mp.stdout.readline())
        mp.wait(60)
    finally:
        if mp.poll() is None:
            mp.kill()
    s = sender.summary()
    return {"transport": transport, "run": kind, "observations": n, "hz_asked": hz,
            "header_bytes": len(encode_observation(obs, n=1)[1]), "jpeg_bytes": len(obs.crop.jpeg),
            "sender_cpu_us_per_observation": round(1e6 * cpu / n, 1), "wall_s": round(wall, 3),
            "sent": s["observations_sent"], "dropped_by_sender": s["observations_dropped"],
            "end_delivered": s.get("end_delivered"), "received": out["observations"], "lost_counted_by_mapper": out["lost"],
            "lost_reported_by_dds": out.get("lost_reported_by_dds"), "loadavg_1min_at_start": round(load0, 2)}


def _default_depth() -> int:
    from edge.config import SplitSection

    return SplitSection().depth


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.obscarrier", description=__doc__.splitlines()[0])
    ap.add_argument("--burst", type=int, default=3000, help="observations sent back to back (default 3000)")
    ap.add_argument("--hz", type=float, default=200.0, help="the paced run's rate (default 200 per second)")
    ap.add_argument("--seconds", type=float, default=5.0, help="the paced run's length (default 5)")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each kind per carrier (default 3)")
    ap.add_argument("--out", default=None, help="result file (default bench/results/<machine id>/obscarrier.json)")
    ap.add_argument("--mapper", default=None, help=argparse.SUPPRESS)  # the mapper process
    args = ap.parse_args(argv)
    if args.mapper:
        return _mapper_main(args.mapper)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)  # Fast DDS's defaults (the mapper inherits it)
    from bench.machine import describe, machine_info
    from edge.sources.ros2msg import import_rclpy

    import_rclpy("bench.obscarrier")
    info = machine_info()
    print(describe(info))
    obs, comms = one_observation()
    rows = []
    k = 0
    for _ in range(args.repeats):
        for transport in ("zmq", "ros2"):
            for kind, n, hz in (("paced", int(args.hz * args.seconds), args.hz), ("burst", args.burst, None)):
                k += 1
                row = run_one(transport, kind, n, hz, obs, comms, k)
                print(json.dumps(row), flush=True)
                rows.append(row)
    out = Path(args.out) if args.out else ROOT / "bench" / "results" / info["machine_id"] / "obscarrier.json"
    result = {
        "schema": "earlap-obscarrier", "version": 1,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m bench.obscarrier " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": info, "machine_shared": "not reserved: other processes ran beside it (loadavg per run)",
        "split_depth": _default_depth(), "fastdds_profile": "default transports", "runs": rows,
    }
    from earlap.atomic import atomic_write_json

    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
