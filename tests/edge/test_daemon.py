"""The daemon end to end: short runs on the small synthetic rig with a fixture bundle.

What is asserted is behaviour (a summary with sane, consistent values; counted faults; one-line
errors before anything starts; graceful stop; durable outbox), never wall time: the rate bar is
shown by recorded runs (docs/daemon.md), not by these tests.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from earlap.errors import UserError
from edge.config import load_config
from edge.daemon import Daemon
from edge.intake import ScanBuffer
from edge.logutil import JsonFormatter
from edge.runreport import format_summary
from edge.sources.base import Scan

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_kit import daemon_config, fixture_bundle, small_rig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
EDGE = [sys.executable, "-m", "edge.cli"] if (ROOT / "edge" / "__main__.py").exists() else [str(Path(sys.executable).parent / "edge")]
CAMS = ["front", "front_left", "rear_left", "rear_right", "front_right"]


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    d = tmp_path_factory.mktemp("daemon")
    rig = small_rig(d)
    bundle = fixture_bundle(d)
    cache = d / "cache"
    return d, rig, bundle, cache


def make(kit, tmp_path, **over) -> Path:
    d, rig, bundle, cache = kit
    rig = over.pop("rig", rig)
    bundle = over.pop("bundle", bundle)
    return daemon_config(tmp_path, rig, bundle, cache, **over)


def run_daemon(cfg_path: Path, out: Path, duration=3.0, **kw) -> dict:
    cfg = load_config(cfg_path)
    dm = Daemon(cfg, cfg_path.parent, out, duration_s=duration, config_path=str(cfg_path), progress=False,
                install_signals=False, **kw)
    dm.open()
    dm.plan(echo=lambda line: None)
    return dm.run()



def clean(errors: dict) -> bool:
    """No error counted, but for frames still in flight when the run stopped (their sweep or pose
    will not come: ``*_at_stop``, the stop and not a fault; how many depends on the machine's speed)."""
    return {k: v for k, v in errors.items() if not k.endswith("_at_stop")} == {}

# --------------------------------------------------------------------------------------------- units


def test_scan_buffer_nearest():
    b = ScanBuffer(3)
    for t in (0.0, 0.1, 0.2, 0.3):
        b.add(Scan(t, 0, np.zeros((1, 3), np.float32)))
    assert len(b) == 3  # bounded
    assert b.nearest(0.26, 0.1).stamp == 0.3
    assert b.nearest(0.14, 0.1).stamp == 0.1
    assert b.nearest(0.0, 0.05) is None  # 0.0 was dropped; 0.1 is too far
    assert b.nearest(0.9, 0.1) is None


def test_scan_buffer_knows_whether_a_scan_may_still_come():
    """Decided by what the LiDAR stream did (arrival order, an injected clock), not by how fast a
    thread ran: a machine of any speed gets the same answers."""
    t = [0.0]
    b = ScanBuffer(4, stall_s=1.0, clock=lambda: t[0])
    assert not b.may_still_come(1.0, 0.05)  # no LiDAR stream: nothing to wait for
    b.started()
    t[0] = 0.9
    assert b.may_still_come(1.0, 0.05)  # started, silent for 0.9 s: its first sweep may still come
    t[0] = 1.01
    assert not b.may_still_come(1.0, 0.05)  # silent for the stall time: a dropout
    b.add(Scan(0.9, 0, np.zeros((1, 3), np.float32)))
    assert b.may_still_come(1.0, 0.05)  # delivering again; the sweep of 1.0 is not there yet
    assert b.nearest(1.0, 0.05, wait_s=0.0) is None  # wait_s 0: never waits
    b.add(Scan(1.2, 1, np.zeros((1, 3), np.float32)))
    assert not b.may_still_come(1.0, 0.05)  # a newer sweep came: none can match 1.0 any more
    assert b.may_still_come(1.3, 0.05)
    b.ended()
    assert not b.may_still_come(1.3, 0.05)
    b.started()
    b.close()
    assert not b.may_still_come(1.3, 0.05)


def test_scan_buffer_waits_for_a_scan_still_to_come():
    b = ScanBuffer(4, stall_s=60.0)
    b.started()
    b.add(Scan(0.9, 0, np.zeros((1, 3), np.float32)))
    late = threading.Timer(0.05, lambda: b.add(Scan(1.0, 1, np.zeros((1, 3), np.float32))))
    late.start()
    got = b.nearest(1.0, 0.05, wait_s=30.0)  # the frame came before its scan: wait for it
    assert got is not None and got.stamp == 1.0
    # a scan newer than stamp + max_age already came: nothing can match any more
    assert b.nearest(0.5, 0.05, wait_s=30.0) is None
    # close() wakes a waiter for good
    out = []
    waiter = threading.Thread(target=lambda: out.append(b.nearest(3.0, 0.05, wait_s=60.0)))
    waiter.start()
    b.close()
    waiter.join(timeout=30.0)
    assert not waiter.is_alive() and out == [None]


def test_json_log_lines():
    rec = logging.LogRecord("edge.x", logging.WARNING, "f.py", 1, "camera %s stalled", ("front",), None)
    rec.camera = "front"
    d = json.loads(JsonFormatter().format(rec))
    assert d["level"] == "warning" and d["msg"] == "camera front stalled" and d["camera"] == "front" and d["ts"].endswith("+00:00")


# --------------------------------------------------------------------------------------------- runs


def test_short_run_writes_a_sane_summary(kit, tmp_path):
    out = tmp_path / "out"
    # 1 Hz: a budget of 170 ms per run of the fixture graph (a few ms when the machine is free), so
    # the plan is feasible however busy the machine running the suite is
    s = run_daemon(make(kit, tmp_path, rate={"hz": 1.0, "extra": {"enabled": False}}), out, duration=3.0)

    def refuse(name):  # NaN / Infinity are not JSON
        raise AssertionError(f"{name} in summary.json")

    on_disk = json.loads((out / "summary.json").read_text(), parse_constant=refuse)
    assert on_disk["schema"] == "earlap-run-summary" and on_disk["cameras"].keys() == set(CAMS)
    assert s["guarantee"] is True and s["plan"]["feasible"] and s["mode"] == "strict"
    assert s["bar"] == {"min_rate_hz": 1.0, "max_gap_ms": 1100.0}  # 1/hz + 10 %
    for c in CAMS:
        m = s["cameras"][c]
        assert m["inferences"] >= 2 and m["frames_received"] >= m["inferences"]
        assert m["extra_inferences"] == 0 and m["frames_bad"] == 0 and m["state"] == "active"
        assert m["achieved_hz"] > 0 and m["max_gap_ms"] > 0
        assert m["window"]["taken"] == m["inferences"]  # every inference took the window's best frame
    lat = s["latency_ms"]["frame_to_detection"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"] and lat["n"] == sum(m["inferences"] for m in s["cameras"].values())
    st = s["stages"]
    # the fixture graph finds 2 boxes in every frame; colour filter off: f2 keeps them all
    assert st["f1_detections"] == 2 * st["frames_inferred"] == st["f2_kept"]
    assert 0 < st["f3_observations"] <= st["f2_kept"] and st["f3_objects"] >= 1
    assert s["reports"]["committed_this_run"] == st["f4_reports"]
    assert s["reports"]["outbox"].get("pending", 0) + s["reports"]["outbox"].get("superseded", 0) == st["f4_reports"]
    gt = s["ground_truth"]
    assert gt is not None and gt["artifacts"] == 4 and set(gt["false_positives_by_stage"]) == {"f1", "f2", "f3", "f4"}
    cpu = s["cpu"]
    assert 0 < cpu["process_cpu_s"] and cpu["onnx_inference_pct"] > 0 and cpu["runtime_pct"] > 0
    assert all(v >= 0 for v in cpu["percent_of_one_core"].values())
    assert sum(cpu["percent_of_one_core"].values()) <= 100 * cpu["cores_used"] + 5
    assert s["memory"]["rss_bytes"] > 0 and s["memory"]["synthetic_cache_bytes"] > 0
    assert clean(s["errors"]) and s["stuck_streams"] == []
    for w in s["waits"].values():  # for a pose or a sweep still to come: counted, and each bounded by its cap
        assert 0 <= w["came"] <= w["n"] and (w["n"] == 0 or 0 <= w["max_ms"] <= 1e3 * 2.0 + 500)
    text = format_summary(s)
    assert "front" in text and "stages: f1" in text
    # the outbox is a valid SQLite database with what the summary says
    with sqlite3.connect(out / "outbox.db") as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert db.execute("select count(*) from reports").fetchone()[0] == st["f4_reports"]
    assert (out / "outbox.db.jsonl").read_text().count("\n") == st["f4_reports"]


def test_faults_are_counted_and_the_loop_lives(kit, tmp_path):
    src = {
        "kind": "synthetic", "seed": 3, "route": {"length_m": 4.0, "duration_s": 6.0, "turn_deg_s": 180.0},
        "world": {"n_artifacts": 4, "n_distractors": 2}, "cache_dir": str(kit[3]), "workers": 1,
        "faults": [
            {"target": "rear_left", "kind": "corrupt", "start_s": 0.3, "end_s": 1.5, "fraction": 0.5},
            {"target": "front", "kind": "raise", "start_s": 0.8},
            {"target": "front_left", "kind": "block", "start_s": 1.0, "end_s": 2.0},
            {"target": "front_right", "kind": "block", "start_s": 2.5, "end_s": 8.0},
            {"target": "lidar", "kind": "nan_points", "start_s": 0.2, "end_s": 2.5, "fraction": 0.05},
            {"target": "lidar", "kind": "dropout", "start_s": 2.5, "end_s": 3.5},
        ],
    }
    out = tmp_path / "out"
    t0 = time.monotonic()
    s = run_daemon(make(kit, tmp_path, sources=[src]), out, duration=3.5)
    assert time.monotonic() - t0 < 60  # the blocked stream did not hang the shutdown
    e = s["errors"]
    assert e.get("bad_frame:rear_left", 0) > 3 and s["cameras"]["rear_left"]["frames_bad"] == e["bad_frame:rear_left"]
    assert set(s["cameras"]["rear_left"]["bad_reasons"]) <= {"shape", "dtype", "none", "stamp", "chroma"}
    assert e.get("stream_error:front") == 1 and s["streams"]["front"]["restarts"] == 1
    assert e.get("nan_points", 0) > 0
    fl = s["cameras"]["front_left"]
    # blocked 1 s, came back: its first frame waits for its slot (at most one scheduled period)
    # and its inference; the rest of the bound is slack for a loaded 2-vCPU machine, where this,
    # the heaviest daemon test, shares the cores with corrupt frames, a restart and a blocked driver
    bound_ms = 2 * s["plan"]["sched_period_ms"] + 500
    assert fl["stalls"] >= 1 and len(fl["rejoin_ms"]) >= 1 and fl["rejoin_ms"][0] <= bound_ms, (fl["rejoin_ms"], bound_ms)
    assert s["stuck_streams"] == ["front_right"] and e.get("stuck_streams") == 1
    for c in CAMS:  # nobody died of it
        assert s["cameras"][c]["inferences"] >= 2
    assert s["cameras"]["rear_left"]["inferences"] >= 5
    assert (out / "summary.json").is_file()


def test_best_effort_runs_an_infeasible_plan_and_says_so(kit, tmp_path):
    cfg = make(kit, tmp_path, rate={"hz": 5.0, "overhead_ms": 60.0, "extra": {"enabled": False}}, mode="best-effort")
    s = run_daemon(cfg, tmp_path / "out", duration=2.5)
    assert s["guarantee"] is False and s["guarantee_held"] is False and s["plan"]["feasible"] is False
    assert s["plan"]["advice"] and s["mode"] == "best-effort"
    counts = [s["cameras"][c]["inferences"] for c in CAMS]
    assert min(counts) >= 1 and max(counts) - min(counts) <= 2  # equal shares


def test_metrics_and_health_over_http(kit, tmp_path):
    cfg = load_config(make(kit, tmp_path))
    # a long run, stopped once the checks are done: on a slow or loaded machine a short one could
    # end (and take its server with it) before the first request, or be asked before any camera
    # delivered; the test waits for what it asks about, not for a fixed time
    dm = Daemon(cfg, tmp_path, tmp_path / "out", duration_s=60.0, progress=False, install_signals=False)
    dm.open()
    dm.plan(echo=lambda line: None)
    url = dm.metrics.url
    assert url.startswith("http://127.0.0.1:")  # localhost by default
    res = {}
    t = threading.Thread(target=lambda: res.setdefault("s", dm.run()))
    t.start()
    try:
        assert _wait_for(lambda: (c := dm.snapshot().get("cameras")) and all(v["active"] and v["inferences"] for v in c.values()),
                         timeout=45)
        health = json.loads(urllib.request.urlopen(url + "/health", timeout=5).read())
        text = urllib.request.urlopen(url + "/metrics", timeout=5).read().decode()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "/nope", timeout=5)
    finally:
        dm.stop_event.set()
        t.join(timeout=60)
    assert health["status"] in ("ok", "degraded") and set(health["cameras"]) == set(CAMS)
    assert health["guarantee"] is True
    assert 'earlap_camera_inferences_total{camera="front"}' in text
    assert "earlap_camera_rate_hz" in text and "earlap_stage_detections_total" in text
    assert res["s"]["duration_s"] > 0


# --------------------------------------------------------------------------------------------- the command


def cli(args, cwd=None):
    from edge.cli import main

    return main(args)


@pytest.mark.parametrize("case", ["config", "rig", "bundle_hash", "bundle_missing", "source", "folder", "duration", "camera"])
def test_bad_input_is_one_line_and_nothing_starts(kit, tmp_path, capsys, case):
    d, rig, bundle, cache = kit
    out = tmp_path / "out"
    args = []
    if case == "config":
        cfg = make(kit, tmp_path, rate={"hz": 2, "margn": 0.1})
        words = "key rate.margn: unknown key"
    elif case == "rig":
        cfg = make(kit, tmp_path, rig=str(tmp_path / "no_rig.yaml"))
        words = "no_rig.yaml"
    elif case == "bundle_hash":
        bad = fixture_bundle(tmp_path, name="tampered")
        with open(bad / "fp32.onnx", "ab") as f:
            f.write(b"\0")
        cfg = make(kit, tmp_path, bundle=str(bad))
        words = "sha256"
    elif case == "bundle_missing":
        cfg = make(kit, tmp_path, bundle=str(tmp_path / "nothing"))
        words = "does not exist"
    elif case == "source":
        cfg = make(kit, tmp_path, sources=[{"kind": "synthetic", "cameras": ["nose"], "cache_dir": str(cache)}])
        words = "not in the rig"
    elif case == "folder":
        cfg = make(kit, tmp_path, sources=[{"kind": "folder", "camera": "front", "path": str(tmp_path / "none")}])
        words = "is not a folder"
    elif case == "duration":
        cfg = make(kit, tmp_path)
        args = ["--duration", "-1"]
        words = "--duration"
    else:
        cfg = make(kit, tmp_path, cameras=["front", "tail"])
        words = "not in the rig"
    rc = cli(["run", "--config", str(cfg), "--out", str(out), "--no-status"] + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    errors = [line for line in err if re.match(r"^\S+: error: ", line)]
    assert len(errors) == 1, err
    line = errors[0]
    assert words in line, line
    assert not (out / "summary.json").exists() and not (out / "outbox.db").exists()


def test_strict_mode_refuses_an_infeasible_plan_with_the_options(kit, tmp_path, capsys):
    cfg = make(kit, tmp_path, rate={"hz": 5.0, "overhead_ms": 60.0})
    out = tmp_path / "out"
    rc = cli(["run", "--config", str(cfg), "--out", str(out), "--no-status"])
    err = capsys.readouterr().err
    assert rc == 2
    line = next(x for x in err.splitlines() if re.match(r"^\S+: error: ", x))
    assert "strict mode: the rate plan is infeasible" in line
    for opt in ("smaller model", "fewer cameras", "lower rate", "best-effort"):  # the advice's wording: test_scheduler
        assert opt in line
    assert "INFEASIBLE" in err  # the analysis was printed first
    assert not (out / "summary.json").exists() and not (out / "outbox.db").exists()


def test_demo_falls_back_to_best_effort_only_when_no_mode_was_asked(kit, tmp_path, capsys):
    from edge.demo import main as demo

    cfg = make(kit, tmp_path, rate={"hz": 5.0, "overhead_ms": 60.0})  # infeasible on any machine
    strict_out = tmp_path / "strict"
    assert demo(["--config", str(cfg), "--out", str(strict_out), "--duration", "1", "--mode", "strict"]) == 2
    assert "strict mode: the rate plan is infeasible" in capsys.readouterr().err
    assert not (strict_out / "summary.json").exists()
    out = tmp_path / "out"
    assert demo(["--config", str(cfg), "--out", str(out), "--duration", "2"]) == 0
    err = capsys.readouterr().err
    assert "runs in best-effort mode instead" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "best-effort" and s["guarantee"] is False


def test_edge_plan_command(kit, tmp_path, capsys):
    ok = make(kit, tmp_path)
    assert cli(["plan", "--config", str(ok)]) == 0
    text = capsys.readouterr().out
    assert "round_robin" in text and "batch" in text and "guarantee: true" in text and "cameras 5, rate 2 Hz" in text
    assert cli(["plan", "--config", str(ok), "--cameras", "2", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["cameras"] == 2 and d["feasible"] is True and set(d["options"]) == {"round_robin", "batch"}
    bad = tmp_path / "bad"
    bad.mkdir()
    assert cli(["plan", "--config", str(make(kit, bad, rate={"hz": 5.0, "overhead_ms": 60.0}))]) == 1
    assert "INFEASIBLE" in capsys.readouterr().out


def _wait_for(pred, timeout=60.0, step=0.1):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(step)
    return False


def _reports(db: Path) -> int:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as c:
            return c.execute("select count(*) from reports").fetchone()[0]
    except sqlite3.Error:
        return 0


def test_sigterm_stops_gracefully_and_kill_9_loses_no_report(kit, tmp_path):
    cfg = make(kit, tmp_path, logging={"format": "json", "file": "daemon.log"})
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = EDGE + ["run", "--config", str(cfg), "--out", str(out), "--no-status"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path)
    try:
        assert _wait_for(lambda: _reports(out / "outbox.db") >= 2, timeout=90), p.stderr.read1().decode() if p.poll() else ""
        p.send_signal(signal.SIGTERM)
        so, se = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, se.decode()[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["stopped_by"] == "SIGTERM" and "summary:" in so.decode()
    n1 = _reports(out / "outbox.db")
    assert n1 == s["stages"]["f4_reports"] >= 2  # the shutdown flushed the last poll into the outbox
    for line in (out / "daemon.log").read_text().splitlines():
        assert {"ts", "level", "logger", "msg"} <= set(json.loads(line))  # structured logs
    # restart on the same outbox, then kill -9 once more reports are committed
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path)
    try:
        assert _wait_for(lambda: _reports(out / "outbox.db") >= n1 + 2, timeout=90)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    with sqlite3.connect(out / "outbox.db") as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        n2 = db.execute("select count(*) from reports").fetchone()[0]
        headers = [json.loads(h) for (h,) in db.execute("select header from reports")]
    assert n2 >= n1 + 2 and all(h["schema"] == "earlap-report" for h in headers)
    assert len({(h["object_id"], h["version"]) for h in headers}) == n2  # two runs, distinct object ids


def test_a_run_that_gets_slower_steps_down_the_ladder_and_says_so(kit, tmp_path):
    """The wiring of edge.governor (its rule is tests/edge/test_governor.py): the lower rung is
    opened at the plan, the detector is swapped on the inference thread, the summary says when and
    to what. The allowed run time is set below any run after the plan, so every block is slow."""
    d, rig, _, cache = kit
    bundle = fixture_bundle(tmp_path, ladder=[(160, 96)], name="ladder")
    # 1 Hz: a strict plan the fixture graph fits however busy the machine (as the summary test)
    cfg_path = make(kit, tmp_path, bundle=bundle, rate={"hz": 1.0, "extra": {"enabled": False}, "step_down_window": 5,
                                                        "step_down_strikes": 1})
    cfg = load_config(cfg_path)
    lines = []
    dm = Daemon(cfg, cfg_path.parent, tmp_path / "out", duration_s=3.0, config_path=str(cfg_path), progress=False,
                install_signals=False)
    dm.open()
    dm.plan(echo=lines.append)
    assert dm.ladder["chosen"] == "320x192" and list(dm.fallbacks) == ["320x192", "160x96"]
    assert any(line.startswith("step-down: ") and "160x96 (fp32_160x96)" in line for line in lines)
    assert dm.ladder["intake_load"]["cameras"] == len(CAMS)  # the plan was measured under the intake's load
    dm.governor.allowed_s = 1e-6
    s = dm.run()
    sd = s["step_down"]
    assert sd["running"] == "160x96" and len(sd["steps"]) == 1  # and from the lowest rung, nowhere to go
    st = sd["steps"][0]
    assert (st["from"], st["to"], st["graph"], st["map50"]) == ("320x192", "160x96", "fp32_160x96", 0.49)
    assert st["run"] == 5 and st["p95_ms"] > st["allowed_ms"]
    assert s["detector"]["graph_key"] == "fp32_160x96"  # the detector that ran at the end
    # the smaller graph's boxes are mapped back to the frame: the pipeline kept working after the swap
    assert s["stages"]["f1_detections"] == 2 * s["stages"]["frames_inferred"] and clean(s["errors"])
    assert "stepped down at t=" in format_summary(s)


def test_the_batch_plan_runs_a_batch_graph_when_the_bundle_has_one(kit, tmp_path):
    """edge-export build --graph-batch 5 graphs: the batch plan is measured on, and runs, the
    batch-5 graph (one run per period); extra slots and round robin keep the batch-1 graph."""
    bundle = fixture_bundle(tmp_path, batches=(5,), name="batched")
    lines = []
    cfg_path = make(kit, tmp_path, bundle=bundle, rate={"hz": 1.0, "plan": "batch", "extra": {"enabled": False}})
    cfg = load_config(cfg_path)
    dm = Daemon(cfg, cfg_path.parent, tmp_path / "out", duration_s=3.0, config_path=str(cfg_path), progress=False,
                install_signals=False)
    dm.open()
    dm.plan(echo=lines.append)
    assert dm.analysis.chosen == "batch" and dm.batch_detector.batch == 5 and dm.detector.batch == 1
    assert dm.ladder["batch_graph"] == "fp32_b5" and dm.ladder["rungs"][0]["batch_graph"] == "fp32_b5"
    assert any("batch plan on its batch-5 graph fp32_b5" in line for line in lines)
    assert dm.governor is None  # no rung below to step to
    s = dm.run()
    assert s["batch_detector"]["graph_key"] == "fp32_b5" and s["detector"]["graph_key"] == "fp32"
    st = s["stages"]
    # one batch-5 run per period infers all five cameras: the same detections per frame as batch 1
    assert st["frames_inferred"] > 0 and st["f1_detections"] == 2 * st["frames_inferred"]
    assert all(m["inferences"] >= 1 for m in s["cameras"].values()) and clean(s["errors"])


def test_a_batch_plan_that_gets_slower_steps_both_graphs_down(kit, tmp_path):
    """A batch plan on a ladder with batch-5 graphs at every rung: the governor watches the batch
    runs against the batch plan's allowed time and steps the batch-5 graph and the batch-1 graph
    (extra slots) down together."""
    bundle = fixture_bundle(tmp_path, ladder=[(160, 96)], batches=(5,), name="batched-ladder")
    lines = []
    cfg_path = make(kit, tmp_path, bundle=bundle, rate={"hz": 1.0, "plan": "batch", "extra": {"enabled": False},
                                                        "step_down_window": 5, "step_down_strikes": 1})
    dm = Daemon(load_config(cfg_path), cfg_path.parent, tmp_path / "out", duration_s=7.0, config_path=str(cfg_path),
                progress=False, install_signals=False)
    dm.open()
    dm.plan(echo=lines.append)
    assert dm.analysis.chosen == "batch" and dm.batch_detector.graph_key == "fp32_b5"
    assert list(dm.fallbacks) == list(dm.batch_fallbacks) == ["320x192", "160x96"]
    assert dm.batch_fallbacks["160x96"].graph_key == "fp32_160x96_b5" and dm.fallbacks["160x96"].graph_key == "fp32_160x96"
    assert any(line.startswith("step-down: if a block of 5 batches") and "160x96 (fp32_160x96 + fp32_160x96_b5)" in line
               for line in lines), lines
    plan = dm.analysis.plan
    assert dm.governor.allowed_s == pytest.approx(plan.budget_s / plan.runs_per_period - plan.overhead_s)
    dm.governor.allowed_s = 1e-6  # every block is slow: a step after the first 5 batch runs
    s = dm.run()
    st = s["step_down"]["steps"]
    assert len(st) == 1 and st[0]["run"] == 5 and (st[0]["to"], st[0]["graph"], st[0]["batch_graph"]) == (
        "160x96", "fp32_160x96", "fp32_160x96_b5")
    assert s["batch_detector"]["graph_key"] == "fp32_160x96_b5" and s["detector"]["graph_key"] == "fp32_160x96"
    assert s["stages"]["f1_detections"] == 2 * s["stages"]["frames_inferred"] and clean(s["errors"])
    assert "+ fp32_160x96_b5" in format_summary(s)


def test_a_batch_plan_is_not_stepped_to_a_rung_without_batch_graphs(kit, tmp_path):
    from edge.bundle import write_bundle_json

    bundle = fixture_bundle(tmp_path, ladder=[(160, 96)], batches=(5,), name="batched-top-only")
    info = json.loads((bundle / "bundle.json").read_text())
    del info["graphs"]["fp32_160x96_b5"]
    (bundle / "fp32_160x96_b5.onnx").unlink()
    write_bundle_json(bundle, info)
    lines = []
    cfg_path = make(kit, tmp_path, bundle=bundle, rate={"hz": 1.0, "plan": "batch", "extra": {"enabled": False}})
    dm = Daemon(load_config(cfg_path), cfg_path.parent, tmp_path / "out", duration_s=1.0, config_path=str(cfg_path),
                progress=False, install_signals=False)
    dm.open()
    try:
        dm.plan(echo=lines.append)
        assert dm.analysis.chosen == "batch" and list(dm.fallbacks) == ["320x192"]
        assert dm.governor is not None and dm.governor.rungs == ["320x192"]  # watched: says so when too slow
        assert any("no rung below 320x192 can run this plan (its batch-5 graphs are missing)" in line for line in lines)
    finally:
        dm.close()


def test_round_robin_closes_the_batch_graph(kit, tmp_path):
    bundle = fixture_bundle(tmp_path, batches=(5,), name="batched-rr")
    cfg_path = make(kit, tmp_path, bundle=bundle, rate={"hz": 1.0, "plan": "round_robin"})
    dm = Daemon(load_config(cfg_path), cfg_path.parent, tmp_path / "out", duration_s=1.0, config_path=str(cfg_path),
                progress=False, install_signals=False)
    dm.open()
    try:
        dm.plan(echo=lambda line: None)
        assert dm.analysis.chosen == "round_robin" and dm.batch_detector is None and dm.ladder["batch_graph"] is None
        assert dm.ladder["rungs"][0]["batch_graph"] == "fp32_b5"  # measured, then closed
    finally:
        dm.close()
