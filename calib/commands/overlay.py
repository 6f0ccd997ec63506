"""``edge-calib overlay``: draw a LiDAR scan on a camera image, coloured by distance.

The standard eyeball check of extrinsics: edges in the point cloud (poles, doorways, the floor's
far edge) must land on the same edges in the image. :func:`render_overlay` is the library form.
"""

from __future__ import annotations

import logging
import math
import pathlib
from dataclasses import dataclass

import cv2
import numpy as np

from earlap.errors import UserError
from calib.io import atomic_write_bytes, load_rig, read_scan
from calib.rig import Rig, transform_points

log = logging.getLogger(__name__)

COLORMAPS = {
    "turbo": cv2.COLORMAP_TURBO,
    "jet": cv2.COLORMAP_JET,
    "viridis": cv2.COLORMAP_VIRIDIS,
    "plasma": cv2.COLORMAP_PLASMA,
    "inferno": cv2.COLORMAP_INFERNO,
    "rainbow": cv2.COLORMAP_RAINBOW,
}
LEGEND_W = 90


def add_arguments(p) -> None:
    p.add_argument("--rig", required=True, metavar="RIG.yaml", help="rig file (cameras and LiDAR)")
    p.add_argument("--camera", required=True, metavar="NAME", help="camera of the rig that took the image")
    p.add_argument("--image", required=True, metavar="IMG", help="image file (any format OpenCV reads)")
    p.add_argument("--scan", required=True, metavar="SCAN",
                   help="LiDAR scan in the LiDAR frame: .npy (N,3)/(N,4), KITTI .bin, or .pcd (ascii/binary)")
    p.add_argument("--out", required=True, metavar="PNG", help="output image (.png, .jpg, ...), written atomically")
    p.add_argument("--max-range", type=float, default=None, metavar="M",
                   help="drop points farther than M metres from the camera and top the colour scale at M "
                        "(default: keep up to the LiDAR's range_m; scale tops at the 98th percentile)")
    p.add_argument("--min-range", type=float, default=0.0, metavar="M",
                   help="drop points nearer than M metres to the camera (default 0)")
    p.add_argument("--point-size", type=int, default=2, metavar="PX", help="dot radius in pixels (default 2; 0 = 1 px)")
    p.add_argument("--colormap", choices=sorted(COLORMAPS), default="turbo", help="OpenCV colormap (default turbo)")


@dataclass
class OverlayStats:
    total: int = 0
    non_finite: int = 0  # NaN/inf points dropped
    behind: int = 0  # behind the camera
    out_of_range: int = 0  # outside [min_range, max_range]
    outside_image: int = 0  # in front but outside the image (or beyond the lens model's fold)
    drawn: int = 0
    scale_max_m: float = 0.0


def _nice_ceil(x: float) -> float:
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = 10 ** math.floor(math.log10(x))
    for m in (1, 2, 2.5, 5, 10):
        if m * e >= x:
            return m * e
    return 10 * e


def _legend(height: int, scale_max: float, cmap: int) -> np.ndarray:
    """A vertical colour bar (near at the bottom) with distance ticks, LEGEND_W px wide."""
    leg = np.full((height, LEGEND_W, 3), 32, np.uint8)
    top, bottom = 30, height - 12
    if bottom - top < 20:
        return leg
    ramp = np.linspace(255, 0, bottom - top).astype(np.uint8)[:, None]
    bar = cv2.applyColorMap(np.repeat(ramp, 18, axis=1), cmap)
    leg[top:bottom, 8:26] = bar
    cv2.putText(leg, "dist m", (4, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    for f in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(round(bottom - 1 - f * (bottom - top - 1)))
        cv2.line(leg, (26, y), (32, y), (255, 255, 255), 1)
        cv2.putText(leg, f"{f * scale_max:g}", (35, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return leg


def render_overlay(rig: Rig, camera: str, image: np.ndarray, scan: np.ndarray, *, max_range: float | None = None,
                   min_range: float = 0.0, point_size: int = 2, colormap: str = "turbo") -> tuple[np.ndarray, OverlayStats]:
    """Draw ``scan`` ((N,3+) in the LiDAR frame) on ``image`` (BGR uint8) for ``camera``.

    Points are coloured by their distance from the camera; nearer points are drawn on top.
    Returns the image with a legend strip on the right and the counts of what was drawn/dropped.
    """
    if rig.lidar is None:
        raise UserError("the rig has no LiDAR; add a 'lidar:' block to the rig file to overlay scans")
    if camera not in rig.cameras:
        raise UserError(f"no camera {camera!r} in the rig; cameras: {', '.join(rig.cameras)}")
    cam = rig.cameras[camera]
    model = cam.model
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise UserError(f"image has shape {image.shape}; give a colour or grey image")
    if image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    h, w = image.shape[:2]
    if (w, h) != (model.width, model.height):
        if abs(w / h - model.width / model.height) > 0.01 * model.width / model.height:
            raise UserError(f"image is {w}x{h} but camera {camera!r} is {model.width}x{model.height} with another "
                            "aspect ratio; give the camera's own image (uncropped)")
        log.warning("image is %dx%d, camera %s is %dx%d: using the camera model scaled to the image",
                    w, h, camera, model.width, model.height)
        model = model.scaled(w, h)
    if max_range is not None and not (max_range > 0):
        raise UserError(f"--max-range must be > 0, got {max_range}")
    if not (min_range >= 0):
        raise UserError(f"--min-range must be >= 0, got {min_range}")
    if point_size < 0 or point_size > 50:
        raise UserError(f"--point-size must be in 0..50, got {point_size}")
    scan = np.asarray(scan)
    if scan.ndim != 2 or scan.shape[1] < 3:
        raise UserError(f"scan has shape {scan.shape}; need (N,3) points")

    st = OverlayStats(total=len(scan))
    xyz = scan[:, :3].astype(np.float64)
    finite = np.isfinite(xyz).all(axis=1)
    st.non_finite = int((~finite).sum())
    P = transform_points(rig.transform(camera, rig.lidar.name), xyz[finite])
    front = P[:, 2] > 0
    st.behind = int((~front).sum())
    P = P[front]
    dist = np.linalg.norm(P, axis=1)
    hi = max_range if max_range is not None else rig.lidar.range_m
    keep = (dist >= min_range) & (dist <= hi)
    st.out_of_range = int((~keep).sum())
    P, dist = P[keep], dist[keep]
    uv, vis = model.visible(P)
    st.outside_image = int((~vis).sum())
    uv, dist = uv[vis], dist[vis]
    st.drawn = len(dist)
    scale = max_range if max_range is not None else _nice_ceil(float(np.percentile(dist, 98)) if len(dist) else 0.0)
    st.scale_max_m = float(scale)

    out = image.copy()
    if len(dist):
        cmap = COLORMAPS[colormap]
        level = np.clip(np.round(dist / scale * 255.0), 0, 255).astype(np.uint8)
        lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cmap)[:, 0, :]
        colors = lut[level]
        u = np.rint(uv[:, 0]).astype(np.int64)
        v = np.rint(uv[:, 1]).astype(np.int64)
        r = int(point_size)
        offs = [(du, dv) for dv in range(-r, r + 1) for du in range(-r, r + 1) if du * du + dv * dv <= r * r + r]
        pu = (u[:, None] + np.array([o[0] for o in offs])[None, :]).ravel()
        pv = (v[:, None] + np.array([o[1] for o in offs])[None, :]).ravel()
        pd = np.repeat(dist, len(offs))
        pc = np.repeat(colors, len(offs), axis=0)
        ok = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
        pix, pd, pc = pv[ok] * w + pu[ok], pd[ok], pc[ok]
        # Z-buffer: for each pixel keep the nearest point.
        order = np.lexsort((pd, pix))
        pix, pc = pix[order], pc[order]
        first = np.ones(len(pix), bool)
        first[1:] = pix[1:] != pix[:-1]
        out.reshape(-1, 3)[pix[first]] = pc[first]
    banner = (f"{camera}: {st.drawn}/{st.total} points drawn, {st.non_finite} non-finite dropped, "
              f"{st.behind} behind, {st.outside_image} outside image, {st.out_of_range} out of range")
    fs = 0.6
    (tw, th), _ = cv2.getTextSize(banner, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
    if tw > w - 10:  # shrink to fit narrow images
        fs *= (w - 10) / tw
        (tw, th), _ = cv2.getTextSize(banner, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
    cv2.rectangle(out, (0, 0), (min(w - 1, tw + 10), th + 12), (0, 0, 0), -1)
    cv2.putText(out, banner, (5, th + 6), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1, cv2.LINE_AA)
    return np.hstack([out, _legend(h, scale, COLORMAPS[colormap])]), st


def run(args) -> int:
    rig = load_rig(args.rig)
    if args.camera not in rig.cameras:
        raise UserError(f"{args.rig}: no camera {args.camera!r}; cameras: {', '.join(rig.cameras)} (use --camera NAME)")
    out_path = pathlib.Path(args.out)
    ext = out_path.suffix.lower()
    if not ext or not cv2.haveImageWriter(f"x{ext}"):
        raise UserError(f"--out {args.out}: OpenCV cannot write {ext or 'files without an extension'}; use .png")
    if not pathlib.Path(args.image).is_file():
        raise UserError(f"--image {args.image}: no such file; give the camera image")
    image = cv2.imread(args.image, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise UserError(f"--image {args.image}: OpenCV cannot read it; give a PNG/JPEG/... image")
    scan = read_scan(args.scan)
    img, st = render_overlay(rig, args.camera, image, scan, max_range=args.max_range, min_range=args.min_range,
                             point_size=args.point_size, colormap=args.colormap)
    ok, buf = cv2.imencode(ext, img)
    if not ok:  # pragma: no cover - haveImageWriter said yes
        raise UserError(f"--out {args.out}: encoding failed; use .png")
    atomic_write_bytes(out_path, buf.tobytes())
    if st.non_finite:
        log.warning("%s: dropped %d non-finite points", args.scan, st.non_finite)
    print(f"{args.out}: {st.drawn} of {st.total} points drawn on {args.camera} "
          f"({st.non_finite} non-finite dropped, {st.behind} behind the camera, {st.outside_image} outside the image, "
          f"{st.out_of_range} out of range; colour scale 0..{st.scale_max_m:g} m)")
    return 0
