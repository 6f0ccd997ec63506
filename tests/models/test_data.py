"""Datasets: data.yaml, label validation, letterbox, augmentation geometry, batches."""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from earlap.errors import UserError
from models import augment as aug
from models.data import (BatchLoader, YoloDataset, collate, label_path_for, list_images, load_data_config,
                         read_image, read_labels)

COLORS = [(0, 0, 255), (0, 255, 0), (255, 0, 0), (0, 255, 255)]  # BGR, one per class


def make_dataset(root: Path, n_train=6, n_val=3, size=(160, 128), seed=0, nc=3) -> Path:
    """Filled rectangles of one colour per class on grey; exact labels."""
    rng = np.random.default_rng(seed)
    w, h = size
    for split, n in (("train", n_train), ("val", n_val)):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            img = np.full((h, w, 3), 60, np.uint8)
            lines = []
            for c in rng.permutation(nc)[: rng.integers(1, nc + 1)]:
                bw, bh = (int(v) for v in rng.integers(14, 40, 2))
                x0, y0 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
                cv2.rectangle(img, (x0, y0), (x0 + bw - 1, y0 + bh - 1), COLORS[c], -1)
                lines.append(f"{c} {(x0 + bw / 2) / w:.6f} {(y0 + bh / 2) / h:.6f} {bw / w:.6f} {bh / h:.6f}")
            cv2.imwrite(str(root / "images" / split / f"{i:03d}.png"), img)
            (root / "labels" / split / f"{i:03d}.txt").write_text("\n".join(lines) + "\n")
    names = ["red", "green", "blue", "yellow"][:nc]
    (root / "data.yaml").write_text(f"train: images/train\nval: images/val\nnc: {nc}\nnames: {names}\n")
    return root / "data.yaml"


def colour_box(img: np.ndarray, c: int):
    """Bounding box (x1, y1, x2, y2, exclusive) of the pixels close to class c's colour."""
    d = np.abs(img.astype(np.int32) - np.asarray(COLORS[c])).sum(2)
    pts = cv2.findNonZero((d < 60).astype(np.uint8))
    if pts is None:
        return None
    x, y, w, h = cv2.boundingRect(pts)
    return np.array([x, y, x + w, y + h], np.float64)


# ------------------------------------------------------------------------------------- data.yaml


def test_data_yaml_dirs_lists_and_dict_names(tmp_path):
    yml = make_dataset(tmp_path)
    cfg = load_data_config(yml)
    assert cfg.names == ("red", "green", "blue") and cfg.nc == 3
    assert len(cfg.images("train")) == 6 and len(cfg.images("val")) == 3
    # A .txt list (relative to the list's folder), dict names, an explicit path.
    (tmp_path / "train.txt").write_text("./images/train/000.png\nimages/train/001.png\n\n")
    (tmp_path / "sub").mkdir()
    y2 = tmp_path / "sub" / "d.yaml"
    y2.write_text(f"path: ..\ntrain: train.txt\nval: [images/val]\nnames: {{0: a, 1: b, 2: c}}\n")
    cfg2 = load_data_config(y2)
    assert cfg2.names == ("a", "b", "c")
    assert [p.name for p in cfg2.images("train")] == ["000.png", "001.png"]
    assert label_path_for(tmp_path / "images" / "train" / "000.png") == tmp_path / "labels" / "train" / "000.txt"


@pytest.mark.parametrize(
    "text, needle",
    [
        ("train: a\nval: b\nnc: 2\nnames: [x, y, z]\n", "'nc'"),
        ("val: b\nnames: [x]\n", "'train'"),
        ("train: a\nval: b\n", "'names'"),
        ("train: a\nval: b\nnames: {0: x, 2: y}\n", "'names'"),
        ("train: [a\n", "YAML"),
        ("- just\n- a list\n", "mapping"),
    ],
)
def test_data_yaml_errors_name_the_key(tmp_path, text, needle):
    y = tmp_path / "d.yaml"
    y.write_text(text)
    with pytest.raises(UserError, match=needle) as e:
        load_data_config(y)
    assert str(y) in str(e.value) and "\n" not in str(e.value)


def test_missing_yaml_and_empty_split(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        load_data_config(tmp_path / "nope.yaml")
    (tmp_path / "images" / "train").mkdir(parents=True)
    (tmp_path / "images" / "val").mkdir(parents=True)
    (tmp_path / "d.yaml").write_text("train: images/train\nval: images/val\nnames: [a]\n")
    cfg = load_data_config(tmp_path / "d.yaml")
    with pytest.raises(UserError, match="no images"):
        cfg.images("train")
    (tmp_path / "d.yaml").write_text("train: nowhere\nval: images/val\nnames: [a]\n")
    with pytest.raises(UserError, match="nowhere"):
        list_images(load_data_config(tmp_path / "d.yaml"), "train")
    with pytest.raises(UserError, match="no images"):
        YoloDataset([], 1, (64, 64))


# ------------------------------------------------------------------------------------- labels


@pytest.mark.parametrize(
    "line, needle",
    [
        ("0 0.5 0.5 0.2", "5 columns"),
        ("0 0.5 0.5 0.2 0.2 0.1", "5 columns"),
        ("0 0.5 abc 0.2 0.2", "non-numeric"),
        ("3 0.5 0.5 0.2 0.2", "out of range"),
        ("-1 0.5 0.5 0.2 0.2", "out of range"),
        ("1.5 0.5 0.5 0.2 0.2", "out of range"),
        ("0 1.2 0.5 0.2 0.2", "normalized"),
        ("0 0.5 -0.1 0.2 0.2", "normalized"),
        ("0 0.5 0.5 0.0 0.2", "width/height"),
        ("0 0.5 0.5 0.2 -0.3", "width/height"),
        ("0 0.5 nan 0.2 0.2", "non-finite"),
    ],
)
def test_bad_label_lines_name_file_and_line(tmp_path, line, needle):
    p = tmp_path / "x.txt"
    p.write_text(f"1 0.5 0.5 0.1 0.1\n\n{line}\n")
    with pytest.raises(UserError, match=needle) as e:
        read_labels(p, nc=3)
    assert f"{p}:3" in str(e.value) and "\n" not in str(e.value)


def test_labels_tolerate_epsilon_clip_and_dedupe(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("0 0.9 0.5 0.4 0.2\n0 0.9 0.5 0.4 0.2\n2 1.0005 0.5 0.2 0.2\n")
    lb = read_labels(p, nc=3)
    assert lb.shape == (2, 5)
    # Box 0 sticks out on the right: x 0.7..1.1 is clipped to 0.7..1.0.
    b0 = lb[lb[:, 0] == 0][0]
    np.testing.assert_allclose(b0[1:], [0.85, 0.5, 0.3, 0.2], atol=1e-6)
    assert read_labels(tmp_path / "missing.txt", nc=3).shape == (0, 5)


def test_bad_label_is_reported_when_the_dataset_opens(tmp_path):
    yml = make_dataset(tmp_path)
    bad = tmp_path / "labels" / "train" / "002.txt"
    bad.write_text("0 0.5 0.5 0.1 0.1\n7 0.5 0.5 0.1 0.1\n")
    with pytest.raises(UserError, match=f"{bad}:2"):
        YoloDataset.from_config(load_data_config(yml), "train", (160, 128))


def test_undecodable_images_are_named(tmp_path):
    yml = make_dataset(tmp_path)
    junk = tmp_path / "images" / "train" / "001.png"
    junk.write_bytes(b"this is not an image")
    with pytest.raises(UserError, match="001.png"):
        YoloDataset.from_config(load_data_config(yml), "train", (160, 128))
    # A valid header with a truncated body passes the cheap check and fails when decoded,
    # also from inside a loader thread.
    good = (tmp_path / "images" / "train" / "000.png").read_bytes()
    junk.write_bytes(good[: len(good) // 3])
    with pytest.raises(UserError, match="001.png"):
        read_image(junk)
    ds = YoloDataset.from_config(load_data_config(yml), "train", (160, 128))
    with pytest.raises(UserError, match="001.png"):
        list(BatchLoader(ds, 2, workers=2))


# ------------------------------------------------------------------------------------- geometry


def test_letterbox_maps_labels_onto_the_pixels(tmp_path):
    # A 200x100 source into 128x128: scale 0.64, 128x64 image, 32 rows of padding on top.
    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    img = np.full((100, 200, 3), 60, np.uint8)
    cv2.rectangle(img, (40, 20), (119, 59), COLORS[1], -1)  # x 40..120, y 20..60 (exclusive)
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    (tmp_path / "labels" / "a.txt").write_text(f"1 {80 / 200} {40 / 100} {80 / 200} {40 / 100}\n")
    ds = YoloDataset([tmp_path / "images" / "a.png"], 3, (128, 128))
    s = ds.get(0)
    assert s.image.shape == (128, 128, 3)
    np.testing.assert_allclose(s.boxes[0], [40 * 0.64, 20 * 0.64 + 32, 120 * 0.64, 60 * 0.64 + 32], atol=1e-4)
    np.testing.assert_allclose(s.boxes[0], colour_box(s.image, 1), atol=1.0)
    assert (s.image[:31] == 114).all() and (s.image[-31:] == 114).all()


def _boxes_follow_pixels(img, cls, boxes, tol=2.5):
    for c, b in zip(cls, boxes):
        ref = colour_box(img, int(c))
        assert ref is not None
        np.testing.assert_allclose(b, ref, atol=tol)


@pytest.mark.parametrize("seed", range(4))
def test_augmentations_keep_labels_on_their_objects(tmp_path, seed):
    # One object per class, so each class's pixels identify its box after every transform.
    yml = make_dataset(tmp_path, n_train=4, n_val=1, size=(192, 160), seed=seed)
    cfg = aug.AugmentConfig(hsv_h=0, hsv_s=0, hsv_v=0, degrees=0, translate=0.1, scale=0.4, fliplr=0.5, mosaic=0.0)
    ds = YoloDataset.from_config(load_data_config(yml), "train", (192, 160), augment=cfg, seed=seed)
    for i in range(len(ds)):
        for epoch in range(3):
            s = ds.get(i, epoch)
            assert s.image.shape == (160, 192, 3)
            # The warp clips boxes at the border, and keeps only boxes mostly inside.
            _boxes_follow_pixels(s.image, s.cls, s.boxes)


def test_hflip_and_crop_exactly():
    img = np.full((60, 100, 3), 60, np.uint8)
    cv2.rectangle(img, (10, 5), (29, 24), COLORS[0], -1)
    boxes = np.array([[10, 5, 30, 25]], np.float32)
    f, fb = aug.hflip(img, boxes)
    np.testing.assert_array_equal(fb, [[70, 5, 90, 25]])
    np.testing.assert_array_equal(colour_box(f, 0), fb[0])
    rng = np.random.default_rng(0)
    for _ in range(20):
        c, cc, cb = aug.random_crop(img, np.array([0]), boxes, (48, 32), rng, object_p=1.0)
        assert c.shape == (32, 48, 3)
        assert len(cb) == 1  # placed on the object: its centre is inside the window
        ref = colour_box(c, 0)
        np.testing.assert_allclose(cb[0], ref, atol=0)


def test_mosaic_keeps_native_scale():
    parts = []
    for c in range(4):
        im = np.full((64, 96, 3), 60, np.uint8)
        cv2.rectangle(im, (30, 20), (59, 39), COLORS[c], -1)
        parts.append((im, np.array([c]), np.array([[30, 20, 60, 40]], np.float32)))
    rng = np.random.default_rng(3)
    for _ in range(10):
        out, cls, boxes = aug.mosaic4(parts, (96, 64), rng)
        assert out.shape == (64, 96, 3)
        for c, b in zip(cls, boxes):
            ref = colour_box(out, int(c))
            np.testing.assert_allclose(b, ref, atol=0)
            if 0 < b[0] and b[2] < 96 and 0 < b[1] and b[3] < 64:  # not cut: native size 30x20
                np.testing.assert_allclose([b[2] - b[0], b[3] - b[1]], [30, 20])


def test_hsv_gain():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    same = img.copy()
    aug.hsv_gain(same, rng, 0, 0, 0)
    np.testing.assert_array_equal(same, img)
    grey = np.full((8, 8, 3), 100, np.uint8)
    aug.hsv_gain(grey, np.random.default_rng(1), 0.5, 0.9, 0.0)  # hue/saturation leave grey grey
    assert np.abs(grey.astype(int) - 100).max() <= 1
    changed = img.copy()
    aug.hsv_gain(changed, np.random.default_rng(2), 0.015, 0.7, 0.4)
    assert changed.shape == img.shape and not np.array_equal(changed, img)


def test_crop_dataset_yields_windows_at_native_scale(tmp_path):
    yml = make_dataset(tmp_path, n_train=4, size=(192, 160))
    ds = YoloDataset.from_config(load_data_config(yml), "train", (192, 160), augment=aug.AugmentConfig(
        hsv_h=0, hsv_s=0, hsv_v=0, translate=0, scale=0, fliplr=0, crop_object=1.0), crop=(96, 64))
    full = YoloDataset.from_config(load_data_config(yml), "train", (192, 160))
    for i in range(len(ds)):
        s = ds.get(i, 0)
        assert s.image.shape == (64, 96, 3) and len(s.cls) >= 1
        _boxes_follow_pixels(s.image, s.cls, s.boxes, tol=1e-3)
        sizes_full = {int(c): b[2:] - b[:2] for c, b in zip(full.get(i).cls, full.get(i).boxes)}
        for c, b in zip(s.cls, s.boxes):  # an uncut box keeps its full-frame pixel size
            if b[0] > 0 and b[1] > 0 and b[2] < 96 and b[3] < 64:
                np.testing.assert_allclose(b[2:] - b[:2], sizes_full[int(c)], atol=1e-4)
    with pytest.raises(UserError, match="--crop"):
        YoloDataset.from_config(load_data_config(yml), "train", (192, 160), crop=(256, 64))


# ------------------------------------------------------------------------------------- batches


def test_batches_are_deterministic_and_normalized(tmp_path):
    yml = make_dataset(tmp_path, n_train=7, size=(128, 96))
    cfg = load_data_config(yml)
    mk = lambda: YoloDataset.from_config(cfg, "train", (128, 96), augment=aug.AugmentConfig(), seed=5)
    a = list(BatchLoader(mk(), 3, shuffle=True, workers=0))
    b = list(BatchLoader(mk(), 3, shuffle=True, workers=2))
    assert [len(x) for x in a] == [3, 3, 1]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.images, y.images)
        np.testing.assert_array_equal(x.targets, y.targets)
    loader = BatchLoader(mk(), 3, shuffle=True, workers=2)
    loader.set_epoch(1)
    assert not all(np.array_equal(x.images, y.images) for x, y in zip(a, loader))
    # Targets: [image, cls, cx, cy, w, h] normalized to the batch image; images RGB CHW.
    batch = a[0]
    for t in batch.targets:
        s = batch.samples[int(t[0])]
        k = [j for j in range(len(s.cls)) if s.cls[j] == t[1]][0]
        x1, y1, x2, y2 = s.boxes[k]
        np.testing.assert_allclose(t[2:], [(x1 + x2) / 256, (y1 + y2) / 192, (x2 - x1) / 128, (y2 - y1) / 96],
                                   atol=1e-6)
    np.testing.assert_array_equal(batch.images[0], batch.samples[0].image[:, :, ::-1].transpose(2, 0, 1))
    s0 = batch.samples[0]
    empty = collate([dataclasses.replace(s0, cls=s0.cls[:0], boxes=s0.boxes[:0])])
    assert empty.targets.shape == (0, 6)


# ------------------------------------------------------------------------------- hard negatives

K_META = [[100.0, 0.0, 96.0], [0.0, 100.0, 80.0], [0.0, 0.0, 1.0]]
DISTRACTOR = {"name": "bucket", "position": [0.0, 0.0, 10.0], "extents": [2.0, 2.0, 2.0], "yaw": 0.0}
NEG_BOX = (96 - 100 / 9, 80 - 100 / 9, 96 + 100 / 9, 80 + 100 / 9)  # DISTRACTOR seen by K_META, nearest face z = 9


def make_negative_dataset(root: Path, n=4, with_meta=True) -> Path:
    """192x160 frames: a labelled red square (class 0) and an unlabelled yellow one where the
    render metadata's distractor projects (the hard negative)."""
    (root / "images" / "train").mkdir(parents=True)
    (root / "labels" / "train").mkdir(parents=True)
    recs = []
    for i in range(n):
        img = np.full((160, 192, 3), 60, np.uint8)
        x0 = 8 + 12 * i
        cv2.rectangle(img, (x0, 10), (x0 + 23, 33), COLORS[0], -1)
        x1, y1, x2, y2 = (round(v) for v in NEG_BOX)
        cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), COLORS[3], -1)
        cv2.imwrite(str(root / "images" / "train" / f"{i:03d}.png"), img)
        (root / "labels" / "train" / f"{i:03d}.txt").write_text(f"0 {(x0 + 12) / 192:.6f} {22 / 160:.6f} {24 / 192:.6f} {24 / 160:.6f}\n")
        recs.append({"image": f"images/train/{i:03d}.png", "width": 192, "height": 160,
                     "camera": {"kind": "pinhole", "K": K_META}, "T_world_camera": np.eye(4).tolist(),
                     "distractors": [DISTRACTOR]})
    if with_meta:
        (root / "meta").mkdir()
        (root / "meta" / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    (root / "data.yaml").write_text("train: images/train\nval: images/train\nnames: [red, green, blue]\n")
    return root / "data.yaml"


def _has_yellow(img) -> bool:
    return colour_box(img, 3) is not None


def test_random_crop_places_windows_on_negatives_and_returns_them_marked():
    img = np.full((120, 200, 3), 60, np.uint8)
    cv2.rectangle(img, (10, 10), (29, 29), COLORS[0], -1)
    cv2.rectangle(img, (150, 80), (169, 99), COLORS[3], -1)
    cls = np.array([0, -1])
    boxes = np.array([[10, 10, 30, 30], [150, 80, 170, 100]], np.float32)
    for seed in range(50):
        c, cc, cb = aug.random_crop(img, cls, boxes, (48, 32), np.random.default_rng(seed), 0.0, 0.25, 1.0)
        assert _has_yellow(c) and -1 in cc.tolist()  # the window holds the negative's centre
        np.testing.assert_allclose(cb[cc == -1][0], colour_box(c, 3), atol=0)
    # negative_p 0: the negative rows change nothing (same windows as without them, same draws)
    for seed in range(50):
        a = aug.random_crop(img, cls, boxes, (48, 32), np.random.default_rng(seed), 0.5, 0.25, 0.0)
        b = aug.random_crop(img, cls[:1], boxes[:1], (48, 32), np.random.default_rng(seed), 0.5, 0.25)
        np.testing.assert_array_equal(a[0], b[0])
    # a window on an object is still taken first, with object_p
    for seed in range(20):
        c, cc, _ = aug.random_crop(img, cls, boxes, (48, 32), np.random.default_rng(seed), 1.0, 0.25, 1.0)
        assert 0 in cc.tolist()


def test_dataset_hard_negatives_from_render_metadata_never_become_labels(tmp_path):
    yml = make_negative_dataset(tmp_path)
    plain = dict(hsv_h=0, hsv_s=0, hsv_v=0, translate=0, scale=0, fliplr=0, mosaic=0.0, crop_object=0.0)
    ds = YoloDataset.from_config(load_data_config(yml), "train", (192, 160),
                                 augment=aug.AugmentConfig(**plain, crop_negative=1.0), crop=(64, 48))
    assert ds.negatives is not None and all(len(n) == 1 for n in ds.negatives)
    np.testing.assert_allclose(ds.negatives[0][0], NEG_BOX)
    for i in range(len(ds)):
        for epoch in range(5):
            s = ds.get(i, epoch)
            assert _has_yellow(s.image)  # every window on the distractor
            assert (s.cls >= 0).all()  # and it is not a label
            _boxes_follow_pixels(s.image, s.cls, s.boxes, tol=1e-3)
    # with mosaic and scale the negatives follow the pixels: more yellow windows than without them
    moved = dict(plain, translate=0.1, scale=0.3, mosaic=1.0)
    counts = {}
    for p in (0.0, 1.0):
        d = YoloDataset.from_config(load_data_config(yml), "train", (192, 160),
                                    augment=aug.AugmentConfig(**moved, crop_negative=p), crop=(64, 48))
        samples = [d.get(i, e) for i in range(len(d)) for e in range(25)]
        assert all((s.cls >= 0).all() for s in samples)
        counts[p] = sum(_has_yellow(s.image) for s in samples)
    assert counts[1.0] > counts[0.0] + 20 and counts[1.0] >= 0.8 * 100


def test_hard_negatives_need_metadata(tmp_path):
    yml = make_negative_dataset(tmp_path, with_meta=False)
    cfg = aug.AugmentConfig(crop_negative=0.5)
    with pytest.raises(UserError, match="render metadata"):
        YoloDataset.from_config(load_data_config(yml), "train", (192, 160), augment=cfg, crop=(64, 48))
    with pytest.raises(UserError, match="crop_negative"):
        YoloDataset(list_images(load_data_config(yml), "train"), 3, (192, 160), augment=cfg, crop=(64, 48))
    # without a crop (or at 0) the option is inert and needs nothing
    assert YoloDataset.from_config(load_data_config(yml), "train", (192, 160), augment=cfg).negatives is None
    with pytest.raises(ValueError, match="crop_negative"):
        aug.AugmentConfig(crop_negative=1.5)
