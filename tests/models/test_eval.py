"""Evaluation: NMS, COCO mAP through the libraries, matching, F1-optimal thresholds, the command."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from earlap.errors import UserError
from models import metrics as mt
from models.evaluate import evaluate, score
from models.evaluate import detections

COLORS = [(0, 0, 255), (0, 255, 0), (255, 0, 0)]  # BGR per class
NAMES = ["red", "green", "blue"]


def make_dataset(root: Path, n_val=5, size=(200, 120), seed=0) -> Path:
    """Rectangles, at most one per class per image, each in its own third of the width (no overlaps:
    the colour detector below relies on it)."""
    rng = np.random.default_rng(seed)
    w, h = size
    for split in ("train", "val"):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(2 if split == "train" else n_val):
            img = np.full((h, w, 3), 60, np.uint8)
            lines = []
            for c in rng.permutation(3)[: rng.integers(1, 4)]:
                bw, bh = (int(v) for v in rng.integers(16, min(44, w // 3), 2))
                x0 = int(rng.integers(c * (w // 3), (c + 1) * (w // 3) - bw))
                y0 = int(rng.integers(0, h - bh))
                img[y0 : y0 + bh, x0 : x0 + bw] = COLORS[c]
                lines.append(f"{c} {(x0 + bw / 2) / w:.6f} {(y0 + bh / 2) / h:.6f} {bw / w:.6f} {bh / h:.6f}")
            cv2.imwrite(str(root / "images" / split / f"{i:03d}.png"), img)
            (root / "labels" / split / f"{i:03d}.txt").write_text("\n".join(lines) + "\n")
    (root / "data.yaml").write_text(f"train: images/train\nval: images/val\nnames: {NAMES}\n")
    return root / "data.yaml"


def colour_detector(shift=0.0, layout="float_nchw_rgb"):
    """A 'model' that finds each class's rectangle by colour: decoded rows in input pixels."""

    def predict(x):
        if layout == "float_nchw_rgb":
            imgs = (x.transpose(0, 2, 3, 1)[..., ::-1] * 255).round().astype(np.int32)  # back to BGR HWC
        else:
            imgs = x.astype(np.int32)
        out = np.zeros((len(x), 3, 8), np.float32)
        for b, img in enumerate(imgs):
            for c, col in enumerate(COLORS):
                pts = cv2.findNonZero((np.abs(img - np.asarray(col)).sum(2) < 90).astype(np.uint8))
                if pts is None:
                    continue
                bx, by, bw, bh = cv2.boundingRect(pts)
                out[b, c, :4] = (bx + bw / 2 + shift * bw, by + bh / 2, bw, bh)
                out[b, c, 4] = 0.9
                out[b, c, 5 + c] = 1.0
        return out

    return predict


# ------------------------------------------------------------------------------------------ NMS


def test_evaluation_keeps_what_the_robot_keeps():
    """Evaluation runs the robot's post-processing (edge.postprocess), multi-label, class-aware."""
    # Rows: cx cy w h obj c0 c1.  A and B overlap (IoU 0.81) in class 0; C sits on A in class 1;
    # D is far away with low confidence.
    pred = np.array([
        [50, 50, 20, 20, 0.9, 1.0, 0.0],  # A: conf 0.9
        [51, 51, 20, 20, 0.8, 1.0, 0.0],  # B: suppressed by A
        [50, 50, 20, 20, 0.7, 0.0, 1.0],  # C: other class, kept
        [200, 200, 10, 10, 0.1, 1.0, 0.0],  # D: conf 0.1
    ], np.float32)
    out = detections(pred, 0.25, 0.5, 300)
    np.testing.assert_allclose(out, [[40, 40, 60, 60, 0.9, 0], [40, 40, 60, 60, 0.7, 1]], atol=1e-5)
    assert len(detections(pred, 0.05, 0.5, 300)) == 3
    assert len(detections(pred, 0.25, 0.9, 300)) == 3  # IoU 0.81 < 0.9: B survives
    # multi-label: one box listed for each class above the threshold (upstream's val)
    two = np.array([[50, 50, 20, 20, 1.0, 0.6, 0.5]], np.float32)
    assert len(detections(two, 0.3, 0.5, 300)) == 2
    many = np.tile(pred[3], (50, 1))
    many[:, 0] = np.arange(50) * 30
    many[:, 4] = np.linspace(0.9, 0.5, 50)
    out = detections(many, 0.25, 0.5, max_det=7)
    assert len(out) == 7 and (np.diff(out[:, 4]) <= 0).all()
    # only the max_candidates best enter NMS (the robot's cap)
    out = detections(many[::-1].copy(), 0.25, 0.5, 300, max_candidates=10)
    np.testing.assert_allclose(np.sort(out[:, 4])[::-1], many[:10, 4], rtol=1e-6)
    # the same as the robot's own call
    from edge.postprocess import postprocess

    b, sc, c = postprocess(many, np.full(2, 0.25, np.float32), None, iou=0.5, max_det=300, multi_label=True)
    np.testing.assert_array_equal(detections(many, 0.25, 0.5, 300), np.column_stack([b, sc, c]).astype(np.float32))


# ------------------------------------------------------------------------------------------ mAP


def _random_case(seed=0, n_img=40, nc=3):
    rng = np.random.default_rng(seed)
    gts, dets = [], []
    for _ in range(n_img):
        n = int(rng.integers(0, 5))
        xy = rng.uniform(0, 400, (n, 2))
        wh = rng.uniform(10, 80, (n, 2))
        g = np.c_[rng.integers(0, nc, n), xy, xy + wh]
        gts.append(g)
        d = np.c_[g[:, 1:5] + rng.normal(0, 4, (n, 4)), rng.uniform(0.3, 1, n), g[:, 0]]
        k = int(rng.integers(0, 6))
        xy = rng.uniform(0, 400, (k, 2))
        fp = np.c_[xy, xy + rng.uniform(10, 80, (k, 2)), rng.uniform(0, 0.7, k), rng.integers(0, nc, k)]
        dets.append(np.r_[d, fp])
    return gts, dets


@pytest.mark.parametrize("backend", ["pycocotools", "faster-coco-eval"])
def test_ground_truth_as_predictions_scores_one_and_perturbed_scores_lower(backend):
    gts, _ = _random_case(1)  # both backends are dependencies of the train extra: none is skipped
    perfect = [np.c_[g[:, 1:5], np.full(len(g), 0.9), g[:, 0]] for g in gts]
    r = mt.coco_map(gts, perfect, 3, backend)
    assert r.map50 == pytest.approx(1.0) and r.map == pytest.approx(1.0)
    np.testing.assert_allclose(r.ap50, 1.0)
    # Shift every box by 30 % of its width: IoU 0.54 -> matched at 0.5, lost above 0.55.
    shifted = []
    for d in perfect:
        d = d.copy()
        w = d[:, 2] - d[:, 0]
        d[:, [0, 2]] += 0.3 * w[:, None]
        shifted.append(d)
    r2 = mt.coco_map(gts, shifted, 3, backend)
    assert r2.map50 == pytest.approx(1.0) and r2.map < 0.2
    # Wrong classes: nothing matches.
    wrong = [np.c_[d[:, :5], (d[:, 5] + 1) % 3] for d in perfect]
    assert mt.coco_map(gts, wrong, 3, backend).map50 == 0.0
    # No detections at all.
    assert mt.coco_map(gts, [np.zeros((0, 6))] * len(gts), 3, backend).map == 0.0


def test_coco_backends_agree():
    gts, dets = _random_case(2, n_img=60)
    a = mt.coco_map(gts, dets, 3, "pycocotools")
    b = mt.coco_map(gts, dets, 3, "faster-coco-eval")
    assert 0.2 < a.map50 < 0.99
    assert a.map50 == pytest.approx(b.map50, abs=1e-9) and a.map == pytest.approx(b.map, abs=1e-9)
    np.testing.assert_allclose(a.ap, b.ap, atol=1e-9)


# ------------------------------------------------------------------------------------- matching


def test_matching_is_greedy_class_aware_and_counts_duplicates():
    gts = [np.array([[0, 0, 0, 10, 10], [1, 20, 0, 30, 10]], float)]
    dets = [np.array([
        [0, 0, 10, 10, 0.9, 0],  # TP on gt 0
        [0, 0, 10, 10, 0.8, 0],  # duplicate: FP
        [0, 0, 10, 10, 0.7, 1],  # wrong class on gt 0: FP
        [21, 0, 31, 10, 0.6, 1],  # IoU 9/11 with gt 1: TP
        [50, 50, 60, 60, 0.5, 1],  # nothing there: FP
    ], float)]
    m = mt.match_detections(gts, dets, 2, 0.5)
    assert m.tp.tolist() == [True, False, False, True, False]
    assert m.n_gt.tolist() == [1, 1] and m.n_img.tolist() == [1, 1]
    # The higher-confidence detection takes the box it overlaps most, not the first listed.
    gts = [np.array([[0, 0, 0, 10, 10], [0, 4, 0, 14, 10]], float)]
    dets = [np.array([[4, 0, 14, 10, 0.9, 0], [0, 0, 10, 10, 0.8, 0]], float)]
    assert mt.match_detections(gts, dets, 1).tp.tolist() == [True, True]


def test_threshold_search_finds_the_f1_maximum_hand_computed():
    # 4 ground-truth boxes; detections by confidence: TP TP FP TP FP FP TP.
    # Keeping the top k: k=1 P 1 R .25 F1 .400; k=2 1 .5 .667; k=3 .667 .5 .571; k=4 .75 .75 .750;
    # k=5 .6 .75 .667; k=6 .5 .75 .600; k=7 .571 1 .727.  Maximum at k=4: t between 0.6 and 0.5.
    conf = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3])
    tp = np.array([1, 1, 0, 1, 0, 0, 1], bool)
    op = mt.best_threshold(tp, conf, 4, floor=0.001)
    assert op.threshold == pytest.approx(0.55)
    assert (op.precision, op.recall, op.f1, op.tp, op.n_det) == pytest.approx((0.75, 0.75, 0.75, 3, 4))
    # Shuffled input, same answer.
    perm = np.random.default_rng(0).permutation(7)
    assert mt.best_threshold(tp[perm], conf[perm], 4, floor=0.001).threshold == pytest.approx(0.55)
    # Ties go to the lower threshold (recall first): TP FP FP TP with 2 gt: k=1 F1 2/3, k=4 F1 2/3.
    op = mt.best_threshold(np.array([1, 0, 0, 1], bool), np.array([0.9, 0.8, 0.7, 0.6]), 2, floor=0.1)
    assert op.threshold == pytest.approx(0.35) and op.recall == 1.0
    # Equal confidences are kept or dropped together: TP and FP at 0.8, 1 gt -> P .5 R 1.
    op = mt.best_threshold(np.array([1, 0], bool), np.array([0.8, 0.8]), 1, floor=0.0)
    assert (op.precision, op.recall, op.n_det, op.threshold) == pytest.approx((0.5, 1.0, 2, 0.4))
    # No detections: keep everything above the floor.
    op = mt.best_threshold(np.zeros(0, bool), np.zeros(0), 3, floor=0.001)
    assert (op.threshold, op.f1) == (0.001, 0.0)
    # F-beta with beta 2 (recall weighted) moves the maximum to k=7.
    op = mt.best_threshold(tp, conf, 4, floor=0.1, beta=2.0)
    assert op.n_det == 7 and op.threshold == pytest.approx(0.2)


def test_per_class_thresholds_and_pooled_fallback():
    gts = [np.array([[0, 0, 0, 10, 10], [0, 20, 20, 30, 30]], float)]
    dets = [np.array([[0, 0, 10, 10, 0.9, 0], [50, 50, 60, 60, 0.7, 0], [20, 20, 30, 30, 0.4, 0],
                      [70, 70, 80, 80, 0.6, 1]], float)]
    r = score(gts, dets, ["a", "b"], conf_floor=0.001)
    a, b = r.per_class
    # Class a: TP .9, FP .7, TP .4 with 2 gt: k=1 F1 .667, k=2 .5, k=3 .8 -> t = (0.4 + 0.001)/2.
    assert a.threshold == pytest.approx(0.2005) and a.f1 == pytest.approx(0.8) and a.threshold_source == "f1"
    # Class b has no labels: it takes the pooled optimum over all classes.
    assert b.threshold_source == "pooled" and b.threshold == pytest.approx(r.pooled_threshold)
    assert set(r.thresholds) == {"a", "b"}
    assert "*" in r.table()


# ------------------------------------------------------------------------------------- evaluate()


def test_evaluate_a_callable_end_to_end(tmp_path):
    yml = make_dataset(tmp_path, n_val=6)
    # 200x120 sources letterboxed into 128x128 and boxes mapped back to source pixels.
    r = evaluate(colour_detector(), yml, imgsz=(128, 128), batch=4, workers=2, progress=False)
    assert r.n_images == 6
    assert r.map50 == pytest.approx(1.0) and r.map > 0.85
    assert all(c.recall == 1.0 and c.precision == 1.0 for c in r.per_class)
    assert all(0.001 < t <= 0.9 for t in r.thresholds.values())
    # The uint8 BGR layout reaches the callable unchanged.
    r8 = evaluate(colour_detector(layout="uint8_nhwc_bgr"), yml, imgsz=(128, 128), input_format="uint8_nhwc_bgr",
                  progress=False)
    assert r8.map == pytest.approx(r.map, abs=1e-6)
    # Shifted boxes (30 % of their width): clearly lower.
    rs = evaluate(colour_detector(shift=0.3), yml, imgsz=(128, 128), progress=False)
    assert rs.map < 0.3 < r.map
    out = tmp_path / "eval.json"
    r.write_json(out)
    doc = json.loads(out.read_text())
    assert set(doc["thresholds"]) == set(NAMES) and doc["map50"] == pytest.approx(1.0)
    assert doc["per_class"]["red"]["threshold"] == r.thresholds["red"]
    assert doc["provenance"]["data"]["sha256"] and doc["settings"]["imgsz"] == [128, 128]


def test_evaluate_rejects_wrong_output_shape(tmp_path):
    yml = make_dataset(tmp_path, n_val=2)
    with pytest.raises(UserError, match="expected"):
        evaluate(lambda x: np.zeros((len(x), 10, 6), np.float32), yml, imgsz=(128, 128), progress=False)


def _cli(*args, cwd=None):
    exe = Path(sys.executable).parent / "edge-models"
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, cwd=cwd)


def test_eval_command_with_a_checkpoint(tmp_path, capsys):
    import torch

    import models
    from models.cli import main as cli

    yml = make_dataset(tmp_path, n_val=2, size=(64, 64))
    torch.manual_seed(0)
    m = models.build_model("yolov5n", nc=3, names=NAMES)
    models.save_checkpoint(m, tmp_path / "m.pt", provenance={"imgsz": [64, 64]})
    out = tmp_path / "res" / "e.json"
    p = _cli("eval", "--weights", tmp_path / "m.pt", "--data", yml, "--json", out, "--backend", "pycocotools",
             "--threads", "1")
    assert p.returncode == 0, p.stderr
    assert "AP50" in p.stdout and "mAP50" in p.stdout
    doc = json.loads(out.read_text())
    assert doc["settings"]["imgsz"] == [64, 64]  # from the checkpoint's provenance
    assert set(doc["thresholds"]) == set(NAMES) and len(doc["provenance"]["weights"]["sha256"]) == 64
    # Bad input: one line, exit 2, no JSON.
    models.save_checkpoint(models.build_model("yolov5n", nc=2), tmp_path / "m2.pt")
    bad = tmp_path / "bad.json"
    for args, needle in [
        (("--weights", tmp_path / "nope.pt", "--data", yml), "does not exist"),
        (("--weights", tmp_path / "m.pt", "--data", tmp_path / "nope.yaml"), "does not exist"),
        (("--weights", tmp_path / "m.pt", "--data", yml, "--imgsz", "100", "64"), "stride"),
        (("--weights", tmp_path / "m.pt", "--data", yml, "--conf", "1.5"), "--conf"),
        (("--weights", tmp_path / "m2.pt", "--data", yml), "nc=2"),
    ]:
        capsys.readouterr()
        assert cli(["eval", *map(str, args), "--json", str(bad), "--threads", "1"]) == 2, args
        err = capsys.readouterr().err
        errors = [ln for ln in err.splitlines() if "error:" in ln]
        assert len(errors) == 1 and needle in errors[0], err
        assert not bad.exists()


def test_demo_without_its_model_says_so_in_one_line(tmp_path, capsys):
    from models.cli import main as cli

    assert cli(["demo", "--weights", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing.pt" in err and "missing" in err
    assert not (tmp_path / "d").exists()
