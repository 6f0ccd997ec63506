"""Rig files (validation, round trip, atomic save), ROS camera_info and Kalibr import, scan files."""

import os
import pathlib
import textwrap

import numpy as np
import pytest

from calib import load_rig, read_scan, save_rig
from earlap.errors import UserError
from calib.camera_files import read_kalibr_camchain, read_ros_camera_info
from calib.io import parse_rig, rig_to_yaml
from calib.rig import R_BASE_OPTICAL_FORWARD, invert_transform, rpy_deg_to_matrix

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "calib" / "rigs" / "d455x5.yaml"

VALID = textwrap.dedent("""\
    schema: earlap-rig
    version: 1
    name: test
    cameras:
      - name: front
        model: pinhole
        width: 640
        height: 480
        intrinsics: [500.0, 501.0, 319.5, 239.5]
        distortion: [-0.05, 0.01, 0.001, -0.001, 0.0]
        T_base_camera:
          translation: [0.1, 0.0, 0.5]
          rpy_deg: [-90.0, 0.0, -90.0]
      - name: left
        model: fisheye
        width: 800
        height: 600
        intrinsics: [300.0, 300.0, 400.0, 300.0]
        distortion: [0.01, -0.002, 0.0, 0.0]
        T_base_camera:
          translation: [0.0, 0.1, 0.5]
          quaternion_xyzw: [-0.5, 0.5, -0.5, 0.5]
    lidar:
      name: lidar
      beams: 32
      columns: 1024
      vfov_deg: [-16.6, 16.6]
      range_m: 100.0
      T_base_lidar:
        matrix:
          - [1.0, 0.0, 0.0, 0.0]
          - [0.0, 1.0, 0.0, 0.0]
          - [0.0, 0.0, 1.0, 0.8]
          - [0.0, 0.0, 0.0, 1.0]
    """)


def write(tmp_path, text, name="rig.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def line_of(text, needle):
    """Line (1-based) of the last occurrence of needle: the offending one for duplicates."""
    return [i + 1 for i, l in enumerate(text.splitlines()) if needle in l][-1]


def test_valid_rig_loads_with_all_three_transform_forms(tmp_path):
    rig = load_rig(write(tmp_path, VALID))
    assert list(rig.cameras) == ["front", "left"] and rig.name == "test"
    assert rig.cameras["left"].model.kind == "fisheye"
    assert np.allclose(rig.cameras["front"].T_base_camera[:3, :3], R_BASE_OPTICAL_FORWARD, atol=1e-12)
    # quaternion [-0.5, 0.5, -0.5, 0.5] is also the forward-looking optical rotation
    assert np.allclose(rig.cameras["left"].T_base_camera[:3, :3], R_BASE_OPTICAL_FORWARD, atol=1e-12)
    assert np.allclose(rig.lidar.T_base_lidar[:3, 3], [0, 0, 0.8])
    assert rig.lidar.vfov_deg == (-16.6, 16.6)


def test_pyyaml_exponent_strings_are_numbers(tmp_path):
    rig = load_rig(write(tmp_path, VALID.replace("[-0.05, 0.01, 0.001, -0.001, 0.0]", "[-5e-2, 1e-2, 1e-3, -1e-3, 0]")))
    assert np.allclose(rig.cameras["front"].model.dist, [-0.05, 0.01, 0.001, -0.001, 0.0])


BAD_CASES = [
    # (id, old, new, expected substring, line needle (in the mutated text) or None)
    ("missing-field", "    height: 480\n", "", "cameras[0].height: missing", None),
    ("missing-distortion", "    distortion: [0.01, -0.002, 0.0, 0.0]\n", "", "cameras[1].distortion: missing", None),
    ("unknown-model", "model: fisheye", "model: omni", "unknown camera model 'omni'", "model: omni"),
    ("wrong-dist-len", "[-0.05, 0.01, 0.001, -0.001, 0.0]", "[-0.05, 0.01, 0.001, -0.001]", "needs 5 coefficients", "distortion: [-0.05"),
    ("fisheye-dist-len", "[0.01, -0.002, 0.0, 0.0]", "[0.01, -0.002, 0.0, 0.0, 0.0]", "needs 4 coefficients", "distortion: [0.01"),
    ("zero-focal", "[500.0, 501.0, 319.5, 239.5]", "[0.0, 501.0, 319.5, 239.5]", "focal lengths must be > 0", "intrinsics: [0.0"),
    ("negative-width", "width: 640", "width: -640", "must be > 0", "width: -640"),
    ("fractional-height", "height: 480", "height: 480.5", "expected an integer", "height: 480.5"),
    ("pp-outside", "[500.0, 501.0, 319.5, 239.5]", "[500.0, 501.0, 900.0, 239.5]", "principal point (900, 239.5) is outside", "intrinsics: [500.0, 501.0, 900.0"),
    ("non-number", "[500.0, 501.0, 319.5, 239.5]", "[500.0, abc, 319.5, 239.5]", "not a number: 'abc'", "abc"),
    ("nan-intrinsic", "[500.0, 501.0, 319.5, 239.5]", "[500.0, .nan, 319.5, 239.5]", "must be finite", ".nan"),
    ("unknown-version", "version: 1", "version: 2", "unknown schema version 2", "version: 2"),
    ("wrong-schema", "schema: earlap-rig", "schema: something", "expected 'earlap-rig'", "schema: something"),
    ("no-schema", "schema: earlap-rig\n", "", "schema: missing", None),
    ("duplicate-camera", "name: left", "name: front", "duplicate name 'front'", "name: front", ),
    ("lidar-name-clash", "  name: lidar", "  name: left", "duplicate name 'left'", "  name: left"),
    ("base-name", "name: left", "name: base", "is the base frame's name", "name: base"),
    ("bad-name", "name: left", "name: 'left cam'", "invalid name", "name: 'left cam'"),
    ("duplicate-yaml-key", "    height: 480\n", "    height: 480\n    height: 481\n", "key 'height' appears twice", "height: 481"),
    ("unknown-key", "    width: 640\n", "    width: 640\n    distorion: [0, 0]\n", "unknown key", "distorion"),
    ("yaml-syntax", "    width: 640\n", "    width: [640\n", "invalid YAML", None),
    ("quat-not-unit", "[-0.5, 0.5, -0.5, 0.5]", "[-0.5, 0.5, -0.5, 0.6]", "not unit length", "quaternion_xyzw"),
    ("matrix-not-orthonormal", "- [1.0, 0.0, 0.0, 0.0]", "- [1.0, 0.1, 0.0, 0.0]", "not orthonormal", "matrix:"),
    ("matrix-reflection", "- [0.0, 0.0, 1.0, 0.8]", "- [0.0, 0.0, -1.0, 0.8]", "determinant -1", "matrix:"),
    ("matrix-last-row", "- [0.0, 0.0, 0.0, 1.0]", "- [0.0, 0.0, 0.1, 1.0]", "last row must be", "[0.0, 0.0, 0.1, 1.0]"),
    ("two-rotations", "      rpy_deg: [-90.0, 0.0, -90.0]\n", "      rpy_deg: [-90.0, 0.0, -90.0]\n      quaternion_xyzw: [0, 0, 0, 1]\n", "several rotations", None),
    ("no-rotation", "      rpy_deg: [-90.0, 0.0, -90.0]\n", "", "no rotation given", None),
    ("no-translation", "      translation: [0.1, 0.0, 0.5]\n", "", "translation: missing", None),
    ("bad-vfov", "[-16.6, 16.6]", "[16.6, -16.6]", "lowest < highest", "vfov_deg"),
    ("bad-range", "range_m: 100.0", "range_m: 0", "must be > 0", "range_m: 0"),
    ("empty-cameras", None, "schema: earlap-rig\nversion: 1\ncameras: []\n", "non-empty list", "cameras: []"),
    ("not-a-mapping", None, "- just\n- a list\n", "expected a mapping", None),
]


@pytest.mark.parametrize("case", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_rig_files_give_one_line_errors_with_file_line_and_key(tmp_path, case):
    _, old, new, expected, needle = case
    if old is None:
        text = new
    else:
        assert old in VALID, old
        text = VALID.replace(old, new, 1)
    path = write(tmp_path, text)
    with pytest.raises(UserError) as ei:
        load_rig(path)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(str(path)), msg
    assert expected in msg, msg
    if needle is not None:
        assert msg.startswith(f"{path}:{line_of(text, needle)}:"), msg
    assert ";" in msg  # what to do follows the reason


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        load_rig(tmp_path / "nope.yaml")
    with pytest.raises(UserError, match="is a directory"):
        load_rig(tmp_path)


def test_save_round_trip_exact(tmp_path):
    rig = load_rig(EXAMPLE)
    out = tmp_path / "out.yaml"
    save_rig(rig, out, header="round trip")
    again = load_rig(out)
    assert out.read_text().startswith("# round trip\nschema: earlap-rig\nversion: 1\n")
    assert list(again.cameras) == list(rig.cameras)
    for name, cam in rig.cameras.items():
        assert again.cameras[name].model == cam.model  # floats written exactly
        assert np.allclose(again.cameras[name].T_base_camera, cam.T_base_camera, atol=1e-14)
        assert again.cameras[name].topic == cam.topic
    li, lj = rig.lidar, again.lidar
    assert (li.name, li.beams, li.columns, li.vfov_deg, li.range_m, li.min_range_m, li.topic) == \
           (lj.name, lj.beams, lj.columns, lj.vfov_deg, lj.range_m, lj.min_range_m, lj.topic)
    assert np.allclose(li.T_base_lidar, lj.T_base_lidar, atol=1e-14)
    # saving again changes nothing but the last bits of the quaternions
    out2 = tmp_path / "out2.yaml"
    save_rig(again, out2, header="round trip")
    third = load_rig(out2)
    for name, cam in rig.cameras.items():
        assert third.cameras[name].model == cam.model
        assert np.allclose(third.cameras[name].T_base_camera, cam.T_base_camera, atol=1e-14)


def test_save_is_atomic(tmp_path, monkeypatch):
    rig = load_rig(EXAMPLE)
    out = tmp_path / "rig.yaml"
    out.write_text("old contents\n")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        save_rig(rig, out)
    assert out.read_text() == "old contents\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.yaml"]  # no temp file left
    with pytest.raises(UserError, match="does not exist"):
        save_rig(rig, tmp_path / "missing_dir" / "rig.yaml")


def test_parse_rig_from_dict_and_camera_only_rig():
    doc = {"schema": "earlap-rig", "version": 1, "cameras": [{
        "name": "c", "model": "pinhole", "width": 10, "height": 10, "intrinsics": [5, 5, 4.5, 4.5],
        "distortion": [0, 0, 0, 0, 0], "T_base_camera": {"translation": [0, 0, 0], "rpy_deg": [0, 0, 0]}}]}
    rig = parse_rig(doc, source="inline")
    assert rig.lidar is None and list(rig.cameras) == ["c"]
    assert "lidar" not in rig_to_yaml(rig)


# ---- ROS camera_info ---------------------------------------------------------------------------
ROS_CALIB = textwrap.dedent("""\
    image_width: 1280
    image_height: 800
    camera_name: front
    camera_matrix:
      rows: 3
      cols: 3
      data: [641.27, 0.0, 639.61, 0.0, 640.58, 401.12, 0.0, 0.0, 1.0]
    distortion_model: plumb_bob
    distortion_coefficients:
      rows: 1
      cols: 5
      data: [-0.0553, 0.0647, -0.00047, 0.00061, -0.0208]
    rectification_matrix:
      rows: 3
      cols: 3
      data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    projection_matrix:
      rows: 3
      cols: 4
      data: [641.27, 0.0, 639.61, 0.0, 0.0, 640.58, 401.12, 0.0, 0.0, 0.0, 1.0, 0.0]
    """)

ROS_ECHO = textwrap.dedent("""\
    header:
      stamp: {secs: 0, nsecs: 0}
      frame_id: left_color_optical_frame
    height: 800
    width: 1280
    distortion_model: rational_polynomial
    D: [-0.05, 0.06, 0.0001, 0.0002, -0.02, 0.0, 0.0, 0.0]
    K: [640.0, 0.0, 640.5, 0.0, 639.0, 400.5, 0.0, 0.0, 1.0]
    R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P: [640.0, 0.0, 640.5, 0.0, 0.0, 639.0, 400.5, 0.0, 0.0, 0.0, 1.0, 0.0]
    binning_x: 0
    binning_y: 0
    """)

ROS_OPENCV = textwrap.dedent("""\
    %YAML:1.0
    image_width: 640
    image_height: 480
    camera_name: webcam
    camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [722.9, 0, 306.5, 0, 726.0, 263.8, 0, 0, 1]
    distortion_model: plumb_bob
    distortion_coefficients: !!opencv-matrix
      rows: 1
      cols: 5
      dt: d
      data: [0.1097, -0.5567, -0.0019, 0.0002, 0]
    """)

ROS_FISHEYE = textwrap.dedent("""\
    image_width: 848
    image_height: 800
    camera_name: t265_left
    camera_matrix: {rows: 3, cols: 3, data: [286.2, 0.0, 421.5, 0.0, 286.3, 400.1, 0.0, 0.0, 1.0]}
    distortion_model: equidistant
    distortion_coefficients: {rows: 1, cols: 4, data: [-0.0087, 0.0463, -0.0439, 0.0083]}
    """)


def test_ros_camera_info_calibration_format(tmp_path):
    name, m = read_ros_camera_info(write(tmp_path, ROS_CALIB, "front.yaml"))
    assert name == "front" and m.kind == "pinhole" and (m.width, m.height) == (1280, 800)
    assert (m.fx, m.fy, m.cx, m.cy) == (641.27, 640.58, 639.61, 401.12)
    assert m.dist.tolist() == [-0.0553, 0.0647, -0.00047, 0.00061, -0.0208]


def test_ros_camera_info_message_echo_and_opencv_and_fisheye(tmp_path):
    name, m = read_ros_camera_info(write(tmp_path, ROS_ECHO, "left_cam.yaml"))
    assert name == "left_cam"  # no camera_name: the file stem
    assert m.kind == "pinhole" and m.dist.tolist() == [-0.05, 0.06, 0.0001, 0.0002, -0.02]
    name, m = read_ros_camera_info(write(tmp_path, ROS_OPENCV, "w.yaml"))
    assert name == "webcam" and m.fx == 722.9 and m.dist.size == 5
    name, m = read_ros_camera_info(write(tmp_path, ROS_FISHEYE, "f.yaml"))
    assert m.kind == "fisheye" and m.dist.tolist() == [-0.0087, 0.0463, -0.0439, 0.0083]


@pytest.mark.parametrize("old, new, expected", [
    ("D: [-0.05, 0.06, 0.0001, 0.0002, -0.02, 0.0, 0.0, 0.0]", "D: [-0.05, 0.06, 0.0001, 0.0002, -0.02, 0.1, 0.0, 0.0]", "cannot be modelled"),
    ("distortion_model: rational_polynomial", "distortion_model: fov", "'fov' cannot be modelled"),
    ("K: [640.0, 0.0, 640.5,", "K: [640.0, 2.0, 640.5,", "zero-skew"),
    ("K: [640.0, 0.0, 640.5,", "K: [-640.0, 0.0, 640.5,", "focal"),
    ("height: 800\n", "", "image_height: missing"),
    ("K: [640.0, 0.0, 640.5, 0.0, 639.0, 400.5, 0.0, 0.0, 1.0]", "K: [640.0, 0.0, 640.5]", "expected 9 numbers"),
    ("D: [-0.05, 0.06, 0.0001, 0.0002, -0.02, 0.0, 0.0, 0.0]", "", "distortion_coefficients: missing"),
    ("D: [-0.05, 0.06, 0.0001, 0.0002, -0.02, 0.0, 0.0, 0.0]", "D: [-0.05, 0.06, 0.0001, 0.0002, -0.02]",
     "D: rational_polynomial has 8 coefficients, got 5"),
    ("binning_x: 0", "binnig_x: 0", "binnig_x: unknown key; did you mean binning_x"),
    ("P: [640.0, 0.0, 640.5, 0.0,", "P: [640.0, 0.0 640.5, 0.0,", "P\\[1\\]: not a number"),
])
def test_ros_camera_info_rejects_what_it_cannot_model(tmp_path, old, new, expected):
    assert old in ROS_ECHO
    path = write(tmp_path, ROS_ECHO.replace(old, new), "c.yaml")
    with pytest.raises(UserError, match=expected) as ei:
        read_ros_camera_info(path)
    assert "\n" not in str(ei.value) and str(path) in str(ei.value)


def test_ros_camera_info_files_as_found_in_the_wild_are_refused_not_misread(tmp_path):
    """A 1280x800 file whose distortion key is misspelt (distortion_coefficents) and whose
    projection_matrix lost a comma (one entry reads "0. 0."): refused with file, line and key
    instead of a rig with zero distortion."""
    wild = ROS_CALIB.replace("distortion_coefficients:", "distortion_coefficents:")
    path = write(tmp_path, wild, "wild.yaml")
    with pytest.raises(UserError, match=r"wild.yaml:9: distortion_coefficents: unknown key; did you mean "
                                        r"distortion_coefficients\?") as ei:
        read_ros_camera_info(path)
    assert "\n" not in str(ei.value)
    comma = ROS_CALIB.replace("data: [641.27, 0.0, 639.61, 0.0, 0.0, 640.58", "data: [641.27, 0.0, 639.61, 0. 0., 640.58")
    path = write(tmp_path, comma, "comma.yaml")
    with pytest.raises(UserError, match=r"comma.yaml:\d+: projection_matrix.data\[3\]: not a number: '0. 0.'"):
        read_ros_camera_info(path)
    # plumb_bob with 4 coefficients (a model/count mismatch) and an unknown model are one line too
    four = ROS_CALIB.replace("cols: 5\n  data: [-0.0553, 0.0647, -0.00047, 0.00061, -0.0208]",
                             "cols: 4\n  data: [-0.0553, 0.0647, -0.00047, 0.00061]")
    assert four != ROS_CALIB
    with pytest.raises(UserError, match=r"four.yaml:9: distortion_coefficients: plumb_bob has 5 coefficients, got 4"):
        read_ros_camera_info(write(tmp_path, four, "four.yaml"))
    # what is optional warns: no distortion_model means plumb_bob
    no_model = ROS_CALIB.replace("distortion_model: plumb_bob\n", "")
    name, m = read_ros_camera_info(write(tmp_path, no_model, "nomodel.yaml"))
    assert m.kind == "pinhole" and m.dist.size == 5


def test_camera_info_model_is_the_check_for_files_and_messages():
    from calib.camera_files import camera_info_model

    K = [640.0, 0.0, 640.5, 0.0, 639.0, 400.5, 0.0, 0.0, 1.0]
    m = camera_info_model(1280, 800, "plumb_bob", [0.1, -0.2, 0.001, 0.002, 0.05], K, "/front/camera_info")
    assert (m.fx, m.cy) == (640.0, 400.5) and m.dist.tolist() == [0.1, -0.2, 0.001, 0.002, 0.05]
    assert camera_info_model(848, 800, "equidistant", [0.01, 0, 0, 0], K, "x").kind == "fisheye"
    for dm, d, expected in (("plumb_bob", [], "plumb_bob has 5 coefficients, got 0"),
                            ("equidistant", [0.1] * 5, "equidistant has 4 coefficients, got 5"),
                            ("fov", [0.1], "'fov' cannot be modelled"),
                            ("plumb_bob", [float("nan")] * 5, "not finite")):
        with pytest.raises(UserError, match=expected) as ei:
            camera_info_model(1280, 800, dm, d, K, "/front/camera_info", key=lambda n: f"msg.{n}")
        assert str(ei.value).startswith("/front/camera_info: msg.")


# ---- Kalibr ------------------------------------------------------------------------------------
KALIBR_CHAIN = textwrap.dedent("""\
    cam0:
      cam_overlaps: [1]
      camera_model: pinhole
      distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
      distortion_model: radtan
      intrinsics: [458.654, 457.296, 367.215, 248.375]
      resolution: [752, 480]
      rostopic: /cam0/image_raw
    cam1:
      T_cn_cnm1:
      - [0.9999972564778, 0.0022312314, 0.0003760188, -0.1100738838]
      - [-0.0022317018, 0.9999914264, 0.0034789438, 0.0003991361]
      - [-0.0003682561, -0.0034797757, 0.9999938778, -0.0008534792]
      - [0.0, 0.0, 0.0, 1.0]
      cam_overlaps: [0]
      camera_model: pinhole
      distortion_coeffs: [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
      distortion_model: radtan
      intrinsics: [457.587, 456.134, 379.999, 255.238]
      resolution: [752, 480]
      rostopic: /cam1/image_raw
    """)


def _imucam_text():
    """The same chain with T_cam_imu for both cameras (camchain-imucam form), consistent with T_cn_cnm1."""
    T_c0_i = np.eye(4)
    T_c0_i[:3, :3] = rpy_deg_to_matrix([1.0, -2.0, 3.0])
    T_c0_i[:3, 3] = [0.02, -0.05, 0.01]
    rows = KALIBR_CHAIN.split("cam1:")[1].split("cam_overlaps")[0]
    T_c1_c0 = np.array([[float(v) for v in line.strip()[3:-1].split(",")] for line in rows.strip().splitlines()[1:]])
    T_c1_i = T_c1_c0 @ T_c0_i

    def mat(T):
        return "\n".join("  - [" + ", ".join(repr(float(v)) for v in row) + "]" for row in T)

    text = KALIBR_CHAIN.replace("cam0:\n", "cam0:\n  T_cam_imu:\n" + mat(T_c0_i) + "\n", 1)
    text = text.replace("cam1:\n", "cam1:\n  T_cam_imu:\n" + mat(T_c1_i) + "\n", 1)
    return text, T_c0_i, T_c1_c0


def test_kalibr_camera_chain(tmp_path):
    chain, ref = read_kalibr_camchain(write(tmp_path, KALIBR_CHAIN, "camchain.yaml"))
    assert ref == "cam0" and [c[0] for c in chain] == ["cam0", "cam1"]
    key, m0, T0, topic = chain[0]
    assert m0.kind == "pinhole" and (m0.width, m0.height) == (752, 480) and topic == "/cam0/image_raw"
    assert m0.dist.tolist() == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
    assert np.allclose(T0, np.eye(4))
    # cam1 sits ~11 cm along cam0's +x (T_cn_cnm1 maps cam0 points into cam1)
    assert np.allclose(chain[1][2][:3, 3], [0.11007, 0.0, 0.0], atol=2e-3)


def test_kalibr_imucam_uses_imu_as_reference(tmp_path):
    text, T_c0_i, T_c1_c0 = _imucam_text()
    chain, ref = read_kalibr_camchain(write(tmp_path, text, "imucam.yaml"))
    assert ref == "imu"
    assert np.allclose(chain[0][2], invert_transform(T_c0_i), atol=1e-9)
    # the IMU poses agree with the chain
    assert np.allclose(invert_transform(chain[0][2]) @ chain[1][2], invert_transform(T_c1_c0), atol=1e-6)


@pytest.mark.parametrize("old, new, expected", [
    ("camera_model: pinhole", "camera_model: omni", "'omni' cannot be modelled"),
    ("distortion_model: radtan", "distortion_model: fov", "'fov' cannot be modelled"),
    ("[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]", "[-0.28340811, 0.07395907]", "radtan needs 4"),
    ("resolution: [752, 480]", "resolution: [752]", "expected 2 numbers"),
    ("  - [0.0, 0.0, 0.0, 1.0]\n", "", "4x4"),
    ("cam1:\n  T_cn_cnm1:", "cam1:\n  T_xx:", "cam1.T_xx: unknown key"),
    ("distortion_coeffs: [-0.28340811", "distortion_coefs: [-0.28340811", "unknown key; did you mean distortion_coeffs"),
    ("cam0:", "camA:", "cam0: missing"),
])
def test_kalibr_rejects(tmp_path, old, new, expected):
    assert old in KALIBR_CHAIN
    path = write(tmp_path, KALIBR_CHAIN.replace(old, new, 1), "c.yaml")
    with pytest.raises(UserError, match=expected) as ei:
        read_kalibr_camchain(path)
    assert "\n" not in str(ei.value)


# ---- scans -------------------------------------------------------------------------------------
def test_read_scan_npy_bin(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    np.save(tmp_path / "a.npy", pts[:, :3].astype(np.float64))
    np.save(tmp_path / "b.npy", pts)
    pts.tofile(tmp_path / "c.bin")
    a = read_scan(tmp_path / "a.npy")
    assert a.dtype == np.float32 and a.shape == (100, 3) and np.array_equal(a, pts[:, :3])
    b, ib = read_scan(tmp_path / "b.npy", with_intensity=True)
    assert np.array_equal(b, pts[:, :3]) and np.array_equal(ib, pts[:, 3])
    c, ic = read_scan(tmp_path / "c.bin", with_intensity=True)
    assert np.array_equal(c, pts[:, :3]) and np.array_equal(ic, pts[:, 3])


def _pcd_header(fields, sizes, types, counts, n, data):
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(fields)}\n"
            f"SIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")


def test_read_scan_pcd_ascii_and_binary(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    inten = rng.uniform(0, 1, 50).astype(np.float32)
    ring = rng.integers(0, 64, 50).astype(np.uint16)
    # ascii, with a NaN point (kept: callers drop and count)
    xyz_nan = xyz.copy()
    xyz_nan[3] = np.nan
    body = "\n".join(f"{x!r} {y!r} {z!r} {i!r}".replace("nan", "nan") for (x, y, z), i in zip(xyz_nan.tolist(), inten.tolist()))
    (tmp_path / "a.pcd").write_text(_pcd_header("x y z intensity".split(), [4] * 4, "FFFF", [1] * 4, 50, "ascii") + body + "\n")
    a, ia = read_scan(tmp_path / "a.pcd", with_intensity=True)
    assert np.isnan(a[3]).all()
    assert np.allclose(np.delete(a, 3, 0), np.delete(xyz, 3, 0)) and np.allclose(ia, inten)
    # binary, with a uint16 ring field between
    rec = np.zeros(50, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2"), ("intensity", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["ring"], rec["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], ring, inten
    hdr = _pcd_header("x y z ring intensity".split(), [4, 4, 4, 2, 4], "FFFUF", [1] * 5, 50, "binary")
    (tmp_path / "b.pcd").write_bytes(hdr.encode() + rec.tobytes())
    b, ib = read_scan(tmp_path / "b.pcd", with_intensity=True)
    assert np.array_equal(b, xyz) and np.array_equal(ib, inten)
    # truncated binary
    (tmp_path / "t.pcd").write_bytes(hdr.encode() + rec.tobytes()[:-10])
    with pytest.raises(UserError, match="truncated"):
        read_scan(tmp_path / "t.pcd")


@pytest.mark.parametrize("name, content, expected", [
    ("s.txt", b"1 2 3", "unknown scan format"),
    ("s.bin", b"\0" * 17, "not a multiple of 16"),
    ("s.npy", b"not numpy", "not a readable .npy"),
    ("s.pcd", b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2\n", "no 'z' field"),
    ("s.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary_compressed\n", "not supported"),
    ("s.pcd", b"VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
])
def test_read_scan_bad_files(tmp_path, name, content, expected):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(UserError, match=expected):
        read_scan(tmp_path / name)


def test_read_scan_bad_npy_shape_and_missing(tmp_path):
    np.save(tmp_path / "s.npy", np.zeros((5, 2)))
    with pytest.raises(UserError, match=r"need a numeric \(N,3\) or \(N,4\)"):
        read_scan(tmp_path / "s.npy")
    with pytest.raises(UserError, match="no such scan file"):
        read_scan(tmp_path / "missing.npy")


def test_atomic_writes_leave_old_or_new_never_half(tmp_path):
    """earlap.atomic: the one atomic-write implementation of the project."""
    import os

    from earlap.atomic import atomic_open, atomic_path, atomic_write_text

    target = tmp_path / "f.txt"
    atomic_write_text(target, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(target, "w") as f:
            f.write("half")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]  # no temp file left behind
    with atomic_path(tmp_path / "g.bin", suffix=".bin") as tmp:
        tmp.write_bytes(b"new")
        assert not (tmp_path / "g.bin").exists()
    assert (tmp_path / "g.bin").read_bytes() == b"new"
    umask = os.umask(0)
    os.umask(umask)
    assert (target.stat().st_mode & 0o777) == (0o644 & ~umask)  # not mkstemp's 0600
    with pytest.raises(UserError, match="does not exist"):
        atomic_write_text(tmp_path / "missing" / "x.txt", "x")


def test_json_is_written_strict(tmp_path):
    """NaN and Infinity are not JSON: they are written as null (a summary with a camera that never
    ran must still be read by any JSON parser)."""
    import json
    import math

    from earlap.atomic import atomic_write_json, json_safe

    data = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.float32(0.5), "d": np.arange(3), 4: (np.int64(2),),
            "e": tmp_path, "f": True, "g": None}
    safe = json_safe(data)
    assert safe == {"a": None, "b": [1.0, None, None], "c": 0.5, "d": [0, 1, 2], "4": [2], "e": str(tmp_path), "f": True,
                    "g": None}
    p = tmp_path / "x.json"
    atomic_write_json(p, data)

    def refuse(name):
        raise AssertionError(f"{name} in strict JSON")

    assert json.loads(p.read_text(), parse_constant=refuse) == safe
