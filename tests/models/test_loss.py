"""The YOLOv5 loss: CIoU by hand, target assignment by hand, gains, gradients."""

import types

import numpy as np
import pytest
import torch

import models
from models.loss import DetectionLoss, LossConfig, bbox_iou, level_balance
from models.metrics import box_iou


def test_ciou_hand_computed():
    # Case 1: (0,0,2,2) and (1,1,3,3): IoU = 1/7; centres (1,1), (2,2): rho^2 = 2; enclosing box
    # (0,0,3,3): c^2 = 18; same aspect: v = 0.  CIoU = 1/7 - 2/18 = 0.0317460.
    # Case 2: (0,0,4,2) and (1,0,3,4): inter 2x2 = 4, union 8 + 8 - 4 = 12: IoU = 1/3;
    # centres (2,1), (2,2): rho^2 = 1; enclosing (0,0,4,4): c^2 = 32;
    # v = 4/pi^2 (atan(2/4) - atan(4/2))^2 = 4/pi^2 atan(3/4)^2 = 0.4052847 * 0.4140937 = 0.1678258;
    # alpha = v / (v - 1/3 + 1) = 0.2011113;  CIoU = 1/3 - 1/32 - 0.2011113 * 0.1678258 = 0.2683317.
    a = torch.tensor([[0, 0, 2, 2], [0, 0, 4, 2]], dtype=torch.float64)
    b = torch.tensor([[1, 1, 3, 3], [1, 0, 3, 4]], dtype=torch.float64)
    np.testing.assert_allclose(bbox_iou(a, b, xywh=False, ciou=True, eps=0).numpy(), [0.0317460, 0.2683317], atol=1e-6)
    np.testing.assert_allclose(bbox_iou(a, b, xywh=False, eps=0).numpy(), [1 / 7, 1 / 3], atol=1e-12)
    # The same boxes as centre/size give the same numbers; identical boxes give 1.
    xywh = lambda t: torch.cat(((t[:, :2] + t[:, 2:]) / 2, t[:, 2:] - t[:, :2]), 1)
    np.testing.assert_allclose(bbox_iou(xywh(a), xywh(b), ciou=True, eps=0).numpy(), [0.0317460, 0.2683317], atol=1e-6)
    assert bbox_iou(a, a, xywh=False, ciou=True).allclose(torch.ones(2, dtype=torch.float64))


def test_iou_matches_float64_reference():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 50, (200, 2, 2))
    wh = rng.uniform(1, 30, (200, 2, 2))
    b1 = np.concatenate([xy[:, 0], xy[:, 0] + wh[:, 0]], 1)
    b2 = np.concatenate([xy[:, 1], xy[:, 1] + wh[:, 1]], 1)
    ours = bbox_iou(torch.from_numpy(b1), torch.from_numpy(b2), xywh=False, eps=0).numpy()
    ref = np.diag(box_iou(b1, b2))
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    assert (ref > 0).sum() > 20  # the case has overlaps


def _stub(anchors, nc=2):
    det = types.SimpleNamespace(na=len(anchors[0]), nl=len(anchors), no=nc + 5,
                                anchors=torch.tensor(anchors, dtype=torch.float32))
    return types.SimpleNamespace(model=[det])


def test_targets_go_to_matching_anchors_and_two_neighbour_cells():
    # One level, grid 10x10, anchors 1x1, 2x2, 8x8 (grid units). Target centre (0.33, 0.77),
    # size 0.15 -> grid (3.3, 7.7), 1.5 x 1.5. wh ratios: 1.5, 1.33 (< 4: match), 5.33 (no).
    # x = 3.3: fraction 0.3 < 0.5 -> also the left cell (2); y = 7.7: 10 - 7.7 = 2.3, fraction
    # 0.3 < 0.5 -> also the cell below (8). Cells (gx, gy): (3,7), (2,7), (3,8).
    loss = DetectionLoss(_stub([[[1, 1], [2, 2], [8, 8]]]), (320, 320))
    preds = [torch.zeros(1, 3, 10, 10, 7)]
    targets = torch.tensor([[0, 1, 0.33, 0.77, 0.15, 0.15]])
    tcls, tbox, ind, anch = loss.build_targets(preds, targets)
    b, a, gj, gi = (t.tolist() for t in ind[0])
    got = sorted(zip(a, gi, gj))
    assert got == sorted((an, x, y) for an in (0, 1) for x, y in ((3, 7), (2, 7), (3, 8)))
    assert set(b) == {0} and set(tcls[0].tolist()) == {1}
    offsets = {(int(x), int(y)): tuple(round(v, 5) for v in t[:2].tolist()) for x, y, t in zip(gi, gj, tbox[0])}
    assert offsets == {(3, 7): (0.3, 0.7), (2, 7): (1.3, 0.7), (3, 8): (0.3, -0.3)}
    np.testing.assert_allclose(tbox[0][:, 2:].numpy(), 1.5, atol=1e-5)
    assert sorted(map(tuple, anch[0].tolist())) == sorted([(1.0, 1.0)] * 3 + [(2.0, 2.0)] * 3)


def test_no_neighbour_across_the_image_border():
    # Centre at grid x = 0.3 (fraction < 0.5 but no cell to the left), y = 5.6 (fraction > 0.5:
    # the cell below is nearer: 10 - 5.6 = 4.4, fraction 0.4): cells (0,5) and (0,6) only.
    loss = DetectionLoss(_stub([[[2, 2]]]), (320, 320))
    tcls, tbox, ind, _ = loss.build_targets([torch.zeros(1, 1, 10, 10, 7)], torch.tensor([[0, 0, 0.03, 0.56, 0.2, 0.2]]))
    assert sorted(zip(ind[0][3].tolist(), ind[0][2].tolist())) == [(0, 5), (0, 6)]


def test_gains_scale_with_levels_classes_and_input_area():
    m = models.build_model("yolov5n", nc=80)
    l640 = DetectionLoss(m, (640, 640))
    assert (l640.gain_box, l640.gain_cls, l640.gain_obj) == pytest.approx((0.05, 0.5, 1.0))
    m7 = models.build_model("yolov5n", nc=7)
    l = DetectionLoss(m7, (1280, 768))
    assert l.gain_cls == pytest.approx(0.5 * 7 / 80) and l.gain_obj == pytest.approx(1280 * 768 / 640**2)
    m6 = models.build_model("yolov5n6", nc=7)
    l6 = DetectionLoss(m6, (640, 640))
    assert l6.gain_box == pytest.approx(0.05 * 3 / 4)
    assert level_balance(3) == [4.0, 1.0, 0.4] and level_balance(4) == [4.0, 1.0, 0.25, 0.06]
    ls = DetectionLoss(m7, (640, 640), LossConfig(label_smoothing=0.1))
    assert (ls.cp, ls.cn) == pytest.approx((0.95, 0.05))


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: faster, and robust on a busy machine
    yield
    torch.set_num_threads(before)


def test_loss_values_and_gradients(one_thread):
    torch.manual_seed(0)
    m = models.build_model("yolov5n", nc=3).train()
    x = torch.rand(2, 3, 64, 96)
    loss_fn = DetectionLoss(m, (96, 64))
    preds = m(x)
    # No targets: only objectness contributes.
    total, parts = loss_fn(preds, torch.zeros(0, 6))
    assert parts[0] == 0 and parts[2] == 0 and parts[1] > 0
    assert total.item() == pytest.approx(parts.sum().item() * 2)
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.2, 0.3], [1, 2, 0.25, 0.7, 0.1, 0.1]])
    total, parts = loss_fn(preds, targets)
    assert (parts > 0).all() and torch.isfinite(total)
    total.backward()
    g = m.model[-1].m[0].weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    # A few steps on this one batch lower the loss.
    opt = torch.optim.SGD(m.parameters(), lr=0.01, momentum=0.9)
    first = None
    for _ in range(15):
        opt.zero_grad()
        total, _ = loss_fn(m(x), targets)
        first = first if first is not None else total.item()
        total.backward()
        opt.step()
    assert total.item() < 0.9 * first


def test_single_class_has_no_class_loss():
    m = models.build_model("yolov5n", nc=1).train()
    preds = m(torch.rand(1, 3, 64, 64))
    _, parts = DetectionLoss(m, (64, 64))(preds, torch.tensor([[0, 0, 0.5, 0.5, 0.3, 0.3]]))
    assert parts[2] == 0 and parts[0] > 0
