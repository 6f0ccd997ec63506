"""The YOLOv5 training loss, written for this project after upstream's published recipe.

For each detection level ``i`` (stride ``s_i``, anchors ``A_i`` in grid units):

* Matching: a target matches anchor ``a`` if both wh ratios target/anchor and anchor/target are
  below ``anchor_t`` (4.0). Each match is assigned to the cell holding the target centre and to
  the two neighbouring cells nearest to it (left or right, above or below: those whose border is
  within 0.5 cell of the centre), so up to 3 cells x 3 anchors predict each object.
* Box: ``1 - CIoU`` between the decoded box (xy = 2 sigmoid - 0.5 relative to the cell,
  wh = (2 sigmoid)^2 A) and the target, averaged over matches.
* Objectness: BCE against the detached, clamped IoU of each match (0 elsewhere), weighted per
  level by ``balance`` ([4.0, 1.0, 0.4]; P6: [4.0, 1.0, 0.25, 0.06]).
* Classes: BCE against one-hot targets (label smoothing ``eps``: positives 1 - eps/2, negatives
  eps/2); skipped for a single-class model.

Gains box 0.05, cls 0.5, obj 1.0 are scaled as upstream does: box and cls by 3/nl, cls by nc/80,
obj by the input area relative to 640x640 (upstream: (imgsz/640)^2) and 3/nl. The total is
multiplied by the batch size (so the gradient scale matches upstream's hyperparameters).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


def bbox_iou(box1: torch.Tensor, box2: torch.Tensor, xywh: bool = True, ciou: bool = False,
             eps: float = 1e-7) -> torch.Tensor:
    """IoU (or Complete-IoU) of paired boxes (..., 4), elementwise; returns (...,).

    CIoU = IoU - rho^2 / c^2 - alpha v, with rho the distance between centres, c the diagonal
    of the smallest enclosing box, v = 4/pi^2 (atan(w2/h2) - atan(w1/h1))^2 and
    alpha = v / (v - IoU + (1 + eps)) (treated as a constant in the gradient).
    """
    if xywh:
        (x1, y1, w1, h1), (x2, y2, w2, h2) = box1.unbind(-1), box2.unbind(-1)
        b1x1, b1x2, b1y1, b1y2 = x1 - w1 / 2, x1 + w1 / 2, y1 - h1 / 2, y1 + h1 / 2
        b2x1, b2x2, b2y1, b2y2 = x2 - w2 / 2, x2 + w2 / 2, y2 - h2 / 2, y2 + h2 / 2
    else:
        b1x1, b1y1, b1x2, b1y2 = box1.unbind(-1)
        b2x1, b2y1, b2x2, b2y2 = box2.unbind(-1)
        w1, h1 = b1x2 - b1x1, b1y2 - b1y1
        w2, h2 = b2x2 - b2x1, b2y2 - b2y1
    h1 = h1 + eps
    h2 = h2 + eps
    inter = (torch.minimum(b1x2, b2x2) - torch.maximum(b1x1, b2x1)).clamp(0) * (
        torch.minimum(b1y2, b2y2) - torch.maximum(b1y1, b2y1)
    ).clamp(0)
    union = w1 * h1 + w2 * h2 - inter + eps
    iou = inter / union
    if not ciou:
        return iou
    cw = torch.maximum(b1x2, b2x2) - torch.minimum(b1x1, b2x1)
    ch = torch.maximum(b1y2, b2y2) - torch.minimum(b1y1, b2y1)
    c2 = cw**2 + ch**2 + eps
    rho2 = ((b2x1 + b2x2 - b1x1 - b1x2) ** 2 + (b2y1 + b2y2 - b1y1 - b1y2) ** 2) / 4
    v = (4 / math.pi**2) * (torch.atan(w2 / h2) - torch.atan(w1 / h1)) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


@dataclass(frozen=True)
class LossConfig:
    """Loss hyperparameters (upstream's names and defaults)."""

    box: float = 0.05
    cls: float = 0.5
    obj: float = 1.0
    cls_pw: float = 1.0  # BCE positive weight, classes
    obj_pw: float = 1.0  # BCE positive weight, objectness
    anchor_t: float = 4.0
    label_smoothing: float = 0.0


def level_balance(nl: int) -> list[float]:
    """Objectness weight per level: P3-P5 [4.0, 1.0, 0.4], P3-P6 [4.0, 1.0, 0.25, 0.06]."""
    return {3: [4.0, 1.0, 0.4], 4: [4.0, 1.0, 0.25, 0.06]}.get(nl, [4.0, 1.0, 0.25, 0.06, 0.02][:nl])


class DetectionLoss:
    """``loss(preds, targets) -> (total, parts)`` for a YOLOv5 model in training mode.

    ``preds`` is the model's training output, a list of ``nl`` tensors (bs, na, ny, nx, 5 + nc);
    ``targets`` is (n, 6) ``[image, cls, cx, cy, w, h]`` normalized to the input image.
    ``parts`` is a detached (3,) tensor: box, obj, cls (each already gained, per image).
    ``imgsz`` (W, H) is the training input size (the crop, when training on crops).
    """

    OFFSET = 0.5  # a neighbouring cell is assigned when the centre is within this of its border

    def __init__(self, model: nn.Module, imgsz: tuple[int, int], cfg: LossConfig = LossConfig()):
        det = model.model[-1]
        self.na, self.nl = int(det.na), int(det.nl)
        self.nc = int(det.no) - 5
        self.anchors = det.anchors.detach().clone().float()  # (nl, na, 2) grid units
        self.cfg = cfg
        self.balance = level_balance(self.nl)
        w, h = imgsz
        self.gain_box = cfg.box * 3 / self.nl
        self.gain_cls = cfg.cls * self.nc / 80 * 3 / self.nl
        self.gain_obj = cfg.obj * (w * h) / (640 * 640) * 3 / self.nl
        self.cp, self.cn = 1.0 - 0.5 * cfg.label_smoothing, 0.5 * cfg.label_smoothing
        self.bce_cls = nn.BCEWithLogitsLoss(pos_weight=torch.tensor([cfg.cls_pw]))
        self.bce_obj = nn.BCEWithLogitsLoss(pos_weight=torch.tensor([cfg.obj_pw]))

    def __call__(self, preds: list[torch.Tensor], targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dev = preds[0].device
        targets = targets.to(dev, torch.float32)
        lbox = torch.zeros((), device=dev)
        lobj = torch.zeros((), device=dev)
        lcls = torch.zeros((), device=dev)
        tcls, tbox, indices, anch = self.build_targets(preds, targets)
        for i, p in enumerate(preds):
            p = p.float()
            b, a, gj, gi = indices[i]
            tobj = torch.zeros(p.shape[:4], dtype=p.dtype, device=dev)
            if b.numel():
                ps = p[b, a, gj, gi]  # (m, 5 + nc)
                pxy = ps[:, :2].sigmoid() * 2 - 0.5
                pwh = (ps[:, 2:4].sigmoid() * 2) ** 2 * anch[i]
                iou = bbox_iou(torch.cat((pxy, pwh), 1), tbox[i], ciou=True)
                lbox = lbox + (1.0 - iou).mean()
                tobj[b, a, gj, gi] = iou.detach().clamp(0).to(tobj.dtype)
                if self.nc > 1:
                    t = torch.full_like(ps[:, 5:], self.cn)
                    t[torch.arange(len(tcls[i]), device=dev), tcls[i]] = self.cp
                    lcls = lcls + self.bce_cls.to(dev)(ps[:, 5:], t)
            lobj = lobj + self.bce_obj.to(dev)(p[..., 4], tobj) * self.balance[i]
        lbox = lbox * self.gain_box
        lobj = lobj * self.gain_obj
        lcls = lcls * self.gain_cls
        bs = preds[0].shape[0]
        return (lbox + lobj + lcls) * bs, torch.stack((lbox, lobj, lcls)).detach()

    def build_targets(self, preds, targets):
        """Match targets to anchors and cells, per level.

        Returns per level: class indices (m,), target boxes (m, 4) as xy offset within the
        assigned cell (in [-0.5, 1.5]) and wh in grid units, indices (image, anchor, gy, gx), and
        the matched anchors (m, 2) in grid units.
        """
        dev = targets.device
        na, nt = self.na, targets.shape[0]
        tcls, tbox, indices, anch = [], [], [], []
        ai = torch.arange(na, device=dev, dtype=torch.float32).view(na, 1).repeat(1, nt)
        t_all = torch.cat((targets.repeat(na, 1, 1), ai[..., None]), 2)  # (na, nt, 7): img cls x y w h anchor
        g = self.OFFSET
        off = torch.tensor([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1]], device=dev, dtype=torch.float32) * g
        anchors_all = self.anchors.to(dev)
        for i, p in enumerate(preds):
            ny, nx = p.shape[2], p.shape[3]
            anchors = anchors_all[i]
            gain = torch.tensor([1, 1, nx, ny, nx, ny, 1], device=dev, dtype=torch.float32)
            t = t_all * gain
            if nt:
                r = t[..., 4:6] / anchors[:, None]
                keep = torch.maximum(r, 1 / r).max(2).values < self.cfg.anchor_t
                t = t[keep]  # (k, 7)
                gxy = t[:, 2:4]
                gxi = gain[[2, 3]] - gxy
                j, k = ((gxy % 1 < g) & (gxy > 1)).T  # left / upper neighbour
                l, m = ((gxi % 1 < g) & (gxi > 1)).T  # right / lower neighbour
                sel = torch.stack((torch.ones_like(j), j, k, l, m))  # (5, k)
                t = t.repeat((5, 1, 1))[sel]
                offsets = (torch.zeros_like(gxy)[None] + off[:, None])[sel]
            else:
                t = t_all[0] * 0  # (0, 7)
                offsets = torch.zeros((0, 2), device=dev)
            bc, gxy, gwh, a = t.split((2, 2, 2, 1), 1)
            a, (b, c) = a.long().view(-1), bc.long().T
            gij = (gxy - offsets).long()
            gi = gij[:, 0].clamp(0, nx - 1)
            gj = gij[:, 1].clamp(0, ny - 1)
            indices.append((b, a, gj, gi))
            tbox.append(torch.cat((gxy - torch.stack((gi, gj), 1), gwh), 1))
            anch.append(anchors[a])
            tcls.append(c)
        return tcls, tbox, indices, anch
