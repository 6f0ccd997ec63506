"""The measurement tools in tools/: their docs blocks come from their JSON, their inputs are checked."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from earlap.errors import UserError

ROOT = Path(__file__).resolve().parents[2]


def _load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tool(name):
    return _load(f"tool_{name}", ROOT / "tools" / f"{name}.py")


# the export tests' synthetic YOLO dataset (loaded under its own name: every test folder has a conftest)
make_dataset = _load("export_test_kit", ROOT / "tests" / "export" / "conftest.py").make_dataset


def test_train_speed_block_is_rendered_from_its_json(tmp_path):
    ts = _tool("train_speed")
    res = ROOT / "bench/results/amd-epyc-2c-24g-03f5c8/trainspeed.json"
    doc = tmp_path / "doc.md"
    doc.write_text(f"before\n{ts.BEGIN}\nstale\n{ts.END}\nafter\n")
    assert ts.main(["--out", str(res), "--render", "--docs", str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith("before\n") and text.endswith("after\n") and "stale" not in text
    d = json.loads(res.read_text())
    for r in d["runs"]:  # every run's figure, as measured, and the loss check
        assert f"| {r['variant']} |" in text and f"{r['images_per_s']:.2f}" in text
    assert f"{d['loss_check']['fp32_seed0_vs_seed1_max_abs']:.4f}" in text
    # the committed docs block is what the tool renders
    body = (ROOT / "docs/training.md").read_text().split(ts.BEGIN)[1].split(ts.END)[0].strip()
    assert body == text.split(ts.BEGIN)[1].split(ts.END)[0].strip()
    doc.write_text("no markers\n")
    with pytest.raises(UserError, match="no <!-- trainspeed:begin -->"):
        ts.main(["--out", str(res), "--render", "--docs", str(doc)])


def test_train_speed_subset_and_bad_input(tmp_path):
    ts = _tool("train_speed")
    yml = make_dataset(tmp_path / "ds", n_train=6, n_val=3)
    sub = ts.subset_yaml(yml, 4, tmp_path)
    d = yaml.safe_load(sub.read_text())
    train = (tmp_path / d["train"]).read_text().split()
    assert len(train) == 4 and train == sorted(train) and all(Path(p).is_file() for p in train)
    assert len((tmp_path / d["val"]).read_text().split()) == 2 and d["nc"] == 2
    with pytest.raises(UserError, match="has only 6 training images"):
        ts.subset_yaml(yml, 10, tmp_path)
    with pytest.raises(UserError, match="unknown nope"):
        ts.main(["--data", str(yml), "--out", str(tmp_path / "o.json"), "--variants", "fp32_contiguous,nope"])
    with pytest.raises(UserError, match="--render needs --docs"):
        ts.main(["--out", str(tmp_path / "o.json"), "--render"])
    assert not (tmp_path / "o.json").exists()


def test_calibrator_table_refuses_a_dataset_without_the_split(tmp_path):
    ct = _tool("calibrator_table")
    yml = make_dataset(tmp_path / "ds", n_train=2, n_val=2)
    out = tmp_path / "c.json"
    p = subprocess.run([sys.executable, str(ROOT / "tools/calibrator_table.py"), "--weights", "unused.pt", "--data",
                        str(yml), "--split", "test", "--out", str(out)], capture_output=True, text=True, timeout=300)
    err = p.stderr.strip()
    assert p.returncode == 2 and "no 'test' split" in err and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_distill_study_builds_both_variants_and_reports_them_on_test(tmp_path):
    """Two real builds of a tiny model (1-epoch fine-tunes): the same stages in both, every one on val
    and on the test split's own frames, the distilled fine-tunes with a distillation loss and the
    other without, the unchanged original scored the same in both; a finished variant is read back,
    not rebuilt; bad input is one line and exit 2."""
    import models

    kit = _load("export_test_kit2", ROOT / "tests" / "export" / "conftest.py")
    tool = _tool("distill_study")
    yml = kit.make_dataset(tmp_path / "ds", n_train=6, n_val=3, n_test=2)
    ckpt = tmp_path / "tiny.pt"
    models.save_checkpoint(kit.tiny_model(), ckpt, provenance={"test": "tools"})
    out, work = tmp_path / "study.json", tmp_path / "work"
    args = ["--weights", str(ckpt), "--data", str(yml), "--out", str(out), "--work", str(work), "--epochs", "1",
            "--imgsz", "320", "192", "--crop", "160", "96", "--batch", "4", "--prune-size", "0.2", "--calib-images", "4",
            "--val-images", "3", "--workers", "0"]
    assert tool.main(args) == 0
    d = json.loads(out.read_text())
    assert d["schema"] == tool.SCHEMA and [v["distill"] for v in d["variants"]] == [True, False]
    a, b = d["variants"]
    names = [r["stage"] for r in a["stages"]]
    assert names == [r["stage"] for r in b["stages"]]
    assert names[:5] == ["original", "pruned", "pruned + fine-tune", "ReLU", "ReLU + fine-tune"] and "FP32 ONNX" in names
    assert any(n.startswith("INT8 cpu") for n in names) and any(n.startswith("INT8 tensorrt") for n in names)
    for v in d["variants"]:
        for r in v["stages"]:
            if r["stage"] in ("pruned", "ReLU"):  # about to be fine-tuned: val only
                assert r["test"] is None
            else:
                assert r["test"]["images"] == 2 and 0.0 <= r["test"]["map50"] <= 1.0, r
        ft = [r["finetune"] for r in v["stages"] if "finetune" in r]
        assert len(ft) == 2 and all(f["distill"] is v["distill"] for f in ft)
        assert all(("train_distill" in f["epochs"][0]) is v["distill"] for f in ft)
    assert a["stages"][0]["test"] == b["stages"][0]["test"] and a["stages"][0]["val"] == b["stages"][0]["val"]
    mtime = (work / "distilled" / "bundle.json").stat().st_mtime_ns
    assert tool.main(args) == 0 and (work / "distilled" / "bundle.json").stat().st_mtime_ns == mtime
    no_test = kit.make_dataset(tmp_path / "ds2", n_train=2, n_val=2)
    p = subprocess.run([sys.executable, str(ROOT / "tools/distill_study.py"), "--weights", str(ckpt), "--data",
                        str(no_test), "--out", str(tmp_path / "x.json")], capture_output=True, text=True, timeout=300)
    err = p.stderr.strip()
    assert p.returncode == 2 and "no test split" in err and "\n" not in err and not (tmp_path / "x.json").exists()


def _fake_run(folder: Path, maps: list, lr0=0.002, amp=None):
    folder.mkdir(parents=True)
    (folder / "args.yaml").write_text(yaml.safe_dump({"cfg": "yolov5n", "lr0": lr0, "schedule": "cosine", "epochs": len(maps),
                                                      "data": {"yaml": "d.yaml"}}))
    lines = ["epoch,train_box,train_obj,train_cls,train_loss,val_map50,val_map50_95,lr_bias,lr_weights,lr_bn,"
             "train_images_per_s,epoch_s" + (",amp" if amp else "")]
    for i, m in enumerate(maps):
        v = "nan" if m is None else f"{m:.6g}"
        v95 = "nan" if m is None else f"{m / 2:.6g}"
        lines.append(f"{i + 1},0.05,0.006,0.01,{0.07 - 0.001 * i:.6g},{v},{v95},0.01,0.002,0.002,12,200" + (f",{amp}" if amp else ""))
    (folder / "results.csv").write_text("\n".join(lines) + "\n")


def test_training_curve_chains_runs_and_says_when_it_is_flat(tmp_path):
    tc = _tool("training_curve")
    rising = [None, 0.50, None, 0.55, None, 0.60, None, 0.65, None, 0.70, None, 0.72]
    _fake_run(tmp_path / "a", rising)
    _fake_run(tmp_path / "b", [None, 0.721, None, 0.722, None, 0.724, None, 0.723, None, 0.725, None, 0.7251], amp="bf16")
    j, png = tmp_path / "c.json", tmp_path / "c.png"
    assert tc.main(["--run", str(tmp_path / "a"), "--json", str(j), "--png", str(png)]) == 0
    d = json.loads(j.read_text())
    # last validated epoch 12; best of epochs 3-12 is 0.72, best up to 2 is 0.50: 22 points, not flat
    assert d["flat"]["gain_points"] == pytest.approx(22.0) and d["flat"]["flat"] is False
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert tc.main(["--run", str(tmp_path / "a"), "--run", str(tmp_path / "b"), "--json", str(j)]) == 0
    d = json.loads(j.read_text())
    assert [r["global_epoch"] for r in d["rows"]] == list(range(1, 25)) and d["runs"][1]["first_epoch"] == 13
    # epochs 15-24 best 0.7251 against 0.721 up to 14 (its epoch 2): 0.41 points < 0.5: flat
    assert d["flat"]["gain_points"] == pytest.approx(0.41, abs=1e-6) and d["flat"]["flat"] is True
    assert d["rows"][0]["val_map50"] is None and d["rows"][1]["val_map50"] == pytest.approx(0.5)
    # the precision of each epoch where the run recorded it (results.csv's amp column)
    assert {r["amp"] for r in d["rows"][:12]} == {None} and {r["amp"] for r in d["rows"][12:]} == {"bf16"}
    with pytest.raises(UserError, match="no results.csv"):
        tc.main(["--run", str(tmp_path / "nope"), "--json", str(j)])
    with pytest.raises(UserError, match="does not exist"):
        tc.main(["--run", str(tmp_path / "a"), "--json", str(tmp_path / "x" / "c.json")])
    p = subprocess.run([sys.executable, str(ROOT / "tools" / "training_curve.py"), "--run", str(tmp_path / "nope"),
                        "--json", str(j)], capture_output=True, text=True)
    err = p.stderr.strip()
    assert p.returncode == 2 and "no results.csv" in err and "\n" not in err and "Traceback" not in err
