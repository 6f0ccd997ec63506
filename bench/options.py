"""The library's options of every ``edge-bench`` command, validated before any work.

``bench.suite.run`` takes :class:`SuiteOptions`, ``bench.readme.run`` :class:`ReadmeOptions`,
``bench.demo.run`` :class:`DemoOptions` and ``bench.jitter.run`` :class:`JitterOptions`: pydantic
models with one field per flag (``--min-runs`` is ``min_runs``; ``--bundle`` is ``bundles``,
``--no-progress`` is ``progress=False``), typed, with their defaults, frozen. A bad value raises
:class:`~earlap.errors.OptionError`, one line naming the option (pydantic's own type errors are
turned into one too); the command line (:mod:`bench.cli`) only maps its flags onto these fields
and the error's option names onto its flags. A list option takes a list or a comma string
(``threads="1,2,all"``). The suite's options leave the preset lists unset (None: the ``quick``
or full preset, :data:`PRESETS`); :meth:`SuiteOptions.settings` resolves them, and ``all``
threads, into the :class:`SuiteSettings` the run goes by and records.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, field_validator, model_validator

from earlap.errors import OptionError

__all__ = ["PARTS", "PRESETS", "DemoOptions", "JitterOptions", "ReadmeOptions", "SuiteOptions", "SuiteSettings", "thread_counts"]

PARTS = ("stages", "hotpath", "feasibility", "e2e")

PRESETS = {
    "full": {
        "models": ["yolov5m6", "yolov5s", "yolov5n"], "threads": [1, 2, "all"], "batch": [1, 5],
        "feasibility_models": ["yolov5n", "yolov5s", "yolov5m6"], "feasibility_sizes": [(640, 384), (960, 576), (1280, 768)],
        "budget": 8.0, "min_runs": 3, "max_runs": 30, "hot_repeats": 30, "plan_runs": 8,
        "e2e_duration": 60.0, "route_s": None, "route_m": None, "eval_images": None,
    },
    "quick": {
        "models": ["yolov5n"], "threads": [1, "all"], "batch": [1],
        "feasibility_models": ["yolov5n"], "feasibility_sizes": [(640, 384), (1280, 768)],
        "budget": 3.0, "min_runs": 3, "max_runs": 10, "hot_repeats": 10, "plan_runs": 5,
        "e2e_duration": 10.0, "route_s": 8.0, "route_m": 4.0, "eval_images": 20,
    },
}
_POSITIVE = ("budget", "min_runs", "max_runs", "hot_repeats", "plan_runs", "e2e_duration", "route_s", "eval_images")


# ---------------------------------------------------------------------------------------------- common


def _shown(v, sep: str = "x") -> str:
    """A list option's value as the user would have typed it (``sep`` joins a tuple item: 640x384)."""
    if isinstance(v, (list, tuple)):
        return ",".join(sep.join(map(str, t)) if isinstance(t, (list, tuple)) else str(t) for t in v)
    return str(v)


def _items(v, name: str) -> list:
    """A comma string or a list, as a non-empty list."""
    items = [t.strip() for t in v.split(",") if t.strip()] if isinstance(v, str) else list(v)
    if not items:
        raise OptionError("{%s} {text!r}: give a comma-separated list" % name, name, text=_shown(v))
    return items


def _one_line(exc: ValidationError, model: str) -> OptionError:
    """The first of pydantic's errors as an :class:`OptionError` naming its option."""
    e = exc.errors()[0]
    name = str(e["loc"][0]) if e["loc"] else ""
    if not name.isidentifier():
        return OptionError(f"{model}: " + e["msg"].replace("{", "{{").replace("}", "}}"))
    if e["type"] == "extra_forbidden":
        return OptionError("{%s}: not an option of %s" % (name, model), name)
    msg = e["msg"][:1].lower() + e["msg"][1:]
    return OptionError("{%s} {value!r}: {msg}" % name, name, value=e.get("input"), msg=msg)


class _Options(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def __init__(self, **values):
        try:
            super().__init__(**values)
        except ValidationError as exc:
            raise _one_line(exc, type(self).__name__) from None


def _bundle_dir(path: Path, name: str) -> None:
    if not (path / "bundle.json").is_file():
        raise OptionError("{%s} {path}: no bundle.json there; give a folder edge-export build wrote" % name, name, path=path)


# ---------------------------------------------------------------------------------------------- edge-bench run


class SuiteOptions(_Options):
    """What ``edge-bench run`` measures and where it writes (docs/bench.md has each option's
    meaning). None in a preset option means: the ``quick`` or full preset's value."""

    quick: bool = False
    out: Path | None = None
    parts: list[str] = list(PARTS)
    # detector stages
    models: list[str] | None = None
    weights: Path | None = None
    nc: int = 7
    imgsz: tuple[int, int] = (1280, 768)
    stages: list[str] | None = None
    threads: list[int | Literal["all"]] | None = None
    batch: list[int] | None = None
    prune_size: float = 0.225
    round_to: int = 32
    data: Path | None = None
    eval_images: int | None = None
    calib_images: int = 2
    bundles: list[Path] = []
    # timing
    budget: float | None = None
    min_runs: int | None = None
    max_runs: int | None = None
    hot_repeats: int | None = None
    # feasibility and end to end
    feasibility_models: list[str] | None = None
    feasibility_sizes: list[tuple[int, int]] | None = None
    cameras: int = 5
    plan_runs: int | None = None
    e2e_duration: float | None = None
    e2e_bundle: Path | None = None
    route_s: float | None = None
    # output
    cache: Path | None = None
    seed: int = 0
    machine_id: str | None = None
    readme: Path | None = None
    progress: bool = True

    @field_validator("parts", "models", "stages", "feasibility_models", mode="before")
    @classmethod
    def _names(cls, v, info: ValidationInfo):
        return None if v is None else [str(t) for t in _items(v, info.field_name)]

    @field_validator("threads", mode="before")
    @classmethod
    def _threads(cls, v):
        if v is None:
            return None
        out = []
        for t in _items(v, "threads"):
            if t != "all":
                try:
                    t = int(t)
                except (TypeError, ValueError):
                    raise OptionError("{threads} {text!r}: {item!r} is neither a number nor 'all'", "threads",
                                      text=_shown(v), item=t) from None
                if t < 1:
                    raise OptionError("{threads} {text!r}: thread counts must be >= 1", "threads", text=_shown(v))
            out.append(t)
        return out

    @field_validator("batch", mode="before")
    @classmethod
    def _batch(cls, v):
        if v is None:
            return None
        out = set()
        for t in _items(v, "batch"):
            try:
                n = int(t)
            except (TypeError, ValueError):
                raise OptionError("{batch} {text!r}: {item!r} is not a whole number", "batch", text=_shown(v), item=t) from None
            if n < 1:
                raise OptionError("{batch} {text!r}: values must be >= 1", "batch", text=_shown(v))
            out.add(n)
        return sorted(out)

    @field_validator("feasibility_sizes", mode="before")
    @classmethod
    def _sizes(cls, v):
        if v is None:
            return None
        out = []
        for t in _items(v, "feasibility_sizes"):
            try:
                w, h = (int(x) for x in t.lower().split("x")) if isinstance(t, str) else t
            except (TypeError, ValueError):
                raise OptionError("{feasibility_sizes} {text!r}: {item!r} is not WxH (e.g. 1280x768)", "feasibility_sizes",
                                  text=_shown(v), item=t) from None
            if w <= 0 or h <= 0:
                raise OptionError("{feasibility_sizes} {text!r}: sizes must be positive", "feasibility_sizes", text=_shown(v))
            if (w, h) not in out:
                out.append((w, h))
        return out

    @field_validator("bundles", mode="before")
    @classmethod
    def _bundles(cls, v):
        return [v] if isinstance(v, (str, Path)) else v

    @model_validator(mode="after")
    def _check(self):  # every value that cannot work, before any work
        from bench.stages import STAGES

        bad = [x for x in self.parts if x not in PARTS]
        if bad:
            raise OptionError("{parts}: unknown {bad}; use some of {known}", "parts", bad=", ".join(bad), known=", ".join(PARTS))
        bad = [x for x in self.stages or [] if x not in STAGES]
        if bad:
            raise OptionError("{stages}: unknown {bad}; use some of {known}", "stages", bad=", ".join(bad), known=", ".join(STAGES))
        w, h = self.imgsz
        if w <= 0 or h <= 0:
            raise OptionError("{imgsz} {w} {h}: must be positive", "imgsz", w=w, h=h)
        for name in _POSITIVE:
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise OptionError("{%s} {v}: must be positive" % name, name, v=v)
        lo, hi = self.preset_value("min_runs"), self.preset_value("max_runs")
        if hi < lo:
            whose = {n: "" if getattr(self, n) is not None else f" (the {self.mode} preset's)" for n in ("min_runs", "max_runs")}
            raise OptionError("{max_runs} {hi}{hw} is below {min_runs} {lo}{lw}", "max_runs", "min_runs", hi=hi, lo=lo,
                              hw=whose["max_runs"], lw=whose["min_runs"])
        for name in ("nc", "cameras", "round_to", "calib_images"):
            if getattr(self, name) < 1:
                raise OptionError("{%s} {v}: must be >= 1" % name, name, v=getattr(self, name))
        if not 0.0 < self.prune_size < 1.0:
            raise OptionError("{prune_size} {v}: must be in (0, 1), a fraction to remove", "prune_size", v=self.prune_size)
        for name in ("weights", "data", "e2e_bundle"):
            path = getattr(self, name)
            if path is not None and not path.exists():
                raise OptionError("{%s} {path}: does not exist" % name, name, path=path)
        for b in self.bundles:
            _bundle_dir(b, "bundles")
        if self.e2e_bundle is not None:
            _bundle_dir(self.e2e_bundle, "e2e_bundle")
        if self.readme is not None and not self.readme.is_file():
            raise OptionError("{readme} {path}: no such file", "readme", path=self.readme)
        return self

    @property
    def mode(self) -> str:
        return "quick" if self.quick else "full"

    def preset_value(self, name: str):
        """The option's value, or the preset's where it is None."""
        v = getattr(self, name)
        return PRESETS[self.mode][name] if v is None else v

    def settings(self, cores: int) -> SuiteSettings:
        """Every setting of the run on a machine with ``cores`` usable cores (``all`` threads)."""
        from bench.stages import STAGES

        preset = PRESETS[self.mode]
        threads, labels = thread_counts(self.preset_value("threads"), cores)
        route_s = self.preset_value("route_s")
        route_m = None if route_s is None else (preset["route_m"] or 30.0) * route_s / (preset["route_s"] or 60.0)
        return SuiteSettings(
            mode=self.mode, seed=self.seed, nc=self.nc, cameras=self.cameras, parts=list(self.parts),
            models=list(self.preset_value("models")), stages=list(self.stages or STAGES), threads=threads, thread_labels=labels,
            batch=list(self.preset_value("batch")), imgsz=tuple(self.imgsz),
            feasibility_models=list(self.preset_value("feasibility_models")),
            feasibility_sizes=[tuple(z) for z in self.preset_value("feasibility_sizes")],
            budget=self.preset_value("budget"), min_runs=self.preset_value("min_runs"), max_runs=self.preset_value("max_runs"),
            hot_repeats=self.preset_value("hot_repeats"), plan_runs=self.preset_value("plan_runs"),
            e2e_duration=self.preset_value("e2e_duration"), route_s=route_s, eval_images=self.preset_value("eval_images"),
            route_m=route_m, prune_size=self.prune_size, round_to=self.round_to, calib_images=self.calib_images,
            weights=self.weights, data=self.data, bundles=list(self.bundles), e2e_bundle=self.e2e_bundle,
            weights_note=(f"from {self.weights} (pruned stages without recovery fine-tune)" if self.weights else
                          "random He-normal weights (latency does not depend on them; accuracy columns would be meaningless)"))


def thread_counts(items: list[int | str], cores: int) -> tuple[list[int], dict[str, str]]:
    """``[1, 2, "all"]`` -> sorted unique counts and their labels (``all`` = ``cores``)."""
    out, labels = [], {}
    for t in items:
        n = cores if t == "all" else int(t)
        if n not in out:
            out.append(n)
        if t == "all":
            labels[str(n)] = f"{n} (all)"
    out.sort()
    for n in out:
        labels.setdefault(str(n), str(n))
    return out, labels


@dataclasses.dataclass(frozen=True)
class SuiteSettings:
    """The suite's settings with the presets and ``all`` resolved: what the run goes by, and
    (:meth:`record`) the ``settings`` of results.json."""

    mode: str
    seed: int
    nc: int
    cameras: int
    parts: list[str]
    models: list[str]
    stages: list[str]
    threads: list[int]
    thread_labels: dict[str, str]
    batch: list[int]
    imgsz: tuple[int, int]
    feasibility_models: list[str]
    feasibility_sizes: list[tuple[int, int]]
    budget: float
    min_runs: int
    max_runs: int
    hot_repeats: int
    plan_runs: int
    e2e_duration: float
    route_s: float | None
    eval_images: int | None
    route_m: float | None
    prune_size: float
    round_to: int
    calib_images: int
    weights: Path | None
    data: Path | None
    bundles: list[Path]
    e2e_bundle: Path | None
    weights_note: str

    def record(self) -> dict:
        """The settings as results.json keeps them (paths as given, the thread labels apart)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "thread_labels"}
        for k in ("weights", "data", "e2e_bundle"):
            out[k] = None if out[k] is None else str(out[k])
        out["bundles"] = [str(b) for b in out["bundles"]]
        return out


# ---------------------------------------------------------------------------------------------- the other commands


class ReadmeOptions(_Options):
    """``edge-bench readme``: the results folder (None: every machine's under bench/results/) and
    the README whose generated blocks are rewritten (None: the project's, and its docs' blocks)."""

    results: Path | None = None
    readme: Path | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.results is not None and not (self.results / "results.json").is_file():
            raise OptionError("{results} {path}: no results.json there; run 'edge-bench run' first (or give another folder)",
                              "results", path=self.results)
        if self.readme is not None and not self.readme.is_file():
            raise OptionError("{readme} {path}: no such file", "readme", path=self.readme)
        return self


class DemoOptions(_Options):
    """``edge-bench demo``: seconds of demo, the demo's ``--mode`` (None: as ``make demo``) and
    the results folder (None: bench/results/<machine-id>/)."""

    duration: float = 60.0
    mode: Literal["strict", "best-effort"] | None = None
    out: Path | None = None

    @model_validator(mode="after")
    def _check(self):
        if not self.duration > 0:
            raise OptionError("{duration} {v}: must be a positive number of seconds", "duration", v=self.duration)
        return self


class JitterOptions(_Options):
    """``edge-bench jitter``: seconds per run, runs of each variant, the variants (``SOLVER:HEADROOM``,
    SOLVER ``inline`` or ``process``, HEADROOM within 0..0.5) and the results folder."""

    duration: float = 40.0
    repeats: int = 2
    variants: list[tuple[Literal["inline", "process"], float]] = [("inline", 0.02), ("process", 0.02), ("process", 0.06)]
    out: Path | None = None

    @field_validator("variants", mode="before")
    @classmethod
    def _variants(cls, v):
        out = []
        for item in _items(v, "variants"):
            solver, hr = item.partition(":")[::2] if isinstance(item, str) else item
            try:
                h = float(hr)
            except (TypeError, ValueError):
                raise OptionError("{variants} {text!r}: {item!r} is not SOLVER:HEADROOM (e.g. process:0.06)", "variants",
                                  text=_shown(v, ":"), item=item) from None
            if solver not in ("inline", "process") or not 0 <= h <= 0.5:
                raise OptionError("{variants} {text!r}: {item!r}: SOLVER is inline or process, HEADROOM within 0..0.5",
                                  "variants", text=_shown(v, ":"), item=item)
            out.append((solver, h))
        return out

    @model_validator(mode="after")
    def _check(self):
        if not self.duration > 0:
            raise OptionError("{duration} {v}: must be a positive number of seconds", "duration", v=self.duration)
        if self.repeats < 1:
            raise OptionError("{repeats} {v}: must be >= 1", "repeats", v=self.repeats)
        return self

    @property
    def variants_text(self) -> str:
        return ",".join(f"{s}:{h:g}" for s, h in self.variants)
