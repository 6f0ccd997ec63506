"""Calibration images for INT8: from a folder or a dataset, letterboxed exactly as inference does.

``--calib DIR`` takes every image in DIR (sorted; not recursive); ``--calib DATA.yaml`` takes the
dataset's train split (the val split stays unseen, for the accuracy figures). ``--calib-images N``
takes N of them, spread evenly over the sorted list. Each image is decoded with OpenCV (BGR),
letterboxed with :func:`edge.letterbox.letterbox` (one scale factor, centred, pad 114, bilinear: the
robot's geometry) and converted to the graph's input, so the ranges seen in calibration are the
ranges seen on the robot.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from earlap.errors import OptionError, UserError
from edge.letterbox import letterbox

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".bmp", ".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp")


def list_calibration_images(source: str | os.PathLike, n: int | None = None) -> list[Path]:
    """Image paths for calibration; one-line UserError if there are none."""
    src = Path(source)
    if src.is_dir():
        try:
            files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        except OSError as exc:
            raise OptionError("{calib} {src}: cannot read the folder ({err}); check its permissions", "calib", src=src, err=exc.strerror) from None
        if not files:
            raise OptionError("{calib} {src}: no images ({suffixes}) in the folder; give a folder of calibration images or a data.yaml",
                              "calib", src=src, suffixes=", ".join(IMAGE_SUFFIXES))
    elif src.is_file() and src.suffix.lower() in (".yaml", ".yml"):
        from models.data import load_data_config

        files = list(load_data_config(src).images("train"))
    elif src.exists():
        raise OptionError("{calib} {src}: neither a folder of images nor a data.yaml", "calib", src=src)
    else:
        raise OptionError("{calib} {src}: does not exist; give a folder of calibration images or a data.yaml", "calib", src=src)
    if n is not None:
        if n < 1:
            raise OptionError("{calib_images} {n}: must be at least 1", "calib_images", n=n)
        if n < len(files):
            idx = np.linspace(0, len(files) - 1, n).round().astype(int)
            files = [files[i] for i in np.unique(idx)]
    return files


def load_letterboxed(paths, imgsz) -> tuple[np.ndarray, list[str]]:
    """Decode and letterbox ``paths``: (K, H, W, 3) uint8 BGR, and the files that failed to decode.

    Images that fail to decode are skipped and counted (one bad file does not stop a calibration);
    if none decodes it is a UserError.
    """
    w, h = imgsz
    out, bad = [], []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            bad.append(str(p))
            continue
        lb, _ = letterbox(img, w, h)
        out.append(lb)
    if bad:
        log.warning("calibration: %d of %d images could not be decoded and were skipped (first: %s)", len(bad), len(paths), bad[0])
    if not out:
        where = Path(paths[0]).parent if paths else "?"
        raise UserError(f"calibration: none of the {len(paths)} images in {where} could be decoded; give readable images")
    return np.stack(out), bad


class CalibrationReader:
    """An onnxruntime ``CalibrationDataReader`` over letterboxed uint8 BGR frames (K, H, W, 3).

    ``input_format``/``channels`` say what the graph being calibrated takes.
    """

    def __init__(self, frames_bgr: np.ndarray, input_name: str = "images", input_format: str = "float32_nchw",
                 channels: str = "rgb"):
        from onnxruntime.quantization import CalibrationDataReader  # noqa: F401  (the protocol we follow)

        self.frames = frames_bgr
        self.input_name = input_name
        self.input_format = input_format
        self.channels = channels
        self._i = 0

    def __len__(self) -> int:
        return len(self.frames)

    def get_next(self):
        from export.onnx_export import to_graph_input

        if self._i >= len(self.frames):
            return None
        x = to_graph_input(self.frames[self._i : self._i + 1], self.input_format, self.channels)
        self._i += 1
        return {self.input_name: x}

    def rewind(self) -> None:
        self._i = 0

    def set_range(self, start_index: int, end_index: int) -> None:  # CalibStridedMinMax protocol
        self._i = start_index
