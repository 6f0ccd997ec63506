"""Knowledge distillation for the recovery fine-tunes: the unpruned SiLU original teaches its pruned
and ReLU copies, on the raw head outputs of every level.

Why the head outputs and not features: channel pruning changes every hidden layer's width, so
teacher and student features would need learned adapters; the Detect outputs keep their shape
(batch, anchors, grid, grid, 5 + nc) through pruning and the activation swap, and they are exactly
what the robot decodes. Per level, with the teacher's probabilities as soft targets:

* objectness: BCE of the student's logit against the teacher's probability, over every cell,
  weighted per level as the label loss weights it (``level_balance``);
* classes and box: only where the teacher sees an object: BCE of the class logits against the
  teacher's class probabilities, and the squared difference of the sigmoid box outputs (the
  quantities the decode turns into xy and wh), each cell weighted by the teacher's objectness.

The gains are the label loss's (box, obj, cls, scaled the same way) and the sum is multiplied by
the batch size like the label loss; ``weight`` scales it against the label loss
(``total = label + weight * distill``).
"""

from __future__ import annotations

import torch
from torch import nn

from earlap.errors import UserError
from models.loss import DetectionLoss, level_balance


def check_teacher(teacher, student, where: str = "--teacher") -> None:
    """A teacher must predict what the student predicts: same classes, strides and anchors."""
    td, sd = teacher.model[-1], student.model[-1]
    if int(td.no) != int(sd.no) or int(td.nl) != int(sd.nl) or int(td.na) != int(sd.na):
        raise UserError(f"{where}: the teacher predicts {int(td.no) - 5} classes on {int(td.nl)} levels x {int(td.na)} "
                        f"anchors, the student {int(sd.no) - 5} on {int(sd.nl)} x {int(sd.na)}; give the student's own "
                        "original model as teacher")
    if not torch.equal(td.stride.float().cpu(), sd.stride.float().cpu()):
        raise UserError(f"{where}: the teacher's strides {td.stride.tolist()} differ from the student's {sd.stride.tolist()}")
    if not torch.allclose(td.anchors.float().cpu(), sd.anchors.float().cpu()):
        raise UserError(f"{where}: the teacher's anchors differ from the student's; give the student's own original model")


class DistillLoss:
    """``loss(student_raw, teacher_raw) -> (total, parts)``; raw = the per-level training outputs."""

    def __init__(self, label_loss: DetectionLoss, weight: float = 1.0):
        if not weight >= 0:
            raise UserError(f"distillation weight must be >= 0, got {weight}")
        self.weight = float(weight)
        self.gain_box, self.gain_obj, self.gain_cls = label_loss.gain_box, label_loss.gain_obj, label_loss.gain_cls
        self.balance = level_balance(label_loss.nl)
        self.nc = label_loss.nc
        self.bce = nn.BCEWithLogitsLoss(reduction="none")

    def __call__(self, student: list[torch.Tensor], teacher: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        dev = student[0].device
        lbox = torch.zeros((), device=dev)
        lobj = torch.zeros((), device=dev)
        lcls = torch.zeros((), device=dev)
        for i, (s, t) in enumerate(zip(student, teacher)):
            s, t = s.float(), t.detach().float()
            if s.shape != t.shape:
                raise ValueError(f"level {i}: student output {tuple(s.shape)} but teacher {tuple(t.shape)}")
            t_obj = t[..., 4].sigmoid()
            lobj = lobj + self.bce(s[..., 4], t_obj).mean() * self.balance[i]
            w = t_obj.flatten()
            wsum = w.sum().clamp_min(1e-6)
            box = ((s[..., :4].sigmoid() - t[..., :4].sigmoid()) ** 2).sum(-1).flatten()
            lbox = lbox + (box * w).sum() / wsum
            if self.nc > 1:
                cls = self.bce(s[..., 5:], t[..., 5:].sigmoid()).mean(-1).flatten()
                lcls = lcls + (cls * w).sum() / wsum
        lbox, lobj, lcls = lbox * self.gain_box, lobj * self.gain_obj, lcls * self.gain_cls
        bs = student[0].shape[0]
        return (lbox + lobj + lcls) * bs * self.weight, torch.stack((lbox, lobj, lcls)).detach()


def teacher_outputs(teacher, x: torch.Tensor) -> list[torch.Tensor]:
    """The teacher's raw per-level outputs (eval mode: BatchNorm with its running statistics)."""
    with torch.no_grad():
        out = teacher(x)
    return out[1] if isinstance(out, tuple) else out
