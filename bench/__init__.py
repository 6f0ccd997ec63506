"""bench: the CPU onnxruntime benchmark suite (``edge-bench``), docs/bench.md.

Modules: :mod:`bench.suite` (the ``edge-bench run`` command), :mod:`bench.stages` (export stages
side by side), :mod:`bench.peaks` (measured fp32/int8 peak MAC/s), :mod:`bench.hotpath` (the hot
path against its baselines), :mod:`bench.e2e` (the daemon on the synthetic rig, the feasibility
table), :mod:`bench.report` (Markdown, JSON, plots, the README block), :mod:`bench.stats`,
:mod:`bench.machine`. Importing the package imports nothing heavy.
"""
