"""Exact top-k FAB-MAP 2.0 with dynamic pruning (issue 12 part 3, ALGORITHMS.md section 19).

``top_k(method="pruned")`` and ``search_pruned`` must return exactly the exhaustive top k
(ids; scores with the exhaustive bits), on random and Zipf data, tiny maps, ties, empty
queries, after online adds, ``update_place`` and save/load; the normaliser and posterior
intervals must contain the exhaustive values, and the acceptance decision must be the
exhaustive one (falling back when the bounds straddle the threshold).
"""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

from fabplace.fabmap2 import FabMap2

from helpers import random_tree

SETTINGS = dict(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def numpy_scores(fm, z):
    """Brute-force twin of the index: every place's relative score from the dense models.

    score_i = default_i + sum over words of the delta the query gives a place with Lz = 1:
    d4 / d3 for an observed word (parent observed or not), d2 for an unobserved word whose
    parent is observed (Chow-Liu only), 0 otherwise (ALGORITHMS.md section 12).
    """
    d = fm.deltas_
    parent = fm._kernel_parent
    zp = z[parent]
    w = np.where(z == 1, np.where(zp == 1, d[:, 3], d[:, 2]), 0.0)
    if fm.model == "chow_liu":
        is_child = parent != np.arange(z.size)
        w = w + np.where((z == 0) & (zp == 1) & is_child, d[:, 1], 0.0)
    Lz = fm.place_models().astype(np.float64)
    return fm.defaults_ + Lz @ w


def reference_top_k(scores, k):
    order = np.lexsort((np.arange(scores.size), -scores))[:k]
    return order, scores[order]


def _map(seed, V, n, *, model="chow_liu", zipf=False, dup=False):
    rng = np.random.default_rng(seed)
    tree = random_tree(V, seed, lo=0.02, hi=0.6, correlated=True)
    if zipf:
        p = 1.0 / (np.arange(V) + 3.0)
        p = np.minimum(p * 0.1 * V / p.sum(), 0.9)
        Z = (rng.random((n, V)) < p).astype(np.uint8)
    else:
        Z = (rng.random((n, V)) < rng.uniform(0.03, 0.4)).astype(np.uint8)
    if dup and n >= 4:  # identical places: exact ties, broken by the lower id
        Z[n // 2:] = Z[: n - n // 2]
    fm = FabMap2(tree, p_obs_given_absent=0.005, model=model)
    if n:
        fm.add(Z)
    return fm, Z, rng


def _query(Z, rng, V):
    if Z.shape[0] and rng.random() < 0.8:
        z = Z[rng.integers(0, Z.shape[0])] & (rng.random(V) < 0.6)
    else:
        z = np.zeros(V, dtype=np.uint8)
    z = z | (rng.random(V) < 0.02)
    return z.astype(np.uint8)


def assert_same_top_k(fm, z, k):
    ids_e, sc_e = fm.top_k(z, k, method="exact")
    ids_p, sc_p = fm.top_k(z, k, method="pruned")
    np.testing.assert_array_equal(ids_p, ids_e)
    np.testing.assert_array_equal(sc_p, sc_e)  # the exhaustive bits
    ref_ids, ref_sc = reference_top_k(numpy_scores(fm, z), k)
    np.testing.assert_allclose(sc_p, ref_sc, rtol=0, atol=1e-9)
    # ids equal the brute force up to ties within rounding
    np.testing.assert_allclose(numpy_scores(fm, z)[ids_p], ref_sc, rtol=0, atol=1e-9)
    return ids_p


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), V=st.integers(2, 40), n=st.integers(0, 300),
       k=st.integers(0, 12), zipf=st.booleans(), dup=st.booleans(),
       model=st.sampled_from(["chow_liu", "naive_bayes"]))
def test_pruned_top_k_equals_exhaustive(seed, V, n, k, zipf, dup, model):
    fm, Z, rng = _map(seed, V, n, model=model, zipf=zipf, dup=dup)
    for _ in range(3):
        assert_same_top_k(fm, _query(Z, rng, V), k)
    assert_same_top_k(fm, np.zeros(V, dtype=np.uint8), k)  # the empty query


def test_ties_break_to_lower_id():
    fm, Z, rng = _map(3, 20, 40)
    fm.add(np.repeat(Z[:1], 30, axis=0))  # 30 copies of place 0: 31 exact ties
    z = Z[0].copy()
    ids = assert_same_top_k(fm, z, 12)
    assert list(ids[:12]) == [0] + list(range(40, 51))


@pytest.mark.parametrize("seed", [0, 1])
def test_zipf_map_prunes_and_matches(seed):
    V, n = 300, 20_000
    fm, Z, rng = _map(seed, V, n, zipf=True)
    scored = []
    for _ in range(8):
        z = _query(Z, rng, V)
        for k in (1, 10):
            res = fm.search_pruned(z, k)
            ids, sc, lse = fm.search(z, k)
            np.testing.assert_array_equal(res.places, ids)
            np.testing.assert_array_equal(res.scores, sc)
            lo, hi = res.log_normaliser
            assert lo <= lse <= hi
            st_ = res.stats
            assert st_["places_scored"] + st_["places_pruned"] == fm.n_places
            assert st_["postings_visited"] + st_["postings_skipped"] \
                == fm.query_stats(z)["postings_visited"]
            scored.append(st_["places_scored"])
    # pruning happens: most places are never scored
    assert np.median(scored) < n / 10


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400), k=st.integers(1, 5),
       zipf=st.booleans())
def test_posterior_interval_contains_exhaustive(seed, n, k, zipf):
    V = 30
    fm, Z, rng = _map(seed, V, n, zipf=zipf)
    for _ in range(3):
        z = _query(Z, rng, V)
        res = fm.search_pruned(z, k)
        ids, sc, lse = fm.search(z, k)
        # the exhaustive normaliser from every score and the new place, independently
        all_scores = np.concatenate([[fm.new_place_score(z[None])[0]], numpy_scores(fm, z)])
        np.testing.assert_allclose(lse, logsumexp(all_scores), rtol=1e-12, atol=1e-9)
        lo, hi = res.log_normaliser
        assert lo <= lse + 1e-9 and lse - 1e-9 <= hi
        p = float(np.exp(sc[0] - lse))
        assert res.posterior[0] <= p <= res.posterior[1]
        assert 0.0 <= res.posterior[0] <= res.posterior[1] <= 1.0
        assert res.accepted is None and not res.fell_back


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 300), t=st.floats(1e-6, 1.0))
def test_decision_equals_exhaustive(seed, n, t):
    V = 25
    fm, Z, rng = _map(seed, V, n, zipf=True)
    z = _query(Z, rng, V)
    ids, sc, lse = fm.search(z, 3)
    exhaustive = bool(np.exp(sc[0] - lse) >= t)
    res = fm.search_pruned(z, 3, threshold=t)
    assert res.accepted == exhaustive
    np.testing.assert_array_equal(res.places, ids)
    if not res.fell_back:  # decided by the bounds alone
        assert res.posterior[0] >= t or res.posterior[1] < t


def test_fallback_triggers_when_bounds_straddle():
    """A threshold equal to the exhaustive posterior lies inside any honest interval of
    non-zero width: the bounds cannot decide, the exhaustive search must."""
    V, n = 200, 5000
    fm, Z, rng = _map(7, V, n, zipf=True)
    n_fell = 0
    for _ in range(5):
        z = _query(Z, rng, V)
        res0 = fm.search_pruned(z, 1)
        ids, sc, lse = fm.search(z, 1)
        p = float(np.exp(sc[0] - lse))
        assert res0.posterior[0] < p <= res0.posterior[1]  # a real interval around p
        res = fm.search_pruned(z, 1, threshold=p)
        assert res.fell_back and res.stats["fell_back"]
        assert res.accepted is True  # p >= p, as the exhaustive rule says
        assert res.log_normaliser == (lse, lse)
        n_fell += 1
        # just above p: rejected, again only the exhaustive normaliser can tell
        t = float(np.nextafter(p, 2.0))
        if t <= 1.0:
            assert fm.search_pruned(z, 1, threshold=t).accepted is False
    assert n_fell == 5


def test_clear_decisions_do_not_fall_back():
    V, n = 200, 5000
    fm, Z, rng = _map(8, V, n, zipf=True)
    z = Z[17] | (rng.random(V) < 0.0).astype(np.uint8)  # an exact revisit
    res = fm.search_pruned(z, 1, threshold=1e-12)
    assert res.accepted is True and not res.fell_back


def test_online_adds_and_updates():
    V = 60
    fm, Z, rng = _map(11, V, 3000, zipf=True)
    for step in range(200):
        z = _query(Z, rng, V)
        assert_same_top_k(fm, z, 5)
        if step % 3 == 0:
            fm.add_trusted(fm.check_observation(z)[0])
        elif step % 3 == 1:
            fm.add(z)
        else:
            fm.update_place(int(rng.integers(0, fm.n_places)), z)
    for _ in range(20):
        assert_same_top_k(fm, _query(Z, rng, V), 7)


def test_save_load(tmp_path):
    V = 50
    fm, Z, rng = _map(12, V, 2000, zipf=True)
    for i in range(30):
        fm.update_place(i * 7, _query(Z, rng, V))
    path = fm.save(tmp_path / "map.npz")
    fm2 = FabMap2.load(path)
    for _ in range(20):
        z = _query(Z, rng, V)
        a = fm.search_pruned(z, 5)
        b = fm2.search_pruned(z, 5)
        np.testing.assert_array_equal(a.places, b.places)
        np.testing.assert_array_equal(a.scores, b.scores)
        assert_same_top_k(fm2, z, 5)


def test_empty_map():
    fm, _, _ = _map(1, 10, 0)
    z = np.zeros(10, dtype=np.uint8)
    z[3] = 1
    ids, sc = fm.top_k(z, 3, method="pruned")
    assert ids.size == 0 and sc.size == 0
    res = fm.search_pruned(z, 2, threshold=0.5)
    assert res.places.size == 0 and res.posterior == (0.0, 0.0) and res.accepted is False


@pytest.mark.parametrize("kwargs, match", [
    (dict(k=-1), "k must be"), (dict(k=1.5), "k must be"), (dict(k=True), "k must be"),
    (dict(k=2, method="fast"), "method must be"),
])
def test_top_k_validation(kwargs, match):
    fm, Z, _ = _map(2, 10, 20)
    with pytest.raises(ValueError, match=match):
        fm.top_k(Z[0], **kwargs)


@pytest.mark.parametrize("kwargs, match", [
    (dict(k=0), "k must be"), (dict(threshold=0.0), "threshold"),
    (dict(threshold=1.5), "threshold"), (dict(threshold="0.9"), "threshold"),
])
def test_search_pruned_validation(kwargs, match):
    fm, Z, _ = _map(2, 10, 20)
    with pytest.raises(ValueError, match=match):
        fm.search_pruned(Z[0], **kwargs)
    with pytest.raises(ValueError):
        fm.search_pruned(np.full(11, 1, dtype=np.uint8))  # wrong length
