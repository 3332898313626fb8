"""Tests of the descriptor distances (ALGORITHMS.md section 7)."""
import logging

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from fabplace.descriptors.distances import METRICS, nearest, pairwise_distances

LOGGER = "fabplace.descriptors.distances"


def _data(n=7, m=9, d=12, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.normal(size=(m, d))


@pytest.mark.parametrize("metric", METRICS)
def test_equals_cdist(metric):
    a, b = _data()
    out = pairwise_distances(a, b, metric)
    assert out.shape == (7, 9) and out.dtype == np.float64
    np.testing.assert_allclose(out, cdist(a, b, metric), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("metric", METRICS)
def test_equals_cdist_nonnegative_descriptors(metric):
    # descriptors are histograms / magnitudes: all >= 0
    rng = np.random.default_rng(1)
    a, b = rng.uniform(size=(5, 30)), rng.uniform(size=(6, 30))
    np.testing.assert_allclose(pairwise_distances(a, b, metric), cdist(a, b, metric),
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("metric", METRICS)
def test_identity_and_symmetry(metric):
    a, _ = _data(n=6, seed=2)
    d = pairwise_distances(a, a, metric)
    np.testing.assert_allclose(np.diag(d), 0.0, atol=1e-12)
    np.testing.assert_allclose(d, d.T, atol=1e-12)
    if metric == "euclidean":
        np.testing.assert_array_equal(np.diag(d), 0.0)
    assert np.all(d >= 0)


def test_cosine_scale_invariance():
    a, b = _data(seed=3)
    ref = pairwise_distances(a, b, "cosine")
    scales = np.array([1e-6, 0.5, 3.0, 1e6, 2.0, 7.0, 0.1])[:, None]
    np.testing.assert_allclose(pairwise_distances(a * scales, b * 4.0, "cosine"), ref,
                               atol=1e-12)
    assert np.any(np.abs(pairwise_distances(a + 1.0, b, "cosine") - ref) > 1e-3)


def test_correlation_invariant_to_positive_affine_maps():
    a, b = _data(seed=4)
    ref = pairwise_distances(a, b, "correlation")
    out = pairwise_distances(3.5 * a - 2.0, 0.25 * b + 10.0, "correlation")
    np.testing.assert_allclose(out, ref, atol=1e-12)
    # a < 0 flips the sign of the correlation: d -> 2 - d
    np.testing.assert_allclose(pairwise_distances(-a, b, "correlation"), 2.0 - ref, atol=1e-12)


def test_euclidean_not_scale_invariant():
    a, b = _data(seed=5)
    np.testing.assert_allclose(pairwise_distances(2 * a, 2 * b), 2 * cdist(a, b), rtol=1e-12)


@pytest.mark.parametrize("metric,bad", [("cosine", np.zeros(5)), ("correlation", np.full(5, 3.1)),
                                        ("correlation", np.zeros(5))])
def test_degenerate_vectors_give_one_and_warn_once(metric, bad, caplog):
    rng = np.random.default_rng(6)
    a = np.vstack([rng.normal(size=5), bad, bad])
    b = np.vstack([rng.normal(size=5), bad, rng.normal(size=5)])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        d = pairwise_distances(a, b, metric)
    warnings = [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert np.all(np.isfinite(d))
    np.testing.assert_array_equal(d[1:, :], 1.0)
    np.testing.assert_array_equal(d[:, 1], 1.0)
    ok = cdist(a[[0]], b[[0, 2]], metric)
    np.testing.assert_allclose(d[0, [0, 2]], ok[0], atol=1e-12)


def test_no_warning_when_all_defined(caplog):
    a, b = _data(seed=7)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        pairwise_distances(a, b, "correlation")
    assert not [r for r in caplog.records if r.name == LOGGER]


def test_tiny_but_nonzero_vectors_keep_their_distance():
    a, b = _data(seed=8)
    ref = pairwise_distances(a, b, "cosine")
    np.testing.assert_allclose(pairwise_distances(a * 1e-300, b * 1e-300, "cosine"), ref,
                               atol=1e-12)


@pytest.mark.parametrize("metric", METRICS)
def test_nan_and_inf_raise(metric):
    a, b = _data()
    a[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pairwise_distances(a, b, metric)
    b[0, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        pairwise_distances(b, b, metric)


def test_shape_and_type_validation():
    a, b = _data()
    with pytest.raises(ValueError, match="same number of columns"):
        pairwise_distances(a, b[:, :5])
    with pytest.raises(ValueError, match="2-D"):
        pairwise_distances(a[0], b)
    with pytest.raises(ValueError, match="metric"):
        pairwise_distances(a, b, "manhattan")
    with pytest.raises(TypeError, match="numeric"):
        pairwise_distances(a.astype(complex), b)
    with pytest.raises(TypeError, match="numeric"):
        pairwise_distances(a > 0, b > 0)


def test_empty_inputs():
    a, b = _data()
    assert pairwise_distances(a[:0], b, "cosine").shape == (0, 9)
    assert pairwise_distances(a, b[:0], "correlation").shape == (7, 0)
    idx, dist = nearest(a[:0], b)
    assert idx.shape == dist.shape == (0,)
    with pytest.raises(ValueError, match="database is empty"):
        nearest(a, b[:0])


@pytest.mark.parametrize("metric", METRICS)
def test_nearest_matches_brute_force(metric):
    a, b = _data(n=10, m=15, seed=9)
    idx, dist = nearest(a, b, metric)
    full = cdist(a, b, metric)
    np.testing.assert_array_equal(idx, full.argmin(axis=1))
    np.testing.assert_allclose(dist, full.min(axis=1), atol=1e-12)
    i0, d0 = nearest(a[3], b, metric)
    assert isinstance(i0, int) and isinstance(d0, float)
    assert i0 == idx[3] and d0 == pytest.approx(dist[3])


def test_nearest_finds_exact_copy_and_breaks_ties_low():
    _, b = _data(m=12, seed=10)
    b = np.vstack([b, b[4]])  # duplicate of row 4 at index 12
    idx, dist = nearest(b[[4, 7]], b)
    np.testing.assert_array_equal(idx, [4, 7])
    np.testing.assert_array_equal(dist, 0.0)
