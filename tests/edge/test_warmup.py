"""``edge warmup``: the kernels it compiles are the ones a run loads.

The property that matters: after ``edge warmup``, a new process that runs the daemon compiles
nothing (numba's compile events are counted in that process). And the command's own behaviour:
a fresh cache compiles, a warm one loads; bad groups and job counts are one line and exit 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from earlap.errors import UserError
from edge.cli import main as edge_main
from edge.warmup import GROUPS, all_groups, warm

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_kit import daemon_config, fixture_bundle, small_rig  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _py(code: str, env=None, timeout=900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, **(env or {})}, timeout=timeout)


def test_groups_are_the_runtime_then_the_simulator_longest_first():
    assert list(GROUPS) == ["lidar", "sharpness", "detector"]
    assert list(all_groups()) == ["sim", "lidar", "sharpness", "detector"]  # the simulator is installed here


def test_bad_groups_and_job_counts_are_one_line(capsys):
    with pytest.raises(UserError, match=r"unknown group\(s\) nope; the groups here are sim, lidar, sharpness, detector"):
        warm(["nope"])
    for jobs in (0, -1, 1.5):
        with pytest.raises(UserError, match="jobs must be a whole number"):
            warm(["detector"], jobs=jobs)
    assert edge_main(["warmup", "--group", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown group(s) nope" in err[0]
    assert edge_main(["warmup", "--jobs", "0", "--group", "detector"]) == 2


def test_a_fresh_cache_compiles_and_a_warm_one_loads(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    cmd = "from edge.cli import main; raise SystemExit(main(['warmup', '--group', 'detector', '--jobs', '2']))"
    first = _py(cmd, env)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "numba cache: " + str(tmp_path / "numba") in first.stdout
    assert "detector" in first.stdout and "compiled 3 function(s)" in first.stdout, first.stdout
    assert any((tmp_path / "numba").rglob("*.nbi"))  # numba's cache index files
    second = _py(cmd, env)
    assert second.returncode == 0 and "loaded from the cache" in second.stdout, second.stdout


def test_two_jobs_report_every_group(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    r = _py("""
        import json
        from edge.warmup import warm
        print(json.dumps(warm(['detector', 'sharpness'], jobs=2)))
    """, env)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert list(rep) == ["detector", "sharpness"]
    assert all(v["compiled"] > 0 and v["seconds"] > 0 for v in rep.values())


def test_after_warmup_a_daemon_run_compiles_nothing(tmp_path):
    """The suite's numba cache (warmed here if the background warm-up has not finished): a new
    process runs the daemon on the small synthetic rig, LiDAR range on, and counts numba compiles."""
    warmed = _py("from edge.cli import main; raise SystemExit(main(['warmup', '--jobs', '1']))")
    assert warmed.returncode == 0, warmed.stderr[-2000:]
    rig, bundle = small_rig(tmp_path), fixture_bundle(tmp_path)
    cfg = daemon_config(tmp_path, rig, bundle, tmp_path / "cache", rate={"hz": 1.0, "extra": {"enabled": False}})
    r = _py(f"""
        import json
        import numba.core.event as ev
        compiled = []
        class L(ev.Listener):
            def on_start(self, event):
                compiled.append(str((event.data or {{}}).get("dispatcher", "")))
            def on_end(self, event):
                pass
        if __name__ == "__main__":
            ev.register("numba:compile", L())
            from edge.config import load_config
            from edge.daemon import Daemon
            from pathlib import Path
            cfg_path = Path({str(cfg)!r})
            dm = Daemon(load_config(cfg_path), cfg_path.parent, Path({str(tmp_path / 'out')!r}), duration_s=2.0,
                        config_path=str(cfg_path), progress=False, install_signals=False)
            dm.open()
            dm.plan(echo=lambda line: None)
            s = dm.run()
            print(json.dumps({{"compiled": compiled, "inferred": s["stages"]["frames_inferred"],
                               "ranged": s["stages"]["f3_observations"]}}))
    """)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["inferred"] > 0 and got["ranged"] > 0  # the run did use every kernel group
    assert got["compiled"] == [], got["compiled"]
