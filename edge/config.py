"""daemon.yaml: the on-robot daemon's configuration, validated at load time.

:func:`load_config` reads the YAML, validates it into :class:`DaemonConfig` (pydantic, every
section ``extra="forbid"``: a misspelt key is an error) and raises one
:class:`earlap.errors.UserError` line naming the file, the key, its line and the reason.
Paths (``rig``, ``bundle``, file sources) are relative to the config file's folder;
``pkg:calib/rigs/d455x5.yaml`` names a file inside the installed packages (what the packaged
``demo.yaml`` uses). Every section and its defaults: docs/daemon.md and
edge/config/daemon.example.yaml.
"""

from __future__ import annotations

import importlib.util
import math
import os
from pathlib import Path
from typing import Annotated, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from earlap.errors import UserError
from edge.color import ColorFilterConfig
from edge.comms import CommsConfig
from edge.reconciler import ReconcilerConfig
from edge.feasibility import RateConfig
from edge.ros2_outputs import Ros2OutputsConfig
from edge.sources.bag import BagConfig
from edge.sources.folder import FolderConfig
from edge.sources.opencv import OpenCVConfig
from edge.sources.ros2 import Ros2Config
from edge.sources.synthetic import SyntheticConfig
from edge.transport import ForwarderConfig

__all__ = [
    "CONFIG_VERSION",
    "DaemonConfig",
    "load_config",
    "parse_config",
    "resolve_path",
    "demo_config_path",
    "example_config_path",
]

CONFIG_VERSION = 1


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DetectorSection(_Model):
    target: Literal["cpu", "reference", "tensorrt", "cuda"] = Field("cpu", description="which bundle graph and provider")
    backend: Literal["ort", "tensorrt"] = Field("ort", description="onnxruntime, or a native TensorRT engine")
    graph: str | None = Field(None, description="pin one graph of the bundle by its key (e.g. cpu_u8s8_rr_640x384); "
                                                "null: the most accurate rung that holds the rate plan, its fastest graph for this CPU")
    threads: int | None = Field(None, ge=1, description="onnxruntime intra-op threads; null: all cores")
    providers: list[str] | None = Field(None, description="override the execution providers")
    allow_fallback: bool = Field(False, description="accept a CPU fallback when the requested provider is missing")
    iou: float | None = Field(None, gt=0, le=1, description="NMS IoU; null: the bundle's")
    max_det: int | None = Field(None, ge=1, description="detections per frame; null: the bundle's")


class ThreadsSection(_Model):
    """How the daemon's own threads share the cores with the inference threads."""

    intake_nice: int = Field(10, ge=0, le=19, description="added to the nice value of the camera, LiDAR and odometry "
                             "threads (Linux: per thread), so they yield the cores to inference when both want them")
    pipeline_nice: int = Field(5, ge=0, le=19, description="added to the nice value of the pipeline thread (f2..f4)")


class WindowSection(_Model):
    capacity: int = Field(8, ge=1, le=64, description="frames kept per camera between inferences")
    max_age_s: float = Field(0.5, gt=0, description="frames older than this are dropped")
    sharpness: Literal["full", "fast"] = Field("fast", description="edge.sharpness mode for every arriving frame")


class RangeSection(_Model):
    enabled: bool = True
    estimator: Literal["mean", "median", "percentile", "mode", "cluster"] = "cluster"
    max_scan_age_s: float = Field(0.15, gt=0, description="use the scan nearest the frame's stamp if within this")
    scan_wait_s: float = Field(2.0, ge=0, le=10, description="the longest a detection waits for a scan that may still "
                               "arrive (a sweep is published after it ends); 0: never wait")
    lidar_stall_s: float = Field(1.0, gt=0, le=10, description="a LiDAR stream silent this long is a dropout: "
                                 "detections stop waiting for its scans (bearing only) until it delivers again")
    min_points: int = Field(3, ge=1, description="a box with fewer in-box points used has no range (bearing only)")
    percentile: float = Field(20.0, ge=0, le=100)
    bin_m: float = Field(0.2, gt=0, description="histogram bin of the mode/cluster estimators (docs/hotpath.md: measured best)")
    window_bins: int = Field(3, ge=1)
    cluster_frac: float = Field(0.25, ge=0, le=1)
    cluster_min: int = Field(3, ge=1)
    scans_kept: int = Field(20, ge=1, le=100, description="recent scans kept for the lookup (2 s at 10 Hz)")


class SizeSection(_Model):
    enabled: bool = True
    tol: float = Field(math.log(1.25), ge=0, description="log tolerance band beyond the class's extents")
    sigma: float = Field(0.3, gt=0, description="soft falloff beyond the band (log units)")
    no_range: float = Field(1.0, ge=0, le=1, description="g_size without a LiDAR range")


class FiltersSection(_Model):
    color: ColorFilterConfig = Field(default_factory=ColorFilterConfig)
    range: RangeSection = Field(default_factory=RangeSection)
    size: SizeSection = Field(default_factory=SizeSection)
    reconciler: ReconcilerConfig = Field(default_factory=ReconcilerConfig)
    reconciler_solver: Literal["process", "inline"] = Field(
        "process", description="where f3's factor graphs are solved: a worker process (gtsam holds the GIL while it "
                               "optimizes, which stalls the inference thread) or inline in the pipeline thread")
    comms: CommsConfig = Field(default_factory=CommsConfig)


class PosesSection(_Model):
    capacity: int = Field(4096, ge=16)
    max_gap_s: float = Field(0.5, gt=0)
    max_extrapolation_s: float = Field(0.1, ge=0)
    wait_s: float = Field(0.5, ge=0, le=10, description="the longest a detection waits for the odometry of its time "
                          "when that may still arrive (the odometry thread fell behind the camera's); 0: never wait")
    stall_s: float = Field(1.0, gt=0, le=10, description="an odometry stream silent this long is a dropout: detections "
                           "stop waiting for its poses until it delivers again")


class OutboxSection(_Model):
    path: str = Field("outbox.db", description="the SQLite outbox, relative to --out")
    jsonl: bool = Field(True, description="keep the human-readable JSONL copy next to it")


class TransportSection(ForwarderConfig):
    enabled: bool = Field(False, description="forward the outbox to a base station")
    flush_timeout_s: float = Field(5.0, ge=0, description="at shutdown, keep delivering up to this long")


class MetricsSection(_Model):
    enabled: bool = True
    host: str = Field("127.0.0.1", description="bind address; 0.0.0.0 exposes it on every interface")
    port: int = Field(9108, ge=0, le=65535, description="0: any free port (printed at start)")


class LoggingSection(_Model):
    format: Literal["text", "json"] = Field("text", description="json: one JSON object per line")
    level: Literal["debug", "info", "warning", "error"] = "info"
    file: str | None = Field(None, description="also write the log here (relative to --out)")


class SplitSection(_Model):
    """The robot on two computers (``edge run --role detector`` / ``--role mapper``, edge.obswire
    over ZeroMQ, edge.obsros2 over ROS 2)."""

    transport: Literal["zmq", "ros2"] = Field(
        "zmq", description="what carries the observations: zmq (PUSH/PULL on endpoint) or ros2 (a topic; the [ros2] extra)")
    endpoint: str = Field("tcp://127.0.0.1:5600", description="zmq: the mapper binds it, the detector connects to it")
    hwm: int = Field(10000, ge=1, description="zmq: observations queued on the detector while the mapper is away")
    topic: str = Field("/earlap/observations", min_length=1, description="ros2: the observations' topic "
                                                                        "(sensor_msgs/CompressedImage, edge.obsros2)")
    depth: int = Field(1000, ge=1, le=100000, description="ros2: QoS keep-last depth (reliable, transient local): the "
                                                          "observations kept for a mapper that is behind or not there yet")
    domain_id: int | None = Field(None, ge=0, le=232, description="ros2: ROS domain; null: ROS_DOMAIN_ID (or 0)")
    namespace: str = Field("", description="ros2: the nodes' namespace (a relative topic resolves in it)")
    end_timeout_s: float = Field(10.0, ge=0, description="the detector's stop: how long it waits for the mapper to "
                                                         "take what is queued and the end message")
    commit_interval_s: float = Field(0.5, gt=0, description="the mapper commits f4's reports this often")


class StatusSection(_Model):
    enabled: bool | None = Field(None, description="live status line; null: when stderr is a terminal")
    interval_s: float = Field(1.0, gt=0)


SourceConfig = Annotated[Union[SyntheticConfig, OpenCVConfig, FolderConfig, BagConfig, Ros2Config],
                         Field(discriminator="kind")]


class DaemonConfig(_Model):
    """The whole daemon.yaml."""

    version: Literal[1] = Field(1, description="schema version of this file")
    robot_id: str | None = Field(None, description="this robot's id in reports; null: filters.comms.robot_id")
    rig: str = Field(description="rig file (calib)")
    bundle: str = Field(description="detector bundle directory (edge-export)")
    mode: Literal["strict", "best-effort"] = Field("strict", description="strict refuses an infeasible rate plan")
    cameras: list[str] | None = Field(None, description="rig cameras to run; null: every camera a source provides")
    detector: DetectorSection = Field(default_factory=DetectorSection)
    rate: RateConfig = Field(default_factory=RateConfig)
    window: WindowSection = Field(default_factory=WindowSection)
    threads: ThreadsSection = Field(default_factory=ThreadsSection)
    sources: list[SourceConfig] = Field(min_length=1)
    thresholds: dict[str, float] = Field(default_factory=dict, description="per-class t_l overrides of the bundle's")
    filters: FiltersSection = Field(default_factory=FiltersSection)
    poses: PosesSection = Field(default_factory=PosesSection)
    outbox: OutboxSection = Field(default_factory=OutboxSection)
    transport: TransportSection = Field(default_factory=TransportSection)
    metrics: MetricsSection = Field(default_factory=MetricsSection)
    logging: LoggingSection = Field(default_factory=LoggingSection)
    status: StatusSection = Field(default_factory=StatusSection)
    ros2_outputs: Ros2OutputsConfig = Field(default_factory=Ros2OutputsConfig)
    split: SplitSection = Field(default_factory=SplitSection)

    @field_validator("thresholds")
    @classmethod
    def _thresholds(cls, v):
        for k, t in v.items():
            if not (0.0 <= float(t) <= 1.0):
                raise ValueError(f"threshold for {k!r} is {t}, must be in [0, 1]")
        return v

    @model_validator(mode="after")
    def _check(self):
        if self.robot_id is not None:
            self.filters.comms = self.filters.comms.model_copy(update={"robot_id": self.robot_id})
            CommsConfig.model_validate(self.filters.comms.model_dump())  # the id's pattern
        return self


# ----------------------------------------------------------------------------------------------
# loading


_UNION_TAGS = ("synthetic", "opencv", "folder", "bag", "ros2")


def _loc_line(root, loc: tuple) -> int | None:
    """The 1-based line of the key at ``loc`` in a composed YAML node tree (nearest parent found)."""
    node, line = root, None
    for part in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = None
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode) and k.value == str(part):
                    line, nxt = k.start_mark.line + 1, v
                    break
            if nxt is None:
                if part in _UNION_TAGS:  # a discriminated union adds the tag to the path: skip it
                    continue
                return line if line is not None else (node.start_mark.line + 1)
            node = nxt
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            if part >= len(node.value):
                return line
            node = node.value[part]
            line = node.start_mark.line + 1
        else:
            continue
    return line


def _format_loc(loc: tuple) -> str:
    out = ""
    for p in loc:
        if isinstance(p, int):
            out += f"[{p}]"
        elif p in _UNION_TAGS and out.endswith("]"):
            continue  # the union's tag
        else:
            out += ("." if out else "") + str(p)
    return out or "(top level)"


def parse_config(text: str, where: str = "daemon.yaml") -> DaemonConfig:
    """Validate YAML text; UserError with where, key, line and reason."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise UserError(f"{where}{line}: not valid YAML ({problem}); fix the syntax") from None
    if data is None:
        raise UserError(f"{where}: the file is empty; see edge/config/daemon.example.yaml")
    if not isinstance(data, dict):
        raise UserError(f"{where}: expected a mapping of sections at the top level, got a {type(data).__name__}")
    try:
        return DaemonConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err.get("loc", ()))
        line = _loc_line(root, loc)
        msg = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            msg = "unknown key (misspelt?)"
        elif err.get("type") == "missing":
            msg = "required key is missing"
        elif err.get("type") == "union_tag_invalid":
            msg = f"unknown source kind {err.get('input', {}).get('kind') if isinstance(err.get('input'), dict) else ''!r}; use synthetic, opencv, folder or bag (devices, files, recordings) or ros2 (live topics)"
        more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        at = f":{line}" if line else ""
        raise UserError(f"{where}{at}: key {_format_loc(loc)}: {msg}{more}") from None


def load_config(path) -> DaemonConfig:
    """Read and validate a daemon.yaml (see the module doc)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise UserError(f"config {p} does not exist; give a daemon.yaml (example: edge/config/daemon.example.yaml)")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"config {p}: cannot read it ({exc})") from None
    return parse_config(text, str(p))


def resolve_path(value: str, base_dir: Path) -> Path:
    """A config path: ``pkg:PACKAGE/REL`` inside an installed package, ``~`` expanded, else
    relative to ``base_dir`` (the config file's folder)."""
    if value.startswith("pkg:"):
        rel = value[4:].lstrip("/")
        pkg, _, rest = rel.partition("/")
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            raise UserError(f"path {value!r}: no installed package {pkg!r}")
        return Path(list(spec.submodule_search_locations)[0]) / rest
    p = Path(os.path.expandvars(value)).expanduser()
    return p if p.is_absolute() else (base_dir / p)


def demo_config_path() -> Path:
    return Path(__file__).parent / "config" / "demo.yaml"


def example_config_path() -> Path:
    return Path(__file__).parent / "config" / "daemon.example.yaml"


def fastdds_profile_path() -> Path:
    """The shipped Fast DDS profile for raw frames on one computer (a large shared-memory segment;
    docs/sources.md): point FASTDDS_DEFAULT_PROFILES_FILE (Fast DDS 3) or
    FASTRTPS_DEFAULT_PROFILES_FILE (Fast DDS 2) at it in every process of the robot."""
    return Path(__file__).parent / "config" / "fastdds_shm.xml"
