"""The building blocks of the YOLOv5 v6+/v7.0 family: Conv, Bottleneck, C3, SPPF, Concat, Upsample.

Attribute names (``conv``, ``bn``, ``cv1``, ``cv2``, ``cv3``, ``m``) are upstream's, so parameter
and buffer names of a model built from these blocks equal upstream's and an upstream
``state_dict`` loads with ``strict=True``.

The activation is chosen per model instance: every block takes ``act`` (a name, see
:data:`ACTIVATIONS`) and passes it down to the convolutions it creates. There is no class-level
or module-level default to change.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

# Upstream training's BatchNorm settings (set by its initialize_weights()).
BN_EPS = 1e-3
BN_MOMENTUM = 0.03

#: Activation names accepted everywhere (``act=``) and the module each one builds.
ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU}


def make_activation(act: str) -> nn.Module:
    """A fresh activation module for the name ``act`` ("silu" or "relu")."""
    try:
        return ACTIVATIONS[act]()
    except KeyError:
        raise ValueError(f"unknown activation {act!r}; known: {', '.join(ACTIVATIONS)}") from None


def autopad(k: int, p: int | None = None) -> int:
    """'Same' padding for an odd kernel: ``k // 2`` unless given."""
    return k // 2 if p is None else p


class Conv(nn.Module):
    """Conv2d (no bias) + BatchNorm2d (eps 1e-3, momentum 0.03) + activation.

    After :meth:`fuse` the BatchNorm is folded into the convolution (which then has a bias) and
    ``bn`` is ``None``.
    """

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, p: int | None = None, g: int = 1, *, act: str = "silu"):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, autopad(k, p), groups=g, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.act = make_activation(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return self.act(x)

    @torch.no_grad()
    def fuse(self) -> "Conv":
        """Fold the BatchNorm into the convolution, in place (computed in float64)."""
        if self.bn is None:
            return self
        conv, bn = self.conv, self.bn
        w = conv.weight.double()
        scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
        bias = bn.bias.double() - bn.running_mean.double() * scale
        if conv.bias is not None:
            bias = bias + conv.bias.double() * scale
        fused = nn.Conv2d(
            conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
            dilation=conv.dilation, groups=conv.groups, bias=True,
        ).to(device=w.device, dtype=conv.weight.dtype)
        fused.weight.copy_((w * scale.view(-1, 1, 1, 1)).to(conv.weight.dtype))
        fused.bias.copy_(bias.to(conv.weight.dtype))
        fused.train(conv.training)
        self.conv = fused
        self.bn = None
        return self


class Bottleneck(nn.Module):
    """1x1 Conv to ``c2 * e`` channels, 3x3 Conv back to ``c2``; residual when ``shortcut`` and c1 == c2."""

    def __init__(self, c1: int, c2: int, shortcut: bool = True, e: float = 0.5, *, act: str = "silu"):
        super().__init__()
        c_ = int(c2 * e)
        self.cv1 = Conv(c1, c_, 1, 1, act=act)
        self.cv2 = Conv(c_, c2, 3, 1, act=act)
        self.add = bool(shortcut and c1 == c2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C3(nn.Module):
    """CSP bottleneck with 3 convolutions: cv3(cat(m(cv1(x)), cv2(x)))."""

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = True, e: float = 0.5, *, act: str = "silu"):
        super().__init__()
        c_ = int(c2 * e)
        self.cv1 = Conv(c1, c_, 1, 1, act=act)
        self.cv2 = Conv(c1, c_, 1, 1, act=act)
        self.cv3 = Conv(2 * c_, c2, 1, 1, act=act)
        self.m = nn.Sequential(*(Bottleneck(c_, c_, shortcut, e=1.0, act=act) for _ in range(n)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cv3(torch.cat((self.m(self.cv1(x)), self.cv2(x)), 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: one k x k max-pool (stride 1) applied three times in a row."""

    def __init__(self, c1: int, c2: int, k: int = 5, *, act: str = "silu"):
        super().__init__()
        c_ = c1 // 2
        self.cv1 = Conv(c1, c_, 1, 1, act=act)
        self.cv2 = Conv(c_ * 4, c2, 1, 1, act=act)
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.cv1(x)
        y1 = self.m(x)
        y2 = self.m(y1)
        return self.cv2(torch.cat((x, y1, y2, self.m(y2)), 1))


class Concat(nn.Module):
    """Concatenate a list of tensors along ``dim``."""

    def __init__(self, dim: int = 1):
        super().__init__()
        self.d = dim

    def forward(self, x: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(x, self.d)


class Upsample(nn.Module):
    """Nearest-neighbour upsampling by an integer factor (no parameters)."""

    def __init__(self, scale: int = 2, mode: str = "nearest"):
        super().__init__()
        self.scale = int(scale)
        self.mode = mode

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=float(self.scale), mode=self.mode)

    def extra_repr(self) -> str:
        return f"scale={self.scale}, mode={self.mode!r}"
