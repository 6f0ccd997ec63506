"""edge-bench's options (bench.options) and its command line (bench.cli): presets, typed values,
one-line errors that name the option, and the same errors said as flags by the CLI with exit 2."""

import pytest

from bench import cli
from bench.options import PRESETS, DemoOptions, JitterOptions, ReadmeOptions, SuiteOptions, thread_counts
from earlap.errors import OptionError, UserError

# ---------------------------------------------------------------------------------------------- values


def test_presets_and_overrides():
    from bench.stages import STAGES

    q = SuiteOptions(quick=True).settings(2)
    assert q.mode == "quick" and q.models == ["yolov5n"] and q.batch == [1] and q.threads == [1, 2]
    assert q.thread_labels == {"1": "1", "2": "2 (all)"} and q.route_s == 8.0 and q.route_m == 4.0 and q.eval_images == 20
    assert "int8-cpu-rr-img" in q.stages  # the quick look exercises the form exact on CPUs without VNNI
    f = SuiteOptions(batch="1,5", threads="2", parts="stages").settings(4)
    assert f.mode == "full" and f.models[0] == "yolov5m6" and f.batch == [1, 5] and f.threads == [2]
    assert f.parts == ["stages"] and f.stages == list(STAGES) and f.max_runs == PRESETS["full"]["max_runs"]
    assert f.route_s is None and f.route_m is None
    rec = f.record()
    assert "thread_labels" not in rec and rec["weights"] is None and rec["bundles"] == [] and "random" in rec["weights_note"]


def test_lists_take_comma_strings_or_typed_lists():
    a = SuiteOptions(threads="1,2,all", batch="5,1,5", feasibility_sizes="640x384, 1280X768", models="yolov5n, yolov5s")
    b = SuiteOptions(threads=[1, 2, "all"], batch=[5, 1], feasibility_sizes=[(640, 384), (1280, 768)], models=["yolov5n", "yolov5s"])
    assert a == b
    assert a.threads == [1, 2, "all"] and a.batch == [1, 5] and a.feasibility_sizes == [(640, 384), (1280, 768)]
    assert thread_counts(["all", 1], 8) == ([1, 8], {"8": "8 (all)", "1": "1"})
    assert thread_counts([1, 2, "all"], 2) == ([1, 2], {"1": "1", "2": "2 (all)"})
    assert SuiteOptions(bundles="edge/bundles/demo").bundles == SuiteOptions(bundles=["edge/bundles/demo"]).bundles
    assert JitterOptions(variants="inline:0.02, process:0.06").variants == [("inline", 0.02), ("process", 0.06)]
    assert JitterOptions().variants_text == "inline:0.02,process:0.02,process:0.06"


BAD_SUITE = [
    ({"parts": "stages,bogus"}, "parts"),
    ({"stages": "fp32-silu,fp64"}, "stages"),
    ({"threads": "0"}, "threads"),
    ({"threads": "two"}, "threads"),
    ({"threads": ""}, "threads"),
    ({"batch": "1,x"}, "batch"),
    ({"feasibility_sizes": "640x"}, "feasibility_sizes"),
    ({"feasibility_sizes": "0x384"}, "feasibility_sizes"),
    ({"imgsz": (0, 768)}, "imgsz"),
    ({"prune_size": 1.0}, "prune_size"),
    ({"budget": -1}, "budget"),
    ({"min_runs": 5, "max_runs": 2}, "max_runs"),
    ({"quick": True, "min_runs": 20}, "max_runs"),  # against the quick preset's 10
    ({"cameras": 0}, "cameras"),
    ({"nc": "seven"}, "nc"),  # pydantic's own type error, said as one line too
    ({"weights": "/nonexistent/w.pt"}, "weights"),
    ({"bundles": ["/nonexistent"]}, "bundles"),
    ({"e2e_bundle": "/nonexistent"}, "e2e_bundle"),
    ({"readme": "/nonexistent/README.md"}, "readme"),
    ({"thread": 2}, "thread"),  # not an option
]


@pytest.mark.parametrize("kw,name", BAD_SUITE)
def test_bad_options_are_one_line_naming_the_option(kw, name):
    with pytest.raises(OptionError) as err:
        SuiteOptions(**kw)
    msg = str(err.value)
    assert name in err.value.names and msg.startswith(name) and "\n" not in msg
    assert isinstance(err.value, UserError)


@pytest.mark.parametrize("cls,kw,name", [
    (JitterOptions, {"variants": "gpu:0.02"}, "variants"),
    (JitterOptions, {"variants": "process:x"}, "variants"),
    (JitterOptions, {"variants": "process:0.9"}, "variants"),
    (JitterOptions, {"variants": ""}, "variants"),
    (JitterOptions, {"repeats": 0}, "repeats"),
    (JitterOptions, {"duration": 0}, "duration"),
    (DemoOptions, {"duration": -1}, "duration"),
    (DemoOptions, {"mode": "lenient"}, "mode"),
    (ReadmeOptions, {"results": "/nonexistent"}, "results"),
    (ReadmeOptions, {"readme": "/nonexistent/README.md"}, "readme"),
])
def test_other_commands_bad_options(cls, kw, name):
    with pytest.raises(OptionError) as err:
        cls(**kw)
    assert name in err.value.names and str(err.value).startswith(name) and "\n" not in str(err.value)


def test_options_are_frozen():
    with pytest.raises(Exception):
        SuiteOptions().nc = 3


def test_bad_model_or_size_fails_before_any_work():
    from bench.suite import check_models

    with pytest.raises(OptionError, match="unknown model") as err:
        check_models(SuiteOptions(models="yolov9z", parts="stages").settings(2))
    assert err.value.names == ("models",)
    with pytest.raises(OptionError, match="1000x768") as err:
        check_models(SuiteOptions(models="yolov5n", imgsz=(1000, 768), parts="stages").settings(2))
    assert err.value.names == ("imgsz",)
    with pytest.raises(OptionError, match="640x400") as err:
        check_models(SuiteOptions(feasibility_models="yolov5n6", feasibility_sizes="640x400", parts="feasibility").settings(2))
    assert err.value.names == ("feasibility_sizes",)


# ---------------------------------------------------------------------------------------------- the command line


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_flag_is_an_option_and_every_option_a_flag(command):
    from bench import options

    _, subs = cli.parser_for([command])
    fields = set(getattr(options, cli.COMMANDS[command].options).model_fields)
    dests = {a.dest for a in subs[command]._actions if a.option_strings and a.dest != "help"}
    assert dests == fields


def test_flags_map_onto_options():
    parser, _ = cli.parser_for(["run"])
    args = parser.parse_args(["run", "--quick", "--threads", "1,all", "--bundle", "a", "--bundle", "b", "--no-progress",
                              "--imgsz", "640", "384", "--min-runs", "4"])
    kw = {k: v for k, v in vars(args).items() if k not in ("command", "verbose")}
    assert kw == {"quick": True, "threads": "1,all", "bundles": ["a", "b"], "progress": False, "imgsz": [640, 384], "min_runs": 4}
    assert cli.spelling(cli.parser_for(["run"])[1]["run"])["bundles"] == "--bundle"


@pytest.mark.parametrize("argv,flag", [
    (["run", "--threads", "0"], "--threads '0'"),
    (["run", "--parts", "stages,bogus"], "--parts: unknown bogus"),
    (["run", "--prune-size", "1.0"], "--prune-size 1.0"),
    (["run", "--min-runs", "5", "--max-runs", "2"], "--max-runs 2 is below --min-runs 5"),
    (["run", "--feasibility-sizes", "640x"], "--feasibility-sizes '640x'"),
    (["run", "--bundle", "/nonexistent"], "--bundle /nonexistent"),
    (["run", "--e2e-bundle", "/nonexistent"], "--e2e-bundle /nonexistent"),
    (["jitter", "--variants", "gpu:0.02"], "--variants 'gpu:0.02'"),
    (["jitter", "--repeats", "0"], "--repeats 0"),
    (["demo", "--mode", "lenient"], "--mode 'lenient'"),
    (["readme", "--results", "/nonexistent"], "--results /nonexistent"),
])
def test_cli_says_the_flag_and_exits_2(argv, flag, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error: " + flag in err[0], err


def test_cli_says_the_flag_of_a_library_check(tmp_path, capsys):
    """An OptionError the run raises after the options were built (an unknown model) is said as a flag too."""
    assert cli.main(["run", "--parts", "stages", "--models", "yolov9z", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error: --models: unknown model 'yolov9z'" in err[0], err
