# Example rig: five Intel RealSense D455 color cameras (1280x800, ~90 x 65 deg, Brown-Conrady
# distortion as the D455 color stream reports it) around the robot body for near 360 deg, and a
# 64-beam spinning LiDAR (2048 columns, +-22.5 deg, 120 m) on top.
#
# Frames (REP-103): base x forward, y left, z up; camera optical frames z forward, x right, y down.
# A camera looking along base azimuth A (deg, counter-clockwise from +x) has
# rpy_deg [-90, 0, A - 90]: roll -90 then yaw turns the optical frame's z onto the azimuth.
# The cameras sit 0.5 m above the base origin on a 0.16 m radius; the LiDAR 0.78 m up.
# Schema: docs/calib.md.
schema: earlap-rig
version: 1
name: d455x5
cameras:
  - name: front                    # azimuth 0
    model: pinhole
    width: 1280
    height: 800
    intrinsics: [641.27, 640.58, 639.61, 401.12]          # fx fy cx cy (px)
    distortion: [-0.0553, 0.0647, -0.00047, 0.00061, -0.0208]   # k1 k2 p1 p2 k3
    T_base_camera:
      translation: [0.16, 0.0, 0.5]
      rpy_deg: [-90.0, 0.0, -90.0]
    topic: /front/color/image_raw
  - name: front_left               # azimuth +72
    model: pinhole
    width: 1280
    height: 800
    intrinsics: [639.84, 639.12, 641.05, 398.77]
    distortion: [-0.0561, 0.0662, 0.00052, -0.00038, -0.0215]
    T_base_camera:
      translation: [0.049443, 0.152169, 0.5]
      rpy_deg: [-90.0, 0.0, -18.0]
    topic: /front_left/color/image_raw
  - name: rear_left                # azimuth +144
    model: pinhole
    width: 1280
    height: 800
    intrinsics: [642.03, 641.46, 638.42, 400.35]
    distortion: [-0.0547, 0.0631, -0.00029, 0.00044, -0.0199]
    T_base_camera:
      translation: [-0.129443, 0.094046, 0.5]
      rpy_deg: [-90.0, 0.0, 54.0]
    topic: /rear_left/color/image_raw
  - name: rear_right               # azimuth -144
    model: pinhole
    width: 1280
    height: 800
    intrinsics: [640.66, 640.01, 640.27, 402.08]
    distortion: [-0.0558, 0.0655, 0.00036, 0.00057, -0.0211]
    T_base_camera:
      translation: [-0.129443, -0.094046, 0.5]
      rpy_deg: [-90.0, 0.0, -234.0]
    topic: /rear_right/color/image_raw
  - name: front_right              # azimuth -72
    model: pinhole
    width: 1280
    height: 800
    intrinsics: [641.88, 641.19, 639.03, 399.64]
    distortion: [-0.0550, 0.0640, -0.00058, -0.00049, -0.0203]
    T_base_camera:
      translation: [0.049443, -0.152169, 0.5]
      rpy_deg: [-90.0, 0.0, -162.0]
    topic: /front_right/color/image_raw
lidar:
  name: lidar
  beams: 64
  columns: 2048
  vfov_deg: [-22.5, 22.5]          # lowest, highest beam elevation
  range_m: 120.0
  min_range_m: 0.3
  T_base_lidar:
    translation: [0.0, 0.0, 0.78]
    rpy_deg: [0.0, 0.0, 0.0]
  topic: /lidar/points
