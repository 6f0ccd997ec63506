"""The detector runtime (f1): bundle in, ``Detections`` per frame out.

::

    det = Detector("bundles/demo", target="cpu", threads=2)
    dets = det([frame_a, frame_b])          # list of Detections, boxes in each frame's pixels
    out = det.raw(batch)                    # (N, anchors, 5 + nc) graph output, for benchmarks and eval

Loading checks the bundle (schema, sha256 of every file), opens ONE session on the graph for the
target, and checks the graph's input and output names, shapes and dtypes against ``bundle.json``;
each failure is a one-line :class:`earlap.errors.UserError` at load time. A call letterboxes the
frames into preallocated batch slots (``edge.preprocess``), runs the graph in chunks of its static
batch (the last chunk padded), decodes, applies the per-class thresholds and class-aware NMS
(``edge.postprocess``) and maps boxes back to source pixels.

Targets: ``cpu`` (the fastest graph of the rung that is right for this CPU, see below; CPU
provider), ``reference`` (the fp32 graph on CPU), ``tensorrt`` (the TensorRT QDQ graph on
onnxruntime's TensorRT EP, CUDA EP for the rest), ``cuda`` (the fp32 graph on the CUDA EP).
``providers`` overrides the execution providers; ``backend="tensorrt"`` runs a native TensorRT
engine instead. ``graph="KEY"`` pins one graph of the bundle; ``size=(W, H)`` picks a rung of a
ladder bundle (default: the bundle's main input size).

Choosing the cpu graph (:func:`cpu_candidates`): among the rung's cpu graphs and its fp32
reference, a graph is a candidate when it is right for this CPU (its ``isa`` label names one of the
host's instruction sets, :func:`edge.isa.host_isa`; an INT8 form that may saturate here is not)
and the bundle vouches for its accuracy (its recorded mAP50 is at most
``selection.max_drop_points`` below the rung's fp32 graph). With more than one candidate each is
timed (a few runs after a warm-up) and the fastest is kept: FP32 when no INT8 form is faster on
this CPU. What was chosen and why is logged and kept in ``selection`` (the daemon's summary).

A Detector is not thread-safe: one per inference thread.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from earlap.errors import UserError
from edge.backends.base import Runner, TensorSpec
from edge.backends import loader_for
from edge.bundle import Bundle, GraphEntry, load_bundle
from edge.isa import describe as describe_isa
from edge.isa import host_isa
from edge.letterbox import Letterbox
from edge.postprocess import postprocess
from edge.preprocess import Preprocessor, check_image
from edge.types import Detections, Frame, FrameError

log = logging.getLogger(__name__)

#: target -> (bundle graph target, default execution providers)
TARGETS: dict[str, tuple[str, list[str]]] = {
    "cpu": ("cpu", ["cpu"]),
    "reference": ("reference", ["cpu"]),
    "tensorrt": ("tensorrt", ["tensorrt", "cuda"]),
    "cuda": ("reference", ["cuda"]),  # no reference graph: the cpu graph (CUDA EP runs QDQ too, slower)
}


@dataclass
class DetectorStats:
    """Running totals since the detector was made (the daemon's metrics read them)."""

    frames: int = 0  # frames detected
    rejected: int = 0  # bad frames skipped (skip_bad=True)
    batches: int = 0  # graph runs
    pre_s: float = 0.0
    infer_s: float = 0.0
    post_s: float = 0.0


def expected_anchor_count(width: int, height: int, strides: Sequence[int], anchors_px) -> int:
    """Rows of the decoded output: sum over levels of na * (H / s) * (W / s)."""
    total = 0
    for s, level in zip(strides, anchors_px):
        if width % s or height % s:
            raise UserError(f"bundle input {width}x{height} is not a multiple of stride {s}; rebuild the bundle with a valid --imgsz")
        total += len(level) * (width // s) * (height // s)
    return total


def _dims_match(actual: tuple, expected: tuple, free_batch: bool = True) -> bool:
    if len(actual) != len(expected):
        return False
    for i, (a, e) in enumerate(zip(actual, expected)):
        if isinstance(a, int):
            if a != e:
                return False
        elif not (free_batch and i == 0):  # a symbolic dimension is only tolerated for the batch
            return False
    return True


def check_graph_io(runner: Runner, graph: GraphEntry, bundle: Bundle, where: str) -> tuple[tuple, tuple]:
    """The graph's input/output against bundle.json; returns (input shape, output shape) as bundle.json says."""
    info = bundle.info
    (w, h), b = bundle.size(graph), graph.batch
    if graph.input_format == "uint8_nhwc":
        in_shape, in_dtype = (b, h, w, 3), np.dtype(np.uint8)
    else:
        in_shape, in_dtype = (b, 3, h, w), np.dtype(np.float32)
    rows = expected_anchor_count(w, h, info.model.strides, info.model.anchors_px)
    out_shape = (b, rows, 5 + info.model.nc)

    def fail(what: str, spec: TensorSpec | None, want: str):
        got = spec.describe() if spec is not None else "none"
        raise UserError(f"{where}: {what} is {got} but bundle.json says {want}; the graph and bundle.json disagree: rebuild the bundle")

    ins = runner.inputs
    if len(ins) != 1:
        raise UserError(f"{where}: the graph has {len(ins)} inputs ({', '.join(s.name for s in ins)}), expected one; rebuild the bundle")
    want_in = f"{graph.input_name} {in_dtype.name}[{'x'.join(map(str, in_shape))}] ({graph.input_format})"
    spec = ins[0]
    if spec.name != graph.input_name or spec.dtype != in_dtype or not _dims_match(spec.shape, in_shape):
        fail("input", spec, want_in)
    outs = {s.name: s for s in runner.outputs}
    want_out = f"{graph.output_name} float32[{'x'.join(map(str, out_shape))}]"
    spec = outs.get(graph.output_name)
    if spec is None:
        raise UserError(
            f"{where}: the graph has no output {graph.output_name!r} (it has: {', '.join(outs)}); rebuild the bundle"
        )
    # Symbolic output dimensions (shape inference stopped short) are proven by the warm-up run instead.
    if spec.dtype != np.float32 or len(spec.shape) != 3 or any(
        isinstance(d, int) and d != e for d, e in zip(spec.shape, out_shape)
    ):
        fail("output", spec, want_out)
    return in_shape, out_shape


def cpu_candidates(bundle: Bundle, size: tuple[int, int], isa) -> tuple[list[str], list[dict]]:
    """The keys of the graphs at ``size`` that the ``cpu`` target may run on a host with ``isa``
    (fp32 reference first), and a record per graph (``key, form, precision, map50, status``)."""
    graphs = bundle.graphs_at(size)
    ref = next((g for g in graphs.values() if g.target == "reference"), None)
    ref_map = ref.accuracy.map50 if ref is not None and ref.accuracy is not None else None
    max_drop = bundle.info.selection.max_drop_points
    host = set(isa)
    keys, rows = [], []
    order = sorted(graphs, key=lambda k: (graphs[k].target != "reference", k))
    for key in order:
        g = graphs[key]
        if g.target not in ("cpu", "reference"):
            continue
        row = {"key": key, "form": g.form or g.precision, "precision": g.precision,
               "map50": None if g.accuracy is None else round(g.accuracy.map50, 4), "status": "candidate"}
        if g.isa and not host & set(g.isa):
            row["status"] = f"skipped: not right for this CPU (made for {', '.join(g.isa)})"
        elif g.precision != "fp32" and ref_map is not None and g.accuracy is not None and \
                100.0 * (ref_map - g.accuracy.map50) > max_drop:
            row["status"] = (f"skipped: mAP50 {g.accuracy.map50:.4f} is {100 * (ref_map - g.accuracy.map50):.2f} points below "
                             f"the fp32 graph's (bundle allows {max_drop:g})")
        else:
            keys.append(key)
        rows.append(row)
    return keys, rows


def _threshold_array(bundle: Bundle, thresholds, graph: GraphEntry | None = None) -> np.ndarray:
    names = bundle.names
    if graph is not None and graph.thresholds:  # the t_l fitted for this graph (a ladder rung, a form)
        base = np.array([graph.thresholds.get(n, t) for n, t in zip(names, bundle.threshold_array())], np.float32)
    else:
        base = bundle.threshold_array()
    if thresholds is None:
        return base
    if isinstance(thresholds, (int, float)):
        t = np.full(len(names), float(thresholds), np.float32)
    elif isinstance(thresholds, Mapping):
        unknown = sorted(set(thresholds) - set(names))
        if unknown:
            raise UserError(f"thresholds for unknown classes {unknown}; the bundle's classes are {names}")
        t = np.array([thresholds.get(n, base[i]) for i, n in enumerate(names)], np.float32)
    else:
        t = np.asarray(thresholds, dtype=np.float32).reshape(-1)
        if t.shape[0] != len(names):
            raise UserError(f"thresholds has {t.shape[0]} values, the bundle has {len(names)} classes")
    if not np.all((t >= 0) & (t <= 1)):
        raise UserError(f"thresholds must be in [0, 1], got {t.tolist()}")
    return t.astype(np.float32)


class Detector:
    """One bundle graph, one session, preallocated buffers; see the module docstring."""

    def __init__(
        self,
        bundle_dir: str | os.PathLike,
        target: str = "cpu",
        providers: Sequence | None = None,
        threads: int | None = None,
        *,
        spinning: bool = False,
        allow_fallback: bool = False,
        backend: str = "ort",
        engine: str | os.PathLike | None = None,
        trt_fp16: bool = True,
        trt_int8: bool | None = None,
        trt_cache_dir: str | os.PathLike | None = None,
        trt_workspace_gb: float | None = None,
        device_id: int = 0,
        thresholds=None,
        iou: float | None = None,
        max_det: int | None = None,
        multi_label: bool = False,
        max_candidates: int = 30000,
        optimization: str = "all",
        verify: bool = True,
        warmup: bool = True,
        graph: str | None = None,
        size: tuple[int, int] | None = None,
        isa=None,
        selection_runs: int = 9,
    ):
        if target not in TARGETS:
            raise UserError(f"unknown detector target {target!r}; use one of {', '.join(TARGETS)}")
        self.bundle = load_bundle(bundle_dir, verify=verify)
        graph_target, default_providers = TARGETS[target]
        self.target = target
        self.isa = frozenset(isa) if isa is not None else host_isa()
        info = self.bundle.info
        rungs = self.bundle.rungs()
        if size is not None:
            size = (int(size[0]), int(size[1]))
            if size not in rungs:
                raise UserError(f"bundle {self.bundle.root} has no graphs at {size[0]}x{size[1]} "
                                f"(its sizes: {', '.join(f'{w}x{h}' for w, h in rungs)})")
        main = (info.input.width, info.input.height)
        size = size or (main if main in rungs else rungs[0])
        self.selection: dict = {"host_isa": sorted(self.isa), "host": describe_isa(self.isa)}
        if graph is not None:
            if graph not in info.graphs:
                raise UserError(f"bundle {self.bundle.root}: no graph {graph!r} (it has: {', '.join(info.graphs)}); "
                                "fix detector.graph in the config")
            keys = [graph]
            g = info.graphs[graph]
            self.selection["reason"] = "pinned by the configuration"
            if g.isa and not self.isa & set(g.isa):
                log.warning("detector: pinned graph %s (%s) is not labelled for this CPU (%s; labelled for %s): "
                            "it may compute something else here", graph, g.form, describe_isa(self.isa), ", ".join(g.isa))
        elif target == "cpu" and backend == "ort" and providers is None:
            keys, rows = cpu_candidates(self.bundle, size, self.isa)
            self.selection["candidates"] = rows
            if not keys:  # nothing labelled for this CPU: the old rule (the cpu graph, else the reference)
                keys = [self.bundle.key_of(self._by_target(size, "cpu"))]
                self.selection["reason"] = "no graph of the bundle is labelled for this CPU"
            elif len(keys) == 1:
                self.selection["reason"] = "the only graph of its rung that is right for this CPU"
        else:
            if target == "cuda" and not any(g.target == "reference" for g in self.bundle.graphs_at(size).values()):
                graph_target = "cpu"
            keys = [self.bundle.key_of(self._by_target(size, graph_target))]

        if backend not in ("ort", "tensorrt"):
            raise UserError(f"unknown detector backend {backend!r}; use 'ort' (onnxruntime) or 'tensorrt' (native engine)")

        def open_graph(key: str):
            entry = info.graphs[key]
            loader = loader_for(self.bundle, entry, backend, providers=providers if providers is not None else default_providers,
                                threads=threads, spinning=spinning, optimization=optimization, allow_fallback=allow_fallback,
                                device_id=device_id, engine=engine, trt_fp16=trt_fp16, trt_int8=trt_int8,
                                trt_cache_dir=trt_cache_dir, trt_workspace_gb=trt_workspace_gb)
            runner = loader()
            try:
                shapes = check_graph_io(runner, entry, self.bundle, f"{self.bundle.root}/bundle.json: graphs: {entry.file}")
            except BaseException:
                runner.close()
                raise
            return entry, runner, shapes

        if len(keys) == 1:
            self.graph, self.runner, (self.input_shape, self.output_shape) = open_graph(keys[0])
            self.selection.setdefault("reason", "the only candidate")
        else:
            self.graph, self.runner, (self.input_shape, self.output_shape) = self._fastest(keys, open_graph, selection_runs)
        self.graph_key = self.bundle.key_of(self.graph)
        self.selection["chosen"] = self.graph_key
        self.graph_path = self.bundle.path(self.graph)

        self.names: tuple[str, ...] = tuple(self.bundle.names)
        self.nc = info.model.nc
        self.width, self.height = self.bundle.size(self.graph)
        self.batch = self.graph.batch
        self.thresholds = _threshold_array(self.bundle, thresholds, self.graph)
        self.iou = float(info.nms.iou if iou is None else iou)
        self.max_det = int(info.nms.max_det if max_det is None else max_det)
        if not 0.0 < self.iou <= 1.0 or self.max_det < 1 or max_candidates < 1:
            raise UserError(f"iou must be in (0, 1] and max_det, max_candidates >= 1; got {self.iou}, {self.max_det}, {max_candidates}")
        self.multi_label = bool(multi_label)
        self.max_candidates = int(max_candidates)
        self.pre = Preprocessor(
            self.width,
            self.height,
            self.batch,
            self.graph.input_format,
            self.graph.channels,
            info.input.pad_value,
            info.input.interpolation,
        )
        self._pad = None  # raw(): a zeroed chunk for padding, made on first need
        self.stats = DetectorStats()
        self.last_timing: dict[str, float] = {}
        if warmup:  # first run allocates onnxruntime's arena; also proves the output shape
            self._run(self.pre.buffer)
        log.info(
            "detector: %s (%s, %s %s, batch %d, %dx%d) on %s; %s",
            self.graph.file,
            self.graph.form or self.graph.precision,
            self.graph.input_format,
            self.graph.channels,
            self.batch,
            self.width,
            self.height,
            self.runner.name,
            self.selection_line(),
        )

    def _by_target(self, size, target: str) -> GraphEntry:
        """The rung's graph for ``target`` (its own, else for ``cpu`` the fp32 reference)."""
        graphs = self.bundle.graphs_at(size)
        for want in (target, "reference") if target == "cpu" else (target,):
            for g in graphs.values():
                if g.target == want:
                    return g
        raise UserError(
            f"bundle {self.bundle.root} has no graph for target {target!r} at {size[0]}x{size[1]} "
            f"(it has: {', '.join(graphs)}); rebuild it with edge-export build --targets ..."
        )

    #: candidates within this factor of the fastest median count as equally fast (timing noise): of
    #: those, the most accurate is taken (the fp32 graph on a tie)
    SPEED_TIE = 1.05

    def _fastest(self, keys, open_graph, runs: int):
        """Open every candidate, time them interleaved (two warm-ups each, then ``runs`` rounds of one
        run of each, so load that comes and goes hits all alike), keep the fastest: of those within
        ``SPEED_TIE`` of the fastest median, the most accurate."""
        rows = {r["key"]: r for r in self.selection.get("candidates", [])}
        opened = []
        try:
            for key in keys:
                entry, runner, shapes = open_graph(key)
                dtype = np.uint8 if entry.input_format == "uint8_nhwc" else np.float32
                x = np.full(shapes[0], 114 if dtype == np.uint8 else 114 / 255.0, dtype)
                opened.append([key, entry, runner, shapes, x, []])
            for _ in range(2):
                for o in opened:
                    o[2].run(o[4])
            for _ in range(max(1, runs)):
                for o in opened:
                    t0 = time.perf_counter()
                    o[2].run(o[4])
                    o[5].append(time.perf_counter() - t0)
        except BaseException:
            for o in opened:
                o[2].close()
            raise
        med = {o[0]: 1e3 * float(np.median(o[5])) for o in opened}
        fastest = min(med.values())
        acc = {o[0]: (o[1].accuracy.map50 if o[1].accuracy is not None else -1.0, o[1].precision == "fp32") for o in opened}
        tied = [k for k in med if med[k] <= self.SPEED_TIE * fastest]
        key = max(tied, key=lambda k: (acc[k], -med[k]))
        chosen = next(o for o in opened if o[0] == key)
        for o in opened:
            if o is not chosen:
                o[2].close()
            if o[0] in rows:
                rows[o[0]]["median_ms"] = round(med[o[0]], 3)
                rows[o[0]]["status"] = "chosen" if o[0] == key else ("as fast, less accurate" if o[0] in tied else "slower")
        ms = med[key]
        fp32 = next((k for k in med if rows.get(k, {}).get("precision") == "fp32"), None)
        entry = chosen[1]
        if entry.precision == "fp32":
            self.selection["reason"] = ("fastest on this CPU (no INT8 form right for it is faster)" if ms == fastest else
                                        f"as fast as the fastest within {100 * (self.SPEED_TIE - 1):.0f} % and more accurate")
        elif fp32 is not None:
            self.selection["reason"] = f"fastest on this CPU ({med[fp32] / ms:.2f}x the fp32 graph)"
        else:
            self.selection["reason"] = "fastest on this CPU"
        return entry, chosen[2], chosen[3]

    def selection_line(self) -> str:
        """One line: what was chosen, why, and what was not."""
        sel = self.selection
        parts = [f"chosen {sel.get('chosen')}: {sel.get('reason', '')}"]
        for r in sel.get("candidates", []):
            if r["key"] == sel.get("chosen"):
                continue
            t = f" {r['median_ms']:.1f} ms:" if r.get("median_ms") is not None else ""
            parts.append(f"{r['key']} ({r['form']}){t} {r['status']}")
        return "; ".join(parts) + f" [CPU: {sel.get('host')}]"

    # ------------------------------------------------------------------ public API

    @property
    def providers(self) -> list[str]:
        return self.runner.providers

    def __call__(self, frames, skip_bad: bool = False) -> list[Detections | None]:
        return self.detect(frames, skip_bad=skip_bad)

    def detect(self, frames, skip_bad: bool = False) -> list[Detections | None]:
        """Detections for each frame (``Frame`` or (H, W, 3) uint8 BGR array), in order.

        A bad frame raises a one-line :class:`FrameError`, or with ``skip_bad`` gives ``None`` in its
        place and counts in ``stats.rejected`` (the daemon's hot loop never dies of one frame).
        """
        if isinstance(frames, (Frame, np.ndarray)) or frames is None:
            frames = [frames]
        results: list[Detections | None] = [None] * len(frames)
        good: list[tuple[int, Frame, np.ndarray]] = []
        for i, f in enumerate(frames):
            try:
                frame = f if isinstance(f, Frame) else Frame("", f)
                where = f"frame {i}" + (f" (camera {frame.camera!r}, seq {frame.seq})" if frame.camera else "")
                good.append((i, frame, check_image(frame.image, where)))
            except FrameError:
                if not skip_bad:
                    raise
                self.stats.rejected += 1
                log.debug("rejected frame %d", i, exc_info=True)
        pre = infer = post = pre_cpu = post_cpu = 0.0
        clock, cpu = time.perf_counter, time.thread_time
        for start in range(0, len(good), self.batch):
            chunk = good[start : start + self.batch]
            t0, c0 = clock(), cpu()
            geoms = [self.pre.put(slot, img) for slot, (_, _, img) in enumerate(chunk)]
            t1, c1 = clock(), cpu()
            out = self._run(self.pre.buffer)
            t2, c2 = clock(), cpu()
            for slot, (i, frame, _) in enumerate(chunk):
                boxes, scores, classes = self._post(out[slot], geoms[slot])
                results[i] = Detections(frame.camera, frame.stamp, boxes, scores, classes, frame, self.names)
            t3, c3 = clock(), cpu()
            pre, infer, post = pre + t1 - t0, infer + t2 - t1, post + t3 - t2
            pre_cpu, post_cpu = pre_cpu + c1 - c0, post_cpu + c3 - c2
        self.stats.frames += len(good)
        self.stats.pre_s += pre
        self.stats.infer_s += infer
        self.stats.post_s += post
        # wall time per stage, and this thread's CPU time for pre/post (robust on a shared, busy machine)
        self.last_timing = {
            "frames": len(good),
            "pre_ms": 1e3 * pre,
            "infer_ms": 1e3 * infer,
            "post_ms": 1e3 * post,
            "pre_cpu_ms": 1e3 * pre_cpu,
            "post_cpu_ms": 1e3 * post_cpu,
        }
        return results

    def raw(self, batch: np.ndarray) -> np.ndarray:
        """Run the graph on an (N, ...) tensor already in its input format; returns (N, rows, 5 + nc).

        N may be anything >= 1: it is split into the graph's static batch, the last chunk padded.
        """
        spec = self.input_shape
        x = np.asarray(batch)
        if x.ndim == len(spec) - 1:
            x = x[None]
        if x.shape[1:] != spec[1:] or x.dtype != np.dtype(self._in_dtype) or x.shape[0] < 1:
            raise FrameError(
                f"raw(): batch is {x.dtype}{list(x.shape)}, the graph takes {np.dtype(self._in_dtype).name}[N, {', '.join(map(str, spec[1:]))}]"
            )
        n, b = x.shape[0], self.batch
        outs = []
        for start in range(0, n, b):
            part = x[start : start + b]
            if part.shape[0] < b:
                if self._pad is None:
                    self._pad = np.zeros(spec, self._in_dtype)
                self._pad[: part.shape[0]] = part
                part = self._pad
            outs.append(self._run(np.ascontiguousarray(part))[: min(b, n - start)])
        return outs[0] if len(outs) == 1 else np.concatenate(outs, axis=0)

    def preprocess(self, images) -> tuple[np.ndarray, list[Letterbox]]:
        """The graph input for any number of images: ((N, ...) copy in the graph's format, geometries)."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            images = [images]
        tensors, geoms = [], []
        for start in range(0, len(images), self.batch):
            chunk = images[start : start + self.batch]
            buf, g = self.pre([check_image(im, f"image {start + i}") for i, im in enumerate(chunk)])
            tensors.append(buf[: len(chunk)].copy())
            geoms += g
        return np.concatenate(tensors, axis=0), geoms

    def describe(self) -> dict:
        return {
            "bundle": str(self.bundle.root),
            "graph": self.graph.file,
            "graph_key": self.graph_key,
            "form": self.graph.form or self.graph.precision,
            "map50": None if self.graph.accuracy is None else self.graph.accuracy.map50,
            "selection": self.selection,
            "target": self.target,
            "precision": self.graph.precision,
            "input_format": self.graph.input_format,
            "channels": self.graph.channels,
            "batch": self.batch,
            "input": [self.width, self.height],
            "backend": self.runner.name,
            "providers": self.providers,
            "thresholds": dict(zip(self.names, self.thresholds.tolist())),
            "iou": self.iou,
            "max_det": self.max_det,
        }

    def close(self) -> None:
        self.runner.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # ------------------------------------------------------------------ internals

    @property
    def _in_dtype(self):
        return np.uint8 if self.graph.input_format == "uint8_nhwc" else np.float32

    def _run(self, x: np.ndarray) -> np.ndarray:
        out = self.runner.run(x)
        self.stats.batches += 1
        if out.shape != self.output_shape:
            raise UserError(
                f"{self.graph_path}: the graph returned {list(out.shape)}, bundle.json implies {list(self.output_shape)} "
                "(batch, rows = anchors x grid cells, 5 + nc); rebuild the bundle"
            )
        return out

    def _post(self, output: np.ndarray, geometry: Letterbox | None):
        return postprocess(
            output,
            self.thresholds,
            geometry,
            iou=self.iou,
            max_det=self.max_det,
            multi_label=self.multi_label,
            max_candidates=self.max_candidates,
        )
