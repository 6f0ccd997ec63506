"""Make the upstream-equality fixtures in tests/fixtures/upstream/ (run by hand, never in CI).

It needs upstream YOLOv5 v7.0 as packaged on PyPI (``yolov5==7.0.14``), installed in a scratch
virtual environment OUTSIDE this repository, never in the project's .venv, beside the project's
pinned torch:

    python3 -m venv /work/scratch/y5venv
    /work/scratch/y5venv/bin/pip install "torch==2.13.0"
    /work/scratch/y5venv/bin/pip install --no-deps "yolov5==7.0.14"
    /work/scratch/y5venv/bin/pip install numpy pyyaml "setuptools>=77.0.3,<81" opencv-python-headless \
        pandas requests pillow matplotlib seaborn tqdm psutil
    /work/scratch/y5venv/bin/python tools/make_upstream_fixtures.py --out tests/fixtures/upstream

``--no-deps`` and the list after it: the package's import chain needs only those (``setuptools``
below 81 for ``pkg_resources``, from 77.0.3 for torch 2.13.0); its other requirements
(tensorboard, thop, sahi, boto3, roboflow, huggingface-hub, ...) serve training, export and hubs.

Stand-ins (see :func:`_stand_ins`): the package imports ``torchvision`` and ``ultralytics`` at
module level; PyPI's torchvision does not import beside the CPU build torch 2.13.0 (0.28.0, the
release for torch 2.13, fails with "operator torchvision::nms does not exist"), and ultralytics
reads torchvision's package metadata when it is imported. Neither is ever called on this tool's
path: torchvision serves upstream's NMS, data loading and classification transforms, ultralytics
its requirement checks. This tool therefore puts empty stand-in modules in their place before
importing yolov5: the few names the import chain binds (``torchvision.datasets.ImageFolder``,
``check_requirements``) raise if used, and any other name raises on access, so a fixture can only
come out of upstream's own code and torch; a call into a stand-in stops the tool with an error.
What it writes:

* ``shapes.json``: for the 10 configs (yolov5n/s/m/l/x, yolov5n6/s6/m6/l6/x6) at nc=7 and nc=80,
  upstream's state_dict ``key -> shape`` and parameter count;
* ``p5_train.pt``: a small P5 model (yolov5s layer table, depth 0.33, width 0.0625, nc=7, random
  weights and BatchNorm statistics) saved the way upstream train.py saves a checkpoint during
  training: ``model`` and ``ema`` as pickled half-precision ``models.yolo.DetectionModel``
  (upstream's module names, as when train.py runs from its repository), epoch, optimizer, opt...;
* ``p6_stripped.pt``: a small P6 model (yolov5s6 table, width 0.0625, nc=3, custom anchors, ReLU)
  as ``strip_optimizer`` leaves a finished ``best.pt``: ``ema`` None, ``model`` the EMA, epoch -1;
* ``{p5,p6}_input.npy`` (a fixed input), ``{p5,p6}_output.npy`` (upstream's decoded FP32 output
  of the checkpoint's preferred model, ``.float().eval()``) and ``{p5,p6}_output_fused.npy``
  (the same after upstream's ``fuse()``).
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import os
import pathlib
import sys
import tempfile

CONFIGS = ["yolov5n", "yolov5s", "yolov5m", "yolov5l", "yolov5x",
           "yolov5n6", "yolov5s6", "yolov5m6", "yolov5l6", "yolov5x6"]


class _StandInUsed(RuntimeError):
    pass


def _stand_in_module(name: str):
    import types

    mod = types.ModuleType(name, f"stand-in for {name} (tools/make_upstream_fixtures.py): must never be used")

    def __getattr__(attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        raise _StandInUsed(f"make_upstream_fixtures: upstream used {name}.{attr}, which is only a stand-in here; "
                           "the fixtures must come from upstream's model code and torch alone")

    mod.__getattr__ = __getattr__
    return mod


def _stand_ins() -> None:
    """Put stand-ins for ``torchvision`` and ``ultralytics`` into ``sys.modules`` (see the module docstring).

    Only the names that upstream's import chain binds at import time exist, and each raises when
    used: ``torchvision.datasets.ImageFolder`` (a base class in utils/dataloaders.py) on
    instantiation, ``ultralytics.utils.checks.check_requirements`` (imported by utils/general.py)
    when called. Every other attribute raises on access (``torchvision.ops.nms`` included).
    """
    names = ["torchvision", "torchvision.ops", "torchvision.datasets", "torchvision.transforms",
             "torchvision.transforms.functional", "ultralytics", "ultralytics.utils", "ultralytics.utils.checks"]
    mods = {n: _stand_in_module(n) for n in names}
    for n, mod in mods.items():
        if "." in n:
            parent, _, leaf = n.rpartition(".")
            setattr(mods[parent], leaf, mod)

    class ImageFolder:
        def __init__(self, *args, **kwargs):
            raise _StandInUsed("make_upstream_fixtures: upstream instantiated torchvision.datasets.ImageFolder (a stand-in here)")

    def check_requirements(*args, **kwargs):
        raise _StandInUsed(f"make_upstream_fixtures: upstream called ultralytics' check_requirements{args} (a stand-in here)")

    mods["torchvision.datasets"].ImageFolder = ImageFolder
    mods["ultralytics.utils.checks"].check_requirements = check_requirements
    for n, mod in mods.items():
        if n in sys.modules and sys.modules[n] is not mod:
            sys.exit(f"make_upstream_fixtures: {n} is already imported; run this tool in a fresh interpreter")
        sys.modules[n] = mod


def _upstream():
    import torch  # noqa: F401 - fail early with a clear message
    if "yolov5" not in sys.modules:
        _stand_ins()
    try:
        import yolov5  # noqa: F401
        from yolov5.models import common, yolo
    except ImportError as exc:
        sys.exit(f"make_upstream_fixtures: needs the PyPI package yolov5==7.0.14 in this interpreter ({exc}); see the docstring")
    return common, yolo


def _yaml_path(name: str) -> pathlib.Path:
    import yolov5

    root = pathlib.Path(yolov5.__file__).parent / "models"
    for cand in (root / f"{name}.yaml", root / "hub" / f"{name}.yaml"):
        if cand.exists():
            return cand
    raise FileNotFoundError(name)


def _atomic_write(path: pathlib.Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def shapes(out: pathlib.Path) -> None:
    import yaml

    _, yolo = _upstream()
    table = {}
    for name in CONFIGS:
        cfg = yaml.safe_load(_yaml_path(name).read_text())
        for nc in (7, 80):
            m = yolo.DetectionModel(copy.deepcopy(cfg), ch=3, nc=nc)
            sd = m.state_dict()
            table[f"{name}/nc{nc}"] = {
                "params": sum(p.numel() for p in m.parameters()),
                "stride": m.stride.tolist(),
                "keys": {k: list(v.shape) for k, v in sd.items()},
            }
            print(f"{name} nc={nc}: {table[f'{name}/nc{nc}']['params']} parameters, {len(sd)} tensors")
    text = json.dumps({"source": "yolov5==7.0.14 (PyPI packaging of upstream v7.0)", "models": table},
                      separators=(",", ":"), sort_keys=True)
    _atomic_write(out / "shapes.json", lambda p: pathlib.Path(p).write_text(text + "\n"))


def _randomize(model, gen) -> None:
    """Random weights and non-trivial BatchNorm statistics (a 'trained' model, not an initialised one)."""
    import torch

    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                n = mod.num_features
                mod.weight.copy_(torch.rand(n, generator=gen) * 1.5 + 0.25)
                mod.bias.copy_(torch.randn(n, generator=gen) * 0.2)
                mod.running_mean.copy_(torch.randn(n, generator=gen) * 0.3)
                mod.running_var.copy_(torch.rand(n, generator=gen) * 1.5 + 0.2)
            elif isinstance(mod, torch.nn.Conv2d):
                fan_in = mod.weight[0].numel()
                mod.weight.copy_(torch.randn(mod.weight.shape, generator=gen) * (1.5 / fan_in) ** 0.5)
                if mod.bias is not None:
                    mod.bias.add_(torch.randn(mod.bias.shape, generator=gen) * 0.3)


class _UpstreamNames:
    """Pickle the package's classes under upstream's module names (models.yolo, models.common)."""

    def __init__(self, common, yolo, experimental):
        self.mods = {"models.common": common, "models.yolo": yolo, "models.experimental": experimental}
        self.saved = []

    def __enter__(self):
        import types

        pkg = types.ModuleType("models")
        self.prev = {k: sys.modules.get(k) for k in ("models", *self.mods)}
        sys.modules["models"] = pkg
        for alias, mod in self.mods.items():
            sys.modules[alias] = mod
            for obj in vars(mod).values():
                if isinstance(obj, type) and obj.__module__ == mod.__name__:
                    self.saved.append((obj, obj.__module__))
                    obj.__module__ = alias
        return self

    def __exit__(self, *exc):
        for obj, name in self.saved:
            obj.__module__ = name
        for k, v in self.prev.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _checkpoint(out: pathlib.Path, tag: str, base: str, nc: int, width: float, depth: float, imgsz, seed: int,
                stripped: bool, act: str | None = None, anchors=None) -> None:
    import numpy as np
    import torch
    import yaml

    common, yolo = _upstream()  # first: it puts the stand-ins in place
    from yolov5.models import experimental
    from yolov5.utils.torch_utils import ModelEMA, de_parallel, smart_optimizer

    cfg = yaml.safe_load(_yaml_path(base).read_text())
    cfg["width_multiple"], cfg["depth_multiple"] = width, depth
    if act:
        cfg["activation"] = act
    if anchors:
        cfg["anchors"] = anchors
    gen = torch.Generator().manual_seed(seed)
    # the constructor's default initialisation draws from the global RNG, and Detect's biases keep
    # it (_randomize adds to them): seeded too, so that the same command makes the same files
    torch.manual_seed(seed)
    model = yolo.DetectionModel(cfg, ch=3, nc=nc)
    if act:  # v7.0 sets the activation on the class (Conv.default_act); put the default back
        common.Conv.default_act = torch.nn.SiLU()
    _randomize(model, gen)
    names = {i: f"artifact{i}" for i in range(nc)}
    model.nc, model.names = nc, names
    model.hyp = {"lr0": 0.01, "momentum": 0.937, "weight_decay": 0.0005, "box": 0.05, "cls": 0.5, "obj": 1.0, "anchor_t": 4.0}
    model.class_weights = torch.rand(nc, generator=gen) * nc
    ema = ModelEMA(model)
    with torch.no_grad():  # a few 'training steps': the EMA then differs from the model
        for _ in range(3):
            for p in model.parameters():
                p.add_(torch.randn(p.shape, generator=gen) * 0.05)
            ema.update(model)
    ema.update_attr(model, include=["yaml", "nc", "hyp", "names", "stride", "class_weights"])
    optimizer = smart_optimizer(model, "SGD", 0.01, 0.937, 0.0005)
    opt = {"weights": "", "cfg": f"{base}.yaml", "data": "data/artifacts.yaml", "hyp": dict(model.hyp), "epochs": 3,
           "batch_size": 16, "imgsz": imgsz[0], "rect": False, "resume": False, "nosave": False, "noval": False,
           "noautoanchor": False, "optimizer": "SGD", "save_dir": "runs/train/exp", "seed": 0}
    best = np.array([0.123456])
    with _UpstreamNames(common, yolo, experimental):
        ckpt = {
            "epoch": 2,
            "best_fitness": best,
            "model": copy.deepcopy(de_parallel(model)).half(),
            "ema": copy.deepcopy(ema.ema).half(),
            "updates": ema.updates,
            "optimizer": optimizer.state_dict(),
            "opt": opt,
            "git": {"remote": "https://github.com/ultralytics/yolov5", "branch": "master", "commit": "915bbf2"},
            "date": datetime.datetime(2023, 1, 1, 12, 0, 0).isoformat(),
        }
        if stripped:  # what utils.general.strip_optimizer leaves in best.pt
            ckpt["model"] = ckpt["ema"]
            for k in ("optimizer", "best_fitness", "ema", "updates"):
                ckpt[k] = None
            ckpt["epoch"] = -1
            ckpt["model"].half()
            for p in ckpt["model"].parameters():
                p.requires_grad = False
        _atomic_write(out / f"{tag}.pt", lambda p: torch.save(ckpt, p))
        # Upstream's own output of the preferred model, the way its loaders use it: .float().eval().
        loaded = torch.load(out / f"{tag}.pt", map_location="cpu", weights_only=False)
    m = (loaded.get("ema") or loaded["model"]).float().eval()
    x = torch.rand((1, 3, imgsz[1], imgsz[0]), generator=gen)
    with torch.no_grad():
        y = m(x)[0]
        y_fused = copy.deepcopy(m).fuse().eval()(x)[0]
    for name, arr in ((f"{tag}_input.npy", x), (f"{tag}_output.npy", y), (f"{tag}_output_fused.npy", y_fused)):
        _atomic_write(out / name, lambda p, a=arr: np.save(open(p, "wb"), a.numpy().astype(np.float32)))
    size = (out / f"{tag}.pt").stat().st_size
    print(f"{tag}.pt: {size / 1e3:.0f} kB, {sum(p.numel() for p in m.parameters())} parameters, output {tuple(y.shape)}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("tests/fixtures/upstream"))
    ap.add_argument("--skip-shapes", action="store_true", help="only the checkpoints and outputs")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    import torch

    torch.set_num_threads(2)
    _checkpoint(args.out, "p5_train", "yolov5s", nc=7, width=0.0625, depth=0.33, imgsz=(96, 64), seed=1, stripped=False)
    _checkpoint(args.out, "p6_stripped", "yolov5s6", nc=3, width=0.0625, depth=0.33, imgsz=(128, 64), seed=2,
                stripped=True, act="nn.ReLU()",
                anchors=[[12, 16, 30, 28, 26, 60], [60, 44, 58, 100, 120, 90], [100, 200, 200, 170, 160, 360],
                         [300, 400, 500, 260, 620, 540]])
    if not args.skip_shapes:
        shapes(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
