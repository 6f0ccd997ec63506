"""The robot install, as a robot gets it: the wheel built from this tree, installed (not editable)
into a fresh virtual environment without extras. It must carry no simulator, pull no torch, import
no models/export/bench/sim module, and run `edge plan` and a short `edge run` on the packaged demo
bundle and rig with a real (folder) camera source; a config that asks for the synthetic source gets
one line saying what to install.

Slow (a fresh venv: ~40 s of pip from the package cache, plus numba compiling the hot path once)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FRAMES = ROOT / "tests" / "fixtures" / "heldout"
WORKSTATION = ("torch", "torch_pruning", "models", "export", "bench", "sim", "onnx")

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("robot")
    wheels = tmp / "wheels"
    build_dir_was_there = (ROOT / "build").exists()
    try:
        subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", str(ROOT),
                        "-w", str(wheels)], check=True, cwd=tmp)
    finally:
        if not build_dir_was_there:  # setuptools builds in the source tree: leave it as it was
            shutil.rmtree(ROOT / "build", ignore_errors=True)
    (wheel,) = wheels.glob("earlap_edge-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(env_dir)
    py = env_dir / "bin" / "python"
    # --no-compile: no bytecode for the dependencies' sources (a third of the install's time here)
    r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-compile", str(wheel)], capture_output=True,
                       text=True, cwd=tmp)
    assert r.returncode == 0, r.stderr[-3000:]
    return {"wheel": wheel, "py": py, "bin": env_dir / "bin", "tmp": tmp}


def run(robot, *args, timeout=600):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["EARLAP_CACHE"] = str(robot["tmp"] / "cache")
    return subprocess.run([str(robot["bin"] / args[0]), *args[1:]], capture_output=True, text=True, timeout=timeout,
                          cwd=robot["tmp"], env=env)


def test_the_wheel_carries_no_simulator_and_requires_no_torch(robot):
    with zipfile.ZipFile(robot["wheel"]) as z:
        names = z.namelist()
        meta = next(z.read(n).decode() for n in names if n.endswith(".dist-info/METADATA"))
    tops = {n.split("/")[0] for n in names}
    assert "sim" not in tops and not any(n.startswith("edge/sim/") for n in names), sorted(tops)
    assert "edge/bundles/demo/bundle.json" in names and "calib/rigs/d455x5.yaml" in names
    required = [line for line in meta.splitlines() if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert required and not any(w in line.lower() for line in required for w in ("torch", "onnx>=", "matplotlib"))


def test_the_runtime_imports_nothing_of_the_workstation(robot):
    code = (
        "import importlib, pkgutil, sys\n"
        "import calib, earlap, edge\n"
        "for pkg in (earlap, edge, calib):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        f"bad = sorted(n for n in sys.modules if n.split('.')[0] in {WORKSTATION!r})\n"
        "assert not bad, bad\n"
        "try:\n"
        "    import sim\n"
        "except ImportError:\n"
        "    print('no simulator')\n"
    )
    r = subprocess.run([str(robot["py"]), "-c", code], capture_output=True, text=True, cwd=robot["tmp"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "no simulator"


def _config(robot, sources: list[dict]) -> Path:
    # camera only (no LiDAR source): range off, which also spares the fresh install numba's ~40 s
    # first compile of the LiDAR kernels (measured here; the in-tree tests run them). One graph of
    # the packaged bundle pinned (the fp32 one of its smallest rung in every ladder so far): the
    # ladder's measurement of the large rungs is the in-tree tests' (tests/edge/test_daemon.py),
    # here it would only cost the suite time
    cfg = {"version": 1, "robot_id": "r1", "rig": "pkg:calib/rigs/d455x5.yaml", "bundle": "pkg:edge/bundles/demo",
           "mode": "best-effort", "cameras": ["front"], "rate": {"hz": 5.0}, "sources": sources,
           "detector": {"graph": "reference_640x384"},
           "filters": {"range": {"enabled": False}}, "metrics": {"enabled": False}, "transport": {"enabled": False}}
    p = robot["tmp"] / f"cfg-{len(list(robot['tmp'].glob('cfg-*.yaml')))}.yaml"
    p.write_text(json.dumps(cfg))  # JSON is YAML
    return p


def test_edge_plan_and_run_on_the_packaged_bundle_with_a_camera_folder(robot):
    cfg = _config(robot, [{"kind": "folder", "camera": "front", "path": str(FRAMES), "pattern": "*.jpg",
                           "stamp_from": "rate", "rate_hz": 10.0, "loop": True}])
    plan = run(robot, "edge", "plan", "--config", str(cfg))
    assert plan.returncode in (0, 1), plan.stderr[-3000:]  # 1: infeasible (best effort would still run it)
    assert "chosen" in plan.stdout or "closest" in plan.stdout, plan.stdout
    out = robot["tmp"] / "out"
    r = run(robot, "edge", "run", "--config", str(cfg), "--duration", "4", "--out", str(out), "--no-status")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    front = s["cameras"]["front"]
    assert front["frames_received"] > 0 and front["inferences"] > 0 and front["frames_bad"] == 0
    assert s["stages"]["frames_inferred"] == front["inferences"] and s["ground_truth"] is None
    assert s["detector"]["graph_key"] == "reference_640x384"  # pinned, and present in the packaged bundle


def test_edge_warmup_on_the_robot_has_no_simulator_group(robot):
    r = run(robot, "edge", "warmup", "--group", "sim")
    assert r.returncode == 2
    line = r.stderr.strip().splitlines()[-1]
    assert "unknown group(s) sim; the groups here are lidar, sharpness, detector" in line, r.stderr[-2000:]
    r = run(robot, "edge", "warmup", "--group", "detector")  # the cheapest group; the suite's own tests cover the rest
    assert r.returncode == 0, r.stderr[-3000:]
    assert "detector" in r.stdout and "done in" in r.stdout, r.stdout


def test_a_synthetic_source_without_the_simulator_is_one_line_naming_the_install(robot):
    cfg = _config(robot, [{"kind": "synthetic"}])
    r = run(robot, "edge", "run", "--config", str(cfg), "--duration", "2", "--out", str(robot["tmp"] / "out-syn"))
    assert r.returncode == 2
    line = r.stderr.strip().splitlines()[-1]
    assert "needs the simulator" in line and "pip install ./sim" in line, r.stderr[-2000:]
