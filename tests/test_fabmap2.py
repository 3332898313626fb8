"""FAB-MAP 2.0 (inverted index) against exact FAB-MAP 1.0, brute-force references and openFABMAP."""
import numpy as np
import pytest
from scipy.special import logsumexp

from fabplace._kernels.inverted import _accumulate, _accumulate_jit, _query_terms, _query_terms_jit
from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import NotFittedError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2, _InvertedIndex
from fabplace.posterior import posterior
import helpers
from helpers import OPENFABMAP_FIXTURE as FIXTURE
from helpers import random_tree

MODELS = ["chow_liu", "naive_bayes"]


def random_obs(n, V, rng, density=0.2):
    """:func:`helpers.random_obs` with this file's sparser default (inverted-index maps)."""
    return helpers.random_obs(n, V, rng, density)


def reference_scores(fm, Lz, Z):
    """Plain numpy section-12 scores from a dense Lz matrix (n_places, V)."""
    d1, d2, d3, d4 = fm.deltas_.T
    par = fm.tree.parent_
    out = np.empty((Z.shape[0], Lz.shape[0]))
    for k, z in enumerate(Z.astype(bool)):
        zp = z[np.where(par >= 0, par, np.arange(z.size))]
        w = d1 + np.where(z, np.where(zp, d4, d3), 0.0)
        if fm.model == "chow_liu":
            w = w + np.where(~z & zp & (par >= 0), d2, 0.0)
        out[k] = Lz.astype(float) @ w
    return out


def expected_visits(fm, Lz, z):
    """Postings a query must visit: observed words plus their unobserved tree children."""
    z = z.astype(bool)
    post = Lz.sum(axis=0)
    n = post[z].sum()
    if fm.model == "chow_liu":
        par = fm.tree.parent_
        kids = (par >= 0) & ~z
        kids[kids] = z[par[kids]]
        n += post[kids].sum()
    return int(n)


# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("pzgne", [0.0, 0.005])
@pytest.mark.parametrize("V,n", [(15, 1), (60, 40), (200, 250)])
def test_scores_equal_fabmap1_minus_per_query_constant(model, pzgne, V, n):
    rng = np.random.default_rng(V + n)
    tree = random_tree(V, V)
    P, Q = random_obs(n, V, rng), random_obs(7, V, rng)
    Q[0] = P[0]
    f1 = FabMap(tree, p_obs_given_absent=pzgne, model=model)
    f2 = FabMap2(tree, p_obs_given_absent=pzgne, model=model)
    f1.add(P)
    f2.add(P)
    ll, s = f1.log_likelihood(Q), f2.scores(Q)
    offset = ll - s
    # a per-query constant, and it is the score of a place that saw nothing
    np.testing.assert_allclose(offset, offset[:, :1] + 0 * offset, rtol=0, atol=1e-9)
    np.testing.assert_allclose(offset[:, 0], f2.baseline(Q), rtol=0, atol=1e-9)
    np.testing.assert_allclose(s, reference_scores(f2, P, Q), rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_empty_query_gives_defaults(model):
    rng = np.random.default_rng(1)
    V = 40
    tree = random_tree(V, 3)
    P = random_obs(30, V, rng)
    f2 = FabMap2(tree, model=model)
    f2.add(P)
    z = np.zeros(V, dtype=np.uint8)
    np.testing.assert_array_equal(f2.scores(z)[0], f2.defaults_)
    np.testing.assert_allclose(f2.defaults_, P @ f2.deltas_[:, 0], rtol=0, atol=1e-12)
    assert f2.query_stats(z) == {"postings_visited": 0, "places_touched": 0}
    assert np.all(f2.deltas_[:, 0] < 0)  # a place that has the word makes "not seen" less likely


@pytest.mark.parametrize("new_place", ["mean_field", "sampled", None])
@pytest.mark.parametrize("model", MODELS)
def test_posteriors_equal_fabmap1(new_place, model):
    rng = np.random.default_rng(5)
    V = 80
    tree = random_tree(V, 8)
    P, Q, T = random_obs(50, V, rng), random_obs(10, V, rng), random_obs(40, V, rng)
    Q[:3] = P[[4, 9, 30]]
    kw = dict(model=model, new_place=new_place, n_samples=25, random_state=3)
    f1, f2 = FabMap(tree, **kw), FabMap2(tree, **kw)
    if new_place == "sampled":
        f1.add_training(T)
        f2.add_training(T)
        np.testing.assert_array_equal(f1.training_indices_, f2.training_indices_)
    f1.add(P)
    f2.add(P)
    c1, c2 = f1.compare(Q), f2.compare(Q)
    finite = np.isfinite(c1)
    np.testing.assert_array_equal(finite, np.isfinite(c2))
    base = np.broadcast_to(f2.baseline(Q)[:, None], c1.shape)
    np.testing.assert_allclose(c1[finite] - c2[finite], base[finite], rtol=0, atol=1e-9)
    np.testing.assert_allclose(posterior(c2, smoothing=0.99), posterior(c1, smoothing=0.99),
                               rtol=0, atol=1e-9)
    for k in range(3):
        m1, m2 = f1.localize(Q[k]), f2.localize(Q[k])
        np.testing.assert_allclose(m2.posterior, m1.posterior, rtol=0, atol=1e-9)
    # the sublinear normaliser includes the same new-place term
    np.testing.assert_allclose(f2.log_normaliser(Q), logsumexp(c2, axis=1), rtol=0, atol=1e-9)


@pytest.mark.parametrize("model", MODELS)
def test_top_k_equals_exhaustive(model):
    rng = np.random.default_rng(11)
    V = 30
    tree = random_tree(V, 2)
    f2 = FabMap2(tree, model=model)
    P = random_obs(1500, V, rng, density=0.1)  # > 1024 places: exercises the rebuilt order
    P[100] = P[7]  # ties break by index
    f2.add(P[:1200])
    f2.add(P[1200:])  # these sit in the "recent" list
    f2.update_place(5, random_obs(1, V, rng)[0])  # a changed default
    Q = random_obs(12, V, rng, density=0.1)
    Q[0] = P[7]
    Q[1] = 0
    for z in Q:
        s = f2.scores(z)[0]
        best = np.lexsort((np.arange(s.size), -s))
        for k in (1, 5, 40, 2000):
            ids, sc = f2.top_k(z, k)
            np.testing.assert_array_equal(ids, best[:k])
            np.testing.assert_array_equal(sc, s[best[:k]])
    assert f2.top_k(Q[0], 0)[0].size == 0
    ids, sc, lse = f2.search(Q[0], 7)
    np.testing.assert_array_equal(ids, f2.top_k(Q[0], 7)[0])
    assert lse == pytest.approx(logsumexp(f2.compare(Q[0])), abs=1e-9)


def test_appending_after_queries_keeps_index_consistent():
    rng = np.random.default_rng(2)
    V = 50
    tree = random_tree(V, 4)
    f2 = FabMap2(tree, p_obs_given_absent=0.0)
    Lz = np.zeros((0, V), dtype=np.uint8)
    Q = random_obs(5, V, rng)
    for step in range(40):
        batch = random_obs(int(rng.integers(0, 30)), V, rng, density=0.3)
        f2.add(batch)
        Lz = np.vstack([Lz, batch])
        if Lz.shape[0] and step % 3 == 0:
            i = int(rng.integers(Lz.shape[0]))
            z = random_obs(1, V, rng)[0]
            f2.update_place(i, z)
            Lz[i] |= z
        np.testing.assert_allclose(f2.scores(Q), reference_scores(f2, Lz, Q), rtol=0, atol=1e-9)
        np.testing.assert_allclose(f2.defaults_, Lz @ f2.deltas_[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(f2.location_models_binary(), Lz)
    before = f2.compare(Q)
    f2.compact()
    assert f2.postings_nbytes - f2._index.start.nbytes * 3 <= 4 * (1.25 * Lz.sum() + 4 * V)
    np.testing.assert_array_equal(f2.compare(Q), before)
    assert f2.postings_nnz == int(Lz.sum())
    # same answers as a map built in one go from the final binary models
    fresh = FabMap2(tree, p_obs_given_absent=0.0)
    fresh.add(Lz)
    np.testing.assert_allclose(f2.compare(Q), fresh.compare(Q), rtol=0, atol=1e-9)
    np.testing.assert_allclose(f2.log_normaliser(Q), logsumexp(fresh.compare(Q), axis=1),
                               rtol=0, atol=1e-9)


def test_update_place_is_or_of_observations():
    rng = np.random.default_rng(9)
    V = 25
    tree = random_tree(V, 6)
    f2 = FabMap2(tree)
    a, b = random_obs(2, V, rng)
    f2.add(a)
    f2.update_place(0, b)
    f2.update_place(0, b)  # idempotent
    np.testing.assert_array_equal(f2.place_words(0), np.flatnonzero(a | b))
    assert f2.place_frames_ == [[0, 1, 2]]


def _synthetic_index(V, d1, d3, rng, n, density):
    z0 = np.zeros(V)
    parent = np.arange(V, dtype=np.int64)  # all roots
    ix = _InvertedIndex(V, d1, z0.copy(), d3, d3.copy(), parent,
                        np.zeros(V + 1, dtype=np.int64), np.empty(0, dtype=np.int64))
    Lz = random_obs(n, V, rng, density)
    ix.add(Lz)
    return ix, Lz


def test_normaliser_equals_direct_logsumexp_in_hard_cases():
    rng = np.random.default_rng(4)
    V = 20
    # one huge touched score: word 0 carries +800 for the places that have it
    d1 = -rng.uniform(0.1, 3.0, V)
    d3 = rng.uniform(-2, 2, V)
    d3[0] = 800.0
    ix, Lz = _synthetic_index(V, d1, d3, rng, 300, 0.3)
    for z in [np.eye(V, dtype=np.uint8)[0], random_obs(1, V, rng)[0],
              np.zeros(V, dtype=np.uint8), np.ones(V, dtype=np.uint8)]:
        lse = ix.query(z, norm=True)[4]
        assert lse == pytest.approx(logsumexp(ix.dense(z)), abs=1e-9)
    # the touched places dominate the sum of defaults (r -> 1): explicit summation path
    d1 = np.full(V, -1.0)
    d1[0] = -1e-9  # place 0 has only word 0: default ~ 0, everybody else ~ -30
    d3 = np.zeros(V)
    ix, _ = _synthetic_index(V, d1, d3, rng, 200, 0.0)
    ix2 = _InvertedIndex(V, d1, np.zeros(V), d3, d3.copy(), np.arange(V, dtype=np.int64),
                         np.zeros(V + 1, dtype=np.int64), np.empty(0, dtype=np.int64))
    rows = np.zeros((200, V), dtype=np.uint8)
    rows[0, 0] = 1
    rows[1:, 1:] = 1
    ix2.add(rows)
    z = np.eye(V, dtype=np.uint8)[0]
    lse = ix2.query(z, norm=True)[4]
    assert ix2.n_fallbacks == 1
    assert lse == pytest.approx(logsumexp(ix2.dense(z)), abs=1e-12)
    untouched = logsumexp(ix2.defaults[1:200])
    # the dropped cancellation would lose the ~e-19 mass of the other places entirely
    assert np.logaddexp(ix2.defaults[0], untouched) - ix2.defaults[0] > 0
    assert ix.n == 200


def test_incremental_sum_of_defaults_after_many_updates():
    rng = np.random.default_rng(6)
    V = 40
    f2 = FabMap2(random_tree(V, 7))
    for _ in range(200):
        f2.add(random_obs(int(rng.integers(1, 20)), V, rng, 0.05))
        i = int(rng.integers(f2.n_places))
        f2.update_place(i, random_obs(1, V, rng, 0.1)[0])
    assert f2._index.log_sum_defaults() == pytest.approx(logsumexp(f2.defaults_), abs=1e-10)


@pytest.mark.parametrize("model", MODELS)
def test_numba_kernel_equals_python_and_numpy_reference(model):
    rng = np.random.default_rng(13)
    V = 70
    f2 = FabMap2(random_tree(V, 12), model=model)
    P = random_obs(90, V, rng)
    f2.add(P)
    ix = f2._index
    for z in random_obs(6, V, rng):
        words = np.flatnonzero(z)
        res = []
        for terms, fn in ((_query_terms_jit, _accumulate_jit), (_query_terms, _accumulate)):
            acc, mark = np.zeros(ix.n), np.zeros(ix.n, dtype=np.uint8)
            touched = np.zeros(ix.n, dtype=np.int32)
            qs, ws = np.empty(words.size + V, np.int64), np.empty(words.size + V)
            m = terms(words, z, ix.kparent, ix.child_indptr, ix.child_indices,
                      ix.d2, ix.d3, ix.d4, qs, ws)
            n_t, visited = fn(qs, ws, m, ix.start, ix.count, ix.pool, acc, mark, touched)
            ids = touched[:n_t]
            assert mark.sum() == n_t and np.array_equal(np.sort(ids), np.flatnonzero(mark))
            dense = ix.defaults[: ix.n].copy()
            dense[ids] += acc[ids]
            res.append((dense, visited))
        np.testing.assert_allclose(res[0][0], res[1][0], rtol=0, atol=1e-12)
        assert res[0][1] == res[1][1] == expected_visits(f2, P, z)
        np.testing.assert_allclose(res[0][0], reference_scores(f2, P, z[None])[0], rtol=0,
                                   atol=1e-9)


def test_cost_grows_with_positive_words_not_places():
    rng = np.random.default_rng(21)
    V = 400
    f2 = FabMap2(random_tree(V, 5), model="chow_liu")
    P = np.zeros((3000, V), dtype=np.uint8)
    P[:, :40] = rng.random((3000, 40)) < 0.05  # words 40.. are never in any place
    f2.add(P)
    visits = []
    for m in (0, 1, 5, 20, 40):
        z = np.zeros(V, dtype=np.uint8)
        z[:m] = 1
        st = f2.query_stats(z)
        assert st["postings_visited"] == expected_visits(f2, P, z)
        visits.append(st["postings_visited"])
    assert visits[0] == 0 and all(a < b for a, b in zip(visits[1:], visits[2:]))
    assert visits[-1] < 0.1 * P.size  # far below n_places x V
    z = np.zeros(V, dtype=np.uint8)
    z[100:400] = 1  # positive words with empty postings cost nothing (only their children)
    assert f2.query_stats(z)["postings_visited"] == expected_visits(f2, P, z)
    nb = FabMap2(f2.tree, model="naive_bayes")
    nb.add(P)
    assert nb.query_stats(z)["postings_visited"] == 0


def test_empty_map_and_validation():
    V = 10
    tree = random_tree(V, 1)
    f2 = FabMap2(tree, new_place="sampled")
    with pytest.raises(NotFittedError):
        f2.compare(np.zeros(V))
    with pytest.raises(NotFittedError):
        f2.training_indices_
    f2 = FabMap2(tree)
    z = np.zeros((2, V))
    assert f2.scores(z).shape == (2, 0)
    np.testing.assert_allclose(f2.log_normaliser(z), f2.new_place_score(z))
    assert f2.log_normaliser(z, include_new=False)[0] == -np.inf
    assert f2.top_k(z[0], 3)[0].size == 0
    with pytest.raises(ValueError, match="k must be"):
        f2.top_k(z[0], -1)
    with pytest.raises(ValueError, match="place must be"):
        f2.update_place(0, z[0])
    with pytest.raises(ValueError, match="columns"):
        f2.add(np.zeros((1, V + 1)))
    with pytest.raises(ValueError, match="model"):
        FabMap2(tree, model="bogus")
    with pytest.raises(ValueError, match="finite"):
        FabMap2(tree, p_obs_given_exists=1.0, p_obs_given_absent=0.0)
    assert f2.localize(np.ones(V), add=True).posterior.shape == (1,)
    assert f2.n_places == 1


@pytest.mark.oracle("chowliu_sampled.fabmap2.prob.npy", "chowliu_sampled.fabmap2.loglik.npy")
def test_openfabmap_fabmap2_fixture():
    tree = ChowLiuTree.from_openfabmap(np.load(FIXTURE / "tree.npy"))
    ref_p = np.load(FIXTURE / "chowliu_sampled.fabmap2.prob.npy")
    ref_ll = np.load(FIXTURE / "chowliu_sampled.fabmap2.loglik.npy")
    test, train = np.load(FIXTURE / "test.npy"), np.load(FIXTURE / "train.npy")
    f2 = FabMap2(tree, p_obs_given_exists=0.39, p_obs_given_absent=0.0, new_place="sampled",
                 n_samples=3000, random_state=0).add_training(train)
    n = test.shape[0]
    prob = np.zeros((n, n + 1))
    ll = np.full((n, n + 1), np.nan)
    for i in range(n):
        row = f2.compare(test[i])[0]
        ll[i, : i + 1] = row
        prob[i, : i + 1] = posterior(row, smoothing=f2.smoothing)
        f2.add(test[i])
    np.testing.assert_allclose(prob, ref_p, rtol=0, atol=1e-9)
    offset = ll - ref_ll  # openFABMAP's relative scores: same up to a per-row constant
    assert np.nanmax(np.nanmax(offset, axis=1) - np.nanmin(offset, axis=1)) < 1e-9
