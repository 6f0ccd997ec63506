"""Atomic file writes: the one implementation every package uses.

A file is written to a temporary name in the target's own folder, flushed and fsynced, given
the permissions a plain ``open()`` would have given (``mkstemp`` makes 0600), renamed over the
target with ``os.replace`` and the folder fsynced, so a reader sees the old file or the new one,
never half of one, and a crash or an exception leaves at most nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
from collections.abc import Iterator

from earlap.errors import UserError


def default_file_mode(executable: bool = False) -> int:
    """0644 (0755) less the process umask: what ``open()`` would have given."""
    umask = os.umask(0)
    os.umask(umask)
    return (0o755 if executable else 0o644) & ~umask


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a rename in ``path`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _parent(path: pathlib.Path, make_parents: bool) -> pathlib.Path:
    parent = path.parent if str(path.parent) else pathlib.Path(".")
    if make_parents:
        parent.mkdir(parents=True, exist_ok=True)
    elif not parent.is_dir():
        raise UserError(f"{path}: folder {parent} does not exist; create it or choose another output path")
    return parent


def _commit(tmp: str, path: pathlib.Path, parent: pathlib.Path, perm: int | None) -> None:
    """The synced temporary file becomes ``path`` (open()'s permissions unless ``perm``)."""
    os.chmod(tmp, default_file_mode() if perm is None else perm)
    os.replace(tmp, path)
    fsync_dir(parent)


def _discard(tmp: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(
    path: str | os.PathLike, *, perm: int | None = None, make_parents: bool = False, suffix: str = ".tmp"
) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside ``path``; when the block succeeds it becomes ``path``.

    For writers that insist on a file name (``onnx.save``, ``cv2.imwrite``: give a ``suffix`` that
    keeps the extension they look at). The writer must have closed the file when the block ends.
    """
    path = pathlib.Path(path)
    parent = _parent(path, make_parents)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=parent)
    os.close(fd)
    try:
        yield pathlib.Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        _commit(tmp, path, parent, perm)
    except BaseException:
        _discard(tmp)
        raise


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike,
    mode: str = "wb",
    *,
    perm: int | None = None,
    make_parents: bool = False,
    encoding: str | None = None,
):
    """``open(path, mode)`` that only replaces ``path`` when the block completes without error."""
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"atomic_open writes whole files; mode must be 'w' or 'wb', not {mode!r}")
    path = pathlib.Path(path)
    parent = _parent(path, make_parents)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    try:
        if "b" in mode:
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding=encoding or "utf-8")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        _commit(tmp, path, parent, perm)
    except BaseException:
        _discard(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, perm: int | None = None, make_parents: bool = False) -> None:
    with atomic_open(path, "wb", perm=perm, make_parents=make_parents) as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str, *, perm: int | None = None, make_parents: bool = False) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), perm=perm, make_parents=make_parents)


def json_safe(x):
    """``x`` with every non-finite float as None (JSON has no NaN), numpy scalars and arrays as Python
    values, paths as strings, tuples as lists and keys as strings: what strict JSON can hold."""
    import math

    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, (str, int)):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if hasattr(x, "tolist"):  # numpy scalars and arrays
        return json_safe(x.tolist())
    return str(x)


def atomic_write_json(path: str | os.PathLike, data, *, indent: int | None = 1, perm: int | None = None,
                      make_parents: bool = False) -> None:
    """Write ``data`` as strict JSON (no NaN/Infinity: :func:`json_safe`) atomically."""
    import json

    atomic_write_text(path, json.dumps(json_safe(data), indent=indent, allow_nan=False) + "\n", perm=perm,
                      make_parents=make_parents)
