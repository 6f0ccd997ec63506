"""Checkpoints: upstream YOLOv5 ``.pt`` files, bare state_dicts and the project's own format.

:func:`load_checkpoint` / :func:`load_model` take what :func:`models.payload.read_payload` read
(nothing in the file is executed; upstream's classes arrive as inert stand-ins), recognise which of
the three it is, and rebuild the model from the configuration (ours, or upstream's ``model.yaml``
converted by :func:`models.config.from_upstream_yaml`) and the tensors, loaded with
``strict=True``, in FP32; a channel-pruned model's layers are resized first
(:func:`adopt_shapes`). :func:`save_checkpoint` writes the project's format atomically.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import math
import pathlib

import torch

from earlap.atomic import atomic_open, atomic_write_text  # noqa: F401 (atomic_write_text: re-exported)
from earlap.errors import UserError
from models import config as cfgmod
from models.payload import UPSTREAM_MODULES, UPSTREAM_SUPPORTED, Inert, read_payload
from models.yolo import DetectionModel

#: The project's checkpoint format tag (the ``format`` key of the saved dict).
CKPT_FORMAT = "earlap.checkpoint/1"


# -------------------------------------------------------------------------------------- loading

@dataclasses.dataclass
class Checkpoint:
    """What :func:`load_checkpoint` found: the model and what came with it."""

    model: DetectionModel
    kind: str  # "project" | "upstream" | "state_dict"
    path: pathlib.Path
    provenance: dict
    train_state: dict | None = None
    epoch: int | None = None


def load_model(path, cfg=None, nc: int | None = None) -> DetectionModel:
    """Load a model (FP32, eval mode) from an upstream ``.pt``, a project checkpoint or a bare state_dict.

    ``cfg`` (a config name, YAML path or dict) and ``nc`` are needed for a bare state_dict; for
    a full checkpoint they are checked against what it holds.
    """
    return load_checkpoint(path, cfg=cfg, nc=nc).model


def load_checkpoint(path, cfg=None, nc: int | None = None) -> Checkpoint:
    """Like :func:`load_model`, returning the :class:`Checkpoint` (provenance, training state)."""
    path = pathlib.Path(path)
    obj = read_payload(path)
    if isinstance(obj, dict) and obj.get("format") == CKPT_FORMAT:
        ck = _from_project(obj, path, cfg, nc)
    elif isinstance(obj, Inert) or (isinstance(obj, dict) and (isinstance(obj.get("ema"), Inert) or isinstance(obj.get("model"), Inert))):
        ck = _from_upstream(obj, path, cfg, nc)
    elif isinstance(obj, dict) and _tensor_map(obj) is not None:
        ck = _from_state_dict(_tensor_map(obj), path, cfg, nc)
    else:
        keys = sorted(map(str, obj))[:8] if isinstance(obj, dict) else type(obj).__name__
        raise UserError(f"checkpoint {path}: not a YOLOv5 checkpoint (found {keys}); give an upstream train.py .pt, a project checkpoint or a state_dict")
    ck.model.float().eval()
    ck.model.provenance = ck.provenance
    return ck


def _tensor_map(obj: dict) -> dict | None:
    """``obj`` itself, or its 'state_dict'/'model' entry, when it maps names to tensors."""
    for cand in (obj, obj.get("state_dict"), obj.get("model")):
        if isinstance(cand, dict) and cand and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in cand.items()):
            return cand
    return None


def _check_nc(path, nc_file: int, nc: int | None):
    if nc is not None and int(nc) != int(nc_file):
        raise UserError(f"checkpoint {path}: holds nc={nc_file} classes but nc={nc} was asked for; leave nc out or give {nc_file}")


def _check_cfg(path, have: dict, cfg):
    if cfg is None:
        return
    want = cfgmod.resolve(cfg, nc=have["nc"])
    same = (math.isclose(want["depth"], have["depth"]) and math.isclose(want["width"], have["width"])
            and want["layers"] == have["layers"])
    if not same:
        raise UserError(f"checkpoint {path}: holds a {have['name']} model (depth {have['depth']}, width {have['width']}), "
                        f"not {want['name']}; leave the config out to use the checkpoint's own")


def _load_state(model: DetectionModel, sd: dict, path, what: str) -> None:
    """Strict load with a one-line report of missing, unexpected and mis-shaped keys."""
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [f"{k} {tuple(sd[k].shape)} vs {tuple(own[k].shape)}" for k in own if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {', '.join(unexpected[:3])})")
        if shapes:
            parts.append(f"{len(shapes)} of another shape (e.g. {'; '.join(shapes[:3])}; file vs model)")
        raise UserError(f"checkpoint {path}: state_dict does not fit {what}: {'; '.join(parts)}; check the config name and nc")
    model.load_state_dict({k: v.detach().to(own[k].dtype).contiguous() for k, v in sd.items()}, strict=True)


def _det_prefix(sd: dict) -> str | None:
    """'model.{i}.' of the Detect layer in an upstream-keyed state_dict."""
    idx = [int(k.split(".")[1]) for k in sd if k.startswith("model.") and k.endswith(".anchors") and k.split(".")[1].isdigit()]
    return f"model.{max(idx)}." if idx else None


def _from_state_dict(sd: dict, path, cfg, nc) -> Checkpoint:
    sd = {k: v for k, v in sd.items() if not k.endswith(".anchor_grid")}  # derived (older releases kept it)
    if cfg is None:
        raise UserError(f"checkpoint {path}: holds a bare state_dict; give its config name ({', '.join(cfgmod.known_names())}) and nc")
    prefix = _det_prefix(sd)
    if nc is None and prefix is not None and f"{prefix}m.0.bias" in sd:
        na = sd[f"{prefix}anchors"].shape[1]
        nc = sd[f"{prefix}m.0.bias"].shape[0] // na - 5
    resolved = cfgmod.resolve(cfg, nc=nc)
    if prefix is not None:
        anchors = sd[f"{prefix}anchors"]
        if anchors.ndim != 3 or anchors.shape[0] != len(resolved["anchors"]):
            raise UserError(f"checkpoint {path}: its anchors {tuple(anchors.shape)} do not fit {resolved['name']} "
                            f"({len(resolved['anchors'])} levels); check the config name")
    model = DetectionModel(resolved)
    if prefix is not None:
        resolved["anchors"] = (sd[f"{prefix}anchors"].float() * model.stride.view(-1, 1, 1)).tolist()
        model.cfg["anchors"] = cfgmod.normalize_anchors(resolved["anchors"], str(path))
    _load_state(model, {k: v.float() for k, v in sd.items()}, path, f"{resolved['name']} nc={resolved['nc']}")
    return Checkpoint(model, "state_dict", path, {"source": "state_dict", "file": str(path)})


def _from_project(obj: dict, path, cfg, nc) -> Checkpoint:
    try:
        resolved = cfgmod.validate(obj["cfg"], f"{path}: cfg")
        sd = obj["state_dict"]
        names = obj.get("names")
    except KeyError as exc:
        raise UserError(f"checkpoint {path}: project checkpoint lacks '{exc.args[0]}'; re-save it with save_checkpoint") from None
    if not isinstance(sd, dict):
        raise UserError(f"checkpoint {path}: state_dict is not a mapping; re-save it with save_checkpoint")
    _check_nc(path, resolved["nc"], nc)
    _check_cfg(path, resolved, cfg)
    model = DetectionModel(resolved, names=names)
    if obj.get("shapes_from_state_dict"):
        adopt_shapes(model, sd)
    _load_state(model, {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}, path,
                f"its config ({resolved['name']} nc={resolved['nc']})")
    prov = dict(obj.get("provenance") or {})
    prov.setdefault("source", "project")
    return Checkpoint(model, "project", path, prov, obj.get("train_state"), obj.get("epoch"))


def _walk(obj: Inert, prefix: str, sd: dict, mods: dict):
    mods[prefix.rstrip(".")] = obj
    non_persistent = obj.get("_non_persistent_buffers_set") or set()
    for name, p in (obj.get("_parameters") or {}).items():
        if p is not None:
            sd[prefix + name] = p
    for name, b in (obj.get("_buffers") or {}).items():
        if b is not None and name not in non_persistent:
            sd[prefix + name] = b
    for name, child in (obj.get("_modules") or {}).items():
        if isinstance(child, Inert):
            _walk(child, f"{prefix}{name}.", sd, mods)


def _from_upstream(obj, path, cfg, nc) -> Checkpoint:
    if isinstance(obj, Inert):
        top, pickled = {}, obj
    else:
        top = obj
        pickled = obj.get("ema") if isinstance(obj.get("ema"), Inert) else obj.get("model")
    if pickled.short not in ("DetectionModel", "Model"):
        raise UserError(f"checkpoint {path}: holds a {pickled.short}, not a YOLOv5 detection model; only DetectionModel checkpoints are supported")
    sd: dict = {}
    mods: dict = {}
    _walk(pickled, "", sd, mods)
    for name, m in mods.items():
        if m.qualname.rsplit(".", 1)[0].endswith(UPSTREAM_MODULES) and m.short not in UPSTREAM_SUPPORTED:
            raise UserError(f"checkpoint {path}: layer {name} is a {m.short}, which this project does not build "
                            f"(YOLOv5 v6.0+/v7.0 detection models only); re-train with a v6+ config")
    det = [m for m in mods.values() if m.short == "Detect"]
    if len(det) != 1:
        raise UserError(f"checkpoint {path}: found {len(det)} Detect layers, expected one")
    det_name = next(n for n, m in mods.items() if m is det[0])
    anchors = sd.get(f"{det_name}.anchors")
    stride = det[0].get("stride")
    if anchors is None or not isinstance(stride, torch.Tensor):
        raise UserError(f"checkpoint {path}: its Detect layer has no anchors or strides; the file is damaged or not from upstream train.py")
    anchors_px = (anchors.float() * stride.float().view(-1, 1, 1)).tolist()
    acts = {m.short for n, m in mods.items() if n.endswith(".act")}
    if acts - {"SiLU", "ReLU"} or len(acts) > 1:
        raise UserError(f"checkpoint {path}: activations {sorted(acts)} are not supported; only all-SiLU or all-ReLU models")
    act = {"SiLU": "silu", "ReLU": "relu"}.get(next(iter(acts), "SiLU"))
    yaml_dict = pickled.get("yaml")
    nc_file = pickled.get("nc", (yaml_dict or {}).get("nc") if isinstance(yaml_dict, dict) else None)
    if not isinstance(yaml_dict, dict):
        raise UserError(f"checkpoint {path}: the pickled model has no yaml config; give a state_dict with a config name instead")
    if nc_file is None:
        nc_file = yaml_dict.get("nc", 80)
    _check_nc(path, nc_file, nc)
    resolved = cfgmod.from_upstream_yaml(yaml_dict, f"checkpoint {path}: model.yaml", nc=int(nc_file), act=act, anchors=anchors_px)
    _check_cfg(path, resolved, cfg)
    names = pickled.get("names")
    if isinstance(names, dict):
        names = [names.get(i, f"class{i}") for i in range(resolved["nc"])]
    if names is not None and len(names) != resolved["nc"]:
        names = None
    model = DetectionModel(resolved, names=names)
    if not torch.equal(model.stride, stride.float()):
        raise UserError(f"checkpoint {path}: strides {stride.tolist()} differ from the rebuilt model's {model.stride.tolist()}; the config does not match the weights")
    sd = {k: v for k, v in sd.items() if not k.endswith(".anchor_grid")}  # derived (older releases kept it)
    _load_state(model, {k: v.float() for k, v in sd.items()}, path, f"the rebuilt {resolved['name']} nc={resolved['nc']}")
    ours = dict(model.named_modules())
    for name, m in mods.items():  # carry BatchNorm eps exactly (upstream uses 1e-3; be faithful anyway)
        eps = m.get("eps")
        if m.short == "BatchNorm2d" and isinstance(eps, float) and name in ours:
            ours[name].eps = eps
    prov = {"source": "upstream", "file": str(path), "key": "ema" if pickled is top.get("ema") else "model"}
    for key in ("epoch", "date", "git"):
        if top.get(key) is not None:
            prov[key] = top[key]
    epoch = top.get("epoch")
    return Checkpoint(model, "upstream", path, prov, None, epoch if isinstance(epoch, int) else None)


# ------------------------------------------------------------------------------ pruned channel counts

def adopt_shapes(model: DetectionModel, sd: dict) -> None:
    """Resize Conv2d/BatchNorm2d modules of ``model`` to the shapes in ``sd`` (a channel-pruned model).

    Only channel counts change; kernel, stride, padding and groups stay. Used for checkpoints
    saved from pruned models (``shapes_from_state_dict``).
    """
    for name, mod in list(model.named_modules()):
        if isinstance(mod, torch.nn.Conv2d) and f"{name}.weight" in sd:
            w = sd[f"{name}.weight"]
            if tuple(w.shape) != tuple(mod.weight.shape):
                new = torch.nn.Conv2d(w.shape[1] * mod.groups, w.shape[0], mod.kernel_size, mod.stride, mod.padding,
                                      dilation=mod.dilation, groups=mod.groups, bias=f"{name}.bias" in sd)
                _set_module(model, name, new)
        elif isinstance(mod, torch.nn.BatchNorm2d) and f"{name}.weight" in sd:
            c = sd[f"{name}.weight"].shape[0]
            if c != mod.num_features:
                _set_module(model, name, torch.nn.BatchNorm2d(c, eps=mod.eps, momentum=mod.momentum))


def _set_module(root: torch.nn.Module, name: str, new: torch.nn.Module) -> None:
    parent_name, _, child = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, child, new)


# -------------------------------------------------------------------------------------- saving

def save_checkpoint(model: DetectionModel, path, provenance: dict | None = None, train_state: dict | None = None,
                    epoch: int | None = None) -> pathlib.Path:
    """Write the project's checkpoint atomically (temp file in the same folder, then rename).

    Holds the state_dict (as it is; loaded back in FP32), the resolved config, class names,
    activation, ``provenance`` (free-form: data, command, metrics...) and optionally
    ``train_state`` (optimizer, EMA, schedule... for resume) and ``epoch``. A model whose channel
    counts differ from its config (pruned) is recorded so that loading resizes the layers.
    """
    if not isinstance(model, DetectionModel):
        raise TypeError(f"save_checkpoint takes a DetectionModel, got {type(model).__name__}")
    from models.common import Conv

    if any(isinstance(m, Conv) and m.bn is None for m in model.modules()):
        raise UserError(f"checkpoint {path}: the model is fused (BatchNorm folded); save it before fuse()")
    path = pathlib.Path(path)
    act = _actual_act(model, path)
    sd = collections.OrderedDict((k, v.detach().cpu().clone()) for k, v in model.state_dict().items())
    fresh = model.cfg_shapes
    pruned = fresh.keys() != sd.keys() or any(fresh[k] != tuple(v.shape) for k, v in sd.items())
    obj = {
        "format": CKPT_FORMAT,
        "cfg": dict(model.cfg, act=act),
        "names": list(model.names),
        "nc": model.nc,
        "act": act,
        "state_dict": sd,
        "shapes_from_state_dict": bool(pruned),
        "provenance": dict(provenance or {}),
        "saved": {"time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "torch": str(torch.__version__)},
        "train_state": train_state,
        "epoch": epoch,
    }
    atomic_torch_save(obj, path)
    return path


def _actual_act(model: DetectionModel, path) -> str:
    """The activation the model's convolutions really use (a swap after build is honoured)."""
    from models.common import Conv

    kinds = {type(m.act).__name__ for m in model.modules() if isinstance(m, Conv)}
    table = {"SiLU": "silu", "ReLU": "relu"}
    if len(kinds) != 1 or next(iter(kinds)) not in table:
        raise UserError(f"checkpoint {path}: the model's convolutions use {sorted(kinds)}; only all-SiLU or all-ReLU models can be saved")
    return table[next(iter(kinds))]


def atomic_torch_save(obj, path) -> None:
    """``torch.save`` through :func:`earlap.atomic.atomic_open`: nothing half-written on failure."""
    path = pathlib.Path(path)
    if not path.parent.exists():
        raise UserError(f"checkpoint {path}: folder {path.parent} does not exist; create it first")
    with atomic_open(path, "wb") as fh:
        torch.save(obj, fh)
