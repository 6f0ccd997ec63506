"""A thin, shared command-line layer: one sub-command per module, imported lazily.

Each command module provides ``add_arguments(parser)`` and ``run(args) -> int``. Importing lazily
keeps ``edge --help`` fast and keeps heavy imports (torch, onnx) out of commands that don't need them.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from earlap.errors import UserError, run_cli


class StderrHandler(logging.StreamHandler):
    """A log handler that writes to whatever ``sys.stderr`` is *now*.

    ``logging.basicConfig`` binds the stream object at configuration time; when that object is
    later replaced or closed (pytest's capture, a redirected daemon), every log call then fails.
    """

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ assigns it; the property ignores it
        pass


def configure_logging(level: int = logging.INFO, formatter: logging.Formatter | None = None) -> logging.Handler:
    """Route the root logger to stderr (one handler, replacing earlier stderr handlers of ours)."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, StderrHandler):
            root.removeHandler(h)
    handler = StderrHandler()
    handler.setFormatter(formatter or logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
    return handler


def dispatch(prog: str, description: str, commands: dict[str, tuple[str, str]], argv=None) -> int:
    """``commands`` maps a sub-command name to ``(module path, one-line help)``."""

    def _main(argv):
        parser = argparse.ArgumentParser(prog=prog, description=description)
        parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
        sub = parser.add_subparsers(dest="command", metavar="COMMAND")
        argv = list(sys.argv[1:] if argv is None else argv)
        # Only the chosen command's module is imported (so a broken or missing one can't break the rest).
        chosen = next((a for a in argv if not a.startswith("-")), None)
        modules = {}
        for name, (module_path, help_text) in commands.items():
            p = sub.add_parser(name, help=help_text, description=help_text)
            if name == chosen:
                try:
                    module = importlib.import_module(module_path)
                except ModuleNotFoundError as exc:
                    if exc.name and module_path.startswith(exc.name):
                        raise UserError(f"'{prog} {name}' is not built yet ({module_path} is missing)") from None
                    raise
                module.add_arguments(p)
                modules[name] = module
        args = parser.parse_args(argv)
        configure_logging(logging.DEBUG if args.verbose else logging.INFO)
        if args.command is None:
            parser.print_help()
            return 2
        return modules[args.command].run(args)

    return run_cli(_main, argv)
