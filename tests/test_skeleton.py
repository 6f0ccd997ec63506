"""The project's shape: commands exist and the robot runtime stays torch-free."""

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# The layers: earlap <- calib <- edge <- sim <- models <- export <- bench (each imports only what is left of it).
FORBIDDEN = {
    "earlap": {"calib", "edge", "sim", "models", "export", "bench", "torch", "torch_pruning", "torchvision"},
    "calib": {"edge", "sim", "models", "export", "bench", "torch", "torch_pruning", "torchvision"},
    "edge": {"sim", "models", "export", "bench", "torch", "torch_pruning", "torchvision"},
    "sim": {"models", "export", "bench", "torch", "torch_pruning", "torchvision"},
}
# the one place the robot runtime reaches the simulator: the synthetic source, imported when a config asks for it
LAZY = {("edge/sources/__init__.py", "sim.source")}


@pytest.mark.parametrize("pkg", sorted(FORBIDDEN))
def test_each_layer_imports_only_the_layers_below(pkg):
    offenders = []
    for path in (ROOT / pkg).rglob("*.py"):
        rel = str(path.relative_to(ROOT))
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{rel}:{node.lineno} {n}" for n in names
                          if n.split(".")[0] in FORBIDDEN[pkg] and (rel, n) not in LAZY]
    assert not offenders, offenders


def test_runtime_imports_without_torch():
    # Import every edge/calib module in a fresh interpreter where torch, the workstation packages
    # and the simulator cannot be imported (tests/test_robot_install.py does it on the real wheel).
    code = (
        "import sys, importlib, pkgutil\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'torch_pruning', 'models', 'export', 'bench', 'sim'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import earlap, edge, calib\n"
        "for pkg in (earlap, edge, calib):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


@pytest.mark.parametrize("cmd", ["edge", "edge-calib", "edge-models", "edge-export", "edge-bench"])
def test_commands_answer_help(cmd):
    exe = pathlib.Path(sys.executable).parent / cmd
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout


def test_sigterm_unwinds_a_command_like_ctrl_c(tmp_path):
    """earlap.errors.run_cli: SIGTERM runs the command's finally blocks (its temporary folders go)
    and exits 143 with one line, instead of the process dying where it stood."""
    import signal
    import subprocess
    import sys
    import time

    marker = tmp_path / "cleaned"
    ready = tmp_path / "ready"
    code = (
        "import sys, time, pathlib\n"
        "from earlap.errors import run_cli\n"
        "def main(argv):\n"
        "    try:\n"
        f"        pathlib.Path({str(ready)!r}).write_text('1')\n"
        "        time.sleep(60)\n"
        "    finally:\n"
        f"        pathlib.Path({str(marker)!r}).write_text('1')\n"
        "sys.exit(run_cli(main, []))\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 60
        while not ready.exists() and time.monotonic() < t_end:
            time.sleep(0.05)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 143 and marker.exists()
    assert err.strip().splitlines()[-1] == "terminated"
