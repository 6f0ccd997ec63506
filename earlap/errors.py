"""The one exception type a user can cause.

Every package raises :class:`UserError` (or a subclass) for problems the user can fix: a bad
file, a bad flag, a bad value. Command-line entry points print it as one line (what, where,
what to do) and exit with status 2; anything else is a bug and keeps its traceback.

It lives in earlap/, the bottom layer that every other package may import.
"""

from __future__ import annotations


class UserError(Exception):
    """An error the user can fix; its message is one line: what, where, what to do."""


class OptionError(UserError):
    """A bad value of a library option. ``template`` names options as ``{name}`` fields: the
    message a library caller sees has the option names (``prune_size``); a command line shows its
    flags instead (:meth:`spelled`; by default ``--prune-size``, see :func:`flag`)."""

    def __init__(self, template: str, *names: str, **values):
        self.template, self.names, self.values = template, names, values
        super().__init__(self._format({n: n for n in names}))

    def _format(self, spelling: dict[str, str]) -> str:
        return self.template.format(**spelling, **self.values)

    def spelled(self, spelling: dict[str, str] | None = None) -> UserError:
        """The same error with each option written as ``spelling[name]`` (default: :func:`flag`)."""
        spelling = spelling or {}
        return UserError(self._format({n: spelling.get(n, flag(n)) for n in self.names}))


def flag(name: str) -> str:
    """The command-line flag of an option: ``prune_size`` -> ``--prune-size``."""
    return "--" + name.replace("_", "-")


class Terminated(KeyboardInterrupt):
    """SIGTERM in a command's main thread (``kill``, a service manager, torchrun stopping its
    workers): raised like Ctrl-C, so the command's ``finally`` blocks remove their temporary
    folders and close what they opened instead of the process dying where it stood."""


def _on_sigterm(signum, frame):
    raise Terminated()


def run_cli(main_fn, argv=None) -> int:
    """Run ``main_fn(argv)`` and turn a :class:`UserError` into one line on stderr and exit 2.
    SIGTERM unwinds like Ctrl-C (:class:`Terminated`, exit 143) unless the command installed its
    own handler (the daemon's graceful stop does)."""
    import signal
    import threading

    old = None
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _run(main_fn, argv)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def _run(main_fn, argv) -> int:
    import sys

    try:
        rc = main_fn(argv)
    except OptionError as exc:  # a library option's name, said as the command's flag
        prog = sys.argv[0].rsplit("/", 1)[-1] if sys.argv else "edge"
        print(f"{prog}: error: {exc.spelled()}", file=sys.stderr)
        return 2
    except UserError as exc:
        prog = sys.argv[0].rsplit("/", 1)[-1] if sys.argv else "edge"
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except Terminated:
        print("terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `edge-models info ... | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(rc or 0)
