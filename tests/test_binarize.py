"""Tests for fabplace.binarize (ALGORITHMS.md section 8)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.base import clone

from fabplace.binarize import DescriptorBinarizer, estimate_detector_model, repeatability
from fabplace.exceptions import FormatError, NotFittedError
from fabplace.io import save_npz


def _rng(seed=0):
    return np.random.default_rng(seed)


def _assert_one_hot(binz, bits):
    """Exactly one 1 in every kept dimension's block of bits, in every row."""
    assert bits.dtype == np.uint8 and bits.shape[1] == binz.n_bits_
    assert set(np.unique(bits).tolist()) <= {0, 1}
    for i in range(binz.kept_dims_.size):
        block = bits[:, binz.bit_offsets_[i]:binz.bit_offsets_[i + 1]]
        np.testing.assert_array_equal(block.sum(axis=1), 1)


def _ref_bins(edges, x):
    """Brute-force bin index: the number of edges <= x."""
    return (edges[None, :] <= x[:, None]).sum(axis=1)


# ------------------------------------------------------------------ one-hot structure
@pytest.mark.parametrize("n_bins", [2, 4, 7])
def test_one_hot_on_training_and_new_data(n_bins):
    rng = _rng(1)
    X = rng.normal(size=(300, 6)) * np.arange(1, 7)
    binz = DescriptorBinarizer(n_bins=n_bins).fit(X)
    assert binz.n_bins_ == n_bins
    np.testing.assert_array_equal(binz.n_bins_per_dim_, n_bins)
    assert binz.n_bits_ == 6 * n_bins
    _assert_one_hot(binz, binz.transform(X))
    # new data, far out of range, exactly on edges, at the training min/max
    new = np.vstack([rng.normal(size=(50, 6)) * 10, np.full((1, 6), -1e9), np.full((1, 6), 1e9),
                     X.min(axis=0, keepdims=True), X.max(axis=0, keepdims=True),
                     np.array([[binz.edges_[i][0] for i in range(6)]])])
    bits = binz.transform(new)
    _assert_one_hot(binz, bits)
    low, high = bits[50], bits[51]
    np.testing.assert_array_equal(low[binz.bit_bins_ == 0], 1)  # below range -> first bin
    np.testing.assert_array_equal(high[binz.bit_bins_ == n_bins - 1], 1)  # above -> last bin
    on_edge = bits[-1]
    np.testing.assert_array_equal(on_edge[binz.bit_bins_ == 1], 1)  # x == edge -> upper bin


def test_bit_bookkeeping_matches_transform():
    rng = _rng(2)
    X = rng.random((200, 5))
    binz = DescriptorBinarizer(n_bins=4).fit(X)
    bits = binz.transform(X)
    for j in range(binz.n_bits_):
        d, b = binz.bit_dims_[j], binz.bit_bins_[j]
        i = int(np.searchsorted(binz.kept_dims_, d))
        ref = _ref_bins(binz.edges_[i], X[:, d]) == b
        np.testing.assert_array_equal(bits[:, j].astype(bool), ref)
    names = binz.get_feature_names_out()
    assert names.shape == (binz.n_bits_,) and names[0] == "x0_bin0" and names[-1] == "x4_bin3"


@pytest.mark.parametrize("n,k", [(1000, 4), (1000, 8), (37, 4), (401, 3)])
def test_training_bin_frequencies_equal(n, k):
    # Rank-based edges on distinct values: bin j holds round(n(j+1)/k) - round(nj/k) rows,
    # i.e. n/k within one row.
    X = _rng(3).random((n, 4))
    binz = DescriptorBinarizer(n_bins=k, max_bins_per_sqrt_n=False).fit(X)
    counts = binz.transform(X).sum(axis=0)
    assert np.all(np.abs(counts - n / k) <= 1.0), counts


def test_held_out_bin_frequencies_near_one_over_k():
    # Edge quantiles estimated from n_train = 1000 rows: bin mass has sd ~ sqrt(p(1-p)/1000)
    # ~ 0.014; test sample of 20000 adds ~0.003. Tolerance 0.07 ~ 5 sd.
    rng = _rng(4)
    Xtr, Xte = rng.gamma(2.0, size=(1000, 8)), rng.gamma(2.0, size=(20000, 8))
    binz = DescriptorBinarizer(n_bins=4).fit(Xtr)
    freq = binz.transform(Xte).mean(axis=0)
    assert np.all(np.abs(freq - 0.25) < 0.07), freq


def test_sqrt_cap():
    X = _rng(5).random((9, 2))
    assert DescriptorBinarizer(n_bins=8).fit(X).n_bins_ == 3
    capped_off = DescriptorBinarizer(n_bins=8, max_bins_per_sqrt_n=False).fit(X)
    assert capped_off.n_bins_ == 8
    _assert_one_hot(capped_off, capped_off.transform(X))
    assert np.all(capped_off.transform(X).sum(axis=0) >= 1)  # no dead bits
    # never below 2 bins, even for n = 2 or 3
    assert DescriptorBinarizer(n_bins=4).fit(X[:3]).n_bins_ == 2


# ------------------------------------------------------------------ monotone, deterministic
def test_mapping_is_monotone_and_matches_bruteforce():
    rng = _rng(6)
    X = rng.standard_t(3, size=(500, 3))
    binz = DescriptorBinarizer(n_bins=5).fit(X)
    grid = np.linspace(X.min() - 5, X.max() + 5, 4001)
    grid = np.concatenate([grid, np.concatenate(binz.edges_)])
    grid.sort()
    bits = binz.transform(np.repeat(grid[:, None], 3, axis=1))
    for i in range(3):
        block = bits[:, binz.bit_offsets_[i]:binz.bit_offsets_[i + 1]]
        b = block.argmax(axis=1)
        assert np.all(np.diff(b) >= 0)
        np.testing.assert_array_equal(b, _ref_bins(binz.edges_[i], grid))
        assert b[0] == 0 and b[-1] == binz.n_bins_per_dim_[i] - 1


def test_deterministic_and_order_invariant():
    rng = _rng(7)
    X = rng.random((300, 10))
    X_copy = X.copy()
    a = DescriptorBinarizer().fit(X)
    b = DescriptorBinarizer().fit(X)
    c = DescriptorBinarizer().fit(X[rng.permutation(300)])  # edges depend on values only
    np.testing.assert_array_equal(X, X_copy)  # fit does not modify its input
    for other in (b, c):
        for ea, eb in zip(a.edges_, other.edges_):
            np.testing.assert_array_equal(ea, eb)
        np.testing.assert_array_equal(a.transform(X), other.transform(X))
    np.testing.assert_array_equal(a.fit_transform(X), b.transform(X))
    np.testing.assert_array_equal(a.transform(X), a.transform(X))


def test_clone_and_params():
    binz = DescriptorBinarizer(mode="median", n_bins=6)
    cl = clone(binz)
    assert cl.get_params() == {"mode": "median", "n_bins": 6, "max_bins_per_sqrt_n": True,
                               "drop_constant": True}
    assert not hasattr(cl, "edges_")


# ------------------------------------------------------------------ constant / zero-inflated
def test_constant_dimension_dropped():
    rng = _rng(8)
    X = rng.random((100, 4))
    X[:, 1] = 3.5
    # float noise only (one ulp apart): counts as constant
    X[:, 3] = np.where(rng.integers(0, 2, 100) == 1, np.nextafter(0.25, 1.0), 0.25)
    assert np.ptp(X[:, 3]) > 0
    binz = DescriptorBinarizer().fit(X)
    np.testing.assert_array_equal(binz.kept_dims_, [0, 2])
    assert set(binz.bit_dims_.tolist()) == {0, 2} and binz.n_bits_ == 8
    _assert_one_hot(binz, binz.transform(X))
    keep = DescriptorBinarizer(drop_constant=False).fit(X)
    np.testing.assert_array_equal(keep.kept_dims_, [0, 1, 2, 3])
    np.testing.assert_array_equal(keep.n_bins_per_dim_, [4, 1, 4, 1])
    bits = keep.transform(X)
    _assert_one_hot(keep, bits)
    np.testing.assert_array_equal(bits[:, keep.bit_dims_ == 1], 1)  # always-on bit
    # median mode drops it too
    np.testing.assert_array_equal(DescriptorBinarizer(mode="median").fit(X).kept_dims_, [0, 2])


def test_all_constant_gives_no_bits():
    X = np.ones((10, 3))
    binz = DescriptorBinarizer().fit(X)
    assert binz.n_bits_ == 0 and binz.kept_dims_.size == 0
    assert binz.transform(X).shape == (10, 0)


def test_zero_inflated_merges_edges():
    rng = _rng(9)
    n = 1000
    X = rng.exponential(size=(n, 3))
    X[rng.random((n, 3)) < 0.7] = 0.0
    X[:, 2] = np.where(rng.random(n) < 0.9, 0.0, rng.exponential(size=n))  # 90 % zeros
    binz = DescriptorBinarizer(n_bins=4).fit(X)
    # 70 % zeros: the 1/4 and 2/4 quantiles are 0 (the minimum) -> one edge left, 2 bins;
    # 90 % zeros: every quantile is 0 -> fallback split "zero" vs "above zero"
    np.testing.assert_array_equal(binz.n_bins_per_dim_, [2, 2, 2])
    assert binz.edges_[2][0] > 0 and binz.edges_[2][0] == X[X[:, 2] > 0, 2].min()
    bits = binz.transform(X)
    _assert_one_hot(binz, bits)
    assert np.all(bits.sum(axis=0) >= 1)  # no dead bins
    zero_bits = bits[X[:, 0] == 0][:, binz.bit_dims_ == 0]
    np.testing.assert_array_equal(zero_bits[:, 0], 1)  # all zeros share the lowest bin
    _assert_one_hot(binz, binz.transform(rng.normal(size=(50, 3))))
    # with more bins, 70 % zeros leaves the 3/4..7/8 quantiles: fewer than K but more than 2
    k8 = DescriptorBinarizer(n_bins=8).fit(X)
    assert 2 < k8.n_bins_per_dim_[0] < 8
    _assert_one_hot(k8, k8.transform(X))


# ------------------------------------------------------------------ other modes
def test_median_mode_half():
    rng = _rng(10)
    for n in (200, 201):
        X = rng.normal(size=(n, 5))
        binz = DescriptorBinarizer(mode="median").fit(X)
        assert binz.n_bits_ == 5 and binz.n_bins_ == 2
        np.testing.assert_array_equal(binz.bit_bins_, 1)
        p = binz.transform(X).mean(axis=0)
        assert np.all(np.abs(p - 0.5) <= 1.0 / n), p
        np.testing.assert_array_equal(binz.transform(X), X > np.median(X, axis=0))


def test_nonzero_mode_degenerate_on_histograms():
    # Why nonzero is not the default: a normalised histogram is > 0 almost everywhere, so
    # the bits are almost all ones (no information); quantile_onehot fires 1/K of them.
    rng = _rng(11)
    counts = rng.poisson(20.0, size=(300, 24)).astype(float)
    H = counts / counts.sum(axis=1, keepdims=True)
    nz = DescriptorBinarizer(mode="nonzero").fit(H)
    assert nz.n_bits_ == 24
    bits = nz.transform(H)
    assert bits.mean() > 0.99
    np.testing.assert_array_equal(bits, H > 0)
    onehot = DescriptorBinarizer().fit(H)
    assert abs(onehot.transform(H).mean() - 0.25) < 0.01
    # nonzero keeps even a constant dimension (literal mode, fit only records D)
    H2 = H.copy()
    H2[:, 0] = 0.0
    assert DescriptorBinarizer(mode="nonzero").fit(H2).n_bits_ == 24


# ------------------------------------------------------------------ state
@pytest.mark.parametrize("mode", ["quantile_onehot", "median", "nonzero"])
def test_state_round_trip(mode, tmp_path):
    rng = _rng(12)
    X = rng.exponential(size=(150, 7))
    X[rng.random(X.shape) < 0.6] = 0
    X[:, 4] = 1.0
    binz = DescriptorBinarizer(mode=mode, n_bins=5, drop_constant=(mode != "median")).fit(X)
    new = rng.exponential(size=(40, 7)) - 0.1
    ref = binz.transform(new)
    state = binz.get_state(prefix="g_")
    assert all(isinstance(v, np.ndarray) and v.dtype.kind in "iuf" for v in state.values())
    rebuilt = DescriptorBinarizer.from_state(binz.get_params(), state, prefix="g_")
    path = binz.save(tmp_path / "b")
    assert path.suffix == ".npz"
    loaded = DescriptorBinarizer.load(path)
    for other in (rebuilt, loaded):
        assert other.get_params() == binz.get_params()
        np.testing.assert_array_equal(other.transform(new), ref)
        for name in ("kept_dims_", "bit_dims_", "bit_bins_", "bit_offsets_", "n_bins_per_dim_"):
            np.testing.assert_array_equal(getattr(other, name), getattr(binz, name))
        assert (other.n_bits_, other.n_bins_, other.n_features_in_, other.n_samples_) == \
            (binz.n_bits_, binz.n_bins_, binz.n_features_in_, binz.n_samples_)


def test_state_errors(tmp_path):
    X = _rng(13).random((50, 3))
    binz = DescriptorBinarizer().fit(X)
    params, state = binz.get_params(), binz.get_state()
    with pytest.raises(FormatError, match="lacks"):
        DescriptorBinarizer.from_state(params, {k: v for k, v in state.items() if k != "edges"})
    bad = dict(state, edges=state["edges"][::-1].copy())
    with pytest.raises(FormatError, match="increasing"):
        DescriptorBinarizer.from_state(params, bad)
    bad = dict(state, kept_dims=np.array([0, 1, 5]))
    with pytest.raises(FormatError, match="kept_dims"):
        DescriptorBinarizer.from_state(params, bad)
    with pytest.raises(FormatError, match="parameters"):
        DescriptorBinarizer.from_state({**params, "mode": "thermometer"}, state)
    with pytest.raises(FormatError, match="holds a 'other'"):
        save_npz(tmp_path / "o.npz", "other", {"a": np.zeros(1)}, format_version=1)
        DescriptorBinarizer.load(tmp_path / "o.npz")
    save_npz(tmp_path / "bad.npz", "descriptor_binarizer", bad, format_version=1, params=params)
    with pytest.raises(FormatError, match="bad.npz"):
        DescriptorBinarizer.load(tmp_path / "bad.npz")


# ------------------------------------------------------------------ validation
def test_bad_inputs():
    rng = _rng(14)
    X = rng.random((30, 24))
    binz = DescriptorBinarizer()
    with pytest.raises(NotFittedError, match="not fitted"):
        binz.transform(X)
    with pytest.raises(NotFittedError):
        binz.get_state()
    binz.fit(X)
    with pytest.raises(ValueError, match="fitted on 24 dimensions, got 20"):
        binz.transform(X[:, :20])
    for bad in (np.nan, np.inf, -np.inf):
        Xb = X.copy()
        Xb[3, 5] = bad
        with pytest.raises(ValueError, match="NaN or inf"):
            DescriptorBinarizer().fit(Xb)
        with pytest.raises(ValueError, match="NaN or inf"):
            binz.transform(Xb)
    with pytest.raises(ValueError, match="at least 2 training rows"):
        DescriptorBinarizer().fit(X[:1])
    with pytest.raises(ValueError, match="2-D"):
        binz.transform(X[0])
    with pytest.raises(TypeError, match="dtype"):
        DescriptorBinarizer().fit(X.astype(complex))
    with pytest.raises(TypeError, match="dtype"):
        DescriptorBinarizer().fit(np.array([["a", "b"], ["c", "d"]]))
    with pytest.raises(ValueError, match="mode"):
        DescriptorBinarizer(mode="thermometer").fit(X)
    with pytest.raises(ValueError, match="n_bins"):
        DescriptorBinarizer(n_bins=1).fit(X)
    for nb in (2.5, True):
        with pytest.raises(TypeError, match="n_bins"):
            DescriptorBinarizer(n_bins=nb).fit(X)
    with pytest.raises(TypeError, match="drop_constant"):
        DescriptorBinarizer(drop_constant="yes").fit(X)
    # empty transforms are defined
    assert binz.transform(np.empty((0, 24))).shape == (0, binz.n_bits_)
    assert DescriptorBinarizer().fit(np.empty((5, 0))).transform(np.empty((2, 0))).shape == (2, 0)


# ------------------------------------------------------------------ detector model
def _bruteforce_repeatability(a, b):
    vals = [sum(x and y for x, y in zip(ra, rb)) / sum(ra) for ra, rb in zip(a, b) if sum(ra)]
    return float(np.mean(vals)) if vals else float("nan")


def test_repeatability_bruteforce_and_known_answers():
    rng = _rng(15)
    a = (rng.random((40, 30)) < 0.2).astype(np.uint8)
    b = (rng.random((40, 30)) < 0.3).astype(np.uint8)
    a[0] = 0  # an empty row is skipped
    assert repeatability(a, b) == pytest.approx(_bruteforce_repeatability(a.tolist(), b.tolist()))
    assert repeatability(a, a) == 1.0
    assert repeatability(a, 1 - a) == 0.0
    assert math.isnan(repeatability(np.zeros((3, 4)), np.ones((3, 4))))
    assert math.isnan(repeatability(np.zeros((0, 4)), np.zeros((0, 4))))
    with pytest.raises(ValueError, match="same shape"):
        repeatability(a, b[:, :5])
    with pytest.raises(ValueError, match="0 and 1"):
        repeatability(a * 2, b)


def test_estimate_detector_model_one_hot():
    # Consecutive frames: each dimension keeps its bin with probability ~0.8, else moves.
    rng = _rng(16)
    n, D, K = 400, 20, 4
    Xa = rng.random((n, D))
    binz = DescriptorBinarizer(n_bins=K).fit(Xa)
    moved = rng.random((n, D)) < 0.2
    Xb = np.where(moved, rng.random((n, D)), Xa)
    a, b = binz.transform(Xa), binz.transform(Xb)
    r = repeatability(a, b)
    pe, pa = estimate_detector_model(a, b)
    # one-hot: |a| = |b| = D per row, so repeatability is symmetric and the false rate is
    # exactly (1 - r) / (K - 1)
    assert pe == pytest.approx(r)
    assert pa == pytest.approx((1 - r) / (K - 1))
    assert 0.8 < r < 0.9  # 0.8 kept + 0.2 * 1/4 landing in the same bin again = 0.85
    pe2, pa2 = estimate_detector_model(a, a)
    assert (pe2, pa2) == (0.95, 0.001)  # clipped
    pe3, pa3 = estimate_detector_model(a, 1 - a, clip_exists=(0.1, 0.9), clip_absent=(0.0, 1.0))
    assert (pe3, pa3) == (0.1, 1.0)
    with pytest.raises(ValueError, match="clip_exists"):
        estimate_detector_model(a, b, clip_exists=(0.9, 0.5))

