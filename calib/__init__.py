"""Camera models, the sensor rig (cameras, LiDAR, extrinsics) and rig files. numpy + OpenCV only.

See docs/calib.md (conventions, rig file schema, commands) and docs/interfaces.md.
"""

from calib.camera import CameraModel, FisheyeCamera, PinholeCamera, make_camera_model
from calib.io import load_rig, parse_rig, read_scan, save_rig
from calib.rig import BASE, Camera, Lidar, Rig, invert_transform, transform_points

__all__ = [
    "CameraModel",
    "PinholeCamera",
    "FisheyeCamera",
    "make_camera_model",
    "Camera",
    "Lidar",
    "Rig",
    "BASE",
    "load_rig",
    "save_rig",
    "parse_rig",
    "read_scan",
    "invert_transform",
    "transform_points",
]
