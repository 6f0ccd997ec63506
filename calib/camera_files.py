"""Camera calibrations written by other tools, read into camera models
(:class:`calib.camera.CameraModel`): ROS camera_info YAML (:func:`read_ros_camera_info`:
camera_calibration_parsers format or a ``rostopic echo``) and Kalibr camchain YAML
(:func:`read_kalibr_camchain`, with the chain's extrinsics). A model this project cannot represent
(skew, rational_polynomial with k4..k6, other distortion models) is refused with a one-line error
naming file, line and key; ``edge-calib import`` builds a rig from these.
"""

from __future__ import annotations

import logging
import pathlib

import numpy as np

from calib.camera import CameraModel, make_camera_model
from calib.rig import check_rotation, invert_transform, make_transform
from calib.yamlread import FileContext, join_key, line_of, read_yaml, require, scalar, vector

log = logging.getLogger(__name__)


# ---- ROS camera_info -----------------------------------------------------------------------------
#: keys of the camera_calibration_parsers format and of a ``rostopic echo`` / ``ros2 topic echo`` of
#: sensor_msgs/CameraInfo (ROS 1 spells D K R P, ROS 2 d k r p)
ROS_KEYS = frozenset({
    "image_width", "image_height", "camera_name", "camera_matrix", "distortion_model", "distortion_coefficients",
    "rectification_matrix", "projection_matrix",
    "header", "height", "width", "D", "K", "R", "P", "d", "k", "r", "p", "binning_x", "binning_y", "roi",
})
#: coefficients of each distortion model, as ROS writes them
DISTORTION_COUNTS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


def _matrix_data(ctx: FileContext, m, key: str, n: int) -> np.ndarray:
    """A camera_info matrix: ``{rows, cols, data: [...]}`` or a flat list of ``n`` numbers."""
    v = m[key]
    if isinstance(v, dict):
        if "data" not in v:
            raise ctx.error(line_of(m, key), f"{key}.data", "missing", "give the matrix as {rows, cols, data: [...]}")
        arr = vector(ctx, v, "data", key, None, "give numbers separated by commas")
    else:
        arr = vector(ctx, m, key, "", None, "give numbers separated by commas")
    if arr.size != n:
        raise ctx.error(line_of(m, key), key, f"expected {n} numbers, got {arr.size}", "check the file (a missing comma "
                        "joins two numbers)")
    return arr


def _first_key(m, *keys):
    found = [k for k in keys if k in m]
    return found[0] if found else None


def camera_info_model(width, height, distortion_model: str, d, k, where: str, key=lambda name: name) -> CameraModel:
    """A camera model from CameraInfo's fields (a YAML file's or a sensor_msgs/CameraInfo
    message's): the same checks for both. ``where`` prefixes errors; ``key(name)`` spells a field.

    distortion_model: plumb_bob (exactly 5 coefficients), rational_polynomial (8, only with k4 = k5 =
    k6 = 0, which is plumb_bob), equidistant (4, fisheye); a count that does not match the model, any
    other model, a skewed or non-finite camera matrix: :class:`~earlap.errors.UserError`.
    """
    from earlap.errors import UserError

    d = np.asarray(d, dtype=np.float64).ravel()
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(K))):
        raise UserError(f"{where}: {key('camera_matrix')}/{key('distortion_coefficients')}: not finite; check the calibration")
    want = DISTORTION_COUNTS.get(distortion_model)
    if want is None:
        raise UserError(f"{where}: {key('distortion_model')}: {distortion_model!r} cannot be modelled; use plumb_bob, "
                        f"rational_polynomial (k4..k6 = 0) or equidistant")
    if d.size != want:
        raise UserError(f"{where}: {key('distortion_coefficients')}: {distortion_model} has {want} coefficients, got "
                        f"{d.size}; give all {want} (zeros for an undistorted camera) or fix {key('distortion_model')}")
    if distortion_model == "rational_polynomial" and np.any(d[5:] != 0):
        raise UserError(f"{where}: {key('distortion_coefficients')}: rational_polynomial with non-zero k4..k6 "
                        f"({d[5:].tolist()}) cannot be modelled; recalibrate with plumb_bob (or fisheye)")
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise UserError(f"{where}: {key('camera_matrix')}: not a zero-skew camera matrix {K.ravel().tolist()}; skewed "
                        f"cameras cannot be modelled, recalibrate with zero skew")
    kind, dist = ("fisheye", d) if distortion_model == "equidistant" else ("pinhole", d[:5])
    try:
        return make_camera_model(kind, int(width), int(height), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), dist)
    except ValueError as exc:
        raise UserError(f"{where}: {key('camera_matrix')}: {exc}; check the camera matrix and image size") from None


def read_ros_camera_info(path) -> tuple[str, CameraModel]:
    """Read a ROS camera_info YAML (camera_calibration_parsers format, or a ``rostopic echo`` of the
    message) -> ``(camera_name, model)``.

    Strict: an unknown key (``distortion_coefficents``, a spelling seen in the wild, would otherwise
    mean zero distortion), a missing distortion, an entry that is not a number in any of the four
    matrices (``0. 0.``: a lost comma), a coefficient count that does not match the
    distortion_model: a one-line error with file, line and key. Only ``distortion_model`` is
    optional (a warning, then plumb_bob). Models: :func:`camera_info_model`.
    """
    import difflib

    ctx = FileContext(path)
    d = read_yaml(path, "ROS camera_info YAML file")
    if not isinstance(d, dict):
        raise ctx.error(0, "(top level)", "expected a mapping", "give a camera_info YAML (image_width, camera_matrix, ...)")
    for k in d:
        if k not in ROS_KEYS:
            near = difflib.get_close_matches(str(k), ROS_KEYS, n=1, cutoff=0.75)
            raise ctx.error(line_of(d, k), str(k), "unknown key", f"did you mean {near[0]}?" if near else
                            f"camera_info keys: {', '.join(sorted(ROS_KEYS))}")
    wk, hk = _first_key(d, "image_width", "width"), _first_key(d, "image_height", "height")
    kk = _first_key(d, "camera_matrix", "K", "k")
    dk = _first_key(d, "distortion_coefficients", "D", "d")
    for key, k in (("image_width", wk), ("image_height", hk), ("camera_matrix", kk), ("distortion_coefficients", dk)):
        if k is None:
            raise ctx.error(getattr(d, "line", 0), key, "missing", "give a ROS camera_info YAML (camera_calibration "
                            "format); for an undistorted camera write its zero coefficients")
    w = scalar(ctx, d, wk, "", "give the image width in pixels", integer=True, positive=True)
    h = scalar(ctx, d, hk, "", "give the image height in pixels", integer=True, positive=True)
    K = _matrix_data(ctx, d, kk, 9)
    for key, n in (("rectification_matrix", 9), ("R", 9), ("r", 9), ("projection_matrix", 12), ("P", 12), ("p", 12)):
        if key in d:
            _matrix_data(ctx, d, key, n)  # not used, but a broken one means a broken file
    mk = _first_key(d, "distortion_model")
    model_name = d[mk] if mk else "plumb_bob"
    if mk is None:
        log.warning("%s: distortion_model missing, assuming plumb_bob", path)
    v = d[dk]
    dist = vector(ctx, v, "data", dk, None, "give numbers separated by commas") if isinstance(v, dict) and "data" in v \
        else vector(ctx, d, dk, "", None, "give numbers separated by commas")
    line = {"distortion_model": line_of(d, mk) if mk else getattr(d, "line", 0), "distortion_coefficients": line_of(d, dk),
            "camera_matrix": line_of(d, kk)}
    from earlap.errors import UserError

    try:
        model = camera_info_model(w, h, str(model_name), dist, K, str(path))
    except UserError as exc:  # say the line of the key it names
        msg = str(exc)
        for key, ln in line.items():
            if msg.startswith(f"{path}: {key}"):
                real = {"distortion_model": mk, "distortion_coefficients": dk, "camera_matrix": kk}[key] or key
                raise UserError(f"{path}:{ln}: {real}{msg[len(f'{path}: {key}'):]}") from None
        raise
    name = d.get("camera_name") or pathlib.Path(path).stem
    return str(name), model


# ---- Kalibr camchain ----------------------------------------------------------------------------
#: keys of a camchain / camchain-imucam entry (Kalibr's yaml-formats page)
KALIBR_KEYS = frozenset({"camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution", "rostopic",
                         "T_cn_cnm1", "T_cam_imu", "timeshift_cam_imu", "cam_overlaps"})

def read_kalibr_camchain(path) -> tuple[list[tuple[str, CameraModel, np.ndarray, str]], str]:
    """Read a Kalibr camchain (or camchain-imucam) YAML.

    Returns ``([(key, model, T_ref_cam, rostopic), ...], ref)`` in chain order, with ``ref`` the
    frame the poses are in: ``"imu"`` when every camera has ``T_cam_imu``, else ``"cam0"`` (poses
    chained through ``T_cn_cnm1``).
    """
    import difflib

    ctx = FileContext(path)
    d = read_yaml(path, "Kalibr camchain YAML file")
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
        raise ctx.error(line_of(d, extra[0]), extra[0], f"camera keys must be cam0, cam1, ... without gaps (found {extra[0]} after cam{i - 1})", "renumber the cameras")

    def mat4(c, key, kp):
        rows = c[key]
        if not isinstance(rows, list) or len(rows) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in rows):
            raise ctx.error(line_of(c, key), join_key(kp, key), "expected a 4x4 matrix (4 rows of 4)", "check the file")
        T = np.vstack([vector(ctx, rows, j, join_key(kp, key), 4, "write numbers") for j in range(4)])
        try:
            return make_transform(check_rotation(T[:3, :3]), T[:3, 3])
        except ValueError as exc:
            raise ctx.error(line_of(c, key), join_key(kp, key), str(exc), "give a rigid transform") from None

    out = []
    use_imu = all(isinstance(d[k], dict) and "T_cam_imu" in d[k] for k in keys)
    T_ref_prev = None
    for n, k in enumerate(keys):
        c = d[k]
        if not isinstance(c, dict):
            raise ctx.error(line_of(d, k), k, "expected a mapping", "check the file")
        for key in c:
            if key not in KALIBR_KEYS:
                near = difflib.get_close_matches(str(key), KALIBR_KEYS, n=1, cutoff=0.75)
                raise ctx.error(line_of(c, key), f"{k}.{key}", "unknown key", f"did you mean {near[0]}?" if near else
                                f"Kalibr camchain keys: {', '.join(sorted(KALIBR_KEYS))}")
        for req in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"):
            require(ctx, c, req, k, "give a Kalibr camchain entry")
        cm = c["camera_model"]
        if cm != "pinhole":
            raise ctx.error(line_of(c, "camera_model"), f"{k}.camera_model", f"{cm!r} cannot be modelled", "calibrate with camera_model pinhole (radtan or equidistant)")
        fu, fv, pu, pv = vector(ctx, c, "intrinsics", k, 4, "give [fu, fv, pu, pv]")
        res = vector(ctx, c, "resolution", k, 2, "give [width, height]")
        dm = c["distortion_model"]
        coeffs = vector(ctx, c, "distortion_coeffs", k, None, "give numbers")
        if dm == "radtan":
            if coeffs.size != 4:
                raise ctx.error(line_of(c, "distortion_coeffs"), f"{k}.distortion_coeffs", f"radtan needs 4 coefficients (k1 k2 r1 r2), got {coeffs.size}", "check the file")
            kind, dist = "pinhole", np.append(coeffs, 0.0)
        elif dm == "equidistant":
            if coeffs.size != 4:
                raise ctx.error(line_of(c, "distortion_coeffs"), f"{k}.distortion_coeffs", f"equidistant needs 4 coefficients, got {coeffs.size}", "check the file")
            kind, dist = "fisheye", coeffs
        elif dm == "none":
            kind, dist = "pinhole", np.zeros(5)
        else:
            raise ctx.error(line_of(c, "distortion_model"), f"{k}.distortion_model", f"{dm!r} cannot be modelled", "calibrate with radtan or equidistant")
        if res[0] != int(res[0]) or res[1] != int(res[1]) or res.min() <= 0:
            raise ctx.error(line_of(c, "resolution"), f"{k}.resolution", f"expected positive integers, got {res.tolist()}", "give [width, height] in pixels")
        try:
            model = make_camera_model(kind, int(res[0]), int(res[1]), (fu, fv, pu, pv), dist)
        except ValueError as exc:
            raise ctx.error(line_of(c, "intrinsics"), f"{k}.intrinsics", str(exc), "check intrinsics and resolution") from None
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
