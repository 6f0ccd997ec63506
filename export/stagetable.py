"""The build's stage table: one row per stage a model went through (a torch model after load,
pruning, a fine-tune or the swap; an ONNX graph per target, form and input size) with its size,
MACs, mAP (export.pipeline's evaluate stages, with ``--data``) and CPU latency, and what the
build derives from the rows: the ``--max-drop`` gate (:func:`check_drop`), the per-step mAP
changes of report.md (:func:`losses`) and a bundle graph entry's accuracy (:func:`accuracy`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from earlap.errors import UserError
from export import pipeline

log = logging.getLogger("export.build")

__all__ = ["StageTable", "check_drop", "losses", "accuracy"]


class StageTable:
    """Rows of the stages of one build (``rows``) and their evaluations by stage name (``evals``).

    ``imgsz``: the main input size; ``threads``/``runs``: onnxruntime threads and timed runs for
    the latency column (0 runs: none); ``data``: the dataset (None: no mAP); ``work``: a scratch
    folder (the torch rows' latency graph); ``device``: where the torch rows are evaluated (the
    graphs run on the CPU, in onnxruntime). ``report_split``: a split every row is evaluated on
    too, for reporting only (``row["report"]``: its mAP; nothing is chosen or fitted on it: the
    per-class thresholds, the INT8 precision and the ``--max-drop`` gate read val); None: none;
    ``report_images``: its first N images (None: all)."""

    def __init__(self, imgsz, threads, runs, data, val_images, workers, work: Path, progress: bool, device: str = "auto",
                 report_split: str | None = None, report_images: int | None = None):
        self.rows: list[dict] = []
        self.imgsz = imgsz
        self.threads = threads
        self.runs = runs
        self.data = data
        self.val_images = val_images
        self.workers = workers
        self.work = work
        self.progress = progress
        self.device = device
        self.evals: dict[str, object] = {}
        self.act = None  # activation of the exported model (graph rows)
        self.report_split = report_split if data is not None else None
        self.report_images = report_images

    def _report(self, ev) -> dict | None:
        if ev is None:
            return None
        return {"split": self.report_split, "images": int(ev.n_images), "map50": float(ev.map50), "map50_95": float(ev.map)}

    def eval_torch(self, model, report: bool = False):
        """mAP of a torch model on val, or (``report``) on the report split (None without data or
        without a report split)."""
        split = self.report_split if report else "val"
        if self.data is None or split is None:
            return None
        return pipeline.evaluate_model(model, self.data, self.imgsz, workers=self.workers,
                                       max_images=self.report_images if report else self.val_images,
                                       progress=self.progress, device=self.device, split=split)

    def eval_graph(self, path, input_format, channels, names, imgsz=None, optimization: str = "all", report: bool = False):
        """mAP (and the per-class thresholds) of a graph on val at ``imgsz`` (default the main size), or
        (``report``) on the report split, where no thresholds are fitted. ``optimization="disable"``
        evaluates Q/DQ as float arithmetic: what the graph computes on a CPU where its form is exact."""
        split = self.report_split if report else "val"
        if self.data is None or split is None:
            return None
        return pipeline.evaluate_graph(path, self.data, imgsz or self.imgsz, input_format=input_format, channels=channels,
                                       names=names, threads=self.threads, workers=self.workers,
                                       max_images=self.report_images if report else self.val_images,
                                       progress=self.progress, optimization=optimization, split=split,
                                       thresholds=not report)

    def torch_latency(self, model):
        from export.onnx_export import save_onnx
        from export.report import latency_ms

        if self.runs <= 0:
            return None
        p = self.work / "latency.onnx"
        save_onnx(pipeline.core_graph(model, self.imgsz), p)
        try:
            return latency_ms(p, self.runs, self.threads)
        finally:
            p.unlink(missing_ok=True)

    def add_torch(self, name: str, model, checked: bool, finetune: dict | None = None, report: bool = True):
        """A torch stage's row; ``finetune``: the record of the fine-tune that made it (its epochs'
        val mAP, export.pipeline.finetune's ``record``); ``report`` False: not on the report split
        (a model a fine-tune is about to change: on val only)."""
        from export.prune import count_macs, count_params

        t0 = time.time()
        ev = self.eval_torch(model)
        rep = self._report(self.eval_torch(model, report=True)) if report else None
        row = {
            "stage": name, "kind": "torch", "act": str(model.act), "params": count_params(model),
            "gmacs": count_macs(model, self.imgsz) / 1e9, "file": None,
            "size_mb": count_params(model) * 4 / 1e6,
            "map50": None if ev is None else float(ev.map50), "map50_95": None if ev is None else float(ev.map),
            "latency_ms": self.torch_latency(model), "checked": bool(checked),
        }
        if rep is not None:
            row["report"] = rep
        if finetune:
            row["finetune"] = finetune
        self.rows.append(row)
        self.evals[name] = ev
        log.info("stage %-28s params %s  mAP50 %s  mAP50-95 %s%s  latency %s ms  (%.0fs)", name, f"{row['params']:,}",
                 _f4(row["map50"]), _f4(row["map50_95"]), _rep(rep), _f1(row["latency_ms"]), time.time() - t0)
        return row

    def add_graph(self, name: str, path: Path, input_format, channels, names, params, gmacs, *, imgsz=None,
                  checked: bool = True, exact_here: bool = True):
        from export.report import latency_ms

        t0 = time.time()
        ev = self.eval_graph(path, input_format, channels, names, imgsz, "all" if exact_here else "disable")
        rep = self._report(self.eval_graph(path, input_format, channels, names, imgsz, "all" if exact_here else "disable",
                                           report=True))
        row = {
            "stage": name, "kind": "onnx", "act": self.act, "params": params, "gmacs": gmacs, "file": path.name,
            "size_mb": path.stat().st_size / 1e6,
            "map50": None if ev is None else float(ev.map50), "map50_95": None if ev is None else float(ev.map),
            "latency_ms": latency_ms(path, self.runs, self.threads), "checked": bool(checked),
            "imgsz": list(imgsz or self.imgsz), "evaluated_as": "fused" if exact_here else "qdq-reference",
        }
        if rep is not None:
            row["report"] = rep
        self.rows.append(row)
        self.evals[name] = ev
        log.info("stage %-28s %s  %.2f MB  mAP50 %s  mAP50-95 %s%s  latency %s ms  (%.0fs)", name, path.name, row["size_mb"],
                 _f4(row["map50"]), _f4(row["map50_95"]), _rep(rep), _f1(row["latency_ms"]), time.time() - t0)
        return row


def _f4(v):
    return "-" if v is None else f"{v:.4f}"


def _rep(rep):
    return "" if rep is None else f"  ({rep['split']}: mAP50 {rep['map50']:.4f}, mAP50-95 {rep['map50_95']:.4f})"


def _f1(v):
    return "-" if v is None else f"{v:.1f}"


def check_drop(stages: StageTable, max_drop: float | None) -> None:
    """One-line UserError when a deliverable (``checked``) row's mAP50 is more than ``max_drop``
    points below the original's (the first row)."""
    if max_drop is None or not stages.rows or stages.rows[0]["map50"] is None:
        return
    ref = stages.rows[0]["map50"]
    for row in stages.rows[1:]:
        if not row["checked"] or row["map50"] is None:
            continue
        drop = 100.0 * (ref - row["map50"])
        if drop > max_drop:
            raise UserError(
                f"stage '{row['stage']}' has mAP50 {row['map50']:.4f}, {drop:.2f} points below the original's {ref:.4f} "
                f"(--max-drop {max_drop:g}); no bundle written: fine-tune longer (--epochs), prune less, or keep layers in float"
            )


def losses(rows: list[dict]) -> list[tuple[str, float]]:
    """mAP50 change of each step, in points (the main input size; other rungs trade accuracy for speed
    by design and are not export losses)."""
    main = next((r["imgsz"] for r in rows if r.get("imgsz")), None)
    rows = [r for r in rows if r.get("imgsz") in (None, main)]
    out = []
    by = {r["stage"]: r for r in rows}
    prev = None
    for r in rows:
        if r["map50"] is None:
            continue
        if r["kind"] == "onnx" and r["stage"] != "FP32 ONNX":
            base = by.get("FP32 ONNX")
            if base and base["map50"] is not None:
                out.append((f"{r['stage']} vs FP32 ONNX", 100.0 * (r["map50"] - base["map50"])))
            continue
        if prev is not None:
            out.append((f"{prev['stage']} -> {r['stage']}", 100.0 * (r["map50"] - prev["map50"])))
        prev = r
    if rows and rows[0]["map50"] is not None:
        for r in rows[1:]:
            if r["kind"] == "onnx" and r["map50"] is not None and r["stage"] != "FP32 ONNX":
                out.append((f"original -> {r['stage']} (total)", 100.0 * (r["map50"] - rows[0]["map50"])))
    return out


def accuracy(stages: StageTable, row: dict) -> dict:
    """``accuracy`` and ``thresholds`` of a graph entry from its stage row (nothing without --data)."""
    ev = stages.evals.get(row["stage"])
    if ev is None:
        return {}
    acc = {"split": "val", "images": int(ev.n_images), "map50": float(ev.map50), "map50_95": float(ev.map),
           "evaluated_as": row.get("evaluated_as", "fused")}
    out = {"accuracy": acc, "thresholds": dict(ev.thresholds)}
    if row.get("report"):
        out["report"] = {**row["report"], "evaluated_as": row.get("evaluated_as", "fused")}
    return out
