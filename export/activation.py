"""SiLU -> ReLU everywhere an activation lives.

models/ builds its activation per instance (``Conv.act`` is a module made from the model's
``act``), so the swap replaces modules, never a global. ReLU matters for INT8: SiLU's negative
lobe (down to -0.28) and its sigmoid cost precision and time in integer kernels, while ReLU folds
into the convolution (QLinearConv on CPUs, Conv+ReLU fusion in TensorRT).
"""

from __future__ import annotations

import copy

SWAPPABLE = ("SiLU", "Hardswish", "Mish", "GELU")  # activation modules replaced by ReLU


def count_activations(model) -> dict[str, int]:
    """``{module class name: count}`` over every activation-like module of ``model``."""
    from torch import nn

    kinds = (nn.SiLU, nn.ReLU, nn.Hardswish, nn.Mish, nn.GELU, nn.LeakyReLU, nn.Sigmoid, nn.Tanh)
    out: dict[str, int] = {}
    for m in model.modules():
        if isinstance(m, kinds):
            out[type(m).__name__] = out.get(type(m).__name__, 0) + 1
    return out


def swap_to_relu(model, inplace: bool = False):
    """Replace every SiLU (and other smooth activation) module with ``nn.ReLU``.

    Returns ``(model, n_replaced)``; the model is a deep copy unless ``inplace``. ``model.act`` and
    ``model.cfg["act"]`` become "relu" so that checkpoints rebuild the swapped model.
    """
    from torch import nn

    m = model if inplace else copy.deepcopy(model)
    n = 0
    for parent in list(m.modules()):
        for name, child in list(parent.named_children()):
            if type(child).__name__ in SWAPPABLE and isinstance(child, nn.Module):
                setattr(parent, name, nn.ReLU())
                n += 1
    if hasattr(m, "act"):
        m.act = "relu"
    cfg = getattr(m, "cfg", None)
    if isinstance(cfg, dict):
        cfg = dict(cfg)
        cfg["act"] = "relu"
        m.cfg = cfg
    left = {k: v for k, v in count_activations(m).items() if k in SWAPPABLE}
    if left:  # a module we could not reach (not a child attribute): a bug
        raise AssertionError(f"activations left after the swap: {left}")
    return m, n
