"""sim.render: labels against an independent projection (OpenCV), occlusion, truncation,
determinism, the sensor and the motion-blur kernel."""

import math

import cv2
import numpy as np
import pytest

from calib.camera import FisheyeCamera, PinholeCamera
from sim import Renderer, RenderSettings, render, simple_world
from sim import shapes as S
from sim.render import line_kernel, motion_blur

PIN = PinholeCamera(640, 400, 330.0, 329.0, 321.3, 198.7, [-0.0553, 0.0647, -0.00047, 0.00061, -0.0208])
FISH = FisheyeCamera(640, 400, 230.0, 230.0, 319.5, 199.5, [0.02, -0.01, 0.003, -0.001])
QUIET = RenderSettings(read_noise=0.0, full_well=1e12, vignetting=0.0, haze=0.0)


def camera_looking_along_x(x=10.0, y=0.0, z=1.0):
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical z = world x
    T[:3, 3] = (x, y, z)
    return T


def box_shape(hx, hy, hz, color=(0.5, 0.4, 0.1)):
    return S.settle([S.prim("box", (0, 0, hz), (hx, hy, hz), color)])


def world_with_box(center_xy=(15.0, 0.4), half=(0.25, 0.3, 0.35), yaw=0.3):
    w = simple_world("tunnel", half_width=3.0, wall_height=3.5)
    obj = w.add_object(box_shape(*half), "artifact", "cube", 4, (center_xy[0], center_xy[1], 0.0), yaw)
    return w, obj


def corner_box(model, T_wc, obj):
    """Bounding rectangle of the projected box corners (OpenCV's own projection)."""
    Pc = (obj.box_corners() - T_wc[:3, 3]) @ T_wc[:3, :3]
    if model.kind == "pinhole":
        uv, _ = cv2.projectPoints(Pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), model.K, model.dist)
    else:
        uv, _ = cv2.fisheye.projectPoints(Pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), model.K, model.dist)
    uv = uv.reshape(-1, 2)
    return uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()


def iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


@pytest.mark.parametrize("model", [PIN, FISH], ids=["pinhole", "fisheye"])
def test_label_is_the_projected_box_of_an_unoccluded_object(model):
    w, obj = world_with_box()
    T = camera_looking_along_x()
    out = render(w, model, T, QUIET, np.random.default_rng(0))
    assert len(out.labels) == 1 and not out.rejected
    lab = out.labels[0]
    assert (lab.cls, lab.name, lab.artifact_id) == (4, "cube", obj.id)
    ref = corner_box(model, T, obj)
    # pixels whose centres fall inside the silhouette: the box edges lie within half a pixel
    # (plus the tiny bow of straight edges under distortion) of the projected extreme corners
    np.testing.assert_allclose(lab.box_xyxy, ref, atol=1.0)
    assert iou(lab.box_xyxy, ref) > 0.95
    assert lab.visible_fraction > 0.97
    assert lab.distance_m == pytest.approx(np.linalg.norm(obj.position - T[:3, 3]), abs=1e-9)
    # the instance map holds exactly the labelled pixels, and the depth there is the box's
    m = out.instance == obj.id + 1
    assert m.sum() == lab.visible_px
    ys, xs = np.nonzero(m)
    assert (xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5) == pytest.approx(lab.box_xyxy)


def test_depth_of_a_face_on_box():
    w, obj = world_with_box(center_xy=(14.0, 0.0), yaw=0.0)
    out = Renderer(PIN).render(w, camera_looking_along_x(z=0.35), QUIET, np.random.default_rng(0))
    # the principal ray hits the front face at x = 14 - 0.25
    pv, pu = int(round(PIN.cy)), int(round(PIN.cx))
    ray = PIN.ray_grid()[pv, pu].astype(np.float64)
    assert out.depth[pv, pu] == pytest.approx(3.75 / ray[2], rel=1e-5)
    assert out.instance[pv, pu] == obj.id + 1


def test_occlusion_lowers_the_visible_fraction_and_shrinks_the_box():
    w, obj = world_with_box(center_xy=(15.0, 0.0), yaw=0.0)
    T = camera_looking_along_x(z=0.35)
    full = render(w, PIN, T, QUIET, np.random.default_rng(0)).labels[0]
    # a rock-like block between, covering the object's left (world +y) half
    w.add_object(box_shape(0.1, 0.3, 0.6), "clutter", "rock", -1, (12.0, 0.3, 0.0), 0.0)
    part = render(w, PIN, T, QUIET, np.random.default_rng(0))
    assert len(part.labels) == 1
    lab = part.labels[0]
    assert 0.3 < lab.visible_fraction < 0.75
    assert lab.box_xyxy[0] > full.box_xyxy[0] + 5 and lab.box_xyxy[2] == pytest.approx(full.box_xyxy[2])
    # hide it completely: no label
    w.add_object(box_shape(0.1, 0.6, 0.8), "clutter", "rock", -1, (12.0, 0.0, 0.0), 0.0)
    hidden = render(w, PIN, T, QUIET, np.random.default_rng(0))
    assert not hidden.labels and not hidden.rejected


def test_truncation_by_the_image_border_counts():
    T = camera_looking_along_x(z=0.35)
    # place the box so its centre projects onto the left image edge (world +y is image left)
    Pc_edge = PIN.unproject(np.array([[-0.5, PIN.cy]]))[0] * 3.0
    edge_world = T[:3, :3] @ Pc_edge + T[:3, 3]
    w, obj = world_with_box(center_xy=(edge_world[0], edge_world[1]), yaw=0.0)
    out = render(w, PIN, T, QUIET, np.random.default_rng(0))
    lab = (out.labels + out.rejected)[0]
    assert lab.box_xyxy[0] == -0.5
    assert 0.3 < lab.visible_fraction < 0.7


def test_small_far_objects_are_rejected():
    w, obj = world_with_box(center_xy=(55.0, 0.0), half=(0.1, 0.1, 0.1))
    out = render(w, PIN, camera_looking_along_x(), QUIET, np.random.default_rng(0))
    assert not out.labels and len(out.rejected) == 1
    x1, y1, x2, y2 = out.rejected[0].box_xyxy
    assert math.sqrt((x2 - x1) * (y2 - y1)) < QUIET.min_box_px
    relaxed = render(w, PIN, camera_looking_along_x(), RenderSettings(min_box_px=1.0, min_box_side_px=1.0),
                     np.random.default_rng(0))
    assert len(relaxed.labels) == 1


def test_thin_objects_keep_their_labels():
    # a 1 m x 6 cm bar, 3 m away: 70 x 7 px, thin but plainly visible
    w, obj = world_with_box(center_xy=(13.0, 0.0), half=(0.03, 0.5, 0.03), yaw=0.0)
    out = render(w, PIN, camera_looking_along_x(z=0.5), QUIET, np.random.default_rng(0))
    assert len(out.labels) == 1
    x1, y1, x2, y2 = out.labels[0].box_xyxy
    assert 4 <= y2 - y1 < 8 < x2 - x1


def test_distractors_and_clutter_are_never_labelled():
    w = simple_world("tunnel", half_width=3.0)
    w.add_object(S.DISTRACTOR_BUILDERS["barrel"](np.random.default_rng(0)), "distractor", "barrel", -1, (15.0, 0.0, 0.0), 0.0)
    w.add_object(S.rock(np.random.default_rng(1), 0.4, (0.3, 0.3, 0.3)), "clutter", "rock", -1, (14.0, 1.0, 0.0), 0.0)
    out = render(w, PIN, camera_looking_along_x(), QUIET, np.random.default_rng(0))
    assert not out.labels and not out.rejected
    assert set(np.unique(out.instance)) == {0, 1, 2}


def test_half_resolution_passage_gives_the_same_labels():
    w, obj = world_with_box()
    T = camera_looking_along_x()
    a = render(w, PIN, T, RenderSettings(passage_scale=2), np.random.default_rng(0))
    b = render(w, PIN, T, RenderSettings(passage_scale=1), np.random.default_rng(0))
    assert a.labels == b.labels
    # the passage itself differs only by interpolation
    diff = np.abs(a.image.astype(int) - b.image.astype(int))
    assert np.median(diff) <= 3


def test_deterministic_given_the_rng():
    w, obj = world_with_box()
    T = camera_looking_along_x()
    st = RenderSettings(gain=8.0, motion_blur_px=(6.0, 1.5), defocus_sigma=0.7)
    a = render(w, PIN, T, st, np.random.default_rng(5))
    b = render(w, PIN, T, st, np.random.default_rng(5))
    c = render(w, PIN, T, st, np.random.default_rng(6))
    np.testing.assert_array_equal(a.image, b.image)
    assert a.labels == b.labels == c.labels
    assert np.any(a.image != c.image)  # only the sensor noise differs


def test_exposure_gain_and_noise():
    w, obj = world_with_box()
    T = camera_looking_along_x()
    dark = render(w, PIN, T, RenderSettings(exposure=2.0, read_noise=0.0, full_well=1e12), np.random.default_rng(0))
    bright = render(w, PIN, T, RenderSettings(exposure=8.0, read_noise=0.0, full_well=1e12), np.random.default_rng(0))
    assert bright.image.mean() > dark.image.mean() + 10
    assert render(w, PIN, T, RenderSettings(ev=1.0), np.random.default_rng(0)).exposure == pytest.approx(
        2 * render(w, PIN, T, RenderSettings(ev=0.0), np.random.default_rng(0)).exposure)

    def noise(gain):
        a = render(w, PIN, T, RenderSettings(exposure=4.0, gain=gain), np.random.default_rng(1)).image.astype(float)
        b = render(w, PIN, T, RenderSettings(exposure=4.0, gain=gain), np.random.default_rng(2)).image.astype(float)
        return (a - b).std()

    assert noise(16.0) > 2.0 * noise(1.0)


def test_auto_exposure_hits_its_target():
    w, obj = world_with_box()
    out = render(w, PIN, camera_looking_along_x(), RenderSettings(ae_target=0.1), np.random.default_rng(0))
    assert out.mean_signal == pytest.approx(0.1, rel=1e-6)


def test_line_kernel_and_motion_blur():
    k = line_kernel(10.0, 0.0)
    assert k.shape == (1, 11) and k.sum() == pytest.approx(1.0)
    assert (k * np.arange(11)).sum() == pytest.approx(5.0)  # centred
    k = line_kernel(6.0, -4.0)
    assert k.shape == (5, 7) and k.sum() == pytest.approx(1.0)
    ys, xs = np.mgrid[0:5, 0:7]
    assert (k * (xs - 3)).sum() == pytest.approx(0.0, abs=1e-6) and (k * (ys - 2)).sum() == pytest.approx(0.0, abs=1e-6)
    # heavy along the segment from (-3, +2) to (+3, -2) around the centre
    assert k[0, 6] > 0 and k[4, 0] > 0 and k[0, 0] == 0
    img = np.zeros((21, 41, 3), np.float32)
    img[10, 20] = 1.0
    out = motion_blur(img, 12.0, 0.0)
    row = out[10, :, 0]
    assert out.sum() == pytest.approx(3.0, rel=1e-5)
    assert np.count_nonzero(row > 1e-6) == 13 and np.allclose(out[:10], 0) and np.allclose(out[11:], 0)
    # a long diagonal blur: split into passes, same spread (standard deviation) as one box
    big = np.zeros((81, 81, 3), np.float32)
    big[40, 40] = 1.0
    out = motion_blur(big, 16.0, 16.0)[..., 0]
    ys, xs = np.mgrid[0:81, 0:81]
    sd = math.sqrt((out * ((xs - 40) ** 2)).sum() / out.sum())
    assert sd == pytest.approx(16.0 / math.sqrt(12.0), rel=0.1)


@pytest.mark.parametrize("bad", ["shape", "rotation"])
def test_bad_pose_is_refused(bad):
    w, obj = world_with_box()
    T = camera_looking_along_x()
    T = T[:3] if bad == "shape" else T * np.array([[1.0], [1.0], [2.0], [1.0]])
    with pytest.raises(ValueError):
        render(w, PIN, T)


def test_bad_passage_scale():
    w, obj = world_with_box()
    with pytest.raises(ValueError, match="passage_scale"):
        render(w, PIN, camera_looking_along_x(), RenderSettings(passage_scale=3))
