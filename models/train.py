"""``edge-models train``: train or fine-tune a YOLOv5-family model on a YOLO-format dataset.

Python (fine-tuning any model object, e.g. a pruned one whose channel counts are non-standard)::

    from models.train import train
    result = train(model, "data.yaml", imgsz=(1280, 768), epochs=20, out="runs/ft", crop=(640, 384))
    result.model        # the best EMA model (a new object); result.best / result.last: checkpoints

Recipe (upstream YOLOv5's published one, written for this project): SGD (momentum 0.937,
Nesterov) or AdamW; three parameter groups (weights with decay; BatchNorm weights and biases
without); warm-up of learning rate, momentum and bias learning rate; linear or cosine decay to
``lr0 * lrf``; gradients accumulated to a nominal batch of 64; gradient-norm clipping; an EMA of
the weights (decay 0.9999 ramped by ``1 - exp(-updates / 2000)``) which is what is validated and
saved. Every epoch: val mAP50 and mAP50-95 of the EMA model into ``RUN_DIR/results.csv``,
``last.pt`` and (when the fitness 0.1 mAP50 + 0.9 mAP50-95 improves) ``best.pt`` through
:func:`models.save_checkpoint`, ``last.pt`` also carries the training state (weights, optimizer, EMA count, epoch, RNG) for
``--resume``.
At the end ``best.pt`` is evaluated fully (thresholds t_l) into ``RUN_DIR/eval.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import io
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from earlap.errors import UserError
from models.augment import AugmentConfig
from models.data import BatchLoader, DataConfig, YoloDataset, load_data_config
from models.distributed import AMP_MODES
from models.evaluate import atomic_write_text, check_imgsz, evaluate, file_sha256

log = logging.getLogger(__name__)

RESULTS_FILE = "results.csv"
OPTIMIZERS = ("sgd", "adamw")
SCHEDULES = ("linear", "cosine")


@dataclass(frozen=True)
class Hyp:
    """Training hyperparameters (upstream's names; defaults: its hyp.scratch-low)."""

    lr0: float | None = None  # initial learning rate; None: 0.01 with SGD, 0.001 with AdamW
    lrf: float = 0.01  # final learning rate = lr0 * lrf
    momentum: float = 0.937  # SGD momentum / AdamW beta1
    weight_decay: float = 0.0005
    warmup_epochs: float = 3.0
    warmup_momentum: float = 0.8
    warmup_bias_lr: float = 0.1
    nbs: int = 64  # nominal batch size: gradients are accumulated up to it
    clip_grad: float = 10.0  # max gradient norm
    ema_decay: float = 0.9999
    ema_tau: float = 2000.0
    box: float = 0.05
    cls: float = 0.5
    cls_pw: float = 1.0
    obj: float = 1.0
    obj_pw: float = 1.0
    anchor_t: float = 4.0
    label_smoothing: float = 0.0
    hsv_h: float = 0.015
    hsv_s: float = 0.7
    hsv_v: float = 0.4
    degrees: float = 0.0
    translate: float = 0.1
    scale: float = 0.5
    fliplr: float = 0.5
    mosaic: float = 1.0  # measured: better mAP at equal epochs on synthetic SubT data (docs/training.md)
    crop_object: float = 0.5
    min_visible: float = 0.25

    def augment(self) -> AugmentConfig:
        names = {f.name for f in dataclasses.fields(AugmentConfig)}
        return AugmentConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})

    def loss(self):
        from models.loss import LossConfig

        names = {f.name for f in dataclasses.fields(LossConfig)}
        return LossConfig(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})


def load_hyp(path: str | os.PathLike, base: Hyp = Hyp()) -> Hyp:
    """Override ``base`` with the keys of a YAML file; an unknown key or bad value is a UserError."""
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError:
        raise UserError(f"hyperparameter file {p} cannot be read; check --hyp") from None
    except yaml.YAMLError:
        raise UserError(f"{p}: not valid YAML; fix the hyperparameter file") from None
    if doc is None:
        return base
    if not isinstance(doc, dict):
        raise UserError(f"{p}: expected a mapping of hyperparameter names to numbers")
    known = {f.name: f.type for f in dataclasses.fields(Hyp)}
    over = {}
    for k, v in doc.items():
        if k not in known:
            raise UserError(f"{p}: key '{k}' is not a hyperparameter; known: {', '.join(known)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise UserError(f"{p}: key '{k}' must be a number, got {v!r}")
        over[k] = int(v) if k == "nbs" else float(v)
    h = dataclasses.replace(base, **over)
    try:
        h.augment()
    except ValueError as exc:
        raise UserError(f"{p}: {exc}") from None
    return h


# ---------------------------------------------------------------------------------------------
# pieces


class ModelEMA:
    """Exponential moving average of a model's floating-point state (parameters and BN buffers)."""

    def __init__(self, model, decay: float = 0.9999, tau: float = 2000.0, updates: int = 0):
        self.ema = copy.deepcopy(model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = decay, tau, int(updates)

    def d(self) -> float:
        return self.decay * (1 - math.exp(-self.updates / self.tau))

    def update(self, model) -> None:
        import torch

        self.updates += 1
        d = self.d()
        with torch.no_grad():
            msd = model.state_dict()
            for k, v in self.ema.state_dict().items():
                if v.dtype.is_floating_point:
                    v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
                else:
                    v.copy_(msd[k])


def param_groups(model):
    """(decayed weights, BatchNorm weights, biases): upstream's three groups."""
    from torch import nn

    decay, bn, bias = [], [], []
    norm_types = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm, nn.GroupNorm, nn.LayerNorm)
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if name == "bias":
                bias.append(p)
            elif isinstance(mod, norm_types):
                bn.append(p)
            else:
                decay.append(p)
    return decay, bn, bias


def make_optimizer(model, name: str, lr: float, momentum: float, weight_decay: float):
    import torch

    decay, bn, bias = param_groups(model)
    if name == "sgd":
        opt = torch.optim.SGD([{"params": bias, "name": "bias"}], lr=lr, momentum=momentum, nesterov=True)
    elif name == "adamw":
        opt = torch.optim.AdamW([{"params": bias, "name": "bias"}], lr=lr, betas=(momentum, 0.999), weight_decay=0.0)
    else:
        raise UserError(f"--optimizer {name}: one of {', '.join(OPTIMIZERS)}")
    opt.add_param_group({"params": decay, "weight_decay": weight_decay, "name": "weights"})
    opt.add_param_group({"params": bn, "weight_decay": 0.0, "name": "bn"})
    return opt


def lr_factor(schedule: str, epochs: int, lrf: float):
    """Learning-rate multiplier as a function of the (fractional) epoch: 1 -> lrf."""
    if schedule == "cosine":
        return lambda x: ((1 - math.cos(x * math.pi / epochs)) / 2) * (lrf - 1) + 1
    if schedule == "linear":
        return lambda x: (1 - x / epochs) * (1.0 - lrf) + lrf
    raise UserError(f"--schedule {schedule}: one of {', '.join(SCHEDULES)}")


@dataclass
class TrainResult:
    out: Path
    best: Path | None
    last: Path | None
    best_epoch: int
    best_fitness: float
    epochs_done: int
    history: list[dict] = field(default_factory=list)
    model: object = None  # the best EMA model (torch module)
    final_eval: object = None  # EvalResult of the best model (with thresholds)


def _write_results(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    s = io.StringIO()
    w = csv.DictWriter(s, fieldnames=list(rows[0].keys()), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, s.getvalue())


def _check_data_vs_model(model, data: DataConfig) -> None:
    nc = int(model.model[-1].no) - 5
    if nc != data.nc:
        raise UserError(f"the model has nc={nc} but {data.yaml_path} has nc={data.nc}; train from --cfg, or "
                        f"use a dataset with the model's classes")


# ---------------------------------------------------------------------------------------------
# the loop


def _check_settings(model, cfg: DataConfig, *, imgsz, crop, epochs, optimizer, lr0, schedule, hyp):
    """The checks of a run's settings against its model and data; returns (imgsz, crop, lr0)."""
    _check_data_vs_model(model, cfg)
    imgsz = (int(imgsz[0]), int(imgsz[1]))
    crop = None if crop is None else (int(crop[0]), int(crop[1]))
    check_imgsz(model, imgsz, "--imgsz")
    if crop is not None:
        check_imgsz(model, crop, "--crop")
    if epochs <= 0:
        raise UserError(f"--epochs must be positive, got {epochs}")
    if optimizer not in OPTIMIZERS:
        raise UserError(f"--optimizer {optimizer}: one of {', '.join(OPTIMIZERS)}")
    lr_factor(schedule, epochs, hyp.lrf)
    if lr0 is None:
        lr0 = hyp.lr0 if hyp.lr0 is not None else (0.01 if optimizer == "sgd" else 0.001)
    if not lr0 > 0:
        raise UserError(f"--lr0 must be positive, got {lr0}")
    if hyp.nbs <= 0:
        raise UserError(f"hyperparameter nbs must be positive, got {hyp.nbs}")
    return imgsz, crop, lr0


def _train(model, data, *, imgsz, epochs, out, batch, crop, optimizer, lr0, schedule, hyp, workers, seed, patience,
           val_images, val_every, final_eval, progress, provenance, _resume_state, dev, amp, channels_last, sync_bn,
           world, teacher=None, distill_weight: float = 1.0, threads=None) -> TrainResult:
    import torch

    import models
    from models import distributed as dd
    from models.loss import DetectionLoss

    t_start = time.time()
    out = Path(out)
    cfg = data if isinstance(data, DataConfig) else load_data_config(data)
    imgsz, crop, lr0 = _check_settings(model, cfg, imgsz=imgsz, crop=crop, epochs=epochs, optimizer=optimizer,
                                       lr0=lr0, schedule=schedule, hyp=hyp)
    lf = lr_factor(schedule, epochs, hyp.lrf)
    main = world.main
    progress = progress and main
    model.names = list(cfg.names)
    # float32 master weights on the device (autocast does the mixed precision)
    model.to(device=dev, dtype=torch.float32)
    if channels_last:  # measured faster training on this CPU (docs/training.md, Speed)
        model.to(memory_format=torch.channels_last)
    if sync_bn and world.distributed:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)  # in place below the top module

    train_ds = YoloDataset.from_config(cfg, "train", imgsz, augment=hyp.augment(), crop=crop, seed=seed)
    if len(train_ds) < world.world_size:
        raise UserError(f"{cfg.yaml_path}: {len(train_ds)} training image(s) for {world.world_size} processes; "
                        f"each process needs at least one (start fewer)")
    val_files = cfg.images("val")
    val_ds = YoloDataset(val_files[: val_images or None], cfg.nc, imgsz, source=f"{cfg.yaml_path} [val]")
    global_batch = batch * world.world_size  # each rank takes `batch` images of every global batch
    loader = BatchLoader(train_ds, batch, shuffle=True, workers=workers, drop_last=len(train_ds) >= global_batch,
                         rank=world.rank, world_size=world.world_size)
    nb = len(loader)
    train_size = crop or imgsz
    loss_fn = DetectionLoss(model, train_size, hyp.loss())
    distill = None
    if teacher is not None:  # the recovery fine-tunes: the original teaches its pruned / ReLU copy
        from models.distill import DistillLoss, check_teacher, teacher_outputs

        check_teacher(teacher, model)
        teacher.to(device=dev, dtype=torch.float32).eval()
        for p in teacher.parameters():
            p.requires_grad_(False)
        if channels_last:
            teacher.to(memory_format=torch.channels_last)
        distill = DistillLoss(loss_fn, distill_weight)

    accumulate = max(round(hyp.nbs / global_batch), 1)
    weight_decay = hyp.weight_decay * global_batch * accumulate / hyp.nbs
    nw = round(hyp.warmup_epochs * nb)  # warm-up iterations
    start_epoch, best_fitness, best_epoch, history = 0, -1.0, -1, []
    last_opt_step = -1
    best_state = None

    st = _resume_state
    ema_weights = None
    if st is not None:
        # ``model`` holds the EMA weights of last.pt; the training weights are in the train state.
        ema_weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(st["model"])
    ema = ModelEMA(model, hyp.ema_decay, hyp.ema_tau)
    dd.revert_sync_batchnorm(ema.ema)  # the EMA is evaluated on rank 0 alone: plain BatchNorm
    net = model
    if world.distributed:
        from torch.nn.parallel import DistributedDataParallel

        # The constructor broadcasts rank 0's parameters and buffers: every rank starts identical.
        net = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    ema.ema.load_state_dict(ema_weights if ema_weights is not None else model.state_dict())
    opt = make_optimizer(model, optimizer, lr0, hyp.momentum, weight_decay)
    scaler = dd.grad_scaler(dev, amp)

    if st is not None:
        ema.updates = int(st["ema_updates"])
        opt.load_state_dict(st["optimizer"])  # moved onto the parameters' device by torch
        if scaler.is_enabled() and st.get("scaler"):
            scaler.load_state_dict(st["scaler"])
        start_epoch = int(st["epoch"]) + 1
        best_fitness, best_epoch = float(st["best_fitness"]), int(st["best_epoch"])
        history = list(st["history"])
        last_opt_step = int(st.get("last_opt_step", -1))
        torch.set_rng_state(st["torch_rng"])
        log.info("resuming %s at epoch %d/%d", out, start_epoch + 1, epochs)

    base_prov = {
        "data": {"yaml": str(cfg.yaml_path.resolve()), "sha256": cfg.sha256, "names": list(cfg.names),
                 "train_images": len(train_ds), "val_images": len(val_ds)},
        "imgsz": list(imgsz),
        "crop": list(crop) if crop else None,
        "optimizer": optimizer, "lr0": lr0, "schedule": schedule, "batch": batch, "seed": seed,
        "epochs": epochs, "hyp": dataclasses.asdict(hyp),
        "world_size": world.world_size, "device": dev.type, "amp": amp or "off", "channels_last": bool(channels_last),
        "sync_bn": bool(sync_bn and world.distributed),
        "runtime": {"nproc": world.local_world_size, "threads": threads, "workers": workers, "patience": patience,
                    "val_images": val_images, "val_every": val_every},
        "distill": None if teacher is None else {"weight": float(distill_weight), "on": "raw head outputs per level"},
        **(provenance or {}),
    }
    if main:
        out.mkdir(parents=True, exist_ok=True)
        if st is None:
            atomic_write_text(out / "args.yaml", yaml.safe_dump(base_prov, sort_keys=False))
    if world.distributed:
        log.info("%d processes, %d images per process and step (global batch %d), %d steps per epoch",
                 world.world_size, batch, global_batch, nb)

    from tqdm import tqdm

    epoch = start_epoch - 1
    for epoch in range(start_epoch, epochs):
        model.train()
        loader.set_epoch(epoch)
        t_epoch = time.perf_counter()
        mloss = torch.zeros(3)
        mkd = 0.0  # the distillation loss's mean over the epoch (gained, per image)
        n_img = 0
        pbar = tqdm(loader, total=nb, desc=f"epoch {epoch + 1}/{epochs}", unit="batch", disable=not progress,
                    file=sys.stderr, dynamic_ncols=True)
        opt.zero_grad(set_to_none=True)
        for i, b in enumerate(pbar):
            ni = i + nb * epoch
            if ni <= nw and nw > 0:
                xi = ni / nw
                for g in opt.param_groups:
                    start = hyp.warmup_bias_lr if g["name"] == "bias" else 0.0
                    g["lr"] = start + (lr0 * lf(epoch) - start) * xi
                    if "momentum" in g:
                        g["momentum"] = hyp.warmup_momentum + (hyp.momentum - hyp.warmup_momentum) * xi
                    elif "betas" in g:
                        m = hyp.warmup_momentum + (hyp.momentum - hyp.warmup_momentum) * xi
                        g["betas"] = (m, g["betas"][1])
            else:
                for g in opt.param_groups:
                    g["lr"] = lr0 * lf(epoch)
            x = torch.from_numpy(b.images).to(dev, non_blocking=True).float().div_(255)
            if channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            step = ni - last_opt_step >= accumulate
            # Gradients are all-reduced (averaged over the ranks) only on the backward pass that
            # precedes an optimizer step; accumulating passes stay local.
            sync = net.no_sync() if world.distributed and not step else contextlib.nullcontext()
            with sync:
                with dd.autocast(dev, amp):
                    preds = net(x)
                    t_raw = teacher_outputs(teacher, x) if distill is not None else None
                loss, parts = loss_fn(preds, torch.from_numpy(b.targets))
                if distill is not None:
                    kd, kd_parts = distill(preds, t_raw)
                    loss = loss + kd
                    mkd = (mkd * i + float(kd_parts.sum())) / (i + 1)
                # (with fp16 an overflow in the forward pass is the GradScaler's: it skips the step)
                if amp != "fp16" and not torch.isfinite(loss):
                    raise RuntimeError(f"training diverged at epoch {epoch}, batch {i}: loss {loss.item()} "
                                       f"(lower --lr0 or check the labels)")
                # The loss is (mean over this rank's batch) x its batch size; DDP averages the
                # ranks' gradients, so x world size makes the step the one of the global batch.
                scaler.scale(loss * world.world_size).backward()
            if step:
                scaler.unscale_(opt)
                torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm=hyp.clip_grad)
                scaler.step(opt)
                scaler.update()
                opt.zero_grad(set_to_none=True)
                ema.update(model)
                last_opt_step = ni
            mloss = (mloss * i + parts.cpu()) / (i + 1)
            n_img += len(b)
            pbar.set_postfix(box=f"{mloss[0]:.4f}", obj=f"{mloss[1]:.4f}", cls=f"{mloss[2]:.4f}",
                             **({"kd": f"{mkd:.4f}"} if distill is not None else {}),
                             targets=len(b.targets), refresh=False)
        pbar.close()
        t_train = time.perf_counter() - t_epoch
        if world.distributed:  # the mean over all ranks (the same number of batches each) and all images
            s = dd.all_sum([*mloss.tolist(), n_img], dev)
            mloss, n_img = torch.tensor(s[:3]) / world.world_size, int(round(s[3]))

        row = {"epoch": epoch + 1, "train_box": float(mloss[0]), "train_obj": float(mloss[1]),
               "train_cls": float(mloss[2]), "train_loss": float(mloss.sum())}
        if distill is not None:
            row["train_distill"] = mkd
        do_val = (epoch + 1) % max(1, val_every) == 0 or epoch + 1 == epochs
        if do_val:
            vals = [float("nan")] * 3
            if main:
                r = evaluate(ema.ema, val_ds, batch=max(1, batch), workers=workers, thresholds=False,
                             progress=progress, names=cfg.names, device=str(dev))
                vals = [r.map50, r.map, r.fitness]
            if world.distributed:  # every rank takes the same best/patience decisions
                vals = dd.broadcast_floats(vals, dev)
            row.update({"val_map50": vals[0], "val_map50_95": vals[1]})
            fitness = vals[2]
        else:
            row.update({"val_map50": float("nan"), "val_map50_95": float("nan")})
            fitness = -1.0
        row.update({f"lr_{g['name']}": float(g["lr"]) for g in opt.param_groups})
        row.update({"train_images_per_s": n_img / max(t_train, 1e-9), "epoch_s": time.perf_counter() - t_epoch})
        history.append(row)
        improved = do_val and fitness > best_fitness
        if improved:
            best_fitness, best_epoch = fitness, epoch
            best_state = {k: v.detach().to("cpu", torch.float32 if v.is_floating_point() else None, copy=True)
                          for k, v in ema.ema.state_dict().items()}
        if main:
            metrics = {k: row[k] for k in ("val_map50", "val_map50_95")}
            prov = {**base_prov, "epoch": epoch + 1, "metrics": {**metrics, "fitness": fitness},
                    "best_epoch": best_epoch + 1, "train_seconds": time.time() - t_start}
            # Checkpoints hold CPU tensors only (the EMA in float32): they load on any device.
            train_state = dd.host_state({
                "model": model.state_dict(), "ema_updates": ema.updates, "optimizer": opt.state_dict(),
                "scaler": scaler.state_dict() if scaler.is_enabled() else None,
                "epoch": epoch, "best_fitness": best_fitness, "best_epoch": best_epoch, "history": history,
                "last_opt_step": last_opt_step, "torch_rng": torch.get_rng_state(), "args": base_prov,
            })
            host = dd.host_model(ema.ema)
            # last.pt holds the EMA weights (what is evaluated and deployed) and the resume state.
            models.save_checkpoint(host, out / "last.pt", provenance=prov, train_state=train_state, epoch=epoch + 1)
            if improved:
                models.save_checkpoint(host, out / "best.pt", provenance=prov)
            _write_results(out / RESULTS_FILE, history)
            log.info(f"epoch {epoch + 1}/{epochs}: loss {row['train_loss']:.4f}  mAP50 {row['val_map50']:.4f}  "
                     f"mAP50-95 {row['val_map50_95']:.4f}  {row['train_images_per_s']:.2f} img/s")
        if patience > 0 and best_epoch >= 0 and epoch - best_epoch >= patience:
            log.info("no improvement for %d epochs: stopping early (best epoch %d)", patience, best_epoch + 1)
            break

    best_path = out / "best.pt" if (out / "best.pt").exists() else None
    best_model = dd.host_model(ema.ema)  # CPU, float32, contiguous, plain BatchNorm
    if best_state is not None:
        best_model.load_state_dict(best_state)
    elif best_path is not None:
        best_model.load_state_dict(models.load_model(best_path).state_dict())
    result = TrainResult(out, best_path, out / "last.pt" if (out / "last.pt").exists() else None, best_epoch + 1,
                         best_fitness, epoch + 1, history, best_model)
    if final_eval and best_path is not None and main:
        ev = evaluate(best_model, cfg, imgsz=imgsz, batch=max(1, batch), workers=workers, progress=progress,
                      device=str(dev))
        ev.provenance["weights"] = {"path": str(best_path), "sha256": file_sha256(best_path)}
        ev.provenance["training"] = base_prov
        ev.write_json(out / "eval.json")
        result.final_eval = ev
    return result


def train(model, data, *, imgsz: tuple[int, int], epochs: int, out, batch: int = 16, crop=None,
          optimizer: str = "sgd", lr0: float | None = None, schedule: str = "linear", hyp: Hyp = Hyp(),
          workers: int = 2, seed: int = 0, patience: int = 0, val_images: int | None = None,
          val_every: int = 1, final_eval: bool = True, threads: int | None = None, progress: bool = True,
          provenance: dict | None = None, device: str = "auto", amp: str = "auto", channels_last: bool = True,
          sync_bn: bool = False, teacher=None, distill_weight: float = 1.0,
          _resume_state: dict | None = None) -> TrainResult:
    """Train ``model`` (a torch module in the models contract) on ``data`` (data.yaml or DataConfig).

    ``imgsz`` (W, H) is the full-frame network input (validation runs there); ``crop`` (W, H)
    trains on native-scale windows of it. ``out`` is the run folder. ``patience`` > 0 stops
    after that many epochs without a better fitness. ``val_images`` caps the per-epoch
    validation set (the final evaluation uses all of it). ``threads``: torch threads while
    training (default: all cores, divided among the processes of this machine; restored
    afterwards). ``device``: ``auto|cpu|cuda|cuda:N``; ``amp``: ``auto|off|fp16|bf16``
    (:func:`models.distributed.resolve_amp`); ``channels_last``: convolutions in NHWC memory.
    ``teacher``: a model of the same classes, strides and anchors (the unpruned original of a
    pruned or activation-swapped student) whose raw head outputs the student also learns
    (:mod:`models.distill`), weighted ``distill_weight`` against the label loss.

    Started by torchrun (``RANK``/``WORLD_SIZE`` set) or inside an initialized process group,
    it trains data-parallel: ``batch`` images per process and step, rank 0 writes the run
    folder; ``sync_bn`` (CUDA only) synchronizes BatchNorm statistics over the processes.

    Returns a :class:`TrainResult` (its model on the CPU); ``model`` itself ends with the last
    training weights in float32, on the device it came on.
    """
    import torch

    from models import distributed as dd

    world = dd.world_from_env()
    dev = dd.place(dd.resolve_device(device), world)
    amp_mode = dd.resolve_amp(amp, dev)
    check_sync_bn(sync_bn, world.world_size, dev)
    home = next(iter(model.parameters())).device
    before = torch.get_num_threads()
    torch.set_num_threads(threads or max(1, (os.cpu_count() or 1) // max(1, world.local_world_size)))
    created = dd.setup(world, dev)
    try:
        return _train(model, data, imgsz=imgsz, epochs=epochs, out=out, batch=batch, crop=crop, optimizer=optimizer,
                      lr0=lr0, schedule=schedule, hyp=hyp, workers=workers, seed=seed, patience=patience,
                      val_images=val_images, val_every=val_every, final_eval=final_eval, progress=progress,
                      provenance=provenance, _resume_state=_resume_state, dev=dev, amp=amp_mode,
                      channels_last=channels_last, sync_bn=sync_bn, world=world, teacher=teacher,
                      distill_weight=distill_weight, threads=threads)
    finally:
        torch.set_num_threads(before)
        dd.revert_sync_batchnorm(model)
        model.to(device=home, memory_format=torch.contiguous_format)
        dd.teardown(created)


def check_sync_bn(sync_bn: bool, processes: int, device) -> None:
    """--sync-bn needs CUDA: PyTorch's SyncBatchNorm has no CPU implementation."""
    if sync_bn and processes > 1 and device.type != "cuda":
        raise UserError("--sync-bn: PyTorch's SyncBatchNorm runs on CUDA devices only; on a CPU each process keeps "
                        "its own BatchNorm statistics (leave --sync-bn out)")


# ---------------------------------------------------------------------------------------------
# command


def add_arguments(p) -> None:
    p.add_argument("--data", metavar="DATA.yaml", help="dataset description (upstream YOLO format)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--cfg", metavar="NAME", help="train from scratch: yolov5n/s/m/l/x, yolov5n6..x6, or a cfg YAML")
    src.add_argument("--weights", metavar="PT", help="fine-tune from a checkpoint (upstream .pt or the project's)")
    p.add_argument("--imgsz", nargs=2, type=int, metavar=("W", "H"), help="full-frame network input, e.g. 1280 768")
    p.add_argument("--epochs", type=int, help="number of epochs (with --resume: a new total, optional)")
    p.add_argument("--batch", type=int, default=16, help="images per batch and process (default 16)")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder: checkpoints, results.csv, eval.json")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR from its last epoch")
    p.add_argument("--act", choices=("silu", "relu"), default=None, help="activation (default: the model's, silu)")
    p.add_argument("--optimizer", choices=OPTIMIZERS, default="sgd", help="sgd (default) or adamw")
    p.add_argument("--lr0", type=float, default=None, help="initial learning rate (default 0.01 sgd, 0.001 adamw)")
    p.add_argument("--schedule", choices=SCHEDULES, default="linear", help="learning-rate decay (default linear)")
    p.add_argument("--crop", nargs=2, type=int, metavar=("W", "H"), default=None,
                   help="train on native-scale W x H windows of the letterboxed frames (e.g. 640 384)")
    p.add_argument("--workers", type=int, default=None, help="image loading threads (default 2)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per process (default: all cores / processes on this machine)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialization, shuffling and augmentation")
    p.add_argument("--patience", type=int, default=None,
                   help="stop after N epochs without improvement (default 0: never)")
    p.add_argument("--hyp", metavar="HYP.yaml", default=None, help="override hyperparameters (see docs/training.md)")
    p.add_argument("--mosaic", type=float, default=None, help="probability of a 4-image mosaic (default 1.0)")
    p.add_argument("--val-images", type=int, default=None,
                   help="per-epoch validation on the first N val images (default, or 0: all)")
    p.add_argument("--val-every", type=int, default=None, help="validate every N epochs (default 1; always the last)")
    p.add_argument("--device", default="auto", help="auto (CUDA if available, else CPU), cpu, cuda or cuda:N")
    p.add_argument("--amp", default="auto", choices=AMP_MODES,
                   help="mixed precision: auto (fp16 on CUDA, off on CPU), off, fp16 (CUDA), bf16 (AVX512-BF16/AMX CPUs)")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=True,
                   help="NHWC convolutions (default on: measured faster on CPU)")
    p.add_argument("--nproc", type=int, default=None,
                   help="data-parallel processes on this machine, started through torchrun (CPU: at most the "
                        "cores, CUDA: at most the GPUs)")
    p.add_argument("--sync-bn", action="store_true", help="synchronize BatchNorm statistics across processes (CUDA)")
    p.add_argument("--teacher", metavar="PT", default=None,
                   help="distil from this model (same classes, strides, anchors): its raw head outputs are learned too")
    p.add_argument("--distill-weight", type=float, default=1.0, metavar="W",
                   help="weight of the distillation loss against the label loss (default 1.0)")



def _need(args, *names):
    for n in names:
        if getattr(args, n) is None:
            raise UserError(f"--{n.replace('_', '-')} is required (unless --resume)")


RUNTIME_DEFAULTS = {"workers": 2, "patience": 0, "val_images": None, "val_every": 1, "threads": None}
"""How a run is run (not what it trains): given again on --resume or taken from the run's args.yaml."""


def _runtime(args, recorded: dict | None = None) -> dict:
    """The runtime settings of ``args``: those given on the command line, else ``recorded`` (the
    run's own, on --resume), else :data:`RUNTIME_DEFAULTS`; plus device, amp, channels-last, sync-bn."""
    kw = dict(RUNTIME_DEFAULTS)
    kw.update({k: v for k, v in (recorded or {}).items() if k in kw})
    kw.update({k: getattr(args, k) for k in kw if getattr(args, k) is not None})
    if kw["val_images"] == 0:
        kw["val_images"] = None
    return {**kw, "device": args.device, "amp": args.amp, "channels_last": args.channels_last,
            "sync_bn": args.sync_bn}


def _prepare(args):
    """Everything a new run needs before training: (model, data, train() keywords); UserErrors first."""
    import torch

    import models

    out = Path(args.out)
    _need(args, "data", "imgsz", "epochs")
    if args.cfg is None and args.weights is None:
        raise UserError("give --cfg NAME (from scratch) or --weights PT (fine-tune)")
    if (out / "last.pt").exists():
        raise UserError(f"{out} already holds a run; use --resume to continue it or choose a new --out")
    data = load_data_config(args.data)
    hyp = load_hyp(args.hyp) if args.hyp else Hyp()
    if args.mosaic is not None:
        hyp = dataclasses.replace(hyp, mosaic=args.mosaic)
        try:
            hyp.augment()
        except ValueError as exc:
            raise UserError(f"--mosaic: {exc}") from None
    torch.manual_seed(args.seed)
    if args.cfg:
        model = models.build_model(args.cfg, nc=data.nc, act=args.act or "silu", names=list(data.names))
        prov = {"cfg": args.cfg, "parent": None}
    else:
        model = models.load_model(args.weights)
        _check_data_vs_model(model, data)
        if args.act and args.act != model.act:
            model = _swap_activation(model, args.act, args.weights)
        prov = {"cfg": model.cfg.get("name") if isinstance(model.cfg, dict) else None,
                "parent": {"path": str(args.weights), "sha256": file_sha256(args.weights)}}
    teacher = None
    if args.teacher:
        if not args.distill_weight >= 0:
            raise UserError(f"--distill-weight {args.distill_weight}: must be >= 0")
        teacher = models.load_model(args.teacher)
        from models.distill import check_teacher

        check_teacher(teacher, model)
        prov["teacher"] = {"path": str(args.teacher), "sha256": file_sha256(args.teacher)}
    kw = dict(imgsz=tuple(args.imgsz), epochs=args.epochs, out=out, batch=args.batch,
              crop=tuple(args.crop) if args.crop else None, optimizer=args.optimizer, lr0=args.lr0,
              schedule=args.schedule, hyp=hyp, seed=args.seed, provenance=prov, teacher=teacher,
              distill_weight=args.distill_weight, **_runtime(args))
    return model, data, kw


def run(args) -> int:
    from models import distributed as dd

    world = dd.world_from_env()
    if args.nproc is not None and dd.under_launcher():
        raise UserError("--nproc starts torchrun itself; under torchrun leave it out (its --nproc-per-node sets the "
                        "processes)")
    dev = dd.resolve_device(args.device)
    dd.resolve_amp(args.amp, dev)
    point = _resume_point(Path(args.out), args.epochs) if args.resume else None
    # a run resumes as it ran (processes, threads, validation) unless told otherwise
    recorded = {} if point is None else dict(point[1]["args"].get("runtime")
                                             or {"nproc": point[1]["args"].get("world_size", 1)})
    rt = _runtime(args, recorded)
    nproc = args.nproc if args.nproc is not None else 1 if dd.under_launcher() else int(recorded.get("nproc") or 1)
    dd.check_nproc(nproc, dev)
    check_sync_bn(args.sync_bn, max(nproc, world.world_size), dev)
    if args.batch <= 0:
        raise UserError(f"--batch must be positive, got {args.batch}")
    if nproc > 1:
        # Check here what can be checked without the images, so that a mistake is one line
        # before any process starts; then the same command runs in each of torchrun's workers.
        if point is not None:
            st = point[1]
            data, imgsz = load_data_config(st["args"]["data"]["yaml"]), st["args"]["imgsz"]
        else:
            model, data, kw = _prepare(args)
            imgsz = _check_settings(model, data, imgsz=kw["imgsz"], crop=kw["crop"], epochs=kw["epochs"],
                                    optimizer=kw["optimizer"], lr0=kw["lr0"], schedule=kw["schedule"], hyp=kw["hyp"])[0]
        # the labels and image headers, as each worker will open them
        YoloDataset.from_config(data, "train", tuple(imgsz))
        YoloDataset(data.images("val")[: rt["val_images"]], data.nc, tuple(imgsz), source=f"{data.yaml_path} [val]")
        return dd.launch(nproc, module_argv(args), threads=rt["threads"])
    if not world.main:  # logs from rank 0 only (warnings and errors from all)
        logging.getLogger().setLevel(logging.WARNING)
    if args.resume:
        res = resume(Path(args.out), epochs=args.epochs, **rt)
    else:
        model, data, kw = _prepare(args)
        res = train(model, data, **kw)
    if world.main:
        _report(res)
    return 0


def module_argv(args) -> list[str]:
    """The flags of ``args`` for ``python -m models.train`` (all but --nproc), as parsed values."""
    p = argparse.ArgumentParser(add_help=False)
    add_arguments(p)
    argv: list[str] = []
    for a in p._actions:
        if not a.option_strings or a.dest == "nproc":
            continue
        v = getattr(args, a.dest, a.default)
        if v is None or v == a.default:
            continue
        flag = a.option_strings[0]
        if isinstance(a, argparse.BooleanOptionalAction):
            argv.append(flag if v else "--no-" + flag[2:])
        elif a.nargs == 0:  # store_true
            argv.append(flag)
        elif isinstance(v, (list, tuple)):
            argv += [flag, *(str(x) for x in v)]
        else:
            argv += [flag, str(v)]
    return argv


def _resume_point(out: Path, epochs: int | None):
    """(checkpoint, train state, new total epochs) of the run in ``out``, or a UserError."""
    import models

    last = out / "last.pt"
    if not last.is_file():
        raise UserError(f"{out}: no run to resume (last.pt missing); start one without --resume")
    ck = models.load_checkpoint(last)
    st = ck.train_state
    if not isinstance(st, dict) or "optimizer" not in st:
        raise UserError(f"{last}: holds no training state (not written by edge-models train); fine-tune it with "
                        f"--weights instead")
    epochs = int(epochs or st["args"]["epochs"])
    if st["epoch"] + 1 >= epochs:
        raise UserError(f"{out}: already trained {st['epoch'] + 1} epochs; pass a larger --epochs to train longer")
    return ck, st, epochs


def resume(out, epochs: int | None = None, **kw) -> TrainResult:
    """Continue the run in ``out`` from its last.pt (optionally to a larger total of ``epochs``).

    ``kw`` may set workers, patience, val_images, val_every, threads, progress, device, amp,
    channels_last, sync_bn; everything else (data, sizes, optimizer, hyperparameters, seed)
    comes from the run itself. Under torchrun every rank loads the same last.pt.
    """
    from models import distributed as dd

    out = Path(out)
    ck, st, epochs = _resume_point(out, epochs)
    a = st["args"]
    prov = {k: a[k] for k in ("parent", "cfg", "teacher") if k in a}
    teacher = None
    if a.get("teacher"):  # a distilled run resumes with its teacher, checked against what it was
        import models

        tp = a["teacher"]["path"]
        if not Path(tp).is_file() or file_sha256(tp) != a["teacher"]["sha256"]:
            raise UserError(f"{out}: its teacher {tp} is missing or changed since the run started; restore it to resume")
        teacher = models.load_model(tp)
    kw.setdefault("distill_weight", float((a.get("distill") or {}).get("weight", 1.0)))
    data = load_data_config(a["data"]["yaml"])
    if data.sha256 != a["data"]["sha256"]:
        log.warning("%s changed since the run started (sha256 differs); resuming with the new file", data.yaml_path)
    was, now = int(a.get("world_size", 1)), dd.world_from_env().world_size
    if was != now:
        log.warning("%s was trained with %d process(es) and resumes with %d: the global batch changes from %d to %d "
                    "images (not the same as an uninterrupted run)", out, was, now, was * a["batch"], now * a["batch"])
    return train(ck.model, data, imgsz=tuple(a["imgsz"]), epochs=epochs, out=out, batch=a["batch"],
                 crop=a["crop"], optimizer=a["optimizer"], lr0=a["lr0"], schedule=a["schedule"], hyp=Hyp(**a["hyp"]),
                 seed=a["seed"], provenance=prov, teacher=teacher, _resume_state=st, **kw)


def _swap_activation(model, act: str, where):
    import models

    new = models.build_model(model.cfg, act=act, names=list(model.names))
    try:
        new.load_state_dict(model.state_dict(), strict=True)
    except RuntimeError:
        raise UserError(f"{where}: cannot rebuild this model with --act {act} (non-standard layers); "
                        f"swap activations with edge-export") from None
    return new


def _report(res: TrainResult) -> None:
    if res.final_eval is not None:
        print(res.final_eval.table())
    print(f"best epoch {res.best_epoch}: fitness {res.best_fitness:.4f}; checkpoints in {res.out} "
          f"(best.pt, last.pt), metrics in {res.out / RESULTS_FILE}" + (", thresholds in eval.json" if
                                                                            res.final_eval else ""))


if __name__ == "__main__":
    # ``torchrun --nproc-per-node N -m models.train ARGS``: each worker runs ``edge-models train ARGS``
    # (``edge-models train --nproc N ARGS`` starts exactly this).
    from models.cli import main as _cli
    from models.distributed import report_user_error

    sys.argv[0] = "edge-models"
    _rc = _cli(["train", *sys.argv[1:]])
    if _rc == 2:
        report_user_error()
    sys.exit(_rc)
