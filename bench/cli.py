"""``edge-bench``: CPU benchmarks of every stage, side by side."""

from earlap.cli import dispatch

COMMANDS = {
    "run": ("bench.suite", "run the benchmark suite and write tables, JSON and plots"),
    "readme": ("bench.report", "rewrite the README's generated blocks (benchmarks, the demo bundle's ladder, demo runs)"),
    "demo": ("bench.demo", "run the daemon demo (as make demo) and keep its summary as this machine's demo.json"),
    "jitter": ("bench.jitter", "what stretches the rate guarantee's gaps: f3 solver and scheduling headroom, on the demo"),
}


def main(argv=None) -> int:
    return dispatch("edge-bench", "CPU benchmarks with onnxruntime.", COMMANDS, argv)
