"""edge.comms (f4): which objects are reported, scorability, versions, image selection, JPEG, bytes."""

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from edge.artifacts import BY_NAME
from edge.comms import AlphaConfig, CommsConfig, CommsFilter, Report
from edge.observation import Observation
from edge.reconciler import CONF_BINS, ObjectCandidate

DRILL = BY_NAME["drill"].index


def obs(stamp, conf=0.6, g_col=1.0, g_size=1.0, rng_m=float("nan"), sharp=100.0, light=80, box=(100, 100, 160, 140),
        image=True, camera="front"):
    img = None
    if image:
        img = np.full((400, 640, 3), 30, np.uint8)
        x0, y0, x1, y1 = (int(v) for v in box)
        img[y0:y1, x0:x1] = (10, 110, light)  # the object, brightness set by `light`
    return Observation(
        camera=camera, stamp=stamp, label=DRILL, confidence=conf, g_col=g_col, g_size=g_size, range_m=rng_m,
        range_spread_m=float("nan"), range_points=0 if math.isnan(rng_m) else 5, box=np.array(box, np.float32),
        ray_camera=np.array([0, 0, 1.0]), ray_base=np.array([1.0, 0, 0]), ray_world=np.array([1.0, 0, 0]),
        T_world_base=np.eye(4), T_base_camera=np.eye(4), image=img, seq=int(stamp * 10), sharpness=sharp,
        brightness=50.0,
    )


def candidate(oid, observations):
    """An ObjectCandidate with the statistics of ``observations`` (what the reconciler accumulates)."""
    ob = ObjectCandidate(id=oid, label=DRILL, position=np.array([1.0, 2.0, 0.5]), covariance=np.eye(3) * 0.01,
                         first_stamp=observations[0].stamp, last_stamp=observations[0].stamp)
    for o in observations:
        add(ob, o)
    return ob


def add(ob, o):
    ob.n_obs += 1
    ob.n_range_obs += int(o.has_range)
    ob.sum_c += o.confidence
    ob.sum_gcol += o.g_col
    ob.sum_gsize += o.g_size
    ob.sum_gD += o.g_D
    ob.max_c = max(ob.max_c, o.confidence)
    ob.conf_hist[min(CONF_BINS - 1, int(o.confidence * CONF_BINS))] += 1
    ob.last_stamp = max(ob.last_stamp, o.stamp)
    ob.revision += 1


def test_alpha_functions():
    assert AlphaConfig()(2) == pytest.approx(0.5)
    assert AlphaConfig(k=3.0)(6) == pytest.approx(6 / 9)
    assert AlphaConfig(kind="linear", n_full=4)(2) == 0.5 and AlphaConfig(kind="linear", n_full=4)(9) == 1.0
    assert AlphaConfig(kind="constant")(1) == 1.0
    assert AlphaConfig()(0) == 0.0
    a = AlphaConfig()
    assert all(a(n) < a(n + 1) < 1 for n in range(1, 50))  # saturating: increasing, below 1


def test_single_observation_objects_are_not_reported():
    f = CommsFilter(CommsConfig(robot_id="husky1"))
    ob = candidate("o1", [obs(0.0)])
    assert f.poll({"o1": ob}, now=0.0) == []
    assert f.stats["held_few_obs"] == 1
    add(ob, obs(1.0))
    (r,) = f.poll({"o1": ob}, now=1.0)
    assert (r.robot_id, r.object_id, r.version, r.n_obs) == ("husky1", "o1", 1, 2)


def test_scorability_and_median_priority_by_hand():
    f = CommsFilter(CommsConfig(median_ref=0.5))
    os_ = [obs(0, conf=0.8, g_col=1.0, g_size=0.5), obs(1, conf=0.4, g_col=0.5, g_size=1.0), obs(2, conf=0.3, g_col=1.0, g_size=1.0)]
    ob = candidate("o", os_)
    (r,) = f.poll([ob], now=0.0)
    mean_gD = (0.8 * 0.5 + 0.4 * 0.5 + 0.3) / 3
    assert r.mean_g_D == pytest.approx(mean_gD)
    assert r.g_R == pytest.approx(3 / 5 * mean_gD)  # alpha(3) = 3 / (3 + 2)
    assert r.median_confidence == pytest.approx(0.4, abs=1e-3)
    assert r.priority == pytest.approx(r.g_R * 0.4 / 0.5, abs=r.g_R * 1e-3 / 0.5)  # median 0.4 < 0.5: demoted
    # median_ref 0: priority is g_R; a high median is not boosted above g_R
    r0 = CommsFilter(CommsConfig(median_ref=0.0)).poll([candidate("o", os_)], now=0.0)[0]
    assert r0.priority == pytest.approx(r0.g_R)
    # of two reports with equal g_R, the one with the higher median confidence comes first
    hi = candidate("hi", [obs(0, conf=0.9, g_size=0.5), obs(1, conf=0.9, g_size=0.5), obs(2, conf=0.3, g_size=1.5)])
    lo = candidate("lo", [obs(0, conf=0.3, g_size=1.5), obs(1, conf=0.3, g_size=1.5), obs(2, conf=0.9, g_size=0.5)])
    rs = CommsFilter().poll([lo, hi], now=0.0)
    assert rs[0].g_R == pytest.approx(rs[1].g_R)
    assert [r.object_id for r in rs] == ["hi", "lo"]


def test_min_median_confidence_holds_reports_back():
    f = CommsFilter(CommsConfig(min_median_confidence=0.5))
    ob = candidate("o", [obs(0, conf=0.3), obs(1, conf=0.35)])
    assert f.poll([ob], now=0.0) == [] and f.stats["held_low_median"] == 1


def test_versions_supersede_and_are_paced():
    f = CommsFilter(CommsConfig(min_interval_s=2.0))
    ob = candidate("o", [obs(0), obs(1)])
    assert [r.version for r in f.poll([ob], now=10.0)] == [1]
    assert f.poll([ob], now=20.0) == []  # nothing new
    add(ob, obs(2))
    assert f.poll([ob], now=11.0) == []  # changed, but within min_interval_s
    (r2,) = f.poll([ob], now=12.5)
    assert r2.version == 2 and r2.n_obs == 3
    add(ob, obs(3))
    (r3,) = f.poll([ob], now=12.6, force=True)  # shutdown flush ignores the pacing
    assert r3.version == 3 and r3.object_id == "o"


def test_four_images_one_per_criterion_and_deduplicated():
    f = CommsFilter()
    a = obs(0, conf=0.5, light=250, sharp=10)  # brightest
    b = obs(1, conf=0.5, light=60, sharp=500)  # least blurry
    c = obs(2, conf=0.95, light=60, sharp=10)  # most confident
    d = obs(3, conf=0.5, light=60, sharp=10, rng_m=2.0)  # closest (others have no range: distance 9)
    for o in (a, b, c, d):
        f.offer("o", o, distance_m=9.0)
    ims = f.images_of("o")
    assert [im.kinds for im in ims] == [("brightest",), ("sharpest",), ("most_confident",), ("closest",)]
    assert [im.stamp for im in ims] == [0, 1, 2, 3]
    assert ims[3].distance_m == 2.0
    # one observation best at everything: a single image with all four kinds
    g = CommsFilter()
    g.offer("x", obs(0, conf=0.4, light=60, sharp=10), distance_m=9.0)
    g.offer("x", obs(1, conf=0.9, light=250, sharp=900, rng_m=1.0), distance_m=9.0)
    (im,) = g.images_of("x")
    assert im.kinds == ("brightest", "sharpest", "most_confident", "closest") and im.stamp == 1
    assert g.stats["images_encoded"] == 2
    # a worse observation encodes nothing
    g.offer("x", obs(2, conf=0.1, light=20, sharp=1, rng_m=5.0), distance_m=9.0)
    assert g.stats["images_encoded"] == 2


def test_crop_jpeg_content_size_and_report_bytes():
    cfg = CommsConfig(crop_context=0.5, crop_min_side=16, image_max_side=384, jpeg_quality=80)
    f = CommsFilter(cfg)
    o = obs(0, box=(200, 100, 260, 140), light=200)
    f.offer("o", o)
    (im,) = f.images_of("o")
    # box 60x40 grown by half its size per side: 120 x 80 crop, no downscaling
    assert (im.width, im.height) == (120, 80)
    dec = cv2.imdecode(np.frombuffer(im.jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert dec.shape == (80, 120, 3)
    x0, y0, x1, y1 = (int(round(v)) for v in im.box)
    assert (x0, y0, x1, y1) == (30, 20, 90, 60)
    inner = dec[y0 + 4:y1 - 4, x0 + 4:x1 - 4].reshape(-1, 3).mean(0)
    np.testing.assert_allclose(inner, (10, 110, 200), atol=8)  # the object's colour
    assert abs(dec[:10, :10].mean() - 30) < 8  # the background context
    ob = candidate("o", [o, obs(1)])
    (r,) = f.poll([ob], now=0.0)
    assert r.nbytes == len(r.header_json()) + len(im.jpeg)
    assert r.nbytes < 20_000


def test_large_crops_are_downscaled_and_full_frame_mode():
    f = CommsFilter(CommsConfig(image_max_side=128))
    f.offer("o", obs(0, box=(0, 0, 640, 400)))
    (im,) = f.images_of("o")
    assert max(im.width, im.height) == 128
    g = CommsFilter(CommsConfig(image_mode="full", image_max_side=320))
    g.offer("o", obs(0, box=(100, 100, 160, 140)))
    (im,) = g.images_of("o")
    assert (im.width, im.height) == (320, 200)
    assert im.box == pytest.approx((50, 50, 80, 70))


def test_no_image_and_max_images():
    f = CommsFilter()
    f.offer("o", obs(0, image=False))
    assert f.stats["no_image"] == 1 and f.images_of("o") == ()
    g = CommsFilter(CommsConfig(max_images=2))
    g.offer("o", obs(0, conf=0.5, light=250, sharp=10))
    g.offer("o", obs(1, conf=0.9, light=60, sharp=900))
    g.offer("o", obs(2, conf=0.99, light=60, sharp=10, rng_m=0.5))  # wins only criteria that are off
    assert [im.kinds for im in g.images_of("o")] == [("brightest",), ("sharpest",)]
    assert CommsFilter(CommsConfig(max_images=0)).images_of("o") == ()


def test_report_round_trip_and_malformed_parts():
    f = CommsFilter(CommsConfig(robot_id="spot2"))
    o1, o2 = obs(0, rng_m=3.0), obs(1, conf=0.9, light=200)
    f.offer("obj-1", o1)
    f.offer("obj-1", o2)
    (r,) = f.poll([candidate("obj-1", [o1, o2])], now=0.0)
    import json

    h = json.loads(r.header_json())
    blobs = [im.jpeg for im in r.images]
    r2 = Report.from_parts(h, blobs)
    assert r2.key == r.key and r2.header_json() == r.header_json()
    assert math.isnan(r2.images[-1].range_m) or r2.images[-1].range_m == 3.0
    bad = [
        ({**h, "schema_version": 9}, blobs),
        ({**h, "object_id": "../etc"}, blobs),
        ({**h, "version": 0}, blobs),
        ({**h, "class": 42}, blobs),
        ({**h, "position": [1, 2]}, blobs),
        ({k: v for k, v in h.items() if k != "g_R"}, blobs),
        (h, blobs[:-1]),
        (h, [b"x" + blobs[0][1:]] + blobs[1:]),
        ("not a dict", blobs),
    ]
    for header, bl in bad:
        with pytest.raises(ValueError):
            Report.from_parts(header, bl)


def test_config_validation():
    for bad in ({"robot_id": "a/b"}, {"max_images": 5}, {"jpeg_quality": 0}, {"min_observations": 0},
                {"alpha": {"kind": "sigmoid"}}, {"bogus": 1}):
        with pytest.raises(ValidationError):
            CommsConfig(**bad)
