"""`run --json` prints one JSON object; the exit statuses are the ones `fabplace --help` documents."""
from __future__ import annotations

import json
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.cli import main

DEMO = Path(str(resources.files("fabplace") / "data" / "demo" / "images"))


def test_run_json_matches_the_detections(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    for p in sorted(DEMO.iterdir())[:12]:
        shutil.copy(p, images / p.name)
    assert main(["run", str(images), "--out", str(tmp_path / "out"), "--window", "2", "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    import csv

    with open(tmp_path / "out" / "detections.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert out["n_frames"] == len(rows) == 12
    accepted = [r for r in rows if r["accepted"] == "True"]
    assert out["n_accepted"] == len(accepted) == len(out["loop_closures"])
    assert [c["frame"] for c in out["loop_closures"]] == [int(r["frame"]) for r in accepted]
    assert Path(out["outputs"]["map"]).is_file()


def test_run_json_on_matrices(tmp_path, capsys):
    rng = np.random.default_rng(0)
    Z = (rng.random((30, 16)) < 0.3).astype(np.uint8)
    np.save(tmp_path / "test.npy", Z[10:])
    np.save(tmp_path / "train.npy", Z[:10])
    assert main(["run", "--observations", str(tmp_path / "test.npy"), "--train-observations",
                 str(tmp_path / "train.npy"), "--out", str(tmp_path / "o"), "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_queries"] == 20 and out["mode"] == "sequence"
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["n_queries"] == 20
    assert all(Path(p).is_file() for p in out["outputs"])


def test_exit_statuses(tmp_path, capsys):
    with pytest.raises(SystemExit) as usage:
        main(["run", "--window", "-1", "--out", str(tmp_path / "a")])
    assert usage.value.code == 2  # argparse
    with pytest.raises(SystemExit) as refused:
        main(["run", "--out", str(tmp_path / "b")])  # neither images nor --observations
    assert refused.value.code not in (0, 2) and "give an image folder" in str(refused.value.code)
    bad = tmp_path / "bad.npy"
    bad.write_bytes(b"not a numpy file")
    assert main(["run", "--observations", str(bad), "--train-observations", str(bad),
                 "--out", str(tmp_path / "c")]) == 2  # a bad file met during the work
    assert "error" in capsys.readouterr().err
