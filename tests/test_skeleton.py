"""The project's shape: commands exist and the robot runtime stays torch-free."""

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
FORBIDDEN = {"torch", "torch_pruning", "models", "export", "torchvision"}


@pytest.mark.parametrize("pkg", ["edge", "calib"])
def test_runtime_never_imports_torch_models_or_export(pkg):
    offenders = []
    for path in (ROOT / pkg).rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert not offenders, offenders


def test_runtime_imports_without_torch():
    # Import every edge/calib module in a fresh interpreter where torch cannot be imported.
    code = (
        "import sys, importlib, pkgutil\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'torch_pruning', 'models', 'export'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "import edge, calib\n"
        "for pkg in (edge, calib):\n"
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
