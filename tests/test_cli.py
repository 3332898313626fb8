"""CLI smoke tests, in-process through fabplace.cli.main(argv)."""
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.cli import build_parser, main

DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))
COMMANDS = ["demo", "evaluate", "run", "query", "features", "vocab", "tree", "train", "compact"]


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for cmd in COMMANDS:
        assert cmd in text


@pytest.mark.parametrize("cmd", COMMANDS)
def test_subcommand_help(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main([cmd, "--help"])
    assert exc.value.code == 0
    assert "usage: fabplace " + cmd in capsys.readouterr().out


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    assert "COMMAND" in capsys.readouterr().out


def test_demo(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert "recall_at_100_precision" in text
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("recall_at_100_precision", "average_precision", "n_queries", "median_ms_per_query", "config"):
        assert key in metrics
    assert metrics["n_queries"] == 48
    # the sample's revisits are easy: the shipped model must find most of them
    assert metrics["recall_at_100_precision"] >= 0.5
    for name in ("pr_curve.png", "posterior_matrix.png", "detections.csv", "metrics.md", "metrics.csv"):
        assert (out / name).stat().st_size > 0


def test_evaluate_embedded_sample_without_gv(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["evaluate", str(DEMO), "--out", str(out), "--no-geometric", "--window", "10",
               "--tolerance", "0", "--no-plots", "-q"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["config"]["loop_closure"]["geometric_verification"] is False
    assert m["match_tolerance_frames"] == 0
    assert m["n_positives"] == 24
    assert not (out / "pr_curve.png").exists()


def test_run_then_query(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(DEMO / "images"), "--out", str(out), "--window", "10", "-q"]) == 0
    assert (out / "map.npz").exists() and (out / "detections.csv").exists()
    capsys.readouterr()
    img = sorted((DEMO / "images").iterdir())[30]
    assert main(["query", str(img), "--map", str(out / "map.npz"), "--top", "3"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["best"]) == 3
    # the query image is in the map (run adds every frame): it must come first
    assert res["best"][0]["frames"] == [30]


def test_bad_dataset_is_a_clean_error(tmp_path, capsys):
    (tmp_path / "ds").mkdir()
    rc = main(["evaluate", str(tmp_path / "ds"), "--out", str(tmp_path / "o"), "-q"])
    assert rc == 2
    assert "dataset.json" in capsys.readouterr().err


def test_bad_model_file_is_a_clean_error(tmp_path, capsys):
    d = tmp_path / "models"
    d.mkdir()
    (d / "default.encoder.npz").write_bytes(b"not a zip")
    rc = main(["evaluate", str(DEMO), "--out", str(tmp_path / "o"), "--models", str(d), "-q"])
    assert rc == 2
    assert "default.encoder.npz" in capsys.readouterr().err


def test_evaluate_with_training_first(tmp_path, capsys):
    out = tmp_path / "trained"
    rc = main(["evaluate", str(DEMO), "--out", str(out), "--train", str(DEMO / "images"),
               "--train-frames", "0:12", "--extractor", "orb", "--n-words", "64",
               "--window", "10", "--no-plots", "-q"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["models"] == "trained on 12 images (bow)"
    assert m["n_queries"] == 48


def test_train_command_with_a_global_preset(tmp_path, capsys):
    out = tmp_path / "m"
    assert main(["train", str(DEMO / "images"), "--frames", "0:12", "--observations", "colour",
                 "--out", str(out), "--name", "c", "-q"]) == 0
    from fabplace.training import load_models

    models = load_models(out, "c")
    assert models.encoder.preset == "colour" and models.training_observations.shape[0] == 12


def test_fabmap2_variant_gives_the_same_evaluation(tmp_path):
    # one image per place: FAB-MAP 2.0's posteriors equal FAB-MAP 1.0's, so every figure matches
    out1, out2 = tmp_path / "v1", tmp_path / "v2"
    common = ["--window", "10", "--no-plots", "-q"]
    assert main(["evaluate", str(DEMO), "--out", str(out1)] + common) == 0
    assert main(["evaluate", str(DEMO), "--out", str(out2), "--set", "fabmap.variant=fabmap2"] + common) == 0
    m1 = json.loads((out1 / "metrics.json").read_text())
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m2["config"]["fabmap"]["variant"] == "fabmap2"
    for key in ("recall_at_100_precision", "average_precision", "accuracy", "n_accepted"):
        assert m1[key] == pytest.approx(m2[key], abs=1e-9), key
    d1 = (out1 / "detections.csv").read_text().splitlines()
    d2 = (out2 / "detections.csv").read_text().splitlines()
    best = lambda lines: [ln.split(",")[2] for ln in lines]  # best_frame column
    assert best(d1) == best(d2)


@pytest.mark.parametrize("variant, cls_name", [("lut", "FabMapLUT"), ("fbo", "FabMapFBO"),
                                               ("fabmap2", "FabMap2"), ("fabmap1", "FabMap")])
def test_build_fabmap_variants(variant, cls_name):
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import build_fabmap
    from fabplace.training import load_models

    fm = build_fabmap(load_models(name="bow").tree, resolve_config([f"fabmap.variant={variant}"]))
    assert type(fm).__name__ == cls_name


def test_vocab_command_with_the_hierarchical_algorithm(tmp_path, capsys):
    from fabplace.encoder import ObservationEncoder

    out = tmp_path / "v.encoder.npz"
    assert main(["vocab", str(DEMO / "images"), "--frames", "0:6", "--n-words", "40",
                 "--algorithm", "hierarchical", "--out", str(out), "-q"]) == 0
    enc = ObservationEncoder.load(out)
    assert enc.vocabulary.n_words_ == 40 and np.isfinite(enc.vocabulary.words_).all()
    with pytest.raises(SystemExit, match="hierarchical is for SIFT"):
        main(["vocab", str(DEMO / "images"), "--extractor", "orb", "--algorithm", "hierarchical",
              "--out", str(out)])


def test_bad_parameters_are_one_line_errors(tmp_path, capsys):
    assert main(["compact", str(DEMO), "--n-clusters", "500", "--descriptor", "hog",
                 "--out", str(tmp_path / "x"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "n_clusters=500 is larger than the number of samples N=24" in err and "Traceback" not in err
