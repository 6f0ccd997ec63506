"""Distillation in the fine-tunes (models.distill): the loss pulls a student's head outputs to the
teacher's, a pruned student distils from its original, and a teacher of other classes is refused."""

import copy
import dataclasses
import sys
from pathlib import Path

import pytest
import torch

import models
from earlap.errors import UserError
from models.cli import main as cli
from models.distill import DistillLoss, check_teacher, teacher_outputs
from models.loss import DetectionLoss
from models.train import train

sys.path.insert(0, str(Path(__file__).parent))
from test_train import HYP, NAMES, SIZE, _error_lines, _prune_bottleneck, make_dataset, read_results  # noqa: E402


def _raw(model, x):
    model.train()
    return model(x)


def test_the_loss_is_stationary_at_the_teacher_and_pulls_towards_it():
    torch.manual_seed(0)
    teacher = models.build_model("yolov5n", nc=3, names=NAMES).eval()
    x = torch.rand(2, 3, SIZE[1], SIZE[0])
    t_raw = teacher_outputs(teacher, x)
    kd = DistillLoss(DetectionLoss(teacher, SIZE))
    # at the teacher's own outputs the gradient vanishes (BCE against its own probabilities, zero box error)
    same = [t.clone().requires_grad_(True) for t in t_raw]
    loss, parts = kd(same, t_raw)
    loss.backward()
    assert max(float(g.grad.abs().max()) for g in same) < 1e-6 and parts.shape == (3,)
    # a perturbed student is pulled back: gradient steps on its outputs shrink the loss's excess
    # over its minimum (the teacher's own outputs: BCE against soft targets bottoms out at their entropy)
    floor = float(loss.detach())
    student = [(t + 0.5 * torch.randn_like(t)).requires_grad_(True) for t in t_raw]
    first = float(kd(student, t_raw)[0].detach()) - floor
    opt = torch.optim.Adam(student, lr=0.05)
    for _ in range(30):
        opt.zero_grad()
        kd(student, t_raw)[0].backward()
        opt.step()
    assert first > 0 and float(kd(student, t_raw)[0].detach()) - floor < 0.5 * first
    with pytest.raises(ValueError, match="level 0"):
        kd([t[:, :, :-1] for t in t_raw], t_raw)
    assert float(DistillLoss(DetectionLoss(teacher, SIZE), weight=0.0)(student, t_raw)[0].detach()) == 0.0


def test_a_pruned_student_fine_tunes_with_its_original_as_teacher(tmp_path):
    yml = make_dataset(tmp_path, n_train=4, n_val=2)
    torch.manual_seed(1)
    original = models.build_model("yolov5n", nc=3, names=NAMES)
    student = _prune_bottleneck(copy.deepcopy(original), keep=11)
    res = train(student, yml, imgsz=SIZE, epochs=2, out=tmp_path / "kd", batch=2, hyp=dataclasses.replace(HYP, nbs=2),
                workers=0, progress=False, final_eval=False, threads=1, teacher=original, distill_weight=2.0)
    rows = read_results(tmp_path / "kd" / "results.csv")
    assert len(rows) == 2 and all(float(r["train_distill"]) > 0 for r in rows)
    ck = models.load_checkpoint(tmp_path / "kd" / "last.pt")
    assert ck.provenance["distill"] == {"weight": 2.0, "on": "raw head outputs per level"}
    assert res.model.model[2].m[0].cv1.conv.out_channels == 11
    # the teacher is left as it was (eval mode, no gradients needed from it)
    assert not original.training


def test_a_teacher_that_predicts_something_else_is_refused(tmp_path, capsys):
    a = models.build_model("yolov5n", nc=3, names=NAMES)
    with pytest.raises(UserError, match="classes"):
        check_teacher(models.build_model("yolov5n", nc=4), a)
    with pytest.raises(UserError, match="anchors"):
        other = models.build_model("yolov5n", nc=3)
        other.model[-1].anchors.mul_(1.5)
        check_teacher(other, a)
    yml = make_dataset(tmp_path, n_train=2, n_val=1)
    pt = tmp_path / "four.pt"
    models.save_checkpoint(models.build_model("yolov5n", nc=4), pt)
    rc = cli(["train", "--data", str(yml), "--cfg", "yolov5n", "--imgsz", *map(str, SIZE), "--epochs", "1",
              "--out", str(tmp_path / "r"), "--teacher", str(pt), "--workers", "0"])
    err = _error_lines(capsys.readouterr().err)
    assert rc == 2 and len(err) == 1 and "--teacher" in err[0] and "classes" in err[0]
    assert not (tmp_path / "r" / "last.pt").exists()
