"""The library's options for ``export.build.build`` (:class:`BuildOptions`), validated before any
work, and errors that name an option (:class:`OptionError`) so the command line can name its flag.

The CLI (``edge-export build``) only maps flags onto these fields (:func:`options_from_args`) and
an :class:`~earlap.errors.OptionError` onto the flags' spelling (:func:`for_cli`); a library caller
builds ``BuildOptions(...)`` directly and sees the field names.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from earlap.errors import OptionError, UserError

__all__ = ["BuildOptions", "for_cli", "options_from_args"]

DEFAULT_IMGSZ = (1280, 768)


def _csv(v):
    return [t.strip() for t in v.split(",") if t.strip()] if isinstance(v, str) else list(v)


class BuildOptions(BaseModel):
    """What ``edge-export build`` does besides loading WEIGHTS and writing OUT (docs/export.md has
    each option's meaning; the CLI flag of ``prune_size`` is ``--prune-size``, and so on)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cfg: str | None = None
    nc: int | None = None
    imgsz: tuple[int, int] = DEFAULT_IMGSZ
    ladder: list[tuple[int, int]] = []
    graph_batch: list[int] = []
    prune_size: float | None = None
    prune_macs: float | None = None
    round_to: int = 32
    importance: Literal["l2", "bn"] = "l2"
    relu: bool = False
    data: str | None = None
    epochs: int = 0
    batch: int = 8
    crop: tuple[int, int] | None = None
    lr0: float | None = None
    distill: bool = True
    distill_weight: float = 1.0
    workers: int = 2
    device: str = "auto"
    amp: Literal["auto", "off", "fp16", "bf16"] = "auto"
    val_images: int | None = None
    report_split: str = "auto"
    report_images: int | None = None
    max_drop: float | None = None
    int8: bool = False
    calib: str | None = None
    calib_images: int = 64
    calibrate: str = "minmax"
    targets: list[str] = ["cpu", "tensorrt"]
    int8_first_conv: Literal["auto", "int8", "fp32"] = "auto"
    int8_detect: Literal["auto", "int8", "int8-float-out", "fp32"] = "auto"
    int8_tolerance: float = 0.5
    fp32_layers: str | None = None
    cpu_per_tensor: bool = False
    cpu_forms: list[str] = ["u8s8", "u8s8_rr"]
    image_input: bool = False
    channels: Literal["rgb", "bgr"] = "rgb"
    opset: int = 17
    trt_version: Literal["8.5", "10"] = "8.5"
    workspace_mib: int = 2048
    dla_core: int | None = None
    gpu_fallback: bool = True
    latency_runs: int = 10
    threads: int = 2
    save_checkpoint: bool = False
    seed: int = 0

    @field_validator("ladder", mode="before")
    @classmethod
    def _ladder(cls, v):
        out = []
        for item in _csv(v):
            if isinstance(item, str):
                try:
                    item = tuple(int(x) for x in item.lower().split("x"))
                except ValueError:
                    raise OptionError("{ladder} {text!r}: {item!r} is not WxH (e.g. 640x384)", "ladder", text=v, item=item) from None
            out.append(tuple(item))
        return out

    @field_validator("graph_batch", mode="before")
    @classmethod
    def _graph_batch(cls, v):
        out = []
        for item in _csv(v):
            try:
                n = int(item)
            except (TypeError, ValueError):
                raise OptionError("{graph_batch} {text!r}: {item!r} is not a whole number (e.g. 5)", "graph_batch",
                                  text=v, item=item) from None
            if n < 2:
                raise OptionError("{graph_batch} {text!r}: {n} must be >= 2 (the batch-1 graphs are always written)",
                                  "graph_batch", text=v, n=n)
            if n not in out:
                out.append(n)
        return out

    @field_validator("dla_core", mode="before")
    @classmethod
    def _dla_core(cls, v):
        if v is None:
            return None
        n = None
        if isinstance(v, int) and not isinstance(v, bool):
            n = v
        elif isinstance(v, str):
            try:
                n = int(v.strip())
            except ValueError:
                pass
        if n is None:
            raise OptionError("{dla_core} {text!r}: not a whole number (a DLA core index: 0 or 1 on AGX Xavier and AGX Orin)",
                              "dla_core", text=v)
        if n < 0:
            raise OptionError("{dla_core} {n}: a DLA core index, must be >= 0 (0 or 1 on AGX Xavier and AGX Orin)", "dla_core", n=n)
        return n

    @field_validator("calibrate", mode="before")
    @classmethod
    def _calibrate(cls, v):
        from export.quantize import parse_calibrator

        try:
            return parse_calibrator(v)
        except ValueError as exc:
            raise OptionError("{calibrate} {text!r}: {why}", "calibrate", text=v, why=exc) from None

    @field_validator("fp32_layers", mode="before")
    @classmethod
    def _fp32_layers(cls, v):
        from export.sensitivity import parse_fp32_layers

        try:
            parsed = parse_fp32_layers(v)
        except ValueError as exc:
            raise OptionError("{fp32_layers} {why}", "fp32_layers", why=exc) from None
        if parsed is None:
            return None
        return f"auto:{parsed:g}" if isinstance(parsed, float) else ",".join(parsed)

    @property
    def fp32_auto(self) -> float | None:
        """``--fp32-layers auto:POINTS``: POINTS; else None."""
        from export.sensitivity import parse_fp32_layers

        v = parse_fp32_layers(self.fp32_layers)
        return v if isinstance(v, float) else None

    @property
    def fp32_names(self) -> tuple[str, ...]:
        """``--fp32-layers NAME,...``: the names; else ()."""
        from export.sensitivity import parse_fp32_layers

        v = parse_fp32_layers(self.fp32_layers)
        return tuple(v) if isinstance(v, list) else ()

    @field_validator("targets", "cpu_forms", mode="before")
    @classmethod
    def _lists(cls, v):
        return list(dict.fromkeys(_csv(v)))

    @model_validator(mode="after")
    def _check(self):  # every combination that cannot work, before any work
        from edge.isa import INT8_FORMS

        w, h = self.imgsz
        if w <= 0 or h <= 0:
            raise OptionError("{imgsz} {w} {h}: must be positive", "imgsz", w=w, h=h)
        for name in ("prune_size", "prune_macs"):
            v = getattr(self, name)
            if v is not None and not 0.0 < v < 1.0:
                raise OptionError("{%s} {v}: a fraction to remove, must be in (0, 1)" % name, name, v=v)
        if self.prune_size is not None and self.prune_macs is not None:
            raise OptionError("{prune_size} and {prune_macs}: give one pruning target", "prune_size", "prune_macs")
        for name, low in (("round_to", 1), ("epochs", 0), ("calib_images", 1), ("batch", 1), ("workers", 0), ("threads", 1),
                          ("latency_runs", 0), ("workspace_mib", 1)):
            if getattr(self, name) < low:
                raise OptionError("{%s} {v}: must be >= {low}" % name, name, v=getattr(self, name), low=low)
        if self.val_images is not None and self.val_images < 1:
            raise OptionError("{val_images} {v}: must be >= 1", "val_images", v=self.val_images)
        if self.report_images is not None and self.report_images < 1:
            raise OptionError("{report_images} {v}: must be >= 1", "report_images", v=self.report_images)
        if self.report_split in ("train", "val"):
            raise OptionError("{report_split} {v}: the {v} split is used by the build itself (fine-tunes train on train, val "
                              "chooses); report on a split of its own (test), or none", "report_split", v=self.report_split)
        if self.report_split not in ("auto", "none") and not self.data:
            raise OptionError("{report_split} {v} evaluates every stage on a split of the dataset: give {data} DATA.yaml",
                              "report_split", "data", v=self.report_split)
        if self.int8 and not self.calib:
            raise OptionError("{int8} needs calibration images: give {calib} DIR or {calib} DATA.yaml", "int8", "calib")
        if self.calib and not self.int8:
            raise OptionError("{calib} is only used with {int8}; add {int8} or drop {calib}", "calib", "int8")
        if self.calibrate != "minmax" and not self.int8:
            raise OptionError("{calibrate} is only used with {int8}; add {int8} or drop {calibrate}", "calibrate", "int8")
        if self.fp32_layers and not self.int8:
            raise OptionError("{fp32_layers} chooses INT8 layers to keep in float; add {int8}", "fp32_layers", "int8")
        if self.fp32_auto is not None and not self.data:
            raise OptionError("{fp32_layers} {v}: auto measures val mAP50; give {data} DATA.yaml or name the layers",
                              "fp32_layers", "data", v=self.fp32_layers)
        if self.fp32_auto is not None and "cpu" not in self.targets:
            raise OptionError("{fp32_layers} {v}: auto measures the cpu graph; add cpu to {targets} or name the layers",
                              "fp32_layers", "targets", v=self.fp32_layers)
        bad = [t for t in self.targets if t not in ("cpu", "tensorrt")]
        if bad or not self.targets:
            raise OptionError("{targets} {v!r}: give cpu, tensorrt or cpu,tensorrt", "targets", v=",".join(self.targets))
        if self.targets != ["cpu", "tensorrt"] and not self.int8:
            raise OptionError("{targets} selects INT8 graphs; add {int8}", "targets", "int8")
        if not self.distill_weight >= 0:
            raise OptionError("{distill_weight} {v}: must be >= 0", "distill_weight", v=self.distill_weight)
        if self.epochs and not self.data:
            raise OptionError("{epochs} fine-tunes on a dataset: give {data} DATA.yaml", "epochs", "data")
        if self.epochs and self.prune_size is None and self.prune_macs is None and not self.relu:
            raise OptionError("{epochs} fine-tunes after pruning or the ReLU swap: add {prune_size}/{prune_macs} or {relu}",
                              "epochs", "prune_size", "prune_macs", "relu")
        if self.max_drop is not None and not self.data:
            raise OptionError("{max_drop} compares mAP between stages: give {data} DATA.yaml", "max_drop", "data")
        if self.max_drop is not None and self.max_drop < 0:
            raise OptionError("{max_drop} {v}: must be >= 0", "max_drop", v=self.max_drop)
        if not self.gpu_fallback and self.dla_core is None:
            raise OptionError("{gpu_fallback} only applies to a DLA build (every layer then stays on the DLA): add {dla_core} N "
                              "or drop {gpu_fallback}", "gpu_fallback", "dla_core")
        if not self.gpu_fallback and self.int8:  # layers held in FP32 are TensorRT --layerPrecisions; DLA: FP16/INT8 only
            held = [(f, v) for f, v, on in (("int8_first_conv", "fp32", self.int8_first_conv == "fp32"),
                                            ("int8_detect", "fp32", self.int8_detect == "fp32"),
                                            ("fp32_layers", self.fp32_layers, bool(self.fp32_names))) if on]
            if held:
                raise OptionError("{gpu_fallback} with {%s} {v}: layers held in FP32 cannot run on the DLA (FP16/INT8 only) and "
                                  "would fail the engine build; allow GPU fallback or keep those layers in INT8" % held[0][0],
                                  "gpu_fallback", held[0][0], v=held[0][1])
        if self.opset < 17:
            raise OptionError("{opset} {v}: must be >= 17", "opset", v=self.opset)
        bad = [f for f in self.cpu_forms if f not in INT8_FORMS]
        if bad or not self.cpu_forms:
            raise OptionError("{cpu_forms} {v!r}: give INT8 forms from {forms}", "cpu_forms", v=",".join(self.cpu_forms),
                              forms=", ".join(INT8_FORMS))
        seen = set()
        for lw, lh in self.ladder:
            item = f"{lw}x{lh}"
            if lw <= 0 or lh <= 0 or (lw, lh) == (w, h) or (lw, lh) in seen:
                raise OptionError("{ladder}: {item!r} must be a positive size other than {imgsz} and listed once",
                                  "ladder", "imgsz", item=item)
            if lw * lh > w * h:
                raise OptionError("{ladder}: {item!r} is larger than {imgsz} {w} {h}; the ladder goes down", "ladder", "imgsz",
                                  item=item, w=w, h=h)
            seen.add((lw, lh))
        return self


def options_from_args(args) -> BuildOptions:
    """The options of an ``edge-export build`` command line (argparse has typed every value)."""
    fields = BuildOptions.model_fields
    kw = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    try:
        return BuildOptions(**kw)
    except OptionError as exc:
        raise for_cli(exc) from None


def for_cli(exc: OptionError) -> UserError:
    """``exc`` with the options spelled as ``edge-export build``'s flags (the checkpoint is WEIGHTS)."""
    return exc.spelled({"weights": "WEIGHTS", "gpu_fallback": "--no-gpu-fallback"})
