"""The synthetic source's render-ahead cache: its key, its build and its reading.

5 cameras x 25 Hz x 60 s of 1280x800 BGR would be 23 GB, and rendering it would take the machine the
demo wants to measure. So only every ``key_every``-th frame pose is rendered (a *keyframe*, 25 / 7 =
3.6 Hz per camera by default), with the motion blur of the robot's real motion at that instant, and
stored twice in NV12 (what camera drivers deliver; the sharpness score reads the Y plane in place
and only the frames the scheduler infers are converted to BGR; or BGR with ``format: bgr``): the
render itself and a *twin* whose Y plane is further smeared by a linear motion kernel (body sway
plus motion, ``blur.*``; it shares the keyframe's chroma); the LiDAR is stored as uint16 millimetre
range images. Memory: per keyframe 1.5 bytes/pixel (Y + UV) + 1 byte/pixel (twin Y) = 2.56 MB at
1280x800; the default 60 s route is 5 x 215 keyframes = 2.75 GB, plus 64 x 2048 x 2 B x 600 scans =
157 MB: 2.91 GB. Every array is an ``.npy`` file under the cache directory, which
:class:`RenderCache` memory-maps read-only (the pages live in the page cache, shared and
reclaimable; frames are views, zero copies). The cache is keyed by every parameter that changes its
content (:func:`cache_key`: seed, world, route, rates, rig cameras and LiDAR, the sim sources) and
:func:`build_cache` renders it into a temporary directory with ``workers`` processes and renames it
into place, so a run that is interrupted leaves nothing half-built. How the frames are replayed is
:mod:`sim.source`'s.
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
import numpy as np

from earlap.errors import UserError
from edge.sources.synthetic import SyntheticConfig
from sim.drive import route_objects

log = logging.getLogger(__name__)

CACHE_VERSION = 1


def default_cache_dir() -> Path:
    env = os.environ.get("EARLAP_CACHE")
    if env:
        return Path(env) / "synthetic"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "earlap" / "synthetic"


#: simulator modules that never run while a cache is built (the replay of a built cache, the numba
#: warm-up of `edge warmup`): a change to them does not change what a cache holds, so it must not
#: force a re-render of minutes
REPLAY_ONLY = frozenset({"source.py", "warmup.py"})


def fingerprint_files() -> list[Path]:
    """The simulator's source files whose bytes key the cache: every ``sim/*.py`` but the replay."""
    import sim as sim_pkg

    root = Path(sim_pkg.__file__).parent
    return [p for p in sorted(root.glob("*.py")) if p.name not in REPLAY_ONLY]


def _sim_fingerprint() -> str:
    h = hashlib.sha256()
    for p in fingerprint_files():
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


def timeline(cfg: SyntheticConfig, cycle_s: float, n_cams: int):
    """(frames, keyframes, scans) of one cycle and each camera's phase (s) within a frame period."""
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
    world, oab, _ = route_objects(cfg)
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
    _, K, _, phases = timeline(cfg, oab.cycle_s, len(cams))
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

        world, oab, speed = route_objects(cfg)
        frames, K, S, _ = timeline(cfg, oab.cycle_s, len(cameras))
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


class RenderCache:
    """A built cache directory, opened for replay: its manifest, memory-mapped arrays (with a plain
    read-only view per keyframe), labels and ground truth."""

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
