"""Exact top-k FAB-MAP 2.0 with dynamic pruning (issue 12 part 3, ALGORITHMS.md section 19).

``top_k(method="pruned")`` and ``search_pruned`` must return exactly the exhaustive top k
(ids; scores with the exhaustive bits), on random and Zipf data, tiny maps, ties, empty
queries, after online adds, ``update_place`` and save/load, for any window size (places at
window edges, maps not a multiple of the window) and seeding budget; the normaliser and
posterior intervals must contain the exhaustive values, and the acceptance decision must be
the exhaustive one (falling back when the bounds straddle the threshold). The index keeps
what the windows rely on: posting lists sorted by place id (``update_place`` inserts in
order) and one-byte upper bounds of the defaults.
"""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

import fabplace.fabmap2 as fabmap2_module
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


def assert_normaliser_bounded(fm, z, k):
    """The pruned search's log-normaliser interval holds the exhaustive one; returns its result."""
    res = fm.search_pruned(z, k)
    _, _, lse = fm.search(z, k)
    lo, hi = res.log_normaliser
    assert lo <= lse + 1e-9 and lse - 1e-9 <= hi
    return res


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


# ----------------------------------------------------------------- windows and index layout
def lists_sorted(fm):
    """Every posting list strictly increasing in place id (numpy, list by list)."""
    ix = fm._index
    return all(np.all(np.diff(ix.pool[ix.start[q]: ix.start[q] + ix.count[q]]) > 0)
               for q in range(fm.n_words))


def codes_bound_defaults(fm):
    """The one-byte codes are upper bounds of the defaults (255: none)."""
    ix = fm._index
    n = fm.n_places
    code = ix.dcode[:n].astype(np.float64)
    ub = ix.dq_lo + code * ix.dq_step
    d = ix.defaults[:n]
    ok = (ix.dcode[:n] == 255) | (d <= ub + 1e-12 * (1.0 + np.abs(d)))
    return bool(np.all(ok))


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400), window=st.integers(1, 300),
       seed_budget=st.sampled_from([0, 1, 32, 10_000]), k=st.integers(1, 12),
       zipf=st.booleans(), dup=st.booleans())
def test_any_window_and_seed_budget(seed, n, window, seed_budget, k, zipf, dup):
    """Windows of any size (1 place, not dividing n, larger than the map) and any seeding."""
    V = 30
    fm, Z, rng = _map(seed, V, n, zipf=zipf, dup=dup)
    fm._index.prune_window = window
    fm._index.prune_seed = seed_budget
    for _ in range(3):
        z = _query(Z, rng, V)
        assert_same_top_k(fm, z, k)
        res = assert_normaliser_bounded(fm, z, k)
        assert res.stats["places_scored"] + res.stats["places_pruned"] == fm.n_places


@pytest.mark.parametrize("window", [64, 100, 1000])
def test_best_places_at_window_edges(window):
    """Revisits of the places on either side of each window boundary (the windows double
    from window // 32 up to window, so boundaries are computed the same way) and of the
    last place, on a map that is not a multiple of the window."""
    V, n = 80, 2 * window + 37
    fm, Z, rng = _map(5, V, n, zipf=True)
    ix = fm._index
    ix.prune_window = window
    edges, lo, size = [], 0, max(1, window // fabmap2_module._FIRST_WINDOW_DIV)
    while lo < n:
        edges += [lo - 1, lo]
        lo += size
        size = min(window, 2 * size)
    edges = sorted({i for i in edges + [n - 1] if 0 <= i < n})
    for i in edges:
        z = Z[i].copy()  # an exact revisit: place i (or an identical one) wins
        ids = assert_same_top_k(fm, z, 3)
        assert numpy_scores(fm, z)[ids[0]] == pytest.approx(numpy_scores(fm, z)[i], abs=1e-9)


def test_update_place_keeps_lists_sorted():
    V = 40
    fm, Z, rng = _map(21, V, 1500, zipf=True)
    assert lists_sorted(fm)
    for step in range(300):
        i = int(rng.integers(0, fm.n_places))
        fm.update_place(i, (rng.random(V) < 0.3).astype(np.uint8))
        if step % 50 == 0:
            fm.add_trusted(fm.check_observation(_query(Z, rng, V))[0])
    assert lists_sorted(fm)
    fm._index.prune_window = 97
    for _ in range(10):
        assert_same_top_k(fm, _query(Z, rng, V), 5)
    fm.compact()
    assert lists_sorted(fm)
    # the postings are exactly the binary models' (nothing lost or doubled by the insertion)
    Lz = fm.place_models()
    ix = fm._index
    for q in range(V):
        np.testing.assert_array_equal(ix.pool[ix.start[q]: ix.start[q] + ix.count[q]],
                                      np.flatnonzero(Lz[:, q]))


def test_update_place_grows_full_lists_in_order():
    """Insertions into full segments (which move within the pool) keep the order too."""
    V = 12
    fm, Z, rng = _map(22, V, 40)
    fm.compact()  # tight segments: the next insertions move them
    for i in rng.permutation(40)[:25]:
        fm.update_place(int(i), np.ones(V, dtype=np.uint8))
    assert lists_sorted(fm)
    ix = fm._index
    Lz = fm.place_models()
    for q in range(V):
        np.testing.assert_array_equal(ix.pool[ix.start[q]: ix.start[q] + ix.count[q]],
                                      np.flatnonzero(Lz[:, q]))
    for _ in range(5):
        assert_same_top_k(fm, _query(Z, rng, V), 4)


def test_default_codes_stay_upper_bounds(tmp_path):
    """After batch adds, online adds, updates (which raise defaults), rebuilds and a load."""
    V = 50
    fm, Z, rng = _map(23, V, 600, zipf=True)
    assert codes_bound_defaults(fm)
    fm._index._maybe_rebuild(force=True)  # sets the codes' scale from the defaults
    assert fm._index.dq_step > 0 and codes_bound_defaults(fm)
    assert np.count_nonzero(fm._index.dcode[: fm.n_places] == 255) == 0
    for step in range(400):
        z = _query(Z, rng, V)
        if step % 3 == 0:
            fm.add_trusted(fm.check_observation(np.zeros(V, dtype=np.uint8))[0])  # default 0
        elif step % 3 == 1:
            fm.add(z)
        else:
            fm.update_place(int(rng.integers(0, fm.n_places)), z)
    assert codes_bound_defaults(fm)
    for _ in range(10):
        assert_same_top_k(fm, _query(Z, rng, V), 6)
    back = FabMap2.load(fm.save(tmp_path / "m.npz"))
    assert codes_bound_defaults(back)
    for _ in range(5):
        z = _query(Z, rng, V)
        np.testing.assert_array_equal(back.top_k(z, 6, method="pruned")[0],
                                      fm.top_k(z, 6, method="exact")[0])


@settings(**SETTINGS)
@given(d=st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=50),
       lo=st.floats(-1e3, 1e3), step=st.floats(1e-3, 10.0))
def test_default_code_is_an_upper_bound(d, lo, step):
    d = np.asarray(d, dtype=np.float64)
    codes = fabmap2_module._default_codes(d, lo, step)
    one = np.array([fabmap2_module._default_code(float(x), lo, step) for x in d])
    np.testing.assert_array_equal(codes, one)  # the online path gives the same codes
    bounded = codes != 255
    assert np.all(d[bounded] <= lo + codes[bounded] * step + 1e-9 * (1 + np.abs(d[bounded])))
    # 255 only where 254 steps do not reach
    assert np.all(d[~bounded] > lo + 254 * step - 1e-9 * (1 + np.abs(d[~bounded])))


def test_dense_and_sparse_summation_orders():
    """The exhaustive path sums in another order on its dense branch (>= 4096 places and a
    query visiting >= n / 2 postings); the pruned scores have its bits either way."""
    V, n = 60, 5000
    # naive Bayes: a query visits only its own words' lists (no children terms)
    fm, Z, rng = _map(24, V, n, zipf=True, model="naive_bayes")
    ix = fm._index
    counts = ix.count[:V]
    common = int(np.argmax(counts))
    rare = np.argsort(counts)[:3]
    dense_q = np.zeros(V, dtype=np.uint8)
    dense_q[[common]] = 1
    sparse_q = np.zeros(V, dtype=np.uint8)
    sparse_q[rare] = 1
    assert fm.query_stats(dense_q)["postings_visited"] >= n // 2
    assert fm.query_stats(sparse_q)["postings_visited"] < n // 2
    for z in (dense_q, sparse_q, Z[7], Z[4999]):
        for window in (512, 4096, 1 << 20):
            ix.prune_window = window
            assert_same_top_k(fm, z, 10)


def test_pruning_skips_postings_and_places_on_a_large_zipf_map():
    """Pruning happens on a 40k-place map: postings skipped, few places scored exactly (how
    much that saves in time is measured by benchmarks/bench_fabmap2.py, not here)."""
    V, n = 300, 40_000
    fm, Z, rng = _map(25, V, n, zipf=True)
    visited, total, scored = [], [], []
    for _ in range(6):
        z = Z[int(rng.integers(0, n))] & (rng.random(V) < 0.6).astype(np.uint8)
        res = fm.search_pruned(z, 10)
        ids, sc, _ = fm.search(z, 10)
        np.testing.assert_array_equal(res.places, ids)
        np.testing.assert_array_equal(res.scores, sc)
        visited.append(res.stats["postings_visited"])
        total.append(res.stats["postings_visited"] + res.stats["postings_skipped"])
        scored.append(res.stats["places_scored"])
    assert np.median(np.asarray(visited) / np.asarray(total)) < 0.95
    assert np.median(scored) < n / 20


def test_places_above_the_coded_range_are_found():
    """Places added after the codes' scale was set, with defaults above its range (code 255,
    no coarse bound), must still be found: here the best place for its one-word query has
    the highest default of all, and a window of one place each makes the other new place's
    score the threshold before the best one is scanned."""
    V = 20
    rng = np.random.default_rng(26)
    tree = random_tree(V, 26, lo=0.02, hi=0.6, correlated=True)
    fm = FabMap2(tree, p_obs_given_absent=0.005, model="naive_bayes")
    fm.add((rng.random((300, V)) < 0.5).astype(np.uint8) | np.eye(V, dtype=np.uint8)[
        rng.integers(0, V, 300)])
    ix = fm._index
    ix._maybe_rebuild(force=True)  # the codes' scale: the defaults of these 300 places
    d1 = fm.deltas_[:, 0]
    word = int(np.argmax(d1))  # the word whose absence costs least
    other = int(np.argsort(d1)[-2])
    q_obs = np.zeros(V, dtype=np.uint8)
    q_obs[[word, other]] = 1
    p_obs = np.zeros(V, dtype=np.uint8)
    p_obs[word] = 1
    q = fm.add_trusted(fm.check_observation(q_obs)[0])  # two words
    p = fm.add_trusted(fm.check_observation(p_obs)[0])  # one word: the best default
    assert ix.dcode[q] == 255 and ix.dcode[p] == 255
    assert ix.defaults[q] > ix.dq_lo + 255 * ix.dq_step  # beyond what a code could bound
    ix.prune_window = 1
    ix.prune_seed = 0
    ids = assert_same_top_k(fm, p_obs, 1)
    assert ids[0] == p
    assert_same_top_k(fm, p_obs, 2)


@pytest.mark.parametrize("new_place", ["sampled", None])
def test_other_new_place_terms(new_place):
    """The normaliser bounds and the decision with the sampled new place (its one-query
    path gives _new_place's bits) and with none."""
    V = 30
    rng = np.random.default_rng(27)
    tree = random_tree(V, 27, lo=0.02, hi=0.6, correlated=True)
    fm = FabMap2(tree, p_obs_given_absent=0.005, new_place=new_place, n_samples=50,
                 random_state=0)
    Z = (rng.random((800, V)) < 0.2).astype(np.uint8)
    fm.add(Z)
    if new_place == "sampled":
        fm.add_training((rng.random((120, V)) < 0.2).astype(np.uint8))
    for _ in range(5):
        z = _query(Z, rng, V)
        ids, sc, lse = fm.search(z, 3)
        res = fm.search_pruned(z, 3)
        np.testing.assert_array_equal(res.places, ids)
        lo, hi = res.log_normaliser
        assert lo <= lse + 1e-9 and lse - 1e-9 <= hi
        t = float(np.exp(sc[0] - lse))
        assert fm.search_pruned(z, 3, threshold=t).accepted is True


# ----------------------------------------------------------------- membership bitmaps
def bitmaps_match_postings(fm, z=None):
    """Every list with a bitmap row: its bits are exactly its first ``_bm_synced`` postings
    (numpy unpacking), no more than it has; after a pruned query ``z``, all of them for the
    lists of z's observed words (each query list with a row is brought up to date)."""
    ix = fm._index
    n = fm.n_places
    for q in np.flatnonzero(ix._bm_slot >= 0):
        row = ix._bm[ix._bm_slot[q]]
        bits = np.unpackbits(row.view(np.uint8), bitorder="little")
        members = np.zeros(bits.size, dtype=np.uint8)
        synced = ix._bm_synced[q]
        members[ix.pool[ix.start[q]: ix.start[q] + synced]] = 1
        if synced > ix.count[q] or not np.array_equal(bits, members) or np.any(bits[n:]):
            return False
        if z is not None and z[q] and synced != ix.count[q]:
            return False
    return True


class _Constants:
    """Set the pruned top-k's module constants for a block (restored after)."""

    def __init__(self, **values):
        self.values = values

    def __enter__(self):
        self.old = {k: getattr(fabmap2_module, k) for k in self.values}
        for k, v in self.values.items():
            setattr(fabmap2_module, k, v)

    def __exit__(self, *exc):
        for k, v in self.old.items():
            setattr(fabmap2_module, k, v)


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400), window=st.integers(1, 300),
       k=st.integers(1, 10), zipf=st.booleans(), dup=st.booleans(),
       probe_cost=st.sampled_from([0.0, 4.0, 1e12]), cand_cost=st.sampled_from([0.0, 32.0, 1e6]),
       bitmap_div=st.sampled_from([1, 32, 10**9]), bitmaps=st.booleans(),
       neg_div=st.sampled_from([1, 16, 10**9]))
def test_bitmaps_and_split_costs_keep_top_k_exact(seed, n, window, k, zipf, dup, probe_cost,
                                                  cand_cost, bitmap_div, bitmaps, neg_div):
    """Whatever lists have bitmaps (none, the common ones, all), however cheap probing is
    (always, by cost, never), wherever the cost model puts the split and whether the
    negative lists tighten the candidates (never, with many candidates, always), the top k
    equals the exhaustive one and the bitmaps are exactly the postings."""
    V = 30
    fm, Z, rng = _map(seed, V, n, zipf=zipf, dup=dup)
    fm._index.prune_window = window
    fm._index.prune_bitmaps = bitmaps
    with _Constants(_PROBE_COST=probe_cost, _CAND_COST=cand_cost, _BITMAP_DIV=bitmap_div,
                    _NEG_DIV=neg_div):
        for _ in range(3):
            z = _query(Z, rng, V)
            assert_same_top_k(fm, z, k)
            res = assert_normaliser_bounded(fm, z, k)
            if not bitmaps:
                assert res.stats["bits_probed"] == 0
            assert bitmaps_match_postings(fm, z)


def test_bitmaps_are_probed_and_follow_the_map():
    """On a Zipf map the common lists get bitmaps and the candidates are probed in them;
    the bitmaps stay exactly the postings through online adds (the map outgrows the
    bitmaps' columns), batch adds, update_place (postings inserted mid-list: the bitmaps
    start again) and compaction, and every answer equals the exhaustive one."""
    V, n = 200, 20_000
    fm, Z, rng = _map(31, V, n, zipf=True)
    ix = fm._index
    ix.prune_window = 4096
    probed = 0
    for _ in range(5):
        z = Z[int(rng.integers(0, n))] & (rng.random(V) < 0.6).astype(np.uint8)
        ids, sc, _ = fm.search(z, 10)
        res = fm.search_pruned(z, 10)
        np.testing.assert_array_equal(res.places, ids)
        np.testing.assert_array_equal(res.scores, sc)
        probed += res.stats["bits_probed"]
        assert bitmaps_match_postings(fm, z)
    assert probed > 0 and np.count_nonzero(ix._bm_slot >= 0) > 0
    cols = ix._bm.shape[1]
    for step in range(1500):
        z = _query(Z, rng, V)
        if step % 4 == 0:
            fm.add(z)
        elif step % 4 == 3 and step % 100 == 3:
            fm.update_place(int(rng.integers(0, fm.n_places)), z)
        else:
            fm.add_trusted(fm.check_observation(z)[0])
        if step % 250 == 0:
            z = _query(Z, rng, V)
            assert_same_top_k(fm, z, 6)
            assert bitmaps_match_postings(fm, z)
    fm.add((rng.random((80_000, V)) < 0.05).astype(np.uint8))  # past the columns' room
    for _ in range(3):
        z = _query(Z, rng, V)
        assert_same_top_k(fm, z, 6)
        assert bitmaps_match_postings(fm, z)
    assert ix._bm.shape[1] > cols
    fm.compact()
    for _ in range(3):
        z = _query(Z, rng, V)
        assert_same_top_k(fm, z, 6)
        assert bitmaps_match_postings(fm, z)


@settings(**SETTINGS)
@given(w=st.lists(st.floats(1e-6, 50.0), min_size=1, max_size=300))
def test_float32_partial_sums_stay_upper_bounds(w):
    """The windows' float32 partial scores (increments rounded up to float32, summed in
    float32) plus the kernel's allowance for their rounding are >= the exact sum."""
    w = np.asarray(w, dtype=np.float64)
    m = w.size
    w32 = (w * (1.0 + 2.0 ** -22)).astype(np.float32)
    assert np.all(w32.astype(np.float64) >= w)
    acc = np.float32(0.0)
    for x in w32:
        acc = np.float32(acc + x)
    allowance = m * (w.sum() + 1.0) * 2.0 ** -23
    assert float(acc) + allowance >= math.fsum(w.tolist())


# ----------------------------------------------------------------- tighter normaliser bound
@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 400), k=st.integers(1, 8),
       window=st.integers(1, 300), zipf=st.booleans(), dup=st.booleans())
def test_pruned_upper_bound_bounds_the_skipped_mass(seed, n, k, window, zipf, dup):
    """The refined bound (every skipped place at min(theta, default + its positive
    increments), rounded up) is >= the skipped places' true mass (brute-force scores) and
    no looser than n_skipped * exp(theta)."""
    V = 30
    fm, Z, rng = _map(seed, V, n, zipf=zipf, dup=dup)
    ix = fm._index
    ix.prune_window = window
    for _ in range(3):
        z = _query(Z, rng, V)
        _, _, stats, (ex_lo, ex_hi), pruned = ix.pruned(z, k)
        n0, scored, theta, _ = pruned
        skipped = np.setdiff1d(np.arange(n), scored)
        assert skipped.size == stats["places_pruned"]
        tight = ix.pruned_upper_bound(z, pruned)
        if skipped.size == 0:
            assert tight == -np.inf
            continue
        true = logsumexp(numpy_scores(fm, z)[skipped])
        assert true <= tight + 1e-9
        assert tight <= np.log(skipped.size) + theta + 1e-9
        # the scored places' part is exact: the first pass's bounds contain the total
        total = logsumexp(numpy_scores(fm, z))
        assert ex_lo <= total + 1e-9 <= ex_hi + 2e-9
        assert total <= np.logaddexp(ex_lo, tight) + 1e-9


def test_refined_bounds_decide_where_the_first_ones_straddle():
    """Weak revisits at a 0.98 threshold on a Zipf map: where n_pruned * exp(theta) leaves
    the decision open, the refined bound decides some queries without exhaustive search;
    every decision equals the exhaustive one and every interval contains the exhaustive
    posterior."""
    V, n = 300, 40_000
    fm, Z, rng = _map(41, V, n, zipf=True)
    refined_only = 0
    for _ in range(40):
        z = (Z[int(rng.integers(0, n))] & (rng.random(V) < 0.4)).astype(np.uint8)
        res = fm.search_pruned(z, 3, threshold=0.98)
        ids, sc, lse = fm.search(z, 3)
        p = float(np.exp(sc[0] - lse))
        assert res.accepted == (p >= 0.98)
        np.testing.assert_array_equal(res.places, ids)
        assert res.posterior[0] <= p <= res.posterior[1]
        lo, hi = res.log_normaliser
        assert lo <= lse + 1e-9 and lse - 1e-9 <= hi
        if res.stats["refined"] and not res.fell_back:
            refined_only += 1
            first = fm.search_pruned(z, 3)  # no threshold: the first bounds only
            assert first.posterior[0] < 0.98 <= first.posterior[1]  # they could not decide
            assert hi <= first.log_normaliser[1]
    assert refined_only > 0


def test_negative_lists_tighten_many_word_queries():
    """Queries of many words on dense places (most of a window stays a candidate after the
    positive lists): the negative lists cut the places scored exactly, and the top k stays
    the exhaustive one with and without them."""
    V, n = 400, 3000
    rng = np.random.default_rng(42)
    tree = random_tree(V, 42, lo=0.02, hi=0.6, correlated=True)
    fm = FabMap2(tree, p_obs_given_absent=0.005)
    Z = (rng.random((n, V)) < 0.3).astype(np.uint8)
    fm.add(Z)
    scored = {}
    for neg_div in (10**9, 16):
        with _Constants(_NEG_DIV=neg_div):
            scored[neg_div] = []
            for q in range(6):
                z = (Z[q * 101] & (rng.random(V) < 0.6)).astype(np.uint8)
                assert_same_top_k(fm, z, 10)
                scored[neg_div].append(fm.search_pruned(z, 10).stats["places_scored"])
    assert np.median(scored[16]) < np.median(scored[10**9])


def test_pruning_memory_is_reported_and_bounded():
    """pruning_nbytes counts the bitmaps the first pruned query builds: at most one bit per
    place for each of the <= 32 lists holding >= n / 32 places (plus row and column slack of
    the doubling growth), beside the per-place bounds, codes and the window scratch."""
    V, n = 300, 5_000
    fm, Z, rng = _map(3, V, n, zipf=True)
    before = fm.pruning_nbytes
    assert before == fm._index.blockmax.nbytes + fm._index.dcode.nbytes + fm._index._accw.nbytes \
        + fm._index._candw.nbytes  # no bitmap yet
    common = int((Z.sum(axis=0) >= n / 32).sum())
    assert common > 0
    for _ in range(5):
        fm.search_pruned(_query(Z, rng, V), 10)
    bitmaps = fm.pruning_nbytes - (fm._index.blockmax.nbytes + fm._index.dcode.nbytes
                                   + fm._index._accw.nbytes + fm._index._candw.nbytes)
    assert 0 < bitmaps <= 2 * common * 2 * (n // 8 + 8)
    assert fm.pruning_nbytes > before
