"""``edge-calib``: rig files: check, overlay, import."""

from earlap.cli import dispatch

COMMANDS = {
    "check": ("calib.commands.check", "validate a rig file and summarize camera coverage"),
    "overlay": ("calib.commands.overlay", "draw LiDAR points on an image, colored by range"),
    "import": ("calib.commands.import_", "convert ROS camera_info or Kalibr camchain YAML to a rig file"),
}


def main(argv=None) -> int:
    return dispatch("edge-calib", "Camera models and the sensor rig.", COMMANDS, argv)
