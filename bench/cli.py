"""``edge-bench``: CPU benchmarks of every stage, side by side.

The command line and nothing else: each sub-command's flags, mapped onto the options of its
library function (:mod:`bench.options`: ``run`` -> ``bench.suite.run(SuiteOptions)``, ``readme``
-> ``bench.readme.run(ReadmeOptions)``, ``demo`` -> ``bench.demo.run(DemoOptions)``, ``jitter`` ->
``bench.jitter.run(JitterOptions)``). A flag's argparse ``dest`` is its option's field name and a
flag not given is left out, so the options' own defaults apply; an
:class:`~earlap.errors.OptionError` from the options or the library is printed with the flags'
spelling (``--min-runs``, ``--bundle``) and exits 2. Only the chosen command's module is imported.
"""

from __future__ import annotations

import argparse
import importlib
import logging
from typing import NamedTuple

from earlap.cli import configure_logging
from earlap.errors import OptionError, run_cli


def _default(cls: str, name: str):
    from bench import options

    return getattr(options, cls).model_fields[name].default


def _list(v) -> str:
    return ",".join("x".join(map(str, t)) if isinstance(t, tuple) else str(t) for t in v)


def _presets(name: str) -> str:
    from bench.options import PRESETS

    full, quick = PRESETS["full"][name], PRESETS["quick"][name]
    show = _list if isinstance(full, list) else (lambda v: "all" if v is None else f"{v:g}")
    return f"full: {show(full)}; quick: {show(quick)}"


# ---------------------------------------------------------------------------------------------- flags


def suite_flags(p: argparse.ArgumentParser) -> None:
    from bench.options import PARTS
    from bench.stages import STAGES

    d = lambda name: _default("SuiteOptions", name)  # noqa: E731
    p.add_argument("--quick", action="store_true", help="the fast look (YOLOv5n, batch 1, short daemon run; <= 3 min)")
    p.add_argument("--out", metavar="DIR", help="results folder (default bench/results/<machine-id>/, --quick: .../quick/)")
    p.add_argument("--parts", help=f"comma list of: {', '.join(PARTS)} (default all)")
    g = p.add_argument_group("detector stages")
    g.add_argument("--models", help=f"model configs for the stage tables ({_presets('models')})")
    g.add_argument("--weights", metavar="PT", help="stages from this checkpoint instead of random-weight --models")
    g.add_argument("--nc", type=int, help=f"classes of random-weight models (default {d('nc')})")
    g.add_argument("--imgsz", type=int, nargs=2, metavar=("W", "H"), help=f"stage input size (default {' '.join(map(str, d('imgsz')))})")
    g.add_argument("--stages", help=f"comma list of stages (default all: {','.join(STAGES)})")
    g.add_argument("--threads", help=f"comma list of onnxruntime thread counts, 'all' = every usable core ({_presets('threads')})")
    g.add_argument("--batch", help=f"comma list of batch sizes ({_presets('batch')})")
    g.add_argument("--prune-size", type=float, help=f"parameter fraction pruned (default {d('prune_size')})")
    g.add_argument("--round-to", type=int, help=f"pruned channel multiple (default {d('round_to')})")
    g.add_argument("--data", metavar="DATA.yaml", help="dataset: adds mAP columns (val split) and calibrates INT8 on its train images")
    g.add_argument("--eval-images", type=int, metavar="N", help=f"evaluate on the first N val images ({_presets('eval_images')})")
    g.add_argument("--calib-images", type=int, metavar="N",
                   help=f"INT8 calibration frames (default {d('calib_images')}; ranges do not change latency)")
    g.add_argument("--bundle", dest="bundles", action="append", metavar="DIR",
                   help="also time (and with --data evaluate) this bundle's graphs; repeatable")
    g = p.add_argument_group("timing")
    g.add_argument("--budget", type=float, metavar="S", help=f"seconds of timed rounds per threads x batch setting ({_presets('budget')})")
    g.add_argument("--min-runs", type=int, help=f"at least this many rounds per setting ({_presets('min_runs')})")
    g.add_argument("--max-runs", type=int, help=f"at most this many rounds per setting ({_presets('max_runs')})")
    g.add_argument("--hot-repeats", type=int, help=f"hot-path calls timed per method ({_presets('hot_repeats')})")
    g = p.add_argument_group("feasibility and end to end")
    g.add_argument("--feasibility-models", help=f"models of the feasibility table ({_presets('feasibility_models')})")
    g.add_argument("--feasibility-sizes", help=f"input sizes WxH ({_presets('feasibility_sizes')})")
    g.add_argument("--cameras", type=int, help=f"cameras sharing the detector (default {d('cameras')})")
    g.add_argument("--plan-runs", type=int, help=f"detector runs measured per plan, as the daemon's rate.measure_runs ({_presets('plan_runs')})")
    g.add_argument("--e2e-duration", type=float, metavar="S", help=f"daemon run length ({_presets('e2e_duration')})")
    g.add_argument("--e2e-bundle", metavar="DIR", help="bundle for the daemon run (default: the demo bundle if present, else the "
                                                      "largest feasible random-weight graph)")
    g.add_argument("--route-s", type=float, help="synthetic route cycle in seconds (full: the demo's route, 60 s; quick 8; it loops)")
    g = p.add_argument_group("output")
    g.add_argument("--cache", metavar="DIR", help="keep the built graphs here and reuse them in later runs (default: a temporary folder)")
    g.add_argument("--seed", type=int, help=f"seed of weights, frames and calibration (default {d('seed')})")
    g.add_argument("--machine-id", help="results folder name (default: bench.machine's stable id)")
    g.add_argument("--readme", metavar="FILE", help="also rewrite the '<!-- bench:begin -->' block of this README")
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")


def readme_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", metavar="DIR", help="a results folder of edge-bench run (default: every machine's under bench/results/)")
    p.add_argument("--readme", metavar="FILE",
                   help="the README whose '<!-- bench:begin -->' ... '<!-- bench:end -->' block is rewritten (default: the project's README.md)")


def demo_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, metavar="S", help=f"seconds of demo (default {_default('DemoOptions', 'duration'):g}, as make demo)")
    p.add_argument("--mode", metavar="strict|best-effort",
                   help="pass --mode to the demo (default: none, as make demo: strict, best-effort only if strict refuses)")
    p.add_argument("--out", metavar="DIR", help="results folder (default bench/results/<machine-id>/)")


def jitter_flags(p: argparse.ArgumentParser) -> None:
    variants = ",".join(f"{s}:{h:g}" for s, h in _default("JitterOptions", "variants"))
    p.add_argument("--duration", type=float, metavar="S", help=f"seconds per run (default {_default('JitterOptions', 'duration'):g})")
    p.add_argument("--repeats", type=int, metavar="N", help=f"runs of each variant (default {_default('JitterOptions', 'repeats')})")
    p.add_argument("--variants", metavar="LIST", help=f"comma list of SOLVER:HEADROOM (SOLVER inline|process) (default {variants})")
    p.add_argument("--out", metavar="DIR", help="results folder (default bench/results/<machine-id>/)")


# ---------------------------------------------------------------------------------------------- commands


class Command(NamedTuple):
    module: str  # its run(options) -> int
    options: str  # the options class in bench.options
    flags: object  # adds the flags to the sub-command's parser
    help: str


COMMANDS = {
    "run": Command("bench.suite", "SuiteOptions", suite_flags, "run the benchmark suite and write tables, JSON and plots"),
    "readme": Command("bench.readme", "ReadmeOptions", readme_flags,
                      "rewrite the README's generated blocks (benchmarks, the demo bundle's ladder, demo runs)"),
    "demo": Command("bench.demo", "DemoOptions", demo_flags,
                    "run the daemon demo (as make demo) and keep its summary as this machine's demo.json"),
    "jitter": Command("bench.jitter", "JitterOptions", jitter_flags,
                      "what stretches the rate guarantee's gaps: f3 solver and scheduling headroom, on the demo"),
}


def parser_for(argv: list[str]) -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The parser, with the flags of the command ``argv`` names (the others' flags are not built)."""
    parser = argparse.ArgumentParser(prog="edge-bench", description="CPU benchmarks with onnxruntime.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = next((a for a in argv if not a.startswith("-")), None)
    subs = {}
    for name, c in COMMANDS.items():
        # a flag not given stays out of the namespace: the option's default is the one default
        subs[name] = sub.add_parser(name, help=c.help, description=c.help, argument_default=argparse.SUPPRESS)
        if name == chosen:
            c.flags(subs[name])
    return parser, subs


def spelling(p: argparse.ArgumentParser) -> dict[str, str]:
    """Option name -> the flag that sets it (``bundles`` -> ``--bundle``)."""
    return {a.dest: max(a.option_strings, key=len) for a in p._actions if a.option_strings}


def options_from_args(cls: str, args: argparse.Namespace):
    """The options of a parsed command line: every flag given, under its field name."""
    from bench import options

    model = getattr(options, cls)
    return model(**{k: v for k, v in vars(args).items() if k in model.model_fields})


def _main(argv) -> int:
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    parser, subs = parser_for(argv)
    args = parser.parse_args(argv)
    configure_logging(logging.DEBUG if args.verbose else logging.INFO)
    if args.command is None:
        parser.print_help()
        return 2
    c = COMMANDS[args.command]
    try:
        opts = options_from_args(c.options, args)
        return importlib.import_module(c.module).run(opts)
    except OptionError as exc:  # the option's name, said as this command's flag
        raise exc.spelled(spelling(subs[args.command])) from None


def main(argv=None) -> int:
    return run_cli(_main, argv)
