"""LiDAR scan files: :func:`read_scan` reads ``.npy`` (N,3)/(N,4) arrays, KITTI ``.bin`` (float32 x y z
intensity) and PCD (ascii or binary; fields x y z [intensity]) into float32 points, with one-line
user errors (:class:`earlap.errors.UserError`) for a file it cannot read.
"""

from __future__ import annotations

import io as _io
import pathlib

import numpy as np

from earlap.errors import UserError

_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
              ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}


def _read_pcd(path: pathlib.Path, raw: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise UserError(f"{path}: PCD header has no DATA line; give a valid PCD file")
        line = raw[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        header[parts[0].upper()] = parts[1:]
        if parts[0].upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npts = int(header.get("POINTS", [str(width * height)])[0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise UserError(f"{path}: bad PCD header ({exc!r}); give a PCD with FIELDS, SIZE, TYPE, WIDTH, DATA") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise UserError(f"{path}: PCD header FIELDS/SIZE/TYPE/COUNT lengths differ; fix the header")
    for f in ("x", "y", "z"):
        if f not in fields:
            raise UserError(f"{path}: PCD has no '{f}' field (fields: {' '.join(fields)}); give a point cloud with x y z")
    cols = {}
    start = 0
    for f, c in zip(fields, counts):
        cols[f] = start
        start += c
    if data_kind == "ascii":
        text = raw[pos:].decode("ascii", errors="replace")
        try:
            arr = np.loadtxt(_io.StringIO(text), dtype=np.float64, ndmin=2) if text.strip() else np.zeros((0, start))
        except ValueError as exc:
            raise UserError(f"{path}: bad PCD ascii data ({exc}); fix or re-export the file") from None
        if arr.shape[1] != start:
            raise UserError(f"{path}: PCD ascii rows have {arr.shape[1]} values, header says {start}; fix the file")
        get = lambda f: arr[:, cols[f]]  # noqa: E731
    elif data_kind == "binary":
        try:
            dtype = np.dtype([(f if c == 1 else f, _PCD_TYPES[(t, s)], (c,) if c > 1 else ()) for f, s, t, c in zip(fields, sizes, types, counts)])
        except KeyError:
            raise UserError(f"{path}: unsupported PCD TYPE/SIZE in {list(zip(types, sizes))}; use F4/F8/U/I fields") from None
        need = npts * dtype.itemsize
        if len(raw) - pos < need:
            raise UserError(f"{path}: PCD binary data is truncated ({len(raw) - pos} bytes, need {need}); re-export the file")
        rec = np.frombuffer(raw, dtype=dtype, count=npts, offset=pos)
        get = lambda f: rec[f].astype(np.float64)  # noqa: E731
    else:
        raise UserError(f"{path}: PCD DATA {data_kind} is not supported; convert to ascii or binary (e.g. pcl_convert_pcd_ascii_binary IN OUT 1)")
    xyz = np.stack([get("x"), get("y"), get("z")], axis=1).astype(np.float32)
    inten = get("intensity").astype(np.float32) if "intensity" in fields else None
    return xyz, inten


def read_scan(path, with_intensity: bool = False):
    """Read a LiDAR scan: ``.npy`` (N,3) or (N,4), KITTI ``.bin`` (float32 x y z i), ``.pcd``
    (ascii or binary; fields x y z [intensity]).

    Returns (N,3) float32 xyz, or ``(xyz, intensity or None)`` with ``with_intensity``. Non-finite
    points are kept: callers drop and count them.
    """
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".bin", ".pcd"):
        raise UserError(f"{path}: unknown scan format {suffix or '(no extension)'!r}; give .npy, .bin (KITTI) or .pcd")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: no such scan file; give an existing .npy, .bin or .pcd") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read scan ({exc.strerror or exc}); give a readable file") from None
    inten = None
    if suffix == ".npy":
        try:
            arr = np.load(_io.BytesIO(raw), allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise UserError(f"{path}: not a readable .npy array ({exc}); save the scan with numpy.save") from None
        if arr.ndim != 2 or arr.shape[1] not in (3, 4) or not np.issubdtype(arr.dtype, np.number):
            raise UserError(f"{path}: scan array has shape {arr.shape} dtype {arr.dtype}; need a numeric (N,3) or (N,4) array")
        xyz = arr[:, :3].astype(np.float32)
        if arr.shape[1] == 4:
            inten = arr[:, 3].astype(np.float32)
    elif suffix == ".bin":
        if len(raw) % 16:
            raise UserError(f"{path}: {len(raw)} bytes is not a multiple of 16; a KITTI .bin holds float32 x y z intensity per point")
        arr = np.frombuffer(raw, dtype="<f4").reshape(-1, 4)
        xyz, inten = arr[:, :3].copy(), arr[:, 3].copy()
    else:
        xyz, inten = _read_pcd(path, raw)
    return (xyz, inten) if with_intensity else xyz
