"""Reading the YAML files of calib (rig files, ROS camera_info, Kalibr camchains) strictly, with one-line errors.

:func:`read_yaml` parses with PyYAML's SafeLoader, remembering the line of every mapping, key and
list item, refusing duplicate keys and reading OpenCV FileStorage files (``%YAML:1.0``,
``!!opencv-matrix``) as plain values; :class:`FileContext` and the field readers
(:func:`require`, :func:`check_keys`, :func:`vector`, :func:`scalar`) turn a bad value into a
:class:`earlap.errors.UserError` of one line, ``FILE:LINE: KEY: what is wrong; what to do``. What
the keys mean is the readers' own (:mod:`calib.io`, :mod:`calib.camera_files`).
"""

from __future__ import annotations

import math
import pathlib

import numpy as np
import yaml

from earlap.errors import UserError


class _LDict(dict):
    """A mapping that remembers the line of itself and of each key (1-based)."""

    line = 0

    def __init__(self):
        super().__init__()
        self.lines: dict = {}


class _LList(list):
    line = 0

    def __init__(self):
        super().__init__()
        self.lines: list[int] = []


class _DuplicateKey(Exception):
    def __init__(self, key, line):
        super().__init__(key, line)
        self.key, self.line = key, line


class _Loader(yaml.SafeLoader):
    pass


def _construct_map(loader, node):
    loader.flatten_mapping(node)
    d = _LDict()
    d.line = node.start_mark.line + 1
    for k_node, v_node in node.value:
        k = loader.construct_object(k_node, deep=True)
        if k in d:
            raise _DuplicateKey(k, k_node.start_mark.line + 1)
        d[k] = loader.construct_object(v_node, deep=True)
        d.lines[k] = k_node.start_mark.line + 1
    return d


def _construct_seq(loader, node):
    out = _LList()
    out.line = node.start_mark.line + 1
    for v_node in node.value:
        out.append(loader.construct_object(v_node, deep=True))
        out.lines.append(v_node.start_mark.line + 1)
    return out


def _construct_unknown(loader, tag_suffix, node):
    # OpenCV FileStorage tags (!!opencv-matrix) and other local tags: read the plain value.
    if isinstance(node, yaml.MappingNode):
        return _construct_map(loader, node)
    if isinstance(node, yaml.SequenceNode):
        return _construct_seq(loader, node)
    return loader.construct_scalar(node)


_Loader.add_constructor("tag:yaml.org,2002:map", _construct_map)
_Loader.add_constructor("tag:yaml.org,2002:seq", _construct_seq)
_Loader.add_multi_constructor("tag:yaml.org,2002:opencv-", _construct_unknown)
_Loader.add_multi_constructor("!", _construct_unknown)


def read_yaml(path, what: str):
    path = pathlib.Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: no such file; give the path of a {what}") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a directory; give the path of a {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read ({exc}); give a readable UTF-8 {what}") from None
    # OpenCV FileStorage writes "%YAML:1.0", which is not a valid YAML directive.
    if text.startswith("%YAML:"):
        text = "#" + text
    try:
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
    except _DuplicateKey as exc:
        raise UserError(f"{path}:{exc.line}: key {exc.key!r} appears twice; keep one") from None
    except yaml.MarkedYAMLError as exc:
        line = exc.problem_mark.line + 1 if exc.problem_mark else 0
        problem = (exc.problem or str(exc)).strip().replace("\n", " ")
        raise UserError(f"{path}:{line}: invalid YAML ({problem}); fix the syntax") from None
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: invalid YAML ({str(exc).splitlines()[0]}); fix the syntax") from None
    return data


class FileContext:
    """Where we are in a file, to build one-line errors."""

    def __init__(self, path):
        self.path = str(path)

    def error(self, line: int, key: str, reason: str, fix: str) -> UserError:
        where = f"{self.path}:{line}" if line else self.path
        return UserError(f"{where}: {key}: {reason}; {fix}")


def line_of(container, key) -> int:
    if isinstance(container, _LDict):
        return container.lines.get(key, container.line)
    if isinstance(container, _LList):
        if isinstance(key, int) and 0 <= key < len(container.lines):
            return container.lines[key]
        return container.line
    return 0


def _num(value) -> float | None:
    """A YAML number as float (PyYAML reads ``1e-3`` as a string: accept it); None if not a number."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def require(ctx: FileContext, m, key: str, keypath: str, fix: str):
    if key not in m:
        raise ctx.error(getattr(m, "line", 0), join_key(keypath, key), "missing", fix)
    return m[key]


def join_key(keypath: str, key) -> str:
    if isinstance(key, int):
        return f"{keypath}[{key}]"
    return f"{keypath}.{key}" if keypath else str(key)


def check_keys(ctx: FileContext, m, allowed: set[str], keypath: str):
    for k in m:
        if k not in allowed:
            raise ctx.error(line_of(m, k), join_key(keypath, k), "unknown key", f"allowed keys here: {', '.join(sorted(allowed))}")


def vector(ctx: FileContext, m, key: str, keypath: str, n: int | None, fix: str, finite=True) -> np.ndarray:
    v = m[key]
    kp = join_key(keypath, key)
    line = line_of(m, key)
    if not isinstance(v, list):
        raise ctx.error(line, kp, f"expected a list of numbers, got {type(v).__name__} {v!r}", fix)
    nums = [_num(x) for x in v]
    for i, x in enumerate(nums):
        if x is None:
            raise ctx.error(line_of(v, i) or line, f"{kp}[{i}]", f"not a number: {v[i]!r}", fix)
        if finite and not math.isfinite(x):
            raise ctx.error(line_of(v, i) or line, f"{kp}[{i}]", f"must be finite, got {v[i]!r}", fix)
    if n is not None and len(nums) != n:
        raise ctx.error(line, kp, f"expected {n} numbers, got {len(nums)}", fix)
    return np.array(nums, dtype=np.float64)


def scalar(ctx: FileContext, m, key: str, keypath: str, fix: str, integer=False, positive=False) -> float:
    v = m[key]
    kp = join_key(keypath, key)
    x = _num(v)
    if x is None or not math.isfinite(x):
        raise ctx.error(line_of(m, key), kp, f"expected a number, got {v!r}", fix)
    if integer and x != int(x):
        raise ctx.error(line_of(m, key), kp, f"expected an integer, got {v!r}", fix)
    if positive and x <= 0:
        raise ctx.error(line_of(m, key), kp, f"must be > 0, got {v!r}", fix)
    return int(x) if integer else x
