"""Tests of Ng–Jordan–Weiss spectral clustering (ALGORITHMS.md section 14)."""
import logging

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist
from sklearn.base import clone
from sklearn.metrics import adjusted_rand_score

from fabplace.clustering import SpectralClustering, cluster_purity
from fabplace.clustering import spectral as spectral_mod

LOGGER = "fabplace.clustering.spectral"


def _blobs(centres, n_per, std, seed=0, d=None):
    rng = np.random.default_rng(seed)
    centres = np.asarray(centres, dtype=float)
    X = np.vstack([c + rng.normal(0.0, std, (n_per, centres.shape[1])) for c in centres])
    y = np.repeat(np.arange(len(centres)), n_per)
    return X, y


def _reference(X, k, n_c, metric="euclidean", sigma=None):
    """Literal NJW (dense, loops over rows): S, sigma, eigenvalues, row-normalised U."""
    D = cdist(X, X, metric)
    n = len(X)
    nbr = np.zeros((n, n), dtype=bool)
    knn_d = []
    for i in range(n):
        d = D[i].copy()
        d[i] = np.inf
        order = np.argsort(d, kind="stable")[:k]
        nbr[i, order] = True
        knn_d.extend(D[i, order])
    if sigma is None:
        sigma = np.median(knn_d)
    S = np.where(nbr | nbr.T, np.exp(-D ** 2 / (2 * sigma ** 2)), 0.0)
    np.fill_diagonal(S, 0.0)
    deg = S.sum(axis=1)
    M = S / np.sqrt(np.outer(deg, deg))
    vals, vecs = np.linalg.eigh(M)
    vals, vecs = vals[::-1][:n_c], vecs[:, ::-1][:, :n_c]
    T = vecs / np.linalg.norm(vecs, axis=1, keepdims=True)
    return S, sigma, vals, vecs, T


# ----------------------------------------------------------------------------- correctness
@pytest.mark.parametrize("metric", ["euclidean", "cosine", "correlation"])
def test_two_separated_blobs_have_purity_one(metric):
    # blobs in opposite directions, so they are far apart under every metric
    X, y = _blobs([[5, 5, 0, 0], [0, 0, 5, 5]], 40, 0.3, seed=1)
    sc = SpectralClustering(2, metric=metric, random_state=0).fit(X)
    assert cluster_purity(sc.labels_, y) == 1.0
    assert sc.labels_.dtype == np.int64 and sc.labels_.shape == (80,)
    assert sc.n_clusters_ == 2


def test_embedding_rows_have_unit_norm():
    X, _ = _blobs([[0, 0], [3, 0], [0, 3]], 30, 1.0, seed=2)
    sc = SpectralClustering(3, random_state=0).fit(X)
    assert sc.embedding_.shape == (90, 3)
    np.testing.assert_allclose(np.linalg.norm(sc.embedding_, axis=1), 1.0, atol=1e-12)


def test_affinity_and_sigma_match_bruteforce():
    X, _ = _blobs([[0, 0, 0], [2, 2, 2]], 25, 1.0, seed=3)
    sc = SpectralClustering(2, n_neighbors=7, random_state=0).fit(X)
    S_ref, sigma_ref, *_ = _reference(X, 7, 2)
    assert sp.issparse(sc.affinity_) and sc.affinity_.format == "csr"
    assert sc.sigma_ == pytest.approx(sigma_ref, rel=1e-12)
    S = sc.affinity_.toarray()
    np.testing.assert_allclose(S, S_ref, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(S, S.T)
    assert np.all(np.diag(S) == 0)


def test_eigenvectors_are_njw_not_random_walk():
    # connected, overlapping blobs -> distinct top eigenvalues, so eigenvectors are unique
    X, _ = _blobs([[0, 0], [2.5, 0], [0, 2.5]], 30, 1.0, seed=4)
    sc = SpectralClustering(3, n_neighbors=12, random_state=0).fit(X)
    S_ref, _, vals, U, T = _reference(X, 12, 3)
    assert connected_components(sp.csr_matrix(S_ref))[0] == 1
    assert np.min(np.diff(-vals)) > 1e-6  # non-degenerate
    np.testing.assert_allclose(sc.eigenvalues_, vals, atol=1e-10)
    assert sc.eigenvalues_[0] == pytest.approx(1.0, abs=1e-10)
    signs = np.sign(np.sum(sc.embedding_ * T, axis=0))
    np.testing.assert_allclose(sc.embedding_, T * signs, atol=1e-8)


def test_labels_invariant_to_permutation_of_inputs():
    X, _ = _blobs([[0, 0], [4, 0], [2, 4]], 30, 0.7, seed=5)
    perm = np.random.default_rng(9).permutation(len(X))
    a = SpectralClustering(3, random_state=0).fit(X)
    b = SpectralClustering(3, random_state=0).fit(X[perm])
    assert adjusted_rand_score(a.labels_[perm], b.labels_) == 1.0
    np.testing.assert_allclose(b.affinity_.toarray(), a.affinity_.toarray()[np.ix_(perm, perm)],
                               rtol=1e-12, atol=0)


def test_deterministic_for_a_seed():
    X, _ = _blobs([[0, 0], [2, 0], [1, 2]], 30, 0.8, seed=6)
    a = SpectralClustering(3, random_state=42).fit(X)
    b = SpectralClustering(3, random_state=42).fit(X)
    np.testing.assert_array_equal(a.labels_, b.labels_)
    np.testing.assert_array_equal(a.embedding_, b.embedding_)


def test_n_clusters_equal_n_gives_singletons():
    X, _ = _blobs([[0, 0], [5, 5]], 4, 1.0, seed=7)
    sc = SpectralClustering(8, n_neighbors=3, random_state=0).fit(X)
    assert sc.n_clusters_ == 8
    np.testing.assert_array_equal(np.sort(sc.labels_), np.arange(8))


def test_single_sample():
    sc = SpectralClustering(1, random_state=0).fit([[1.0, 2.0]])
    np.testing.assert_array_equal(sc.labels_, [0])
    assert np.all(np.isfinite(sc.embedding_)) and sc.n_clusters_ == 1


# ----------------------------------------------------------------------------- solvers
def test_dense_and_arpack_give_the_same_partition():
    X, _ = _blobs([[0, 0, 0], [3, 0, 0], [0, 3, 0], [0, 0, 3]], 120, 0.6, seed=8)
    dense = SpectralClustering(4, eigen_solver="dense", random_state=0).fit(X)
    arpack = SpectralClustering(4, eigen_solver="arpack", random_state=0).fit(X)
    assert adjusted_rand_score(dense.labels_, arpack.labels_) == 1.0
    np.testing.assert_allclose(dense.eigenvalues_, arpack.eigenvalues_, atol=1e-9)


def test_auto_switches_to_arpack_above_the_dense_limit(monkeypatch):
    calls = []
    real = spectral_mod.scipy.sparse.linalg.eigsh

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(spectral_mod.scipy.sparse.linalg, "eigsh", spy)
    X, _ = _blobs([[0, 0], [4, 0]], 30, 0.5, seed=9)
    SpectralClustering(2, random_state=0).fit(X)
    assert calls == []
    monkeypatch.setattr(spectral_mod, "DENSE_MAX_SAMPLES", 50)
    SpectralClustering(2, random_state=0).fit(X)
    assert len(calls) == 1 and calls[0]["which"] == "LA" and calls[0]["v0"] is not None


# ----------------------------------------------------------------------------- degenerate graphs
def test_disconnected_graph_is_finite_and_separates_components():
    X, y = _blobs([[0, 0], [100, 0], [0, 100]], 15, 0.5, seed=10)
    sc = SpectralClustering(3, n_neighbors=4, random_state=0).fit(X)
    assert connected_components(sc.affinity_)[0] == 3
    assert np.all(np.isfinite(sc.embedding_))
    np.testing.assert_allclose(sc.eigenvalues_, 1.0, atol=1e-10)
    assert cluster_purity(sc.labels_, y) == 1.0


@pytest.mark.parametrize("solver", ["dense", "arpack"])
def test_more_components_than_clusters_keeps_components_whole(solver):
    X, y = _blobs([[0, 0], [100, 0], [0, 100]], 15, 0.5, seed=10)
    sc = SpectralClustering(2, n_neighbors=4, eigen_solver=solver, random_state=0).fit(X)
    norms = np.linalg.norm(sc.embedding_, axis=1)
    assert np.all(np.isfinite(sc.embedding_))
    assert np.all((np.abs(norms - 1) < 1e-12) | (norms == 0))
    assert sc.n_clusters_ == 2
    for c in range(3):  # each component lies inside one cluster
        assert np.unique(sc.labels_[y == c]).size == 1


def test_duplicated_points_fall_back_to_sigma_one(caplog):
    X = np.repeat(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), 10, axis=0)
    y = np.repeat([0, 1, 2], 10)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        sc = SpectralClustering(3, n_neighbors=5, random_state=0).fit(X)
    assert sc.sigma_ == 1.0
    assert "identical samples" in caplog.text
    assert np.all(np.isfinite(sc.embedding_))
    assert cluster_purity(sc.labels_, y) == 1.0


def test_mostly_duplicated_points_use_median_positive_distance():
    X = np.array([[0.0]] * 6 + [[1.0]] * 6 + [[3.0]])
    sc = SpectralClustering(2, n_neighbors=5, random_state=0).fit(X)
    D = cdist(X, X)
    knn = []
    for i in range(len(X)):
        d = D[i].copy()
        d[i] = np.inf
        knn.extend(np.sort(d)[:5])
    knn = np.array(knn)
    assert np.median(knn) == 0.0
    assert sc.sigma_ == pytest.approx(np.median(knn[knn > 0]))
    assert np.all(np.isfinite(sc.embedding_))


def test_all_identical_points_give_finite_output():
    X = np.ones((12, 3))
    sc = SpectralClustering(2, random_state=0).fit(X)
    assert np.all(np.isfinite(sc.embedding_)) and np.all(np.isfinite(sc.eigenvalues_))
    assert set(sc.labels_) <= {0, 1} and sc.labels_.shape == (12,)


def test_isolated_outlier_joins_nearest_cluster(caplog):
    X, y = _blobs([[0, 0], [10, 0]], 20, 0.05, seed=11)
    X = np.vstack([X, [[100.0, 0.0]]])  # weights exp(-(90/0.05)^2/2) underflow to 0
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        sc = SpectralClustering(2, n_neighbors=5, random_state=0).fit(X)
    deg = np.asarray(sc.affinity_.sum(axis=1)).ravel()
    assert deg[-1] == 0 and np.all(deg[:-1] > 0)
    assert "isolated" in caplog.text
    np.testing.assert_array_equal(sc.embedding_[-1], 0.0)
    np.testing.assert_allclose(np.linalg.norm(sc.embedding_[:-1], axis=1), 1.0, atol=1e-12)
    assert cluster_purity(sc.labels_[:-1], y) == 1.0
    assert sc.labels_[-1] == sc.labels_[-2]  # the blob at x = 10


def test_graph_without_edges_gives_one_cluster(caplog):
    X, _ = _blobs([[0, 0], [5, 5]], 10, 1.0, seed=12)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        sc = SpectralClustering(2, sigma=1e-6, random_state=0).fit(X)
    assert sc.affinity_.nnz == 0
    np.testing.assert_array_equal(sc.labels_, 0)
    assert sc.n_clusters_ == 1 and "no graph edges" in caplog.text


# ----------------------------------------------------------------------------- options
def test_precomputed_equals_euclidean():
    X, _ = _blobs([[0, 0], [3, 1], [1, 3]], 20, 0.8, seed=13)
    a = SpectralClustering(3, random_state=0).fit(X)
    b = SpectralClustering(3, metric="precomputed", random_state=0).fit(cdist(X, X))
    np.testing.assert_array_equal(a.labels_, b.labels_)
    np.testing.assert_allclose(a.affinity_.toarray(), b.affinity_.toarray(), rtol=1e-12)
    assert a.sigma_ == pytest.approx(b.sigma_)


def test_explicit_sigma_is_used():
    X, _ = _blobs([[0, 0], [3, 0]], 15, 0.5, seed=14)
    sc = SpectralClustering(2, sigma=0.7, n_neighbors=6, random_state=0).fit(X)
    S_ref, *_ = _reference(X, 6, 2, sigma=0.7)
    assert sc.sigma_ == 0.7
    np.testing.assert_allclose(sc.affinity_.toarray(), S_ref, rtol=1e-12)


def test_n_neighbors_clipped_with_warning(caplog):
    X, _ = _blobs([[0, 0], [3, 0]], 3, 0.5, seed=15)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        sc = SpectralClustering(2, n_neighbors=10, random_state=0).fit(X)
    assert sc.n_neighbors_ == 5 and "clipped" in caplog.text
    assert sc.affinity_.nnz == 6 * 5  # complete graph


def test_sklearn_estimator_protocol():
    X, _ = _blobs([[0, 0], [4, 0]], 10, 0.5, seed=16)
    sc = SpectralClustering(2, n_neighbors=4, random_state=0)
    assert clone(sc).get_params() == sc.get_params()
    assert not hasattr(sc, "labels_")
    np.testing.assert_array_equal(sc.fit_predict(X), sc.labels_)


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("n_clusters", [0, -1, 21])
def test_bad_n_clusters_raise(n_clusters):
    X, _ = _blobs([[0, 0], [4, 0]], 10, 0.5)
    with pytest.raises(ValueError, match="n_clusters"):
        SpectralClustering(n_clusters).fit(X)


def test_non_integer_n_clusters_raise():
    X, _ = _blobs([[0, 0], [4, 0]], 10, 0.5)
    with pytest.raises(TypeError, match="n_clusters"):
        SpectralClustering(2.5).fit(X)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_inf_raise(bad):
    X, _ = _blobs([[0, 0], [4, 0]], 10, 0.5)
    X[3, 1] = bad
    with pytest.raises(ValueError, match="NaN or infinite"):
        SpectralClustering(2).fit(X)


@pytest.mark.parametrize("shape", [(10,), (2, 5, 2)])
def test_wrong_dimensions_raise(shape):
    with pytest.raises(ValueError, match="2-D"):
        SpectralClustering(2).fit(np.zeros(shape))


@pytest.mark.parametrize("kwargs", [
    {"metric": "manhattan"}, {"eigen_solver": "lobpcg"}, {"sigma": 0.0}, {"sigma": -1.0},
    {"sigma": float("nan")}, {"n_neighbors": 0}, {"n_init": 0},
])
def test_bad_parameters_raise(kwargs):
    X, _ = _blobs([[0, 0], [4, 0]], 10, 0.5)
    with pytest.raises(ValueError):
        SpectralClustering(2, **kwargs).fit(X)


def test_zero_features_and_sparse_input_raise():
    with pytest.raises(ValueError, match="0 feature"):
        SpectralClustering(2).fit(np.zeros((10, 0)))
    with pytest.raises(TypeError, match="sparse"):
        SpectralClustering(2).fit(sp.csr_matrix(np.eye(10)))


def test_bad_precomputed_raise():
    with pytest.raises(ValueError, match="square"):
        SpectralClustering(2, metric="precomputed").fit(np.zeros((4, 3)))
    D = np.ones((4, 4))
    D[0, 1] = -1.0
    with pytest.raises(ValueError, match="non-negative"):
        SpectralClustering(2, metric="precomputed").fit(D)
