"""``edge-models synth``: the dataset layout and format, determinism whatever the worker count,
and one-line errors that leave nothing behind."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from calib import load_rig
from edge.artifacts import NAMES
from models.cli import main

RIG = load_rig("calib/rigs/d455x5.yaml")


def synth(out, *args):
    return main(["synth", "--out", str(out), "--no-progress", *map(str, args)])


def leftovers(parent: Path):
    return [p.name for p in parent.iterdir() if ".tmp-" in p.name]


def read_dir(d: Path, split="train"):
    files = sorted((d / "images" / split).glob("*.jpg")) + sorted((d / "labels" / split).glob("*.txt"))
    return {f.relative_to(d).as_posix(): f.read_bytes() for f in files}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth") / "set"
    assert synth(d, "--train", 6, "--val", 3, "--imgsz", 200, 128, "--seed", 3, "--workers", 1) == 0
    return d


def test_layout_data_yaml_and_meta(small):
    cfg = yaml.safe_load((small / "data.yaml").read_text())
    assert Path(cfg["path"]) == small.resolve()
    assert (cfg["train"], cfg["val"], cfg["nc"], cfg["names"]) == ("images/train", "images/val", 7, list(NAMES))
    for split, n in (("train", 6), ("val", 3)):
        imgs = sorted((small / "images" / split).glob("*.jpg"))
        labels = sorted((small / "labels" / split).glob("*.txt"))
        assert len(imgs) == len(labels) == n
        assert [p.stem for p in imgs] == [p.stem for p in labels] == [f"{split}_{i:06d}" for i in range(n)]
        for p in imgs:
            im = cv2.imread(str(p))
            assert im is not None and im.shape == (128, 200, 3)
        meta = [json.loads(line) for line in (small / "meta" / f"{split}.jsonl").read_text().splitlines()]
        assert [m["index"] for m in meta] == list(range(n))
        for m in meta:
            assert m["image"] == f"images/{split}/{split}_{m['index']:06d}.jpg"
            assert m["camera"]["name"] in RIG.cameras and len(m["T_world_camera"]) == 4
            for lab in m["labels"]:
                assert lab["visible_fraction"] >= 0.25 and 0.5 < lab["distance_m"] < 40
                assert lab["artifact_id"] in {a["id"] for a in m["artifacts"]}
    summary = json.loads((small / "meta" / "synth.json").read_text())
    assert summary["counts"] == {"train": 6, "val": 3} and summary["width"] == 200
    assert not leftovers(small.parent)


def test_label_lines_are_normalized_yolo_and_match_meta(small):
    n_labels = 0
    for split in ("train", "val"):
        meta = [json.loads(line) for line in (small / "meta" / f"{split}.jsonl").read_text().splitlines()]
        for m in meta:
            rows = [line.split() for line in (small / m["label"]).read_text().splitlines()]
            assert len(rows) == len(m["labels"])
            for row, lab in zip(rows, m["labels"]):
                assert len(row) == 5 and row[0] == str(lab["cls"]) and 0 <= int(row[0]) < 7
                cx, cy, w, h = map(float, row[1:])
                assert 0 <= cx <= 1 and 0 <= cy <= 1 and 0 < w <= 1 and 0 < h <= 1
                x1, y1, x2, y2 = lab["box_xyxy"]  # pixel centres at integers: the image spans -0.5..W-0.5
                np.testing.assert_allclose([cx, cy, w, h], [((x1 + x2) / 2 + 0.5) / 200, ((y1 + y2) / 2 + 0.5) / 128,
                                                            (x2 - x1) / 200, (y2 - y1) / 128], atol=1e-4)  # meta: 0.01 px
                assert np.sqrt((x2 - x1) * (y2 - y1)) >= 8 and min(x2 - x1, y2 - y1) >= 4
                n_labels += 1
    assert n_labels > 0


def test_the_project_loader_reads_it(small):
    import models.data as data
    cfg = data.load_data_config(small / "data.yaml")
    assert len(data.list_images(cfg, "train")) == 6
    for p in data.list_images(cfg, "val"):
        data.read_labels(data.label_path_for(p), 7)


def test_same_images_whatever_the_worker_count(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    assert synth(a, "--train", 5, "--val", 0, "--imgsz", 160, 100, "--seed", 9, "--workers", 1) == 0
    assert synth(b, "--train", 5, "--val", 0, "--imgsz", 160, 100, "--seed", 9, "--workers", 2) == 0
    assert synth(c, "--train", 3, "--val", 0, "--imgsz", 160, 100, "--seed", 9, "--workers", 1) == 0
    da, db, dc = read_dir(a), read_dir(b), read_dir(c)
    assert da == db
    # image i depends only on (seed, split, i): not on how many images were asked for
    assert dc == {k: v for k, v in da.items() if int(k.split("_")[-1].split(".")[0]) < 3}
    ma = [json.loads(x)["labels"] for x in (a / "meta" / "train.jsonl").read_text().splitlines()]
    mb = [json.loads(x)["labels"] for x in (b / "meta" / "train.jsonl").read_text().splitlines()]
    assert ma == mb
    d = tmp_path / "d"
    assert synth(d, "--train", 5, "--val", 0, "--imgsz", 160, 100, "--seed", 10, "--workers", 1) == 0
    assert read_dir(d) != da


def test_native_size_and_scaled_intrinsics(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert synth(a, "--train", 1, "--val", 0, "--camera", "front", "--workers", 1) == 0
    im = cv2.imread(str(next((a / "images" / "train").glob("*.jpg"))))
    assert im.shape == (800, 1280, 3)
    m = json.loads((a / "meta" / "train.jsonl").read_text().splitlines()[0])
    np.testing.assert_allclose(m["camera"]["K"], RIG.cameras["front"].model.K, atol=1e-6)
    assert synth(b, "--train", 2, "--val", 0, "--camera", "front", "--imgsz", 640, 400, "--workers", 1) == 0
    for line in (b / "meta" / "train.jsonl").read_text().splitlines():
        m = json.loads(line)
        assert m["camera"]["name"] == "front"
        np.testing.assert_allclose(m["camera"]["K"], RIG.cameras["front"].model.scaled(640, 400).K, atol=1e-6)


BAD = [
    (["--train", -1, "--val", 1], "--train"),
    (["--train", 0, "--val", 0], "nothing to render"),
    (["--train", 1, "--val", 1, "--imgsz", 10, 10], "--imgsz"),
    (["--train", 1, "--val", 1, "--imgsz", 100000, 100], "--imgsz"),
    (["--train", 1, "--val", 1, "--seed", -3], "--seed"),
    (["--train", 1, "--val", 1, "--workers", 0], "--workers"),
    (["--train", 1, "--val", 1, "--camera", "nope"], "front"),
    (["--train", 1, "--val", 1, "--rig", "missing.yaml"], "missing.yaml"),
]


@pytest.mark.parametrize("args,needle", BAD, ids=[b[1] + str(i) for i, b in enumerate(BAD)])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, needle):
    out = tmp_path / "set"
    assert synth(out, *args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and needle in err[0], err
    assert not out.exists() and not leftovers(tmp_path)


def test_bad_rig_file(tmp_path, capsys):
    rig = tmp_path / "rig.yaml"
    rig.write_text("schema: earlap-rig\nversion: 1\ncameras: [\n")
    assert synth(tmp_path / "set", "--train", 1, "--val", 0, "--rig", rig) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rig.yaml" in err[0]
    assert not (tmp_path / "set").exists()


def test_existing_output_and_missing_parent(tmp_path, capsys):
    out = tmp_path / "set"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert synth(out, "--train", 1, "--val", 0) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert synth(tmp_path / "no" / "such" / "set", "--train", 1, "--val", 0) == 2
    assert "parent" in capsys.readouterr().err
    assert not (tmp_path / "no").exists()


def test_a_failure_midway_leaves_nothing(tmp_path, monkeypatch):
    import models.simdata as dataset

    real = dataset._Worker.item

    def flaky(self, split, index):
        if index == 2:
            raise RuntimeError("boom")
        return real(self, split, index)

    monkeypatch.setattr(dataset._Worker, "item", flaky)
    with pytest.raises(RuntimeError, match="boom"):
        synth(tmp_path / "set", "--train", 4, "--val", 0, "--imgsz", 96, 64, "--workers", 1)
    assert list(tmp_path.iterdir()) == []


def test_test_split_is_rendered_in_worlds_of_its_own(tmp_path):
    d = tmp_path / "set"
    assert synth(d, "--train", 4, "--val", 4, "--test", 4, "--imgsz", 96, 64, "--seed", 3, "--workers", 1) == 0
    cfg = yaml.safe_load((d / "data.yaml").read_text())
    assert cfg["test"] == "images/test" and len(list((d / "images" / "test").glob("*.jpg"))) == 4

    def passages(split):
        rows = [json.loads(line) for line in (d / "meta" / f"{split}.jsonl").read_text().splitlines()]
        return {(r["world"]["kind"], r["world"]["length_m"], r["world"]["half_width_m"]) for r in rows}

    # every group of four images shares one dressed passage; the split index seeds it, so the test
    # split never sees a passage of train or val (different worlds, not only other frames)
    test, val, train = passages("test"), passages("val"), passages("train")
    assert len(test) == 1 and not test & (val | train)
    summary = json.loads((d / "meta" / "synth.json").read_text())
    assert summary["counts"] == {"train": 4, "val": 4, "test": 4}
