"""Tests of global-descriptor matching and its fusion with FAB-MAP log-likelihoods."""
import numpy as np
import pytest

from fabplace.fusion import (
    SIMILARITIES,
    DescriptorMap,
    fuse_descriptor_similarity,
    similarity_matrix,
)
from fabplace.posterior import log_posterior


def _ll(n, m, seed):
    """FAB-MAP-like log-likelihood rows, column 0 = new place."""
    return np.random.default_rng(seed).normal(-300.0, 6.0, size=(n, m + 1))


def _expected_fused(ll_row, sim_row, w, spread="mad"):
    """l' = l + w * sd * z over the finite places, written out with plain numpy."""
    out = np.array(ll_row, dtype=np.float64)
    places = out[1:]
    ok = np.isfinite(places)
    if spread == "std":
        sd = places[ok].std() if ok.sum() else 0.0
    else:
        med = np.median(places[ok]) if ok.sum() else 0.0
        sd = 1.4826 * np.median(np.abs(places[ok] - med)) if ok.sum() else 0.0
    if not sd > 0:
        sd = 1.0
    s = np.asarray(sim_row, dtype=np.float64)[ok]
    z = np.zeros(ok.sum())
    if s.size >= 2 and s.std() > 0:
        z = (s - s.mean()) / s.std()
    places[ok] = places[ok] + w * sd * z
    return out


# ----------------------------------------------------------------------------- similarity
def test_similarity_matrix_brute_force():
    rng = np.random.default_rng(0)
    Q, P = rng.normal(size=(4, 9)), rng.normal(size=(6, 9))
    sad = similarity_matrix(Q, P)  # default: SAD over the pair's mean absolute value
    corr = similarity_matrix(Q, P, similarity="correlation")
    assert sad.shape == corr.shape == (4, 6)
    for i in range(4):
        for j in range(6):
            num = sum(abs(a - b) for a, b in zip(Q[i], P[j]))
            den = 0.5 * (sum(abs(a) for a in Q[i]) + sum(abs(b) for b in P[j]))
            assert sad[i, j] == pytest.approx(-num / den, rel=1e-12)
            assert -2.0 <= sad[i, j] <= 0.0
            assert corr[i, j] == pytest.approx(sum(a * b for a, b in zip(Q[i], P[j])) / 9,
                                               rel=1e-12)
    # a descriptor is most similar to itself under SAD
    assert np.all(similarity_matrix(P, P, similarity="sad").argmax(axis=1) == np.arange(6))
    np.testing.assert_array_equal(np.diag(similarity_matrix(P, P, similarity="sad")), 0.0)
    # a flat (all-zero) reference is as far as can be from everything, itself included
    flat = similarity_matrix(np.vstack([Q, np.zeros(9)]), np.vstack([P, np.zeros(9)]))
    np.testing.assert_array_equal(flat[:, -1], -2.0)
    assert np.all(flat[:-1, :-1] > -2.0)
    # (D,) query is one row
    np.testing.assert_array_equal(similarity_matrix(Q[2], P, similarity="sad"), sad[2:3])


def test_similarity_matrix_errors_and_empty():
    with pytest.raises(ValueError, match="lengths differ"):
        similarity_matrix(np.zeros((2, 3)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="similarity"):
        similarity_matrix(np.zeros(3), np.zeros((2, 3)), similarity="cosine")
    with pytest.raises(ValueError, match="NaN or inf"):
        similarity_matrix([1.0, np.nan], np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"\(n, D\)"):
        similarity_matrix(np.zeros((2, 2, 2)), np.zeros((2, 2)))
    for name in SIMILARITIES:
        assert similarity_matrix(np.ones(3), np.zeros((0, 3)), similarity=name).shape == (1, 0)


@pytest.mark.parametrize("name", SIMILARITIES)
def test_descriptor_map(name):
    rng = np.random.default_rng(1)
    D = rng.normal(size=(7, 5))
    dm = DescriptorMap(similarity=name)
    assert dm.n_places == 0
    assert dm.similarity(D[0]).shape == (0,)  # the first frame meets an empty map
    dm.add(D[0])
    dm.add(D[1:4])
    assert dm.n_places == 4 and dm.n_dims == 5
    np.testing.assert_array_equal(dm.matrix, D[:4])
    dm.add(D[4:])  # after .matrix was built
    assert dm.n_places == 7
    np.testing.assert_array_equal(dm.matrix, D)
    q = rng.normal(size=5)
    np.testing.assert_allclose(dm.similarity(q), similarity_matrix(q, D, similarity=name)[0],
                               rtol=1e-12)
    np.testing.assert_allclose(dm.similarity(q, n_places=3), dm.similarity(q)[:3], rtol=1e-12)
    # the map keeps copies
    D[0] = 99.0
    assert dm.matrix[0, 0] != 99.0
    with pytest.raises(ValueError, match="length"):
        dm.add(np.zeros(6))
    with pytest.raises(ValueError, match="length"):
        dm.add(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="lengths differ"):
        dm.similarity(np.zeros(4))
    assert dm.n_places == 7  # failed adds changed nothing


def test_descriptor_map_declared_length_and_bad_similarity():
    dm = DescriptorMap(3)
    assert dm.matrix.shape == (0, 3)
    with pytest.raises(ValueError, match="length"):
        dm.add(np.zeros(4))
    with pytest.raises(ValueError, match="similarity"):
        DescriptorMap(similarity="l2")


# ----------------------------------------------------------------------------- fusion
def test_weight_zero_is_plain_fabmap():
    ll = _ll(5, 8, seed=2)
    ll[1, 3] = -np.inf
    sim = np.random.default_rng(3).normal(size=(5, 8))
    out = fuse_descriptor_similarity(ll, sim, 0.0)
    np.testing.assert_array_equal(out, ll)
    out[0, 0] = 0.0
    assert ll[0, 0] != 0.0  # a copy, not the caller's array
    np.testing.assert_array_equal(fuse_descriptor_similarity(ll[2], sim[2], 0), ll[2])


@pytest.mark.parametrize("w", [0.1, 0.5, 1.0, 3.0])
@pytest.mark.parametrize("spread", ["std", "mad"])
def test_fused_minus_original_is_w_sd_z(w, spread):
    n, m = 6, 10
    ll = _ll(n, m, seed=4)
    ll[2, [1, 4]] = -np.inf  # places 0 and 3 not compared with
    ll[3, 1:] = -250.0       # flat FAB-MAP row: spread of 1 nat
    sim = np.random.default_rng(5).normal(size=(n, m))
    sim[4] = 0.25            # flat similarity: no descriptor evidence
    out = fuse_descriptor_similarity(ll, sim, w, spread=spread)
    assert out.shape == ll.shape
    for i in range(n):
        exp = _expected_fused(ll[i], sim[i], w, spread)
        np.testing.assert_allclose(out[i], exp, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(fuse_descriptor_similarity(ll[i], sim[i], w, spread=spread), out[i],
                                   rtol=1e-12)
    # the new place never moves; impossible places stay impossible
    np.testing.assert_array_equal(out[:, 0], ll[:, 0])
    assert np.all(out[2, [1, 4]] == -np.inf)
    np.testing.assert_array_equal(out[4], ll[4])
    # the change in units of the row's spread is w * z: mean 0, std w over the places
    row = ll[0, 1:]
    scale = row.std() if spread == "std" else 1.4826 * np.median(np.abs(row - np.median(row)))
    d = (out[0, 1:] - row) / scale
    assert d.mean() == pytest.approx(0.0, abs=1e-9)
    assert d.std() == pytest.approx(w, rel=1e-9)


def test_new_place_column_never_changes():
    rng = np.random.default_rng(6)
    for trial in range(20):
        m = int(rng.integers(1, 12))
        ll = rng.normal(-100, 10, size=(3, m + 1))
        sim = rng.normal(size=(3, m))
        w = float(rng.uniform(0, 5))
        out = fuse_descriptor_similarity(ll, sim, w)
        np.testing.assert_array_equal(out[:, 0], ll[:, 0])
    # no places at all: the row is the new place alone
    np.testing.assert_array_equal(fuse_descriptor_similarity([-7.0], np.zeros(0), 2.0), [-7.0])


def test_argmax_follows_descriptor_when_fabmap_is_flat():
    rng = np.random.default_rng(7)
    for trial in range(10):
        m = 12
        sim = rng.normal(size=m)
        ll = np.r_[-60.0, np.full(m, -50.0)]
        out = fuse_descriptor_similarity(ll, sim, 0.5)
        assert np.argmax(out[1:]) == np.argmax(sim)
        # ordering of the places is the descriptor's
        np.testing.assert_array_equal(np.argsort(out[1:]), np.argsort(sim))
        # 1 nat per standard deviation of similarity
        z = (sim - sim.mean()) / sim.std()
        np.testing.assert_allclose(out[1:] - ll[1:], 0.5 * z, rtol=1e-12, atol=1e-12)


def test_strong_descriptor_overrides_weak_fabmap_but_not_new_place():
    m = 8
    ll = np.r_[-100.0, np.linspace(-52.0, -50.0, m)]  # FAB-MAP prefers the last place a little
    sim = np.zeros(m)
    sim[2] = 1.0
    out = fuse_descriptor_similarity(ll, sim, 2.0)
    assert np.argmax(out) == 1 + 2
    # a query FAB-MAP finds unfamiliar (new place far ahead) stays unfamiliar
    ll2 = ll.copy()
    ll2[0] = 0.0
    out2 = fuse_descriptor_similarity(ll2, sim, 2.0)
    assert np.argmax(out2) == 0
    assert np.exp(log_posterior(out2))[0] > 0.98


def test_fusion_bad_inputs():
    ll = _ll(3, 5, seed=8)
    with pytest.raises(ValueError, match="does not fit"):
        fuse_descriptor_similarity(ll, np.zeros((3, 6)), 1.0)
    with pytest.raises(ValueError, match="does not fit"):
        fuse_descriptor_similarity(ll, np.zeros((2, 5)), 1.0)
    with pytest.raises(ValueError, match="does not fit"):
        fuse_descriptor_similarity(ll[0], np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="does not fit"):
        fuse_descriptor_similarity(ll[None], np.zeros((3, 5)), 1.0)
    for w in (-0.1, np.nan, np.inf):
        with pytest.raises(ValueError, match="weight"):
            fuse_descriptor_similarity(ll, np.zeros((3, 5)), w)
