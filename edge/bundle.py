"""The deployment bundle: the one contract between the workstation (export/) and the robot (edge/).

A bundle is a directory::

    DIR/bundle.json          schema-versioned description (this module validates it)
    DIR/*.onnx               the graphs: per input size (a *rung* of the ladder) an fp32 reference,
                             one or more int8 cpu forms and an int8 tensorrt graph
    DIR/tensorrt/...         build script, calibration cache (optional)
    DIR/report.md            what each export stage cost and kept

``bundle.json`` names every file with its sha256; the robot refuses a bundle whose files do not
match, whose schema it does not know, or whose keys are missing. export/ writes bundles with
:func:`write_bundle_json`; edge/ reads them with :func:`load_bundle`.

Schema 2 (this runtime also reads 1): every graph may carry its own input size (``width``,
``height``; a bundle with graphs at several sizes is a *ladder*), the INT8 ``form`` of a cpu graph
and the instruction sets it is right for (``isa``, names from :data:`edge.isa.ISA_NAMES`), the
accuracy measured at export (``accuracy``) and the per-class thresholds fitted for it. A schema-1
cpu graph is labelled on load from its recorded form (U8S8: right for CPUs with VNNI or ARM64).
``selection.max_drop_points`` says how far below its rung's fp32 graph an INT8 graph's recorded
mAP50 may be for the detector to consider it (edge.detector). ``tensorrt.dla`` (optional, null or
absent: the GPU) names the DLA core the Jetson's engines are built for and whether layers the DLA
cannot run may fall back to the GPU; it is read by the engine builders, not by the detector (an
engine carries its device).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from earlap.atomic import atomic_write_text
from earlap.errors import UserError
from edge.isa import INT8_FORMS, ISA_NAMES, form_isa

SCHEMA = "earlap-bundle"
SCHEMA_VERSION = 2
READS = (1, 2)  # schema versions this runtime reads
BUNDLE_FILE = "bundle.json"

InputFormat = Literal["float32_nchw", "uint8_nhwc"]
Precision = Literal["fp32", "fp16", "int8"]
IsaName = Literal[ISA_NAMES]  # type: ignore[valid-type]
Form = Literal[("fp32", "fp16", "trt_s8s8") + INT8_FORMS]  # type: ignore[valid-type]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FileEntry(_Strict):
    file: str  # relative to the bundle directory
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class Accuracy(_Strict):
    """What a graph scored at export (COCO mAP through the robot's post-processing)."""

    split: str  # the dataset split ("val" chooses graphs; "test" is for reporting)
    images: int = Field(ge=1)
    map50: float = Field(ge=0, le=1)
    map50_95: float = Field(ge=0, le=1)
    # how the export host computed it: "fused" (onnxruntime's kernels, exact on that host) or
    # "qdq-reference" (Q/DQ evaluated as float arithmetic, what a host where the form is exact computes)
    evaluated_as: Literal["fused", "qdq-reference"] = "fused"
    # a batch-N graph (edge-export build --graph-batch) is not evaluated again: the key of the
    # batch-1 graph that was, and how far their per-image outputs were apart (relative to magnitude)
    measured_on: str | None = None
    per_image_max_rel_diff: float | None = Field(None, ge=0)


class GraphEntry(FileEntry):
    """One ONNX graph of the bundle."""

    target: Literal["reference", "cpu", "tensorrt"]
    precision: Precision
    input_format: InputFormat
    channels: Literal["rgb", "bgr"] = "rgb"  # channel order the graph's input expects
    input_name: str = "images"
    output_name: str = "output"
    batch: int = Field(1, ge=1)  # static batch of the graph
    quantization: dict[str, Any] = Field(default_factory=dict)  # how it was quantized (for int8)
    fp32_layers: list[str] = Field(default_factory=list)  # layers that stayed in float
    width: int | None = Field(None, gt=0)  # input size of this graph; None: the bundle's input
    height: int | None = Field(None, gt=0)
    form: Form | None = None  # numeric form: fp32, an INT8 cpu form (edge.isa.INT8_FORMS), trt_s8s8
    isa: list[IsaName] = Field(default_factory=list)  # instruction sets this graph is right for; [] any
    accuracy: Accuracy | None = None
    # the same graph on a split of its own (edge-export build --report-split: test), for reporting
    # only: nothing on the robot reads it, the choices above are made on ``accuracy`` (val)
    report: Accuracy | None = None
    thresholds: dict[str, float] = Field(default_factory=dict)  # per-class t_l for this graph; {} the bundle's

    @model_validator(mode="after")
    def _check_size(self):
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height, or neither")
        for name, t in self.thresholds.items():
            if not 0.0 <= t <= 1.0:
                raise ValueError(f"threshold for {name!r} is {t}, must be in [0, 1]")
        return self


class Selection(_Strict):
    """How the detector may choose among a rung's graphs."""

    max_drop_points: float = Field(0.5, ge=0, le=100)  # INT8 mAP50 at most this far (x100) below fp32's


class DlaInfo(_Strict):
    """The DLA core the bundle's TensorRT engines are built for (``edge-export build --dla-core``)."""

    core: int = Field(ge=0)  # trtexec --useDLACore / IBuilderConfig.DLA_core
    gpu_fallback: bool = True  # layers the DLA cannot run go to the GPU (--allowGPUFallback)


class TensorRTInfo(_Strict):
    """How the Jetson builds the bundle's engines (tensorrt/build_engine.sh, edge-export engine)."""

    dla: DlaInfo | None = None  # None: the GPU (also what a bundle without this key means)


class ModelInfo(_Strict):
    cfg: str
    nc: int = Field(ge=1)
    names: list[str]
    strides: list[Annotated[int, Field(gt=0)]]
    anchors_px: list[list[list[float]]]  # (nl, na, 2) anchor sizes in input pixels
    act: Literal["silu", "relu"]
    params: int = Field(ge=0)
    gmacs: float = Field(ge=0)

    @model_validator(mode="after")
    def _check(self):
        if len(self.names) != self.nc:
            raise ValueError(f"names has {len(self.names)} entries but nc is {self.nc}")
        if len(self.anchors_px) != len(self.strides):
            raise ValueError(f"{len(self.anchors_px)} anchor levels but {len(self.strides)} strides")
        return self


class InputInfo(_Strict):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    pad_value: int = 114
    interpolation: Literal["linear"] = "linear"


class NmsInfo(_Strict):
    iou: float = Field(0.45, gt=0, le=1)
    max_det: int = Field(300, ge=1)


class BundleInfo(_Strict):
    schema_: Literal["earlap-bundle"] = Field(SCHEMA, alias="schema")
    schema_version: int
    created_utc: str
    tool_version: str
    model: ModelInfo
    input: InputInfo
    graphs: dict[str, GraphEntry]
    thresholds: dict[str, float]  # f1: per-class confidence thresholds t_l
    nms: NmsInfo = Field(default_factory=NmsInfo)
    selection: Selection = Field(default_factory=Selection)
    tensorrt: TensorRTInfo = Field(default_factory=TensorRTInfo)
    files: dict[str, FileEntry] = Field(default_factory=dict)  # other hashed files (scripts, caches)
    provenance: dict[str, Any] = Field(default_factory=dict)
    stages: list[dict[str, Any]] = Field(default_factory=list)  # one row per export stage

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    @model_validator(mode="after")
    def _check(self):
        if self.schema_version not in READS:
            raise ValueError(f"schema_version {self.schema_version} is not supported (this runtime reads {READS})")
        if not self.graphs:
            raise ValueError("no graphs")
        unknown = sorted(set(self.thresholds) - set(self.model.names))
        if unknown:
            raise ValueError(f"thresholds for unknown classes {unknown}")
        for name, t in self.thresholds.items():
            if not 0.0 <= t <= 1.0:
                raise ValueError(f"threshold for {name!r} is {t}, must be in [0, 1]")
        for key, g in self.graphs.items():
            bad = sorted(set(g.thresholds) - set(self.model.names))
            if bad:
                raise ValueError(f"graphs.{key}.thresholds: unknown classes {bad}")
            w, h = g.width or self.input.width, g.height or self.input.height
            for s in self.model.strides:
                if w % s or h % s:
                    raise ValueError(f"graphs.{key}: input {w}x{h} is not a multiple of stride {s}")
            if g.target == "cpu" and g.precision == "int8" and not g.isa and g.form is None:
                # schema 1: label the graph from the form it recorded (U8S8 before schema 2)
                form = str(g.quantization.get("form", "U8S8")).lower()
                g.form = form if form in INT8_FORMS else "u8s8"
                g.isa = form_isa(g.form)
        return self


class Bundle:
    """A loaded, verified bundle."""

    def __init__(self, root: Path, info: BundleInfo):
        self.root = root
        self.info = info

    @property
    def names(self) -> list[str]:
        return list(self.info.model.names)

    def threshold_array(self, default: float = 0.25):
        """Per-class thresholds t_l as an array indexed by class id."""
        import numpy as np

        return np.array([self.info.thresholds.get(n, default) for n in self.info.model.names], dtype=np.float32)

    def size(self, entry: GraphEntry) -> tuple[int, int]:
        """(width, height) of a graph's input."""
        return (entry.width or self.info.input.width, entry.height or self.info.input.height)

    def rungs(self) -> list[tuple[int, int]]:
        """The input sizes of the ladder, largest first (one entry for a bundle without a ladder)."""
        sizes = {self.size(g) for g in self.info.graphs.values()}
        return sorted(sizes, key=lambda wh: (-wh[0] * wh[1], -wh[0]))

    def graphs_at(self, size: tuple[int, int]) -> dict[str, GraphEntry]:
        return {k: g for k, g in self.info.graphs.items() if self.size(g) == tuple(size)}

    def key_of(self, entry: GraphEntry) -> str:
        return next(k for k, g in self.info.graphs.items() if g is entry)

    def graph(self, target: str = "cpu") -> GraphEntry:
        """The graph for a target: that target's own graph, else the fp32 reference."""
        if target in self.info.graphs:
            return self.info.graphs[target]
        for key, g in self.info.graphs.items():
            if g.target == target:
                return g
        if target == "cpu":  # the reference graph runs on a CPU too, only slower
            for key, g in self.info.graphs.items():
                if g.target == "reference":
                    return g
        raise UserError(
            f"bundle {self.root} has no graph for target {target!r} (it has: {', '.join(self.info.graphs)}); "
            "rebuild it with edge-export build --targets ..."
        )

    def path(self, entry: FileEntry) -> Path:
        return self.root / entry.file


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def file_entry(root: str | os.PathLike, rel: str) -> dict[str, Any]:
    """A ``{file, sha256, bytes}`` record for ``root/rel`` (export uses it to describe what it wrote)."""
    p = Path(root) / rel
    return {"file": rel, "sha256": sha256_file(p), "bytes": p.stat().st_size}


def _format_validation_error(where: Path, exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err.get("loc", ()) if x != "__root__") or "(top level)"
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{where}: key {loc}: {err.get('msg', 'invalid')}{more}"


def load_bundle(root: str | os.PathLike, verify: bool = True) -> Bundle:
    """Read and validate ``root/bundle.json``; with ``verify``, check every file's sha256."""
    root = Path(root)
    meta = root / BUNDLE_FILE
    if not root.is_dir():
        raise UserError(f"bundle {root} is not a directory; give the folder that edge-export build wrote")
    if not meta.is_file():
        raise UserError(f"{meta} is missing; {root} is not a bundle (edge-export build writes one)")
    try:
        raw = json.loads(meta.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{meta}: not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise UserError(f"{meta}: expected a JSON object at the top level")
    if raw.get("schema") != SCHEMA:
        raise UserError(f"{meta}: schema is {raw.get('schema')!r}, expected {SCHEMA!r}")
    version = raw.get("schema_version")
    if version not in READS:
        raise UserError(
            f"{meta}: schema_version {version!r} is not supported by this runtime (it reads {', '.join(map(str, READS))}); "
            "rebuild the bundle with a matching edge-export"
        )
    try:
        info = BundleInfo.model_validate(raw)
    except ValidationError as exc:
        raise UserError(_format_validation_error(meta, exc)) from None
    bundle = Bundle(root, info)
    if verify:
        entries = list(info.graphs.items()) + list(info.files.items())
        for key, entry in entries:
            p = bundle.path(entry)
            if not p.is_file():
                raise UserError(f"{meta}: {key}: file {entry.file} is missing")
            digest = sha256_file(p)
            if digest != entry.sha256:
                raise UserError(
                    f"{meta}: {key}: sha256 of {entry.file} is {digest[:12]}..., bundle.json says {entry.sha256[:12]}...; "
                    "the file was modified or corrupted: rebuild or re-copy the bundle"
                )
    return bundle


def write_bundle_json(root: str | os.PathLike, data: dict[str, Any]) -> BundleInfo:
    """Validate ``data`` against the schema and write ``root/bundle.json`` atomically."""
    root = Path(root)
    data = dict(data)
    data.setdefault("schema", SCHEMA)
    data.setdefault("schema_version", SCHEMA_VERSION)
    try:
        info = BundleInfo.model_validate(data)
    except ValidationError as exc:
        raise ValueError(_format_validation_error(root / BUNDLE_FILE, exc)) from None
    text = json.dumps(info.model_dump(by_alias=True), indent=2, sort_keys=False) + "\n"
    atomic_write_text(root / BUNDLE_FILE, text)
    return info
