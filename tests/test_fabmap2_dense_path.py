"""FAB-MAP 2.0: the all-places path (queries whose words cover most places) gives the same
answers as the touched-places path."""
import numpy as np
import pytest

import fabplace.fabmap2 as fm2
from fabplace.chow_liu import ChowLiuTree
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace._kernels.inverted import _top_k_lse


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(7)
    V = 60
    p = np.linspace(0.7, 0.02, V)  # a few very common words: queries touch most places
    X = (rng.random((6000, V)) < p).astype(np.uint8)
    tree = ChowLiuTree().fit(X[:500])
    Q = (rng.random((6, V)) < p).astype(np.uint8)
    Q[0] = 0  # no word: every place keeps its default
    return tree, X, Q


def _maps(tree, X):
    f = FabMap2(tree)
    f.add(X[:3000])
    f.add(X[3000:])  # two batches: defaults maintained incrementally
    return f


def test_dense_path_equals_touched_path(problem, monkeypatch):
    tree, X, Q = problem
    f = _maps(tree, X)
    assert f.n_places >= fm2._DENSE_MIN_PLACES
    assert any(f.query_stats(z)["postings_visited"] >= f.n_places // 2 for z in Q)
    dense = [(f.search(z, 7), f.top_k(z, 7), f.compare(z)) for z in Q]
    monkeypatch.setattr(fm2, "_DENSE_MIN_PLACES", 10 ** 12)  # force the touched-places path
    for z, (s_d, t_d, c_d) in zip(Q, dense):
        s_t, t_t, c_t = f.search(z, 7), f.top_k(z, 7), f.compare(z)
        np.testing.assert_array_equal(s_d[0], s_t[0])
        np.testing.assert_allclose(s_d[1], s_t[1], rtol=0, atol=1e-9)
        assert abs(s_d[2] - s_t[2]) < 1e-9
        np.testing.assert_array_equal(t_d[0], t_t[0])
        np.testing.assert_allclose(c_d, c_t, rtol=0, atol=1e-9)


def test_dense_path_matches_exact_fabmap(problem):
    tree, X, Q = problem
    f = _maps(tree, X)
    exact = FabMap(tree)
    exact.add(X)
    ll = exact.log_likelihood(Q)
    for z, row in zip(Q, ll):
        ids, scores, lse = f.search(z, 5)
        order = np.lexsort((np.arange(row.size), -row))[:5]
        np.testing.assert_array_equal(ids, order)
        # scores are the log-likelihood minus one constant per query
        np.testing.assert_allclose(scores - scores[0], row[order] - row[order[0]], atol=1e-9)


def test_top_k_lse_reference():
    rng = np.random.default_rng(1)
    s = np.round(rng.normal(size=300), 1)  # many ties
    for k in (0, 1, 5, 300):
        ids, sc = np.empty(k, np.int64), np.empty(k)
        m, lse = _top_k_lse(s, s.size, k, ids, sc)
        order = np.lexsort((np.arange(s.size), -s))[:k]
        assert m == k
        np.testing.assert_array_equal(ids[:m], order)
        np.testing.assert_array_equal(sc[:m], s[order])
        assert abs(lse - np.log(np.exp(s).sum())) < 1e-12
