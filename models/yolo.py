"""DetectionModel (the layer table parsed into modules) and the Detect head with the v6+ decode.

State-dict names equal upstream YOLOv5's: ``model.{i}.conv.weight``, ``model.{i}.bn.running_mean``,
``model.{i}.m.0.cv1.conv.weight``, ..., ``model.{last}.m.{j}.weight/bias``, ``model.{last}.anchors``.

Forward:
* ``train()``: a list of ``nl`` raw tensors ``(bs, na, ny, nx, 5 + nc)``;
* ``eval()``: ``(decoded (bs, N, 5 + nc), raw list)``; decoded rows are ``x, y, w, h`` in input
  pixels, then objectness and class scores (sigmoid), ordered level by level, then anchor, row, column;
* ``export = True``: the decoded tensor only (for ONNX export).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from earlap.errors import UserError
from models import common
from models import config as cfgmod


class Detect(nn.Module):
    """One 1x1 convolution per level, ``na * (5 + nc)`` channels each, and the v6+ decode.

    ``anchors`` is a buffer ``(nl, na, 2)`` in stride units (pixels / stride), as upstream's;
    ``stride`` is a non-persistent buffer (not in the state dict, like upstream's attribute).
    Decode: ``xy = (2 * sigmoid - 0.5 + grid) * stride``, ``wh = (2 * sigmoid) ** 2 * anchor_px``.
    """

    def __init__(self, nc: int, anchors_px, ch):
        super().__init__()
        self.nc = int(nc)
        self.no = self.nc + 5
        self.nl = len(anchors_px)
        self.na = len(anchors_px[0])
        self.register_buffer("anchors", torch.tensor(anchors_px, dtype=torch.float32).view(self.nl, self.na, 2))
        self.register_buffer("stride", torch.ones(self.nl), persistent=False)
        self.m = nn.ModuleList(nn.Conv2d(c, self.no * self.na, 1) for c in ch)
        self.export = False

    def raw(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        out = []
        for i, x in enumerate(feats):
            x = self.m[i](x)
            bs, _, ny, nx = x.shape
            out.append(x.view(bs, self.na, self.no, ny, nx).permute(0, 1, 3, 4, 2).contiguous())
        return out

    def _grids(self, i: int, ny: int, nx: int, dtype, device):
        y = torch.arange(ny, device=device, dtype=dtype)
        x = torch.arange(nx, device=device, dtype=dtype)
        yv, xv = torch.meshgrid(y, x, indexing="ij")
        shape = (1, self.na, ny, nx, 2)
        grid = torch.stack((xv, yv), 2).expand(shape) - 0.5
        anchor_grid = (self.anchors[i] * self.stride[i]).view(1, self.na, 1, 1, 2).expand(shape)
        return grid, anchor_grid

    def decode(self, raw: list[torch.Tensor]) -> torch.Tensor:
        z = []
        for i, r in enumerate(raw):
            bs, _, ny, nx, _ = r.shape
            grid, anchor_grid = self._grids(i, ny, nx, r.dtype, r.device)
            xy, wh, conf = r.sigmoid().split((2, 2, self.nc + 1), 4)
            xy = (xy * 2 + grid) * self.stride[i]
            wh = (wh * 2) ** 2 * anchor_grid
            z.append(torch.cat((xy, wh, conf), 4).view(bs, self.na * ny * nx, self.no))
        return torch.cat(z, 1)

    def forward(self, feats: list[torch.Tensor]):
        raw = self.raw(feats)
        if self.export:
            return self.decode(raw)
        if self.training:
            return raw
        return self.decode(raw), raw


def _build_layer(spec: cfgmod.LayerSpec, act: str, anchors_px) -> nn.Module:
    a = spec.args
    if spec.module == "Conv":
        def one(c1):
            return common.Conv(c1, a["c2"], a["k"], a["s"], a["p"], a["g"], act=act)
    elif spec.module == "Bottleneck":
        def one(c1):
            return common.Bottleneck(c1, a["c2"], a["shortcut"], act=act)
    elif spec.module == "C3":
        return common.C3(a["c1"], a["c2"], a["n"], a["shortcut"], act=act)
    elif spec.module == "SPPF":
        def one(c1):
            return common.SPPF(c1, a["c2"], a["k"], act=act)
    elif spec.module == "Upsample":
        def one(c1):
            return common.Upsample(a["scale"], a["mode"])
    elif spec.module == "Concat":
        return common.Concat(a["dim"])
    elif spec.module == "Detect":
        return Detect(a["nc"], anchors_px, a["ch"])
    else:  # pragma: no cover - config validation rejects it
        raise AssertionError(spec.module)
    if spec.repeats == 1:
        return one(a.get("c1"))
    return nn.Sequential(*(one(a.get("c1") if j == 0 else a["c2"]) for j in range(spec.repeats)))


class DetectionModel(nn.Module):
    """A YOLOv5-family detector built from a resolved config (see :mod:`models.config`).

    Attributes: ``cfg`` (the resolved config dict), ``nc``, ``names`` (list of class names),
    ``act`` ("silu" or "relu"), ``layers`` (parsed :class:`~models.config.LayerSpec` rows),
    ``model`` (an ``nn.Sequential``; ``model[-1]`` is :class:`Detect`), ``stride`` (nl,).
    """

    def __init__(self, cfg: dict, names=None):
        super().__init__()
        cfg = cfgmod.validate(cfg)
        self.cfg = cfg
        self.nc = cfg["nc"]
        self.act = cfg["act"]
        self.names = _names(names, self.nc)
        self.layers = cfgmod.parse_layers(cfg)
        anchors_px = cfg["anchors"]
        self.model = nn.Sequential(*(_build_layer(s, self.act, anchors_px) for s in self.layers))
        self._from = [s.from_ for s in self.layers]
        used = {j for f in self._from for j in (f if isinstance(f, tuple) else (f,)) if j != -1}
        self._save = frozenset(used)
        strides = self._init_strides_and_anchors()
        self._init_biases(strides)
        # Shapes as the config builds them (a channel-pruned model differs; save_checkpoint records it).
        self.cfg_shapes = {k: tuple(v.shape) for k, v in self.state_dict().items()}

    # -- construction helpers --------------------------------------------------------------------
    @torch.no_grad()
    def _init_strides_and_anchors(self):
        det = self.model[-1]
        strides = self._dry_run_strides()
        # Anchor order must follow stride order (upstream's check_anchor_order).
        px = torch.tensor(self.cfg["anchors"], dtype=torch.float64, device="cpu")
        area = px.prod(-1).mean(-1)
        da, ds = float(area[-1] - area[0]), strides[-1] - strides[0]
        if da and (math.copysign(1, da) != math.copysign(1, ds)):
            px = px.flip(0)
            self.cfg["anchors"] = px.tolist()  # the config says what the model holds
        s = torch.tensor(strides, dtype=torch.float64, device="cpu").view(-1, 1, 1)
        det.anchors.copy_((px / s).to(torch.float32))
        det.stride.copy_(torch.tensor(strides, dtype=torch.float32))
        return strides

    def _dry_run_strides(self, s: int = 256) -> list[float]:
        """Upstream's dry run (a forward of s x s zeros; strides from the output sizes), done on
        the meta device: shapes only, no arithmetic, no BatchNorm statistics touched."""
        from torch.func import functional_call

        prod = 1
        for spec in self.layers:
            if spec.module == "Conv":
                prod *= spec.args["s"] ** spec.repeats
        s = max(s, prod)
        meta = {k: torch.empty_like(v, device="meta") for k, v in list(self.named_parameters()) + list(self.named_buffers())}
        was_training = self.training
        self.train()
        try:
            raw = functional_call(self, meta, (torch.zeros(1, self.cfg["ch"], s, s, device="meta"),))
        finally:
            self.train(was_training)
        return [s / r.shape[2] for r in raw]

    @torch.no_grad()
    def _init_biases(self, strides: list[float]):
        det = self.model[-1]
        for mi, s in zip(det.m, strides):
            b = mi.bias.view(det.na, -1)
            b[:, 4] += math.log(8 / (640 / s) ** 2)
            b[:, 5:5 + det.nc] += math.log(0.6 / (det.nc - 0.99))

    # -- properties ------------------------------------------------------------------------------
    @property
    def detect(self) -> Detect:
        return self.model[-1]

    @property
    def stride(self) -> torch.Tensor:
        return self.model[-1].stride

    @property
    def export(self) -> bool:
        return self.model[-1].export

    @export.setter
    def export(self, value: bool):
        self.model[-1].export = bool(value)

    # -- forward ---------------------------------------------------------------------------------
    def _features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Run every layer but Detect; return Detect's inputs."""
        outs: list = []
        for i, m in enumerate(self.model[:-1]):
            f = self._from[i]
            if f != -1:
                x = outs[f] if isinstance(f, int) else [x if j == -1 else outs[j] for j in f]
            x = m(x)
            outs.append(x if i in self._save else None)
        f = self._from[-1]
        return [x if j == -1 else outs[j] for j in f]

    def forward(self, x: torch.Tensor):
        return self.model[-1](self._features(x))

    # -- fuse --------------------------------------------------------------------------------------
    def fuse(self) -> "DetectionModel":
        """Fold every BatchNorm into its convolution, in place; returns self."""
        for m in self.modules():
            if isinstance(m, common.Conv):
                m.fuse()
        return self

    def extra_repr(self) -> str:
        return f"name={self.cfg['name']}, nc={self.nc}, act={self.act}"


def _names(names, nc: int) -> list[str]:
    if names is None:
        return [f"class{i}" for i in range(nc)]
    if isinstance(names, dict):
        try:
            names = [names[i] for i in range(nc)]
        except KeyError:
            raise UserError(f"class names: a dict must have keys 0..{nc - 1}, got {sorted(names)}") from None
    names = [str(n) for n in names]
    if len(names) != nc:
        raise UserError(f"class names: {len(names)} names given for nc={nc}; give one name per class")
    return names


def build_model(cfg="yolov5s", nc: int | None = None, act: str | None = None, *, names=None, anchors=None,
                depth: float | None = None, width: float | None = None) -> DetectionModel:
    """Build a randomly initialized model.

    ``cfg``: a built-in name (``yolov5n`` ... ``yolov5x6``), a YAML path in the project's format
    (``FILE.yaml`` or ``FILE.yaml:VARIANT``), or a resolved config dict. ``nc`` (default: the
    config's, else 80), ``act`` ("silu" or "relu"; default: the config's, else "silu"), ``anchors`` in pixels (one row of (w, h) pairs
    per level), ``depth``/``width`` multiples override the config.
    """
    resolved = cfgmod.resolve(cfg, nc=nc, act=act, anchors=anchors, depth=depth, width=width)
    return DetectionModel(resolved, names=names)
