"""Tests of the cluster quality measures (ALGORITHMS.md section 17)."""
import logging

import numpy as np
import pytest
from sklearn.metrics import silhouette_samples, silhouette_score

from fabplace.clustering import check_n_clusters, cluster_purity, moment_of_inertia, silhouette

LOGGER = "fabplace.clustering.quality"


def _toy(seed=0, n=30, d=4, k=3):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d)) + np.repeat(np.eye(k, d) * 3, n // k, axis=0)
    labels = np.repeat(np.arange(k), n // k)
    return X, labels


# ----------------------------------------------------------------------------- check_n_clusters
def test_check_n_clusters():
    assert check_n_clusters(1, 5) == 1 and check_n_clusters(np.int64(5), 5) == 5
    for bad in (0, -2, 6):
        with pytest.raises(ValueError, match="n_clusters"):
            check_n_clusters(bad, 5)
    for bad in (2.0, True, "3"):
        with pytest.raises(TypeError):
            check_n_clusters(bad, 5)


# ----------------------------------------------------------------------------- inertia
@pytest.mark.parametrize("normalize", ["cluster", "point"])
def test_inertia_of_identical_points_is_zero(normalize):
    X = np.tile([1.5, -2.0, 3.0], (7, 1))
    labels = [0, 0, 1, 1, 1, 2, 2]
    assert moment_of_inertia(X, labels, normalize=normalize) == 0.0


def test_inertia_hand_computed():
    # clusters {0, 2} (mean 1) and {10, 12, 14} (mean 12); squared deviations 1,1 and 4,0,4
    X = np.array([[0.0], [10.0], [2.0], [14.0], [12.0]])
    labels = np.array([5, -1, 5, -1, -1])  # arbitrary, non-contiguous cluster ids
    assert moment_of_inertia(X, labels, normalize="cluster") == pytest.approx((1 + 8 / 3) / 2)
    assert moment_of_inertia(X, labels, normalize="point") == pytest.approx(10 / 5)
    assert moment_of_inertia(X, labels, normalize="cluster", squared=False) == pytest.approx(
        (1 + 4 / 3) / 2)
    assert moment_of_inertia(X, labels, normalize="point", squared=False) == pytest.approx(6 / 5)


def test_inertia_matches_bruteforce_in_2d():
    X, labels = _toy(seed=1, d=2)
    per = []
    for a in np.unique(labels):
        m = X[labels == a]
        per.append(np.mean(np.sum((m - m.mean(0)) ** 2, axis=1)))
    assert moment_of_inertia(X, labels) == pytest.approx(np.mean(per), rel=1e-12)
    tot = sum(np.sum((X[labels == a] - X[labels == a].mean(0)) ** 2) for a in np.unique(labels))
    assert moment_of_inertia(X, labels, normalize="point") == pytest.approx(tot / len(X))


def test_inertia_validation_and_empty():
    assert np.isnan(moment_of_inertia(np.zeros((0, 2)), []))
    with pytest.raises(ValueError, match="normalize"):
        moment_of_inertia([[0.0]], [0], normalize="mean")
    with pytest.raises(ValueError, match="entries"):
        moment_of_inertia([[0.0], [1.0]], [0])
    with pytest.raises(ValueError, match="NaN"):
        moment_of_inertia([[np.nan], [1.0]], [0, 1])


# ----------------------------------------------------------------------------- silhouette
@pytest.mark.parametrize("metric", ["euclidean", "cosine", "correlation"])
def test_silhouette_equals_sklearn(metric):
    X, labels = _toy(seed=2)
    assert silhouette(X, labels, metric=metric) == pytest.approx(
        silhouette_score(X, labels, metric=metric), rel=1e-10, abs=1e-12)


def test_silhouette_bruteforce_with_singleton():
    # Rousseeuw's definition written out, singletons get 0
    X = np.array([[0.0, 0.0], [0.0, 1.0], [4.0, 0.0], [4.0, 1.0], [9.0, 9.0]])
    labels = np.array([0, 0, 1, 1, 2])
    D = np.sqrt(((X[:, None] - X[None]) ** 2).sum(-1))
    s = []
    for i in range(len(X)):
        same = (labels == labels[i]) & (np.arange(len(X)) != i)
        if not same.any():
            s.append(0.0)
            continue
        a = D[i, same].mean()
        b = min(D[i, labels == c].mean() for c in set(labels) - {labels[i]})
        s.append((b - a) / max(a, b))
    assert silhouette(X, labels) == pytest.approx(np.mean(s), rel=1e-12)
    assert silhouette(D, labels, metric="precomputed") == pytest.approx(np.mean(s), rel=1e-12)
    assert silhouette_samples(X, labels)[-1] == 0.0


def test_silhouette_cosine_with_zero_vector_is_finite(caplog):
    X, labels = _toy(seed=3)
    X[0] = 0.0
    with caplog.at_level(logging.WARNING, logger="fabplace.descriptors.distances"):
        s = silhouette(X, labels, metric="cosine")
    assert np.isfinite(s) and -1 <= s <= 1


@pytest.mark.parametrize("labels", [[0, 0, 0, 0], [0, 1, 2, 3]])
def test_silhouette_undefined_gives_nan_and_warns(labels, caplog):
    X = np.arange(8.0).reshape(4, 2)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert np.isnan(silhouette(X, labels))
    assert "undefined" in caplog.text


def test_silhouette_validation():
    X, labels = _toy()
    with pytest.raises(ValueError, match="metric"):
        silhouette(X, labels, metric="cityblock")
    with pytest.raises(ValueError, match="square"):
        silhouette(X, labels, metric="precomputed")
    bad = X.copy()
    bad[1, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        silhouette(bad, labels)
    assert np.isnan(silhouette(np.zeros((0, 3)), []))


# ----------------------------------------------------------------------------- purity
def test_purity_known_answers():
    assert cluster_purity([0, 0, 1, 1, 1], ["a", "a", "a", "b", "b"]) == pytest.approx(4 / 5)
    assert cluster_purity([3, 3, 7, 7], [1, 1, 2, 2]) == 1.0
    assert cluster_purity(np.arange(6), [0, 0, 0, 1, 1, 1]) == 1.0  # singletons
    assert cluster_purity([0] * 6, [0, 0, 0, 0, 1, 1]) == pytest.approx(4 / 6)


def test_purity_invariant_to_relabelling():
    rng = np.random.default_rng(4)
    labels, classes = rng.integers(0, 4, 50), rng.integers(0, 3, 50)
    relabelled = np.array([10, 20, 30, 40])[labels]
    assert cluster_purity(labels, classes) == cluster_purity(relabelled, classes)


def test_purity_validation():
    with pytest.raises(ValueError):
        cluster_purity([0, 1], [0])
    with pytest.raises(ValueError):
        cluster_purity([[0, 1]], [[0, 1]])
    assert np.isnan(cluster_purity([], []))
