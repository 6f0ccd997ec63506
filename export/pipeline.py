"""The one export pipeline: the stages a model goes through on its way to a deployable graph
(load, prune, swap, fine-tune, export, calibrate, quantize per target, evaluate, lint) as plain
functions, and the graphs themselves as data: a :class:`GraphSpec` names the model a graph comes
from, FP32 or the INT8 form of a target, and its input, and :func:`make_graph` makes that graph
from the model's FP32 core (``export_core`` -> MinMax ranges -> ``quantize_core`` ->
``attach_image_input``), with :func:`core_file`, :func:`calibrate`, :func:`graph_file` and
:func:`model_graph` keeping every intermediate file once in a work folder. ``edge-export build``,
``edge-export speed`` (its variants are a table of specs) and ``edge-bench``'s stage tables
(``bench.stages.GraphBuilder``) all make their graphs here; nothing else assembles the chain.
"""

from __future__ import annotations

import logging
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from export import onnx_export as ox
from export import quantize as qz

log = logging.getLogger(__name__)

__all__ = ["TARGETS", "GraphSpec", "load", "he_init", "random_model", "prune", "swap", "finetune", "core_graph",
           "core_file", "export_checked", "op_types", "calibrate", "quantize", "make_graph", "graph_file", "model_graph",
           "evaluate_model", "evaluate_graph", "lint_tensorrt"]

#: what a graph computes in: FP32, or INT8 in the form of one of export.quantize.TARGETS
TARGETS = ("fp32",) + qz.TARGETS


# ---------------------------------------------------------------------------------------------- models
def load(weights, cfg: str | None = None, nc: int | None = None):
    """Stage *load*: a checkpoint (upstream .pt, project checkpoint, or a state_dict with ``cfg``/``nc``)."""
    import models

    return models.load_model(weights, cfg=cfg, nc=nc)


def he_init(model, seed: int) -> None:
    """Overwrite every convolution's weights with He-normal values (fixed ``seed``), in place: random
    weights whose activations stay O(1) through the network, as in a trained one (what the speed
    figures need; latency does not depend on the values)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                fan_in = m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
                m.weight.copy_(torch.randn(m.weight.shape, generator=g) * (2.0 / fan_in) ** 0.5)


def random_model(cfg: str, nc: int, seed: int = 0):
    """Stage *load* without a checkpoint: a SiLU model of ``cfg`` with :func:`he_init` weights, in eval mode."""
    import models

    m = models.build_model(cfg, nc=nc, act="silu")
    he_init(m, seed)
    return m.eval()


def prune(model, *, size: float | None = None, macs: float | None = None, round_to: int = 32, importance: str = "l2",
          progress: bool = True):
    """Stage *prune*: ``export.prune.prune_to_target`` (the model is unchanged; the result's
    ``.model`` is the pruned copy, ``.as_dict()`` what the bundles and tables record)."""
    from export.prune import prune_to_target

    return prune_to_target(model, size=size, macs=macs, round_to=round_to, importance=importance, progress=progress)


def swap(model):
    """Stage *swap*: SiLU -> ReLU (``export.activation.swap_to_relu``) on a copy; returns (model, modules swapped)."""
    from export.activation import swap_to_relu

    return swap_to_relu(model)


RECOVERY_LR0 = 0.002  # SGD; the demo model's continued training at this rate rose steadily (docs/export.md)


def recovery_recipe(epochs: int, batch: int, lr0: float | None = None) -> dict:
    """The recovery fine-tune's schedule, for a model that is already trained: SGD at ``lr0``
    (default :data:`RECOVERY_LR0`), a cosine decay to 1 % of it over the fine-tune, a linear warm-up
    of a quarter of the epochs (at most one) from zero for every parameter group (no high bias rate:
    that is for a network starting from scratch), and no gradient accumulation (nominal batch =
    ``batch``: a short fine-tune keeps all its optimizer steps). Until 2026-12-25 the fine-tunes
    ran models' training defaults, whose 3-epoch warm-up outlasted a 2-epoch fine-tune: the rate
    was still rising when it ended and the first epoch was the better one (docs/export.md).
    Returns ``{"lr0", "schedule", "hyp"}`` (``hyp``: :class:`models.recipe.Hyp`)."""
    from models.recipe import Hyp

    hyp = Hyp(warmup_epochs=min(1.0, epochs / 4.0), warmup_bias_lr=0.0, nbs=int(batch))
    return {"lr0": float(RECOVERY_LR0 if lr0 is None else lr0), "schedule": "cosine", "hyp": hyp}


def recipe_record(recipe: dict) -> dict:
    """A :func:`recovery_recipe` as plain values (provenance, stage rows)."""
    h = recipe["hyp"]
    return {"optimizer": "sgd", "lr0": recipe["lr0"], "schedule": recipe["schedule"], "lrf": h.lrf,
            "warmup_epochs": h.warmup_epochs, "warmup_bias_lr": h.warmup_bias_lr, "nbs": h.nbs}


def finetune(model, data, *, imgsz, epochs: int, work: Path, tag: str, batch: int = 8, crop=None, workers: int = 2,
             seed: int = 0, val_images: int | None = None, lr0: float | None = None, teacher=None,
             distill_weight: float = 1.0, progress: bool = True, device: str = "auto", amp: str = "auto",
             record: dict | None = None):
    """Stage *fine-tune*: a recovery fine-tune (``models.train.train``) of ``model`` on ``data``'s
    train split, from its current weights, in ``work/finetune-<tag>``, on ``device``
    (``auto|cpu|cuda|cuda:N``) with mixed precision ``amp`` (``auto|off|fp16|bf16``); with
    ``teacher`` the teacher's head outputs are soft targets too (``models.distill``). Returns the
    trained model (the best EMA epoch's); ``record``, when given, gets what the run did: ``epochs``
    (per epoch: its val mAP50 and mAP50-95, the losses), ``best_epoch``, ``distill``, ``recipe``.
    The schedule is :func:`recovery_recipe`'s (``lr0`` overrides its rate)."""
    from models.train import train

    for p in model.parameters():  # a model that came out of an EMA has requires_grad off
        p.requires_grad_(True)
    recipe = recovery_recipe(epochs, batch, lr0)
    kw = dict(recipe)
    if teacher is not None:
        kw.update(teacher=teacher, distill_weight=distill_weight)
    res = train(model, data, imgsz=tuple(imgsz), epochs=epochs, out=Path(work) / f"finetune-{tag}", batch=batch,
                crop=tuple(crop) if crop else None, workers=workers, seed=seed,
                final_eval=False, val_images=val_images, progress=progress, device=device, amp=amp,
                provenance={"stage": f"edge-export recovery fine-tune after {tag}"}, **kw)
    if record is not None:
        keys = ("epoch", "val_map50", "val_map50_95", "train_loss", "train_distill")
        record.update(epochs=[{k: h[k] for k in keys if k in h} for h in res.history], best_epoch=int(res.best_epoch),
                      distill=teacher is not None, val_images=val_images, recipe=recipe_record(recipe))
    return res.model


# ---------------------------------------------------------------------------------------------- graphs
@dataclass(frozen=True)
class GraphSpec:
    """Which graph, as data.

    ``model``: the key of the model it comes from in the caller's set (``edge-export speed``:
    silu, relu, pruned; ``bench.stages``: base, pruned, relu). ``target``: ``fp32`` (the FP32 core
    graph) or an INT8 target of :data:`export.quantize.TARGETS`; ``cpu_form``: the ``cpu`` target's
    INT8 form (:data:`export.quantize.CPU_FORMS`); ``per_channel``: the ``cpu`` target's weight
    scales per output channel (else per tensor); ``precision``: the layers kept in higher precision
    (None: ``Precision()``'s defaults). ``image_input``: the graph takes uint8 NHWC frames
    (``attach_image_input``); ``channels``: the channel order the core was exported for (``bgr``
    folds the swap into the first convolution), part of the core, not of what is done to it.
    """

    model: str
    target: str = "fp32"
    cpu_form: str = "u8s8"
    image_input: bool = False
    per_channel: bool = True
    precision: qz.Precision | None = field(default=None, hash=False)
    channels: str = "rgb"

    def __post_init__(self):
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {', '.join(TARGETS)}, got {self.target!r}")
        if self.cpu_form not in qz.CPU_FORMS:
            raise ValueError(f"cpu_form must be one of {', '.join(qz.CPU_FORMS)}, got {self.cpu_form!r}")
        if self.channels not in ("rgb", "bgr"):
            raise ValueError(f"channels must be 'rgb' or 'bgr', got {self.channels!r}")

    @property
    def int8(self) -> bool:
        return self.target != "fp32"

    @property
    def fold_first_q(self) -> bool:
        """The image input replaces the graph's first QuantizeLinear/DequantizeLinear pair: the ``cpu``
        forms with uint8 activations (a uint8 image at scale 1/255 is its own quantized value); S8S8
        and the ``tensorrt`` form quantize to int8, so the image is cast, scaled and quantized."""
        return self.image_input and self.target == "cpu" and self.cpu_form != "s8s8"

    @property
    def input_format(self) -> str:
        return "uint8_nhwc" if self.image_input else "float32_nchw"


def _value(x):
    """``x``, or what ``x()`` returns where the caller passed a function (made only when needed)."""
    return x() if callable(x) else x


@contextmanager
def _timing(timings: dict | None, path):
    """Record in ``timings[path.name]`` the seconds the block took, less what inputs it made
    recorded there themselves (each file's own cost)."""
    if timings is None:
        yield
        return
    t0, inner0 = time.perf_counter(), sum(timings.values())
    yield
    inner = sum(timings.values()) - inner0
    timings[Path(path).name] = time.perf_counter() - t0 - inner


def core_graph(model, imgsz, *, batch: int = 1, channels: str = "rgb", opset: int = ox.DEFAULT_OPSET):
    """Stage *export*: the FP32 core graph (an ``onnx.ModelProto``) of ``model``: fused, float32 NCHW
    input (``batch``, 3, H, W) at ``imgsz`` (W, H), ``channels`` folded into the first convolution,
    the decoded output; ``export.onnx_export.export_core``, the one exporter."""
    return ox.export_core(ox.prepare_for_export(model, channels), imgsz, opset=opset, batch=batch)


def core_file(model, path, imgsz, *, batch: int = 1, channels: str = "rgb", opset: int = ox.DEFAULT_OPSET,
              timings: dict | None = None) -> Path:
    """:func:`core_graph` at ``path``, exported only when the file is absent (written atomically)."""
    path = Path(path)
    if not path.exists():
        with _timing(timings, path):
            ox.save_onnx(core_graph(model, imgsz, batch=batch, channels=channels, opset=opset), path)
    return path


def export_checked(model, path, imgsz, *, core_path, image_input: bool = False, channels: str = "rgb",
                   opset: int = ox.DEFAULT_OPSET) -> dict:
    """Stage *export* of a deliverable: the FP32 graph at ``path`` with the bundle's metadata, fully
    checked and compared with torch (``export.onnx_export.export_fp32``), and its core (float input,
    the same metadata) at ``core_path``, from which its INT8 graphs are made. Returns export_fp32's dict."""
    e = ox.export_fp32(model, path, imgsz, image_input=image_input, channels=channels, opset=opset)
    ox.save_onnx(e["core"], core_path)
    return e


def op_types(act: str) -> list[str]:
    """The operators calibrated and quantized in a model with activation ``act``."""
    return qz.OP_TYPES if act == "relu" else qz.OP_TYPES_SILU


def calibrate(core, frames, path, *, channels: str = "rgb", act: str = "relu", timings: dict | None = None,
              method: str = "minmax") -> Path:
    """Stage *calibrate*: the ranges of the FP32 core graph at ``core`` over ``frames``
    (letterboxed uint8 BGR, (K, H, W, 3)) by the calibrator ``method`` (MinMax by default, or one
    of ``export.quantize.CALIBRATORS``: ``export.quantize.calibration_cache``), written to ``path``
    (onnxruntime's range cache, which records the method) only when it is absent, atomically.
    ``core`` and ``frames`` may be functions that return them (called only when the ranges are
    made). Graphs that differ only in their batch share ranges (the tensor names are the same);
    ranges of different methods need different paths."""
    from export.calibration import CalibrationReader

    path = Path(path)
    if not path.exists():
        with _timing(timings, path):
            core_path = _value(core)
            reader = CalibrationReader(_value(frames), input_format="float32_nchw", channels=channels)
            tmp = path.with_name(path.name + ".tmp")
            qz.calibration_cache(core_path, reader, tmp, op_types(act), method=method)
            os.replace(tmp, path)
    return path


def quantize(spec: GraphSpec, core, ranges, *, act: str = "relu", nodes_to_quantize=None):
    """Stage *quantize*: the INT8 graph (float input) of ``spec``'s target and form from the FP32
    core at ``core`` and its ``ranges`` (``export.quantize.quantize_core``; only the settings that
    differ from its defaults are passed). ``nodes_to_quantize``: only these nodes (the sensitivity
    screen's one layer alone quantized)."""
    if not spec.int8:
        raise ValueError(f"{spec} is an FP32 graph: nothing to quantize")
    kw = {}
    if nodes_to_quantize is not None:
        kw["nodes_to_quantize"] = list(nodes_to_quantize)
    if op_types(act) != qz.OP_TYPES:
        kw["op_types"] = op_types(act)
    if spec.target == "cpu":
        kw["form"] = spec.cpu_form
        if not spec.per_channel:
            kw["per_channel_cpu"] = False
    return qz.quantize_core(core, None, spec.target, ranges, spec.precision or qz.Precision(), **kw)


def make_graph(spec: GraphSpec, core, ranges=None, *, act: str = "relu", quantized=None, timings: dict | None = None):
    """The ONNX graph (``onnx.ModelProto``) of ``spec``, from the FP32 core graph at ``core``.

    FP32: the core itself; INT8: :func:`quantize` with the ``ranges`` (:func:`calibrate`) for the
    spec's target and form. Then, where the spec asks, the uint8 image input
    (``attach_image_input``, the first Q/DQ pair folded where :attr:`GraphSpec.fold_first_q`).
    ``core`` and ``ranges`` may be functions that return the paths (called only when needed);
    ``act``: the model's activation (which operators are quantized). ``quantized``: where the
    float-input INT8 graph is kept, reused when present and written when made (an image-input
    graph and its float-input twin share it).
    """
    import onnx

    if spec.int8:
        q = Path(quantized) if quantized is not None else None
        if q is not None and q.exists():
            proto = onnx.load(str(q))
        else:
            if ranges is None:
                raise ValueError(f"{spec}: an INT8 graph needs calibration ranges")
            if q is None:
                proto = quantize(spec, _value(core), _value(ranges), act=act)
            else:
                with _timing(timings, q):
                    proto = quantize(spec, _value(core), _value(ranges), act=act)
                    ox.save_onnx(proto, q)
    else:
        proto = onnx.load(str(_value(core)))
    if spec.image_input:
        proto = ox.attach_image_input(proto, fold_first_q=spec.fold_first_q)
    return proto


def graph_file(spec: GraphSpec, path, core, ranges=None, *, act: str = "relu", quantized=None,
               timings: dict | None = None) -> Path:
    """:func:`make_graph`'s graph at ``path``, made only when the file is absent (written
    atomically: an interrupted build never leaves a file a reused work folder would trust)."""
    path = Path(path)
    if not path.exists():
        with _timing(timings, path):
            proto = make_graph(spec, core, ranges, act=act, quantized=quantized, timings=timings)
            ox.save_onnx(proto, path)
    return path


def model_graph(spec: GraphSpec, model, imgsz, work, *, frames=None, path=None, batch: int = 1,
                timings: dict | None = None) -> Path:
    """The graph of ``spec`` made from ``model`` in the folder ``work`` (made if absent), every
    step once: the core (``<model>-<W>x<H>-b<batch>[-bgr]-core.onnx``), for INT8 the ranges of the
    batch-1 core over ``frames`` (``<model>-<W>x<H>[-bgr]-ranges.json``), then the graph at
    ``path`` (default ``<model>-<W>x<H>-b<batch>[-bgr]-<target>[-<form>][-pt][-<precision>][-img].onnx``;
    an FP32 spec without image input is the core file itself unless ``path`` is given)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    w, h = int(imgsz[0]), int(imgsz[1])
    act = str(getattr(model, "act", "relu"))
    bgr = "-bgr" if spec.channels == "bgr" else ""

    def core(b: int) -> Path:
        return core_file(model, work / f"{spec.model}-{w}x{h}-b{b}{bgr}-core.onnx", (w, h), batch=b, channels=spec.channels,
                         timings=timings)

    ranges = None
    if spec.int8:
        if frames is None:
            raise ValueError(f"{spec}: an INT8 graph needs calibration frames")
        ranges = lambda: calibrate(lambda: core(1), frames, work / f"{spec.model}-{w}x{h}{bgr}-ranges.json",  # noqa: E731
                                   channels=spec.channels, act=act, timings=timings)
    if path is None:
        if not spec.int8 and not spec.image_input:
            return core(batch)
        what = spec.target + (f"-{spec.cpu_form}" if spec.target == "cpu" else "") + ("" if spec.per_channel else "-pt")
        if spec.precision is not None:
            what += f"-{spec.precision.tag()}"
        path = work / f"{spec.model}-{w}x{h}-b{batch}{bgr}-{what}{'-img' if spec.image_input else ''}.onnx"
    return graph_file(spec, path, lambda: core(batch), ranges, act=act, timings=timings)


# ---------------------------------------------------------------------------------------------- checks
def evaluate_model(model, data, imgsz, *, workers: int = 2, max_images: int | None = None, progress: bool = False,
                   device: str = "auto", split: str = "val"):
    """Stage *evaluate* of a torch model: COCO mAP on ``data``'s ``split`` (val) at ``imgsz`` on ``device``
    (``models.evaluate``, which moves the model back afterwards; no per-class thresholds)."""
    from models.evaluate import evaluate

    return evaluate(model, data, split=split, imgsz=tuple(imgsz), batch=4, workers=workers, thresholds=False,
                    progress=progress, max_images=max_images, device=device)


def evaluate_graph(path, data, imgsz, *, input_format: str, channels: str, names, threads: int = 2, workers: int = 2,
                   max_images: int | None = None, progress: bool = False, optimization: str = "all", split: str = "val",
                   thresholds: bool = True):
    """Stage *evaluate* of an ONNX graph: mAP and (``thresholds``) per-class thresholds on ``data``'s
    ``split`` (val), the frames letterboxed as the robot does. ``optimization="disable"`` evaluates
    Q/DQ as float arithmetic: what the graph computes on a CPU where its form is exact."""
    from export.report import onnx_predictor
    from models.evaluate import evaluate

    pred = onnx_predictor(path, input_format, channels, threads=threads, optimization=optimization)
    return evaluate(pred, data, split=split, imgsz=tuple(imgsz), batch=4, workers=workers, thresholds=thresholds,
                    input_format="uint8_nhwc_bgr", progress=progress, max_images=max_images, names=names)


def lint_tensorrt(proto, trt_version: str) -> dict:
    """Stage *lint*: the ``tensorrt`` graph against TensorRT's rules (``export.lint``). Our own
    output must pass our own lint, so a violation is a bug (AssertionError), not a user error.
    Returns the bundle's lint record."""
    from export.lint import lint_model

    problems = lint_model(proto, trt_version=trt_version)
    if problems:
        raise AssertionError("the tensorrt graph fails lint: " + "; ".join(map(str, problems[:5])))
    return {"trt_version": trt_version, "violations": 0}
