"""Camera models, the sensor rig (cameras, LiDAR, extrinsics) and rig files. numpy + OpenCV only."""

from calib.errors import UserError

__all__ = ["UserError"]
