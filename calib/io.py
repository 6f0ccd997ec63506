"""Rig files: the ``earlap-rig`` schema (version 1) read into a :class:`calib.rig.Rig` and written back.

:func:`load_rig` / :func:`parse_rig` validate a rig document (cameras with their models,
intrinsics, distortion and ``T_base_camera``; an optional LiDAR with ``T_base_lidar``; transforms as
rpy, quaternion or matrix) and :func:`rig_to_yaml` / :func:`save_rig` write one, floats exact and
atomically. Every problem a user can cause is a :class:`earlap.errors.UserError` with one line:
``FILE:LINE: KEY: what is wrong; what to do``. The imports of other tools' calibrations
(:mod:`calib.camera_files`) and LiDAR scan files (:mod:`calib.scans`) have their own modules; their
readers are importable from here too, as the commands use them.
"""

from __future__ import annotations

import numpy as np
import yaml

from calib.camera import make_camera_model
from calib.camera_files import read_kalibr_camchain, read_ros_camera_info
from calib.rig import (
    BASE,
    NAME_RE,
    R_BASE_OPTICAL_FORWARD,
    Camera,
    Lidar,
    Rig,
    check_rotation,
    make_transform,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    rpy_deg_to_matrix,
)
from calib.scans import read_scan
from calib.yamlread import FileContext, check_keys, join_key, line_of, read_yaml, require, scalar, vector
from earlap.atomic import atomic_write_bytes, atomic_write_text  # atomic_write_bytes: re-exported for callers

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


def _name(ctx: FileContext, m, keypath: str) -> str:
    v = require(ctx, m, "name", keypath, "give every sensor a name")
    if not isinstance(v, str) or not NAME_RE.match(v):
        raise ctx.error(line_of(m, "name"), join_key(keypath, "name"), f"invalid name {v!r}", "use letters, digits and _ , starting with a letter")
    if v == BASE:
        raise ctx.error(line_of(m, "name"), join_key(keypath, "name"), f"{BASE!r} is the base frame's name", "choose another sensor name")
    return v


# ---- transforms ---------------------------------------------------------------------------------
TRANSFORM_FIX = (
    "give {translation: [x, y, z], rpy_deg: [roll, pitch, yaw]} or "
    "{translation: [x, y, z], quaternion_xyzw: [x, y, z, w]} or {matrix: [[4 numbers] x 4]}"
)


def _transform(ctx: FileContext, m, key: str, keypath: str) -> np.ndarray:
    kp = join_key(keypath, key)
    spec = require(ctx, m, key, keypath, TRANSFORM_FIX)
    line = line_of(m, key)
    if not isinstance(spec, dict):
        raise ctx.error(line, kp, f"expected a mapping, got {spec!r}", TRANSFORM_FIX)
    check_keys(ctx, spec, _TRANSFORM_KEYS, kp)
    rot_keys = [k for k in ("rpy_deg", "quaternion_xyzw", "matrix") if k in spec]
    if len(rot_keys) != 1:
        reason = "no rotation given" if not rot_keys else f"several rotations given ({', '.join(rot_keys)})"
        raise ctx.error(spec.line or line, kp, reason, f"give exactly one; {TRANSFORM_FIX}")
    if "matrix" in spec:
        if "translation" in spec:
            raise ctx.error(line_of(spec, "translation"), join_key(kp, "translation"), "not allowed with matrix", "put the translation in the matrix' last column")
        rows = spec["matrix"]
        mkp = join_key(kp, "matrix")
        if not isinstance(rows, list) or len(rows) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in rows):
            raise ctx.error(line_of(spec, "matrix"), mkp, "expected 4 rows of 4 numbers", TRANSFORM_FIX)
        T = np.vstack([vector(ctx, rows, i, mkp, 4, "write numbers") for i in range(4)])
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
            raise ctx.error(line_of(rows, 3), join_key(mkp, 3), f"last row must be [0, 0, 0, 1], got {T[3].tolist()}", "use a rigid 4x4 transform")
        try:
            R = check_rotation(T[:3, :3])
        except ValueError as exc:
            raise ctx.error(line_of(spec, "matrix"), mkp, str(exc), "give a proper rotation (orthonormal, det +1) in the upper-left 3x3") from None
        return make_transform(R, T[:3, 3])
    t = vector(ctx, spec, "translation", kp, 3, "give [x, y, z] in metres") if "translation" in spec else None
    if t is None:
        raise ctx.error(spec.line or line, join_key(kp, "translation"), "missing", "give [x, y, z] in metres")
    if "rpy_deg" in spec:
        R = rpy_deg_to_matrix(vector(ctx, spec, "rpy_deg", kp, 3, "give [roll, pitch, yaw] in degrees"))
    else:
        q = vector(ctx, spec, "quaternion_xyzw", kp, 4, "give [x, y, z, w]")
        try:
            R = quat_xyzw_to_matrix(q)
        except ValueError as exc:
            raise ctx.error(line_of(spec, "quaternion_xyzw"), join_key(kp, "quaternion_xyzw"), str(exc), "normalize the quaternion (or fix its order: x, y, z, w)") from None
    return make_transform(R, t)


# ---- rig files ----------------------------------------------------------------------------------
def _parse_camera(ctx: FileContext, c, keypath: str) -> Camera:
    if not isinstance(c, dict):
        raise ctx.error(getattr(c, "line", 0), keypath, f"expected a mapping, got {c!r}", "describe each camera with name, model, width, height, intrinsics, distortion, T_base_camera")
    check_keys(ctx, c, _CAMERA_KEYS, keypath)
    name = _name(ctx, c, keypath)
    for k in ("model", "width", "height", "intrinsics", "distortion", "T_base_camera"):
        require(ctx, c, k, keypath, {
            "model": "give model: pinhole (radial-tangential) or fisheye (equidistant)",
            "width": "give the image width in pixels",
            "height": "give the image height in pixels",
            "intrinsics": "give [fx, fy, cx, cy] in pixels",
            "distortion": "give the distortion coefficients (pinhole: k1 k2 p1 p2 k3; fisheye: k1 k2 k3 k4; zeros for none)",
            "T_base_camera": TRANSFORM_FIX,
        }[k])
    kind = c["model"]
    if kind not in DIST_LEN:
        raise ctx.error(line_of(c, "model"), join_key(keypath, "model"), f"unknown camera model {kind!r}", "use pinhole (OpenCV radial-tangential) or fisheye (OpenCV equidistant)")
    w = scalar(ctx, c, "width", keypath, "give the image width in pixels", integer=True, positive=True)
    h = scalar(ctx, c, "height", keypath, "give the image height in pixels", integer=True, positive=True)
    fx, fy, cx, cy = vector(ctx, c, "intrinsics", keypath, 4, "give [fx, fy, cx, cy] in pixels")
    ikp = join_key(keypath, "intrinsics")
    iline = line_of(c, "intrinsics")
    if fx <= 0 or fy <= 0:
        raise ctx.error(iline, ikp, f"focal lengths must be > 0, got fx={fx:g} fy={fy:g}", "give fx, fy in pixels")
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise ctx.error(iline, ikp, f"principal point ({cx:g}, {cy:g}) is outside the {w}x{h} image", "check cx, cy (pixels) and width/height")
    n = DIST_LEN[kind]
    dist = vector(ctx, c, "distortion", keypath, None, f"give {n} numbers ({DIST_NAMES[kind]})")
    if dist.size != n:
        raise ctx.error(line_of(c, "distortion"), join_key(keypath, "distortion"), f"{kind} needs {n} coefficients ({DIST_NAMES[kind]}), got {dist.size}", f"give exactly {n} numbers (zeros for none)")
    try:
        model = make_camera_model(kind, w, h, (fx, fy, cx, cy), dist)
    except ValueError as exc:  # pragma: no cover - every case is checked above
        raise ctx.error(c.line, keypath, str(exc), "fix the camera's intrinsics") from None
    T = _transform(ctx, c, "T_base_camera", keypath)
    topic = c.get("topic", "") or ""
    if not isinstance(topic, str):
        raise ctx.error(line_of(c, "topic"), join_key(keypath, "topic"), f"expected a string, got {topic!r}", "give the ROS topic as a string")
    return Camera(name=name, model=model, T_base_camera=T, topic=topic)


def _parse_lidar(ctx: FileContext, m, keypath: str) -> Lidar:
    if not isinstance(m, dict):
        raise ctx.error(getattr(m, "line", 0), keypath, f"expected a mapping, got {m!r}", "describe the LiDAR with name, beams, columns, vfov_deg, range_m, T_base_lidar")
    check_keys(ctx, m, _LIDAR_KEYS, keypath)
    name = _name(ctx, m, keypath)
    fixes = {
        "beams": "give the number of beams (rings), e.g. 64",
        "columns": "give the firings per revolution, e.g. 2048",
        "vfov_deg": "give [lowest, highest] beam elevation in degrees, e.g. [-22.5, 22.5]",
        "range_m": "give the maximum range in metres",
        "T_base_lidar": TRANSFORM_FIX,
    }
    for k, fix in fixes.items():
        require(ctx, m, k, keypath, fix)
    beams = scalar(ctx, m, "beams", keypath, fixes["beams"], integer=True, positive=True)
    cols = scalar(ctx, m, "columns", keypath, fixes["columns"], integer=True, positive=True)
    lo, hi = vector(ctx, m, "vfov_deg", keypath, 2, fixes["vfov_deg"])
    if not (-90 <= lo < hi <= 90):
        raise ctx.error(line_of(m, "vfov_deg"), join_key(keypath, "vfov_deg"), f"need -90 <= lowest < highest <= 90, got [{lo:g}, {hi:g}]", fixes["vfov_deg"])
    rng = scalar(ctx, m, "range_m", keypath, fixes["range_m"], positive=True)
    rmin = 0.0
    if "min_range_m" in m:
        rmin = scalar(ctx, m, "min_range_m", keypath, "give the minimum range in metres")
        if not (0 <= rmin < rng):
            raise ctx.error(line_of(m, "min_range_m"), join_key(keypath, "min_range_m"), f"must be in [0, range_m), got {rmin:g}", "give the minimum range in metres")
    T = _transform(ctx, m, "T_base_lidar", keypath)
    topic = m.get("topic", "") or ""
    if not isinstance(topic, str):
        raise ctx.error(line_of(m, "topic"), join_key(keypath, "topic"), f"expected a string, got {topic!r}", "give the ROS topic as a string")
    return Lidar(name=name, T_base_lidar=T, beams=beams, columns=cols, vfov_deg=(lo, hi), range_m=rng, min_range_m=rmin, topic=topic)


def parse_rig(data, source="<rig>") -> Rig:
    """Validate a rig document (already parsed YAML) into a :class:`Rig`; ``source`` names it in errors."""
    ctx = FileContext(source)
    if not isinstance(data, dict):
        raise ctx.error(0, "(top level)", "expected a mapping with schema, version, cameras", f"start the file with 'schema: {SCHEMA}' and 'version: 1'")
    schema = require(ctx, data, "schema", "", f"add 'schema: {SCHEMA}' at the top")
    if schema != SCHEMA:
        raise ctx.error(line_of(data, "schema"), "schema", f"expected {SCHEMA!r}, got {schema!r}", "this is not a rig file, or give the right schema name")
    version = require(ctx, data, "version", "", "add 'version: 1'")
    if isinstance(version, bool) or version not in SUPPORTED_VERSIONS:
        raise ctx.error(line_of(data, "version"), "version", f"unknown schema version {version!r} (this build reads {', '.join(map(str, SUPPORTED_VERSIONS))})", "write a version this build reads, or upgrade earlap-edge")
    check_keys(ctx, data, _TOP_KEYS, "")
    name = data.get("name", "") or ""
    if not isinstance(name, str):
        raise ctx.error(line_of(data, "name"), "name", f"expected a string, got {name!r}", "give the rig a name")
    cams_doc = require(ctx, data, "cameras", "", "list the cameras under 'cameras:'")
    if not isinstance(cams_doc, list) or not cams_doc:
        raise ctx.error(line_of(data, "cameras"), "cameras", "expected a non-empty list of cameras", "list each camera as '- name: ...'")
    cameras: list[Camera] = []
    names: dict[str, str] = {}
    for i, c in enumerate(cams_doc):
        cam = _parse_camera(ctx, c, f"cameras[{i}]")
        if cam.name in names:
            raise ctx.error(line_of(c, "name"), f"cameras[{i}].name", f"duplicate name {cam.name!r} (also {names[cam.name]})", "give every sensor a unique name")
        names[cam.name] = f"cameras[{i}]"
        cameras.append(cam)
    lidar = None
    if data.get("lidar") is not None:
        lidar = _parse_lidar(ctx, data["lidar"], "lidar")
        if lidar.name in names:
            raise ctx.error(line_of(data["lidar"], "name"), "lidar.name", f"duplicate name {lidar.name!r} (also {names[lidar.name]})", "give every sensor a unique name")
    return Rig(cameras, lidar, name=name)


def load_rig(path) -> Rig:
    """Read and validate a rig YAML file; :class:`UserError` with file, line, key and reason."""
    return parse_rig(read_yaml(path, "rig YAML file"), source=str(path))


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


def placeholder_T_base_camera() -> np.ndarray:
    """A camera at the base origin looking along base +x (used when no extrinsics are known)."""
    return make_transform(R_BASE_OPTICAL_FORWARD)
