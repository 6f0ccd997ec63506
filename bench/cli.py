"""``edge-bench``: CPU benchmarks of every stage, side by side."""

from calib._cli import dispatch

COMMANDS = {
    "run": ("bench.suite", "run the benchmark suite and write tables, JSON and plots"),
    "readme": ("bench.report", "rewrite the README benchmark block from the latest results.json"),
}


def main(argv=None) -> int:
    return dispatch("edge-bench", "CPU benchmarks with onnxruntime.", COMMANDS, argv)
