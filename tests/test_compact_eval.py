"""Compact maps on datasets: the localisation split, hierarchical vs flat evaluation, the CLI."""
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.cli import main
from fabplace.compact import CompactMap
from fabplace.datasets import load_dataset
from fabplace.evaluation.compact_eval import (
    cluster_summary,
    compute_descriptors,
    evaluate_compact,
    localization_split,
)
from fabplace.hierarchical import brute_force_localize

DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))
CORRIDOR = Path(__file__).resolve().parents[2] / "shared" / "data" / "corridor"


@pytest.fixture(scope="module")
def demo_split():
    return localization_split(load_dataset(DEMO))


@pytest.fixture(scope="module")
def demo_descriptors(demo_split):
    X = compute_descriptors(demo_split.map_images, "hog")
    Q = compute_descriptors(demo_split.query_images, "hog")
    return X, Q


def test_sequence_split_is_map_before_first_revisit(demo_split):
    ds = load_dataset(DEMO)
    gt = ds.ground_truth
    first = int(np.flatnonzero(gt.any(axis=1))[0])
    assert len(demo_split.map_images) == first
    assert demo_split.map_images == ds.map_images[:first]
    # every query has a listed match in the map, and is a later frame
    assert demo_split.strict_ground_truth.any(axis=1).all()
    assert all(ds.query_images.index(q) >= first for q in demo_split.query_images)
    # tolerance widens, never narrows
    assert (demo_split.ground_truth >= demo_split.strict_ground_truth).all()
    assert demo_split.tolerance == ds.match_tolerance_frames


def test_singleton_clusters_equal_flat_localisation(demo_split, demo_descriptors):
    X, Q = demo_descriptors
    cm, m = evaluate_compact(demo_split, X, Q, n_clusters=X.shape[0], method="downsample")
    assert m["accuracy"] == m["flat_accuracy"]
    assert m["distance_evaluations_per_query"] == X.shape[0]
    # one singleton searched: a hit is exactly a correct answer
    assert m["cluster_hit_rate"] == m["accuracy"]
    flat = brute_force_localize(Q, X)
    assert np.isclose(m["flat_accuracy"], np.mean(
        [demo_split.ground_truth[i, j] for i, j in enumerate(flat.map_index)]))


def test_fewer_clusters_fewer_distance_evaluations(demo_split, demo_descriptors):
    X, Q = demo_descriptors
    cm, m = evaluate_compact(demo_split, X, Q, n_clusters=4, method="spectral", random_state=0)
    assert cm.n_clusters == 4
    assert m["distance_evaluations_per_query"] < X.shape[0]
    assert 0.0 <= m["cluster_hit_rate"] <= 1.0
    _, m_all = evaluate_compact(demo_split, X, Q, n_clusters=4, method="spectral", top_k=4, random_state=0)
    assert m_all["cluster_hit_rate"] == 1.0 and m_all["accuracy"] == m_all["flat_accuracy"]


def test_cluster_summary_uses_frame_index_without_positions(demo_descriptors):
    X, _ = demo_descriptors
    labels = np.repeat(np.arange(3), [5, 5, X.shape[0] - 10])
    s = cluster_summary(CompactMap.from_labels(X, labels))
    assert "frame index" in s["positions"]
    # contiguous runs of frames are spatially compact: positive silhouette of points
    assert s["silhouette_points"] > 0.3
    assert s["n_clusters"] == 3 and s["cluster_size_min"] == 5


def test_cli_compact_writes_a_loadable_map(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["compact", str(DEMO), "--out", str(out), "--descriptor", "hog", "--n-clusters", "3", "-q"]) == 0
    cm = CompactMap.load(out / "compact_map.npz")
    assert cm.n_clusters == 3
    rows = (out / "clusters.csv").read_text().splitlines()
    assert rows[0] == "frame,image,cluster" and len(rows) == cm.n_images + 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_clusters"] == 3 and summary["descriptor"] == "hog"
    assert (out / "clusters.png").stat().st_size > 1000


@pytest.mark.skipif(not (CORRIDOR / "dataset.json").exists(), reason=f"corridor dataset not found at {CORRIDOR}")
def test_cli_evaluate_hierarchical_on_corridor(tmp_path, capsys):
    out = tmp_path / "h"
    assert main(["evaluate", str(CORRIDOR), "--hierarchical", "--descriptor", "hog", "--n-clusters", "10",
                 "--out", str(out), "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_map"] == 111 and m["n_query"] == 111
    assert m["distance_evaluations_per_query"] < 111
    # HOG localises corridor far above chance (about 3 true frames of 111) flat and hierarchically
    assert m["flat_accuracy"] > 0.12 and m["accuracy"] > 0.08
    assert "hierarchical" in (out / "metrics.md").read_text()
