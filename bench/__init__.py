"""bench: the CPU onnxruntime benchmark suite (``edge-bench``), docs/bench.md.

Modules: :mod:`bench.suite` (the ``edge-bench run`` command), :mod:`bench.stages` (export stages
side by side), :mod:`bench.peaks` (measured fp32/int8 peak MAC/s), :mod:`bench.hotpath` (the hot
path against its baselines), :mod:`bench.e2e` (the daemon on the synthetic rig, the feasibility
table), :mod:`bench.options` (the validated options of every command), :mod:`bench.report`
(results.md and the outputs), :mod:`bench.tables` (Markdown tables), :mod:`bench.plots` (PNG
plots), :mod:`bench.readme` (the README block), :mod:`bench.linkbench` (the link budget on the
demo), :mod:`bench.stats`, :mod:`bench.machine`. Importing the package imports nothing heavy.
"""
