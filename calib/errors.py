"""The one exception type a user can cause.

Every package raises :class:`UserError` (or a subclass) for problems the user can fix: a bad
file, a bad flag, a bad value. Command-line entry points print it as one line (what, where,
what to do) and exit with status 2; anything else is a bug and keeps its traceback.

It lives in calib/ because calib is the bottom layer that every other package may import.
"""

from __future__ import annotations


class UserError(Exception):
    """An error the user can fix; its message is one line: what, where, what to do."""


def run_cli(main_fn, argv=None) -> int:
    """Run ``main_fn(argv)`` and turn a :class:`UserError` into one line on stderr and exit 2."""
    import sys

    try:
        rc = main_fn(argv)
    except UserError as exc:
        prog = sys.argv[0].rsplit("/", 1)[-1] if sys.argv else "edge"
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `edge-models info ... | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(rc or 0)
