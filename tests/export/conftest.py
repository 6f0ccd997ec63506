"""Fixtures for the export tests: a tiny model checkpoint and a tiny drawn dataset (no sim)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

TINY_IMGSZ = (320, 192)  # W, H: multiples of the P5 stride 32
NAMES = ["box", "disc"]


def make_dataset(root: Path, n_train: int = 8, n_val: int = 4, size=(400, 240), seed: int = 0, n_test: int = 0) -> Path:
    """Coloured rectangles (class 0) and discs (class 1) on noise, upstream YOLO layout; a test
    split (frames of its own) when ``n_test``."""
    rng = np.random.default_rng(seed)
    w, h = size
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        if not n:
            continue
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 4)
            lines = []
            for _ in range(int(rng.integers(1, 4))):
                c = int(rng.integers(0, 2))
                bw, bh = int(rng.integers(30, 90)), int(rng.integers(30, 90))
                x0, y0 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
                color = [int(v) for v in rng.integers(0, 256, 3)]
                if c == 0:
                    cv2.rectangle(img, (x0, y0), (x0 + bw, y0 + bh), color, -1)
                else:
                    cv2.ellipse(img, (x0 + bw // 2, y0 + bh // 2), (bw // 2, bh // 2), 0, 0, 360, color, -1)
                lines.append(f"{c} {(x0 + bw / 2) / w:.6f} {(y0 + bh / 2) / h:.6f} {bw / w:.6f} {bh / h:.6f}")
            cv2.imwrite(str(root / "images" / split / f"{i:03d}.jpg"), img)
            (root / "labels" / split / f"{i:03d}.txt").write_text("\n".join(lines) + "\n")
    test = "test: images/test\n" if n_test else ""
    (root / "data.yaml").write_text(f"path: {root}\ntrain: images/train\nval: images/val\n{test}nc: 2\nnames: {NAMES}\n")
    return root / "data.yaml"


def tiny_model(act: str = "silu", seed: int = 0):
    import torch

    import models

    torch.manual_seed(seed)
    return models.build_model("yolov5n", nc=len(NAMES), act=act, names=NAMES)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("tinydata"), n_test=3)


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory) -> Path:
    import models

    p = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    models.save_checkpoint(tiny_model(), p, provenance={"test": "export"})
    return p


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory, tiny_ckpt, tiny_data) -> Path:
    """The full chain on the tiny model: prune, ReLU, 1-epoch fine-tunes, INT8 both targets (cpu in two
    forms), image input, a ladder of two sizes, every graph also at static batch 2."""
    from export.cli import main

    out = tmp_path_factory.mktemp("bundles") / "tiny"
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    rc = main([
        "build", str(tiny_ckpt), "--out", str(out), "--imgsz", *map(str, TINY_IMGSZ),
        "--prune-size", "0.2", "--round-to", "8", "--relu", "--data", str(tiny_data), "--epochs", "1", "--batch", "4",
        "--int8", "--calib", str(tiny_data), "--calib-images", "4", "--image-input", "--channels", "bgr",
        "--latency-runs", "2", "--save-checkpoint", "--ladder", "160x96", "--graph-batch", "2",
    ])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def make_tiny_model():
    """``make_tiny_model(act="silu", seed=0)`` -> a fresh yolov5n with the test's two classes."""
    return tiny_model


@pytest.fixture(scope="session")
def make_tiny_dataset():
    """``make_tiny_dataset(root, n_train, n_val, size, seed)`` -> path of its data.yaml."""
    return make_dataset
