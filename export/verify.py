"""``edge-export verify DIR``: re-check a bundle as the robot would, then run every graph once.

1. ``bundle.json`` against the schema and every file against its sha256 (:func:`edge.bundle.load_bundle`;
   a tampered or missing file is a one-line error, exit 2);
2. each graph's metadata (class names, image size, input format) and I/O shapes against ``bundle.json``;
3. each graph run once on the same letterboxed frame (``--image``, else a fixed synthetic one) and
   compared with the FP32 graph: detection scores (objectness x class) must be finite and their mean
   absolute difference within ``--tol``. Exit 1 if any check fails.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from calib.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", metavar="DIR", help="bundle folder written by edge-export build")
    p.add_argument("--image", metavar="FILE", help="run the graphs on this image (letterboxed), default: a synthetic frame")
    p.add_argument("--tol", type=float, default=0.05, help="max mean |score difference| vs the FP32 graph (default 0.05)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")


def _frame(path, w: int, h: int) -> np.ndarray:
    import cv2

    from edge.letterbox import letterbox

    if path:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise UserError(f"--image {path}: cannot be read as an image; give a .jpg/.png file")
    else:
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8), (0, 0), 3)
    out, _ = letterbox(img, w, h)
    return out[None]


def expected_rows(strides, na: int, w: int, h: int) -> int:
    return int(sum(na * (h // s) * (w // s) for s in strides))


def verify(root, image=None, tol: float = 0.05, threads: int = 2) -> tuple[bool, list[str]]:
    """Returns (ok, report lines)."""
    import onnx

    from edge.bundle import load_bundle
    from export.onnx_export import INPUT_NAME, ort_session, read_metadata, to_graph_input

    b = load_bundle(root, verify=True)
    info = b.info
    lines = [f"{root}: schema {info.schema_} v{info.schema_version}, {len(info.graphs)} graph(s), "
             f"{len(info.files)} other file(s): sha256 ok"]
    ok = True
    nc = info.model.nc
    na = len(info.model.anchors_px[0])
    outs = {}
    refs = {}  # rung size -> key of its fp32 graph
    for key, g in info.graphs.items():
        w, h = b.size(g)
        n_rows = expected_rows(info.model.strides, na, w, h)
        frame = _frame(image, w, h)
        if g.target == "reference":
            refs[(w, h)] = key
        path = b.path(g)
        proto = onnx.load(str(path), load_external_data=False)
        md = read_metadata(proto)
        problems = []
        if md.get("names") and json.loads(md["names"]) != list(info.model.names):
            problems.append("class names differ from bundle.json")
        if md.get("imgsz") and json.loads(md["imgsz"]) != [w, h]:
            problems.append(f"imgsz {md['imgsz']} differs from bundle.json {w}x{h}")
        if md.get("input_format") and md["input_format"] != g.input_format:
            problems.append(f"input_format {md['input_format']} differs from bundle.json {g.input_format}")
        sess = ort_session(path, threads=threads)
        inp = sess.get_inputs()[0]
        want = [1, h, w, 3] if g.input_format == "uint8_nhwc" else [1, 3, h, w]
        if list(inp.shape) != want or inp.name != g.input_name:
            problems.append(f"input {inp.name} {inp.shape}, expected {g.input_name} {want}")
        y = sess.run(None, {INPUT_NAME: to_graph_input(frame, g.input_format, g.channels)})[0]
        if list(y.shape) != [1, n_rows, nc + 5]:
            problems.append(f"output shape {list(y.shape)}, expected [1, {n_rows}, {nc + 5}]")
        elif not np.all(np.isfinite(y)):
            problems.append("output has non-finite values")
        else:
            outs[key] = y
        if problems:
            ok = False
            lines.append(f"  {key:9s} {g.file}: FAIL: " + "; ".join(problems))
        else:
            lines.append(f"  {key:9s} {g.file}: {g.precision} {g.input_format} {g.channels}: runs, output {list(y.shape)}")
    for key, y in outs.items():
        rk = refs.get(b.size(info.graphs[key]))
        if rk is None or rk == key or rk not in outs:
            continue
        ref = outs[rk]
        sref = ref[0, :, 4:5] * ref[0, :, 5:]
        s = y[0, :, 4:5] * y[0, :, 5:]
        d = np.abs(s - sref)
        obj = np.abs(y[0, :, 4] - ref[0, :, 4])
        verdict = "ok" if float(d.mean()) <= tol else "FAIL"
        if verdict == "FAIL":
            ok = False
        lines.append(f"  {key:9s} vs {rk}: score |diff| mean {d.mean():.2e} max {d.max():.3f}, objectness |diff| max {obj.max():.3f}: {verdict}")
    return ok, lines


def run(args) -> int:
    root = Path(args.bundle)
    ok, lines = verify(root, args.image, args.tol, args.threads)
    print("\n".join(lines))
    print("verify: ok" if ok else "verify: FAILED")
    return 0 if ok else 1
