"""models.errors (``edge-models errors``): each detection's error kind on hand-made cases, the
ceilings against COCO mAP computed by the library on hand-fixed detections, the size ceilings, the
projection of a distractor's box, and the command."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from models import errors as er
from models import metrics as mt
from models.meta import project_objects

sys.path.insert(0, str(Path(__file__).parent))
from test_eval import NAMES, make_dataset  # noqa: E402

G0, G1 = [10, 10, 50, 50], [100, 10, 140, 50]
GTS = [np.array([[0, *G0], [1, *G1]], float)]


def det(box, score, cls):
    return [*box, score, cls]


def kinds_of(dets, rejected=None):
    k, r = er.classify(GTS, [np.array(dets, float)], rejected)
    return [er.KINDS[i] for i in k[0]], list(r[0])


def test_each_detection_gets_its_kind():
    dets = [
        det(G0, 0.9, 0),  # tp
        det([11, 11, 51, 51], 0.8, 0),  # the same box again, worse: duplicate
        det(G1, 0.85, 0),  # on the class-1 box as class 0: wrong class
        det([10, 10, 50, 24], 0.7, 0),  # IoU 0.35 with its class's box: localization
        det([10, 10, 50, 24], 0.6, 1),  # IoU 0.35 with a box of another class only: both
        det([200, 200, 240, 240], 0.95, 0),  # nothing near: background
        det([300, 300, 340, 340], 0.5, 1),  # on an artifact the labels left out
    ]
    kinds, refs = kinds_of(dets, [np.array([[300, 300, 340, 340]], float)])
    assert kinds == ["tp", "duplicate", "wrong_class", "localization", "both", "background", "below_label_rule"]
    assert refs == [0, 0, 1, 0, 0, -1, -1]
    # without the dataset's rejected labels the last one is background
    assert kinds_of(dets)[0][-1] == "background"
    # best first, whatever the order given: the better of two on one box is the tp
    assert kinds_of([det([11, 11, 51, 51], 0.3, 0), det(G0, 0.9, 0)])[0] == ["duplicate", "tp"]
    # a worse detection of a better box still takes a free box of its class (COCO's greedy rule)
    assert kinds_of([det(G1, 0.9, 1), det(G0, 0.2, 0)])[0] == ["tp", "tp"]


def test_ceilings_are_coco_map_of_the_fixed_detections():
    """A background detection ranked above the only true one: AP50 0.5 for class 0 (COCO, 101
    recall points, interpolated precision 0.5 everywhere); dropping background gives 1.0."""
    dets = [np.array([det([200, 200, 240, 240], 0.95, 0), det(G0, 0.9, 0), det(G1, 0.9, 1)], float)]
    k, r = er.classify(GTS, dets)
    fixed = er.fix(GTS, dets, k, r, "background")
    assert len(fixed[0]) == 2 and mt.coco_map(GTS, fixed, 2).map50 == pytest.approx(1.0)
    base = mt.coco_map(GTS, dets, 2)
    assert base.ap50[0] == pytest.approx(0.5, abs=0.01) and base.ap50[1] == pytest.approx(1.0)
    rep = er.breakdown(GTS, dets, ["a", "b"])
    assert rep["map50"] == pytest.approx(base.map50) and rep["ceilings"]["no_background"] == pytest.approx(1.0)
    assert rep["gain"]["no_background"] == pytest.approx(1.0 - base.map50)
    assert "no_below_label_rule" not in rep["ceilings"]  # no metadata: that kind is not known
    # wrong class: relabelled to the box's class it is a tp; mislocalized: snapped, a tp
    dets = [np.array([det(G1, 0.9, 0), det([10, 10, 50, 24], 0.8, 0)], float)]
    k, r = er.classify(GTS, dets)
    assert [er.KINDS[i] for i in k[0]] == ["wrong_class", "localization"]
    relab = er.fix(GTS, dets, k, r, "wrong_class")
    assert relab[0][0, 5] == 1 and mt.coco_map(GTS, relab, 2).ap50[1] == pytest.approx(1.0)
    snap = er.fix(GTS, dets, k, r, "localization")
    # one kind at a time: snapped, it is class 0's tp, behind the wrong-class one (a class-0 false
    # positive ranked above it): AP50 0.5; both fixed, 1.0
    assert snap[0][1, :4].tolist() == G0 and mt.coco_map(GTS, snap, 2).ap50[0] == pytest.approx(0.5, abs=0.01)
    both = er.fix(GTS, snap, k, r, "wrong_class")
    assert mt.coco_map(GTS, both, 2).map50 == pytest.approx(1.0)
    assert mt.coco_map(GTS, dets, 2).map50 == pytest.approx(0.0)


def test_size_ceilings_take_the_labels_and_what_is_on_them_out():
    gts = [np.array([[0, 0, 0, 10, 10], [0, 100, 100, 160, 160], [1, 300, 300, 600, 600]], float)]
    dets = [np.array([det([0, 0, 10, 10], 0.9, 1), det([100, 100, 160, 160], 0.8, 0)], float)]  # the small one: wrong class
    g, d = er.without_sizes(gts, dets, lambda s: s >= 16)
    assert g[0][:, 0].tolist() == [0, 1] and len(d[0]) == 1
    g, d = er.without_sizes(gts, dets, lambda s: s <= 200)
    assert len(g[0]) == 2 and len(d[0]) == 2
    rep = er.breakdown(gts, dets, ["a", "b"])
    bands = {tuple(b["side_px"]): b for b in rep["size_bands"]}
    assert bands[(0.0, 16.0)]["labels"] == 1 and bands[(0.0, 16.0)]["found"] == 0
    assert bands[(32.0, 64.0)]["found"] == 1 and bands[(200.0, None)]["labels"] == 1
    assert rep["at_thresholds"]["b"]["missed"] == 1 and rep["at_thresholds"]["a"]["tp"] == 1


def _frame(objects, W=100, H=100):
    return {"width": W, "height": H, "camera": {"kind": "pinhole", "K": [[100, 0, 50], [0, 100, 50], [0, 0, 1]]},
            "T_world_camera": np.eye(4).tolist(), "distractors": objects, "rejected": []}


def test_a_distractor_box_is_projected_with_the_frame_camera():
    ahead = {"name": "bucket", "position": [0.0, 0.0, 10.0], "extents": [2.0, 2.0, 2.0], "yaw": 0.0}
    behind = {"name": "cone", "position": [0.0, 0.0, -5.0], "extents": [1.0, 1.0, 1.0], "yaw": 0.0}
    turned = {"name": "box", "position": [0.0, 0.0, 10.0], "extents": [2.0, 2.0, 2.0], "yaw": np.pi / 4}
    (name, box), = project_objects(_frame([ahead, behind]))
    # nearest face at z = 9: x, y = +-1 -> 50 -+ 100/9
    assert name == "bucket" and box == pytest.approx([50 - 100 / 9, 50 - 100 / 9, 50 + 100 / 9, 50 + 100 / 9])
    # yawed about the world z axis (here the image's vertical is y, so the box turns in x-y):
    # half-diagonal sqrt(2) in x at z = 9
    (_, b2), = project_objects(_frame([turned]))
    assert b2[0] == pytest.approx(50 - 100 * np.sqrt(2) / 9) and b2[1] == pytest.approx(b2[0])
    assert project_objects({**_frame([ahead]), "camera": {"kind": "fisheye", "K": np.eye(3).tolist()}}) == []
    # a background detection on it is attributed to it
    gts = [np.zeros((0, 5))]
    dets = [np.array([det([40, 40, 60, 60], 0.9, 0), det([0, 0, 5, 5], 0.9, 0)], float)]
    rep = er.breakdown(gts, dets, ["a"], thresholds=[0.5], meta=[_frame([ahead])])
    assert rep["background_on"] == {"bucket -> a": 1, "nothing known -> a": 1}
    assert rep["at_thresholds"]["a"]["background"] == 2 and "bucket -> a" in er.table(rep)


def test_bad_input():
    with pytest.raises(ValueError, match="detection images"):
        er.classify(GTS, [])
    with pytest.raises(ValueError, match="thresholds for 2 classes"):
        er.breakdown(GTS, [np.zeros((0, 6))], ["a", "b"], thresholds=[0.5])


def test_errors_command(tmp_path, capsys):
    import torch

    import models
    from models.cli import main as cli

    yml = make_dataset(tmp_path, n_val=3, size=(64, 64))
    # metadata for one of the frames, as synth writes it (meta/<split>.jsonl next to data.yaml)
    (tmp_path / "meta").mkdir()
    rec = {**_frame([]), "image": "images/val/001.png", "rejected": [{"box_xyxy": [0, 0, 8, 8]}]}
    (tmp_path / "meta" / "val.jsonl").write_text(json.dumps(rec) + "\n")
    torch.manual_seed(0)
    models.save_checkpoint(models.build_model("yolov5n", nc=3, names=NAMES), tmp_path / "m.pt", provenance={"imgsz": [64, 64]})
    out = tmp_path / "res" / "errors.json"
    assert cli(["errors", "--weights", str(tmp_path / "m.pt"), "--data", str(yml), "--json", str(out), "--threads", "1",
                "--workers", "0"]) == 0
    assert "| fixed | mAP50 |" in capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["schema"] == "earlap.errors/1" and rep["images"] == 3 and rep["provenance"]["metadata"] is True
    assert set(rep["at_thresholds"]) == set(NAMES) and "no_below_label_rule" in rep["ceilings"]
    assert len(rep["provenance"]["weights"]["sha256"]) == 64
    assert cli(["errors", "--weights", str(tmp_path / "m.pt"), "--data", str(yml), "--every", "2", "--threads", "1",
                "--workers", "0"]) == 0
    # bad input: one line, exit 2
    for args, needle in [(("--every", "0"), "--every"), (("--max-images", "0"), "--max-images")]:
        capsys.readouterr()
        assert cli(["errors", "--weights", str(tmp_path / "m.pt"), "--data", str(yml), *args]) == 2
        assert needle in capsys.readouterr().err
