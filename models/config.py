"""The project's own model config format: parse, validate, scale, and convert from upstream's.

Two shapes of the same format (docs/models.md, "Config format"):

* a *family file* (``models/cfg/yolov5-p5.yaml``, ``yolov5-p6.yaml``): ``format``, ``family``,
  ``variants`` (name -> ``{depth, width}``), ``anchors`` and ``layers``;
* a *resolved config*: one model, what ``DetectionModel.cfg`` holds and checkpoints store:
  ``format``, ``name``, ``depth``, ``width``, ``nc``, ``act``, ``ch``, ``anchors``, ``layers``.
  A user's own YAML file may be written in this shape too (``nc`` and ``act`` optional there).

A layer row is ``[from, repeats, module, {args}]`` with channel counts and repeats *before* the
depth/width multiples; :func:`parse_layers` applies them exactly as upstream YOLOv5 does
(``repeats -> max(round(repeats * depth), 1)`` when above 1, ``out -> ceil(out * width / 8) * 8``)
and infers every layer's input channels.

:func:`from_upstream_yaml` converts the model dict that upstream YOLOv5 keeps in ``model.yaml``
(and so inside every upstream checkpoint) into a resolved config.
"""

from __future__ import annotations

import copy
import math
import pathlib
from dataclasses import dataclass, field
from typing import Any

import yaml

from earlap.errors import UserError

FORMAT = "earlap.yolov5/1"
CFG_DIR = pathlib.Path(__file__).resolve().parent / "cfg"
ACTS = ("silu", "relu")

_REQUIRED = object()
#: module name -> {arg name: default (or _REQUIRED)}
MODULE_ARGS: dict[str, dict[str, Any]] = {
    "Conv": {"out": _REQUIRED, "k": 1, "s": 1, "p": None, "g": 1},
    "Bottleneck": {"out": _REQUIRED, "shortcut": True},
    "C3": {"out": _REQUIRED, "shortcut": True},
    "SPPF": {"out": _REQUIRED, "k": 5},
    "Upsample": {"scale": 2, "mode": "nearest"},
    "Concat": {"dim": 1},
    "Detect": {},
}


def make_divisible(x: float, divisor: int = 8) -> int:
    """The smallest multiple of ``divisor`` that is >= ``x`` (upstream's channel rounding)."""
    return int(math.ceil(x / divisor) * divisor)


def scale_repeats(n: int, depth: float) -> int:
    """Upstream's depth scaling: ``max(round(n * depth), 1)`` for n > 1 (Python rounding), else n."""
    return max(round(n * depth), 1) if n > 1 else n


@dataclass(frozen=True)
class LayerSpec:
    """One parsed layer: what to build and how it connects (after depth/width scaling)."""

    index: int
    from_: int | tuple[int, ...]  # -1 (previous layer) or absolute layer indices
    repeats: int  # after depth scaling (C3 builds them inside, others as a Sequential)
    module: str
    args: dict = field(compare=False)  # module args with c1/c2 resolved (channels after scaling)
    c_out: int | None  # output channels (None for Detect)

    def args_text(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.args.items() if v is not None)


# ----------------------------------------------------------------------------------------- names

def _family_files() -> list[pathlib.Path]:
    return sorted(CFG_DIR.glob("*.yaml"))


def _read_yaml(path: pathlib.Path) -> Any:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"config file {path} does not exist; give an existing file or one of: {', '.join(known_names())}") from None
    except OSError as exc:
        raise UserError(f"config file {path}: cannot read it ({exc.strerror})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise UserError(f"config file {path}{line}: {problem}; fix the YAML syntax") from None


def _families() -> dict[str, tuple[pathlib.Path, dict]]:
    """variant name -> (family file, raw family dict), read from models/cfg/ on every call."""
    out = {}
    for path in _family_files():
        raw = _read_yaml(path)
        fam = _check_family(raw, str(path))
        for name in fam["variants"]:
            out[name] = (path, fam)
    return out


def known_names() -> list[str]:
    """The built-in config names (yolov5n/s/m/l/x and yolov5n6/s6/m6/l6/x6)."""
    names = []
    for path in _family_files():
        raw = yaml.safe_load(path.read_text()) or {}
        names += list((raw.get("variants") or {}).keys())
    return names


# ------------------------------------------------------------------------------------ validation

def _err(where: str, key: str, msg: str) -> UserError:
    return UserError(f"{where}: {key}: {msg}")


def _number(v, where, key, positive=True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise _err(where, key, f"expected a positive number, got {v!r}")
    return float(v)


def _int(v, where, key, lo=None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo):
        bound = f" >= {lo}" if lo is not None else ""
        raise _err(where, key, f"expected an integer{bound}, got {v!r}")
    return int(v)


def normalize_anchors(anchors, where: str, key: str = "anchors") -> list[list[list[float]]]:
    """Anchors as ``[[ [w, h], ... ] per level]`` in pixels; flat ``[w0, h0, w1, h1, ...]`` rows accepted."""
    if not isinstance(anchors, (list, tuple)) or not anchors:
        raise _err(where, key, f"expected a non-empty list of levels of (w, h) pairs in pixels, got {anchors!r}")
    levels = []
    for li, row in enumerate(anchors):
        if hasattr(row, "tolist"):
            row = row.tolist()
        if not isinstance(row, (list, tuple)) or not row:
            raise _err(where, f"{key}[{li}]", f"expected a list of (w, h) pairs, got {row!r}")
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row):
            if len(row) % 2:
                raise _err(where, f"{key}[{li}]", f"a flat row needs an even count (w, h pairs), got {len(row)} values")
            row = [row[j:j + 2] for j in range(0, len(row), 2)]
        pairs = []
        for ai, pair in enumerate(row):
            if not isinstance(pair, (list, tuple)) or len(pair) != 2:
                raise _err(where, f"{key}[{li}][{ai}]", f"expected a (w, h) pair, got {pair!r}")
            pairs.append([_number(pair[0], where, f"{key}[{li}][{ai}]"), _number(pair[1], where, f"{key}[{li}][{ai}]")])
        levels.append(pairs)
    if len({len(r) for r in levels}) != 1:
        raise _err(where, key, f"every level needs the same number of anchors, got {[len(r) for r in levels]}")
    return levels


def _check_layers(layers, where: str, n_levels: int) -> list[list]:
    if not isinstance(layers, list) or not layers:
        raise _err(where, "layers", "expected a non-empty list of [from, repeats, module, {args}] rows")
    out = []
    for i, row in enumerate(layers):
        key = f"layers[{i}]"
        if not isinstance(row, (list, tuple)) or len(row) != 4:
            raise _err(where, key, f"expected [from, repeats, module, {{args}}], got {row!r}")
        f, n, module, args = row
        if module not in MODULE_ARGS:
            raise _err(where, key, f"unknown module {module!r}; known: {', '.join(MODULE_ARGS)}")
        # from
        srcs = f if isinstance(f, (list, tuple)) else [f]
        if not srcs:
            raise _err(where, key, "from is an empty list")
        norm = []
        for s in srcs:
            s = _int(s, where, f"{key} from")
            a = i + s if s < 0 else s
            if s == -1 and i == 0:
                a = -1
            elif a < 0 or a >= i:
                raise _err(where, f"{key} from", f"{s} does not name an earlier layer (layer {i})")
            norm.append(-1 if s == -1 else a)
        if module in ("Concat", "Detect"):
            if not isinstance(f, (list, tuple)):
                raise _err(where, f"{key} from", f"{module} takes a list of layers, got {f!r}")
            f_out = norm
        else:
            if isinstance(f, (list, tuple)):
                raise _err(where, f"{key} from", f"{module} takes one input, got {f!r}")
            f_out = norm[0]
        n = _int(n, where, f"{key} repeats", lo=1)
        if args is None:
            args = {}
        if not isinstance(args, dict):
            raise _err(where, f"{key} args", f"expected a mapping of argument names, got {args!r}")
        spec = MODULE_ARGS[module]
        unknown = sorted(set(args) - set(spec))
        if unknown:
            raise _err(where, f"{key} args", f"unknown argument(s) {unknown} for {module}; known: {sorted(spec)}")
        full = {}
        for name, default in spec.items():
            v = args.get(name, default)
            if v is _REQUIRED:
                raise _err(where, f"{key} args", f"{module} needs '{name}'")
            if name in ("out", "k", "s", "g", "scale"):
                v = _int(v, where, f"{key} args.{name}", lo=1)
            elif name == "p" and v is not None:
                v = _int(v, where, f"{key} args.p", lo=0)
            elif name == "shortcut" and not isinstance(v, bool):
                raise _err(where, f"{key} args.shortcut", f"expected true or false, got {v!r}")
            elif name == "dim":
                v = _int(v, where, f"{key} args.dim")
            elif name == "mode" and v != "nearest":
                raise _err(where, f"{key} args.mode", f"only 'nearest' is supported, got {v!r}")
            full[name] = v
        if module == "Detect":
            if i != len(layers) - 1:
                raise _err(where, key, "Detect must be the last layer")
            if len(f_out) != n_levels:
                raise _err(where, f"{key} from", f"Detect takes {len(f_out)} levels but anchors has {n_levels} rows")
        if module in ("Concat", "Detect") and n != 1:
            raise _err(where, f"{key} repeats", f"{module} cannot repeat")
        out.append([f_out, n, module, full])
    if out[-1][2] != "Detect":
        raise _err(where, "layers", "the last layer must be Detect")
    return out


def _check_family(raw, where: str) -> dict:
    if not isinstance(raw, dict):
        raise UserError(f"{where}: expected a mapping with format, variants, anchors, layers")
    if raw.get("format") != FORMAT:
        raise _err(where, "format", f"expected {FORMAT!r}, got {raw.get('format')!r}")
    variants = raw.get("variants")
    if not isinstance(variants, dict) or not variants:
        raise _err(where, "variants", "expected a mapping name -> {depth, width}")
    for name, v in variants.items():
        if not isinstance(v, dict) or set(v) != {"depth", "width"}:
            raise _err(where, f"variants.{name}", f"expected {{depth, width}}, got {v!r}")
        _number(v["depth"], where, f"variants.{name}.depth")
        _number(v["width"], where, f"variants.{name}.width")
    anchors = normalize_anchors(raw.get("anchors"), where)
    _check_layers(raw.get("layers"), where, len(anchors))
    return raw


def validate(cfg: dict, where: str = "config") -> dict:
    """Check a resolved config and return a normalized deep copy (raises UserError on any problem)."""
    if not isinstance(cfg, dict):
        raise UserError(f"{where}: expected a config mapping, got {type(cfg).__name__}")
    fmt = cfg.get("format", FORMAT)
    if fmt != FORMAT:
        raise _err(where, "format", f"expected {FORMAT!r}, got {fmt!r}")
    if "variants" in cfg:
        raise _err(where, "variants", "a family file holds several models; give one of its names instead")
    for key in ("depth", "width", "anchors", "layers"):
        if key not in cfg:
            raise _err(where, key, "missing")
    unknown = sorted(set(cfg) - {"format", "name", "family", "depth", "width", "nc", "act", "ch", "anchors", "layers"})
    if unknown:
        raise _err(where, ",".join(unknown), "unknown key(s)")
    anchors = normalize_anchors(cfg["anchors"], where)
    act = cfg.get("act", "silu")
    if act not in ACTS:
        raise _err(where, "act", f"expected one of {', '.join(ACTS)}, got {act!r}")
    out = {
        "format": FORMAT,
        "name": str(cfg.get("name", "custom")),
        "depth": _number(cfg["depth"], where, "depth"),
        "width": _number(cfg["width"], where, "width"),
        "nc": _int(cfg.get("nc", 80), where, "nc", lo=1),
        "act": act,
        "ch": _int(cfg.get("ch", 3), where, "ch", lo=1),
        "anchors": anchors,
        "layers": _check_layers(copy.deepcopy(cfg["layers"]), where, len(anchors)),
    }
    if "family" in cfg:
        out["family"] = str(cfg["family"])
    return out


# -------------------------------------------------------------------------------------- resolve

def resolve(cfg, nc: int | None = None, act: str | None = None, anchors=None,
            depth: float | None = None, width: float | None = None) -> dict:
    """A resolved, validated config from a built-in name, a YAML path (``FILE[:VARIANT]``) or a dict.

    ``nc``, ``act``, ``anchors`` (pixels), ``depth`` and ``width`` override what the config says.
    """
    if isinstance(cfg, dict):
        base, where = dict(cfg), "config"
    elif isinstance(cfg, (str, pathlib.Path)):
        base, where = _load_named(str(cfg))
    else:
        raise UserError(f"config must be a name ({', '.join(known_names())}), a YAML path or a dict, got {type(cfg).__name__}")
    if nc is not None:
        base["nc"] = nc
    if act is not None:
        base["act"] = act
    if anchors is not None:
        base["anchors"] = normalize_anchors(anchors, where, "anchors (argument)")
    if depth is not None:
        base["depth"] = depth
    if width is not None:
        base["width"] = width
    if depth is not None or width is not None:
        base["name"] = "custom"
    return validate(base, where)


def _load_named(text: str) -> tuple[dict, str]:
    fams = _families()
    if text in fams:
        path, fam = fams[text]
        return _variant(fam, text), f"{path.name}:{text}"
    path_text, _, variant = text.partition(":") if text.count(":") == 1 and not text.endswith(":") else (text, "", "")
    path = pathlib.Path(path_text)
    if path.suffix not in (".yaml", ".yml"):
        raise UserError(f"unknown config name {text!r}; known: {', '.join(known_names())} (or a path to a .yaml file)")
    raw = _read_yaml(path)
    where = str(path)
    if isinstance(raw, dict) and "variants" in raw:
        fam = _check_family(raw, where)
        if not variant:
            raise UserError(f"{where}: holds several models ({', '.join(fam['variants'])}); give one as {path}:NAME")
        if variant not in fam["variants"]:
            raise UserError(f"{where}: no variant {variant!r}; it has {', '.join(fam['variants'])}")
        return _variant(fam, variant), f"{where}:{variant}"
    if variant:
        raise UserError(f"{where}: has no variants; give the path without ':{variant}'")
    if not isinstance(raw, dict):
        raise UserError(f"{where}: expected a mapping with depth, width, anchors, layers")
    return dict(raw), where


def _variant(fam: dict, name: str) -> dict:
    v = fam["variants"][name]
    return {
        "format": FORMAT, "name": name, "family": fam.get("family", ""),
        "depth": v["depth"], "width": v["width"],
        "anchors": copy.deepcopy(fam["anchors"]), "layers": copy.deepcopy(fam["layers"]),
    }


# ----------------------------------------------------------------------------------------- parse

def parse_layers(cfg: dict) -> list[LayerSpec]:
    """Scale the layer table of a resolved config and infer channels (upstream's rules)."""
    depth, width = cfg["depth"], cfg["width"]
    ch: list[int] = []  # output channels per layer
    c_in = cfg.get("ch", 3)
    specs = []
    for i, (f, n, module, args) in enumerate(cfg["layers"]):
        def src(j):
            return c_in if (j == -1 and i == 0) else ch[-1] if j == -1 else ch[j]

        n_scaled = scale_repeats(n, depth)
        if module in ("Conv", "Bottleneck", "C3", "SPPF"):
            c1, c2 = src(f), make_divisible(args["out"] * width, 8)
            resolved = {"c1": c1, "c2": c2, **{k: v for k, v in args.items() if k != "out"}}
            if module == "C3":
                resolved["n"] = n_scaled
        elif module == "Upsample":
            c2 = src(f)
            resolved = dict(args)
        elif module == "Concat":
            c2 = sum(src(j) for j in f)
            resolved = dict(args)
        elif module == "Detect":
            c2 = None
            resolved = {"nc": cfg["nc"], "na": len(cfg["anchors"][0]), "ch": [src(j) for j in f]}
        else:  # pragma: no cover - validate() rejects it
            raise AssertionError(module)
        specs.append(LayerSpec(i, tuple(f) if isinstance(f, list) else f, n_scaled, module, resolved, c2))
        ch.append(c2 if c2 is not None else 0)
    return specs


# ----------------------------------------------------------------------------- upstream's format

_UPSTREAM_MODULES = {
    "Conv": "Conv", "models.common.Conv": "Conv",
    "C3": "C3", "models.common.C3": "C3",
    "Bottleneck": "Bottleneck", "models.common.Bottleneck": "Bottleneck",
    "SPPF": "SPPF", "models.common.SPPF": "SPPF",
    "Concat": "Concat", "models.common.Concat": "Concat",
    "nn.Upsample": "Upsample", "torch.nn.Upsample": "Upsample", "Upsample": "Upsample",
    "Detect": "Detect", "models.yolo.Detect": "Detect",
}
_UPSTREAM_ACTS = {"nn.SiLU()": "silu", "nn.ReLU()": "relu", "SiLU": "silu", "ReLU": "relu", None: None}


def _uval(v):
    """Upstream evaluates string args; the few that matter here are literals."""
    if isinstance(v, str):
        return {"None": None, "True": True, "False": False}.get(v, v)
    return v


def variant_name(family: str, depth: float, width: float) -> str:
    """The built-in name with these multiples in this family ('p5'/'p6'), else 'custom'."""
    for name, (_, fam) in _families().items():
        v = fam["variants"][name]
        if fam.get("family") == family and math.isclose(v["depth"], depth) and math.isclose(v["width"], width):
            return name
    return "custom"


def from_upstream_yaml(d: dict, where: str = "upstream model yaml", nc: int | None = None,
                       act: str | None = None, anchors=None) -> dict:
    """Convert upstream YOLOv5's model dict (``model.yaml``) into a resolved config of ours.

    ``anchors`` (pixels) replaces the dict's own (a checkpoint's ``anchors`` buffer is the truth
    after autoanchor); ``act`` replaces its ``activation``; ``nc`` its ``nc``.
    """
    if not isinstance(d, dict):
        raise UserError(f"{where}: expected upstream's model dict (nc, depth_multiple, width_multiple, anchors, backbone, head)")
    for key in ("depth_multiple", "width_multiple", "backbone", "head"):
        if key not in d:
            raise _err(where, key, "missing; this is not a YOLOv5 detection model config")
    rows = list(d["backbone"]) + list(d["head"])
    layers = []
    for i, row in enumerate(rows):
        key = f"layer {i}"
        if not isinstance(row, (list, tuple)) or len(row) != 4:
            raise _err(where, key, f"expected [from, number, module, args], got {row!r}")
        f, n, m, args = row
        module = _UPSTREAM_MODULES.get(m if isinstance(m, str) else getattr(m, "__name__", str(m)))
        if module is None:
            raise _err(where, key, f"module {m!r} is not supported (YOLOv5 v6.0+ detection models: Conv, C3, SPPF, Concat, nn.Upsample, Detect)")
        args = [_uval(a) for a in (args or [])]

        def pos(j, default):
            return args[j] if len(args) > j else default

        if module == "Conv":
            if pos(5, 1) != 1 or pos(6, True) is not True:
                raise _err(where, key, f"Conv with dilation or a custom activation ({args}) is not supported")
            a = {"out": pos(0, None), "k": pos(1, 1), "s": pos(2, 1)}
            if pos(3, None) is not None:
                a["p"] = pos(3, None)
            if pos(4, 1) != 1:
                a["g"] = pos(4, 1)
        elif module in ("C3", "Bottleneck"):
            if pos(2, 1) != 1 or pos(3, 0.5) != 0.5:
                raise _err(where, key, f"{module} with groups or expansion other than 1 and 0.5 ({args}) is not supported")
            a = {"out": pos(0, None), "shortcut": bool(pos(1, True))}
        elif module == "SPPF":
            a = {"out": pos(0, None), "k": pos(1, 5)}
        elif module == "Upsample":
            if pos(0, None) is not None or pos(2, "nearest") != "nearest":
                raise _err(where, key, f"nn.Upsample must be (None, scale, 'nearest'), got {args}")
            scale = pos(1, 2)
            if isinstance(scale, float) and scale.is_integer():
                scale = int(scale)
            a = {"scale": scale}
        elif module == "Concat":
            a = {"dim": pos(0, 1)}
        else:
            a = {}
        layers.append([list(f) if isinstance(f, (list, tuple)) else f, n, module, a])
    up_anchors = d.get("anchors") if anchors is None else anchors
    if isinstance(up_anchors, int):
        raise _err(where, "anchors", "is a count, not anchor sizes; load the checkpoint (its anchors buffer) or give anchors")
    if act is None:
        up_act = d.get("activation")
        if up_act not in _UPSTREAM_ACTS:
            raise _err(where, "activation", f"{up_act!r} is not supported; use nn.SiLU() or nn.ReLU()")
        act = _UPSTREAM_ACTS[up_act] or "silu"
    anchors_n = normalize_anchors(up_anchors, where)
    family = {3: "p5", 4: "p6"}.get(len(anchors_n), "custom")
    depth = _number(d["depth_multiple"], where, "depth_multiple")
    width = _number(d["width_multiple"], where, "width_multiple")
    cfg = {
        "format": FORMAT,
        "name": variant_name(family, depth, width),
        "family": family,
        "depth": depth,
        "width": width,
        "nc": nc if nc is not None else d.get("nc", 80),
        "act": act,
        "ch": d.get("ch", 3),
        "anchors": anchors_n,
        "layers": layers,
    }
    return validate(cfg, where)
