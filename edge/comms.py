"""f4, the communications filter: turn reconciled objects into small, versioned reports.

* **Which objects**: only those with at least ``min_observations`` reconciled observations (the
  paper: "we only transmit reports in which multiple observations have been reconciled"; default 2)
  and a median confidence of at least ``min_median_confidence`` (default 0: never drop on it,
  recall first).
* **Scorability** (the paper's f6 formula, computed on the robot): ``g_R = alpha(n_d) *
  mean(c * g_col * g_size)`` over all of the object's observations, with ``alpha`` from config:
  ``saturating`` ``n / (n + k)`` (default, k = 2), ``linear`` ``min(n / n_full, 1)``, or ``constant`` 1.
* **Favouring a high median confidence** (the paper: "reports for which the median report
  confidence ... is high are favoured"): the send *priority* is ``g_R * min(1, median_c /
  median_ref)`` (default ``median_ref`` 0.5: a report whose median confidence is below 0.5 moves
  down the queue in proportion; 0 disables it, priority = g_R). The outbox delivers by priority.
* **Images**: at most ``max_images`` (<= 4; N < 4 keeps the first N criteria in the order below)
  JPEGs per report, the paper's four: the *brightest*
  (highest mean luma inside the box), the *least blurry* (highest frame sharpness, the variance
  of the Laplacian the frame window computed), the *most confident* (highest c) and the *closest*
  (smallest LiDAR range, else the distance to the object's estimate at the time). One image that
  wins several criteria is attached once with all its ``kinds``. ``image_mode: crop`` (default)
  attaches the box grown by ``crop_context`` of its size on every side (at least
  ``crop_min_side`` px, clipped to the frame): the operator sees the object with context; ``full``
  attaches the whole frame. Either is downscaled to at most ``image_max_side`` px and encoded at
  ``jpeg_quality``. The crop is cut and encoded when the observation is offered (frame buffers are
  recycled), and only when it beats a current best, so an object holds at most 4 JPEGs.
* **Identity and versions**: a report is ``(robot_id, object_id, version)``; the object id is the
  reconciler's (stable for the object's life), the version counts the reports emitted for it.
  When the object gets new observations, the next :meth:`CommsFilter.poll` emits version + 1
  (at most every ``min_interval_s`` per object, unless ``force``); the base keeps the latest.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from dataclasses import dataclass, field, replace
from typing import Iterable, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from edge.artifacts import ARTIFACTS, artifact
from edge.observation import Observation

__all__ = [
    "AlphaConfig",
    "CommsConfig",
    "CommsFilter",
    "Report",
    "ReportImage",
    "PreparedCrop",
    "prepare_crop",
    "REPORT_SCHEMA",
    "REPORT_VERSION",
    "IMAGE_KINDS",
    "ID_RE",
]

REPORT_SCHEMA = "earlap-report"
REPORT_VERSION = 1
IMAGE_KINDS = ("brightest", "sharpest", "most_confident", "closest")
ID_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,95}$")  # robot and object ids: safe as file names (no "..")


class AlphaConfig(BaseModel):
    """alpha(n_d): the penalty for reports with few observations."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["saturating", "linear", "constant"] = "saturating"
    k: float = Field(2.0, gt=0, description="saturating: alpha = n / (n + k)")
    n_full: int = Field(10, ge=1, description="linear: alpha = min(n / n_full, 1)")

    def __call__(self, n: int) -> float:
        if n <= 0:
            return 0.0
        if self.kind == "saturating":
            return n / (n + self.k)
        if self.kind == "linear":
            return min(n / self.n_full, 1.0)
        return 1.0


class CommsConfig(BaseModel):
    """f4 parameters."""

    model_config = ConfigDict(extra="forbid")
    robot_id: str = Field("robot", pattern=ID_RE.pattern, description="this robot's id in every report")
    min_observations: int = Field(2, ge=1, description="send only objects with at least this many observations")
    min_median_confidence: float = Field(0.0, ge=0, le=1, description="hard floor on the median confidence (0: off)")
    median_ref: float = Field(0.5, ge=0, le=1, description="priority = g_R * min(1, median_c / median_ref); 0: priority = g_R")
    alpha: AlphaConfig = Field(default_factory=AlphaConfig)
    max_images: int = Field(4, ge=0, le=4, description="JPEGs attached per report (the paper: 4)")
    image_mode: Literal["crop", "full"] = Field("crop", description="attach the box with context, or the whole frame")
    crop_context: float = Field(0.5, ge=0, description="crop = box grown by this fraction of its size per side")
    crop_min_side: int = Field(96, ge=8, description="smallest crop side, px (before downscaling)")
    image_max_side: int = Field(384, ge=16, description="attached images are downscaled to at most this side, px")
    jpeg_quality: int = Field(80, ge=1, le=100, description="JPEG quality 1..100")
    min_interval_s: float = Field(1.0, ge=0, description="at most one new version per object per this many seconds")


# ------------------------------------------------------------------------------------ reports
@dataclass(frozen=True, eq=False)
class ReportImage:
    kinds: tuple[str, ...]  # which of IMAGE_KINDS this image won
    camera: str
    stamp: float
    seq: int
    confidence: float
    range_m: float  # LiDAR range of the observation (NaN = none)
    distance_m: float  # the value used for "closest"
    brightness: float  # mean luma inside the box
    sharpness: float  # frame sharpness
    box: tuple[float, float, float, float]  # the detection box in this image's pixels
    width: int
    height: int
    jpeg: bytes

    def meta(self) -> dict:
        return {
            "kinds": list(self.kinds),
            "camera": self.camera,
            "stamp": self.stamp,
            "seq": self.seq,
            "confidence": _num(self.confidence),
            "range_m": _num(self.range_m),
            "distance_m": _num(self.distance_m),
            "brightness": _num(self.brightness),
            "sharpness": _num(self.sharpness),
            "box": [round(float(v), 2) for v in self.box],
            "width": self.width,
            "height": self.height,
            "bytes": len(self.jpeg),
            "sha256": hashlib.sha256(self.jpeg).hexdigest(),
        }


def _num(v) -> float | None:
    """JSON has no NaN: non-finite numbers become null."""
    v = float(v)
    return v if math.isfinite(v) else None


def _unnum(v) -> float:
    return float("nan") if v is None else float(v)


@dataclass(frozen=True, eq=False)
class Report:
    """One versioned report about one reconciled object."""

    robot_id: str
    object_id: str
    version: int
    label: int
    position: tuple[float, float, float]  # world frame, m
    covariance: tuple[tuple[float, float, float], ...]  # 3x3, m^2
    n_obs: int
    n_range_obs: int
    g_R: float
    priority: float
    median_confidence: float
    mean_confidence: float
    max_confidence: float
    mean_g_col: float
    mean_g_size: float
    mean_g_D: float
    first_stamp: float
    last_stamp: float
    created: float  # wall-clock time the version was built
    images: tuple[ReportImage, ...] = ()

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.robot_id, self.object_id, self.version)

    @property
    def label_name(self) -> str:
        return artifact(self.label).name

    def header(self) -> dict:
        """The JSON-able report without the JPEG bytes (they are referenced by size and sha256)."""
        return {
            "schema": REPORT_SCHEMA,
            "schema_version": REPORT_VERSION,
            "robot_id": self.robot_id,
            "object_id": self.object_id,
            "version": self.version,
            "label": self.label_name,
            "class": self.label,
            "position": [float(v) for v in self.position],
            "covariance": [[float(v) for v in row] for row in self.covariance],
            "n_obs": self.n_obs,
            "n_range_obs": self.n_range_obs,
            "g_R": self.g_R,
            "priority": self.priority,
            "median_confidence": self.median_confidence,
            "mean_confidence": self.mean_confidence,
            "max_confidence": self.max_confidence,
            "mean_g_col": self.mean_g_col,
            "mean_g_size": self.mean_g_size,
            "mean_g_D": self.mean_g_D,
            "first_stamp": self.first_stamp,
            "last_stamp": self.last_stamp,
            "created": self.created,
            "images": [im.meta() for im in self.images],
        }

    def header_json(self) -> bytes:
        return json.dumps(self.header(), sort_keys=True, separators=(",", ":"), allow_nan=False).encode()

    @property
    def nbytes(self) -> int:
        """Bytes on the wire: the JSON header plus the JPEGs."""
        return len(self.header_json()) + sum(len(im.jpeg) for im in self.images)

    @classmethod
    def from_parts(cls, header: dict, blobs: list[bytes]) -> "Report":
        """Rebuild a report from its header and JPEG blobs; ValueError names what is wrong."""
        if not isinstance(header, dict):
            raise ValueError("report header is not a JSON object")
        if header.get("schema") != REPORT_SCHEMA or header.get("schema_version") != REPORT_VERSION:
            raise ValueError(
                f"unknown report schema {header.get('schema')!r} version {header.get('schema_version')!r}"
                f" (this build reads {REPORT_SCHEMA} v{REPORT_VERSION})"
            )
        try:
            rid, oid, ver = header["robot_id"], header["object_id"], header["version"]
            if not (isinstance(rid, str) and ID_RE.match(rid) and isinstance(oid, str) and ID_RE.match(oid)):
                raise ValueError(f"bad robot_id/object_id {rid!r}/{oid!r}")
            if not (isinstance(ver, int) and not isinstance(ver, bool) and ver >= 1):
                raise ValueError(f"bad version {ver!r}")
            label = int(header["class"])
            if not 0 <= label < len(ARTIFACTS):
                raise ValueError(f"bad class {label}")
            pos = tuple(float(v) for v in header["position"])
            cov = tuple(tuple(float(v) for v in row) for row in header["covariance"])
            if len(pos) != 3 or len(cov) != 3 or any(len(r) != 3 for r in cov):
                raise ValueError("position must be 3 numbers and covariance 3x3")
            metas = header["images"]
            if not isinstance(metas, list) or len(metas) != len(blobs):
                raise ValueError(f"header lists {len(metas) if isinstance(metas, list) else '?'} images, message has {len(blobs)}")
            images = []
            for m, b in zip(metas, blobs):
                if m["bytes"] != len(b) or m["sha256"] != hashlib.sha256(b).hexdigest():
                    raise ValueError("an image does not match its size/sha256")
                images.append(
                    ReportImage(
                        kinds=tuple(m["kinds"]), camera=str(m["camera"]), stamp=float(m["stamp"]), seq=int(m["seq"]),
                        confidence=_unnum(m["confidence"]), range_m=_unnum(m["range_m"]),
                        distance_m=_unnum(m["distance_m"]), brightness=_unnum(m["brightness"]),
                        sharpness=_unnum(m["sharpness"]), box=tuple(float(v) for v in m["box"]),
                        width=int(m["width"]), height=int(m["height"]), jpeg=bytes(b),
                    )
                )
            f = {k: float(header[k]) for k in (
                "g_R", "priority", "median_confidence", "mean_confidence", "max_confidence",
                "mean_g_col", "mean_g_size", "mean_g_D", "first_stamp", "last_stamp", "created")}
            return cls(
                robot_id=rid, object_id=oid, version=ver, label=label, position=pos, covariance=cov,
                n_obs=int(header["n_obs"]), n_range_obs=int(header["n_range_obs"]), images=tuple(images), **f,
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"report header is missing or mistypes {exc}") from None


# ------------------------------------------------------------------------------- the filter
@dataclass
class _Kept:
    """The current best images of one object: criterion -> (value, image)."""

    best: dict = field(default_factory=dict)  # kind -> (value (bigger is better), ReportImage)


def _box_luma(image: np.ndarray, box) -> float:
    H, W = image.shape[:2]
    x0, y0 = max(int(math.floor(box[0])), 0), max(int(math.floor(box[1])), 0)
    x1, y1 = min(int(math.ceil(box[2])), W), min(int(math.ceil(box[3])), H)
    if x1 <= x0 or y1 <= y0:
        return float("nan")
    m = cv2.mean(image[y0:y1, x0:x1])
    if image.ndim == 2 or image.shape[2] == 1:
        return float(m[0])
    return 0.114 * m[0] + 0.587 * m[1] + 0.299 * m[2]


@dataclass(frozen=True)
class PreparedCrop:
    """An observation's crop as f4 attaches it: the JPEG (None: nothing to cut), its size, the box
    in its pixels, and the mean luma inside the box in the frame (the "brightest" criterion)."""

    jpeg: bytes | None
    width: int
    height: int
    box: tuple[float, float, float, float]
    brightness: float


def prepare_crop(cfg: "CommsConfig", obs: Observation, brightness: float | None = None) -> PreparedCrop | None:
    """Cut and encode ``obs``'s crop from its frame (``cfg.image_mode``, context, size, quality).
    None when the observation has no frame; ``jpeg`` None when the crop is empty or does not
    encode. The detector computer of a split robot calls it for every observation it sends."""
    img = obs.image
    if img is None or not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
        return None
    if brightness is None:
        brightness = _box_luma(img, obs.box)
    H, W = img.shape[:2]
    b = np.asarray(obs.box, dtype=np.float64)
    empty = PreparedCrop(None, 0, 0, (0.0, 0.0, 0.0, 0.0), float(brightness))
    if cfg.image_mode == "crop":
        w, h = b[2] - b[0], b[3] - b[1]
        cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
        hw = max(w * (0.5 + cfg.crop_context), cfg.crop_min_side / 2)
        hh = max(h * (0.5 + cfg.crop_context), cfg.crop_min_side / 2)
        x0, x1 = max(int(math.floor(cx - hw)), 0), min(int(math.ceil(cx + hw)), W)
        y0, y1 = max(int(math.floor(cy - hh)), 0), min(int(math.ceil(cy + hh)), H)
        if x1 <= x0 or y1 <= y0:
            return empty
        crop = img[y0:y1, x0:x1]
    else:
        x0 = y0 = 0
        crop = img
    ch, cw = crop.shape[:2]
    s = min(1.0, cfg.image_max_side / max(ch, cw))
    if s < 1.0:
        crop = cv2.resize(crop, (max(1, round(cw * s)), max(1, round(ch * s))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(crop), [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    if not ok:
        return empty
    box = tuple(float(v) for v in ((b[0] - x0) * s, (b[1] - y0) * s, (b[2] - x0) * s, (b[3] - y0) * s))
    return PreparedCrop(buf.tobytes(), int(crop.shape[1]), int(crop.shape[0]), box, float(brightness))


class CommsFilter:
    """f4 (see the module docstring): ``offer`` accepted observations, ``poll`` for reports."""

    def __init__(self, config: CommsConfig | None = None):
        self.config = config or CommsConfig()
        self._kept: dict[str, _Kept] = {}
        self._emitted: dict[str, tuple[int, int, float]] = {}  # object id -> (version, revision, time)
        self.stats = {k: 0 for k in ("offered", "no_image", "images_encoded", "reports", "bytes", "held_few_obs", "held_low_median")}

    def alpha(self, n: int) -> float:
        return self.config.alpha(n)

    # ------------------------------------------------------------------------------ images
    def offer(self, object_id: str, obs: Observation, distance_m: float = float("nan")) -> None:
        """Consider ``obs`` (just matched to ``object_id`` by f3) for the object's images.

        The crop is cut and encoded from ``obs.image`` only when it wins a criterion; an
        observation that comes without its frame (from the detector computer, ``--role mapper``)
        brings its crop ready-made in ``obs.crop`` (:func:`prepare_crop`, the same bytes)."""
        cfg = self.config
        self.stats["offered"] += 1
        if cfg.max_images == 0:
            return
        img, prepared = obs.image, obs.crop
        if prepared is not None:
            brightness = prepared.brightness
        elif img is None or not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
            self.stats["no_image"] += 1
            return
        else:
            brightness = _box_luma(img, obs.box)
        dist = float(obs.range_m) if obs.has_range else float(distance_m)
        values = {
            "brightest": brightness,
            "sharpest": float(obs.sharpness),
            "most_confident": float(obs.confidence),
            "closest": -dist,  # bigger is better
        }
        kept = self._kept.setdefault(object_id, _Kept())
        kinds = IMAGE_KINDS[: cfg.max_images] if cfg.max_images < 4 else IMAGE_KINDS
        won = []
        for k in kinds:
            v = values[k]
            if not math.isfinite(v):
                v = -math.inf
            cur = kept.best.get(k)
            if cur is None or v > cur[0]:
                won.append((k, v))
        if not won:
            return
        fresh = prepared is None
        if fresh:
            prepared = prepare_crop(cfg, obs, brightness)
        if prepared is None or prepared.jpeg is None:  # an empty crop, or one that did not encode
            self.stats["no_image"] += 1
            return
        if fresh:
            self.stats["images_encoded"] += 1
        image = ReportImage(
            kinds=(), camera=obs.camera, stamp=float(obs.stamp), seq=int(obs.seq), confidence=float(obs.confidence),
            range_m=float(obs.range_m), distance_m=float(dist), brightness=float(prepared.brightness),
            sharpness=float(obs.sharpness), box=prepared.box, width=prepared.width, height=prepared.height,
            jpeg=prepared.jpeg)
        for k, v in won:
            kept.best[k] = (v, image)

    def images_of(self, object_id: str) -> tuple[ReportImage, ...]:
        """The object's current images, deduplicated, each with the kinds it won (IMAGE_KINDS order)."""
        kept = self._kept.get(object_id)
        if kept is None:
            return ()
        order: list[ReportImage] = []
        kinds: dict[int, list[str]] = {}
        for k in IMAGE_KINDS:
            if k in kept.best:
                im = kept.best[k][1]
                if id(im) not in kinds:
                    order.append(im)
                    kinds[id(im)] = []
                kinds[id(im)].append(k)
        return tuple(replace(im, kinds=tuple(kinds[id(im)])) for im in order)

    def forget(self, object_id: str) -> None:
        self._kept.pop(object_id, None)
        self._emitted.pop(object_id, None)

    # ----------------------------------------------------------------------------- reports
    def scorability(self, ob) -> tuple[float, float]:
        """(g_R, priority) of an object (see the module docstring)."""
        g_R = self.alpha(ob.n_obs) * ob.mean_gD
        ref = self.config.median_ref
        prio = g_R * (min(1.0, ob.median_confidence / ref) if ref > 0 else 1.0)
        return float(g_R), float(prio)

    def poll(self, objects: Iterable | dict, now: float | None = None, force: bool = False,
             wall_time: float | None = None) -> list[Report]:
        """New report versions for objects that changed since their last report and qualify.

        ``objects``: the reconciler's ``objects`` (dict or iterable of ObjectCandidate). ``now``
        (any monotonic clock, default ``time.monotonic()``) paces versions by ``min_interval_s``;
        ``force`` ignores the pacing (use it at shutdown). Sorted by priority, highest first.
        """
        cfg = self.config
        now = time.monotonic() if now is None else float(now)
        wall = time.time() if wall_time is None else float(wall_time)
        obs_iter = objects.values() if isinstance(objects, dict) else objects
        out = []
        held_few = held_low = 0
        for ob in obs_iter:
            prev = self._emitted.get(ob.id)
            if prev is not None and prev[1] == ob.revision:
                continue
            if ob.n_obs < cfg.min_observations:
                held_few += 1
                continue
            med = ob.median_confidence
            if med < cfg.min_median_confidence:
                held_low += 1
                continue
            if prev is not None and not force and now - prev[2] < cfg.min_interval_s:
                continue
            version = (prev[0] if prev else 0) + 1
            g_R, prio = self.scorability(ob)
            n = ob.n_obs
            rep = Report(
                robot_id=cfg.robot_id, object_id=ob.id, version=version, label=int(ob.label),
                position=tuple(float(v) for v in ob.position),
                covariance=tuple(tuple(float(v) for v in row) for row in ob.covariance),
                n_obs=n, n_range_obs=int(ob.n_range_obs), g_R=g_R, priority=prio,
                median_confidence=float(med), mean_confidence=ob.sum_c / n, max_confidence=float(ob.max_c),
                mean_g_col=ob.sum_gcol / n, mean_g_size=ob.sum_gsize / n, mean_g_D=ob.sum_gD / n,
                first_stamp=float(ob.first_stamp), last_stamp=float(ob.last_stamp), created=wall,
                images=self.images_of(ob.id),
            )
            self._emitted[ob.id] = (version, ob.revision, now)
            self.stats["reports"] += 1
            self.stats["bytes"] += rep.nbytes
            out.append(rep)
        # gauges: changed objects held back by this poll
        self.stats["held_few_obs"], self.stats["held_low_median"] = held_few, held_low
        out.sort(key=lambda r: -r.priority)
        return out
