"""The daemon's logging: its handlers (text or JSON lines, to stderr and a file), counted errors
that are logged once per kind, and warnings that repeat under overload, rate-limited and counted.

:class:`Throttle`: a daemon that falls behind says so once, then at most once per ``interval_s``
with how many times it happened since; every occurrence is counted (:attr:`Throttle.counts`, in the
run summary), so nothing is lost but the log stays readable. The clock is injected (tests drive it
by hand). :class:`ErrorCounts`: what the hot loops count instead of raising (a bad frame, a missing
scan), the first of each kind logged with its detail.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

from earlap.cli import StderrHandler

TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts (UTC ISO), level, logger, msg, and any ``extra`` fields."""

    _skip = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        d = {
            "ts": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in record.__dict__.items():
            if k not in self._skip and not k.startswith("_"):
                d[k] = v
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def setup_logging(fmt: str = "text", level: str = "info", file: Path | None = None) -> list[logging.Handler]:
    """Replace the root handlers: stderr (text or JSON lines) and optionally a file (same format).
    (The other commands' ``earlap.cli.configure_logging`` adds one stderr handler and keeps the
    rest; the daemon owns the process's logging and replaces them all.)"""
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    formatter = JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT)
    handlers: list[logging.Handler] = [StderrHandler()]
    if file is not None:
        handlers.append(logging.FileHandler(file, encoding="utf-8"))
    for h in handlers:
        h.setFormatter(formatter)
        root.addHandler(h)
    root.setLevel(getattr(logging, level.upper()))
    return handlers


class ErrorCounts:
    """``count(kind, n, detail)`` from any thread: counted, the first of a kind logged (with
    ``detail``) as a warning on ``logger``, later ones only counted."""

    def __init__(self, logger: logging.Logger):
        self.log = logger
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def count(self, kind: str, n: int = 1, detail: str | None = None) -> None:
        with self._lock:
            first = kind not in self._counts
            self._counts[kind] = self._counts.get(kind, 0) + n
        if first:
            self.log.warning("%s%s (counted; further ones are not logged)", kind, f": {detail}" if detail else "")

    __call__ = count

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class Throttle:
    """``warn(key, msg, *args)``: log the first ``key`` at once, later ones at most every ``interval_s``."""

    def __init__(self, logger: logging.Logger, interval_s: float = 30.0, clock: Callable[[], float] = time.monotonic):
        if interval_s < 0:
            raise ValueError(f"interval_s must be >= 0, got {interval_s}")
        self.log = logger
        self.interval_s = float(interval_s)
        self.clock = clock
        self.counts: dict[str, int] = {}  # every occurrence
        self.suppressed: dict[str, int] = {}  # not logged (yet)
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def warn(self, key: str, msg: str, *args, level: int = logging.WARNING) -> bool:
        """Count ``key``; log ``msg % args`` if it is the first or ``interval_s`` passed. Returns whether it logged."""
        now = self.clock()
        with self._lock:
            self.counts[key] = self.counts.get(key, 0) + 1
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self.suppressed[key] = self.suppressed.get(key, 0) + 1
                return False
            held = self.suppressed.pop(key, 0)
            self._last[key] = now
        more = f" ({held} more since the last report, {self.counts[key]} in all; reported at most every " \
               f"{self.interval_s:g} s)" if held else (f" (reported at most every {self.interval_s:g} s)" if last is None else "")
        self.log.log(level, msg + more, *args)
        return True

    def summary(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
