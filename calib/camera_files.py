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
def _matrix_data(ctx: FileContext, m, key: str, n: int | tuple[int, ...]) -> np.ndarray:
    """A camera_info matrix: ``{rows, cols, data: [...]}`` or a flat list."""
    v = m[key]
    if isinstance(v, dict):
        if "data" not in v:
            raise ctx.error(line_of(m, key), f"{key}.data", "missing", "give the matrix as {rows, cols, data: [...]}")
        arr = vector(ctx, v, "data", key, None, "give numbers")
    else:
        arr = vector(ctx, m, key, "", None, "give numbers")
    sizes = (n,) if isinstance(n, int) else n
    if arr.size not in sizes:
        raise ctx.error(line_of(m, key), key, f"expected {' or '.join(map(str, sizes))} numbers, got {arr.size}", "check the file")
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
    ctx = FileContext(path)
    d = read_yaml(path, "ROS camera_info YAML file")
    if not isinstance(d, dict):
        raise ctx.error(0, "(top level)", "expected a mapping", "give a camera_info YAML (image_width, camera_matrix, ...)")
    wk, hk = _first_key(d, "image_width", "width"), _first_key(d, "image_height", "height")
    kk = _first_key(d, "camera_matrix", "K", "k")
    dk = _first_key(d, "distortion_coefficients", "D", "d")
    for key, k in (("image_width", wk), ("image_height", hk), ("camera_matrix", kk)):
        if k is None:
            raise ctx.error(getattr(d, "line", 0), key, "missing", "give a ROS camera_info YAML (camera_calibration format)")
    w = scalar(ctx, d, wk, "", "give the image width in pixels", integer=True, positive=True)
    h = scalar(ctx, d, hk, "", "give the image height in pixels", integer=True, positive=True)
    K = _matrix_data(ctx, d, kk, 9).reshape(3, 3)
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ctx.error(line_of(d, kk), kk, f"not a zero-skew camera matrix {K.ravel().tolist()}", "skewed cameras cannot be modelled; recalibrate with zero skew")
    mk = _first_key(d, "distortion_model")
    model_name = d[mk] if mk else "plumb_bob"
    if mk is None:
        log.warning("%s: no distortion_model, assuming plumb_bob", path)
    dist = _matrix_data(ctx, d, dk, (0, 4, 5, 8, 12, 14)) if dk is not None else np.zeros(5)
    line = line_of(d, mk) if mk else getattr(d, "line", 0)
    if model_name in ("plumb_bob", "rational_polynomial"):
        if dist.size == 0:
            dist = np.zeros(5)
        if dist.size == 4:
            dist = np.append(dist, 0.0)
        if dist.size > 5 and np.any(dist[5:] != 0):
            raise ctx.error(
                line_of(d, dk), dk or "distortion_coefficients",
                f"{model_name} with non-zero k4..k6/s1..s4 ({dist[5:].tolist()}) cannot be modelled",
                "recalibrate with the 5-coefficient plumb_bob model (or fisheye)",
            )
        if model_name == "plumb_bob" and dist.size != 5:
            raise ctx.error(line_of(d, dk), dk, f"plumb_bob needs 5 coefficients, got {dist.size}", "give k1 k2 p1 p2 k3")
        kind, dist = "pinhole", dist[:5]
    elif model_name in ("equidistant", "fisheye"):
        if dist.size != 4:
            raise ctx.error(line_of(d, dk), dk or "distortion_coefficients", f"equidistant needs 4 coefficients (k1..k4), got {dist.size}", "give k1 k2 k3 k4")
        kind = "fisheye"
    else:
        raise ctx.error(line, "distortion_model", f"{model_name!r} cannot be modelled", "use plumb_bob, rational_polynomial (k4..k6 = 0) or equidistant")
    name = d.get("camera_name") or pathlib.Path(path).stem
    try:
        model = make_camera_model(kind, w, h, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), dist)
    except ValueError as exc:
        raise ctx.error(line_of(d, kk), kk, str(exc), "check the camera matrix and image size") from None
    return str(name), model


# ---- Kalibr camchain ----------------------------------------------------------------------------
def read_kalibr_camchain(path) -> tuple[list[tuple[str, CameraModel, np.ndarray, str]], str]:
    """Read a Kalibr camchain (or camchain-imucam) YAML.

    Returns ``([(key, model, T_ref_cam, rostopic), ...], ref)`` in chain order, with ``ref`` the
    frame the poses are in: ``"imu"`` when every camera has ``T_cam_imu``, else ``"cam0"`` (poses
    chained through ``T_cn_cnm1``).
    """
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
