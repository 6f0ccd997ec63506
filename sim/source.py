"""The synthetic rig: five cameras at 25 Hz, a 10 Hz LiDAR and odometry on a route through a
tunnel with artifacts (sim), with ground truth. Rendered ahead, replayed in real time.

**Route.** :func:`sim.make_route` drives ``route.length_m`` along the passage's centreline;
:class:`OutAndBack` drives it out, turns in place (``turn_deg_s``), and drives back, so a 30 m
route fills ``duration_s`` = 60 s and the return pass re-observes every artifact from the
other side with other cameras (a real test of the reconciler). With ``loop`` it starts over.

**Render ahead, replay cheaply.** 5 cameras x 25 Hz x 60 s of 1280x800 BGR would be 23 GB, and
rendering it would take the machine the demo wants to measure. So only every ``key_every``-th
frame pose is rendered (a *keyframe*, 25 / 7 = 3.6 Hz per camera by default). Each keyframe is
stored twice, in NV12 (what camera drivers deliver; the sharpness score reads the Y plane in
place and only the frames the scheduler infers are converted to BGR): the render itself, with the
motion blur of the robot's real motion at that instant, and a *twin* whose Y plane is further
smeared by a linear motion kernel (body sway plus motion, ``blur.*``; it shares the keyframe's
chroma). The 25 Hz stream is derived: frame ``i`` is the keyframe itself when ``i % key_every ==
0``, otherwise the twin of the last keyframe. Every frame is stamped with the time its content was
captured (the keyframe's, plus 1 ms per place in the group so stamps stay unique), so the pose
looked up at a frame's stamp is the pose its image shows, even while the robot turns; the twins'
stamps lag their delivery by up to 240 ms, like a buffering driver's. A 5.1 Hz scheduler window
(about 5 frames) thus holds the sharp keyframe about 70 % of the time and blurred twins always:
the sharpness ranking is real.

Memory: per keyframe 1.5 bytes/pixel (Y + UV) + 1 byte/pixel (twin Y) = 2.56 MB at 1280x800;
the default 60 s route is 5 x 215 keyframes = 2.75 GB, plus the LiDAR as uint16 range images
(64 x 2048 x 2 B x 600 scans = 157 MB): 2.91 GB. Everything is an ``.npy`` file under the cache
directory, memory-mapped read-only: the pages live in the page cache (shared, reclaimable),
frames are views (zero copies), and replaying costs the camera threads a sleep and a small object
per frame. The cache is keyed by every parameter that changes its content (seed, world, route,
rates, rig cameras and LiDAR, the sim sources), built into a temporary directory with
``workers`` processes and renamed into place, so a run that is interrupted leaves nothing
half-built.

**Faults** (``faults:``, times in seconds of replay): ``stall`` (a camera delivers nothing in
[start, end)), ``death`` (from start on, the camera's stream ends), ``corrupt`` (a ``fraction``
of its frames are broken: wrong shape, wrong dtype, None, NaN stamp), ``raise`` (the stream
raises at start; the daemon restarts it), ``block`` (the stream's thread blocks from start to end,
ignoring stop requests: a hung driver), ``dropout`` (the LiDAR delivers nothing in [start, end)),
``nan_points`` (a ``fraction`` of each scan's points are NaN).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numba
import numpy as np

from earlap.errors import UserError
from edge.sources.base import CameraFrame, GroundTruth, Pacer, Pose, Scan, SourceLoader, SourceRunner, Stream, StreamInfo
from edge.sources.synthetic import FaultConfig, SyntheticConfig

log = logging.getLogger(__name__)

CACHE_VERSION = 1
TWIN_DT = 0.001  # s: a twin's stamp after its keyframe's, per place in the group

__all__ = [
    "SyntheticConfig",
    "SyntheticSource",
    "SyntheticRunner",
    "OutAndBack",
    "build_cache",
    "cache_key",
    "default_cache_dir",
]


def default_cache_dir() -> Path:
    env = os.environ.get("EARLAP_CACHE")
    if env:
        return Path(env) / "synthetic"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "earlap" / "synthetic"


# ----------------------------------------------------------------------------------------------
# the route: out, turn, back


def _smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class OutAndBack:
    """Timed base poses: ``route`` out, a turn in place, ``route`` back (see the module doc)."""

    def __init__(self, route, turn_s: float, out_and_back: bool = True):
        self.route = route
        self.out_s = float(route.duration)
        self.turn_s = float(turn_s) if out_and_back else 0.0
        self.out_and_back = out_and_back
        self.cycle_s = self.out_s + (self.turn_s + self.out_s if out_and_back else 0.0)

    def pose(self, t: float) -> np.ndarray:
        """T_world_base at time t within one cycle (clamped)."""
        r = self.route
        t = min(max(float(t), 0.0), self.cycle_s)
        if t <= self.out_s or not self.out_and_back:
            return r.pose(r.t0 + min(t, self.out_s))
        if t <= self.out_s + self.turn_s:
            T = r.pose(r.t0 + self.out_s)
            yaw = math.pi * _smoothstep((t - self.out_s) / self.turn_s)
        else:
            T = r.pose(r.t0 + self.out_s - (t - self.out_s - self.turn_s))
            yaw = math.pi
        c, s = math.cos(yaw), math.sin(yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = T.copy()
        T[:3, :3] = T[:3, :3] @ Rz
        return T

    def poses(self, times) -> np.ndarray:
        """(N,4,4) T_world_base at many times within one cycle (vectorized :meth:`pose`)."""
        r = self.route
        t = np.clip(np.asarray(times, dtype=np.float64), 0.0, self.cycle_s)
        out_leg = t <= self.out_s if self.out_and_back else np.ones(t.shape, bool)
        turn = (~out_leg) & (t <= self.out_s + self.turn_s)
        back = ~(out_leg | turn)
        route_t = np.where(out_leg, np.minimum(t, self.out_s), np.where(turn, self.out_s, self.out_s - (t - self.out_s - self.turn_s)))
        T = r.poses(r.t0 + route_t)
        u = np.clip((t - self.out_s) / max(self.turn_s, 1e-9), 0.0, 1.0)
        yaw = np.where(turn, np.pi * u * u * (3.0 - 2.0 * u), np.where(back, np.pi, 0.0))
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.zeros((len(t), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        T[:, :3, :3] = T[:, :3, :3] @ Rz
        return T

    def velocity(self, t: float, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(linear velocity of the base origin, angular velocity), world frame."""
        a, b = self.pose(t - dt), self.pose(t + dt)
        v = (b[:3, 3] - a[:3, 3]) / (2 * dt)
        dR = b[:3, :3] @ a[:3, :3].T
        angle = math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1) / 2)))
        if angle < 1e-9:
            return v, np.zeros(3)
        axis = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * math.sin(angle))
        return v, axis * angle / (2 * dt)


def _route_objects(cfg: SyntheticConfig):
    from sim.route import make_route
    from sim.world import make_world

    rc = cfg.route
    length = cfg.world.length_m or max(20.0, rc.start_m + rc.length_m + 8.0)
    if rc.start_m + rc.length_m > length - 0.5:
        raise UserError(
            f"synthetic source: route start_m + length_m = {rc.start_m + rc.length_m:g} m does not fit the "
            f"{length:g} m passage (world.length_m); make the world longer or the route shorter"
        )
    world = make_world(cfg.seed, cfg.world.kind, length_m=length, n_artifacts=cfg.world.n_artifacts,
                       n_distractors=cfg.world.n_distractors, clutter=cfg.world.clutter)
    turn_s = 180.0 / rc.turn_deg_s if rc.out_and_back else 0.0
    drive_s = rc.duration_s - turn_s
    if drive_s <= 0:
        raise UserError(f"synthetic source: route.duration_s {rc.duration_s:g} s leaves no time to drive "
                        f"after a {turn_s:g} s turn; raise duration_s or turn_deg_s")
    speed = (2.0 if rc.out_and_back else 1.0) * rc.length_m / drive_s
    route = make_route(world, speed, start_m=rc.start_m, end_m=rc.start_m + rc.length_m)
    return world, OutAndBack(route, turn_s, rc.out_and_back), speed


# ----------------------------------------------------------------------------------------------
# the cache


def _sim_fingerprint() -> str:
    import sim as sim_pkg

    h = hashlib.sha256()
    root = Path(sim_pkg.__file__).parent
    for p in sorted(root.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _rig_fingerprint(rig, cameras: list[str]) -> dict:
    out = {"cameras": {}}
    for name in cameras:
        cam = rig.cameras[name]
        kind, params = cam.model.params_array()
        out["cameras"][name] = {
            "kind": int(kind), "params": [round(float(v), 9) for v in params],
            "size": [cam.model.width, cam.model.height],
            "T": [round(float(v), 9) for v in np.asarray(cam.T_base_camera).ravel()],
        }
    if rig.lidar is not None:
        L = rig.lidar
        out["lidar"] = {"beams": L.beams, "columns": L.columns, "vfov": list(L.vfov_deg), "range": L.range_m,
                        "min": L.min_range_m, "T": [round(float(v), 9) for v in np.asarray(L.T_base_lidar).ravel()]}
    return out


def _content_params(cfg: SyntheticConfig, rig, cameras: list[str]) -> dict:
    d = cfg.model_dump(exclude={"cache_dir", "workers", "speed", "faults", "cameras", "odometry_hz"})
    d["cameras"] = cameras
    d["rig"] = _rig_fingerprint(rig, cameras)
    d["cache_version"] = CACHE_VERSION
    d["sim"] = _sim_fingerprint()
    return d


def cache_key(cfg: SyntheticConfig, rig, cameras: list[str]) -> str:
    blob = json.dumps(_content_params(cfg, rig, cameras), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


def _timeline(cfg: SyntheticConfig, cycle_s: float, n_cams: int):
    frames = int(round(cycle_s * cfg.camera_hz))
    keys = -(-frames // cfg.key_every)  # ceil: the last frames' "next keyframe" is clamped to the last
    scans = int(round(cycle_s * cfg.lidar_hz))
    phases = [c / (cfg.camera_hz * max(n_cams, 1)) for c in range(n_cams)]
    return frames, keys, scans, phases


def _line_kernel(dx: float, dy: float) -> np.ndarray:
    n = int(math.ceil(max(abs(dx), abs(dy)))) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    L = math.hypot(dx, dy)
    ux, uy = (dx / L, dy / L) if L > 0 else (1.0, 0.0)
    for s in np.linspace(-L / 2, L / 2, max(2 * n, 2)):
        x, y = c + s * ux, c + s * uy
        xi, yi = int(round(x)), int(round(y))
        if 0 <= xi < n and 0 <= yi < n:
            k[yi, xi] += 1
    return k / k.sum()


def _bgr_to_nv12(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = bgr.shape[:2]
    i420 = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
    y = i420[:h]
    u = i420[h : h + h // 4].reshape(h // 2, w // 2)
    v = i420[h + h // 4 :].reshape(h // 2, w // 2)
    return y, np.stack([u, v], axis=-1)


@functools.lru_cache(maxsize=2)
def _worker_scene(tmp: str, cfg_json: str):
    """(cfg, rig, world, route, cameras) of a build, made once per worker process (a memo)."""
    from calib import load_rig

    cfg = SyntheticConfig.model_validate_json(cfg_json)
    rig = load_rig(Path(tmp) / "rig.yaml")
    world, oab, _ = _route_objects(cfg)
    cams = json.loads((Path(tmp) / "cameras.json").read_text())
    return cfg, rig, world, oab, cams


@functools.lru_cache(maxsize=8)
def _worker_renderer(tmp: str, cfg_json: str, cam_name: str):
    from sim.render import Renderer

    return Renderer(_worker_scene(tmp, cfg_json)[1].cameras[cam_name].model)


def _render_task(args) -> dict:
    """Render one camera's keyframes [k0, k1) into the cache's memory maps (worker process)."""
    tmp, cfg_json, cam_name, k0, k1 = args
    from sim.render import RenderSettings, blur_from_motion

    cfg, rig, world, oab, cams = _worker_scene(tmp, cfg_json)
    c = cams.index(cam_name)
    cam = rig.cameras[cam_name]
    model = cam.model
    _, K, _, phases = _timeline(cfg, oab.cycle_s, len(cams))
    r = _worker_renderer(tmp, cfg_json, cam_name)
    scale = model.width / 1280.0
    if cfg.format == "nv12":
        y = np.load(Path(tmp) / f"{cam_name}.y.npy", mmap_mode="r+")
        uv = np.load(Path(tmp) / f"{cam_name}.uv.npy", mmap_mode="r+")
        tw = np.load(Path(tmp) / f"{cam_name}.twin.npy", mmap_mode="r+")
    else:
        y = np.load(Path(tmp) / f"{cam_name}.bgr.npy", mmap_mode="r+")
        tw = np.load(Path(tmp) / f"{cam_name}.twin.npy", mmap_mode="r+")
    labels = {}
    p_bc = cam.T_base_camera[:3, 3]
    for k in range(k0, k1):
        t = k * cfg.key_every / cfg.camera_hz + phases[c]
        T_wb = oab.pose(t)
        T_wc = T_wb @ cam.T_base_camera
        v_w, w_w = oab.velocity(t)
        R_wc = T_wc[:3, :3]
        v_cam_w = v_w + np.cross(w_w, T_wb[:3, :3] @ p_bc)
        bx, by = blur_from_motion(model, R_wc.T @ w_w, R_wc.T @ v_cam_w, cfg.blur.exposure_s, depth_m=4.0)
        if math.hypot(bx, by) < 1.0:
            bx = by = 0.0
        seed = int(hashlib.sha256(f"{cfg.seed}/{cam_name}/{k}".encode()).hexdigest()[:15], 16)
        st = RenderSettings(motion_blur_px=(bx, by), noise_seed=seed)
        out = r.render(world, T_wc, st)
        rng = np.random.default_rng(seed)
        ang = rng.uniform(0, 2 * math.pi)
        mag = max(cfg.blur.min_px, scale * cfg.blur.sway_px * rng.uniform(0.4, 1.0))
        tx, ty = bx + mag * math.cos(ang), by + mag * math.sin(ang)
        kern = _line_kernel(tx, ty)
        if cfg.format == "nv12":
            yy, uu = _bgr_to_nv12(out.image)
            y[k] = yy
            uv[k] = uu
            tw[k] = cv2.filter2D(yy, -1, kern, borderType=cv2.BORDER_REFLECT_101)
        else:
            y[k] = out.image
            tw[k] = cv2.filter2D(out.image, -1, kern, borderType=cv2.BORDER_REFLECT_101)
        # labels in the detector's continuous pixel frame (the image spans [0, W] x [0, H])
        labels[k] = [
            {"cls": lab.cls, "artifact_id": lab.artifact_id, "distance_m": round(lab.distance_m, 3),
             "visible": round(lab.visible_fraction, 3), "box": [round(v + 0.5, 2) for v in lab.box_xyxy]}
            for lab in out.labels
        ]
    for a in (y, tw) + ((uv,) if cfg.format == "nv12" else ()):
        a.flush()
    return {"camera": cam_name, "labels": labels}


def _scan_task(args) -> int:
    tmp, cfg_json, j0, j1 = args
    from sim.lidar import simulate_scan

    cfg, rig, world, oab, _ = _worker_scene(tmp, cfg_json)
    rng_img = np.load(Path(tmp) / "lidar.range.npy", mmap_mode="r+")
    L = rig.lidar
    for j in range(j0, j1):
        t = j / cfg.lidar_hz
        T_wl = oab.pose(t) @ L.T_base_lidar
        seed = int(hashlib.sha256(f"{cfg.seed}/lidar/{j}".encode()).hexdigest()[:15], 16)
        pts, ring, col = simulate_scan(world, T_wl, L, with_index=True, noise_seed=seed, min_range=L.min_range_m)
        r = np.linalg.norm(pts.astype(np.float64), axis=1)
        img = np.zeros((L.beams, L.columns), np.uint16)
        img[ring.astype(np.int64), col.astype(np.int64)] = np.clip(np.round(r * 1000.0), 0, 65535).astype(np.uint16)
        rng_img[j] = img
    rng_img.flush()
    return j1 - j0


def _run_task(task):
    kind, args = task
    return kind, (_render_task(args) if kind == "render" else _scan_task(args))


def build_cache(cfg: SyntheticConfig, rig, cameras: list[str], *, progress: bool = True) -> Path:
    """Render the keyframes and scans (if not cached yet) and return the cache directory."""
    key = cache_key(cfg, rig, cameras)
    root = Path(cfg.cache_dir).expanduser() if cfg.cache_dir else default_cache_dir()
    final = root / key
    if (final / "manifest.json").is_file():
        return final
    try:
        root.mkdir(parents=True, exist_ok=True)
        _remove_stale_builds(root)
        tmp = Path(tempfile.mkdtemp(prefix=f".build-{key}-{os.getpid()}-", dir=root))
    except OSError as exc:
        raise UserError(f"synthetic source: cannot create the cache directory {root} ({exc.strerror}); "
                        "set cache_dir to a writable folder") from None
    t_start = time.monotonic()
    restore = _sigterm_as_interrupt()
    try:
        from calib import save_rig

        world, oab, speed = _route_objects(cfg)
        frames, K, S, _ = _timeline(cfg, oab.cycle_s, len(cameras))
        save_rig(rig, tmp / "rig.yaml")
        (tmp / "cameras.json").write_text(json.dumps(cameras))
        arrays = {}
        for name in cameras:
            m = rig.cameras[name].model
            W, H = m.width, m.height
            if cfg.format == "nv12":
                if W % 2 or H % 2:
                    raise UserError(f"synthetic source: camera {name!r} is {W}x{H}; NV12 needs an even width and height "
                                    "(or set format: bgr)")
                specs = {"y": (K, H, W), "uv": (K, H // 2, W // 2, 2), "twin": (K, H, W)}
            else:
                specs = {"bgr": (K, H, W, 3), "twin": (K, H, W, 3)}
            for kind, shape in specs.items():
                a = np.lib.format.open_memmap(tmp / f"{name}.{kind}.npy", mode="w+", dtype=np.uint8, shape=shape)
                arrays[f"{name}.{kind}"] = int(a.nbytes)
                del a
        if cfg.lidar and rig.lidar is not None:
            a = np.lib.format.open_memmap(tmp / "lidar.range.npy", mode="w+", dtype=np.uint16,
                                          shape=(S, rig.lidar.beams, rig.lidar.columns))
            arrays["lidar.range"] = int(a.nbytes)
            del a
        total = sum(arrays.values())
        log.info("synthetic source: rendering %d keyframes x %d cameras and %d scans into %s (%.2f GB)",
                 K, len(cameras), S if cfg.lidar else 0, final, total / 1e9)
        cfg_json = cfg.model_dump_json()
        chunk = 25
        tasks = [("render", (str(tmp), cfg_json, name, k0, min(k0 + chunk, K))) for name in cameras for k0 in range(0, K, chunk)]
        if cfg.lidar and rig.lidar is not None:
            tasks += [("scan", (str(tmp), cfg_json, j0, min(j0 + 50, S))) for j0 in range(0, S, 50)]
        labels: dict[str, dict[int, list]] = {name: {} for name in cameras}
        workers = cfg.workers or os.cpu_count() or 1
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc="rendering the synthetic rig", unit="chunk", disable=not progress)

        def take(kind, res):
            if kind == "render":
                labels[res["camera"]].update(res["labels"])
            bar.update(1)

        if workers <= 1 or len(tasks) <= 1:
            for kind, args in tasks:
                take(kind, _render_task(args) if kind == "render" else _scan_task(args))
        else:
            import multiprocessing

            pool = multiprocessing.get_context("spawn").Pool(min(workers, len(tasks)))
            try:
                for kind, res in pool.imap_unordered(_run_task, tasks):
                    take(kind, res)
            except BaseException:
                pool.terminate()  # interrupted or failed: stop the workers now, not after the queue
                raise
            else:
                pool.close()
            finally:
                pool.join()
        bar.close()
        gt = {
            "artifacts": [
                {"id": int(o.id), "cls": int(o.cls), "name": o.name, "position": [float(v) for v in o.position],
                 "placement": o.placement}
                for o in world.artifacts
            ],
        }
        (tmp / "labels.json").write_text(json.dumps({n: [labels[n].get(k, []) for k in range(K)] for n in cameras}))
        (tmp / "gt.json").write_text(json.dumps(gt))
        manifest = {
            "key": key,
            "params": _content_params(cfg, rig, cameras),
            "cycle_s": oab.cycle_s,
            "speed_mps": speed,
            "frames_per_cycle": frames,
            "keyframes": K,
            "scans": S if cfg.lidar else 0,
            "bytes": arrays,
            "total_bytes": total,
            "build_s": round(time.monotonic() - t_start, 2),
            "workers": workers,
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        try:
            os.rename(tmp, final)
        except OSError:
            if (final / "manifest.json").is_file():  # another process built it meanwhile
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                raise
        log.info("synthetic source: cache built in %.1f s", time.monotonic() - t_start)
        return final
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        restore()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_builds(root: Path) -> None:
    """Remove ``.build-<key>-<pid>-*`` folders whose builder process is gone (killed mid-build)."""
    for d in root.glob(".build-*"):
        parts = d.name.split("-")
        try:
            pid = int(parts[2])
        except (IndexError, ValueError):
            continue
        if not _pid_alive(pid):
            log.info("synthetic source: removing %s, left by a build that was killed", d)
            shutil.rmtree(d, ignore_errors=True)


def _sigterm_as_interrupt():
    """While rendering, SIGTERM raises KeyboardInterrupt (so the temporary build is removed);
    returns the function that restores the previous handler. No-op outside the main thread."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def on_term(signum, frame):
        raise KeyboardInterrupt("SIGTERM while rendering the synthetic cache")

    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except (ValueError, OSError):
        return lambda: None
    return lambda: signal.signal(signal.SIGTERM, old)


# ----------------------------------------------------------------------------------------------
# replay


class _Cache:
    def __init__(self, path: Path, cameras: list[str], fmt: str):
        self.path = path
        self.manifest = json.loads((path / "manifest.json").read_text())
        self.arrays: dict[str, np.ndarray] = {}
        self.views: dict[str, list[np.ndarray]] = {}  # per keyframe, plain read-only ndarray views
        for name in cameras:
            for kind in (("y", "uv", "twin") if fmt == "nv12" else ("bgr", "twin")):
                a = np.load(path / f"{name}.{kind}.npy", mmap_mode="r")
                self.arrays[f"{name}.{kind}"] = a
                base = np.asarray(a)  # an ndarray on the same mapping: no memmap subclass per frame
                self.views[f"{name}.{kind}"] = [base[k] for k in range(base.shape[0])]
        lp = path / "lidar.range.npy"
        self.ranges = np.load(lp, mmap_mode="r") if lp.is_file() else None
        self.labels = json.loads((path / "labels.json").read_text())
        self.gt = json.loads((path / "gt.json").read_text())

    @property
    def nbytes(self) -> int:
        return int(self.manifest["total_bytes"])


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
        self.cache = _Cache(cache_path, cameras, cfg.format)
        self.world, self.oab, self.speed_mps = _route_objects(cfg)
        self.cycle_s = self.oab.cycle_s
        self.frames_per_cycle, self.K, self.S, self.phases = _timeline(cfg, self.cycle_s, len(cameras))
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
