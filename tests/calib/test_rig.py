"""Rig transforms (composition, inverse), rotation conversions, the example rig's geometry."""

import math
import pathlib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import Camera, Lidar, PinholeCamera, Rig, load_rig
from calib.rig import (
    R_BASE_OPTICAL_FORWARD,
    check_rotation,
    invert_transform,
    make_transform,
    matrix_to_quat_xyzw,
    matrix_to_rpy_deg,
    quat_xyzw_to_matrix,
    rpy_deg_to_matrix,
    transform_points,
)

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "calib" / "rigs" / "d455x5.yaml"
MODEL = PinholeCamera(640, 480, 500, 500, 320, 240, [0, 0, 0, 0, 0])


def random_pose(rng):
    rvec = rng.normal(size=3)
    R, _ = cv2.Rodrigues(rvec)
    return make_transform(R, rng.normal(size=3))


def random_rig(seed, n_cams=3):
    rng = np.random.default_rng(seed)
    cams = [Camera(f"cam{i}", MODEL, random_pose(rng)) for i in range(n_cams)]
    lidar = Lidar("lidar", random_pose(rng), beams=16, columns=1024, vfov_deg=(-15, 15), range_m=100)
    return Rig(cams, lidar)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), a=st.integers(0, 4), b=st.integers(0, 4), c=st.integers(0, 4))
def test_transform_composition_and_inverse(seed, a, b, c):
    rig = random_rig(seed)
    frames = rig.frames  # base, cam0..cam2, lidar
    A, B, C = frames[a], frames[b], frames[c]
    T_ab, T_bc, T_ac = rig.transform(A, B), rig.transform(B, C), rig.transform(A, C)
    assert np.allclose(T_ab @ T_bc, T_ac, atol=1e-12)
    assert np.allclose(rig.transform(B, A), np.linalg.inv(T_ab), atol=1e-12)
    assert np.allclose(rig.transform(A, A), np.eye(4), atol=1e-12)
    R = T_ab[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)


def test_transform_maps_points_source_to_target():
    rig = random_rig(3)
    P_lidar = np.random.default_rng(0).normal(size=(10, 3))
    P_base = transform_points(rig.lidar.T_base_lidar, P_lidar)
    P_cam = transform_points(rig.transform("cam1", "lidar"), P_lidar)
    # independent: base -> cam via the camera pose's inverse computed by numpy
    assert np.allclose(P_cam, transform_points(np.linalg.inv(rig.cameras["cam1"].T_base_camera), P_base))
    uv, front = rig.cameras["cam1"].project_base(P_base)
    assert np.allclose(uv[front], MODEL.project(P_cam[front]))
    assert np.isnan(uv[~front]).all()


def test_unknown_frame_and_duplicate_names():
    rig = random_rig(0)
    with pytest.raises(KeyError, match="cam0"):
        rig.transform("nope", "base")
    with pytest.raises(ValueError, match="duplicate"):
        Rig([Camera("a", MODEL, np.eye(4)), Camera("a", MODEL, np.eye(4))])
    with pytest.raises(ValueError, match="reserved"):
        Rig([Camera("base", MODEL, np.eye(4))])
    with pytest.raises(ValueError, match="not orthonormal"):
        Camera("a", MODEL, make_transform(np.diag([1.0, 1.0, 1.1])))


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_quaternion_and_rpy_round_trip(seed):
    rng = np.random.default_rng(seed)
    R, _ = cv2.Rodrigues(rng.normal(size=3))
    q = matrix_to_quat_xyzw(R)
    assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0
    assert np.allclose(quat_xyzw_to_matrix(q), R, atol=1e-12)
    assert np.allclose(rpy_deg_to_matrix(matrix_to_rpy_deg(R)), R, atol=1e-9)


def test_rotation_conventions_hand_computed():
    # yaw 90: base x -> y
    assert np.allclose(rpy_deg_to_matrix([0, 0, 90]) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # ROS quaternion order x, y, z, w: 90 deg about z
    s = math.sqrt(0.5)
    assert np.allclose(quat_xyzw_to_matrix([0, 0, s, s]), rpy_deg_to_matrix([0, 0, 90]), atol=1e-12)
    # cv2.Rodrigues agrees on an arbitrary rotation
    R_cv, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))
    assert np.allclose(rpy_deg_to_matrix(matrix_to_rpy_deg(R_cv)), R_cv, atol=1e-12)
    # a forward-looking optical frame is rpy (-90, 0, -90)
    assert np.allclose(rpy_deg_to_matrix([-90, 0, -90]), R_BASE_OPTICAL_FORWARD, atol=1e-15)
    # gimbal lock
    R = rpy_deg_to_matrix([10, 90, 30])
    assert np.allclose(rpy_deg_to_matrix(matrix_to_rpy_deg(R)), R, atol=1e-9)


def test_check_rotation():
    with pytest.raises(ValueError, match="reflection"):
        check_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="orthonormal"):
        check_rotation([[1, 0.01, 0], [0, 1, 0], [0, 0, 1]])
    R = rpy_deg_to_matrix([1, 2, 3])
    noisy = np.round(R, 6)  # six decimals, as calibration files print them
    fixed = check_rotation(noisy)
    assert np.allclose(fixed.T @ fixed, np.eye(3), atol=1e-14) and np.allclose(fixed, R, atol=1e-5)


def test_invert_transform_against_numpy():
    T = random_pose(np.random.default_rng(5))
    assert np.allclose(invert_transform(T), np.linalg.inv(T), atol=1e-12)


def test_example_rig_geometry():
    rig = load_rig(EXAMPLE)
    assert list(rig.cameras) == ["front", "front_left", "rear_left", "rear_right", "front_right"]
    want_az = {"front": 0, "front_left": 72, "rear_left": 144, "rear_right": -144, "front_right": -72}
    for name, cam in rig.cameras.items():
        m = cam.model
        assert (m.width, m.height, m.kind) == (1280, 800, "pinhole")
        assert 630 < m.fx < 650 and 630 < m.fy < 650
        hf, vf, _ = m.fov_deg()
        assert 88 < hf < 93 and 62 < vf < 67
        az = math.degrees(math.atan2(cam.axis[1], cam.axis[0]))
        assert az == pytest.approx(want_az[name], abs=1e-6)
        assert abs(cam.axis[2]) < 1e-9
        assert cam.position[2] == pytest.approx(0.5)
        # optical y points down in the base frame (upright camera)
        assert np.allclose(cam.T_base_camera[:3, 1], [0, 0, -1], atol=1e-9)
    li = rig.lidar
    assert (li.name, li.beams, li.columns, li.vfov_deg, li.range_m) == ("lidar", 64, 2048, (-22.5, 22.5), 120.0)
    assert li.T_base_lidar[2, 3] > 0.5
    el = li.beam_elevations_deg()
    assert el.shape == (64,) and el[0] == -22.5 and el[-1] == 22.5
    assert li.column_azimuths_deg().shape == (2048,)
    # a point 10 m ahead at camera height lands on the front camera's principal point row
    uv, front = rig.cameras["front"].project_base([[10.16, 0.0, 0.5]])
    assert front[0] and np.allclose(uv[0], [rig.cameras["front"].model.cx, rig.cameras["front"].model.cy], atol=1e-9)


def test_lidar_validation():
    with pytest.raises(ValueError, match="vfov"):
        Lidar("l", np.eye(4), beams=64, columns=2048, vfov_deg=(10, -10), range_m=100)
    with pytest.raises(ValueError, match="beams"):
        Lidar("l", np.eye(4), beams=0, columns=2048, vfov_deg=(-10, 10), range_m=100)
    with pytest.raises(ValueError, match="range_m"):
        Lidar("l", np.eye(4), beams=64, columns=2048, vfov_deg=(-10, 10), range_m=-1)


def test_camera_project_takes_camera_frame_points_like_opencv():
    """The issue's interface: rig.cameras[name].project(points_in_camera) -> (N,2) == cv2.projectPoints."""
    import cv2

    from calib import load_rig

    rig = load_rig(pathlib.Path(__file__).resolve().parents[2] / "calib" / "rigs" / "d455x5.yaml")
    cam = rig.cameras["front_left"]
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-1, 1, 50), rng.uniform(1, 20, 50)])
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.model.K, cam.model.dist)
    assert np.abs(cam.project(P) - ref.reshape(-1, 2)).max() < 1e-3
