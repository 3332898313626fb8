"""Bad command-line input gives a one-line error before any work starts (issue: wrong
answers and raw tracebacks from the CLI)."""
import json
from importlib import resources
from pathlib import Path

import pytest

from fabplace.cli import main

DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))


def _fail_if_work_starts(monkeypatch):
    """Any model loading or feature extraction means the output path was checked too late."""
    import fabplace.features
    import fabplace.training

    def boom(*a, **k):
        raise AssertionError("work started before the output path was checked")

    monkeypatch.setattr(fabplace.training, "load_models", boom)
    monkeypatch.setattr(fabplace.training, "train_models", boom)
    monkeypatch.setattr(fabplace.features, "make_extractor", boom)


def _run_expect_exit(argv, capsys):
    """Run the CLI; return (exit code, stderr + SystemExit text)."""
    try:
        code = main(argv)
        text = ""
    except SystemExit as exc:
        code, text = (exc.code if isinstance(exc.code, int) else 1), ("" if isinstance(exc.code, int) else str(exc.code))
    captured = capsys.readouterr()
    return code, text + captured.err


@pytest.mark.parametrize("cmd", ["run", "evaluate", "vocab", "train", "tree"])
@pytest.mark.parametrize("where", ["existing_file", "under_a_file", "proc"])
def test_bad_output_paths_refused_before_work(cmd, where, tmp_path, monkeypatch, capsys):
    _fail_if_work_starts(monkeypatch)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    folder_cmd = cmd in ("run", "evaluate", "train")
    out = {"existing_file": a_file if folder_cmd else tmp_path,  # a file where a folder goes, and vice versa
           "under_a_file": a_file / "sub" / ("o" if folder_cmd else "o.npz"),
           "proc": Path("/proc/fabplace-test") / ("o" if folder_cmd else "o.npz")}[where]
    args = {"run": ["run", str(DEMO / "images")], "evaluate": ["evaluate", str(DEMO)],
            "vocab": ["vocab", str(DEMO / "images")], "train": ["train", str(DEMO / "images")],
            "tree": ["tree", str(DEMO / "images"), "--encoder", str(tmp_path / "e.npz")]}[cmd]
    code, err = _run_expect_exit(args + ["--out", str(out), "-q"], capsys)
    assert code != 0
    assert "--out" in err and str(out) in err
    assert "Traceback" not in err and "AssertionError" not in err
    assert len(err.strip().splitlines()) == 1


def test_top_must_be_positive(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["query", str(DEMO / "images" / "x.png"), "--map", "m.npz", "--top", "-1"])
    assert exc.value.code == 2
    assert "--top: must be >= 1, got -1" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["-3", "x"])
def test_tolerance_must_be_a_non_negative_integer(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", str(DEMO), "--out", str(tmp_path / "o"), "--tolerance", value])
    assert exc.value.code == 2
    assert "--tolerance" in capsys.readouterr().err


def test_empty_frame_range_named(tmp_path, monkeypatch, capsys):
    code, err = _run_expect_exit(["evaluate", str(DEMO), "--out", str(tmp_path / "o"), "--train",
                                  str(DEMO / "images"), "--train-frames", "10:5", "-q"], capsys)
    assert code != 0
    assert "--train-frames 10:5 selects no images out of" in err
    code, err = _run_expect_exit(["vocab", str(DEMO / "images"), "--frames", "a:b", "--out",
                                  str(tmp_path / "v.npz"), "-q"], capsys)
    assert code != 0 and "--frames a:b: expected A:B with integers" in err


@pytest.mark.parametrize("override, message", [
    ("loop_closure.windw=3", "unknown configuration key 'loop_closure.windw'; did you mean loop_closure.window?"),
    ("fabmap=1", "'fabmap' is a section, not a value"),
    ("loop_closure.motion_model=maybe", "must be a boolean"),
    ("loop_closure.window=3.7", "must be an integer >= 0, got '3.7'"),
    ("fabmap.p_obs_given_exists=0.001", "inverted"),
])
def test_bad_set_is_a_one_line_error(override, message, tmp_path, capsys):
    rc = main(["evaluate", str(DEMO), "--out", str(tmp_path / "o"), "--set", override, "-q"])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_set_off_really_switches_off(tmp_path, capsys):
    """The stored configuration (metrics.json) has real booleans, so 'off' means off."""
    out = tmp_path / "o"
    rc = main(["evaluate", str(DEMO), "--out", str(out), "--window", "10", "--no-plots", "-q",
               "--set", "loop_closure.geometric_verification=off", "--set", "loop_closure.motion_model=no"])
    assert rc == 0
    cfg = json.loads((out / "metrics.json").read_text())["config"]["loop_closure"]
    assert cfg["geometric_verification"] is False and cfg["motion_model"] is False


def test_config_command_lists_keys_and_resolves(capsys):
    assert main(["config", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert any(r["key"] == "loop_closure.motion_model" and "on/off" in r["accepts"] for r in rows)
    assert main(["config", "--set", "loop_closure.motion_model=on"]) == 0
    assert json.loads(capsys.readouterr().out)["loop_closure"]["motion_model"] is True
    assert main(["config", "--set", "loop_closure.motion_model=2"]) == 2
