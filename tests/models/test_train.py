"""Training: a short run lowers the loss, resume continues exactly, fine-tuning a pruned model, bad input."""

import copy
import csv
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

import models
from earlap.errors import UserError
from models.cli import main as cli
from models.data import BatchLoader, YoloDataset, load_data_config
from models.loss import DetectionLoss
from models.train import Hyp, load_hyp, train

COLORS = [(0, 0, 255), (0, 255, 0), (255, 0, 0)]
NAMES = ["red", "green", "blue"]
SIZE = (96, 64)
# Small runs: no gradient accumulation (nbs = batch), no warm-up, mild augmentation.
HYP = Hyp(nbs=4, warmup_epochs=0, scale=0.1, translate=0.05, mosaic=0.0)


def make_dataset(root: Path, n_train=8, n_val=4, seed=0) -> Path:
    rng = np.random.default_rng(seed)
    w, h = SIZE
    for split, n in (("train", n_train), ("val", n_val)):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            img = np.full((h, w, 3), 60, np.uint8)
            lines = []
            for c in rng.permutation(3)[: rng.integers(1, 3)]:
                bw, bh = (int(v) for v in rng.integers(14, 30, 2))
                x0 = int(rng.integers(c * 32, c * 32 + 32 - bw + 1))  # each class in its own third
                y0 = int(rng.integers(0, h - bh))
                img[y0 : y0 + bh, x0 : x0 + bw] = COLORS[c]
                lines.append(f"{c} {(x0 + bw / 2) / w:.6f} {(y0 + bh / 2) / h:.6f} {bw / w:.6f} {bh / h:.6f}")
            cv2.imwrite(str(root / "images" / split / f"{i:03d}.png"), img)
            (root / "labels" / split / f"{i:03d}.txt").write_text("\n".join(lines) + "\n")
    (root / "data.yaml").write_text(f"train: images/train\nval: images/val\nnames: {NAMES}\n")
    return root / "data.yaml"


def fixed_loss(model, yml) -> float:
    """The loss of ``model`` on the whole un-augmented training set, with batch statistics (as in
    training; after a few steps the running BatchNorm statistics have not caught up yet)."""
    ds = YoloDataset.from_config(load_data_config(yml), "train", SIZE)
    m = copy.deepcopy(model).train()
    fn = DetectionLoss(m, SIZE)
    total = 0.0
    with torch.no_grad():
        for b in BatchLoader(ds, 4, workers=0):
            total += fn(m(torch.from_numpy(b.images).float() / 255), torch.from_numpy(b.targets))[0].item()
    return total


def read_results(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_short_training_lowers_the_loss(tmp_path):
    yml = make_dataset(tmp_path)
    torch.manual_seed(0)
    model = models.build_model("yolov5n", nc=3, names=NAMES)
    before = fixed_loss(model, yml)
    res = train(model, yml, imgsz=SIZE, epochs=6, out=tmp_path / "run", batch=4, optimizer="adamw", lr0=0.01,
                hyp=HYP, workers=1, progress=False, threads=1)
    assert fixed_loss(model, yml) < 0.85 * before  # the trained weights
    assert fixed_loss(res.model, yml) < before  # the EMA the run keeps
    rows = read_results(tmp_path / "run" / "results.csv")
    assert [int(r["epoch"]) for r in rows] == list(range(1, 7))
    assert float(rows[-1]["train_loss"]) < float(rows[0]["train_loss"])
    assert all(0 <= float(r["val_map50"]) <= 1 for r in rows)
    best = models.load_checkpoint(tmp_path / "run" / "best.pt")
    assert best.model.names == NAMES and best.provenance["data"]["sha256"] == load_data_config(yml).sha256
    assert best.provenance["imgsz"] == list(SIZE) and best.provenance["epoch"] == res.best_epoch
    assert res.final_eval is not None and set(res.final_eval.thresholds) == set(NAMES)
    assert (tmp_path / "run" / "eval.json").is_file()
    # The returned model is the best EMA model, a separate object.
    sd_best, sd_res = best.model.state_dict(), res.model.state_dict()
    assert all(torch.allclose(sd_best[k].float(), sd_res[k].float()) for k in sd_best)


def test_each_epoch_records_its_precision_and_a_resume_says_what_changed(tmp_path, caplog):
    """results.csv has the precision every epoch trained in (``amp``); a resume whose runtime settings
    differ from the run's (here channels-last, which every CPU has) says so in its log line; rows of
    a run written before the column existed get the precision the run last ran in."""
    import logging

    yml = make_dataset(tmp_path, n_train=3, n_val=1)
    common = [str(c) for c in ["--data", yml, "--cfg", "yolov5n", "--imgsz", *SIZE, "--batch", 3, "--workers", 0,
                               "--seed", 1, "--threads", 1, "--val-every", 2]]
    run = tmp_path / "run"
    assert cli(["train", *common, "--epochs", "1", "--amp", "off", "--out", str(run)]) == 0
    rows = read_results(run / "results.csv")
    assert [r["amp"] for r in rows] == ["off"]
    # an older run's train state: history rows without the column
    ck = models.load_checkpoint(run / "last.pt")
    for r in ck.train_state["history"]:
        del r["amp"]
    models.save_checkpoint(ck.model, run / "last.pt", provenance=ck.provenance, train_state=ck.train_state, epoch=ck.epoch)
    with caplog.at_level(logging.INFO, logger="models.train_loop"):
        assert cli(["train", "--out", str(run), "--resume", "--epochs", "2", "--no-channels-last"]) == 0
    line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("resuming"))
    assert line.endswith("at epoch 2/2 (runtime changed: channels_last True -> False)"), line
    rows = read_results(run / "results.csv")
    assert [(r["epoch"], r["amp"]) for r in rows] == [("1", "off"), ("2", "off")]
    # the same settings again: nothing said
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="models.train_loop"):
        assert cli(["train", "--out", str(run), "--resume", "--epochs", "3", "--no-channels-last"]) == 0
    line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("resuming"))
    assert line.endswith("at epoch 3/3"), line


def test_results_csv_keeps_every_column_of_every_row(tmp_path):
    from models.train_loop import _write_results

    _write_results(tmp_path / "r.csv", [{"epoch": 1, "loss": 0.5}, {"epoch": 2, "loss": 0.25, "amp": "bf16"}])
    assert read_results(tmp_path / "r.csv") == [{"epoch": "1", "loss": "0.5", "amp": ""},
                                                {"epoch": "2", "loss": "0.25", "amp": "bf16"}]


def test_resume_continues_from_the_saved_epoch(tmp_path, capsys, monkeypatch):
    yml = make_dataset(tmp_path, n_train=6, n_val=2)
    (tmp_path / "hyp.yaml").write_text("nbs: 3\nwarmup_epochs: 1\nscale: 0.1\n")
    common = ["--data", yml, "--cfg", "yolov5n", "--imgsz", *SIZE, "--batch", 3, "--hyp", tmp_path / "hyp.yaml",
              "--workers", 1, "--seed", 3, "--epochs", 3, "--threads", 1]
    common = [str(c) for c in common]
    assert cli(["train", *common, "--out", str(tmp_path / "straight")]) == 0
    # The same run, interrupted while validating epoch 3 (after last.pt of epoch 2 was written).
    import models.train_loop as mtrain

    calls = []
    real_evaluate = mtrain.evaluate

    def interrupting(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_evaluate(*a, **k)

    monkeypatch.setattr(mtrain, "evaluate", interrupting)
    assert cli(["train", *common, "--out", str(tmp_path / "split")]) == 130
    monkeypatch.setattr(mtrain, "evaluate", real_evaluate)
    two = read_results(tmp_path / "split" / "results.csv")
    assert len(two) == 2 and models.load_checkpoint(tmp_path / "split" / "last.pt").epoch == 2
    assert cli(["train", "--out", str(tmp_path / "split"), "--resume"]) == 0
    three = read_results(tmp_path / "split" / "results.csv")
    assert [r["epoch"] for r in three] == ["1", "2", "3"] and three[:2] == two
    last = models.load_checkpoint(tmp_path / "split" / "last.pt")
    assert last.epoch == 3 and last.provenance["epochs"] == 3
    # ... with the run's own runtime settings (none given again)
    assert last.provenance["runtime"] == {"nproc": 1, "threads": 1, "workers": 1, "patience": 0, "val_images": None,
                                          "val_every": 1}
    # Resuming restored weights, optimizer, EMA and schedule: the same as never stopping.
    ref = models.load_checkpoint(tmp_path / "straight" / "last.pt")
    for k, v in ref.model.state_dict().items():
        torch.testing.assert_close(last.model.state_dict()[k], v, rtol=1e-4, atol=1e-5)
    straight = read_results(tmp_path / "straight" / "results.csv")
    assert float(three[2]["train_loss"]) == pytest.approx(float(straight[2]["train_loss"]), rel=1e-4)
    # A finished run says so (a larger --epochs extends it); a folder without a run cannot be resumed.
    capsys.readouterr()
    assert cli(["train", "--out", str(tmp_path / "split"), "--resume"]) == 2
    assert "already trained 3 epochs" in capsys.readouterr().err
    assert cli(["train", "--out", str(tmp_path / "empty"), "--resume"]) == 2
    assert "no run to resume" in capsys.readouterr().err


def _prune_bottleneck(model, keep: int):
    """Keep ``keep`` of the hidden channels of the first C3's bottleneck (a non-standard count)."""
    b = model.model[2].m[0]
    idx = torch.arange(keep)
    old1, old2 = b.cv1, b.cv2
    c1 = nn.Conv2d(old1.conv.in_channels, keep, 1, 1, 0, bias=False)
    c1.weight.data = old1.conv.weight.data[idx].clone()
    bn = nn.BatchNorm2d(keep, eps=old1.bn.eps, momentum=old1.bn.momentum)
    for n in ("weight", "bias", "running_mean", "running_var"):
        getattr(bn, n).data = getattr(old1.bn, n).data[idx].clone()
    old1.conv, old1.bn = c1, bn
    c2 = nn.Conv2d(keep, old2.conv.out_channels, 3, 1, 1, bias=False)
    c2.weight.data = old2.conv.weight.data[:, idx].clone()
    old2.conv = c2
    return model


def test_fine_tune_a_pruned_model_object(tmp_path):
    yml = make_dataset(tmp_path, n_train=4, n_val=2)
    torch.manual_seed(1)
    model = _prune_bottleneck(models.build_model("yolov5n", nc=3, names=NAMES), keep=11)
    res = train(model, yml, imgsz=SIZE, epochs=2, out=tmp_path / "ft", batch=2, crop=(64, 64),
                hyp=dataclasses.replace(HYP, nbs=2), workers=0, progress=False, final_eval=False, threads=1)
    assert res.model.model[2].m[0].cv1.conv.out_channels == 11
    back = models.load_model(tmp_path / "ft" / "best.pt")
    assert back.model[2].m[0].cv1.conv.out_channels == 11
    x = torch.rand(1, 3, *SIZE[::-1])
    torch.testing.assert_close(back(x)[0], res.model.eval()(x)[0])
    assert read_results(tmp_path / "ft" / "results.csv")[0]["epoch"] == "1"


def _error_lines(stderr: str) -> list[str]:
    """The error lines of a command's stderr (log lines of INFO level may precede them)."""
    return [line for line in stderr.strip().splitlines() if " error: " in line]


def test_bad_input(tmp_path, capsys):
    yml = make_dataset(tmp_path, n_train=2, n_val=1)
    models.save_checkpoint(models.build_model("yolov5n", nc=2), tmp_path / "nc2.pt")
    (tmp_path / "bad_hyp.yaml").write_text("lr0: 0.01\nlearning_rate: 3\n")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(b"x")
    base = ["train", "--data", str(yml), "--epochs", "1", "--batch", "2", "--threads", "1"]
    cases = [
        ([*base, "--cfg", "yolov5n", "--imgsz", "96", "64", "--out", str(tmp_path / "run")], "already holds a run"),
        ([*base, "--weights", str(tmp_path / "nc2.pt"), "--imgsz", "96", "64", "--out", str(tmp_path / "a")], "nc=2"),
        ([*base, "--cfg", "yolov5n", "--imgsz", "100", "64", "--out", str(tmp_path / "b")], "stride"),
        ([*base, "--cfg", "yolov5n", "--imgsz", "96", "64", "--crop", "128", "64", "--out", str(tmp_path / "c")],
         "--crop"),
        ([*base, "--cfg", "yolov5n", "--imgsz", "96", "64", "--hyp", str(tmp_path / "bad_hyp.yaml"), "--out",
          str(tmp_path / "d")], "learning_rate"),
        ([*base, "--imgsz", "96", "64", "--out", str(tmp_path / "e")], "--cfg"),
        (["train", "--cfg", "yolov5n", "--out", str(tmp_path / "f")], "--data"),
        ([*base, "--cfg", "nosuchnet", "--imgsz", "96", "64", "--out", str(tmp_path / "g")], "nosuchnet"),
    ]
    for argv, needle in cases:
        capsys.readouterr()
        assert cli(argv) == 2, argv
        err = _error_lines(capsys.readouterr().err)
        assert len(err) == 1 and needle in err[0], (argv, err)
    # A malformed label line and an undecodable image stop the run before it starts, naming them.
    bad_ds = make_dataset(tmp_path / "bad_ds", n_train=2, n_val=1)
    label = tmp_path / "bad_ds" / "labels" / "train" / "001.txt"
    label.write_text("0 0.5 0.5 0.2 0.2\n1 0.5 0.5 0.2\n")
    image = tmp_path / "bad_ds" / "images" / "val" / "000.png"
    for fix, needle in ((None, f"{label}:2"), ("label", str(image))):
        if fix == "label":
            label.write_text("0 0.5 0.5 0.2 0.2\n")
            image.write_bytes(b"not a png")
        capsys.readouterr()
        assert cli(["train", "--data", str(bad_ds), "--cfg", "yolov5n", "--imgsz", "96", "64", "--epochs", "1",
                    "--out", str(tmp_path / "h"), "--threads", "1"]) == 2
        err = _error_lines(capsys.readouterr().err)
        assert len(err) == 1 and needle in err[0], err
    for name in "abcdefgh":
        assert not (tmp_path / name / "last.pt").exists()
    with pytest.raises(UserError, match="must be a number"):
        (tmp_path / "h.yaml").write_text("lr0: fast\n")
        load_hyp(tmp_path / "h.yaml")
