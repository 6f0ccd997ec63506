"""``edge-models info``: parameters, MACs at an input size, and the per-layer table.

MACs are multiply-accumulates of the convolutions (every ``nn.Conv2d``, Detect's included),
counted by forward hooks from the actual output shapes at the given input: for each convolution
``H_out * W_out * C_out * (C_in / groups) * k_h * k_w``. BatchNorm, activations, pooling,
upsampling, concatenation and the decode are not counted. Reported as GMACs (1e9 MACs); a
"GFLOPs" figure, as upstream prints, is about twice that.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import torch
from torch import nn

from earlap.errors import UserError


@dataclasses.dataclass
class LayerRow:
    index: int
    from_: str
    repeats: int
    module: str
    args: str
    params: int
    macs: int
    out_shape: tuple


@dataclasses.dataclass
class ModelInfo:
    name: str
    nc: int
    act: str
    imgsz: tuple[int, int]  # (W, H)
    params: int
    macs: int
    outputs: tuple  # decoded output shape
    rows: list[LayerRow]

    @property
    def gmacs(self) -> float:
        return self.macs / 1e9


def count_macs(model: nn.Module, x: torch.Tensor) -> tuple[int, dict[nn.Module, int]]:
    """Convolution MACs for one forward of ``x`` (per batch item), total and per Conv2d module."""
    per: dict[nn.Module, int] = {}

    def hook(mod, inp, out):
        kh, kw = mod.kernel_size
        per[mod] = per.get(mod, 0) + out[0].numel() * (mod.in_channels // mod.groups) * kh * kw

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
    try:
        with torch.no_grad():
            model(x)
    finally:
        for h in handles:
            h.remove()
    return sum(per.values()), per


def model_info(model, imgsz: tuple[int, int]) -> ModelInfo:
    """Measure ``model`` (a DetectionModel) at input ``imgsz`` = (W, H); the model is left as it was."""
    w, h = int(imgsz[0]), int(imgsz[1])
    smax = int(model.stride.max().item())
    if w <= 0 or h <= 0 or w % smax or h % smax:
        raise UserError(f"--imgsz {w} {h}: width and height must be positive multiples of {smax} (the model's largest stride)")
    was_training, was_export = model.training, model.export
    model.eval()
    model.export = False
    shapes: dict[int, tuple] = {}
    hooks = []
    for i, layer in enumerate(model.model):
        def rec(mod, inp, out, i=i):
            if isinstance(out, tuple):  # Detect in eval mode: (decoded, raw)
                out = out[0]
            shapes[i] = tuple(out.shape[1:]) if isinstance(out, torch.Tensor) else tuple(tuple(o.shape[1:]) for o in out)
        hooks.append(layer.register_forward_hook(rec))
    dtype = next(model.parameters()).dtype
    try:
        x = torch.zeros(1, model.cfg["ch"], h, w, dtype=dtype)
        total, per = count_macs(model, x)
    finally:
        for hk in hooks:
            hk.remove()
        model.train(was_training)
        model.export = was_export
    rows = []
    for spec, layer in zip(model.layers, model.model):
        macs = sum(per.get(m, 0) for m in layer.modules())
        f = spec.from_
        rows.append(LayerRow(spec.index, str(list(f)) if isinstance(f, tuple) else str(f), spec.repeats, spec.module,
                             spec.args_text(), sum(p.numel() for p in layer.parameters()), macs, shapes.get(spec.index, ())))
    return ModelInfo(model.cfg["name"], model.nc, model.act, (w, h), sum(p.numel() for p in model.parameters()),
                     total, shapes.get(len(rows) - 1, ()), rows)


def format_info(info: ModelInfo) -> str:
    head = ["#", "from", "n", "module", "params", "GMACs", "output", "args"]
    body = [[str(r.index), r.from_, str(r.repeats), r.module, f"{r.params:,}", f"{r.macs / 1e9:.3f}",
             "x".join(map(str, r.out_shape)), r.args] for r in info.rows]
    widths = [max(len(row[j]) for row in [head] + body) for j in range(len(head) - 1)]
    lines = [
        f"{info.name}: nc={info.nc}, act={info.act}, input {info.imgsz[0]}x{info.imgsz[1]} (W x H)",
        f"parameters: {info.params:,}",
        f"GMACs: {info.gmacs:.3f} (convolution multiply-accumulates at this input; GFLOPs ~ 2x)",
        f"decoded output: (1, {', '.join(map(str, info.outputs))})",
        "",
    ]
    for row in [head] + body:
        lines.append("  ".join(c.rjust(widths[j]) if j in (0, 2, 4, 5) else c.ljust(widths[j]) for j, c in enumerate(row[:-1])) + "  " + row[-1])
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cfg", help="config name (yolov5n ... yolov5x6) or a YAML file in the project's format; "
                                 "with --weights: only for a bare state_dict")
    p.add_argument("--nc", type=int, help="number of classes (default 80; with --weights: the checkpoint's)")
    p.add_argument("--imgsz", type=int, nargs=2, metavar=("W", "H"), default=[640, 640],
                   help="input width and height in pixels (multiples of the largest stride; default 640 640)")
    p.add_argument("--weights", help="a checkpoint: upstream .pt, project checkpoint or state_dict (with --cfg, --nc)")
    p.add_argument("--act", choices=["silu", "relu"], help="activation for a model built from --cfg (default silu)")
    p.add_argument("--json", metavar="OUT", help="also write the numbers and the table as JSON to OUT")


def run(args) -> int:
    import models
    from models.checkpoint import atomic_write_text

    if args.weights:
        if args.act:
            raise UserError("--act applies to a model built from --cfg; a checkpoint keeps its own activation")
        model = models.load_model(args.weights, cfg=args.cfg, nc=args.nc)
    elif args.cfg:
        model = models.build_model(args.cfg, nc=args.nc, act=args.act)
    else:
        raise UserError("give --cfg NAME (one of: " + ", ".join(models.known_names()) + ") or --weights PT")
    info = model_info(model, tuple(args.imgsz))
    print(format_info(info))
    if args.json:
        data = dataclasses.asdict(info)
        data["gmacs"] = info.gmacs
        atomic_write_text(args.json, json.dumps(data, indent=1) + "\n")
    return 0
