"""Synthetic detection datasets: scene sampling and the upstream-YOLO-format writer.

Every group of four consecutive images shares a dressed passage (60 % drift, 40 % cave, with
its clutter); each image sees it through one camera of the rig from its own robot pose, with
0..6 artifacts placed where that camera looks (1 to 25 m away), some partly hidden behind an
occluder, distractors, and its own light and sensor settings. Image ``i`` of split ``s`` is a
pure function of ``(seed, s, i)``: its passage is seeded with ``(seed, split index, 2^40,
i // 4)`` and everything else with ``(seed, split index, i)``, so the worker count, order and
machine load never change a pixel.

:func:`synthesize` writes ``images/{split}/*.jpg``, ``labels/{split}/*.txt``, ``data.yaml``,
``meta/{split}.jsonl`` and ``meta/synth.json`` into a temporary folder next to the output and
renames it at the end. ``edge-models synth`` (models/synth.py) is its command line.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edge.artifacts import ARTIFACTS, NAMES
from sim import kernels as G
from sim import shapes as S
from sim.render import Headlight, Renderer, RenderSettings, blur_from_motion
from sim.world import World
from sim.worldgen import dress, passage, place_object

SPLITS = ("train", "val", "test")

# ---- the scene distribution (documented in docs/sim.md) ----------------------------------------
P_TUNNEL = 0.6
P_VIEW_ALONG = 0.75  # the camera looks along the passage (half forward, half back), else anywhere
GROUP = 4  # consecutive images share one dressed passage (seen from other poses, with other artifacts)
N_ARTIFACTS_P = (0.10, 0.30, 0.25, 0.17, 0.12, 0.04, 0.02)  # P(0), P(1) .. P(6) artifacts per image
DISTANCE_BANDS = ((1.0, 5.0, 0.35), (5.0, 12.0, 0.35), (12.0, 25.0, 0.30))  # (lo, hi, probability) m
PLACEMENT_P = {"floor": 0.5, "wall": 0.3, "ledge": 0.2}
P_OCCLUDER = 0.35  # per artifact: an occluder put on the line of sight
N_DISTRACTORS_P = (0.3, 0.35, 0.25, 0.1)  # distractors placed in view


def sample_distance(rng) -> float:
    bands = DISTANCE_BANDS
    i = int(rng.choice(len(bands), p=[b[2] for b in bands]))
    return float(rng.uniform(bands[i][0], bands[i][1]))


def sample_settings(rng, model) -> tuple[RenderSettings, dict]:
    """Light and sensor settings for one image (and extras: the JPEG quality)."""
    n_lights = 1 if rng.random() < 0.7 else 2
    lights = []
    for i in range(n_lights):
        inner = rng.uniform(15.0, 32.0)
        pos = (rng.uniform(-0.15, 0.15) if i else 0.0, rng.uniform(-0.12, -0.03), 0.0)
        yaw = math.radians(rng.uniform(-15, 15)) if i else math.radians(rng.normal(0, 3))
        pitch = math.radians(rng.normal(0, 4))
        d = (math.sin(yaw), math.sin(pitch), math.cos(yaw) * math.cos(pitch))
        lights.append(Headlight(
            position=pos, direction=d, power=float(rng.uniform(0.6, 1.5)) / n_lights,
            color_bgr=tuple(float(v) for v in (rng.uniform(0.8, 1.0), rng.uniform(0.9, 1.0), rng.uniform(0.9, 1.0))),
            inner_deg=float(inner), outer_deg=float(inner + rng.uniform(20.0, 45.0)), spill=float(rng.uniform(0.01, 0.08)),
        ))
    blur = (0.0, 0.0)
    if rng.random() < 0.4:
        omega = (rng.normal(0, 0.2), rng.normal(0, 0.6), 0.0)  # camera frame: pitch, yaw rates (rad/s)
        blur = blur_from_motion(model, omega, exposure_s=float(rng.uniform(1 / 120, 1 / 30)))
        n = math.hypot(*blur)
        if n > 20.0:
            blur = (blur[0] * 20.0 / n, blur[1] * 20.0 / n)
    st = RenderSettings(
        headlights=tuple(lights),
        ambient=float(math.exp(rng.uniform(math.log(3e-4), math.log(5e-3)))),
        haze=float(rng.uniform(0.0, 0.03)),
        backscatter=float(rng.uniform(0.0, 0.002)) if rng.random() < 0.3 else 0.0,
        ae_target=float(rng.uniform(0.05, 0.14)),
        ev=float(np.clip(rng.normal(0.0, 0.6), -1.5, 1.5)),
        gain=float(math.exp(rng.uniform(0.0, math.log(16.0)))),
        read_noise=float(rng.uniform(2.0, 6.0)),
        white_balance=(float(rng.uniform(0.9, 1.1)), 1.0, float(rng.uniform(0.9, 1.1))),
        vignetting=float(rng.uniform(0.2, 0.6)),
        motion_blur_px=(float(blur[0]), float(blur[1])),
        defocus_sigma=float(rng.uniform(0.4, 1.2)) if rng.random() < 0.3 else 0.0,
        noise_seed=int(rng.integers(0, 2**63 - 1)),
    )
    return st, {"jpeg_quality": int(rng.integers(70, 96))}


@dataclass
class Scene:
    world: World
    camera: str
    T_world_base: np.ndarray
    T_world_camera: np.ndarray
    settings: RenderSettings
    jpeg_quality: int
    placed: list  # ids of the artifacts placed for this view


def _rot_rpy(roll, pitch, yaw) -> np.ndarray:
    return S.rot_z(yaw) @ S.rot_y(pitch) @ S.rot_x(roll)


def _sees(world: World, model, T_cw_R, o, obj) -> bool:
    """The object's centre is in the image and not hidden by the passage itself."""
    Pc = (obj.position - o) @ T_cw_R
    _, m = model.visible(Pc[None])
    if not bool(m[0]):
        return False
    d = obj.position - o
    dist = float(np.linalg.norm(d))
    t, _ = world.cast(o[None], (d / dist)[None], objects=False)
    return bool(t[0] >= dist - obj.radius * 0.5)


def _place_in_view(world, rng, model, rays, Rwc, o, shape, role, name, cls, dist, placement, tries=12):
    H, W = rays.shape[:2]
    n_try = 0
    for _ in range(4 * tries):
        if n_try == tries:
            break
        u = int(rng.uniform(0.04, 0.96) * W)
        v = int(rng.uniform(0.25, 0.97) * H) if placement == "floor" else int(rng.uniform(0.1, 0.95) * H)
        ray = rays[min(v, H - 1), min(u, W - 1)].astype(np.float64)
        if not np.all(np.isfinite(ray)):
            continue
        dw = Rwc @ ray
        # a ray that meets a wall (not the floor) well before the distance cannot show it there
        t, _ = world.cast(o[None], dw[None], objects=False)
        if t[0] < dist - 1.0 and o[2] + t[0] * dw[2] > 0.15:
            continue
        n_try += 1
        P = o + dist * dw
        s, lat, _ = world.locate(P)
        n0 = len(world.objects)
        side = 1 if lat >= 0 else -1
        obj = place_object(world, rng, shape, role, name, cls, s, placement, side=side,
                           lateral=lat if placement == "floor" else None)
        if obj is None:
            continue
        if float(np.linalg.norm(obj.position - o)) < 0.8 or not _sees(world, model, Rwc, o, obj):
            world.truncate(n0)
            continue
        return obj
    return None


def _add_occluder(world, rng, o, obj) -> None:
    """A rock (or another object) on the line of sight, offset so it hides part of ``obj``."""
    d = obj.position - o
    dist = float(np.linalg.norm(d))
    if dist < 1.6:
        return
    f = rng.uniform(0.35, 0.8)
    P = o + f * d
    side = np.array([-d[1], d[0], 0.0])
    side /= max(np.linalg.norm(side), 1e-9)
    r_obj = obj.radius
    u = rng.random()
    if u < 0.6:
        shape = S.rock(rng, float(np.clip(rng.uniform(0.6, 1.4) * r_obj * f + 0.1, 0.12, 0.8)),
                       world.sec[G.SEC_WALL : G.SEC_WALL + 3])
        name, role = "rock", "clutter"
    elif u < 0.8:
        name = str(rng.choice(list(S.DISTRACTOR_BUILDERS)))
        shape, role = S.DISTRACTOR_BUILDERS[name](rng), "distractor"
    else:
        shape = S.timber_post(rng, min(world.sec[G.SEC_HW], 2.5))
        name, role = "timber", "clutter"
    r_occ = float(np.hypot(*shape.extents[:2]) / 2)
    P = P + side * (r_occ + r_obj * f) * rng.uniform(-0.8, 0.8)
    if float(np.linalg.norm(P - o)) < 0.7 or shape.extents[2] < 0.05:
        return
    s, lat, _ = world.locate(P)
    place_object(world, rng, shape, role, name, -1, s, "floor", lateral=lat, check_free=False)


def sample_passage(rng) -> World:
    """A dressed passage: 60 % mine drift, 40 % cave, 50..70 m, clutter density 0.4..1.5."""
    kind = "tunnel" if rng.random() < P_TUNNEL else "cave"
    pts, sec = passage(rng, kind, float(rng.uniform(50.0, 70.0)))
    world = World(kind, pts, sec)
    dress(world, rng, clutter=float(rng.uniform(0.4, 1.5)))
    return world


def sample_scene(rng, rig, cameras: dict, rays: dict, base: World | None = None) -> Scene:
    """One random scene for one of ``cameras`` (name -> CameraModel at the output size; ``rays``
    their ray grids), in a copy of ``base`` (default: a new :func:`sample_passage`)."""
    world = (base or sample_passage(rng)).copy()
    names = list(cameras)
    cam_name = names[int(rng.integers(len(names)))]
    model = cameras[cam_name]
    cam = rig.cameras[cam_name]
    # the view first: mostly along the passage (forward, or back from its far end), turning the
    # robot so that this camera looks that way; otherwise any heading (walls close by)
    L = world.length
    u = rng.random()
    if u < P_VIEW_ALONG / 2:
        s_b, target = float(rng.uniform(5.0, 15.0)), 0.0
    elif u < P_VIEW_ALONG:
        s_b, target = float(rng.uniform(L - 15.0, L - 5.0)), math.pi
    else:
        s_b, target = float(rng.uniform(5.0, L - 5.0)), None
    p0, f, l = world.frame_at(s_b)
    room = min(world.floor_half_width(s_b, 1, 0.6), world.floor_half_width(s_b, -1, 0.6)) - 0.5
    lat = float(rng.uniform(-1, 1) * max(room, 0.0) * 0.6)
    axis = cam.T_base_camera[:3, 2]  # the camera's optical axis in the base frame
    if target is None:
        heading = float(rng.uniform(-math.pi, math.pi))
    else:
        heading = math.atan2(f[1], f[0]) + target - math.atan2(axis[1], axis[0]) + math.radians(rng.normal(0.0, 20.0))
    T_wb = np.eye(4)
    T_wb[:3, :3] = _rot_rpy(math.radians(rng.normal(0, 2.5)), math.radians(rng.normal(0, 3.0)), heading)
    T_wb[:3, 3] = p0 + lat * l + np.array([0.0, 0.0, rng.uniform(0.0, 0.35)])
    T_wc = T_wb @ cam.T_base_camera
    Rwc, o = T_wc[:3, :3], T_wc[:3, 3]
    # the robot's own space stays free of clutter
    base_xy = T_wb[:2, 3]
    world.remove_objects([obj.id for obj in world.objects
                          if np.linalg.norm(obj.position[:2] - base_xy) < obj.radius + 0.6 and obj.name != "rail"
                          and obj.name != "sleeper"])
    placed = []
    n_art = int(rng.choice(len(N_ARTIFACTS_P), p=N_ARTIFACTS_P))
    for _ in range(n_art):
        cls = int(rng.integers(len(ARTIFACTS)))
        name = NAMES[cls]
        placement = str(rng.choice(list(PLACEMENT_P), p=list(PLACEMENT_P.values())))
        obj = _place_in_view(world, rng, model, rays[cam_name], Rwc, o, S.ARTIFACT_BUILDERS[name](rng),
                             "artifact", name, cls, sample_distance(rng), placement)
        if obj is None:
            continue
        placed.append(obj.id)
        if rng.random() < P_OCCLUDER:
            _add_occluder(world, rng, o, obj)
    for _ in range(int(rng.choice(len(N_DISTRACTORS_P), p=N_DISTRACTORS_P))):
        name = str(rng.choice(list(S.DISTRACTOR_BUILDERS)))
        _place_in_view(world, rng, model, rays[cam_name], Rwc, o, S.DISTRACTOR_BUILDERS[name](rng), "distractor",
                       name, -1, float(rng.uniform(1.5, 20.0)), str(rng.choice(["floor", "wall"])))
    settings, extra = sample_settings(rng, model)
    return Scene(world, cam_name, T_wb, T_wc, settings, extra["jpeg_quality"], placed)


# ---- one image --------------------------------------------------------------------------------


class _Worker:
    """Per-process state: the rig, the output-size camera models, one Renderer per camera."""

    def __init__(self, rig, cameras: dict, seed: int, out_dir: str):
        self.rig = rig
        self.cameras = cameras
        self.seed = int(seed)
        self.out = Path(out_dir)
        self.renderers = {}
        self.rays = {name: m.ray_grid() for name, m in cameras.items()}
        self._base_key = None
        self._base = None

    def base(self, split: str, index: int) -> World:
        """The dressed passage of ``index``'s group (built once per group and process)."""
        key = (split, index // GROUP)
        if key != self._base_key:
            rng = np.random.default_rng([self.seed, SPLITS.index(split), 1 << 40, key[1]])
            self._base, self._base_key = sample_passage(rng), key
        return self._base

    def renderer(self, name):
        if name not in self.renderers:
            self.renderers[name] = Renderer(self.cameras[name])
        return self.renderers[name]

    def item(self, split: str, index: int) -> dict:
        t0 = time.perf_counter()
        c0 = time.process_time()
        rng = np.random.default_rng([self.seed, SPLITS.index(split), int(index)])
        scene = sample_scene(rng, self.rig, self.cameras, self.rays, self.base(split, index))
        model = self.cameras[scene.camera]
        out = self.renderer(scene.camera).render(scene.world, scene.T_world_camera, scene.settings, rng)
        stem = f"{split}_{index:06d}"
        ok, buf = cv2.imencode(".jpg", out.image, [cv2.IMWRITE_JPEG_QUALITY, scene.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        img_rel = f"images/{split}/{stem}.jpg"
        (self.out / img_rel).write_bytes(buf.tobytes())
        W, H = model.width, model.height
        lines = []
        for lab in out.labels:
            cx, cy, w, h = (min(max(v, 0.0), 1.0) for v in lab.yolo(W, H))
            lines.append(f"{lab.cls} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}\n")
        (self.out / f"labels/{split}/{stem}.txt").write_text("".join(lines))
        world = scene.world
        return {
            "image": img_rel,
            "label": f"labels/{split}/{stem}.txt",
            "split": split,
            "index": int(index),
            "width": W,
            "height": H,
            "camera": {"name": scene.camera, "kind": model.kind, "K": np.round(model.K, 6).tolist(),
                       "dist": [float(v) for v in model.dist]},
            "T_world_camera": np.round(scene.T_world_camera, 6).tolist(),
            "T_world_base": np.round(scene.T_world_base, 6).tolist(),
            "world": world.summary(),
            "labels": [lab.to_dict() for lab in out.labels],
            "rejected": [lab.to_dict() for lab in out.rejected],
            "artifacts": [o.to_dict() for o in world.artifacts],
            "distractors": [o.to_dict() for o in world.distractors],
            "settings": {"exposure": round(out.exposure, 6), "mean_signal": round(out.mean_signal, 5),
                         "jpeg_quality": scene.jpeg_quality, "gain": round(scene.settings.gain, 3),
                         "ev": round(scene.settings.ev, 3), "motion_blur_px": [round(v, 2) for v in scene.settings.motion_blur_px],
                         "defocus_sigma": round(scene.settings.defocus_sigma, 3), "haze": round(scene.settings.haze, 4),
                         "headlights": len(scene.settings.headlights), "lamps": len(world.lamps)},
            "ms": round((time.perf_counter() - t0) * 1000, 1),
            "cpu_ms": round((time.process_time() - c0) * 1000, 1),
        }


_WORKER: _Worker | None = None  # a pool process's state, set once by its initializer (never in the parent)


def _init_worker(rig, cameras, seed, out_dir):
    global _WORKER
    cv2.setNumThreads(1)
    _WORKER = _Worker(rig, cameras, seed, out_dir)


def _run_job(job):
    split, index = job
    return _WORKER.item(split, index)


# ---- the dataset ------------------------------------------------------------------------------


def data_yaml(root: Path, splits) -> str:
    lines = [f"path: {json.dumps(str(root))}"]
    for s in splits:
        lines.append(f"{s}: images/{s}")
    lines.append(f"nc: {len(NAMES)}")
    lines.append("names: [" + ", ".join(NAMES) + "]")
    return "\n".join(lines) + "\n"


def synthesize(out_dir, counts: dict, cameras: dict, rig, seed: int = 0, workers: int = 1,
               progress: bool = True, extra_info: dict | None = None) -> dict:
    """Render ``counts`` ({split: n}) images through ``cameras`` (name -> CameraModel at the output
    size, all the same size) of ``rig`` into ``out_dir`` (which must not exist). Returns the summary
    written to meta/synth.json."""
    from tqdm import tqdm

    out = Path(out_dir)
    sizes = {(m.width, m.height) for m in cameras.values()}
    if len(sizes) != 1:
        raise ValueError(f"all cameras must render at one size, got {sorted(sizes)}")
    (W, H), = sizes
    parent = out.resolve().parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    t_start = time.perf_counter()
    try:
        splits = [s for s in SPLITS if counts.get(s, 0) > 0 or s in ("train", "val")]
        for s in splits:
            (tmp / "images" / s).mkdir(parents=True)
            (tmp / "labels" / s).mkdir(parents=True)
        (tmp / "meta").mkdir()
        jobs = [(s, i) for s in splits for i in range(int(counts.get(s, 0)))]
        stats = {s: {"images": 0, "labels": 0, "empty": 0, "per_class": [0] * len(NAMES), "ms": []} for s in splits}
        files = {s: open(tmp / "meta" / f"{s}.jsonl", "w") for s in splits}
        try:
            bar = tqdm(total=len(jobs), desc="synth", unit="img", disable=not progress)
            if workers <= 1 or len(jobs) <= 1:
                worker = _Worker(rig, cameras, seed, str(tmp))
                results = (worker.item(split, index) for split, index in jobs)
                pool = None
            else:
                _warm_up()  # numba compiles (or loads its cache) once here, not in every worker
                ctx = mp.get_context("spawn")
                pool = ctx.Pool(workers, initializer=_init_worker, initargs=(rig, cameras, seed, str(tmp)))
                results = pool.imap(_run_job, jobs, chunksize=GROUP)
            try:
                for meta in results:
                    s = meta["split"]
                    files[s].write(json.dumps(meta, separators=(",", ":")) + "\n")
                    st = stats[s]
                    st["images"] += 1
                    st["labels"] += len(meta["labels"])
                    st["empty"] += int(not meta["labels"])
                    for lab in meta["labels"]:
                        st["per_class"][lab["cls"]] += 1
                    st["ms"].append(meta["cpu_ms"])
                    bar.update(1)
            finally:
                if pool is not None:
                    pool.terminate()
                    pool.join()
                bar.close()
        finally:
            for fh in files.values():
                fh.close()
        wall = time.perf_counter() - t_start
        summary = {
            "generator": "models.simdata", "seed": int(seed), "width": W, "height": H,
            "cameras": list(cameras), "rig": getattr(rig, "name", ""), "workers": int(workers),
            "counts": {s: int(counts.get(s, 0)) for s in splits}, "names": list(NAMES),
            "wall_s": round(wall, 2),
            "splits": {s: {"images": st["images"], "labels": st["labels"], "empty_images": st["empty"],
                           "labels_per_class": dict(zip(NAMES, st["per_class"])),
                           "cpu_ms_per_image_median": float(np.median(st["ms"])) if st["ms"] else None}
                       for s, st in stats.items()},
            **(extra_info or {}),
        }
        (tmp / "meta" / "synth.json").write_text(json.dumps(summary, indent=2) + "\n")
        (tmp / "data.yaml").write_text(data_yaml(out.resolve(), [s for s in splits]))
        if out.exists():
            raise FileExistsError(str(out))
        os.rename(tmp, out)
        return summary
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _warm_up() -> None:
    """Compile (or load from numba's cache) every kernel once in this process."""
    from calib.camera import PinholeCamera
    from sim.worldgen import make_world

    cam = PinholeCamera(32, 24, 20.0, 20.0, 15.5, 11.5)
    w = make_world(0, "tunnel", length_m=30, n_artifacts=2, n_distractors=1)
    p, f, l = w.frame_at(5.0)
    T = np.eye(4)
    T[:3, :3] = np.stack([-l, np.array([0.0, 0.0, -1.0]), f], axis=1)
    T[:3, 3] = p + np.array([0.0, 0.0, 0.5])
    Renderer(cam).render(w, T, RenderSettings(motion_blur_px=(2.0, 0.0)), np.random.default_rng(0))
