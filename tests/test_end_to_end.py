"""End to end on the real datasets in ../shared/data with the shipped models and the
default configuration (the same path as ``fabplace evaluate``).

Floors are set a little under the measured figures (README, "Measured results") so a
regression fails here."""
from pathlib import Path

import numpy as np
import pytest

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset
from fabplace.evaluation.run import evaluate_dataset
from fabplace.training import load_models

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _dataset(name):
    path = DATA / name
    if not (path / "dataset.json").exists():
        pytest.skip(f"real dataset {path} not present (../shared/data is absent)")
    return load_dataset(path)


@pytest.fixture(scope="module")
def models():
    return load_models()


def test_lip6_outdoor_loop_closure(models, tmp_path):
    ds = _dataset("lip6-outdoor")
    m = evaluate_dataset(ds, models, resolve_config(), tmp_path, plots=False)
    # measured: recall@100%P 0.922, AP 0.922 (tolerance 10; words-only bundle 0.745 / 0.897);
    # DBoW3 peer 0.64 / 0.85
    assert m["recall_at_100_precision"] >= 0.88
    assert m["average_precision"] >= 0.88
    assert m["accuracy"] >= 0.80
    assert m["precision_at_threshold"] >= 0.99
    assert m["n_queries"] == 1063 and m["n_positives"] == 603
    assert m["match_tolerance_frames"] == 10 and m["strict"]["match_tolerance_frames"] == 0
    # the strict figures can only be worse than the tolerant ones
    assert m["strict"]["average_precision"] <= m["average_precision"]
    for name in ("metrics.json", "metrics.md", "metrics.csv", "detections.csv"):
        assert (tmp_path / name).stat().st_size > 0


def test_corridor_traverse_localisation(models, tmp_path):
    ds = _dataset("corridor")
    m = evaluate_dataset(ds, models, resolve_config(), tmp_path, plots=False)
    # measured: top-1 0.387, AP 0.176 with models trained on lip6 only (words-only bundle
    # 0.225 / 0.128; openFABMAP peer 0.25 / 0.09, DBoW3 0.46 / 0.31)
    assert m["accuracy"] >= 0.34
    assert m["average_precision"] >= 0.15
    assert m["n_queries"] == 111 and m["n_positives"] == 111
    assert np.isfinite(m["median_log10_confidence"])
