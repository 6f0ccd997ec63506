"""The suite's PNG plots, drawn from a results dict with matplotlib's object API on the Agg canvas.

``latency_stages.png`` (:func:`plot_stages`: per-frame p50 of each stage, p90 whiskers, one panel
per model and size), ``accuracy_latency.png`` (:func:`plot_accuracy` of :func:`accuracy_points`,
only when a dataset gave mAP columns) and ``e2e_rate_gap.png`` (:func:`plot_e2e`: per-camera rate in
a sliding 2-s window and every gap between detections, over the daemon run). Each returns the PNG's
bytes; :func:`bench.report.write_outputs` writes them. No pyplot, no global backend switch.
"""

from __future__ import annotations

import io

from bench.tables import by_model, size_text

__all__ = ["plot_stages", "plot_accuracy", "plot_e2e", "accuracy_points"]


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def plot_stages(rows: list[dict]) -> bytes:
    """Per-frame p50 (p90 whisker) of every stage, one panel per model/size, one bar per threads x batch."""
    import numpy as np

    groups = by_model(rows)
    fig = _figure(10, 2.2 + 2.6 * len(groups))
    for i, ((model, imgsz), rs) in enumerate(groups.items()):
        ax = fig.add_subplot(len(groups), 1, i + 1)
        stages = list(dict.fromkeys(r["stage"] for r in rs))
        labels = {r["stage"]: r["label"] for r in rs}
        configs = sorted({(r["threads"], r["batch"]) for r in rs})
        hbar = 0.8 / max(len(configs), 1)
        for j, (t, b) in enumerate(configs):
            ys, xs, errs = [], [], []
            for k, s in enumerate(stages):
                r = next((r for r in rs if r["stage"] == s and r["threads"] == t and r["batch"] == b), None)
                if r is None:
                    continue
                ys.append(k + (j - (len(configs) - 1) / 2) * hbar)
                xs.append(r["p50_ms"] / b)
                errs.append(max(0.0, (r["p90_ms"] - r["p50_ms"]) / b))
            tl = r.get("threads_label", t) if rs else t
            ax.barh(ys, xs, height=hbar * 0.9, xerr=[[0.0] * len(errs), errs], capsize=2, label=f"{tl} thread(s), batch {b}")
        ax.set_yticks(np.arange(len(stages)))
        ax.set_yticklabels([labels[s] for s in stages], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("ms per frame (p50; whisker to p90)")
        ax.set_title(f"{model}, {size_text(imgsz)}", fontsize=10)
        ax.grid(axis="x", alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def plot_accuracy(points: list[dict]) -> bytes:
    """mAP50 against per-frame latency: ``points`` = [{"label", "latency_ms", "map50"}]."""
    fig = _figure(7, 4.5)
    ax = fig.add_subplot(1, 1, 1)
    for p in points:
        ax.scatter([p["latency_ms"]], [p["map50"]], s=30)
        ax.annotate(p["label"], (p["latency_ms"], p["map50"]), fontsize=7, xytext=(4, 3), textcoords="offset points")
    ax.set_xlabel("latency ms per frame (p50, batch 1, all threads)")
    ax.set_ylabel("mAP50")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def plot_e2e(e: dict) -> bytes:
    """Per-camera rate (sliding 2-s window) and every gap between detections over the run."""
    fig = _figure(10, 6)
    ax1 = fig.add_subplot(2, 1, 1)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax1)
    bar = e.get("bar") or {}
    for cam, s in (e.get("series") or {}).items():
        ax1.plot(s["window_t"], s["rate_hz"], drawstyle="steps-mid", lw=1, label=cam)
        ax2.plot(s["gap_t"], s["gap_ms"], lw=0.8, marker=".", ms=2, label=cam)
    if bar.get("min_rate_hz"):
        ax1.axhline(bar["min_rate_hz"], color="k", ls="--", lw=0.8)
    if bar.get("max_gap_ms"):
        ax2.axhline(bar["max_gap_ms"], color="k", ls="--", lw=0.8)
    ax1.set_ylabel("detections/s (2-s window)")
    ax2.set_ylabel("gap between detections (ms)")
    ax2.set_xlabel("time since start (s)")
    ax1.set_title(f"daemon on the synthetic rig: {e.get('bundle', '')}"[:110], fontsize=9)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=7, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    fig.tight_layout()
    return _png(fig)


def accuracy_points(results: dict) -> list[dict]:
    """The (label, latency, mAP50) points of every stage and bundle row with accuracy, batch 1, most threads."""
    pts = []
    for key in ("stages", "bundles"):
        rows = results.get(key) or []
        rows = rows.get("rows", []) if isinstance(rows, dict) else rows
        if not rows:
            continue
        t = max(r["threads"] for r in rows)
        for r in rows:
            if r.get("map50") is not None and r["batch"] == 1 and r["threads"] == t:
                pts.append({"label": f"{r['model']} {r['stage']}", "latency_ms": r["p50_ms"], "map50": r["map50"]})
    return pts
