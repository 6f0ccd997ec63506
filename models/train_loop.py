"""The training loop: :func:`train` fits a YOLOv5-family model (any model object in the models contract,
e.g. a pruned one with non-standard channel counts) to a YOLO-format dataset on a CPU, a GPU or
data-parallel under torchrun, with the pieces of :mod:`models.recipe`: warm-up of learning rate,
momentum and bias learning rate, then the schedule; gradients accumulated to a nominal batch of 64;
gradient-norm clipping; the EMA of the weights, which is what is validated and saved. Every epoch: val
mAP50 and mAP50-95 of the EMA model into ``RUN_DIR/results.csv``, ``last.pt`` and (when the fitness 0.1
mAP50 + 0.9 mAP50-95 improves) ``best.pt`` through :func:`models.save_checkpoint`; ``last.pt`` also
carries the training state (weights, optimizer, EMA count, epoch, RNG) that :func:`models.train.resume`
continues from. At the end ``best.pt`` is evaluated fully (thresholds t_l) into ``RUN_DIR/eval.json``.
The command is :mod:`models.train`.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from earlap.errors import UserError
from models.data import BatchLoader, DataConfig, YoloDataset, load_data_config
from models.evaluate import atomic_write_text, check_imgsz, evaluate, file_sha256
from models.recipe import OPTIMIZERS, Hyp, ModelEMA, lr_factor, make_optimizer

log = logging.getLogger(__name__)

RESULTS_FILE = "results.csv"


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
    fields = list(dict.fromkeys(k for r in rows for k in r))  # every column, in order of first appearance
    w = csv.DictWriter(s, fieldnames=fields, restval="", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, s.getvalue())


def check_data_vs_model(model, data: DataConfig) -> None:
    nc = int(model.model[-1].no) - 5
    if nc != data.nc:
        raise UserError(f"the model has nc={nc} but {data.yaml_path} has nc={data.nc}; train from --cfg, or "
                        f"use a dataset with the model's classes")


# ---------------------------------------------------------------------------------------------
# the loop


def check_settings(model, cfg: DataConfig, *, imgsz, crop, epochs, optimizer, lr0, schedule, hyp):
    """The checks of a run's settings against its model and data; returns (imgsz, crop, lr0)."""
    check_data_vs_model(model, cfg)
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
    imgsz, crop, lr0 = check_settings(model, cfg, imgsz=imgsz, crop=crop, epochs=epochs, optimizer=optimizer,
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
        # the precision each epoch ran in: rows written before the column existed ran in what the
        # run last ran in (recorded in its train state), the only precision such code could resume in
        prev_args = st.get("args") or {}
        for r in history:
            r.setdefault("amp", prev_args.get("amp", "off"))
        changed = [f"{k} {prev_args.get(k)} -> {v}" for k, v in (("amp", amp or "off"), ("device", dev.type),
                                                                 ("channels_last", bool(channels_last)),
                                                                 ("world_size", world.world_size))
                   if k in prev_args and prev_args.get(k) != v]
        log.info("resuming %s at epoch %d/%d%s", out, start_epoch + 1, epochs,
                 f" (runtime changed: {', '.join(changed)})" if changed else "")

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
               "train_cls": float(mloss[2]), "train_loss": float(mloss.sum()), "amp": amp or "off"}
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

