"""The render metadata of a synthetic set (``meta/<split>.jsonl`` next to ``data.yaml``).

``edge-models synth`` records, per frame, its camera (pinhole K), its pose in the world and the
3D boxes of the artifacts and distractors of its scene. Real datasets have none; everything
that reads it treats a missing file as "no metadata". Used by ``edge-models errors`` (which
distractor a background detection is on) and by training's hard-negative crops
(``crop_negative``, docs/training.md).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from earlap.errors import UserError

log = logging.getLogger(__name__)


def load_meta(data_yaml: str | os.PathLike, split: str, files) -> list[dict] | None:
    """The render metadata of each image (``meta/<split>.jsonl`` next to data.yaml), in the
    order of ``files``; None when the set has none (a real dataset)."""
    path = Path(data_yaml).resolve().parent / "meta" / f"{split}.jsonl"
    if not path.is_file():
        return None
    root = path.parent.parent
    by_path = {}
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                by_path[os.path.normpath(str(root / rec["image"]))] = rec
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise UserError(f"{path}:{n}: not a metadata record ({e})") from None
    out = [by_path.get(os.path.normpath(str(Path(p).resolve()))) for p in files]
    missing = sum(r is None for r in out)
    if missing:
        log.warning("%s: no metadata for %d of %d images; they get no rejected labels, attributions or hard negatives",
                    path, missing, len(out))
    return out


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def project_objects(rec: dict, key: str = "distractors") -> list[tuple[str, np.ndarray]]:
    """(name, xyxy) of each object of ``rec[key]`` whose box is wholly in front of the pinhole
    camera of the frame, its 8 corners projected (distortion ignored), clipped to the image."""
    cam = rec.get("camera") or {}
    if cam.get("kind", "pinhole") != "pinhole":
        return []
    K = np.asarray(cam["K"], np.float64)
    T_cw = np.linalg.inv(np.asarray(rec["T_world_camera"], np.float64))
    W, H = float(rec["width"]), float(rec["height"])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    out = []
    for o in rec.get(key, []):
        corners = np.asarray(o["position"], np.float64) + (signs * np.asarray(o["extents"]) / 2) @ _rot_z(float(o["yaw"])).T
        pc = corners @ T_cw[:3, :3].T + T_cw[:3, 3]
        if (pc[:, 2] <= 0.05).any():
            continue
        uv = (pc @ K.T)[:, :2] / pc[:, 2:3]
        x1, y1 = np.clip(uv.min(0), 0, [W, H])
        x2, y2 = np.clip(uv.max(0), 0, [W, H])
        if x2 > x1 and y2 > y1:
            out.append((str(o["name"]), np.array([x1, y1, x2, y2])))
    return out
