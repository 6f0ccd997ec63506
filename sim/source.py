"""The synthetic rig's replay: five cameras at 25 Hz, a 10 Hz LiDAR and odometry on a route through a
tunnel with artifacts (sim), with ground truth, as the daemon's source (:class:`SyntheticSource`).

**Replay.** The cameras deliver the render-ahead keyframes of :mod:`sim.rendercache` along the
drive of :mod:`sim.drive` at 25 Hz, each at its camera's phase: frame ``i`` is the keyframe itself
when ``i % key_every == 0``, otherwise the blurred twin of the last keyframe. Every frame is stamped
with the time its content was captured (the keyframe's, plus 1 ms per place in the group so stamps
stay unique), so the pose looked up at a frame's stamp is the pose its image shows, even while the
robot turns; the twins' stamps lag their delivery by up to 240 ms, like a buffering driver's. A
5.1 Hz scheduler window (about 5 frames) thus holds the sharp keyframe about 70 % of the time and
blurred twins always: the sharpness ranking is real. Frames are views of the memory-mapped cache,
so replaying costs the camera threads a sleep and a small object per frame; the LiDAR's range
images become organized points, and odometry is the drive's poses with optional dead-reckoning
drift. With ``route.loop`` the replay starts over at the end of a cycle.

**Faults** (``faults:``, times in seconds of replay): ``stall`` (a camera delivers nothing in
[start, end)), ``death`` (from start on, the camera's stream ends), ``corrupt`` (a ``fraction``
of its frames are broken: wrong shape, wrong dtype, None, NaN stamp), ``raise`` (the stream
raises at start; the daemon restarts it), ``block`` (the stream's thread blocks from start to end,
ignoring stop requests: a hung driver), ``dropout`` (the LiDAR delivers nothing in [start, end)),
``nan_points`` (a ``fraction`` of each scan's points are NaN).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path

import numba
import numpy as np

from earlap.errors import UserError
from edge.sources.base import CameraFrame, GroundTruth, Pacer, Pose, Scan, SourceLoader, SourceRunner, Stream, StreamInfo
from edge.sources.synthetic import FaultConfig, SyntheticConfig
from sim.drive import route_objects
from sim.rendercache import RenderCache, build_cache, timeline

log = logging.getLogger(__name__)

TWIN_DT = 0.001  # s: a twin's stamp after its keyframe's, per place in the group

__all__ = [
    "SyntheticConfig",
    "SyntheticSource",
    "SyntheticRunner",
]


def _faults_for(faults: list[FaultConfig], target: str) -> list[FaultConfig]:
    return [f for f in faults if f.target == target]


class _CameraStream(Stream):
    restartable = True

    def __init__(self, runner: "SyntheticRunner", name: str, index: int):
        m = runner.rig.cameras[name].model
        super().__init__(StreamInfo(name, "camera", runner.cfg.camera_hz, m.width, m.height,
                                    f"synthetic {runner.cfg.format} {m.width}x{m.height} @ {runner.cfg.camera_hz:g} Hz",
                                    pixel_format=runner.cfg.format))
        self.r = runner
        self.index = index
        self.faults = _faults_for(runner.cfg.faults, name)
        self._views = {k.split(".", 1)[1]: v for k, v in runner.cache.views.items() if k.split(".", 1)[0] == name}
        self.next_i = 0  # survives a restart: the stream resumes at the current time
        self._raised: set[int] = set()
        self.stats = {"delivered": 0, "skipped_late": 0, "corrupted": 0, "stalled": 0}

    def delivery_time(self, i: int) -> float:
        """When frame ``i`` is delivered, in replay seconds (25 Hz, the camera's phase)."""
        r = self.r
        cyc, li = divmod(i, r.frames_per_cycle)
        return cyc * r.cycle_s + li / r.cfg.camera_hz + r.phases[self.index]

    def frame_at(self, i: int) -> CameraFrame:
        """Frame ``i`` of the stream (deterministic; ``read()`` paces and applies the faults).

        Keyframe ``k`` is captured (rendered) at ``t_k``, the delivery time of frame ``k * key_every``;
        it is that frame, stamped ``t_k``. The other frames of its group are its blurred twin,
        stamped ``t_k + j * TWIN_DT`` (``j`` the frame's place in the group): the stamp says when
        the content was captured, so a pose looked up at the stamp is the pose the image shows
        (within ``j`` ms), and stamps stay unique and increasing.
        """
        r, cfg = self.r, self.r.cfg
        cyc, li = divmod(i, r.frames_per_cycle)
        ke = cfg.key_every
        k, j = divmod(li, ke)
        k = min(k, r.K - 1)
        sharp = j == 0
        stamp = self.delivery_time(cyc * r.frames_per_cycle + k * ke) + j * TWIN_DT
        v = self._views
        meta = {"key": k, "sharp": sharp, "delivered": self.delivery_time(i)}
        if cfg.format == "nv12":
            y = v["y"][k] if sharp else v["twin"][k]
            return CameraFrame(self.info.name, stamp, i, y, "nv12", v["uv"][k], meta=meta)
        img = v["bgr"][k] if sharp else v["twin"][k]
        return CameraFrame(self.info.name, stamp, i, img, "bgr", meta=meta)

    def _corrupt(self, f: CameraFrame, i: int) -> CameraFrame:
        self.stats["corrupted"] += 1
        kind = i % 4
        if kind == 0:
            f.image = f.image[: f.image.shape[0] // 2, :-3]  # wrong shape
            f.chroma = None
        elif kind == 1:
            f.image = f.image.astype(np.float32)  # wrong dtype
        elif kind == 2:
            f.image = None
        else:
            f.stamp = float("nan")
        f.meta["corrupt"] = True
        return f

    def read(self):
        r, cfg = self.r, self.r.cfg
        period = 1.0 / cfg.camera_hz
        while not self.stopped:
            i = self.next_i
            if not cfg.route.loop and i >= r.frames_per_cycle:
                return
            f = self.frame_at(i)
            t_rel = f.meta["delivered"]  # replay time (starts at 0)
            if not r.pacer.wait(t_rel, self._stop):
                return
            self.next_i = i + 1
            late = time.monotonic() - r.pacer.due(t_rel)
            if late > 2 * period / cfg.speed:
                self.stats["skipped_late"] += 1  # a driver's ring buffer drops what nobody read
                continue
            fault = next((x for x in self.faults if x.active(t_rel)), None)
            if fault is not None:
                if fault.kind == "stall":
                    self.stats["stalled"] += 1
                    continue
                if fault.kind == "death":
                    log.warning("synthetic camera %s: died at %.2f s (scripted fault)", self.info.name, t_rel)
                    return
                if fault.kind == "raise" and id(fault) not in self._raised:
                    self._raised.add(id(fault))
                    raise RuntimeError(f"synthetic camera {self.info.name}: driver error at {t_rel:.2f} s (scripted fault)")
                if fault.kind == "block" and id(fault) not in self._raised:
                    self._raised.add(id(fault))
                    hold = (fault.end_s - t_rel) / cfg.speed if fault.end_s is not None else 3600.0
                    log.warning("synthetic camera %s: blocking for %.1f s (scripted fault)", self.info.name, hold)
                    threading.Event().wait(max(hold, 0.0))  # ignores stop: a hung driver
                    self.next_i = int(math.ceil((fault.end_s if fault.end_s is not None else t_rel) * cfg.camera_hz))
                    continue
                if fault.kind == "corrupt" and (i * 0.6180339887) % 1.0 < fault.fraction:
                    f = self._corrupt(f, i)
            self.stats["delivered"] += 1
            yield f


@numba.njit(nogil=True, cache=True)
def _scan_points(rng_mm, rays, out):
    """Organized points of a uint16 millimetre range image along the beams' unit rays."""
    B, C = rng_mm.shape
    for b in range(B):
        for c in range(C):
            r = np.float32(rng_mm[b, c]) * np.float32(0.001)
            i = b * C + c
            out[i, 0] = rays[b, c, 0] * r
            out[i, 1] = rays[b, c, 1] * r
            out[i, 2] = rays[b, c, 2] * r


class _LidarStream(Stream):
    restartable = True

    def __init__(self, runner: "SyntheticRunner"):
        L = runner.rig.lidar
        super().__init__(StreamInfo(L.name, "lidar", runner.cfg.lidar_hz, L.columns, L.beams,
                                    f"synthetic {L.beams}x{L.columns} @ {runner.cfg.lidar_hz:g} Hz"))
        self.r = runner
        from sim.lidar import lidar_rays

        self.rays = np.ascontiguousarray(lidar_rays(L.beams, L.columns, *L.vfov_deg))
        # Compile (or load from numba's cache) the scan kernel now, on the cache's own array types
        # (a read-only memory-mapped range image): its first compile holds the GIL for ~250 ms, which
        # on a fresh checkout landed in the daemon's first scheduling period and made a 235 ms gap.
        if runner.cache.ranges.shape[0]:
            _scan_points(runner.cache.ranges[0], self.rays,
                         np.empty((self.rays.shape[0] * self.rays.shape[1], 3), np.float32))
        self.faults = _faults_for(runner.cfg.faults, "lidar")
        self.next_j = 0
        self.stats = {"delivered": 0, "dropped": 0}

    def read(self):
        r, cfg = self.r, self.r.cfg
        S = r.cache.ranges.shape[0]
        while not self.stopped:
            j = self.next_j
            cyc, lj = divmod(j, S)
            if not cfg.route.loop and j >= S:
                return
            stamp = cyc * r.cycle_s + lj / cfg.lidar_hz
            if not r.pacer.wait(stamp, self._stop):
                return
            self.next_j = j + 1
            if any(f.kind == "dropout" and f.active(stamp) for f in self.faults):
                self.stats["dropped"] += 1
                continue
            pts = np.empty((self.rays.shape[0] * self.rays.shape[1], 3), np.float32)
            _scan_points(r.cache.ranges[lj], self.rays, pts)
            nanf = next((f for f in self.faults if f.kind == "nan_points" and f.active(stamp)), None)
            if nanf is not None:
                step = max(1, int(round(1.0 / max(nanf.fraction, 1e-6))))
                pts[j % step :: step] = np.nan
            self.stats["delivered"] += 1
            yield Scan(stamp, j, pts, frame=r.rig.lidar.name, meta={"organized": True})


class _OdometryStream(Stream):
    def __init__(self, runner: "SyntheticRunner"):
        super().__init__(StreamInfo("odometry", "odometry", runner.cfg.odometry_hz, detail="synthetic route"))
        self.r = runner
        noise = runner.cfg.odometry_noise
        n = int(round(runner.cycle_s * runner.cfg.odometry_hz)) + 1
        true = runner.oab.poses(np.arange(n) / runner.cfg.odometry_hz)  # the whole cycle, once
        self.poses = true
        if noise.sigma_xy_per_m > 0 or noise.sigma_yaw_per_m > 0:
            # dead reckoning along the whole cycle (drift accumulates from the start)
            out = np.empty_like(true)
            out[0] = true[0]
            rng = np.random.default_rng(runner.cfg.seed + 7)
            for i in range(1, n):
                D = np.linalg.inv(true[i - 1]) @ true[i]
                dist = float(np.hypot(D[0, 3], D[1, 3])) + abs(math.atan2(D[1, 0], D[0, 0])) * 0.1
                dyaw = rng.normal(0.0, noise.sigma_yaw_per_m * dist)
                N = np.eye(4)
                N[:2, :2] = [[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]]
                N[:2, 3] = rng.normal(0.0, noise.sigma_xy_per_m * dist, 2)
                out[i] = out[i - 1] @ D @ N
            self.poses = out
        self.next_i = 0

    def read(self):
        r, cfg = self.r, self.r.cfg
        n = int(round(r.cycle_s * cfg.odometry_hz))
        while not self.stopped:
            i = self.next_i
            cyc, li = divmod(i, n)
            if not cfg.route.loop and i > n:
                return
            stamp = cyc * r.cycle_s + li / cfg.odometry_hz
            if not r.pacer.wait(stamp, self._stop):
                return
            self.next_i = i + 1
            yield Pose(stamp, self.poses[min(li, len(self.poses) - 1)], i)


class SyntheticRunner(SourceRunner):
    name = "synthetic"

    def __init__(self, cfg: SyntheticConfig, rig, cameras: list[str], cache_path: Path):
        self.cfg = cfg
        self.rig = rig
        self.cameras = cameras
        self.cache = RenderCache(cache_path, cameras, cfg.format)
        self.world, self.oab, self.speed_mps = route_objects(cfg)
        self.cycle_s = self.oab.cycle_s
        self.frames_per_cycle, self.K, self.S, self.phases = timeline(cfg, self.cycle_s, len(cameras))
        pacer = Pacer(cfg.speed, stamp0=0.0)  # the streams read it as self.r.pacer (set by SourceRunner)
        streams: list[Stream] = [_CameraStream(self, n, i) for i, n in enumerate(cameras)]
        if cfg.lidar and self.cache.ranges is not None:
            streams.append(_LidarStream(self))
        streams.append(_OdometryStream(self))
        seen = {}
        for n in cameras:
            seen[n] = sorted({lab["artifact_id"] for labs in self.cache.labels[n] for lab in labs})
        gt = GroundTruth(self.cache.gt["artifacts"], seen, labels=self.labels_of)
        super().__init__(streams, "synthetic", gt, pacer=pacer)

    def labels_of(self, camera: str, meta: dict) -> list[dict]:
        """Ground-truth labels (boxes in the frame's continuous pixels) of a delivered frame."""
        k = meta.get("key")
        if k is None:
            return []
        return self.cache.labels.get(camera, [])[int(k)]

    def describe(self) -> dict:
        d = super().describe()
        m = self.cache.manifest
        d.update({
            "cache": str(self.cache.path),
            "cache_bytes": m["total_bytes"],
            "cycle_s": self.cycle_s,
            "speed_mps": round(self.speed_mps, 3),
            "keyframes_per_camera": self.K,
            "key_every": self.cfg.key_every,
            "build_s": m.get("build_s"),
            "artifacts": len(self.cache.gt["artifacts"]),
        })
        return d


class SyntheticSource(SourceLoader):
    """``SyntheticSource(cfg, rig)()`` builds (or finds) the cache and opens the replay."""

    def __init__(self, cfg: SyntheticConfig, rig, progress: bool = True):
        self.cfg = cfg
        self.rig = rig
        self.progress = progress

    def __call__(self) -> SyntheticRunner:
        cfg, rig = self.cfg, self.rig
        names = list(rig.cameras) if cfg.cameras is None else list(cfg.cameras)
        unknown = [n for n in names if n not in rig.cameras]
        if unknown:
            raise UserError(f"synthetic source: cameras {unknown} are not in the rig (it has {', '.join(rig.cameras)}); "
                            "fix sources[].cameras")
        if not names:
            raise UserError("synthetic source: no cameras to simulate; list some in sources[].cameras or use a rig with cameras")
        if cfg.lidar and rig.lidar is None:
            raise UserError("synthetic source: lidar is true but the rig has no LiDAR; set lidar: false or add one to the rig")
        targets = set(names) | {"lidar", "odometry"}
        for f in cfg.faults:
            if f.target not in targets:
                raise UserError(f"synthetic source: fault target {f.target!r} is not a simulated camera, 'lidar' or 'odometry'")
        path = build_cache(cfg, rig, names, progress=self.progress)
        return SyntheticRunner(cfg, rig, names, path)


from sim.warmup import WARMUPS  # noqa: E402,F401  (edge warmup's simulator groups: edge.sources.simulator_warmups)
