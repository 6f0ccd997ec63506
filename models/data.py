"""Datasets in upstream YOLO format: ``data.yaml``, image lists, validated labels, batches.

A dataset is described by a ``data.yaml``::

    path: /data/subt        # dataset root (relative: to the yaml's folder); default: the yaml's folder
    train: images/train     # a folder of images, a .txt list of image paths, or a list of those
    val: images/val
    test: images/test       # optional
    nc: 7                   # optional when names is given; must agree with it
    names: [backpack, drill, ...]   # or {0: backpack, 1: drill, ...}

Labels mirror images: ``.../images/<split>/x.jpg`` has ``.../labels/<split>/x.txt`` with one
``cls cx cy w h`` line per object, normalized to [0, 1]. A missing label file means an image
without objects. Every line is validated when the dataset is opened (before any training
starts); a bad one is a :class:`~earlap.errors.UserError` naming ``file:line``.

Images are letterboxed with :func:`edge.letterbox.letterbox`, the same geometry the robot uses,
so a box means the same thing in training, calibration and on the robot.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import yaml

from earlap.errors import UserError
from edge.letterbox import Letterbox, letterbox, letterbox_geometry
from models import augment as aug

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".bmp", ".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp")
COORD_EPS = 1e-3  # normalized coordinates may overshoot [0, 1] by this much (float formatting); clipped
SPLITS = ("train", "val", "test")
NEGATIVE_MIN_PX = 8.0  # a distractor smaller than this (either side, network-input pixels) is no hard negative


# ---------------------------------------------------------------------------------------------
# data.yaml


@dataclass(frozen=True)
class DataConfig:
    """A parsed ``data.yaml``: where the images are and what the classes are called."""

    yaml_path: Path
    root: Path
    names: tuple[str, ...]
    splits: dict[str, tuple[str, ...]]  # split -> the raw entries (folders or .txt lists)
    sha256: str  # of the yaml file's bytes (training provenance)

    @property
    def nc(self) -> int:
        return len(self.names)

    def images(self, split: str) -> list[Path]:
        """Image paths of ``split`` (sorted within each folder); UserError if there are none."""
        return list_images(self, split)


def load_data_config(path: str | os.PathLike) -> DataConfig:
    """Parse and check a ``data.yaml``; every problem is a one-line UserError naming the key."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"dataset file {p} does not exist; pass a data.yaml (--data)")
    raw_bytes = p.read_bytes()
    try:
        doc = yaml.safe_load(raw_bytes.decode("utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        where = getattr(exc, "problem_mark", None)
        line = f":{where.line + 1}" if where is not None else ""
        raise UserError(f"{p}{line}: not valid YAML ({type(exc).__name__}); fix the file") from None
    if not isinstance(doc, dict):
        raise UserError(f"{p}: expected a mapping with keys path/train/val/nc/names")

    names_raw = doc.get("names")
    if isinstance(names_raw, dict):
        try:
            keys = sorted(int(k) for k in names_raw)
        except (TypeError, ValueError):
            raise UserError(f"{p}: key 'names': dict keys must be class indices 0..nc-1") from None
        if keys != list(range(len(keys))):
            raise UserError(f"{p}: key 'names': class indices must be 0..{len(keys) - 1} without gaps")
        names = tuple(str(names_raw[k] if k in names_raw else names_raw[str(k)]) for k in keys)
    elif isinstance(names_raw, (list, tuple)):
        names = tuple(str(n) for n in names_raw)
    elif names_raw is None and isinstance(doc.get("nc"), int):
        names = tuple(f"class{i}" for i in range(doc["nc"]))
    else:
        raise UserError(f"{p}: key 'names' missing or not a list/dict; list the class names")
    if not names:
        raise UserError(f"{p}: key 'names' is empty; list the class names")
    if "nc" in doc and doc["nc"] is not None:
        nc = doc["nc"]
        if not isinstance(nc, int) or isinstance(nc, bool) or nc != len(names):
            raise UserError(f"{p}: key 'nc' is {nc!r} but 'names' has {len(names)} entries; make them agree")

    base = p.resolve().parent
    root_raw = doc.get("path")
    if root_raw in (None, ""):
        root = base
    else:
        r = Path(str(root_raw)).expanduser()
        if r.is_absolute():
            root = r
        elif (base / r).exists() or not r.exists():
            root = (base / r).resolve()
        else:  # upstream datasets sometimes give 'path' relative to the working directory
            root = r.resolve()

    splits: dict[str, tuple[str, ...]] = {}
    for split in SPLITS:
        v = doc.get(split)
        if v in (None, ""):
            continue
        entries = v if isinstance(v, (list, tuple)) else [v]
        if not all(isinstance(e, str) and e for e in entries):
            raise UserError(f"{p}: key '{split}' must be a path or a list of paths")
        splits[split] = tuple(entries)
    for required in ("train", "val"):
        if required not in splits:
            raise UserError(f"{p}: key '{required}' missing; give a folder or .txt list of images")
    return DataConfig(p, root, names, splits, hashlib.sha256(raw_bytes).hexdigest())


def list_images(cfg: DataConfig, split: str) -> list[Path]:
    """Resolve a split's entries to image paths; UserError if the split is missing or empty."""
    if split not in cfg.splits:
        raise UserError(f"{cfg.yaml_path}: no '{split}' split; known: {', '.join(cfg.splits)}")
    files: list[Path] = []
    for entry in cfg.splits[split]:
        e = Path(entry).expanduser()
        e = e if e.is_absolute() else cfg.root / e
        if e.is_dir():
            files += sorted(f for f in e.rglob("*") if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
        elif e.is_file() and e.suffix.lower() == ".txt":
            # One image path per line; relative paths are relative to the list file's folder.
            for line in e.read_text().splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    f = Path(line).expanduser()
                    files.append(f if f.is_absolute() else (e.parent / f))
        elif e.is_file() and e.suffix.lower() in IMAGE_SUFFIXES:
            files.append(e)
        else:
            raise UserError(f"{cfg.yaml_path}: key '{split}': {e} is not a folder, .txt list or image; fix the path")
    if not files:
        raise UserError(f"{cfg.yaml_path}: split '{split}' has no images ({', '.join(cfg.splits[split])}); add images")
    return files


def label_path_for(image: str | os.PathLike) -> Path:
    """``.../images/<split>/x.jpg`` -> ``.../labels/<split>/x.txt`` (the last ``images`` part)."""
    parts = list(Path(image).parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            break
    return Path(*parts).with_suffix(".txt")


def read_labels(path: str | os.PathLike, nc: int) -> np.ndarray:
    """Read one label file: (n, 5) float32 ``cls cx cy w h``; a bad line is a UserError naming file:line.

    A missing file is an image without objects. Exact duplicate lines are dropped (upstream does
    the same). Coordinates within ``COORD_EPS`` outside [0, 1] are clipped; box edges are clipped
    to the image.
    """
    p = Path(path)
    if not p.exists():
        return np.zeros((0, 5), np.float32)
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise UserError(f"{p}: label file is not text; expected 'cls cx cy w h' lines") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        cols = s.split()
        where = f"{p}:{lineno}"
        if len(cols) != 5:
            raise UserError(f"{where}: expected 5 columns 'cls cx cy w h', got {len(cols)}; fix the line")
        try:
            vals = [float(c) for c in cols]
        except ValueError:
            raise UserError(f"{where}: non-numeric value in {s!r}; expected 'cls cx cy w h'") from None
        if not all(math.isfinite(v) for v in vals):
            raise UserError(f"{where}: non-finite value in {s!r}; fix the line")
        c = vals[0]
        if c != int(c) or not 0 <= c < nc:
            raise UserError(f"{where}: class {cols[0]} out of range 0..{nc - 1} (data.yaml nc={nc}); fix the label")
        cx, cy, w, h = vals[1:]
        if w <= 0 or h <= 0:
            raise UserError(f"{where}: box width/height must be > 0, got w={cols[3]} h={cols[4]}; fix the label")
        if not all(-COORD_EPS <= v <= 1 + COORD_EPS for v in (cx, cy, w, h)):
            raise UserError(f"{where}: coordinates must be normalized to [0, 1], got {s!r}; fix the label")
        rows.append(vals)
    if not rows:
        return np.zeros((0, 5), np.float32)
    lb = np.unique(np.asarray(rows, np.float64), axis=0) if len(rows) > 1 else np.asarray(rows, np.float64)
    if len(lb) < len(rows):
        log.warning("%s: dropped %d duplicate label line(s)", p, len(rows) - len(lb))
    # Clip the box to the image: edges in [0, 1], then back to centre/size.
    x1 = np.clip(lb[:, 1] - lb[:, 3] / 2, 0, 1)
    x2 = np.clip(lb[:, 1] + lb[:, 3] / 2, 0, 1)
    y1 = np.clip(lb[:, 2] - lb[:, 4] / 2, 0, 1)
    y2 = np.clip(lb[:, 2] + lb[:, 4] / 2, 0, 1)
    out = np.stack([lb[:, 0], (x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1], 1)
    return out[(out[:, 3] > 0) & (out[:, 4] > 0)].astype(np.float32)


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image as 3-channel BGR uint8; UserError naming the file if it can't be decoded."""
    p = str(path)
    img = cv2.imread(p, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise UserError(f"{p}: image cannot be decoded (corrupt or not an image); fix or remove it")
    return img


# ---------------------------------------------------------------------------------------------
# datasets


@dataclass(frozen=True)
class Sample:
    """One image ready for the network: letterboxed (and augmented) BGR, labels in its pixels."""

    image: np.ndarray  # (H, W, 3) uint8 BGR, network input size (or crop size)
    cls: np.ndarray  # (n,) int64
    boxes: np.ndarray  # (n, 4) float32 x1 y1 x2 y2 in ``image`` pixels
    index: int
    path: str
    geometry: Letterbox  # source image -> full network input (before augmentation)


class YoloDataset:
    """The images of one split with their validated labels.

    ``imgsz`` is the network input (W, H): every image is letterboxed to it. With ``augment``
    (an :class:`models.augment.AugmentConfig`) samples are augmented; with ``crop`` (W, H) a
    window of that size is cut from the letterboxed image at native scale (the objects keep the
    pixel size they have at full-frame inference). Sampling is deterministic per
    ``(seed, epoch, index)``, whatever the loading order or the number of workers.

    ``negatives`` (one (k, 4) x1 y1 x2 y2 array per image, source pixels) are hard negatives for
    ``augment.crop_negative``: distractors a crop window may be placed on. They follow every
    transform as the labels do and are dropped before the sample is returned; they never become
    labels. :meth:`from_config` reads them from a synthetic set's render metadata.
    """

    def __init__(
        self,
        files: Sequence[str | os.PathLike],
        nc: int,
        imgsz: tuple[int, int],
        augment: aug.AugmentConfig | None = None,
        crop: tuple[int, int] | None = None,
        seed: int = 0,
        source: str = "",
        negatives: Sequence[np.ndarray] | None = None,
    ):
        if not files:
            raise UserError(f"dataset{' ' + source if source else ''} has no images; add images or fix the split")
        self.files = [str(f) for f in files]
        self.nc = int(nc)
        self.imgsz = (int(imgsz[0]), int(imgsz[1]))
        if min(self.imgsz) <= 0:
            raise UserError(f"image size must be positive, got {imgsz}")
        self.augment = augment
        self.crop = None if crop is None else (int(crop[0]), int(crop[1]))
        if self.crop is not None and not (0 < self.crop[0] <= self.imgsz[0] and 0 < self.crop[1] <= self.imgsz[1]):
            raise UserError(f"--crop {self.crop[0]} {self.crop[1]} must fit inside --imgsz {self.imgsz[0]} {self.imgsz[1]}")
        self.seed = int(seed)
        for f in self.files:
            if not os.path.isfile(f):
                raise UserError(f"{f}: image listed in {source or 'the dataset'} does not exist; fix the list")
            if not cv2.haveImageReader(f):
                raise UserError(f"{f}: not an image OpenCV can decode; fix or remove it")
        self.labels = [read_labels(label_path_for(f), self.nc) for f in self.files]
        self.negatives = None
        if augment is not None and augment.crop_negative > 0 and crop is not None:
            if negatives is None:
                raise UserError(f"dataset{' ' + source if source else ''}: crop_negative {augment.crop_negative} needs the "
                                "distractors of each image (a synthetic set's meta/<split>.jsonl); set crop_negative: 0")
            if len(negatives) != len(self.files):
                raise ValueError(f"negatives: {len(negatives)} arrays for {len(self.files)} images")
            self.negatives = [np.asarray(n, np.float64).reshape(-1, 4) for n in negatives]
        n_obj = sum(len(lb) for lb in self.labels)
        log.info("%s: %d images, %d objects, %d without objects", source or "dataset", len(self.files), n_obj,
                 sum(len(lb) == 0 for lb in self.labels))

    @classmethod
    def from_config(cls, data: DataConfig, split: str, imgsz, **kw) -> "YoloDataset":
        files = data.images(split)
        source = f"{data.yaml_path} [{split}]"
        a = kw.get("augment")
        if a is not None and a.crop_negative > 0 and kw.get("crop") is not None and "negatives" not in kw:
            from models.meta import load_meta, project_objects

            meta = load_meta(data.yaml_path, split, files)
            if meta is None:
                raise UserError(f"{source}: crop_negative {a.crop_negative} needs render metadata "
                                f"(meta/{split}.jsonl next to data.yaml, written by edge-models synth); "
                                "a real dataset has none: set crop_negative: 0")
            kw["negatives"] = [np.array([b for _, b in project_objects(r)] if r else [], np.float64).reshape(-1, 4)
                               for r in meta]
            n = sum(len(x) for x in kw["negatives"])
            log.info("%s: %d distractor boxes projected into %d images (hard-negative windows: %.0f %% of those "
                     "not on an object)",
                     source, n, sum(len(x) > 0 for x in kw["negatives"]), 100 * a.crop_negative)
        return cls(files, data.nc, imgsz, source=source, **kw)

    def __len__(self) -> int:
        return len(self.files)

    @property
    def out_size(self) -> tuple[int, int]:
        """(W, H) of the images this dataset yields."""
        return self.crop or self.imgsz

    def rng(self, epoch: int, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, epoch, index])

    def load_letterboxed(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, Letterbox]:
        """Decode and letterbox one image: (image, cls (n,), boxes xyxy in input pixels, geometry)."""
        img = read_image(self.files[index])
        h0, w0 = img.shape[:2]
        g = letterbox_geometry(w0, h0, *self.imgsz)
        img, _ = letterbox(img, *self.imgsz, geometry=g)
        lb = self.labels[index]
        xyxy = np.empty((len(lb), 4), np.float64)
        xyxy[:, 0] = (lb[:, 1] - lb[:, 3] / 2) * w0
        xyxy[:, 1] = (lb[:, 2] - lb[:, 4] / 2) * h0
        xyxy[:, 2] = (lb[:, 1] + lb[:, 3] / 2) * w0
        xyxy[:, 3] = (lb[:, 2] + lb[:, 4] / 2) * h0
        return img, lb[:, 0].astype(np.int64), g.to_input(xyxy).astype(np.float32), g

    def with_negatives(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, Letterbox]:
        """:meth:`load_letterboxed`, its labels followed by the image's hard negatives as class -1
        (those at least ``NEGATIVE_MIN_PX`` on each side that fit in the crop window)."""
        img, cls, boxes, g = self.load_letterboxed(index)
        if self.negatives is None or not len(self.negatives[index]):
            return img, cls, boxes, g
        nb = g.to_input(self.negatives[index])
        w, h = nb[:, 2] - nb[:, 0], nb[:, 3] - nb[:, 1]
        nb = nb[(w >= NEGATIVE_MIN_PX) & (h >= NEGATIVE_MIN_PX) & (w <= self.crop[0]) & (h <= self.crop[1])]
        return (img, np.concatenate([cls, np.full(len(nb), -1, np.int64)]),
                np.concatenate([boxes, nb.astype(np.float32)]), g)

    def get(self, index: int, epoch: int = 0) -> Sample:
        img, cls, boxes, g = self.with_negatives(index)
        a = self.augment
        if a is not None:
            rng = self.rng(epoch, index)
            if a.mosaic > 0 and rng.random() < a.mosaic and len(self) > 1:
                others = rng.choice(len(self) - 1, size=3, replace=len(self) - 1 < 3)
                others = [int(o) + (o >= index) for o in others]
                parts = [(img, cls, boxes)] + [self.with_negatives(o)[:3] for o in others]
                img, cls, boxes = aug.mosaic4(parts, self.imgsz, rng, a.min_visible)
            img, cls, boxes = aug.random_affine(img, cls, boxes, rng, a)
            if self.crop is not None:
                img, cls, boxes = aug.random_crop(img, cls, boxes, self.crop, rng, a.crop_object, a.min_visible,
                                                  a.crop_negative)
            keep = cls >= 0  # hard negatives have placed the window; they are not labels
            cls, boxes = cls[keep], boxes[keep]
            aug.hsv_gain(img, rng, a.hsv_h, a.hsv_s, a.hsv_v)
            if a.fliplr > 0 and rng.random() < a.fliplr:
                img, boxes = aug.hflip(img, boxes)
        elif self.crop is not None:
            img, cls, boxes = aug.random_crop(img, cls, boxes, self.crop, self.rng(epoch, index), 0.0)
        return Sample(img, cls, boxes.astype(np.float32), index, self.files[index], g)


# ---------------------------------------------------------------------------------------------
# batches


@dataclass
class Batch:
    """A batch for torch: images (B, 3, H, W) uint8 RGB, targets (n, 6) [img, cls, cx, cy, w, h] normalized."""

    images: np.ndarray
    targets: np.ndarray
    samples: list[Sample] = field(repr=False)

    def __len__(self) -> int:
        return len(self.samples)


def collate(samples: Sequence[Sample]) -> Batch:
    """Stack samples into a :class:`Batch` (BGR HWC -> RGB CHW, one contiguous copy)."""
    h, w = samples[0].image.shape[:2]
    images = np.empty((len(samples), 3, h, w), np.uint8)
    rows = []
    for i, s in enumerate(samples):
        if s.image.shape[:2] != (h, w):
            raise ValueError("all images of a batch must have the same size")
        images[i] = s.image[:, :, ::-1].transpose(2, 0, 1)
        if len(s.cls):
            b = s.boxes.astype(np.float64)
            t = np.empty((len(s.cls), 6), np.float32)
            t[:, 0] = i
            t[:, 1] = s.cls
            t[:, 2] = (b[:, 0] + b[:, 2]) / 2 / w
            t[:, 3] = (b[:, 1] + b[:, 3]) / 2 / h
            t[:, 4] = (b[:, 2] - b[:, 0]) / w
            t[:, 5] = (b[:, 3] - b[:, 1]) / h
            rows.append(t)
    targets = np.concatenate(rows) if rows else np.zeros((0, 6), np.float32)
    return Batch(images, targets, list(samples))


def epoch_order(n: int, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The sample order of one epoch (a pure function of seed and epoch: resume repeats it)."""
    if not shuffle:
        return np.arange(n)
    return np.random.default_rng([seed, epoch, 0x5EED]).permutation(n)


class BatchLoader:
    """Batches of a dataset, loaded ahead by ``workers`` threads (OpenCV releases the GIL).

    Iterating yields :class:`Batch` objects in a deterministic order; an exception raised while
    loading (e.g. a UserError for an image that fails to decode) is raised in the consumer.
    """

    def __init__(self, dataset: YoloDataset, batch_size: int, shuffle: bool = False, workers: int = 2,
                 drop_last: bool = False, prefetch: int = 2, rank: int = 0, world_size: int = 1):
        if batch_size <= 0:
            raise UserError(f"--batch must be positive, got {batch_size}")
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"rank {rank} is not in 0..{int(world_size) - 1}")
        self.dataset = dataset
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.workers = max(0, int(workers))
        self.drop_last = drop_last
        self.prefetch = max(1, int(prefetch))
        self.epoch = 0
        self.rank, self.world_size = int(rank), int(world_size)

    def __len__(self) -> int:
        n, g = len(self.dataset), self.batch_size * self.world_size
        return n // g if self.drop_last and n >= g else math.ceil(n / g)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _chunks(self) -> list[np.ndarray]:
        """This rank's index chunks. The distributed sampler: the epoch's order (the same on every
        rank) is cut into global batches of ``batch_size x world_size``; rank r takes the r-th
        contiguous part of each (a partial last batch is split as evenly as possible). So the
        ranks see disjoint shards, and global batch k holds exactly the images of batch k of a
        one-process loader with ``batch_size x world_size``."""
        order = epoch_order(len(self.dataset), self.dataset.seed, self.epoch, self.shuffle)
        g = self.batch_size * self.world_size
        chunks = [order[i : i + g] for i in range(0, len(order), g)][: len(self)]
        if self.world_size == 1:
            return chunks
        return [np.array_split(c, self.world_size)[self.rank] for c in chunks]

    def __iter__(self) -> Iterator[Batch]:
        chunks = self._chunks()
        epoch = self.epoch
        ds = self.dataset
        if self.workers == 0:
            for c in chunks:
                yield collate([ds.get(int(i), epoch) for i in c])
            return
        # A pool of threads loads samples; batches are assembled in order, `prefetch` ahead.
        with ThreadPoolExecutor(self.workers, thread_name_prefix="yolo-load") as pool:
            futures: list = []
            try:
                for k in range(min(self.prefetch, len(chunks))):
                    futures.append([pool.submit(ds.get, int(i), epoch) for i in chunks[k]])
                for k in range(len(chunks)):
                    if k + self.prefetch < len(chunks):
                        futures.append([pool.submit(ds.get, int(i), epoch) for i in chunks[k + self.prefetch]])
                    samples = [f.result() for f in futures[k]]
                    futures[k] = None
                    yield collate(samples)
            finally:
                for fs in futures:
                    for f in fs or ():
                        f.cancel()
