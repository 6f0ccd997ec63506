"""The README's generated blocks are what the committed files give (nobody typed them), and the
block machinery refuses a README without its markers."""

import json
from pathlib import Path

import pytest

from bench.blocks import demo_block, ladder_block, markers, readme_blocks, replace_named_block
from earlap.errors import UserError

ROOT = Path(__file__).resolve().parents[2]


def _block(text: str, name: str) -> str:
    b, e = markers(name)
    return text[text.index(b) + len(b):text.index(e)].strip("\n")


def test_the_committed_readme_blocks_are_generated():
    text = (ROOT / "README.md").read_text()
    for name, block in readme_blocks(ROOT / "README.md").items():
        assert _block(text, name) == block.strip("\n"), f"README's {name} block is stale: run `edge-bench readme`"


def test_the_committed_docs_blocks_are_generated():
    from bench.blocks import DOCS_BLOCKS

    for rel, blocks in DOCS_BLOCKS.items():
        text = (ROOT / rel).read_text()
        for name, block in blocks().items():
            assert _block(text, name) == block.strip("\n"), f"{rel}'s {name} block is stale: run `edge-bench readme`"


def test_jitter_block_names_each_machine_and_its_command():
    from bench.blocks import jitter_block

    row = {"solver": "process", "headroom": 0.06, "graph": "g", "run_ms": {"median": 20.0, "p95": 25.0, "p99": 30.0, "max": 31.0},
           "f3_update_ms": {"p99": 5.0, "max": 6.0}, "largest_gap_ms": 201.25, "min_rate_hz": 5.3, "deadline_misses": 0}
    text = jitter_block([{"_machine_id": "m1", "created_utc": "2026-12-17T06:00:00+00:00", "command": "edge-bench jitter",
                          "machine": {"cpu": {"model": "CPU X"}}, "rows": [row]}])
    assert "`m1` (CPU X), 2026-12-17, `edge-bench jitter`" in text
    assert "| process | 0.06 | g | 20.0 / 25.0 / 30.0 / 31.0 | 5.0 / 6.0 | 201.2 | 5.30 | 0 |" in text
    assert "No `edge-bench jitter`" in jitter_block([])
    refused = {"solver": "process", "headroom": 0.18, "graph": "g", "infeasible": True, "busy_ms": 187.5, "budget_ms": 152.5}
    text = jitter_block([{"_machine_id": "m1", "created_utc": "2026-12-17", "command": "c", "machine": {}, "rows": [row, refused]}])
    assert "| process | 0.18 | g | refused at start: busy 187.5 ms per period > budget 152.5 ms |" in text


def test_ladder_block_lists_every_graph_of_the_demo_bundle():
    from edge.bundle import load_bundle

    b = load_bundle(ROOT / "edge" / "bundles" / "demo", verify=False)
    text = ladder_block(ROOT / "edge" / "bundles" / "demo")
    for key in b.info.graphs:
        assert f"`{key}`" in text


def test_demo_block_rows(tmp_path):
    s = {"mode": "strict", "deadline_misses": 0, "guarantee_held": True,
         "host": {"cpu": "X", "isa": ["avx2", "x86_64"], "int8_kernel": "int16-pairs"},
         "ladder": {"chosen": "640x384", "graph": "cpu_u8s8_rr_640x384", "map50": 0.41, "map50_cost_points": 13.2,
                    "rungs": [{"size": "640x384", "graph": "g", "busy_ms": 100.0, "budget_ms": 176.5, "feasible": True}]},
         "cameras": {"a": {"achieved_hz": 5.1, "max_gap_ms": 203.0}, "b": {"achieved_hz": 5.09, "max_gap_ms": 210.4}},
         "detector": {"selection": {"chosen": "g", "reason": "r"}}}
    text = demo_block([{"_machine_id": "m1", "created_utc": "2026-12-17T00:00:00", "command": "python -m edge.demo", "summary": s}])
    assert "| `m1` | X: avx2 x86_64 (int16-pairs) | 2026-12-17 | strict | 640x384 (`cpu_u8s8_rr_640x384`, 0.4100) | 13.20 points | 5.09-5.10 | 210 ms | 0 | true |" in text
    assert "No demo result" in demo_block([])


def test_blocks_need_their_markers():
    assert replace_named_block("a\n<!-- x:begin -->\nold\n<!-- x:end -->\nb", "x", "new") == "a\n<!-- x:begin -->\nnew\n<!-- x:end -->\nb"
    for bad in ("no markers", "<!-- x:end -->\n<!-- x:begin -->", "<!-- x:begin --><!-- x:end --><!-- x:begin -->"):
        with pytest.raises(UserError):
            replace_named_block(bad, "x", "new")


def test_accuracy_block_shows_both_variants_on_test_and_the_recovery_per_epoch():
    from bench.blocks import accuracy_block

    def stages(orig, ft, relu_ft, int8, distill):
        ftrec = lambda v: {"epochs": [{"epoch": 1, "val_map50": v - 0.01}, {"epoch": 2, "val_map50": v}],  # noqa: E731
                           "best_epoch": 2, "distill": distill}
        return [
            {"stage": "original", "val": {"map50": 0.61}, "test": {"images": 400, "map50": orig, "map50_95": orig / 2}},
            {"stage": "pruned", "val": {"map50": 0.53}, "test": None},
            {"stage": "pruned + fine-tune", "val": {"map50": 0.58}, "test": {"images": 400, "map50": ft, "map50_95": ft / 2},
             "finetune": ftrec(0.58)},
            {"stage": "ReLU", "val": {"map50": 0.30}, "test": None},
            {"stage": "ReLU + fine-tune", "val": {"map50": 0.52}, "test": {"images": 400, "map50": relu_ft, "map50_95": 0.2},
             "finetune": ftrec(0.52)},
            {"stage": "FP32 ONNX", "val": {"map50": 0.52}, "test": {"images": 400, "map50": relu_ft, "map50_95": 0.2}},
            {"stage": "INT8 cpu", "val": {"map50": 0.51}, "test": {"images": 400, "map50": int8, "map50_95": 0.19}},
        ]

    study = {"_machine_id": "m1", "created_utc": "2026-12-25T01:00:00Z", "command": "python tools/distill_study.py X",
             "weights": "w.pt", "options": {"epochs": 2, "batch": 16, "crop": [640, 384], "seed": 0, "amp": "off",
                                            "prune_size": 0.225, "calib_images": 128, "val_images": 200, "imgsz": [1280, 768]},
             "variants": [{"name": "distilled", "distill": True, "build_seconds": 100.0,
                           "stages": stages(0.60, 0.57, 0.53, 0.525, True)},
                          {"name": "labels only", "distill": False, "build_seconds": 90.0,
                           "stages": stages(0.60, 0.55, 0.50, 0.49, False)}]}
    text = accuracy_block([study])
    assert "`bench/results/m1/distill_study.json`" in text and "(400 frames" in text
    assert "| original (SiLU) | 0.6000 | 0.3000 |  | 0.6000 | 0.3000 |  |" in text
    assert "| INT8 cpu | 0.5250 | 0.1900 | -7.50 | 0.4900 | 0.1900 | -11.00 |" in text
    assert "| pruned |" not in text and "| ReLU |" not in text  # before their fine-tunes: val only, in the epoch table
    assert "| pruned + fine-tune | distilled | 0.5300 | 0.5700 | 0.5800 | epoch 2 |" in text
    assert "| ReLU + fine-tune | labels only | 0.3000 | 0.5100 | 0.5200 | epoch 2 |" in text
    assert "No distillation study" in accuracy_block([])


def test_demo_model_block_is_the_eval_json_per_class_and_its_curve(tmp_path):
    from bench.blocks import demo_model_block

    ev = {"map50": 0.61234, "map50_95": 0.35, "n_images": 400, "settings": {"imgsz": [1280, 768]},
          "provenance": {"weights": {"path": "models/weights/m.pt"}},
          "per_class": {"cube": {"n_labels": 80, "ap50": 0.95, "ap50_95": 0.6},
                        "helmet": {"n_labels": 90, "ap50": 0.37, "ap50_95": None}}}
    (tmp_path / "m.test.json").write_text(json.dumps(ev))
    text = demo_model_block(tmp_path / "m.test.json", tmp_path / "none.json", tmp_path)
    assert "[m.test.json](m.test.json)" in text and "400 frames of the test split (170 labelled" in text
    assert "| **all** | 170 | **0.6123** | **0.3500** |" in text and "| helmet | 90 | 0.3700 | - |" in text
    assert "Training curve" not in text
    curve = {"command": "python tools/training_curve.py --run r", "runs": [{}], "rows": [{}] * 24,
             "flat": {"window": 10, "points": 0.5, "gain_points": 0.41, "flat": True}}
    (tmp_path / "c.json").write_text(json.dumps(curve))
    (tmp_path / "c.png").write_bytes(b"\x89PNG")
    text = demo_model_block(tmp_path / "m.test.json", tmp_path / "c.json", tmp_path)
    assert "24 epochs in 1 run(s); the last 10 epochs gained +0.41 mAP50 points on val (flat" in text
    assert "![training curve](c.png)" in text
    assert "No test-split evaluation" in demo_model_block(tmp_path / "nope.json", tmp_path / "c.json", tmp_path)
