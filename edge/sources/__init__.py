"""Sources: cameras, LiDAR and odometry behind one small interface (see :mod:`edge.sources.base`).

| kind        | loader            | what                                                             |
|-------------|-------------------|------------------------------------------------------------------|
| `synthetic` | `sim.source.SyntheticSource` | the simulated 5-camera rig + LiDAR + odometry (the `sim` package, loaded only when asked for), GT |
| `opencv`    | `OpenCVSource`    | `cv2.VideoCapture`: V4L2 device, video file, RTSP/HTTP URL       |
| `folder`    | `FolderSource`    | a folder of images with timestamps (file, names or a rate)       |
| `bag`       | `BagSource`       | ROS1/ROS2 bags: Image, CompressedImage, PointCloud2, Odometry    |
| `ros2`      | `Ros2Source`      | live ROS 2 topics through rclpy (the `[ros2]` extra, imported only when asked for) |

``make_loader(cfg, rig, where, base_dir)`` picks the loader for a source's config model.
"""

from __future__ import annotations

from pathlib import Path

from edge.sources.bag import BagConfig, BagSource
from edge.sources.base import (
    FORMATS,
    STREAM_KINDS,
    CameraFrame,
    GroundTruth,
    Pacer,
    Pose,
    Scan,
    SourceLoader,
    SourceRunner,
    Stream,
    StreamInfo,
    check_frame,
)
from edge.sources.folder import FolderConfig, FolderSource
from edge.sources.opencv import OpenCVConfig, OpenCVSource
from edge.sources.ros2 import Ros2Config, Ros2Source
from edge.sources.synthetic import SyntheticConfig

SOURCE_KINDS = ("synthetic", "opencv", "folder", "bag", "ros2")


def synthetic_source():
    """The simulator's source class (``sim.source.SyntheticSource``), imported now: the robot
    install has no simulator, and a config that asks for it gets one line saying what to install."""
    try:
        from sim.source import SyntheticSource
    except ImportError as exc:
        from earlap.errors import UserError

        raise UserError(f"sources: kind synthetic needs the simulator, which is not installed here ({exc}); "
                        "install it with `pip install ./sim` from the repository (make demo does), or use a "
                        "camera, folder or bag source") from None
    return SyntheticSource


def simulator_warmups() -> dict:
    """The simulator's numba warm-up groups (``sim.source.WARMUPS``: name -> function) for
    ``edge warmup``; none on an install without the simulator (the robot's)."""
    try:
        from sim.source import WARMUPS
    except ImportError:
        return {}
    return dict(WARMUPS)


def make_loader(cfg, rig, where: str = "sources", base_dir: Path | None = None, progress: bool = True) -> SourceLoader:
    """The loader for one ``sources[]`` entry (a validated config model)."""
    if isinstance(cfg, SyntheticConfig):
        if cfg.cache_dir and base_dir is not None and not Path(cfg.cache_dir).expanduser().is_absolute():
            cfg = cfg.model_copy(update={"cache_dir": str(base_dir / cfg.cache_dir)})
        return synthetic_source()(cfg, rig, progress=progress)
    if isinstance(cfg, OpenCVConfig):
        if base_dir is not None and isinstance(cfg.uri, str) and "://" not in cfg.uri and not cfg.uri.isdigit() \
                and not cfg.uri.startswith("/") and not cfg.uri.startswith("~"):
            cfg = cfg.model_copy(update={"uri": str(base_dir / cfg.uri)})
        return OpenCVSource(cfg, rig, where)
    if isinstance(cfg, FolderConfig):
        return FolderSource(cfg, rig, where, base_dir)
    if isinstance(cfg, BagConfig):
        return BagSource(cfg, rig, where, base_dir)
    if isinstance(cfg, Ros2Config):
        return Ros2Source(cfg, rig, where)  # rclpy is imported when the loader opens it
    raise TypeError(f"unknown source config {type(cfg).__name__}")


__all__ = [
    "FORMATS",
    "SOURCE_KINDS",
    "STREAM_KINDS",
    "BagConfig",
    "BagSource",
    "CameraFrame",
    "FolderConfig",
    "FolderSource",
    "GroundTruth",
    "OpenCVConfig",
    "OpenCVSource",
    "Pacer",
    "Pose",
    "Ros2Config",
    "Ros2Source",
    "Scan",
    "SourceLoader",
    "SourceRunner",
    "Stream",
    "StreamInfo",
    "SyntheticConfig",
    "check_frame",
    "make_loader",
    "synthetic_source",
]
