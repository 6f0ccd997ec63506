"""The detector-stage tables of ``edge-bench``: which graphs the stages are (:data:`STAGE_SPECS`,
every export stage of one model from the unpruned SiLU FP32 graph upstream's export gives, the
baseline, to each INT8 form with the uint8 image input), building them once per input size and
batch into a work folder through export.pipeline (:class:`GraphBuilder`), and turning their
interleaved timings (bench.timing) into table rows with speed-ups, shares of the measured peak and
each INT8 form's exactness on this CPU (:func:`stage_rows`) and the graph the Detector's cpu
target would pick (:func:`detector_picks`). docs/bench.md, "Detector stages", has the table.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.timing import host_conversion_ms, random_frames, session, time_interleaved
from earlap.errors import UserError
from export import pipeline
from export.pipeline import GraphSpec

log = logging.getLogger(__name__)

__all__ = ["STAGES", "STAGE_SPECS", "STAGE_LABELS", "STAGE_FORMS", "DEPLOYABLE", "FP32_DEPLOYABLE", "BuiltGraph",
           "GraphBuilder", "time_interleaved", "host_conversion_ms", "stage_rows", "paired_ratio", "detector_picks",
           "int8_ceiling", "isa_record", "random_frames", "session", "BASELINE"]

#: stage key -> the graph. Models: ``base`` (unpruned SiLU), ``pruned`` (channel-pruned with
#: ``--prune-size``/``--round-to``, still SiLU), ``relu`` (pruned + SiLU->ReLU); the ReLU graphs
#: take BGR (the swap folded into the first convolution, as bundles do).
STAGE_SPECS: dict[str, GraphSpec] = {
    "fp32-silu": GraphSpec("base"),
    "pruned": GraphSpec("pruned"),
    "relu": GraphSpec("relu", channels="bgr"),
    "relu-img": GraphSpec("relu", image_input=True, channels="bgr"),
    "int8-trt": GraphSpec("relu", "tensorrt", channels="bgr"),
    "int8-cpu": GraphSpec("relu", "cpu", channels="bgr"),
    "int8-cpu-img": GraphSpec("relu", "cpu", image_input=True, channels="bgr"),
    "int8-cpu-rr-img": GraphSpec("relu", "cpu", "u8s8_rr", image_input=True, channels="bgr"),
    "int8-cpu-u8u8-img": GraphSpec("relu", "cpu", "u8u8", image_input=True, channels="bgr"),
    "int8-cpu-s8s8-img": GraphSpec("relu", "cpu", "s8s8", image_input=True, channels="bgr"),
}
STAGE_LABELS = {
    "fp32-silu": "FP32 SiLU (upstream-equivalent export)",
    "pruned": "pruned, FP32 SiLU",
    "relu": "pruned + ReLU, FP32",
    "relu-img": "pruned + ReLU, FP32, uint8 image input",
    "int8-trt": "pruned + ReLU, INT8 tensorrt form (QDQ s8s8)",
    "int8-cpu": "pruned + ReLU, INT8 cpu form (QDQ U8S8)",
    "int8-cpu-img": "pruned + ReLU, INT8 cpu form U8S8, uint8 image input",
    "int8-cpu-rr-img": "pruned + ReLU, INT8 cpu form U8S8 7-bit weights, uint8 image input",
    "int8-cpu-u8u8-img": "pruned + ReLU, INT8 cpu form U8U8, uint8 image input",
    "int8-cpu-s8s8-img": "pruned + ReLU, INT8 cpu form S8S8, uint8 image input",
}
#: stage key -> (label, model, precision, target, image input): the specs as the tables read them
STAGES: dict[str, tuple[str, str, str, str | None, bool]] = {
    k: (STAGE_LABELS[k], s.model, "int8" if s.int8 else "fp32", s.target if s.int8 else None, s.image_input)
    for k, s in STAGE_SPECS.items()
}
#: the channel order of each model's core graphs
MODEL_CHANNELS = {s.model: s.channels for s in STAGE_SPECS.values()}
BASELINE = "fp32-silu"
#: INT8 stage -> its form (edge.isa.INT8_FORMS). The tensorrt form runs on the CPU as S8S8 does
#: (int8 activations and weights; onnxruntime shifts the activations to uint8 on x86), so its
#: exactness on the host is S8S8's.
STAGE_FORMS = {"int8-trt": "s8s8", "int8-cpu": "u8s8", "int8-cpu-img": "u8s8", "int8-cpu-rr-img": "u8s8_rr",
               "int8-cpu-u8u8-img": "u8u8", "int8-cpu-s8s8-img": "s8s8"}
#: the FP32 graph a bundle ships (the Detector's cpu target may always fall back to it)
FP32_DEPLOYABLE = "relu-img"
#: stages the Detector's cpu target may choose among (image input, what a bundle holds)
DEPLOYABLE = (FP32_DEPLOYABLE, "int8-cpu-img", "int8-cpu-rr-img", "int8-cpu-u8u8-img", "int8-cpu-s8s8-img")


def host_int8_stage(isa=None) -> str:
    """The INT8 image-input stage a deployment runs on a CPU with ``isa`` (default: this one): U8S8
    where it is exact (VNNI, AMX, ARM64), else the 7-bit-weight form (the bundles' default pair)."""
    from edge.isa import exact_forms, host_isa

    return "int8-cpu-img" if "u8s8" in exact_forms(host_isa() if isa is None else isa) else "int8-cpu-rr-img"


@dataclass
class BuiltGraph:
    """One ONNX graph on disk and what the tables need to know about it."""

    stage: str
    cfg: str
    imgsz: tuple[int, int]
    batch: int
    path: Path
    precision: str
    input_format: str  # float32_nchw | uint8_nhwc
    channels: str  # rgb | bgr
    params: int
    gmacs: float  # per frame
    act: str
    label: str = ""
    extra: dict = field(default_factory=dict)
    form: str | None = None  # INT8 form (edge.isa.INT8_FORMS) as the CPU runs it; None for FP32
    deployable: bool = False  # a graph the Detector's cpu target may choose (image input, in a bundle)
    isa: list[str] | None = None  # the instruction sets it is right for (bundle label); None: form_isa(form)

    @property
    def file_mb(self) -> float:
        return self.path.stat().st_size / 1e6


class GraphBuilder:
    """Builds (once, into ``work``) the stage graphs of one model at any input size and batch.

    ``weights``: a checkpoint for ``models.load_model`` (else ``cfg`` with random He-normal
    weights). ``data``: a data.yaml whose train images calibrate INT8 (else random frames).
    Files are named by the model, the settings (:attr:`tag`), the size and the batch, so a reused
    ``work`` folder only ever serves graphs of the same settings; parameters, GMACs and the pruning
    result are kept beside them (``<tag>-numbers.json``) so that timing cached graphs rebuilds no model.
    """

    def __init__(self, cfg: str, work: Path, *, nc: int = 7, weights: str | None = None, prune_size: float = 0.225,
                 round_to: int = 32, seed: int = 0, calib_images: int = 2, data: str | None = None, progress: bool = False,
                 echo=None):
        self.cfg = cfg
        self.nc = nc
        self.work = Path(work)
        self.weights = weights
        self.prune_size = prune_size
        self.round_to = round_to
        self.seed = seed
        self.calib_images = calib_images
        self.data = data
        self.progress = progress
        self.echo = echo or (lambda msg: log.info("%s", msg))
        self._models: dict[str, object] = {}
        self._info: dict[tuple, tuple[int, float]] = {}
        self.prune_info: dict | None = None
        self.build_s: dict[str, float] = {}
        import hashlib
        import json

        base = (Path(weights).stem if weights else Path(cfg).stem).replace(os.sep, "_")
        # graphs of other settings (seed, pruning, calibration) never share a file name
        self.tag = f"{base}-{hashlib.sha256(json.dumps(self._cache_key()).encode()).hexdigest()[:8]}"
        self.work.mkdir(parents=True, exist_ok=True)
        self._load_numbers()

    # ------------------------------------------------------------------ numbers kept with the graphs
    def _numbers_path(self) -> Path:
        return self.work / f"{self.tag}-numbers.json"

    def _load_numbers(self) -> None:
        """Parameters, GMACs and pruning results of graphs already in ``work`` (a reused cache), so
        that timing cached graphs does not rebuild (and re-prune) the models."""
        import json

        try:
            d = json.loads(self._numbers_path().read_text())
        except (OSError, ValueError):
            return
        if d.get("key") != self._cache_key():
            return
        self.prune_info = d.get("prune_info")
        self.cfg = d.get("cfg", self.cfg)
        for k, v in d.get("numbers", {}).items():
            key, size = k.split(" ")
            w, h = (int(x) for x in size.split("x"))
            self._info[(key, (w, h))] = (int(v[0]), float(v[1]))

    def _save_numbers(self) -> None:
        import json

        from bench.report import atomic_write_text

        d = {"key": self._cache_key(), "cfg": self.cfg, "prune_info": self.prune_info,
             "numbers": {f"{k} {s[0]}x{s[1]}": list(v) for (k, s), v in self._info.items()}}
        atomic_write_text(self._numbers_path(), json.dumps(d, indent=1))

    def _cache_key(self) -> list:
        return [self.cfg if not self.weights else str(Path(self.weights).resolve()), self.nc, self.prune_size, self.round_to,
                self.seed, self.calib_images, str(Path(self.data).resolve()) if self.data else None]

    # ------------------------------------------------------------------ models
    def model(self, key: str):
        """The stage model ``key`` (``base``, ``pruned``, ``relu``), made once with export.pipeline's stages."""
        if key in self._models:
            return self._models[key]
        t0 = time.perf_counter()
        if key == "base":
            if self.weights:
                m = pipeline.load(self.weights)
                if m.act != "silu":
                    self.echo(f"note: {self.weights} is a {m.act} model; the 'fp32-silu' stage is that model as it is")
                self.cfg = str(m.cfg.get("name", self.cfg))
                m.eval()
            else:
                m = pipeline.random_model(self.cfg, self.nc, self.seed)
        elif key == "pruned":
            res = pipeline.prune(self.model("base"), size=self.prune_size, round_to=self.round_to, progress=self.progress)
            self.prune_info = res.as_dict()
            m = res.model.eval()
        elif key == "relu":
            m, _ = pipeline.swap(self.model("pruned"))
            m.eval()
        else:
            raise KeyError(key)
        self._models[key] = m
        self.build_s[f"model:{key}"] = time.perf_counter() - t0
        return m

    def model_numbers(self, key: str, imgsz) -> tuple[int, float]:
        """(parameters, GMACs per frame) of a model at ``imgsz``."""
        k = (key, tuple(imgsz))
        if k not in self._info:
            from models.info import model_info

            mi = model_info(self.model(key), tuple(imgsz))
            self._info[k] = (int(mi.params), float(mi.gmacs))
            self._save_numbers()
        return self._info[k]

    # ------------------------------------------------------------------ graphs
    def _name(self, what: str, imgsz, batch: int) -> Path:
        return self.work / f"{self.tag}-{imgsz[0]}x{imgsz[1]}-b{batch}-{what}.onnx"

    def _core(self, key: str, imgsz, batch: int) -> Path:
        """The FP32 core graph (float NCHW input) of a model, exported once (export.pipeline.core_file)."""
        p = self._name(f"{key}-core", imgsz, batch)
        if not p.exists():
            pipeline.core_file(self.model(key), p, imgsz, batch=batch, channels=MODEL_CHANNELS[key], timings=self.build_s)
        return p

    def calibration_frames(self, imgsz) -> np.ndarray:
        w, h = imgsz
        if self.data:
            from export.calibration import list_calibration_images, load_letterboxed

            frames, _ = load_letterboxed(list_calibration_images(self.data, self.calib_images), (w, h))
            return frames
        return random_frames(self.calib_images, w, h, seed=self.seed + 1000)

    def _ranges(self, imgsz) -> Path:
        """MinMax ranges of the ReLU core at batch 1 (the batch-5 graphs reuse them: same tensor names)."""
        cache = self.work / f"{self.tag}-{imgsz[0]}x{imgsz[1]}-ranges.json"
        return pipeline.calibrate(lambda: self._core("relu", imgsz, 1), lambda: self.calibration_frames(imgsz), cache,
                                  channels=MODEL_CHANNELS["relu"], timings=self.build_s)

    def graph(self, stage: str, imgsz, batch: int = 1) -> BuiltGraph:
        """The stage's graph at ``imgsz`` (W, H) and static ``batch``, built if not yet in ``work``.

        ``export.pipeline.graph_file`` makes it from the stage's spec: FP32 stages are the model's
        core graph itself (``relu-img``: with the uint8 image input attached); INT8 stages its
        quantized copy in the stage's form, kept as ``q-<target>[-<form>]`` (the U8S8 files keep
        their old names: a cache of an earlier run stays valid), which the image stages share,
        with the uint8 image input attached (the first QuantizeLinear folded away where its zero
        point is uint8, not S8S8). Every file is written atomically, so an interrupted build never
        leaves a graph that a reused cache would trust."""
        if stage not in STAGES:
            raise UserError(f"unknown stage {stage!r}; known: {', '.join(STAGES)}")
        spec = STAGE_SPECS[stage]
        key = spec.model
        imgsz = (int(imgsz[0]), int(imgsz[1]))

        def core():
            return self._core(key, imgsz, batch)

        if not spec.int8:
            p = core()
            if spec.image_input:
                p = pipeline.graph_file(spec, self._name(f"{key}-image", imgsz, batch), p, timings=self.build_s)
        else:
            what = f"q-{spec.target}" if spec.target != "cpu" or spec.cpu_form == "u8s8" else f"q-cpu-{spec.cpu_form}"
            q = self._name(what, imgsz, batch)
            ranges = lambda: self._ranges(imgsz)  # noqa: E731
            if spec.image_input:
                p = pipeline.graph_file(spec, self._name(f"{what}-image", imgsz, batch), core, ranges, quantized=q,
                                        timings=self.build_s)
            else:
                p = pipeline.graph_file(spec, q, core, ranges, timings=self.build_s)
        params, gmacs = self.model_numbers(key, imgsz)
        return BuiltGraph(stage, self.cfg, imgsz, batch, p, STAGES[stage][2], spec.input_format, spec.channels, params,
                          gmacs, "relu" if key == "relu" else "silu", STAGE_LABELS[stage], form=STAGE_FORMS.get(stage),
                          deployable=stage in DEPLOYABLE)


# ---------------------------------------------------------------------------------------------- rows


def isa_record(isa=None) -> dict:
    """What the results say about the instruction sets a run had: ``host_isa`` (sorted canonical
    names, :func:`edge.isa.host_isa` unless ``isa`` is given), the integer-GEMM ``int8_kernel``
    class, the ``exact_forms`` there, a human line, and ``isa_override``: the ``EARLAP_ISA`` value
    when it replaced the detected set (the timings are still this CPU's)."""
    from edge import isa as eisa

    forced = os.environ.get("EARLAP_ISA") if isa is None else None
    s = frozenset(eisa.host_isa() if isa is None else isa)
    return {"host_isa": sorted(s), "int8_kernel": eisa.int8_kernel(s), "exact_forms": list(eisa.exact_forms(s)),
            "isa_text": eisa.describe(s), "isa_override": forced or None}


def int8_ceiling(isa) -> tuple[float | None, str]:
    """The most INT8 itself can gain per multiply-accumulate over FP32 on a CPU with ``isa``,
    counted in SIMD instructions per lane, and why.

    x86 without VNNI (edge.isa's ``int16-pairs``): an FP32 FMA does one MAC per 32-bit lane (8 per
    AVX2 register, 16 per AVX-512); a u8 x s8 MAC takes VPMADDUBSW + VPMADDWD + VPADDD for the 32
    (64) byte lanes of a register, three instructions where FP32 needs four FMAs for as many
    MACs: 32 / 3 / 8 = 4/3, about 1.3x. With VNNI one VPDPBUSD does them: 4x. Anything else
    (AMX tiles, ARM) has no single instruction ratio here: None. Memory traffic is not counted
    (INT8 moves a quarter of the bytes), so a memory-bound graph can beat the ceiling; pruning and
    ReLU give the rest of a speed-up."""
    from edge import isa as eisa

    s = set(isa)
    k = eisa.int8_kernel(s)
    if k == eisa.INT16_PAIRS:
        return 4.0 / 3.0, ("no VNNI: an int8 MAC costs VPMADDUBSW + VPMADDWD + VPADDD per 32/64 lanes, "
                           "3 instructions where FP32 needs 4 FMAs, so 4/3 per MAC")
    if k == eisa.INT32_ACCUMULATE and "x86_64" in s and "amx_int8" not in s:
        return 4.0, "VNNI: one VPDPBUSD per 32/64 int8 MACs where FP32 needs 4 FMAs, so 4x per MAC"
    return None, "no instruction-level ceiling stated for this CPU"


def paired_ratio(num_ms, den_ms) -> float | None:
    """Median over rounds of ``num[i] / den[i]``: a speed-up from interleaved samples (round i of
    both graphs ran back to back, so load that changes from round to round cancels). None unless
    both have the same number of positive samples."""
    from bench.stats import percentile

    if not num_ms or not den_ms or len(num_ms) != len(den_ms) or min(min(num_ms), min(den_ms)) <= 0:
        return None
    return percentile([a / b for a, b in zip(num_ms, den_ms)], 50)


def stage_rows(measured: list[tuple[BuiltGraph, int, dict]], peaks: dict, host_ms: dict, thread_labels: dict | None = None,
               accuracy: dict | None = None, baseline: str = BASELINE, isa=None) -> list[dict]:
    """Table rows from ``(graph, threads, timing)`` triples (timing: a :func:`time_interleaved` entry).

    ``peaks``: :func:`bench.peaks.measure_peaks`'s dict (``{"fp32": {threads: GMAC/s}, "int8": ...}``);
    ``host_ms[(imgsz, batch)]``: the host conversion of a batch (paid by float-input graphs);
    ``accuracy[(cfg, imgsz, stage)]``: ``{"map50", "map50_95"}`` where evaluated. Speed-ups are
    against the ``baseline`` stage's row (default ``fp32-silu``) of the same model, size, threads and batch.

    ``isa`` (default :func:`edge.isa.host_isa`): the instruction sets the run had. Each row carries
    its INT8 ``form``, ``exact_here`` (the form is exact on ``isa``; None for FP32), ``right_here``
    (``isa`` meets the graph's label, ``edge.isa.form_isa`` unless the graph has its own) and
    ``candidate`` (the Detector's cpu target may choose it: deployable, and FP32 or exact and right
    here); ``pick`` is False until :func:`detector_picks` marks the chosen rows. ``speedup_paired``:
    :func:`paired_ratio` of the baseline's samples and the row's (rounds of one interleaved timing).
    """
    from edge import isa as eisa

    thread_labels = thread_labels or {}
    accuracy = accuracy or {}
    host_set = frozenset(eisa.host_isa() if isa is None else isa)
    exact = set(eisa.exact_forms(host_set))

    def host(g, b):
        return float(host_ms.get((tuple(g.imgsz), b), 0.0)) if g.input_format == "float32_nchw" else 0.0

    base = {(g.cfg, tuple(g.imgsz), t, g.batch): (g, tm) for g, t, tm in measured if g.stage == baseline}
    rows = []
    for g, t, tm in measured:
        b = g.batch
        p50 = float(tm["p50"])
        peak = (peaks.get(g.precision) or {}).get(t)
        if peak is None:
            peak = (peaks.get(g.precision) or {}).get(str(t))
        gmacs = g.gmacs * b
        achieved = gmacs / (p50 / 1e3)
        h = host(g, b)
        row = {
            "model": g.cfg, "imgsz": list(g.imgsz), "stage": g.stage, "label": g.label or STAGE_LABELS.get(g.stage, g.stage),
            "precision": g.precision, "input": g.input_format, "channels": g.channels, "act": g.act,
            "threads": t, "threads_label": thread_labels.get(t, str(t)), "batch": b,
            "p50_ms": p50, "p90_ms": tm["p90"], "p99_ms": tm["p99"], "min_ms": tm["min"], "spread": tm["spread"],
            "runs": tm["n"], "throughput_fps": 1e3 * b / p50, "host_pre_ms": h, "frame_to_output_ms": p50 + h,
            "params": g.params, "gmacs": gmacs, "gmac_s": achieved, "peak_gmac_s": peak,
            "pct_of_peak": (100.0 * achieved / peak) if peak else None,
            "file_mb": g.file_mb, "file": g.path.name, "speedup": None, "speedup_frame_to_output": None,
            "map50": None, "map50_95": None,
        }
        form = g.form if g.precision != "fp32" else None
        row["form"] = form
        row["exact_here"] = None if form is None else form in exact
        if form is None:
            row["right_here"] = None
        else:
            label = g.isa if g.isa is not None else (eisa.form_isa(form) if form in eisa.INT8_FORMS else [])
            row["right_here"] = not label or bool(host_set & set(label))  # unlabelled: any CPU (as the Detector reads it)
        row["candidate"] = bool(g.deployable and (form is None if g.precision == "fp32" else bool(row["exact_here"] and row["right_here"])))
        row["deployable"] = bool(g.deployable)
        row["pick"] = False
        row["speedup_paired"] = None
        bt = base.get((g.cfg, tuple(g.imgsz), t, b))
        if bt is not None:
            bg, btm = bt
            row["speedup"] = float(btm["p50"]) / p50
            row["speedup_frame_to_output"] = (float(btm["p50"]) + host(bg, b)) / (p50 + h)
            row["speedup_paired"] = paired_ratio(btm.get("samples_ms"), tm.get("samples_ms"))
        acc = accuracy.get((g.cfg, tuple(g.imgsz), g.stage))
        if acc:
            row["map50"], row["map50_95"] = acc.get("map50"), acc.get("map50_95")
        rows.append(row)
    order = list(STAGES)
    rows.sort(key=lambda r: (r["model"], -r["imgsz"][0] * r["imgsz"][1], r["batch"], r["threads"],
                             order.index(r["stage"]) if r["stage"] in order else len(order)))
    return rows


def detector_picks(rows: list[dict], isa=None, baseline: str = BASELINE, fp32_fallback: str | None = "relu") -> list[dict]:
    """Per model, size, threads and batch: the row the Detector's cpu target would choose, as it
    chooses (edge.detector: the fastest of its candidates by median; within 5 % of it, the FP32
    graph), and marks it ``pick``.

    Candidates are the rows :func:`stage_rows` flagged ``candidate`` (the FP32 image-input graph
    and the INT8 image-input forms exact and right on ``isa``); where no FP32 candidate was timed,
    the ``fp32_fallback`` stage (pruned + ReLU FP32, float input) stands in for it. A row whose form
    is not exact here is never picked, however fast. Each pick records its speed-up over the
    ``baseline`` row, the FP32 graph it was chosen against, what pruning + ReLU (baseline / that
    FP32 graph) and INT8 (that FP32 graph / the fastest exact INT8 form) contribute, the fastest
    deployable INT8 row of any form (exact here or not) for comparison, and :func:`int8_ceiling`.
    """
    from edge import isa as eisa

    host_set = frozenset(eisa.host_isa() if isa is None else isa)
    ceiling, why = int8_ceiling(host_set)
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["model"], tuple(r["imgsz"]), r["threads"], r["batch"]), []).append(r)
    picks = []
    for (model, imgsz, t, b), rs in groups.items():
        cands = [r for r in rs if r.get("candidate")]
        fp32 = next((r for r in cands if r["precision"] == "fp32"), None)
        if fp32 is None and fp32_fallback:
            fp32 = next((r for r in rs if r["stage"] == fp32_fallback), None)
            if fp32 is not None:
                cands = [fp32] + cands
        if not cands:
            continue
        # as edge.detector chooses: the fastest, but within Detector.SPEED_TIE of it the FP32 graph
        # (the more accurate one; random-weight stages have no mAP to compare)
        from edge.detector import Detector

        fastest = min(r["p50_ms"] for r in cands)
        tied = [r for r in cands if r["p50_ms"] <= Detector.SPEED_TIE * fastest]
        chosen = next((r for r in tied if r["precision"] == "fp32"), min(tied, key=lambda r: r["p50_ms"]))
        chosen["pick"] = True
        base = next((r for r in rs if r["stage"] == baseline), None)
        int8_exact = [r for r in cands if r["precision"] != "fp32"]
        best8 = min(int8_exact, key=lambda r: r["p50_ms"]) if int8_exact else None
        any8 = [r for r in rs if r["precision"] != "fp32" and r.get("form") and r.get("deployable")]
        fastest8 = min(any8, key=lambda r: r["p50_ms"]) if any8 else None
        picks.append({
            "model": model, "imgsz": list(imgsz), "threads": t, "threads_label": chosen.get("threads_label", str(t)), "batch": b,
            "stage": chosen["stage"], "label": chosen["label"], "form": chosen.get("form") or "fp32", "p50_ms": chosen["p50_ms"],
            "frame_to_output_ms": chosen["frame_to_output_ms"], "speedup": chosen.get("speedup"),
            "speedup_frame_to_output": chosen.get("speedup_frame_to_output"), "speedup_paired": chosen.get("speedup_paired"),
            "baseline_p50_ms": base["p50_ms"] if base else None,
            "candidates": [r["stage"] for r in cands],
            "not_exact_here": [r["stage"] for r in rs if r.get("exact_here") is False],
            "fp32_stage": fp32["stage"] if fp32 else None, "fp32_p50_ms": fp32["p50_ms"] if fp32 else None,
            "prune_relu_speedup": (base["p50_ms"] / fp32["p50_ms"]) if base and fp32 else None,
            "best_int8_stage": best8["stage"] if best8 else None, "best_int8_form": best8["form"] if best8 else None,
            "int8_speedup": (fp32["p50_ms"] / best8["p50_ms"]) if fp32 and best8 else None,
            "fastest_int8_stage": fastest8["stage"] if fastest8 else None,
            "fastest_int8_exact": bool(fastest8.get("exact_here")) if fastest8 else None,
            "fastest_int8_p50_ms": fastest8["p50_ms"] if fastest8 else None,
            "int8_ceiling": ceiling, "int8_ceiling_why": why,
            "host_isa": sorted(host_set), "int8_kernel": eisa.int8_kernel(host_set),
        })
    picks.sort(key=lambda p: (p["model"], -p["imgsz"][0] * p["imgsz"][1], p["batch"], p["threads"]))
    return picks
