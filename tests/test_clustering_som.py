"""Tests of the self-organising map (ALGORITHMS.md section 15) and its numba kernel."""
import logging
import math

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.utils import check_random_state

from fabplace._kernels import som as ks
from fabplace.clustering import SelfOrganizingMap, cluster_purity
from fabplace.clustering.som import (
    FINAL_LEARNING_RATE_FRACTION,
    FINAL_NEIGHBORHOOD,
    _pca_init,
    grid_distances,
    grid_positions,
)
from fabplace.exceptions import NotFittedError

LOGGER = "fabplace.clustering.som"


def _reference_train(X, W, grid_d2, orders, lr0, lr_end, sig0, sig_end):
    """Plain-numpy online Kohonen training, written from the documented schedules."""
    W = W.copy()
    n_total = sum(len(o) for o in orders)
    t = 0
    for order in orders:
        for i in order:
            f = t / max(n_total - 1, 1)
            lr = lr0 * (lr_end / lr0) ** f
            sig = sig0 * (sig_end / sig0) ** f
            c = int(np.argmin(np.sum((X[i] - W) ** 2, axis=1)))
            h = np.exp(-grid_d2[c] / (2.0 * sig ** 2))
            W = W + (lr * h)[:, None] * (X[i] - W)
            t += 1
    return W


def _run_kernel(train, X, W, grid_d2, orders, lr0, lr_end, sig0, sig_end):
    W = W.copy()
    n_total = sum(len(o) for o in orders)
    t0 = 0
    for order in orders:
        train(X, W, grid_d2, order, t0, n_total, lr0, lr_end, sig0, sig_end)
        t0 += len(order)
    return W


def _problem(n=25, d=3, grid=(2, 3), n_epochs=4, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    W = rng.normal(size=(grid[0] * grid[1], d))
    g = grid_distances(grid, "hexagonal")
    orders = [rng.permutation(n).astype(np.int64) for _ in range(n_epochs)]
    return X, W, np.ascontiguousarray(g * g), orders


def _blobs(seed=0):
    rng = np.random.default_rng(seed)
    X = np.vstack([rng.normal(0, 0.3, (40, 4)), rng.normal(4, 0.3, (40, 4))])
    return X, np.repeat([0, 1], 40)


# ----------------------------------------------------------------------------- grids
def test_hexagonal_distances_2x2_known_answer():
    # (0,0) (1,0) on row 0; row 1 shifted right by 1/2: (0.5, s) (1.5, s), s = sqrt(3)/2
    r3 = math.sqrt(3.0)
    expected = np.array([[0, 1, 1, r3],
                         [1, 0, 1, 1],
                         [1, 1, 0, 1],
                         [r3, 1, 1, 0]])
    np.testing.assert_allclose(grid_distances((2, 2), "hexagonal"), expected, atol=1e-12)


def test_rectangular_distances_2x3_known_answer():
    g = grid_distances((2, 3), "rectangular")
    # neuron j = r * 3 + c at (c, r)
    assert g[0, 1] == 1 and g[0, 2] == 2 and g[0, 3] == 1
    assert g[0, 4] == pytest.approx(math.sqrt(2)) and g[0, 5] == pytest.approx(math.sqrt(5))
    np.testing.assert_array_equal(g, g.T)


def test_hexagonal_interior_neuron_has_six_unit_neighbours():
    g = grid_distances((3, 3), "hexagonal")
    centre = 4  # (r, c) = (1, 1)
    assert np.sum(np.isclose(g[centre], 1.0)) == 6


def test_int_grid_means_one_row():
    np.testing.assert_array_equal(grid_positions(3, "hexagonal"), [[0, 0], [1, 0], [2, 0]])
    X, _ = _blobs()
    som = SelfOrganizingMap(3, n_epochs=2, random_state=0).fit(X)
    assert som.weights_.shape == (3, 4) and som.grid_ == (1, 3)


# ----------------------------------------------------------------------------- kernel
def test_kernel_equals_numpy_reference():
    X, W, grid_d2, orders = _problem(n=40, d=5, grid=(3, 3), n_epochs=6, seed=1)
    args = (0.5, 0.005, 2.0, 0.5)
    ref = _reference_train(X, W, grid_d2, orders, *args)
    out = _run_kernel(ks._train_epoch, X, W, grid_d2, orders, *args)
    assert not np.allclose(ref, W)  # training did something
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10)


def test_interpreted_kernel_equals_numpy_reference():
    X, W, grid_d2, orders = _problem(n=10, d=2, grid=(2, 2), n_epochs=2, seed=2)
    args = (0.8, 0.01, 1.5, 0.5)
    ref = _reference_train(X, W, grid_d2, orders, *args)
    out = _run_kernel(ks._train_epoch.py_func, X, W, grid_d2, orders, *args)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10)


def test_bmu_kernel_equals_argmin():
    rng = np.random.default_rng(3)
    X, W = rng.normal(size=(30, 4)), rng.normal(size=(7, 4))
    W[5] = W[2]  # a tie: the lowest index wins
    idx, dist = np.empty(30, np.int64), np.empty(30)
    ks._bmu(X, W, idx, dist)
    D = np.sqrt(((X[:, None, :] - W[None]) ** 2).sum(-1))
    np.testing.assert_array_equal(idx, np.argmin(D, axis=1))
    np.testing.assert_allclose(dist, D.min(axis=1), atol=1e-12)
    assert not np.any(idx == 5)


def test_estimator_runs_the_documented_training():
    X, _ = _blobs(seed=4)
    seed, n_epochs = 7, 5
    som = SelfOrganizingMap((2, 3), n_epochs=n_epochs, initial_neighborhood=2.0,
                            learning_rate=0.4, random_state=seed).fit(X)
    xs = (X - X.mean(0)) / X.std(0)
    W0 = _pca_init(xs, grid_positions((2, 3), "hexagonal"))
    rng = check_random_state(seed)
    orders = [rng.permutation(len(X)) for _ in range(n_epochs)]
    g = grid_distances((2, 3), "hexagonal")
    ref = _reference_train(xs, W0, g * g, orders, 0.4, 0.4 * FINAL_LEARNING_RATE_FRACTION,
                           2.0, FINAL_NEIGHBORHOOD)
    np.testing.assert_allclose(som.weights_, ref, rtol=0, atol=1e-10)
    qe_last = np.mean(np.min(np.sqrt(((xs[:, None] - ref[None]) ** 2).sum(-1)), axis=1))
    assert som.quantization_errors_[-1] == pytest.approx(qe_last, rel=1e-10)


# ----------------------------------------------------------------------------- estimator
def test_two_blobs_purity_one_on_1x2_grid():
    X, y = _blobs(seed=5)
    som = SelfOrganizingMap((1, 2), n_epochs=20, random_state=0).fit(X)
    assert som.n_clusters_ == 2
    assert cluster_purity(som.labels_, y) == 1.0


def test_deterministic_for_a_seed():
    X, _ = _blobs(seed=6)
    a = SelfOrganizingMap((3, 3), n_epochs=10, random_state=3).fit(X)
    b = SelfOrganizingMap((3, 3), n_epochs=10, random_state=3).fit(X)
    np.testing.assert_array_equal(a.weights_, b.weights_)
    np.testing.assert_array_equal(a.labels_, b.labels_)
    np.testing.assert_array_equal(a.quantization_errors_, b.quantization_errors_)


def test_assignments_are_complete_contiguous_and_bmu_consistent():
    rng = np.random.default_rng(7)
    X = rng.uniform(size=(120, 3))
    som = SelfOrganizingMap((4, 4), n_epochs=10, random_state=0).fit(X)
    assert som.labels_.shape == (120,) and som.labels_.dtype == np.int64
    assert som.n_clusters_ <= 16
    np.testing.assert_array_equal(np.unique(som.labels_), np.arange(som.n_clusters_))
    xs = (X - som.mean_) / som.scale_
    bmu = np.argmin(((xs[:, None] - som.weights_[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(som.neuron_of_cluster_[som.labels_], bmu)
    np.testing.assert_array_equal(som.cluster_of_neuron_[som.neuron_of_cluster_],
                                  np.arange(som.n_clusters_))
    assert np.all(np.diff(som.neuron_of_cluster_) > 0)
    np.testing.assert_array_equal(som.predict(X), som.labels_)
    np.testing.assert_array_equal(som.fit_predict(X), som.labels_)


def test_quantization_error_decreases():
    rng = np.random.default_rng(8)
    X = rng.uniform(size=(200, 2))
    som = SelfOrganizingMap((4, 4), n_epochs=20, random_state=0).fit(X)
    qe = som.quantization_errors_
    assert qe.shape == (20,) and np.all(qe > 0)
    assert qe[-1] < qe[0]
    assert qe[-1] <= qe[len(qe) // 2]


def test_empty_neurons_are_dropped_and_logged(caplog):
    X = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    with caplog.at_level(logging.INFO, logger=LOGGER):
        som = SelfOrganizingMap((5, 5), n_epochs=5, random_state=0).fit(X)
    assert som.n_clusters_ <= 3
    assert np.sum(som.cluster_of_neuron_ == -1) == 25 - som.n_clusters_
    assert "empty" in caplog.text


def test_predict_uses_nearest_non_empty_neuron():
    X = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]])
    som = SelfOrganizingMap((4, 4), n_epochs=5, random_state=0).fit(X)
    Q = np.random.default_rng(9).uniform(-2, 7, size=(50, 2))
    qs = (Q - som.mean_) / som.scale_
    live = som.weights_[som.neuron_of_cluster_]
    expected = np.argmin(((qs[:, None] - live[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(som.predict(Q), expected)
    assert som.predict(np.zeros((0, 2))).shape == (0,)


def test_standardize_false_and_constant_feature():
    X, _ = _blobs(seed=10)
    X[:, 2] = 7.0  # constant: must not give NaN
    som = SelfOrganizingMap((1, 2), n_epochs=5, random_state=0).fit(X)
    assert np.all(np.isfinite(som.weights_)) and som.scale_[2] == 1.0
    raw = SelfOrganizingMap((1, 2), n_epochs=5, standardize=False, random_state=0).fit(X)
    np.testing.assert_array_equal(raw.mean_, 0.0)
    # the constant feature is 0 in the standardised space and 7 in the raw one
    np.testing.assert_allclose(som.weights_[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(raw.weights_[:, 2], 7.0, atol=1e-12)
    np.testing.assert_array_equal(raw.predict(X), raw.labels_)


def test_rectangular_topology_runs():
    X, y = _blobs(seed=11)
    som = SelfOrganizingMap((1, 2), topology="rectangular", n_epochs=10, random_state=0).fit(X)
    assert cluster_purity(som.labels_, y) == 1.0


def test_clone_and_not_fitted():
    som = SelfOrganizingMap((2, 2), random_state=0)
    assert clone(som).get_params() == som.get_params()
    with pytest.raises(NotFittedError, match="not fitted"):
        som.predict(np.zeros((1, 2)))


# ----------------------------------------------------------------------------- validation
def test_input_validation():
    X, _ = _blobs()
    som = SelfOrganizingMap((2, 2), n_epochs=2, random_state=0)
    bad = X.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        som.fit(bad)
    with pytest.raises(ValueError, match="2-D"):
        som.fit(X[:, 0])
    with pytest.raises(ValueError, match="at least one sample"):
        som.fit(np.zeros((0, 4)))
    with pytest.raises(ValueError, match="0 feature"):
        som.fit(np.zeros((5, 0)))
    som.fit(X)
    with pytest.raises(ValueError, match="features"):
        som.predict(X[:, :3])


@pytest.mark.parametrize("kwargs", [
    {"grid": (0, 2)}, {"grid": (2, 2, 2)}, {"topology": "random"}, {"n_epochs": 0},
    {"initial_neighborhood": 0.0}, {"learning_rate": 0.0}, {"learning_rate": 1.5},
    {"learning_rate": float("nan")},
])
def test_bad_parameters_raise(kwargs):
    X, _ = _blobs()
    with pytest.raises(ValueError):
        SelfOrganizingMap(**kwargs).fit(X)


def test_non_integer_grid_raises():
    with pytest.raises(TypeError):
        SelfOrganizingMap((2.0, 2)).fit(np.zeros((4, 2)))
