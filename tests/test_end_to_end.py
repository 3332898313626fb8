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
    m = evaluate_dataset(ds, models, resolve_config(), tmp_path, plots=False, baseline="thumbnail")
    # measured: top-1 0.568 with the thumbnail fused (FAB-MAP alone 0.387, models trained
    # on lip6 only; thumbnail baseline 0.270; openFABMAP peer 0.25, DBoW3 0.46)
    assert m["accuracy"] >= 0.55
    assert m["accuracy"] >= 1.8 * m["baseline"]["accuracy"]
    assert m["recall_at"]["5"] >= 0.8
    assert m["average_precision"] >= 0.15
    assert m["n_queries"] == 111 and m["n_positives"] == 111
    assert m["descriptor"]["name"] == "thumbnail" and m["sequence_length"] == 0
    assert np.isfinite(m["median_log10_confidence"])


def test_corridor_sequence_matching(models, tmp_path):
    ds = _dataset("corridor")
    cfg = resolve_config(["sequence.length=20", "loop_closure.geometric_verification=false"])
    m = evaluate_dataset(ds, models, cfg, tmp_path, plots=False)
    # measured: top-1 0.874, Recall@5 1.000 (single image: 0.568)
    assert m["accuracy"] >= 0.84
    assert m["recall_at"]["5"] >= 0.95
    assert m["sequence_length"] == 20 and m["route_continuity"]["map"] > 0.9


def test_lip6_outdoor_sequence_matching(models, tmp_path):
    ds = _dataset("lip6-outdoor")
    m = evaluate_dataset(ds, models, resolve_config(["sequence.length=20"]), tmp_path, plots=False)
    # measured: recall@100%P 0.947, AP 0.947, top-1 0.988 (single image 0.922 / 0.922 / 0.847)
    assert m["recall_at_100_precision"] >= 0.93
    assert m["average_precision"] >= 0.93
    assert m["accuracy"] >= 0.97
    assert m["precision_at_threshold"] >= 0.99
