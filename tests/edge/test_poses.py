"""edge.poses: pose history, interpolation (lerp + slerp), bounded memory, bad input."""

import math
import threading

import cv2
import numpy as np
import pytest

from calib.rig import make_transform
from calib.rig import matrix_to_quat_xyzw as quat_from_matrix
from edge.poses import PoseHistory, matrix_from_quat, relative_motion, slerp


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def quat_axis_angle(axis, theta):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[axis * math.sin(theta / 2), math.cos(theta / 2)]


def test_quaternion_matches_opencv_rodrigues():
    rng = np.random.default_rng(0)
    for _ in range(200):
        axis = rng.normal(size=3)
        theta = rng.uniform(-math.pi, math.pi)
        R_ref, _ = cv2.Rodrigues((axis / np.linalg.norm(axis) * theta).reshape(3, 1))
        q = quat_axis_angle(axis, theta)
        np.testing.assert_allclose(matrix_from_quat(q), R_ref, atol=1e-12)
        q2 = quat_from_matrix(R_ref)
        # same rotation (q and -q), w >= 0
        assert q2[3] >= 0
        assert abs(abs(np.dot(q2, q)) - 1) < 1e-10
        np.testing.assert_allclose(matrix_from_quat(q2), R_ref, atol=1e-12)


def test_slerp_hand_cases():
    q0 = quat_axis_angle([0, 0, 1], 0.0)
    q1 = quat_axis_angle([0, 0, 1], math.pi / 2)
    np.testing.assert_allclose(matrix_from_quat(slerp(q0, q1, 0.5)), rot_z(math.pi / 4), atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(slerp(q0, q1, 0.25)), rot_z(math.pi / 8), atol=1e-12)
    # shortest arc: -q1 is the same rotation, the result must not go the long way round
    np.testing.assert_allclose(matrix_from_quat(slerp(q0, -q1, 0.5)), rot_z(math.pi / 4), atol=1e-12)
    # from 170 deg to -170 deg about z: the midpoint is 180 deg, not 0
    qa, qb = quat_axis_angle([0, 0, 1], math.radians(170)), quat_axis_angle([0, 0, 1], math.radians(-170))
    np.testing.assert_allclose(matrix_from_quat(slerp(qa, qb, 0.5)), rot_z(math.pi), atol=1e-12)
    # nearly identical quaternions take the lerp branch and stay unit
    qc = quat_axis_angle([1, 2, 3], 1e-5)
    assert abs(np.linalg.norm(slerp(q0, qc, 0.3)) - 1) < 1e-12


def test_lookup_interpolates_translation_and_rotation():
    h = PoseHistory(capacity=100, max_gap_s=5.0)
    assert h.add(0.0, make_transform(rot_z(0.0), [0, 0, 0]))
    assert h.add(1.0, make_transform(rot_z(math.radians(60)), [2.0, -1.0, 0.5]))
    T = h.lookup(0.25)
    np.testing.assert_allclose(T[:3, 3], [0.5, -0.25, 0.125], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], rot_z(math.radians(15)), atol=1e-12)
    np.testing.assert_allclose(h.lookup(1.0), make_transform(rot_z(math.radians(60)), [2.0, -1.0, 0.5]), atol=1e-12)
    p, q = h.lookup_pq(0.5)
    np.testing.assert_allclose(p, [1.0, -0.5, 0.25])
    np.testing.assert_allclose(matrix_from_quat(q), rot_z(math.radians(30)), atol=1e-12)


def test_position_quaternion_input_and_extrapolation_window():
    h = PoseHistory(capacity=10, max_gap_s=0.5, max_extrapolation_s=0.05)
    assert h.add(10.0, position=[1, 2, 3], quaternion=[0, 0, 0, 1])
    assert h.add(10.1, position=[2, 2, 3], quaternion=quat_axis_angle([0, 0, 1], 0.2))
    np.testing.assert_allclose(h.lookup(10.14)[:3, 3], [2, 2, 3])  # held newest, within 50 ms
    np.testing.assert_allclose(h.lookup(9.97)[:3, 3], [1, 2, 3])  # held oldest
    assert h.lookup(10.2) is None and h.misses["after"] == 1
    assert h.lookup(9.9) is None and h.misses["before"] == 1
    assert h.add(11.0, position=[3, 2, 3], quaternion=[0, 0, 0, 1])  # 0.9 s gap
    assert h.lookup(10.5) is None and h.misses["gap"] == 1
    assert PoseHistory().lookup(0.0) is None


def test_motion_between_stamps():
    h = PoseHistory(max_gap_s=5.0)
    h.add(0.0, make_transform(rot_z(0.0), [0, 0, 0]))
    h.add(2.0, make_transform(rot_z(math.radians(40)), [3.0, 4.0, 0]))
    d, a = h.motion(0.0, 1.0)
    assert d == pytest.approx(2.5) and math.degrees(a) == pytest.approx(20.0)
    assert h.motion(0.0, 5.0) is None
    d, a = relative_motion(np.eye(4), make_transform(rot_z(math.radians(-30)), [0, 0, 1]))
    assert d == pytest.approx(1.0) and math.degrees(a) == pytest.approx(30.0)


def test_memory_is_bounded_and_lookups_stay_right():
    h = PoseHistory(capacity=100)
    nbytes = h._t.nbytes + h._p.nbytes + h._q.nbytes
    for i in range(10_000):
        assert h.add(i * 0.01, make_transform(rot_z(i * 0.001), [i * 0.01, 0, 0]))
    assert len(h) == 100
    assert h._t.nbytes + h._p.nbytes + h._q.nbytes == nbytes
    assert h.oldest_stamp == pytest.approx(99.0) and h.newest_stamp == pytest.approx(99.99)
    T = h.lookup(99.505)
    np.testing.assert_allclose(T[:3, 3], [99.505, 0, 0], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], rot_z(9.9505), atol=1e-9)
    assert h.lookup(50.0) is None  # dropped


def test_out_of_order_duplicates_and_too_old():
    h = PoseHistory(capacity=4, max_gap_s=10)
    for t in (0.0, 2.0, 1.0):
        assert h.add(t, position=[t, 0, 0], quaternion=[0, 0, 0, 1])
    np.testing.assert_allclose(h.lookup(1.5)[:3, 3], [1.5, 0, 0])
    assert h.add(1.0, position=[5, 0, 0], quaternion=[0, 0, 0, 1])  # same stamp replaces
    assert len(h) == 3
    np.testing.assert_allclose(h.lookup(1.0)[:3, 3], [5, 0, 0])
    assert h.add(3.0, position=[3, 0, 0], quaternion=[0, 0, 0, 1])
    assert len(h) == 4
    assert not h.add(-1.0, position=[0, 0, 0], quaternion=[0, 0, 0, 1])  # older than the full window
    assert h.rejected["too_old"] == 1
    assert h.add(0.5, position=[0.5, 0, 0], quaternion=[0, 0, 0, 1])  # inside: inserted, oldest dropped
    assert len(h) == 4 and h.oldest_stamp == 0.5
    stamps = h._t[h._start:h._end]
    assert np.all(np.diff(stamps) > 0)


def test_bad_input_is_counted_not_raised():
    h = PoseHistory()
    T = np.eye(4)
    T[0, 3] = np.nan
    assert not h.add(0.0, T)
    assert not h.add(float("nan"), np.eye(4))
    bad_R = np.eye(4)
    bad_R[:3, :3] *= 2.0
    assert not h.add(0.0, bad_R)
    assert not h.add(0.0, position=[0, 0, 0], quaternion=[0, 0, 0, 3])
    assert not h.add(0.0, position=[0, np.inf, 0], quaternion=[0, 0, 0, 1])
    assert not h.add(0.0, np.eye(3))
    assert h.rejected["non_finite"] == 4 and h.rejected["not_rotation"] == 2
    assert len(h) == 0
    with pytest.raises(ValueError):
        PoseHistory(capacity=1)


def test_concurrent_add_and_lookup():
    h = PoseHistory(capacity=500, max_gap_s=1.0, max_extrapolation_s=1.0)
    h.add(0.0, np.eye(4))
    errors = []

    def writer():
        for i in range(1, 5000):
            h.add(i * 0.001, make_transform(None, [i * 0.001, 0, 0]))

    def reader():
        for _ in range(5000):
            t = h.newest_stamp
            T = h.lookup(t)
            if T is None or not np.all(np.isfinite(T)):
                errors.append(t)

    th = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    assert not errors
    assert len(h) == 500


def _pose(x):
    return make_transform(np.eye(3), [x, 0.0, 0.0])


def test_knows_whether_a_pose_may_still_come():
    """Decided by what the odometry stream did (an injected clock), not by how fast a thread ran."""
    t = [0.0]
    h = PoseHistory(stall_s=1.0, clock=lambda: t[0])
    assert not h.may_still_come(1.0)  # no odometry stream: nothing to wait for
    assert h.wait_for(1.0, 30.0) is False  # ... and it returns at once
    h.started()
    t[0] = 0.9
    assert h.may_still_come(1.0)  # started, silent 0.9 s: its first sample may still come
    t[0] = 1.01
    assert not h.may_still_come(1.0)  # silent for the stall time: a dropout, not waited out
    h.add(0.5, _pose(0.5))
    assert h.may_still_come(1.0)  # delivering again; the pose of 1.0 is not there yet
    h.add(1.0, _pose(1.0))
    assert not h.may_still_come(1.0) and h.wait_for(1.0, 0.0)  # it is there
    assert h.may_still_come(1.2)
    h.ended()
    assert not h.may_still_come(1.2)
    h.started()
    h.close()
    assert not h.may_still_come(1.2)


def test_a_frame_waits_for_the_pose_of_its_time():
    """A camera frame that reached the pipeline before the odometry of its time: the pose history
    waits until it comes (as ScanBuffer waits for a sweep), then the lookup interpolates."""
    h = PoseHistory(max_gap_s=2.0, max_extrapolation_s=0.1, stall_s=60.0)
    h.started()
    h.add(0.0, _pose(0.0))
    assert h.lookup(0.5) is None  # 0.5 s ahead of the newest pose: beyond the extrapolation
    late = threading.Timer(0.05, lambda: h.add(1.0, _pose(1.0)))
    late.start()
    assert h.wait_for(0.5, 30.0)
    assert h.lookup(0.5)[0, 3] == pytest.approx(0.5)
    assert h.wait_for(0.2, 30.0)  # already there: no wait
    # close() wakes a waiter for good, with False
    out = []
    waiter = threading.Thread(target=lambda: out.append(h.wait_for(5.0, 60.0)))
    waiter.start()
    h.close()
    waiter.join(timeout=30.0)
    assert not waiter.is_alive() and out == [False]
    # wait_s caps the wait: a live stream that never delivers the stamp
    h2 = PoseHistory(stall_s=60.0)
    h2.started()
    assert h2.wait_for(1.0, 0.05) is False
