"""Detector stages side by side: every export stage of one model, timed in one run.

The stages (:data:`STAGES`), all built with export/'s own functions from one model:

========================  =====================================================================
``fp32-silu``             the unpruned SiLU model, FP32, float NCHW RGB input: what upstream's
                          ONNX export gives (the baseline of every speed-up)
``pruned``                channel-pruned (``export.prune.prune_to_target``, ``--prune-size``,
                          ``--round-to``), still SiLU, FP32
``relu``                  pruned + SiLU->ReLU (``export.activation.swap_to_relu``), FP32
``relu-img``              the same with the uint8 NHWC image input (cast/scale/transpose inside
                          the graph): the FP32 graph a bundle ships, the Detector's fallback
``int8-trt``              the ``tensorrt`` INT8 form (symmetric int8 QDQ), run on the CPU for
                          reference: it is what TensorRT needs, not what a CPU runs fast
``int8-cpu``              the ``cpu`` INT8 form U8S8 (QDQ), float input
``int8-cpu-img``          the same with the uint8 NHWC image input (cast/scale/transpose inside
                          the graph, the first QuantizeLinear folded away): the deployable graph
                          on CPUs with VNNI
``int8-cpu-rr-img``       the ``cpu`` form U8S8 with 7-bit weights (``reduce_range``), image input
``int8-cpu-u8u8-img``     the ``cpu`` form U8U8, image input
``int8-cpu-s8s8-img``     the ``cpu`` form S8S8, image input (int8 activations: the first
                          QuantizeLinear is not folded, its zero point is not uint8)
========================  =====================================================================

The ReLU-based stages take BGR (the R/B swap is folded into the first convolution by
``export.onnx_export.prepare_for_export(..., "bgr")``, as the bundles do); latency does not
depend on the channel order. Weights are random (He-normal, ``export.speed``'s initialization:
activations stay O(1) as in a trained network) unless ``--weights`` gives a checkpoint; latency
does not depend on the values. INT8 ranges come from MinMax calibration on ``calib_images``
frames (random smooth frames, or the dataset's train images with ``--data``).

Timing (:func:`time_interleaved`): for one thread count and batch, every graph gets its own
onnxruntime CPU session (intra-op threads = the thread count, one inter-op thread, spinning off
as in the daemon), one warm-up run, then rounds in which each graph runs once in turn, so load
from other processes hits every stage alike. The number of rounds fits a time budget between
``min_runs`` and ``max_runs``. Each row reports p50/p90/p99 over the rounds, throughput
(batch / p50), GMACs (convolution multiply-accumulates, ``models.info``), achieved GMAC/s and its
share of the measured peak (``bench.peaks``), file size, and for float-input graphs the host
conversion of letterboxed uint8 frames to float NCHW that a deployment pays on top ("frame to
output").

INT8 forms and the host (:mod:`edge.isa`): every INT8 row names its form and whether that form
computes exactly what its graph says on the instruction sets it ran on (``exact_here``,
``edge.isa.exact_forms``; on x86 without VNNI U8S8 and S8S8 may saturate VPMADDUBSW's int16
pairs). A form that is not exact here is still timed, its ratio is informative, but it is never
the pick. :func:`detector_picks` gives, per model, size, threads and batch, the row the
Detector's ``cpu`` target would choose: the fastest of the FP32 image-input graph and the INT8
image-input forms that are exact here and right for this CPU (``edge.isa.form_isa``, the label a
bundle gives the form), with its speed-up over ``fp32-silu``, what pruning + ReLU and INT8 each
contribute, and the per-MAC ceiling of INT8 over FP32 on this kernel class
(:func:`int8_ceiling`).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.stats import summarize
from earlap.errors import UserError

log = logging.getLogger(__name__)

__all__ = ["STAGES", "STAGE_LABELS", "STAGE_FORMS", "DEPLOYABLE", "FP32_DEPLOYABLE", "BuiltGraph", "GraphBuilder",
           "time_interleaved", "host_conversion_ms", "stage_rows", "paired_ratio", "detector_picks", "int8_ceiling", "isa_record",
           "random_frames", "session", "BASELINE"]

#: stage key -> (label, model, precision, target, image input)
STAGES: dict[str, tuple[str, str, str, str | None, bool]] = {
    "fp32-silu": ("FP32 SiLU (upstream-equivalent export)", "base", "fp32", None, False),
    "pruned": ("pruned, FP32 SiLU", "pruned", "fp32", None, False),
    "relu": ("pruned + ReLU, FP32", "relu", "fp32", None, False),
    "relu-img": ("pruned + ReLU, FP32, uint8 image input", "relu", "fp32", None, True),
    "int8-trt": ("pruned + ReLU, INT8 tensorrt form (QDQ s8s8)", "relu", "int8", "tensorrt", False),
    "int8-cpu": ("pruned + ReLU, INT8 cpu form (QDQ U8S8)", "relu", "int8", "cpu", False),
    "int8-cpu-img": ("pruned + ReLU, INT8 cpu form U8S8, uint8 image input", "relu", "int8", "cpu", True),
    "int8-cpu-rr-img": ("pruned + ReLU, INT8 cpu form U8S8 7-bit weights, uint8 image input", "relu", "int8", "cpu", True),
    "int8-cpu-u8u8-img": ("pruned + ReLU, INT8 cpu form U8U8, uint8 image input", "relu", "int8", "cpu", True),
    "int8-cpu-s8s8-img": ("pruned + ReLU, INT8 cpu form S8S8, uint8 image input", "relu", "int8", "cpu", True),
}
STAGE_LABELS = {k: v[0] for k, v in STAGES.items()}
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


def random_frames(n: int, w: int, h: int, seed: int = 0) -> np.ndarray:
    """(n, h, w, 3) uint8 smooth random BGR frames (camera-like statistics, fixed seed)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        small = rng.integers(0, 256, (max(h // 16, 2), max(w // 16, 2), 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        noise = rng.integers(-6, 7, img.shape, dtype=np.int16)
        out[i] = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    return out


def session(path, threads: int):
    """An onnxruntime CPU session as the daemon opens one (``ort_session``: the robot's session
    options, spinning off; setting it again here only made onnxruntime warn for every session)."""
    from export.onnx_export import ort_session

    return ort_session(path, threads=int(threads))


class GraphBuilder:
    """Builds (once, into ``work``) the stage graphs of one model at any input size and batch.

    ``weights``: a checkpoint for ``models.load_model`` (else ``cfg`` with random He-normal
    weights). ``data``: a data.yaml whose train images calibrate INT8 (else random frames).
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
        if key in self._models:
            return self._models[key]
        t0 = time.perf_counter()
        if key == "base":
            import models

            if self.weights:
                m = models.load_model(self.weights)
                if m.act != "silu":
                    self.echo(f"note: {self.weights} is a {m.act} model; the 'fp32-silu' stage is that model as it is")
                self.cfg = str(m.cfg.get("name", self.cfg))
            else:
                from export.speed import _he_init

                m = models.build_model(self.cfg, nc=self.nc, act="silu")
                _he_init(m, self.seed)
            m.eval()
        elif key == "pruned":
            from export.prune import prune_to_target

            res = prune_to_target(self.model("base"), size=self.prune_size, round_to=self.round_to, progress=self.progress)
            self.prune_info = res.as_dict()
            m = res.model.eval()
        elif key == "relu":
            from export.activation import swap_to_relu

            m, _ = swap_to_relu(self.model("pruned"))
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
        """The FP32 core graph (float NCHW input) of a model, exported once."""
        p = self._name(f"{key}-core", imgsz, batch)
        if not p.exists():
            from export.onnx_export import export_core, prepare_for_export, save_onnx

            t0 = time.perf_counter()
            channels = "bgr" if key == "relu" else "rgb"
            prepared = prepare_for_export(self.model(key), channels)
            save_onnx(export_core(prepared, imgsz, batch=batch), p)
            self.build_s[p.name] = time.perf_counter() - t0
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
        if not cache.exists():
            from export import quantize as qz
            from export.calibration import CalibrationReader

            t0 = time.perf_counter()
            core = self._core("relu", imgsz, 1)
            reader = CalibrationReader(self.calibration_frames(imgsz), input_format="float32_nchw", channels="bgr")
            tmp = cache.with_name(cache.name + ".tmp")
            qz.calibration_cache(core, reader, tmp, qz.OP_TYPES)
            os.replace(tmp, cache)
            self.build_s[cache.name] = time.perf_counter() - t0
        return cache

    def graph(self, stage: str, imgsz, batch: int = 1) -> BuiltGraph:
        """The stage's graph at ``imgsz`` (W, H) and static ``batch``, built if not yet in ``work``.

        FP32 stages are the model's core graph itself (``relu-img``: with the uint8 image input
        attached); INT8 stages its quantized copy in the stage's form (``export.quantize.quantize_core``);
        the image stages the quantized graph with the uint8 image input attached, the first
        QuantizeLinear folded away where its zero point is uint8 (not S8S8). Every file is written
        atomically, so an interrupted build never leaves a graph that a reused cache would trust."""
        if stage not in STAGES:
            raise UserError(f"unknown stage {stage!r}; known: {', '.join(STAGES)}")
        label, key, precision, target, image = STAGES[stage]
        form = STAGE_FORMS.get(stage)
        imgsz = (int(imgsz[0]), int(imgsz[1]))
        if target is None:
            p = self._core(key, imgsz, batch)
            if image:
                p = self._with_image_input(p, self._name(f"{key}-image", imgsz, batch), fold=False)
        else:
            from export.onnx_export import save_onnx

            # the U8S8 files keep their old names (a --cache of an earlier run stays valid)
            what = f"q-{target}" if target != "cpu" or form == "u8s8" else f"q-{target}-{form}"
            p = self._name(what, imgsz, batch)
            if not p.exists():
                from export import quantize as qz

                ranges = self._ranges(imgsz)
                core = self._core(key, imgsz, batch)
                t0 = time.perf_counter()
                kw = {"form": form} if target == "cpu" else {}
                save_onnx(qz.quantize_core(core, None, target, ranges, qz.Precision(), **kw), p)
                self.build_s[p.name] = time.perf_counter() - t0
            if image:
                p = self._with_image_input(p, self._name(f"{what}-image", imgsz, batch), fold=form != "s8s8")
        params, gmacs = self.model_numbers(key, imgsz)
        return BuiltGraph(stage, self.cfg, imgsz, batch, p, precision, "uint8_nhwc" if image else "float32_nchw",
                          "bgr" if key == "relu" else "rgb", params, gmacs, "relu" if key == "relu" else "silu", label,
                          form=form, deployable=stage in DEPLOYABLE)

    def _with_image_input(self, src: Path, dst: Path, fold: bool) -> Path:
        """``src`` with the uint8 NHWC image input (``export.onnx_export.attach_image_input``) at ``dst``.
        ``fold``: replace a leading uint8 QuantizeLinear/DequantizeLinear pair (attach_image_input
        itself leaves any other zero-point type alone)."""
        if not dst.exists():
            import onnx

            from export.onnx_export import attach_image_input, save_onnx

            t0 = time.perf_counter()
            save_onnx(attach_image_input(onnx.load(str(src)), fold_first_q=fold), dst)
            self.build_s[dst.name] = time.perf_counter() - t0
        return dst


# ---------------------------------------------------------------------------------------------- timing


def _inputs(sess, frames_u8: np.ndarray):
    """The graph's input name and tensor for letterboxed uint8 BGR frames (B, H, W, 3)."""
    from export.onnx_export import to_graph_input

    inp = sess.get_inputs()[0]
    fmt = "uint8_nhwc" if inp.type == "tensor(uint8)" else "float32_nchw"
    return inp.name, to_graph_input(frames_u8, fmt, "bgr")


def time_interleaved(graphs: dict[str, Path], threads: int, frames_u8: np.ndarray, *, budget_s: float = 10.0,
                     min_runs: int = 3, max_runs: int = 30, progress: bool = False, desc: str = "") -> dict[str, dict]:
    """Time several graphs side by side (see the module doc). ``frames_u8``: (B, H, W, 3) uint8
    letterboxed BGR frames, B = the graphs' batch. Returns ``{name: {"samples_ms": [...], **summary}}``."""
    from tqdm import tqdm

    if min_runs < 1 or max_runs < min_runs:
        raise ValueError(f"need 1 <= min_runs <= max_runs, got {min_runs}, {max_runs}")
    items = []
    warm = 0.0
    for name, p in graphs.items():
        sess = session(p, threads)
        iname, x = _inputs(sess, frames_u8)
        t0 = time.perf_counter()
        sess.run(None, {iname: x})
        warm += time.perf_counter() - t0
        items.append((name, sess, iname, x, []))
    rounds = int(min(max_runs, max(min_runs, budget_s // max(warm, 1e-6))))
    for _ in tqdm(range(rounds), desc=desc or f"{threads} thread(s), batch {len(frames_u8)}", disable=not progress, leave=False):
        for name, sess, iname, x, ts in items:
            t0 = time.perf_counter()
            sess.run(None, {iname: x})
            ts.append(1e3 * (time.perf_counter() - t0))
    out = {}
    for name, sess, _, _, ts in items:
        out[name] = {"samples_ms": [round(t, 4) for t in ts], **summarize(ts)}
    del items
    return out


def host_conversion_ms(frames_u8: np.ndarray, runs: int = 15) -> float:
    """Median ms of the host route a float-input graph needs: uint8 BGR NHWC frames -> float32 NCHW RGB / 255."""
    from export.onnx_export import to_graph_input

    to_graph_input(frames_u8, "float32_nchw", "rgb")
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        to_graph_input(frames_u8, "float32_nchw", "rgb")
        ts.append(1e3 * (time.perf_counter() - t0))
    return summarize(ts)["p50"]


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
