"""Rendering the world through a calib camera model: image, instance map, depth and labels.

One ray per pixel, from the camera model's own ``ray_grid()`` (so any distortion the model has
is rendered exactly), cast by :mod:`sim.kernels`. Shading is Lambertian with a specular
lobe for plastic, metal and retro-reflective tape, under the robot's headlights (spot cones with
1/r^2 and angular falloff, fixed to the camera), the world's lamps (point lights) and a sparse
ambient term; dust attenuates with distance. Then the sensor: optional motion blur (a linear
kernel, in linear light), optional defocus, exposure (auto or fixed, with an EV offset),
vignetting (cos^4 law, scaled), shot and read noise at the chosen gain, white balance, clipping,
the sRGB transfer curve, 8 bits, optionally a JPEG round trip.

Labels come from the instance map: the tight box of each artifact's *visible* pixels. An
artifact's visible fraction is (its visible pixels / the pixels its own surface covers in the
image when nothing occludes it) x (the fraction of its box that projects inside the image), so
both occlusion and truncation by the image border count. A label is kept when its box is at
least ``min_box_px`` (8) on its geometric-mean side sqrt(w h) and ``min_box_side_px`` (4) on
its short side, and ``min_visible`` (25 %) of the artifact is visible; the others are returned
as ``rejected`` (never in the label files).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from edge.artifacts import NAMES
from sim import kernels as G

# =================================================================================================
# settings and results


@dataclass(frozen=True)
class Headlight:
    """A spot light fixed to the camera (camera optical frame: z forward, x right, y down)."""

    position: tuple[float, float, float] = (0.0, -0.08, 0.0)
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    power: float = 1.0  # irradiance on the axis at 1 m (relative units)
    color_bgr: tuple[float, float, float] = (0.9, 0.97, 1.0)  # linear; LEDs are slightly warm
    inner_deg: float = 22.0  # full power inside this half angle
    outer_deg: float = 60.0  # falls smoothly to `spill` at this half angle
    spill: float = 0.03


@dataclass(frozen=True)
class RenderSettings:
    """Light, sensor and label settings of one render (all have working defaults)."""

    headlights: tuple[Headlight, ...] = (Headlight(),)
    ambient: float = 0.0015  # uniform irradiance everywhere (relative to a headlight at 1 m)
    lamps: bool = True  # light from the world's lamps
    max_lamps: int = 2  # the nearest ones within lamp_range
    lamp_range: float = 30.0  # (m) farther lamps add less than the ambient term
    haze: float = 0.01  # extinction coefficient of dusty air (1/m)
    backscatter: float = 0.0  # radiance of the lit dust veil (adds with 1 - exp(-haze t))
    exposure: float | None = None  # fixed linear scale radiance -> [0, 1]; None: auto exposure
    ae_target: float = 0.1  # auto exposure: the mean linear signal it aims for
    ev: float = 0.0  # exposure offset in stops, on top of the auto exposure
    gain: float = 4.0  # analog gain: at gain g the sensor saturates at full_well / g electrons
    full_well: float = 8000.0  # electrons
    read_noise: float = 4.0  # electrons rms
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # BGR multipliers
    vignetting: float = 0.35  # 0: none, 1: the full cos^4 falloff
    motion_blur_px: tuple[float, float] = (0.0, 0.0)  # (dx, dy): the linear kernel's extent in pixels
    defocus_sigma: float = 0.0  # Gaussian blur of the optics (px); 0: none
    jpeg_quality: int | None = None  # round trip through JPEG at this quality; None: none
    noise_seed: int | None = None  # sensor noise seed; None: drawn from the rng
    min_box_px: float = 8.0  # labels: the visible box's geometric-mean side sqrt(w h) ...
    min_box_side_px: float = 4.0  # ... and its short side (thin objects: a rope coil, a lying drill)
    min_visible: float = 0.25  # labels: visible fraction
    max_range: float = 150.0  # primitives farther than this are not drawn (m)
    tile: int = 16  # ray tile size for binning primitives
    passage_scale: int = 2  # 2: walls, floor and roof cast at half resolution and upsampled
    #   bilinearly (objects are always cast at full resolution); 1: everything at full resolution

    def to_dict(self) -> dict:
        d = {}
        for k, v in self.__dict__.items():
            if k == "headlights":
                d[k] = [h.__dict__ for h in v]
            else:
                d[k] = v
        return d


@dataclass(frozen=True)
class Label:
    """One labelled artifact. ``box_xyxy`` is in pixels with the camera model's convention (pixel
    centres at integers: the image spans -0.5 .. W-0.5); ``distance_m`` is the Euclidean distance
    from the camera centre to the centre of the artifact's box; ``artifact_id`` its world id."""

    cls: int
    name: str
    box_xyxy: tuple[float, float, float, float]
    visible_fraction: float
    distance_m: float
    artifact_id: int
    visible_px: int = 0

    def yolo(self, width: int, height: int) -> tuple[float, float, float, float]:
        """Normalized (cx, cy, w, h) of upstream YOLO (0 = the image's left/top edge)."""
        x1, y1, x2, y2 = self.box_xyxy
        return ((x1 + x2) / 2 + 0.5) / width, ((y1 + y2) / 2 + 0.5) / height, (x2 - x1) / width, (y2 - y1) / height

    def to_dict(self) -> dict:
        return {
            "cls": self.cls, "name": self.name, "box_xyxy": [round(float(v), 2) for v in self.box_xyxy],
            "visible_fraction": round(float(self.visible_fraction), 4), "distance_m": round(float(self.distance_m), 3),
            "artifact_id": self.artifact_id, "visible_px": self.visible_px,
        }


@dataclass
class RenderOutput:
    image: np.ndarray  # (H,W,3) uint8 BGR
    labels: list[Label]  # kept labels
    rejected: list[Label]  # artifacts in view, too small or too hidden to label
    depth: np.ndarray  # (H,W) float32 distance along each pixel's ray (m); NaN where no ray
    instance: np.ndarray  # (H,W) int16: world object id + 1 of what each pixel sees; 0: the passage
    exposure: float  # the linear scale used
    mean_signal: float  # mean linear signal after exposure (before noise)
    stats: dict = field(default_factory=dict)


# =================================================================================================
# kernels












def line_kernel(dx: float, dy: float) -> np.ndarray:
    """The normalized linear motion-blur kernel from (-dx/2, -dy/2) to (dx/2, dy/2) pixels,
    sampled densely and splatted bilinearly (sub-pixel exact), on an odd-sized grid."""
    kw = 2 * int(math.ceil(abs(dx) / 2.0)) + 1
    kh = 2 * int(math.ceil(abs(dy) / 2.0)) + 1
    n = 8 * int(math.ceil(max(abs(dx), abs(dy)))) + 1
    f = np.linspace(-0.5, 0.5, n)
    x = f * dx + kw // 2
    y = f * dy + kh // 2
    x0 = np.clip(np.floor(x).astype(np.int64), 0, kw - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, kh - 1)
    ax, ay = x - x0, y - y0
    k = np.zeros((kh + 1, kw + 1))
    np.add.at(k, (y0, x0), (1 - ax) * (1 - ay))
    np.add.at(k, (y0, x0 + 1), ax * (1 - ay))
    np.add.at(k, (y0 + 1, x0), (1 - ax) * ay)
    np.add.at(k, (y0 + 1, x0 + 1), ax * ay)
    k = k[:kh, :kw]
    return (k / k.sum()).astype(np.float32)


# OpenCV convolves directly (fast) up to about this kernel area, by DFT (slow here) above it
_DIRECT_KERNEL_AREA = 110


def motion_blur(rad: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """Linear motion blur of extent (dx, dy) px. Long diagonal kernels are split into ``n``
    passes of ``1/sqrt(n)`` the length each: the same spread (standard deviation) as one pass,
    with softer ends, at a fraction of the cost."""
    area = (abs(dx) + 1) * (abs(dy) + 1)
    n = max(1, int(math.ceil(area / _DIRECT_KERNEL_AREA)))
    k = line_kernel(dx / math.sqrt(n), dy / math.sqrt(n))
    out = rad
    for _ in range(n):
        out = cv2.filter2D(out, -1, k, borderType=cv2.BORDER_REPLICATE)
    return out




@functools.lru_cache(maxsize=1)
def noise_table() -> np.ndarray:
    """2^22 standard-normal samples x 32 as int8 (clipped at +-3.97 sigma; fixed seed, read-only):
    an image's sensor noise is this table read from a random offset (a function of its noise seed)."""
    t = np.random.default_rng(0x5E5502).standard_normal(1 << 22) * 32.0
    t = np.clip(np.round(t), -127, 127).astype(np.int8)
    t.flags.writeable = False
    return t




def _srgb_lut(n: int = 4096) -> np.ndarray:
    x = np.linspace(0.0, 1.0, n)
    y = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


_LUT = _srgb_lut()
_LUT.flags.writeable = False


# =================================================================================================
# the renderer


def _check_pose(T, what="T_world_camera") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError(f"{what} rotation is not orthonormal (max |R^T R - I| = {np.abs(R.T @ R - np.eye(3)).max():.2e})")
    return T


class Renderer:
    """Per-camera-model state (rays, tile cones); render any world from any pose with it."""

    def __init__(self, model, tile: int = 16):
        self.model = model
        self.rays = np.ascontiguousarray(model.ray_grid(), dtype=np.float32)
        if self.rays.ndim != 3 or self.rays.shape[2] != 3:
            raise ValueError(f"ray_grid() must be (H,W,3), got {self.rays.shape}")
        self.height, self.width = self.rays.shape[:2]
        self.tile = int(tile)
        self.fine = G.tile_cones(self.rays, self.tile, self.tile)
        self.nty = (self.height + self.tile - 1) // self.tile
        self.ntx = (self.width + self.tile - 1) // self.tile
        self.group = 4
        self.coarse = G.coarse_cones(self.fine, self.nty, self.ntx, self.group)
        even = self.height % 2 == 0 and self.width % 2 == 0
        self.rays_half = G.half_rays(self.rays) if even else None
        z = self.rays[..., 2]
        self.cos4 = np.ascontiguousarray((z * z) ** 2, dtype=np.float32)  # NaN where there is no ray

    def render(self, world, T_world_camera, settings: RenderSettings | None = None, rng=None) -> RenderOutput:
        settings = settings or RenderSettings()
        if settings.tile != self.tile:
            return Renderer(self.model, settings.tile).render(world, T_world_camera, settings, rng)
        clock = [time.process_time()]
        T = _check_pose(T_world_camera)
        Rwc = np.ascontiguousarray(T[:3, :3])
        o = T[:3, 3].copy()
        H, W = self.height, self.width
        ptype, pobj, pf = world.packed()
        M = len(ptype)
        plo = G.local_origins(pf, o[0], o[1], o[2]) if M else np.zeros((0, 8))
        if M:
            cc = (pf[:, G.PF_BS : G.PF_BS + 3] - o) @ Rwc  # bounding spheres in the camera frame
            spheres = np.concatenate([cc, pf[:, G.PF_BS + 3 : G.PF_BS + 4]], axis=1)
            dist = np.linalg.norm(cc, axis=1)
            keep = np.nonzero(dist - spheres[:, 3] < settings.max_range)[0]
            order = keep[np.argsort(dist[keep], kind="stable")].astype(np.int64)
        else:
            spheres = np.zeros((0, 4))
            order = np.zeros(0, dtype=np.int64)
        start, items = G.bin_spheres(self.fine, self.coarse, self.nty, self.ntx, self.group, spheres, order)
        lights = _lights(world, settings, Rwc, o)
        k0 = int(G.find_segment(world.seg, o[0], o[1]))
        clock.append(time.process_time())  # setup and binning
        n_obj = len(world.objects)
        obj_art = world.artifact_mask() if n_obj else np.zeros(1, dtype=np.bool_)
        args = (world.seg, world.sec, world.tex, world.prof, lights, settings.ambient, settings.haze,
                settings.backscatter)
        if settings.passage_scale == 2 and self.rays_half is not None:
            h2, w2 = self.rays_half.shape[:2]
            rad2 = np.empty((h2, w2, 3), dtype=np.float32)
            depth2 = np.empty((h2, w2), dtype=np.float32)
            ysum, nray = G.passage_pass(self.rays_half, Rwc, o[0], o[1], o[2], k0, *args, rad2, depth2)
            ysum *= 4.0
            nray *= 4
            rad = cv2.resize(rad2, (W, H), interpolation=cv2.INTER_LINEAR)
            depth = cv2.resize(depth2, (W, H), interpolation=cv2.INTER_LINEAR)
        elif settings.passage_scale in (1, 2):
            rad = np.empty((H, W, 3), dtype=np.float32)
            depth = np.empty((H, W), dtype=np.float32)
            ysum, nray = G.passage_pass(self.rays, Rwc, o[0], o[1], o[2], k0, *args, rad, depth)
        else:
            raise ValueError(f"passage_scale must be 1 or 2, got {settings.passage_scale}")
        clock.append(time.process_time())  # the passage
        inst = np.zeros((H, W), dtype=np.int16)
        nb_ = max(n_obj, 1)
        vis = np.zeros(nb_, dtype=np.int64)
        full = np.zeros(nb_, dtype=np.int64)
        box = np.empty((nb_, 4), dtype=np.int64)
        box[:, :2] = np.iinfo(np.int64).max
        box[:, 2:] = -1
        last = np.full(nb_, -1, dtype=np.int64)
        if len(items):
            ysum += G.prim_pass(self.rays, Rwc, o[0], o[1], o[2], ptype, pobj, pf, plo, start, items, self.nty,
                               self.ntx, self.tile, self.tile, world.tex, lights, settings.ambient, settings.haze,
                               settings.backscatter, obj_art, rad, depth, inst, vis, full, box, last)
        clock.append(time.process_time())  # the objects
        mean_rad = ysum / max(nray, 1)
        if settings.exposure is not None:
            exposure = float(settings.exposure)
        else:
            exposure = settings.ae_target / max(mean_rad, 1e-9)
        exposure *= 2.0 ** settings.ev
        exposure = float(np.clip(exposure, 1e-6, 1e9))
        bx, by = (float(v) for v in settings.motion_blur_px)
        if max(abs(bx), abs(by)) >= 1.0:
            rad = motion_blur(rad, bx, by)
        if settings.defocus_sigma > 0:
            rad = cv2.GaussianBlur(rad, (0, 0), settings.defocus_sigma)
        clock.append(time.process_time())  # blur
        seed = settings.noise_seed
        if seed is None:
            seed = int((rng if rng is not None else np.random.default_rng()).integers(0, 2**63 - 1))
        image = np.empty((H, W, 3), dtype=np.uint8)
        wb = np.asarray(settings.white_balance, dtype=np.float64)
        table = noise_table()
        offset = int(np.random.default_rng(seed).integers(0, len(table)))
        G.sensor(rad, self.cos4, exposure, wb, float(settings.vignetting), float(settings.gain),
                float(settings.full_well), float(settings.read_noise), table, offset, _LUT, image)
        if settings.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(settings.jpeg_quality)])
            image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        clock.append(time.process_time())  # sensor
        labels, rejected = self._labels(world, settings, Rwc, o, vis, full, box, (bx, by))
        clock.append(time.process_time())  # labels
        cpu = np.diff(clock) * 1000.0
        stages = ("setup", "passage", "objects", "blur", "sensor", "labels")
        return RenderOutput(image=image, labels=labels, rejected=rejected, depth=depth, instance=inst,
                            exposure=exposure, mean_signal=float(mean_rad * exposure),
                            stats={"prims": int(M), "binned": int(len(items)), "lights": int(len(lights)),
                                   "cpu_ms": {k: round(float(v), 2) for k, v in zip(stages, cpu)}})

    def _labels(self, world, settings, Rwc, o, vis, full, box, blur):
        labels, rejected = [], []
        W, H = self.width, self.height
        ex, ey = abs(blur[0]) / 2, abs(blur[1]) / 2
        for ob in np.nonzero(vis[: len(world.objects)] > 0)[0]:
            obj = world.objects[int(ob)]
            if obj.role != "artifact":
                continue
            occl = vis[ob] / max(full[ob], 1)
            inside = _in_image_fraction(self.model, obj, Rwc, o)
            x1 = max(box[ob, 0] - 0.5 - ex, -0.5)
            y1 = max(box[ob, 1] - 0.5 - ey, -0.5)
            x2 = min(box[ob, 2] + 0.5 + ex, W - 0.5)
            y2 = min(box[ob, 3] + 0.5 + ey, H - 0.5)
            lab = Label(cls=int(obj.cls), name=NAMES[obj.cls], box_xyxy=(float(x1), float(y1), float(x2), float(y2)),
                        visible_fraction=float(min(1.0, occl * inside)),
                        distance_m=float(np.linalg.norm(obj.position - o)), artifact_id=int(obj.id),
                        visible_px=int(vis[ob]))
            bw, bh = x2 - x1, y2 - y1
            if (math.sqrt(bw * bh) >= settings.min_box_px and min(bw, bh) >= settings.min_box_side_px
                    and lab.visible_fraction >= settings.min_visible):
                labels.append(lab)
            else:
                rejected.append(lab)
        return labels, rejected


_GRID5 = np.stack(np.meshgrid(*(np.linspace(-0.5, 0.5, 5),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)


def _in_image_fraction(model, obj, Rwc, o) -> float:
    """Fraction of a 5x5x5 grid of points in the object's box that the camera sees in its image."""
    P = obj.position + (_GRID5 * obj.extents) @ obj.R.T
    Pc = (P - o) @ Rwc
    if hasattr(model, "visible"):
        _, m = model.visible(Pc)
    else:
        uv = model.project(Pc)
        m = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < model.width - 0.5) & (
            uv[:, 1] >= -0.5) & (uv[:, 1] < model.height - 0.5)
    return float(np.mean(m))


def _lights(world, settings: RenderSettings, Rwc, o) -> np.ndarray:
    rows = []
    for h in settings.headlights:
        pos = o + Rwc @ np.asarray(h.position, dtype=np.float64)
        ax = Rwc @ np.asarray(h.direction, dtype=np.float64)
        ax /= np.linalg.norm(ax)
        co, ci = math.cos(math.radians(h.outer_deg)), math.cos(math.radians(h.inner_deg))
        if ci <= co:
            ci = co + 1e-3
        rows.append([*pos, *ax, *(np.asarray(h.color_bgr) * h.power), co, 1.0 / (ci - co), h.spill])
    if settings.lamps and world.lamps:
        d = np.array([np.linalg.norm(l.position - o) for l in world.lamps])
        for i in [i for i in np.argsort(d, kind="stable") if d[i] <= settings.lamp_range][: settings.max_lamps]:
            lamp = world.lamps[int(i)]
            rows.append([*lamp.position, 0.0, 0.0, 1.0, *lamp.power_bgr, -2.0, 1.0, 1.0])
    return np.asarray(rows, dtype=np.float64).reshape(-1, 12)


def render(world, model, T_world_camera, settings: RenderSettings | None = None, rng=None) -> RenderOutput:
    """Render ``world`` through camera ``model`` at ``T_world_camera`` (4x4, camera optical frame
    to world). ``rng`` (a numpy Generator) draws the sensor noise seed unless the settings fix it.
    For many frames from one camera, keep a :class:`Renderer`."""
    return Renderer(model, (settings or RenderSettings()).tile).render(world, T_world_camera, settings, rng)


def blur_from_motion(model, omega_cam, v_cam=(0.0, 0.0, 0.0), exposure_s: float = 1 / 60, depth_m: float = 5.0):
    """Motion blur (dx, dy) in pixels at the image centre for a camera turning at ``omega_cam``
    (rad/s, camera frame) and moving at ``v_cam`` (m/s) during ``exposure_s``, for scenery at
    ``depth_m``. Rotation about y (yaw, optical frame) smears horizontally, about x vertically."""
    wx, wy, wz = (float(v) for v in omega_cam)
    vx, vy, vz = (float(v) for v in v_cam)
    fx, fy = float(model.K[0, 0]), float(model.K[1, 1])
    dx = fx * (wy + vx / max(depth_m, 1e-3)) * exposure_s
    dy = fy * (-wx + vy / max(depth_m, 1e-3)) * exposure_s
    return dx, dy


__all__ = ["Headlight", "RenderSettings", "Label", "RenderOutput", "Renderer", "render", "blur_from_motion", "motion_blur",
           "line_kernel"]
