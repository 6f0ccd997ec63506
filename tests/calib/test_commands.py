"""edge-calib check / overlay / import on the example rig and on bad input."""

import json
import logging
import pathlib
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from calib import load_rig, save_rig
from calib.cli import main
from calib.commands.check import summarize
from calib.rig import Rig, transform_points

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "calib" / "rigs" / "d455x5.yaml"

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from test_io import KALIBR_CHAIN, ROS_CALIB, ROS_ECHO  # noqa: E402


# ---- check -------------------------------------------------------------------------------------
def test_check_example_rig(capsys):
    assert main(["check", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "100.0 % (360/360 deg)" in out and "blind sectors: none" in out
    for name in ("front", "front_left", "rear_left", "rear_right", "front_right"):
        assert name in out
    assert "front & front_left: 18 deg" in out
    assert "cameras covered: front, front_left, rear_left, rear_right, front_right" in out
    assert out.rstrip().endswith("OK")


def test_check_json_numbers_against_hand_geometry(capsys):
    assert main(["check", "--json", str(EXAMPLE)]) == 0
    s = json.loads(capsys.readouterr().out)
    h = s["horizon"]
    assert h["covered_pct"] == 100.0 and h["blind_sectors"] == []
    # 5 cameras of ~90.5 deg HFOV spaced 72 deg: each neighbour pair overlaps ~18.5 deg, 1-deg bins
    assert len(s["pairs"]) == 5 and all(17 <= p["horizon_deg"] <= 20 for p in s["pairs"])
    assert 85 <= h["overlap_deg"] <= 100
    # The front camera sees the sector around 0 deg, alone
    front_alone = [x for x in h["sectors"] if x["cameras"] == ["front"]]
    assert len(front_alone) == 1 and front_alone[0]["from_deg"] < 0 < front_alone[0]["to_deg"]
    # LiDAR +-22.5 deg, level, vs the front camera far away: the share of pixels whose ray (ideal
    # pinhole, distortion ignored) has an elevation within +-22.5 deg
    pct = s["lidar"]["image_pct_in_vfov"]["front"]["far"]
    u, v = np.meshgrid(np.arange(1280), np.arange(800))
    x, y = (u - 639.61) / 641.27, (v - 401.12) / 640.58
    elev = np.degrees(np.arctan2(-y, np.sqrt(x * x + 1)))
    assert abs(pct - 100 * np.mean(np.abs(elev) <= 22.5)) < 1.5
    assert s["problems"] == [] and s["warnings"] == []


def _two_camera_rig(tmp_path):
    rig = load_rig(EXAMPLE)
    small = Rig([rig.cameras["front"], rig.cameras["rear_left"]], rig.lidar, name="two")
    p = tmp_path / "two.yaml"
    save_rig(small, p)
    return p


def test_check_blind_sectors_and_min_coverage(tmp_path, capsys):
    p = _two_camera_rig(tmp_path)
    assert main(["check", "--json", str(p)]) == 0
    s = json.loads(capsys.readouterr().out)
    cov = s["horizon"]["covered_pct"]
    assert 45 < cov < 55  # two ~90 deg cameras, no overlap
    assert len(s["horizon"]["blind_sectors"]) == 2
    assert sum(b["width_deg"] for b in s["horizon"]["blind_sectors"]) == 360 - s["horizon"]["covered_deg"]
    assert main(["check", "--min-coverage", "90", str(p)]) == 1
    out = capsys.readouterr().out
    assert "below --min-coverage 90" in out and "blind sectors: " in out


def test_check_invalid_rig_exits_1(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(EXAMPLE.read_text().replace("version: 1", "version: 7"))
    assert main(["check", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "problem:" in err and "unknown schema version 7" in err


def test_check_folding_distortion_is_a_problem(tmp_path, capsys):
    text = EXAMPLE.read_text().replace("[-0.0553, 0.0647, -0.00047, 0.00061, -0.0208]", "[-0.9, 0.0, 0.0, 0.0, 0.0]")
    p = tmp_path / "fold.yaml"
    p.write_text(text)
    assert main(["check", str(p)]) == 1
    assert "camera front:" in capsys.readouterr().out


def test_check_strict_turns_warnings_into_problems(tmp_path, capsys):
    rig = load_rig(EXAMPLE)
    p = tmp_path / "nolidar.yaml"
    save_rig(Rig(list(rig.cameras.values()), None), p)
    assert main(["check", str(p)]) == 0
    assert "warning: no LiDAR" in capsys.readouterr().out
    assert main(["check", "--strict", str(p)]) == 1


def test_check_summary_sees_a_camera_pointing_up():
    rig = load_rig(EXAMPLE)
    cam = rig.cameras["front"]
    up = cam.__class__("up", cam.model, np.array([[0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1.0]]))
    s = summarize(Rig([up], rig.lidar))
    assert s["horizon"]["covered_pct"] == 0.0 and s["cameras"][0]["elevation_deg"] == pytest.approx(-90)
    assert s["lidar"]["image_pct_in_vfov"]["up"]["far"] < 100


def test_check_command_line_exit_codes():
    exe = pathlib.Path(sys.executable).parent / "edge-calib"
    r = subprocess.run([str(exe), "check", str(EXAMPLE)], capture_output=True, text=True)
    assert r.returncode == 0 and "horizon coverage" in r.stdout
    r = subprocess.run([str(exe), "check"], capture_output=True, text=True)
    assert r.returncode == 2 and "usage" in r.stderr


# ---- overlay -----------------------------------------------------------------------------------
def _scene(rig, n_nan=5):
    """A wall 8 m ahead of the base and a post 3 m ahead, in the LiDAR frame, plus some NaN points."""
    yy, zz = np.meshgrid(np.linspace(-4, 4, 81), np.linspace(0.0, 2.0, 21))
    wall = np.stack([np.full(yy.size, 8.0), yy.ravel(), zz.ravel()], 1)
    post = np.stack([np.full(41, 3.0), np.zeros(41), np.linspace(0.2, 1.0, 41)], 1)
    behind = np.stack([np.full(50, -5.0), np.linspace(-1, 1, 50), np.full(50, 0.5)], 1)
    P_base = np.vstack([wall, post, behind])
    P_lidar = transform_points(rig.transform("lidar", "base"), P_base).astype(np.float32)
    nan = np.full((n_nan, 3), np.nan, np.float32)
    return np.vstack([P_lidar, nan]), P_base


def test_overlay_draws_points_where_the_camera_sees_them(tmp_path, capsys):
    rig = load_rig(EXAMPLE)
    scan, P_base = _scene(rig)
    np.save(tmp_path / "scan.npy", scan)
    img = np.full((800, 1280, 3), 90, np.uint8)
    cv2.imwrite(str(tmp_path / "img.png"), img)
    out = tmp_path / "ov.png"
    rc = main(["overlay", "--rig", str(EXAMPLE), "--camera", "front", "--image", str(tmp_path / "img.png"),
               "--scan", str(tmp_path / "scan.npy"), "--out", str(out), "--max-range", "10", "--point-size", "0"])
    assert rc == 0
    msg = capsys.readouterr().out
    assert "5 non-finite dropped" in msg and "50 behind the camera" in msg
    res = cv2.imread(str(out))
    assert res.shape == (800, 1280 + 90, 3)
    # the post's points: colour = turbo(distance / 10 m), at cv2.projectPoints' pixel
    cam = rig.cameras["front"]
    post = P_base[81 * 21 : 81 * 21 + 41]
    P_cam = transform_points(cam.T_camera_base, post)
    ref, _ = cv2.projectPoints(P_cam, np.zeros(3), np.zeros(3), cam.model.K, cam.model.dist)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]
    hits = 0
    for (u, v), d in zip(ref.reshape(-1, 2), np.linalg.norm(P_cam, axis=1)):
        ui, vi = int(round(u)), int(round(v))
        if 40 < vi < 800:  # below the banner
            assert np.array_equal(res[vi, ui], lut[int(round(d / 10 * 255))])
            hits += 1
    assert hits > 30
    # pixels away from any point keep the image
    assert np.array_equal(res[790, 5], [90, 90, 90])


def test_overlay_near_points_on_top_and_pcd_input(tmp_path):
    rig = load_rig(EXAMPLE)
    from calib.commands.overlay import render_overlay

    # two points on the same ray of the front camera: 2 m and 9 m
    cam = rig.cameras["front"]
    ray = np.array([0.1, 0.05, 1.0])
    P_cam = np.stack([ray * 9.0, ray * 2.0])
    P_lidar = transform_points(rig.transform("lidar", "front"), P_cam)
    img = np.zeros((800, 1280, 3), np.uint8)
    res, st = render_overlay(rig, "front", img, P_lidar, max_range=10.0, point_size=3)
    u, v = np.rint(cam.model.project(P_cam[1:])[0]).astype(int)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0]
    assert st.drawn == 2 and np.array_equal(res[v, u], lut[int(round(np.linalg.norm(P_cam[1]) / 10 * 255))])


def _overlay_args(tmp_path, **over):
    rig = load_rig(EXAMPLE)
    scan, _ = _scene(rig)
    np.save(tmp_path / "scan.npy", scan)
    cv2.imwrite(str(tmp_path / "img.png"), np.zeros((800, 1280, 3), np.uint8))
    a = {"--rig": str(EXAMPLE), "--camera": "front", "--image": str(tmp_path / "img.png"),
         "--scan": str(tmp_path / "scan.npy"), "--out": str(tmp_path / "o.png")}
    a.update(over)
    return ["overlay"] + [x for kv in a.items() for x in kv]


@pytest.mark.parametrize("over, expected", [
    ({"--camera": "nope"}, "no camera 'nope'"),
    ({"--image": "missing.png"}, "no such file"),
    ({"--scan": "missing.npy"}, "no such scan file"),
    ({"--out": "o.tiffx"}, "OpenCV cannot write"),
    ({"--max-range": "-3"}, "--max-range must be > 0"),
])
def test_overlay_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, over, expected):
    over = {k: (str(tmp_path / v) if k in ("--image", "--scan", "--out") else v) for k, v in over.items()}
    assert main(_overlay_args(tmp_path, **over)) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1
    assert not (tmp_path / "o.png").exists()
    assert not list(tmp_path.glob(".*tmp"))


def test_overlay_unreadable_image_and_wrong_aspect(tmp_path, capsys):
    (tmp_path / "junk.png").write_bytes(b"not an image")
    assert main(_overlay_args(tmp_path, **{"--image": str(tmp_path / "junk.png")})) == 2
    assert "cannot read" in capsys.readouterr().err
    cv2.imwrite(str(tmp_path / "sq.png"), np.zeros((500, 500, 3), np.uint8))
    assert main(_overlay_args(tmp_path, **{"--image": str(tmp_path / "sq.png")})) == 2
    assert "aspect ratio" in capsys.readouterr().err


def test_overlay_half_resolution_image_uses_scaled_model(tmp_path, capsys, caplog):
    args = _overlay_args(tmp_path)
    cv2.imwrite(str(tmp_path / "img.png"), np.zeros((400, 640, 3), np.uint8))
    with caplog.at_level(logging.WARNING):
        assert main(args) == 0
    assert "scaled to the image" in caplog.text
    assert cv2.imread(str(tmp_path / "o.png")).shape == (400, 640 + 90, 3)


def test_overlay_rig_without_lidar(tmp_path, capsys):
    rig = load_rig(EXAMPLE)
    p = tmp_path / "nolidar.yaml"
    save_rig(Rig(list(rig.cameras.values()), None), p)
    assert main(_overlay_args(tmp_path, **{"--rig": str(p)})) == 2
    assert "no LiDAR" in capsys.readouterr().err


# ---- import ------------------------------------------------------------------------------------
def test_import_ros_with_template_takes_extrinsics_and_lidar(tmp_path, capsys):
    f1 = tmp_path / "front.yaml"
    f1.write_text(ROS_CALIB)
    f2 = tmp_path / "rear_left.yaml"
    f2.write_text(ROS_ECHO)  # no camera_name: named after the file
    out = tmp_path / "rig.yaml"
    assert main(["import", "--ros", str(f1), str(f2), "--template", str(EXAMPLE), "--out", str(out)]) == 0
    rig, ex = load_rig(out), load_rig(EXAMPLE)
    assert list(rig.cameras) == ["front", "rear_left"]
    assert np.allclose(rig.cameras["rear_left"].T_base_camera, ex.cameras["rear_left"].T_base_camera)
    assert rig.cameras["rear_left"].model.fx == 640.0
    assert rig.lidar.name == "lidar" and rig.name == "d455x5"
    # refuses to overwrite without --force
    assert main(["import", "--ros", str(f1), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err


def test_import_ros_without_extrinsics_warns_and_uses_placeholder(tmp_path, caplog):
    f1 = tmp_path / "front.yaml"
    f1.write_text(ROS_CALIB)
    out = tmp_path / "rig.yaml"
    with caplog.at_level(logging.WARNING):
        assert main(["import", "--ros", str(f1), "--names", "cam_a", "--out", str(out)]) == 0
    assert "placeholder" in caplog.text
    rig = load_rig(out)
    assert list(rig.cameras) == ["cam_a"] and rig.lidar is None
    assert np.allclose(rig.cameras["cam_a"].axis, [1, 0, 0])


def test_import_kalibr_chain_placed_by_template(tmp_path):
    f = tmp_path / "camchain.yaml"
    f.write_text(KALIBR_CHAIN)
    tpl = load_rig(EXAMPLE)
    out = tmp_path / "rig.yaml"
    assert main(["import", "--kalibr", str(f), "--names", "front,front2", "--template", str(EXAMPLE), "--out", str(out)]) == 0
    rig = load_rig(out)
    assert np.allclose(rig.cameras["front"].T_base_camera, tpl.cameras["front"].T_base_camera, atol=1e-12)
    # the relative pose is Kalibr's: T_cam1_cam0 == inverse chain
    T_c1_c0 = rig.transform("front2", "front")
    assert np.allclose(T_c1_c0[:3, 3], [-0.1100738838, 0.0003991361, -0.0008534792], atol=1e-6)
    assert rig.cameras["front2"].topic == "/cam1/image_raw"


@pytest.mark.parametrize("argv_extra, expected", [
    (["--names", "a"], "gives 1 names for 2 cameras"),
    (["--names", "a,a"], "given twice"),
    (["--names", "a,9b"], "not usable"),
])
def test_import_bad_names(tmp_path, capsys, argv_extra, expected):
    f = tmp_path / "camchain.yaml"
    f.write_text(KALIBR_CHAIN)
    assert main(["import", "--kalibr", str(f), "--out", str(tmp_path / "r.yaml")] + argv_extra) == 2
    assert expected in capsys.readouterr().err
    assert not (tmp_path / "r.yaml").exists()


def test_import_needs_exactly_one_source(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["import", "--out", str(tmp_path / "r.yaml")])
    f = tmp_path / "x.yaml"
    f.write_text(textwrap.dedent(KALIBR_CHAIN))
    with pytest.raises(SystemExit):
        main(["import", "--kalibr", str(f), "--ros", str(f), "--out", str(tmp_path / "r.yaml")])
