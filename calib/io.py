"""Rig files (schema ``earlap-rig`` version 1), ROS camera_info and Kalibr camchain import, LiDAR scan files.

Every problem a user can cause is a :class:`earlap.errors.UserError` with one line:
``FILE:LINE: KEY: what is wrong; what to do``.
"""

from __future__ import annotations

import io as _io
import logging
import math
import pathlib

import numpy as np
import yaml

from calib.camera import CameraModel, make_camera_model
from earlap.errors import UserError
from calib.rig import (
    BASE,
    NAME_RE,
    R_BASE_OPTICAL_FORWARD,
    Camera,
    Lidar,
    Rig,
    check_rotation,
    invert_transform,
    make_transform,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    rpy_deg_to_matrix,
)

log = logging.getLogger(__name__)

__all__ = [
    "SCHEMA",
    "SUPPORTED_VERSIONS",
    "load_rig",
    "save_rig",
    "parse_rig",
    "rig_to_yaml",
    "read_ros_camera_info",
    "read_kalibr_camchain",
    "read_scan",
    "atomic_write_bytes",
    "atomic_write_text",
]

SCHEMA = "earlap-rig"
SUPPORTED_VERSIONS = (1,)
DIST_LEN = {"pinhole": 5, "fisheye": 4}
DIST_NAMES = {"pinhole": "k1 k2 p1 p2 k3", "fisheye": "k1 k2 k3 k4"}

_TOP_KEYS = {"schema", "version", "name", "cameras", "lidar"}
_CAMERA_KEYS = {"name", "model", "width", "height", "intrinsics", "distortion", "T_base_camera", "topic"}
_LIDAR_KEYS = {"name", "beams", "columns", "vfov_deg", "range_m", "min_range_m", "T_base_lidar", "topic"}
_TRANSFORM_KEYS = {"translation", "rpy_deg", "quaternion_xyzw", "matrix"}


# ---- atomic writes: earlap.atomic (re-exported here for existing callers) -------------------------
from earlap.atomic import atomic_write_bytes, atomic_write_text  # noqa: E402,F401


# ---- YAML with line numbers and duplicate-key detection -------------------------------------------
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


def _read_yaml(path, what: str):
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


class _Ctx:
    """Where we are in a file, to build one-line errors."""

    def __init__(self, path):
        self.path = str(path)

    def error(self, line: int, key: str, reason: str, fix: str) -> UserError:
        where = f"{self.path}:{line}" if line else self.path
        return UserError(f"{where}: {key}: {reason}; {fix}")


def _line(container, key) -> int:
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


def _require(ctx: _Ctx, m, key: str, keypath: str, fix: str):
    if key not in m:
        raise ctx.error(getattr(m, "line", 0), _kp(keypath, key), "missing", fix)
    return m[key]


def _kp(keypath: str, key) -> str:
    if isinstance(key, int):
        return f"{keypath}[{key}]"
    return f"{keypath}.{key}" if keypath else str(key)


def _check_keys(ctx: _Ctx, m, allowed: set[str], keypath: str):
    for k in m:
        if k not in allowed:
            raise ctx.error(_line(m, k), _kp(keypath, k), "unknown key", f"allowed keys here: {', '.join(sorted(allowed))}")


def _vector(ctx: _Ctx, m, key: str, keypath: str, n: int | None, fix: str, finite=True) -> np.ndarray:
    v = m[key]
    kp = _kp(keypath, key)
    line = _line(m, key)
    if not isinstance(v, list):
        raise ctx.error(line, kp, f"expected a list of numbers, got {type(v).__name__} {v!r}", fix)
    nums = [_num(x) for x in v]
    for i, x in enumerate(nums):
        if x is None:
            raise ctx.error(_line(v, i) or line, f"{kp}[{i}]", f"not a number: {v[i]!r}", fix)
        if finite and not math.isfinite(x):
            raise ctx.error(_line(v, i) or line, f"{kp}[{i}]", f"must be finite, got {v[i]!r}", fix)
    if n is not None and len(nums) != n:
        raise ctx.error(line, kp, f"expected {n} numbers, got {len(nums)}", fix)
    return np.array(nums, dtype=np.float64)


def _scalar(ctx: _Ctx, m, key: str, keypath: str, fix: str, integer=False, positive=False) -> float:
    v = m[key]
    kp = _kp(keypath, key)
    x = _num(v)
    if x is None or not math.isfinite(x):
        raise ctx.error(_line(m, key), kp, f"expected a number, got {v!r}", fix)
    if integer and x != int(x):
        raise ctx.error(_line(m, key), kp, f"expected an integer, got {v!r}", fix)
    if positive and x <= 0:
        raise ctx.error(_line(m, key), kp, f"must be > 0, got {v!r}", fix)
    return int(x) if integer else x


def _name(ctx: _Ctx, m, keypath: str) -> str:
    v = _require(ctx, m, "name", keypath, "give every sensor a name")
    if not isinstance(v, str) or not NAME_RE.match(v):
        raise ctx.error(_line(m, "name"), _kp(keypath, "name"), f"invalid name {v!r}", "use letters, digits and _ , starting with a letter")
    if v == BASE:
        raise ctx.error(_line(m, "name"), _kp(keypath, "name"), f"{BASE!r} is the base frame's name", "choose another sensor name")
    return v


# ---- transforms ---------------------------------------------------------------------------------
TRANSFORM_FIX = (
    "give {translation: [x, y, z], rpy_deg: [roll, pitch, yaw]} or "
    "{translation: [x, y, z], quaternion_xyzw: [x, y, z, w]} or {matrix: [[4 numbers] x 4]}"
)


def _transform(ctx: _Ctx, m, key: str, keypath: str) -> np.ndarray:
    kp = _kp(keypath, key)
    spec = _require(ctx, m, key, keypath, TRANSFORM_FIX)
    line = _line(m, key)
    if not isinstance(spec, dict):
        raise ctx.error(line, kp, f"expected a mapping, got {spec!r}", TRANSFORM_FIX)
    _check_keys(ctx, spec, _TRANSFORM_KEYS, kp)
    rot_keys = [k for k in ("rpy_deg", "quaternion_xyzw", "matrix") if k in spec]
    if len(rot_keys) != 1:
        reason = "no rotation given" if not rot_keys else f"several rotations given ({', '.join(rot_keys)})"
        raise ctx.error(spec.line or line, kp, reason, f"give exactly one; {TRANSFORM_FIX}")
    if "matrix" in spec:
        if "translation" in spec:
            raise ctx.error(_line(spec, "translation"), _kp(kp, "translation"), "not allowed with matrix", "put the translation in the matrix' last column")
        rows = spec["matrix"]
        mkp = _kp(kp, "matrix")
        if not isinstance(rows, list) or len(rows) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in rows):
            raise ctx.error(_line(spec, "matrix"), mkp, "expected 4 rows of 4 numbers", TRANSFORM_FIX)
        T = np.vstack([_vector(ctx, rows, i, mkp, 4, "write numbers") for i in range(4)])
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise ctx.error(_line(rows, 3), _kp(mkp, 3), f"last row must be [0, 0, 0, 1], got {T[3].tolist()}", "use a rigid 4x4 transform")
        try:
            R = check_rotation(T[:3, :3])
        except ValueError as exc:
            raise ctx.error(_line(spec, "matrix"), mkp, str(exc), "give a proper rotation (orthonormal, det +1) in the upper-left 3x3") from None
        return make_transform(R, T[:3, 3])
    t = _vector(ctx, spec, "translation", kp, 3, "give [x, y, z] in metres") if "translation" in spec else None
    if t is None:
        raise ctx.error(spec.line or line, _kp(kp, "translation"), "missing", "give [x, y, z] in metres")
    if "rpy_deg" in spec:
        R = rpy_deg_to_matrix(_vector(ctx, spec, "rpy_deg", kp, 3, "give [roll, pitch, yaw] in degrees"))
    else:
        q = _vector(ctx, spec, "quaternion_xyzw", kp, 4, "give [x, y, z, w]")
        try:
            R = quat_xyzw_to_matrix(q)
        except ValueError as exc:
            raise ctx.error(_line(spec, "quaternion_xyzw"), _kp(kp, "quaternion_xyzw"), str(exc), "normalize the quaternion (or fix its order: x, y, z, w)") from None
    return make_transform(R, t)


# ---- rig files ----------------------------------------------------------------------------------
def _parse_camera(ctx: _Ctx, c, keypath: str) -> Camera:
    if not isinstance(c, dict):
        raise ctx.error(getattr(c, "line", 0), keypath, f"expected a mapping, got {c!r}", "describe each camera with name, model, width, height, intrinsics, distortion, T_base_camera")
    _check_keys(ctx, c, _CAMERA_KEYS, keypath)
    name = _name(ctx, c, keypath)
    for k in ("model", "width", "height", "intrinsics", "distortion", "T_base_camera"):
        _require(ctx, c, k, keypath, {
            "model": "give model: pinhole (radial-tangential) or fisheye (equidistant)",
            "width": "give the image width in pixels",
            "height": "give the image height in pixels",
            "intrinsics": "give [fx, fy, cx, cy] in pixels",
            "distortion": "give the distortion coefficients (pinhole: k1 k2 p1 p2 k3; fisheye: k1 k2 k3 k4; zeros for none)",
            "T_base_camera": TRANSFORM_FIX,
        }[k])
    kind = c["model"]
    if kind not in DIST_LEN:
        raise ctx.error(_line(c, "model"), _kp(keypath, "model"), f"unknown camera model {kind!r}", "use pinhole (OpenCV radial-tangential) or fisheye (OpenCV equidistant)")
    w = _scalar(ctx, c, "width", keypath, "give the image width in pixels", integer=True, positive=True)
    h = _scalar(ctx, c, "height", keypath, "give the image height in pixels", integer=True, positive=True)
    fx, fy, cx, cy = _vector(ctx, c, "intrinsics", keypath, 4, "give [fx, fy, cx, cy] in pixels")
    ikp = _kp(keypath, "intrinsics")
    iline = _line(c, "intrinsics")
    if fx <= 0 or fy <= 0:
        raise ctx.error(iline, ikp, f"focal lengths must be > 0, got fx={fx:g} fy={fy:g}", "give fx, fy in pixels")
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise ctx.error(iline, ikp, f"principal point ({cx:g}, {cy:g}) is outside the {w}x{h} image", "check cx, cy (pixels) and width/height")
    n = DIST_LEN[kind]
    dist = _vector(ctx, c, "distortion", keypath, None, f"give {n} numbers ({DIST_NAMES[kind]})")
    if dist.size != n:
        raise ctx.error(_line(c, "distortion"), _kp(keypath, "distortion"), f"{kind} needs {n} coefficients ({DIST_NAMES[kind]}), got {dist.size}", f"give exactly {n} numbers (zeros for none)")
    try:
        model = make_camera_model(kind, w, h, (fx, fy, cx, cy), dist)
    except ValueError as exc:  # pragma: no cover - every case is checked above
        raise ctx.error(c.line, keypath, str(exc), "fix the camera's intrinsics") from None
    T = _transform(ctx, c, "T_base_camera", keypath)
    topic = c.get("topic", "") or ""
    if not isinstance(topic, str):
        raise ctx.error(_line(c, "topic"), _kp(keypath, "topic"), f"expected a string, got {topic!r}", "give the ROS topic as a string")
    return Camera(name=name, model=model, T_base_camera=T, topic=topic)


def _parse_lidar(ctx: _Ctx, m, keypath: str) -> Lidar:
    if not isinstance(m, dict):
        raise ctx.error(getattr(m, "line", 0), keypath, f"expected a mapping, got {m!r}", "describe the LiDAR with name, beams, columns, vfov_deg, range_m, T_base_lidar")
    _check_keys(ctx, m, _LIDAR_KEYS, keypath)
    name = _name(ctx, m, keypath)
    fixes = {
        "beams": "give the number of beams (rings), e.g. 64",
        "columns": "give the firings per revolution, e.g. 2048",
        "vfov_deg": "give [lowest, highest] beam elevation in degrees, e.g. [-22.5, 22.5]",
        "range_m": "give the maximum range in metres",
        "T_base_lidar": TRANSFORM_FIX,
    }
    for k, fix in fixes.items():
        _require(ctx, m, k, keypath, fix)
    beams = _scalar(ctx, m, "beams", keypath, fixes["beams"], integer=True, positive=True)
    cols = _scalar(ctx, m, "columns", keypath, fixes["columns"], integer=True, positive=True)
    lo, hi = _vector(ctx, m, "vfov_deg", keypath, 2, fixes["vfov_deg"])
    if not (-90 <= lo < hi <= 90):
        raise ctx.error(_line(m, "vfov_deg"), _kp(keypath, "vfov_deg"), f"need -90 <= lowest < highest <= 90, got [{lo:g}, {hi:g}]", fixes["vfov_deg"])
    rng = _scalar(ctx, m, "range_m", keypath, fixes["range_m"], positive=True)
    rmin = 0.0
    if "min_range_m" in m:
        rmin = _scalar(ctx, m, "min_range_m", keypath, "give the minimum range in metres")
        if not (0 <= rmin < rng):
            raise ctx.error(_line(m, "min_range_m"), _kp(keypath, "min_range_m"), f"must be in [0, range_m), got {rmin:g}", "give the minimum range in metres")
    T = _transform(ctx, m, "T_base_lidar", keypath)
    topic = m.get("topic", "") or ""
    if not isinstance(topic, str):
        raise ctx.error(_line(m, "topic"), _kp(keypath, "topic"), f"expected a string, got {topic!r}", "give the ROS topic as a string")
    return Lidar(name=name, T_base_lidar=T, beams=beams, columns=cols, vfov_deg=(lo, hi), range_m=rng, min_range_m=rmin, topic=topic)


def parse_rig(data, source="<rig>") -> Rig:
    """Validate a rig document (already parsed YAML) into a :class:`Rig`; ``source`` names it in errors."""
    ctx = _Ctx(source)
    if not isinstance(data, dict):
        raise ctx.error(0, "(top level)", "expected a mapping with schema, version, cameras", f"start the file with 'schema: {SCHEMA}' and 'version: 1'")
    schema = _require(ctx, data, "schema", "", f"add 'schema: {SCHEMA}' at the top")
    if schema != SCHEMA:
        raise ctx.error(_line(data, "schema"), "schema", f"expected {SCHEMA!r}, got {schema!r}", "this is not a rig file, or give the right schema name")
    version = _require(ctx, data, "version", "", "add 'version: 1'")
    if isinstance(version, bool) or version not in SUPPORTED_VERSIONS:
        raise ctx.error(_line(data, "version"), "version", f"unknown schema version {version!r} (this build reads {', '.join(map(str, SUPPORTED_VERSIONS))})", "write a version this build reads, or upgrade earlap-edge")
    _check_keys(ctx, data, _TOP_KEYS, "")
    name = data.get("name", "") or ""
    if not isinstance(name, str):
        raise ctx.error(_line(data, "name"), "name", f"expected a string, got {name!r}", "give the rig a name")
    cams_doc = _require(ctx, data, "cameras", "", "list the cameras under 'cameras:'")
    if not isinstance(cams_doc, list) or not cams_doc:
        raise ctx.error(_line(data, "cameras"), "cameras", "expected a non-empty list of cameras", "list each camera as '- name: ...'")
    cameras: list[Camera] = []
    names: dict[str, str] = {}
    for i, c in enumerate(cams_doc):
        cam = _parse_camera(ctx, c, f"cameras[{i}]")
        if cam.name in names:
            raise ctx.error(_line(c, "name"), f"cameras[{i}].name", f"duplicate name {cam.name!r} (also {names[cam.name]})", "give every sensor a unique name")
        names[cam.name] = f"cameras[{i}]"
        cameras.append(cam)
    lidar = None
    if data.get("lidar") is not None:
        lidar = _parse_lidar(ctx, data["lidar"], "lidar")
        if lidar.name in names:
            raise ctx.error(_line(data["lidar"], "name"), "lidar.name", f"duplicate name {lidar.name!r} (also {names[lidar.name]})", "give every sensor a unique name")
    return Rig(cameras, lidar, name=name)


def load_rig(path) -> Rig:
    """Read and validate a rig YAML file; :class:`UserError` with file, line, key and reason."""
    return parse_rig(_read_yaml(path, "rig YAML file"), source=str(path))


def _fmt(x: float) -> str:
    x = float(x)
    if x == 0:
        return "0.0"
    return repr(x)


def _vec(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in np.asarray(v, dtype=np.float64).reshape(-1)) + "]"


def _transform_yaml(T, indent: str) -> list[str]:
    T = np.asarray(T, dtype=np.float64)
    q = matrix_to_quat_xyzw(T[:3, :3])
    return [f"{indent}translation: {_vec(T[:3, 3])}", f"{indent}quaternion_xyzw: {_vec(q)}"]


def _str(s: str) -> str:
    return yaml.safe_dump(s, default_style='"').strip().removesuffix("...").strip()


def rig_to_yaml(rig: Rig, header: str = "") -> str:
    """The rig as version-1 YAML text (transforms as translation + quaternion_xyzw, floats exact)."""
    lines = []
    for h in header.splitlines():
        lines.append(f"# {h}".rstrip())
    lines += [f"schema: {SCHEMA}", "version: 1"]
    if rig.name:
        lines.append(f"name: {_str(rig.name)}")
    lines.append("cameras:")
    for cam in rig.cameras.values():
        m = cam.model
        lines += [
            f"  - name: {cam.name}",
            f"    model: {m.kind}",
            f"    width: {m.width}",
            f"    height: {m.height}",
            f"    intrinsics: {_vec([m.fx, m.fy, m.cx, m.cy])}",
            f"    distortion: {_vec(m.dist)}",
            "    T_base_camera:",
            *_transform_yaml(cam.T_base_camera, "      "),
        ]
        if cam.topic:
            lines.append(f"    topic: {_str(cam.topic)}")
    if rig.lidar is not None:
        li = rig.lidar
        lines += [
            "lidar:",
            f"  name: {li.name}",
            f"  beams: {li.beams}",
            f"  columns: {li.columns}",
            f"  vfov_deg: {_vec(li.vfov_deg)}",
            f"  range_m: {_fmt(li.range_m)}",
        ]
        if li.min_range_m:
            lines.append(f"  min_range_m: {_fmt(li.min_range_m)}")
        lines += ["  T_base_lidar:", *_transform_yaml(li.T_base_lidar, "    ")]
        if li.topic:
            lines.append(f"  topic: {_str(li.topic)}")
    return "\n".join(lines) + "\n"


def save_rig(rig: Rig, path, header: str = "") -> None:
    """Write ``rig`` to ``path`` as version-1 YAML, atomically (``header``: comment lines on top)."""
    atomic_write_text(path, rig_to_yaml(rig, header))


# ---- ROS camera_info -----------------------------------------------------------------------------
def _matrix_data(ctx: _Ctx, m, key: str, n: int | tuple[int, ...]) -> np.ndarray:
    """A camera_info matrix: ``{rows, cols, data: [...]}`` or a flat list."""
    v = m[key]
    if isinstance(v, dict):
        if "data" not in v:
            raise ctx.error(_line(m, key), f"{key}.data", "missing", "give the matrix as {rows, cols, data: [...]}")
        arr = _vector(ctx, v, "data", key, None, "give numbers")
    else:
        arr = _vector(ctx, m, key, "", None, "give numbers")
    sizes = (n,) if isinstance(n, int) else n
    if arr.size not in sizes:
        raise ctx.error(_line(m, key), key, f"expected {' or '.join(map(str, sizes))} numbers, got {arr.size}", "check the file")
    return arr


def _first_key(m, *keys):
    for k in keys:
        if k in m:
            return k
    return None


def read_ros_camera_info(path) -> tuple[str, CameraModel]:
    """Read a ROS camera_info YAML (camera_calibration_parsers format, or a ``rostopic echo`` of the
    message) -> ``(camera_name, model)``.

    distortion_model: plumb_bob (5 coefficients; 4 accepted, k3 = 0), rational_polynomial (8; only
    with k4 = k5 = k6 = 0, which is plumb_bob), equidistant (4, fisheye). Anything else is refused.
    """
    ctx = _Ctx(path)
    d = _read_yaml(path, "ROS camera_info YAML file")
    if not isinstance(d, dict):
        raise ctx.error(0, "(top level)", "expected a mapping", "give a camera_info YAML (image_width, camera_matrix, ...)")
    wk, hk = _first_key(d, "image_width", "width"), _first_key(d, "image_height", "height")
    kk = _first_key(d, "camera_matrix", "K", "k")
    dk = _first_key(d, "distortion_coefficients", "D", "d")
    for key, k in (("image_width", wk), ("image_height", hk), ("camera_matrix", kk)):
        if k is None:
            raise ctx.error(getattr(d, "line", 0), key, "missing", "give a ROS camera_info YAML (camera_calibration format)")
    w = _scalar(ctx, d, wk, "", "give the image width in pixels", integer=True, positive=True)
    h = _scalar(ctx, d, hk, "", "give the image height in pixels", integer=True, positive=True)
    K = _matrix_data(ctx, d, kk, 9).reshape(3, 3)
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ctx.error(_line(d, kk), kk, f"not a zero-skew camera matrix {K.ravel().tolist()}", "skewed cameras cannot be modelled; recalibrate with zero skew")
    mk = _first_key(d, "distortion_model")
    model_name = d[mk] if mk else "plumb_bob"
    if mk is None:
        log.warning("%s: no distortion_model, assuming plumb_bob", path)
    dist = _matrix_data(ctx, d, dk, (0, 4, 5, 8, 12, 14)) if dk is not None else np.zeros(5)
    line = _line(d, mk) if mk else getattr(d, "line", 0)
    if model_name in ("plumb_bob", "rational_polynomial"):
        if dist.size == 0:
            dist = np.zeros(5)
        if dist.size == 4:
            dist = np.append(dist, 0.0)
        if dist.size > 5 and np.any(dist[5:] != 0):
            raise ctx.error(
                _line(d, dk), dk or "distortion_coefficients",
                f"{model_name} with non-zero k4..k6/s1..s4 ({dist[5:].tolist()}) cannot be modelled",
                "recalibrate with the 5-coefficient plumb_bob model (or fisheye)",
            )
        if model_name == "plumb_bob" and dist.size != 5:
            raise ctx.error(_line(d, dk), dk, f"plumb_bob needs 5 coefficients, got {dist.size}", "give k1 k2 p1 p2 k3")
        kind, dist = "pinhole", dist[:5]
    elif model_name in ("equidistant", "fisheye"):
        if dist.size != 4:
            raise ctx.error(_line(d, dk), dk or "distortion_coefficients", f"equidistant needs 4 coefficients (k1..k4), got {dist.size}", "give k1 k2 k3 k4")
        kind = "fisheye"
    else:
        raise ctx.error(line, "distortion_model", f"{model_name!r} cannot be modelled", "use plumb_bob, rational_polynomial (k4..k6 = 0) or equidistant")
    name = d.get("camera_name") or pathlib.Path(path).stem
    try:
        model = make_camera_model(kind, w, h, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), dist)
    except ValueError as exc:
        raise ctx.error(_line(d, kk), kk, str(exc), "check the camera matrix and image size") from None
    return str(name), model


# ---- Kalibr camchain ----------------------------------------------------------------------------
def read_kalibr_camchain(path) -> tuple[list[tuple[str, CameraModel, np.ndarray, str]], str]:
    """Read a Kalibr camchain (or camchain-imucam) YAML.

    Returns ``([(key, model, T_ref_cam, rostopic), ...], ref)`` in chain order, with ``ref`` the
    frame the poses are in: ``"imu"`` when every camera has ``T_cam_imu``, else ``"cam0"`` (poses
    chained through ``T_cn_cnm1``).
    """
    ctx = _Ctx(path)
    d = _read_yaml(path, "Kalibr camchain YAML file")
    if not isinstance(d, dict):
        raise ctx.error(0, "(top level)", "expected a mapping of cam0, cam1, ...", "give a Kalibr camchain YAML")
    keys = []
    i = 0
    while f"cam{i}" in d:
        keys.append(f"cam{i}")
        i += 1
    extra = [k for k in d if isinstance(k, str) and k.startswith("cam") and k not in keys]
    if not keys:
        raise ctx.error(getattr(d, "line", 0), "cam0", "missing", "give a Kalibr camchain YAML (cam0, cam1, ...)")
    if extra:
        raise ctx.error(_line(d, extra[0]), extra[0], f"camera keys must be cam0, cam1, ... without gaps (found {extra[0]} after cam{i - 1})", "renumber the cameras")

    def mat4(c, key, kp):
        rows = c[key]
        if not isinstance(rows, list) or len(rows) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in rows):
            raise ctx.error(_line(c, key), _kp(kp, key), "expected a 4x4 matrix (4 rows of 4)", "check the file")
        T = np.vstack([_vector(ctx, rows, j, _kp(kp, key), 4, "write numbers") for j in range(4)])
        try:
            return make_transform(check_rotation(T[:3, :3]), T[:3, 3])
        except ValueError as exc:
            raise ctx.error(_line(c, key), _kp(kp, key), str(exc), "give a rigid transform") from None

    out = []
    use_imu = all(isinstance(d[k], dict) and "T_cam_imu" in d[k] for k in keys)
    T_ref_prev = None
    for n, k in enumerate(keys):
        c = d[k]
        if not isinstance(c, dict):
            raise ctx.error(_line(d, k), k, "expected a mapping", "check the file")
        for req in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"):
            _require(ctx, c, req, k, "give a Kalibr camchain entry")
        cm = c["camera_model"]
        if cm != "pinhole":
            raise ctx.error(_line(c, "camera_model"), f"{k}.camera_model", f"{cm!r} cannot be modelled", "calibrate with camera_model pinhole (radtan or equidistant)")
        fu, fv, pu, pv = _vector(ctx, c, "intrinsics", k, 4, "give [fu, fv, pu, pv]")
        res = _vector(ctx, c, "resolution", k, 2, "give [width, height]")
        dm = c["distortion_model"]
        coeffs = _vector(ctx, c, "distortion_coeffs", k, None, "give numbers")
        if dm == "radtan":
            if coeffs.size != 4:
                raise ctx.error(_line(c, "distortion_coeffs"), f"{k}.distortion_coeffs", f"radtan needs 4 coefficients (k1 k2 r1 r2), got {coeffs.size}", "check the file")
            kind, dist = "pinhole", np.append(coeffs, 0.0)
        elif dm == "equidistant":
            if coeffs.size != 4:
                raise ctx.error(_line(c, "distortion_coeffs"), f"{k}.distortion_coeffs", f"equidistant needs 4 coefficients, got {coeffs.size}", "check the file")
            kind, dist = "fisheye", coeffs
        elif dm == "none":
            kind, dist = "pinhole", np.zeros(5)
        else:
            raise ctx.error(_line(c, "distortion_model"), f"{k}.distortion_model", f"{dm!r} cannot be modelled", "calibrate with radtan or equidistant")
        if res[0] != int(res[0]) or res[1] != int(res[1]) or res.min() <= 0:
            raise ctx.error(_line(c, "resolution"), f"{k}.resolution", f"expected positive integers, got {res.tolist()}", "give [width, height] in pixels")
        try:
            model = make_camera_model(kind, int(res[0]), int(res[1]), (fu, fv, pu, pv), dist)
        except ValueError as exc:
            raise ctx.error(_line(c, "intrinsics"), f"{k}.intrinsics", str(exc), "check intrinsics and resolution") from None
        if use_imu:
            T_ref_cam = invert_transform(mat4(c, "T_cam_imu", k))
        elif n == 0:
            T_ref_cam = np.eye(4)
        else:
            if "T_cn_cnm1" not in c:
                raise ctx.error(c.line, f"{k}.T_cn_cnm1", "missing", "give the chain transform from the previous camera (Kalibr writes it for cam1, cam2, ...)")
            # T_cn_cnm1 maps points in cam n-1 to cam n: T_ref_cn = T_ref_cnm1 @ inv(T_cn_cnm1).
            T_ref_cam = T_ref_prev @ invert_transform(mat4(c, "T_cn_cnm1", k))
        T_ref_prev = T_ref_cam
        topic = c.get("rostopic", "") or ""
        out.append((k, model, T_ref_cam, str(topic)))
    return out, ("imu" if use_imu else "cam0")


# ---- LiDAR scans --------------------------------------------------------------------------------
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
              ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}


def _read_pcd(path: pathlib.Path, raw: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise UserError(f"{path}: PCD header has no DATA line; give a valid PCD file")
        line = raw[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        header[parts[0].upper()] = parts[1:]
        if parts[0].upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npts = int(header.get("POINTS", [str(width * height)])[0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise UserError(f"{path}: bad PCD header ({exc!r}); give a PCD with FIELDS, SIZE, TYPE, WIDTH, DATA") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise UserError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ; fix the header")
    for f in ("x", "y", "z"):
        if f not in fields:
            raise UserError(f"{path}: PCD has no '{f}' field (fields: {' '.join(fields)}); give a point cloud with x y z")
    cols = {}
    start = 0
    for f, c in zip(fields, counts):
        cols[f] = start
        start += c
    if data_kind == "ascii":
        text = raw[pos:].decode("ascii", errors="replace")
        try:
            arr = np.loadtxt(_io.StringIO(text), dtype=np.float64, ndmin=2) if text.strip() else np.zeros((0, start))
        except ValueError as exc:
            raise UserError(f"{path}: bad PCD ascii data ({exc}); fix or re-export the file") from None
        if arr.shape[1] != start:
            raise UserError(f"{path}: PCD ascii rows have {arr.shape[1]} values, header says {start}; fix the file")
        get = lambda f: arr[:, cols[f]]  # noqa: E731
    elif data_kind == "binary":
        try:
            dtype = np.dtype([(f if c == 1 else f, _PCD_TYPES[(t, s)], (c,) if c > 1 else ()) for f, s, t, c in zip(fields, sizes, types, counts)])
        except KeyError:
            raise UserError(f"{path}: unsupported PCD TYPE/SIZE in {list(zip(types, sizes))}; use F4/F8/U/I fields") from None
        need = npts * dtype.itemsize
        if len(raw) - pos < need:
            raise UserError(f"{path}: PCD binary data is truncated ({len(raw) - pos} bytes, need {need}); re-export the file")
        rec = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
        get = lambda f: rec[f].astype(np.float64)  # noqa: E731
    else:
        raise UserError(f"{path}: PCD DATA {data_kind} is not supported; convert to ascii or binary (e.g. pcl_convert_pcd_ascii_binary IN OUT 1)")
    xyz = np.stack([get("x"), get("y"), get("z")], axis=1).astype(np.float32)
    inten = get("intensity").astype(np.float32) if "intensity" in fields else None
    return xyz, inten


def read_scan(path, with_intensity: bool = False):
    """Read a LiDAR scan: ``.npy`` (N,3) or (N,4), KITTI ``.bin`` (float32 x y z i), ``.pcd``
    (ascii or binary; fields x y z [intensity]).

    Returns (N,3) float32 xyz, or ``(xyz, intensity or None)`` with ``with_intensity``. Non-finite
    points are kept: callers drop and count them.
    """
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".bin", ".pcd"):
        raise UserError(f"{path}: unknown scan format {suffix or '(no extension)'!r}; give .npy, .bin (KITTI) or .pcd")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: no such scan file; give an existing .npy, .bin or .pcd") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read scan ({exc.strerror or exc}); give a readable file") from None
    inten = None
    if suffix == ".npy":
        try:
            arr = np.load(_io.BytesIO(raw), allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise UserError(f"{path}: not a readable .npy array ({exc}); save the scan with numpy.save") from None
        if arr.ndim != 2 or arr.shape[1] not in (3, 4) or not np.issubdtype(arr.dtype, np.number):
            raise UserError(f"{path}: scan array has shape {arr.shape} dtype {arr.dtype}; need a numeric (N,3) or (N,4) array")
        xyz = arr[:, :3].astype(np.float32)
        if arr.shape[1] == 4:
            inten = arr[:, 3].astype(np.float32)
    elif suffix == ".bin":
        if len(raw) % 16:
            raise UserError(f"{path}: {len(raw)} bytes is not a multiple of 16; a KITTI .bin holds float32 x y z intensity per point")
        arr = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
        xyz, inten = arr[:, :3].copy(), arr[:, 3].copy()
    else:
        xyz, inten = _read_pcd(path, raw)
    return (xyz, inten) if with_intensity else xyz


def placeholder_T_base_camera() -> np.ndarray:
    """A camera at the base origin looking along base +x (used when no extrinsics are known)."""
    return make_transform(R_BASE_OPTICAL_FORWARD)
