"""The INT8 forms in edge-bench: each row's exactness on the run's instruction sets, the pick the
Detector's cpu target would make, the INT8 ceiling, the ISA record of the results and how the
tables show them. Hand-made rows and instruction sets only: nothing here depends on this
machine's speed or CPU."""

import json

import pytest

from bench import report
from bench.stages import (DEPLOYABLE, STAGE_FORMS, STAGES, BuiltGraph, detector_picks, int8_ceiling, isa_record,
                          stage_rows)
from edge.isa import INT8_FORMS

AVX2 = {"x86_64", "avx2"}  # no VNNI: u8s8 and s8s8 may saturate
VNNI = {"x86_64", "avx2", "avx512", "avx512_vnni"}
ARM = {"arm64", "arm_dotprod"}
SIZE = (1280, 768)


def _graph(tmp_path, stage, batch=1, cfg="yolov5m6"):
    _, key, precision, _, image = STAGES[stage]
    p = tmp_path / f"{cfg}-{stage}-b{batch}.onnx"
    p.write_bytes(b"\0" * 1000)
    return BuiltGraph(stage, cfg, SIZE, batch, p, precision, "uint8_nhwc" if image else "float32_nchw",
                      "bgr" if key == "relu" else "rgb", 1000, 10.0, "relu" if key == "relu" else "silu",
                      form=STAGE_FORMS.get(stage), deployable=stage in DEPLOYABLE)


def _t(p50):
    return {"p50": p50, "p90": p50 * 1.1, "p99": p50 * 1.2, "min": p50 * 0.9, "spread": 0.1, "n": 5, "samples_ms": [p50] * 5}


def _rows(tmp_path, ms: dict, isa, threads=2, batch=1, cfg="yolov5m6"):
    measured = [(_graph(tmp_path, st, batch, cfg), threads, _t(v)) for st, v in ms.items()]
    return stage_rows(measured, {}, {}, {}, {}, isa=isa)


# the m6 shape of the numbers on an AVX2 CPU: U8S8 fastest (it may saturate), S8S8 slow
MS = {"fp32-silu": 1200.0, "pruned": 950.0, "relu": 800.0, "relu-img": 790.0, "int8-trt": 2000.0, "int8-cpu": 600.0,
      "int8-cpu-img": 560.0, "int8-cpu-rr-img": 620.0, "int8-cpu-u8u8-img": 700.0, "int8-cpu-s8s8-img": 1900.0}


def test_stage_table_keys_and_forms():
    for old in ("fp32-silu", "pruned", "relu", "int8-trt", "int8-cpu", "int8-cpu-img"):  # the keys of earlier results
        assert old in STAGES
    assert STAGE_FORMS["int8-cpu"] == STAGE_FORMS["int8-cpu-img"] == "u8s8"
    assert {STAGE_FORMS[s] for s in DEPLOYABLE if s in STAGE_FORMS} == set(INT8_FORMS)  # every cpu form as an image graph
    for s in DEPLOYABLE:
        assert STAGES[s][4] is True and STAGES[s][2] in ("fp32", "int8")  # all take the uint8 image
    for s, (_, _, precision, target, _) in STAGES.items():
        assert (s in STAGE_FORMS) == (precision == "int8"), s


def test_rows_carry_exactness(tmp_path):
    by = {r["stage"]: r for r in _rows(tmp_path, MS, AVX2)}
    assert by["int8-cpu-img"]["exact_here"] is False and by["int8-cpu"]["exact_here"] is False
    assert by["int8-cpu-s8s8-img"]["exact_here"] is False and by["int8-trt"]["exact_here"] is False
    assert by["int8-cpu-rr-img"]["exact_here"] is True and by["int8-cpu-u8u8-img"]["exact_here"] is True
    assert by["fp32-silu"]["exact_here"] is None and by["fp32-silu"]["form"] is None
    assert by["int8-cpu-rr-img"]["form"] == "u8s8_rr"
    # candidates: the deployable image graphs, FP32 or exact here; never a float-input or TensorRT graph
    assert {s for s, r in by.items() if r["candidate"]} == {"relu-img", "int8-cpu-rr-img", "int8-cpu-u8u8-img"}
    assert not any(r["pick"] for r in by.values())  # until detector_picks marks them
    vnni = {r["stage"]: r for r in _rows(tmp_path, MS, VNNI)}
    assert all(vnni[s]["exact_here"] for s in STAGE_FORMS)
    assert {s for s, r in vnni.items() if r["candidate"]} == set(DEPLOYABLE)


def test_a_form_not_exact_here_is_never_picked_even_when_fastest(tmp_path):
    rows = _rows(tmp_path, MS, AVX2)
    (p,) = detector_picks(rows, AVX2)
    assert p["stage"] == "int8-cpu-rr-img" and p["form"] == "u8s8_rr"
    assert p["fastest_int8_stage"] == "int8-cpu-img" and p["fastest_int8_exact"] is False
    assert "int8-cpu-img" not in p["candidates"] and "int8-cpu-img" in p["not_exact_here"]
    assert [r["stage"] for r in rows if r["pick"]] == ["int8-cpu-rr-img"]
    assert p["speedup"] == pytest.approx(1200.0 / 620.0) and p["baseline_p50_ms"] == 1200.0
    assert p["fp32_stage"] == "relu-img" and p["prune_relu_speedup"] == pytest.approx(1200.0 / 790.0)
    assert p["int8_speedup"] == pytest.approx(790.0 / 620.0) and p["best_int8_form"] == "u8s8_rr"
    assert p["int8_ceiling"] == pytest.approx(4 / 3) and p["int8_kernel"] == "int16-pairs"
    assert p["host_isa"] == ["avx2", "x86_64"]
    # the same times with VNNI: U8S8 is exact there, and fastest
    (q,) = detector_picks(_rows(tmp_path, MS, VNNI), VNNI)
    assert q["stage"] == "int8-cpu-img" and q["fastest_int8_exact"] is True and q["int8_ceiling"] == pytest.approx(4.0)


def test_no_exact_form_faster_keeps_fp32(tmp_path):
    ms = dict(MS, **{"int8-cpu-rr-img": 900.0, "int8-cpu-u8u8-img": 950.0, "int8-cpu-img": 10.0, "int8-cpu-s8s8-img": 5.0})
    (p,) = detector_picks(_rows(tmp_path, ms, AVX2), AVX2)
    assert p["stage"] == "relu-img" and p["form"] == "fp32"
    assert p["int8_speedup"] == pytest.approx(790.0 / 900.0)  # the INT8 gain is still reported, below 1
    # a CPU with no known INT8 kernel: no form is exact, every INT8 row is timed, FP32 is the pick
    (n,) = detector_picks(_rows(tmp_path, ms, {"x86_64"}), {"x86_64"})
    assert n["stage"] == "relu-img" and n["best_int8_stage"] is None and n["int8_speedup"] is None


def test_pick_per_model_threads_batch_and_fallback(tmp_path):
    rows = _rows(tmp_path, MS, AVX2, threads=1) + _rows(tmp_path, dict(MS, **{"int8-cpu-u8u8-img": 500.0}), AVX2, threads=2)
    rows += _rows(tmp_path, {k: v for k, v in MS.items() if k != "relu-img"}, AVX2, batch=5)
    picks = detector_picks(rows, AVX2)
    assert [(p["threads"], p["batch"], p["stage"]) for p in picks] == [
        (1, 1, "int8-cpu-rr-img"), (2, 1, "int8-cpu-u8u8-img"), (2, 5, "int8-cpu-rr-img")]
    # no FP32 image graph timed (batch 5): the float-input pruned + ReLU graph stands in for it
    assert picks[2]["fp32_stage"] == "relu" and picks[2]["prune_relu_speedup"] == pytest.approx(1200.0 / 800.0)
    only_fp32 = _rows(tmp_path, {"fp32-silu": 100.0, "relu": 50.0, "int8-cpu-img": 10.0}, AVX2)
    (p,) = detector_picks(only_fp32, AVX2)
    assert p["stage"] == "relu" and p["candidates"] == ["relu"]
    assert detector_picks(_rows(tmp_path, {"fp32-silu": 100.0}, AVX2), AVX2) == []


def test_bundle_graph_labels(tmp_path):
    """A bundle graph's own isa label decides right_here; an unlabelled one is right anywhere but
    still not exact where its form saturates."""
    p = tmp_path / "g.onnx"
    p.write_bytes(b"\0")

    def g(key, precision, form, isa, fmt="uint8_nhwc"):
        return BuiltGraph(key, "bundle:x", SIZE, 1, p, precision, fmt, "bgr", 1, 1.0, "relu", form=form, deployable=True, isa=isa)

    measured = [(g("reference", "fp32", None, []), 2, _t(100.0)), (g("cpu", "int8", "u8s8", []), 2, _t(40.0)),
                (g("cpu_u8s8_rr", "int8", "u8s8_rr", ["avx2"]), 2, _t(50.0)),
                (g("cpu_u8u8", "int8", "u8u8", ["arm64"]), 2, _t(45.0))]
    rows = stage_rows(measured, {}, {}, {}, {}, baseline="reference", isa=AVX2)
    by = {r["stage"]: r for r in rows}
    assert by["cpu"]["right_here"] is True and by["cpu"]["exact_here"] is False and not by["cpu"]["candidate"]
    assert by["cpu_u8u8"]["exact_here"] is True and by["cpu_u8u8"]["right_here"] is False and not by["cpu_u8u8"]["candidate"]
    assert by["cpu_u8s8_rr"]["candidate"] and by["cpu_u8s8_rr"]["speedup"] == pytest.approx(2.0)
    (pk,) = detector_picks(rows, AVX2, baseline="reference", fp32_fallback=None)
    assert pk["stage"] == "cpu_u8s8_rr" and pk["speedup"] == pytest.approx(2.0)


def test_paired_speedup_cancels_load_from_round_to_round(tmp_path):
    from bench.stages import paired_ratio

    # round 2 ran under load: both graphs 3x slower; per round the ratio is always 2
    base = [100.0, 300.0, 100.0, 100.0]
    fast = [50.0, 150.0, 50.0, 50.0]
    assert paired_ratio(base, fast) == pytest.approx(2.0)
    assert paired_ratio(base, fast[:3]) is None and paired_ratio([], []) is None and paired_ratio(base, [0.0] * 4) is None
    g0, g1 = _graph(tmp_path, "fp32-silu"), _graph(tmp_path, "int8-cpu-rr-img")
    t0, t1 = _t(100.0), _t(50.0)
    t0["samples_ms"], t1["samples_ms"] = [100.0, 400.0, 110.0], [50.0, 100.0, 60.0]
    rows = stage_rows([(g0, 2, t0), (g1, 2, t1)], {}, {}, {}, {}, isa=AVX2)
    assert rows[1]["speedup_paired"] == pytest.approx(2.0) and rows[0]["speedup_paired"] == pytest.approx(1.0)
    (p,) = detector_picks(rows, AVX2)
    assert p["speedup_paired"] == pytest.approx(2.0)


def test_int8_ceiling():
    assert int8_ceiling(AVX2)[0] == pytest.approx(4 / 3)
    assert int8_ceiling({"x86_64", "avx2", "avx512"})[0] == pytest.approx(4 / 3)  # AVX-512 without VNNI: the same ratio
    assert int8_ceiling(VNNI)[0] == pytest.approx(4.0)
    assert int8_ceiling({"x86_64", "avx2", "avx_vnni"})[0] == pytest.approx(4.0)
    assert int8_ceiling(ARM)[0] is None and int8_ceiling({"x86_64"})[0] is None
    assert "VPMADDUBSW" in int8_ceiling(AVX2)[1]


def test_isa_record(monkeypatch):
    r = isa_record({"avx2", "x86_64"})
    assert r["host_isa"] == ["avx2", "x86_64"] and r["int8_kernel"] == "int16-pairs"
    assert r["exact_forms"] == ["u8s8_rr", "u8u8"] and r["isa_override"] is None and "no VNNI" in r["isa_text"]
    assert isa_record(VNNI)["exact_forms"] == list(INT8_FORMS)
    json.dumps(r)  # plain JSON
    from edge import isa as eisa

    monkeypatch.setenv("EARLAP_ISA", "x86_64,avx2,avx512_vnni")
    eisa.host_isa.cache_clear()
    try:
        h = isa_record()
        assert h["host_isa"] == ["avx2", "avx512_vnni", "x86_64"] and h["int8_kernel"] == "int32"
        assert h["isa_override"] == "x86_64,avx2,avx512_vnni"
    finally:
        monkeypatch.delenv("EARLAP_ISA")
        eisa.host_isa.cache_clear()
    assert isinstance(isa_record()["host_isa"], list)


def _results(rows, picks, isa):
    from bench.machine import machine_info

    info = machine_info("processor: 0\nmodel name: Test CPU\nflags: avx2\n\n", "MemTotal: 8388608 kB\n")
    return {"created_utc": "2025-01-01T00:00:00+00:00", "command": "edge-bench run", "mode": "full", "duration_s": 1.0,
            "machine": info, "thread_labels": {"2": "2 (all)"}, "settings": {"seed": 0, "weights_note": "random"},
            **isa_record(isa), "stages": {"rows": rows, "picks": picks, "prune": {}}}


def test_tables_show_forms_exactness_and_pick(tmp_path):
    rows = _rows(tmp_path, MS, AVX2)
    res = _results(rows, detector_picks(rows, AVX2), AVX2)
    res = json.loads(json.dumps(res))  # as read back from results.json
    assert res["host_isa"] == ["avx2", "x86_64"] and res["exact_forms"] == ["u8s8_rr", "u8u8"]
    md = report.render_markdown(res)
    assert "INT8 forms exact here: u8s8_rr, u8u8" in md and "`int16-pairs`" in md
    table = md[md.index("| stage | INT8 form | exact here | pick |"):]
    line = next(ln for ln in table.splitlines() if ln.startswith("| pruned + ReLU, INT8 cpu form U8S8 7-bit weights"))
    assert "| u8s8_rr | yes | **pick** |" in line
    line = next(ln for ln in table.splitlines() if ln.startswith("| pruned + ReLU, INT8 cpu form U8S8, uint8 image input"))
    assert "| u8s8 | no |  |" in line
    assert "## What the Detector would pick here" in md and "| **int8-cpu-rr-img** | u8s8_rr |" in md
    assert "the Detector would pick **int8-cpu-rr-img** (u8s8_rr), **1.94x** faster" in md and "median of per-round ratios 1.94x" in md
    assert "ceiling of 1.33x per MAC" in md and "not exact on this CPU" in md
    sec = report.readme_section(res, tmp_path / "bench" / "results" / "x", tmp_path)
    assert "INT8 forms exact here: u8s8_rr, u8u8" in sec and "| **int8-cpu-rr-img** |" in sec and "exact here" in sec
    assert "the Detector would pick **int8-cpu-rr-img**" in sec


def test_results_written_before_the_forms_still_render(tmp_path):
    """results.json of earlier runs (no ISA record, rows without form columns, no picks)."""
    rows = _rows(tmp_path, {"fp32-silu": 100.0, "int8-cpu-img": 25.0}, AVX2)
    for r in rows:
        for k in ("form", "exact_here", "right_here", "candidate", "deployable", "pick"):
            del r[k]
    res = _results(rows, [], AVX2)
    for k in ("host_isa", "int8_kernel", "exact_forms", "isa_text", "isa_override"):
        del res[k]
    del res["stages"]["picks"]
    md = report.render_markdown(res)
    assert "4.00x" in md and "instruction sets:" not in md and "What the Detector would pick" not in md
    assert "| - | - |  |" in md
    assert "bench/results/x/results.md" in report.readme_section(res, tmp_path / "bench" / "results" / "x", tmp_path)


def test_graph_builder_builds_each_form_with_exports_functions(tmp_path, monkeypatch):
    """Each cpu stage quantizes with its form (export.quantize.quantize_core) and attaches the image
    input, folding the first QuantizeLinear except for S8S8; the U8S8 files keep their names."""
    import export.onnx_export as ox
    import export.quantize as qz
    import onnx
    from bench.stages import GraphBuilder

    calls = []
    monkeypatch.setattr(qz, "quantize_core", lambda core, out, target, ranges, prec, **kw: calls.append(("q", target, kw)) or "Q")
    monkeypatch.setattr(ox, "attach_image_input", lambda proto, fold_first_q=False: calls.append(("img", fold_first_q)) or "I")
    monkeypatch.setattr(ox, "save_onnx", lambda proto, path: open(path, "wb").write(b"x"))
    monkeypatch.setattr(onnx, "load", lambda path: "P")
    b = GraphBuilder("yolov5n", tmp_path / "w")
    monkeypatch.setattr(b, "_core", lambda key, imgsz, batch: (tmp_path / f"{key}-core.onnx"))
    monkeypatch.setattr(b, "_ranges", lambda imgsz: tmp_path / "ranges.json")
    monkeypatch.setattr(b, "model_numbers", lambda key, imgsz: (1, 1.0))
    want = {"int8-cpu-img": ("u8s8", True, "q-cpu-image"), "int8-cpu-rr-img": ("u8s8_rr", True, "q-cpu-u8s8_rr-image"),
            "int8-cpu-u8u8-img": ("u8u8", True, "q-cpu-u8u8-image"), "int8-cpu-s8s8-img": ("s8s8", False, "q-cpu-s8s8-image")}
    for stage, (form, fold, name) in want.items():
        calls.clear()
        g = b.graph(stage, (320, 192))
        assert calls == [("q", "cpu", {"form": form}), ("img", fold)], stage
        assert g.path.name.endswith(f"-{name}.onnx") and g.form == form and g.deployable and g.input_format == "uint8_nhwc"
    calls.clear()
    g = b.graph("int8-trt", (320, 192))
    assert calls == [("q", "tensorrt", {})] and g.form == "s8s8" and not g.deployable
    calls.clear()
    g = b.graph("relu-img", (320, 192))
    assert calls == [("img", False)] and g.precision == "fp32" and g.form is None and g.deployable
    assert b.graph("int8-cpu", (320, 192)).path.name.endswith("-q-cpu.onnx")


def test_feasibility_and_e2e_run_the_form_the_detector_would():
    from bench.stages import host_int8_stage

    assert host_int8_stage({"x86_64", "avx2"}) == "int8-cpu-rr-img"  # U8S8 may saturate without VNNI
    assert host_int8_stage({"x86_64", "avx2", "avx512", "avx512_vnni"}) == "int8-cpu-img"
    assert host_int8_stage({"arm64"}) == "int8-cpu-img"


def test_jitter_variants_parse_and_refuse():
    from bench.jitter import table
    from bench.options import JitterOptions
    from earlap.errors import OptionError

    assert JitterOptions(variants="inline:0.02, process:0.06").variants == [("inline", 0.02), ("process", 0.06)]
    for bad in ("gpu:0.02", "process:x", "process:0.9", ""):
        with pytest.raises(OptionError, match="^variants"):
            JitterOptions(variants=bad)
    row = {"solver": "process", "headroom": 0.06, "graph": "g", "run_ms": {"median": 21.0, "p95": 30.0, "p99": 35.0, "max": 41.0},
           "f3_update_ms": {"p99": 5.0, "max": 9.0}, "largest_gap_ms": 204.5, "min_rate_hz": 5.3, "deadline_misses": 0}
    assert "| process | 0.06 | g | 21.0 / 30.0 / 35.0 / 41.0 | 5.0 / 9.0 | 204.5 | 5.30 | 0 |" in table([row])
