"""``edge-calib import``: ROS camera_info or Kalibr camchain YAML -> a rig file.

* ``--ros FILE...``: one camera per camera_info file; intrinsics only. Extrinsics come from
  ``--template`` (same camera name) or are a placeholder (at the base origin, looking along +x),
  with a warning.
* ``--kalibr FILE``: all cameras of the chain with their relative extrinsics. The chain is
  placed on the robot by ``--template`` (the first camera takes its template pose) or else the
  base frame is Kalibr's IMU frame (camchain-imucam) or, for a camera-only chain, cam0 at the base
  origin looking along +x.
* The LiDAR block is copied from ``--template`` if given (a camera-only rig otherwise).
"""

from __future__ import annotations

import logging
import pathlib

import numpy as np

from earlap.errors import UserError
from calib.io import load_rig, placeholder_T_base_camera, read_kalibr_camchain, read_ros_camera_info, save_rig
from calib.rig import NAME_RE, Camera, Rig, invert_transform

log = logging.getLogger(__name__)


def add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--ros", nargs="+", metavar="FILE", help="ROS camera_info YAML file(s), one per camera")
    src.add_argument("--kalibr", metavar="FILE", help="Kalibr camchain (or camchain-imucam) YAML")
    p.add_argument("--out", required=True, metavar="RIG.yaml", help="rig file to write (atomically)")
    p.add_argument("--names", metavar="A,B,...",
                   help="camera names in file/chain order (default: camera_name for ROS, cam0, cam1, ... for Kalibr)")
    p.add_argument("--template", metavar="RIG.yaml",
                   help="existing rig: extrinsics by camera name (ROS), the chain's placement (Kalibr), the LiDAR")
    p.add_argument("--name", default="", help="rig name to write (default: the template's, else empty)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def _names(args, defaults: list[str]) -> list[str]:
    if args.names:
        names = [n.strip() for n in args.names.split(",")]
        if len(names) != len(defaults):
            raise UserError(f"--names gives {len(names)} names for {len(defaults)} cameras; give one name per camera, in order")
    else:
        names = defaults
    for n in names:
        if not NAME_RE.match(n) or n == "base":
            raise UserError(f"camera name {n!r} is not usable (letters, digits, _ , starting with a letter; not 'base'); pass --names A,B,...")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UserError(f"camera name(s) {', '.join(dup)} given twice; pass --names with unique names")
    return names


def build_rig(args) -> Rig:
    template = load_rig(args.template) if args.template else None
    lidar = template.lidar if template is not None else None
    cams: list[Camera] = []
    if args.ros:
        read = [read_ros_camera_info(f) for f in args.ros]
        names = _names(args, [r[0] for r in read])
        for (_, model), name, f in zip(read, names, args.ros):
            if template is not None and name in template.cameras:
                T = template.cameras[name].T_base_camera
                topic = template.cameras[name].topic
            else:
                T, topic = placeholder_T_base_camera(), ""
                log.warning("%s: camera %s has no extrinsics (camera_info holds intrinsics only): placeholder pose "
                            "at the base origin looking along +x; set T_base_camera in %s%s", f, name, args.out,
                            "" if template is None else f" (no camera {name!r} in the template)")
            cams.append(Camera(name=name, model=model, T_base_camera=T, topic=topic))
    else:
        chain, ref = read_kalibr_camchain(args.kalibr)
        names = _names(args, [c[0] for c in chain])
        first = names[0]
        if template is not None and first in template.cameras:
            T_base_ref = template.cameras[first].T_base_camera @ invert_transform(chain[0][2])
            log.info("placing the chain with %s's pose from %s", first, args.template)
        elif ref == "imu":
            T_base_ref = np.eye(4)
            log.warning("%s: the base frame is Kalibr's IMU frame; pass --template RIG.yaml (with a camera %r) to place "
                        "the chain on the robot", args.kalibr, first)
        else:
            T_base_ref = placeholder_T_base_camera()
            log.warning("%s: camera-only chain: %s placed at the base origin looking along +x; pass --template RIG.yaml "
                        "(with a camera %r) to place the chain on the robot", args.kalibr, first, first)
        for (_, model, T_ref_cam, topic), name in zip(chain, names):
            cams.append(Camera(name=name, model=model, T_base_camera=T_base_ref @ T_ref_cam, topic=topic))
    if lidar is not None and lidar.name in {c.name for c in cams}:
        raise UserError(f"camera name {lidar.name!r} clashes with the template's LiDAR; pass --names")
    return Rig(cams, lidar, name=args.name or (template.name if template is not None else ""))


def run(args) -> int:
    out = pathlib.Path(args.out)
    if out.exists() and not args.force:
        raise UserError(f"--out {out} exists; pass --force to overwrite it")
    rig = build_rig(args)
    src = " ".join(args.ros) if args.ros else args.kalibr
    header = f"Imported by edge-calib import from {src}" + (f" with template {args.template}" if args.template else "")
    save_rig(rig, out, header=header)
    print(f"{out}: {len(rig.cameras)} camera(s) ({', '.join(rig.cameras)})"
          + (f", LiDAR {rig.lidar.name}" if rig.lidar else ", no LiDAR") + "; check it with: edge-calib check " + str(out))
    return 0
