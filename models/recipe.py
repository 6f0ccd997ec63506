"""The training recipe (upstream YOLOv5's published one, written for this project), as data and the pieces
built from it: :class:`Hyp` (upstream's hyperparameter names, defaults from its hyp.scratch-low) and
:func:`load_hyp` (a YAML file over it, strictly checked); SGD (momentum 0.937, Nesterov) or AdamW over
three parameter groups, weights with decay and BatchNorm weights and biases without
(:func:`param_groups`, :func:`make_optimizer`); linear or cosine decay to ``lr0 * lrf``
(:func:`lr_factor`); the EMA of the weights, decay 0.9999 ramped by ``1 - exp(-updates / 2000)``
(:class:`ModelEMA`). No loop and no run folder: :mod:`models.train_loop` uses these.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

import yaml

from earlap.errors import UserError
from models.augment import AugmentConfig

OPTIMIZERS = ("sgd", "adamw")
SCHEDULES = ("linear", "cosine")


@dataclass(frozen=True)
class Hyp:
    """Training hyperparameters (upstream's names; defaults: its hyp.scratch-low)."""

    lr0: float | None = None  # initial learning rate; None: 0.01 with SGD, 0.001 with AdamW
    lrf: float = 0.01  # final learning rate = lr0 * lrf
    momentum: float = 0.937  # SGD momentum / AdamW beta1
    weight_decay: float = 0.0005
    warmup_epochs: float = 3.0
    warmup_momentum: float = 0.8
    warmup_bias_lr: float = 0.1
    nbs: int = 64  # nominal batch size: gradients are accumulated up to it
    clip_grad: float = 10.0  # max gradient norm
    ema_decay: float = 0.9999
    ema_tau: float = 2000.0
    box: float = 0.05
    cls: float = 0.5
    cls_pw: float = 1.0
    obj: float = 1.0
    obj_pw: float = 1.0
    anchor_t: float = 4.0
    label_smoothing: float = 0.0
    hsv_h: float = 0.015
    hsv_s: float = 0.7
    hsv_v: float = 0.4
    degrees: float = 0.0
    translate: float = 0.1
    scale: float = 0.5
    fliplr: float = 0.5
    mosaic: float = 1.0  # measured: better mAP at equal epochs on synthetic SubT data (docs/training.md)
    crop_object: float = 0.5
    crop_negative: float = 0.0  # hard-negative windows (synthetic sets with render metadata; docs/training.md)
    min_visible: float = 0.25

    def augment(self) -> AugmentConfig:
        names = {f.name for f in dataclasses.fields(AugmentConfig)}
        return AugmentConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})

    def loss(self):
        from models.loss import LossConfig

        names = {f.name for f in dataclasses.fields(LossConfig)}
        return LossConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


def load_hyp(path: str | os.PathLike, base: Hyp = Hyp()) -> Hyp:
    """Override ``base`` with the keys of a YAML file; an unknown key or bad value is a UserError."""
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError:
        raise UserError(f"hyperparameter file {p} cannot be read; check --hyp") from None
    except yaml.YAMLError:
        raise UserError(f"{p}: not valid YAML; fix the hyperparameter file") from None
    if doc is None:
        return base
    if not isinstance(doc, dict):
        raise UserError(f"{p}: expected a mapping of hyperparameter names to numbers")
    known = {f.name: f.type for f in dataclasses.fields(Hyp)}
    over = {}
    for k, v in doc.items():
        if k not in known:
            raise UserError(f"{p}: key '{k}' is not a hyperparameter; known: {', '.join(known)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise UserError(f"{p}: key '{k}' must be a number, got {v!r}")
        over[k] = int(v) if k == "nbs" else float(v)
    h = dataclasses.replace(base, **over)
    try:
        h.augment()
    except ValueError as exc:
        raise UserError(f"{p}: {exc}") from None
    return h


class ModelEMA:
    """Exponential moving average of a model's floating-point state (parameters and BN buffers)."""

    def __init__(self, model, decay: float = 0.9999, tau: float = 2000.0, updates: int = 0):
        self.ema = copy.deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, int(updates)

    def d(self) -> float:
        return self.decay * (1 - math.exp(-self.updates / self.tau))

    def update(self, model) -> None:
        import torch

        self.updates += 1
        d = self.d()
        with torch.no_grad():
            msd = model.state_dict()
            for k, v in self.ema.state_dict().items():
                if v.dtype.is_floating_point:
                    v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
                else:
                    v.copy_(msd[k])


def param_groups(model):
    """(decayed weights, BatchNorm weights, biases): upstream's three groups."""
    from torch import nn

    decay, bn, bias = [], [], []
    norm_types = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm, nn.GroupNorm, nn.LayerNorm)
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if name == "bias":
                bias.append(p)
            elif isinstance(mod, norm_types):
                bn.append(p)
            else:
                decay.append(p)
    return decay, bn, bias


def make_optimizer(model, name: str, lr: float, momentum: float, weight_decay: float):
    import torch

    decay, bn, bias = param_groups(model)
    if name == "sgd":
        opt = torch.optim.SGD([{"params": bias, "name": "bias"}], lr=lr, momentum=momentum, nesterov=True)
    elif name == "adamw":
        opt = torch.optim.AdamW([{"params": bias, "name": "bias"}], lr=lr, betas=(momentum, 0.999), weight_decay=0.0)
    else:
        raise UserError(f"--optimizer {name}: one of {', '.join(OPTIMIZERS)}")
    opt.add_param_group({"params": decay, "weight_decay": weight_decay, "name": "weights"})
    opt.add_param_group({"params": bn, "weight_decay": 0.0, "name": "bn"})
    return opt


def lr_factor(schedule: str, epochs: int, lrf: float):
    """Learning-rate multiplier as a function of the (fractional) epoch: 1 -> lrf."""
    if schedule == "cosine":
        return lambda x: ((1 - math.cos(x * math.pi / epochs)) / 2) * (lrf - 1) + 1
    if schedule == "linear":
        return lambda x: (1 - x / epochs) * (1.0 - lrf) + lrf
    raise UserError(f"--schedule {schedule}: one of {', '.join(SCHEDULES)}")
