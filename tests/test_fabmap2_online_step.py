"""FabMap2's fused online step (issue 12, item 1) against the exact public path.

``match_trusted(z)`` (places, new place and posterior in a few kernel calls) must give what
``compare`` + ``log_posterior`` + ``posterior`` give, bit for bit, and the maps that
``add_trusted`` grows must hold what ``add`` builds; for random maps of several sizes, both
new-place modes (and none), with and without ``p_obs_given_absent``, including empty and
all-ones observations. The numpy-equivalent pieces (pairwise sum, logaddexp) are checked
against numpy directly.
"""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fabplace.fabmap2 as fm2
from fabplace._kernels.inverted import _logaddexp_jit, _pairwise_sum_jit
from fabplace.batch import compare_sequence
from fabplace.exceptions import NotFittedError
from fabplace.fabmap2 import FabMap2
from fabplace.loop_closure import LoopClosureDetector
from fabplace.posterior import log_posterior, logsumexp_except, logsumexp_rows, posterior

from helpers import random_tree

SETTINGS = dict(max_examples=30, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _case(rng, V, n, n_train):
    """Frames with revisits, an empty and an all-ones frame; training rows."""
    dens = rng.uniform(0.02, 0.6)
    Z = (rng.random((n, V)) < dens).astype(np.uint8)
    if n > 4:  # revisits: earlier frames with words dropped
        Z[n // 2:] = Z[: n - n // 2] & (rng.random((n - n // 2, V)) < 0.7)
    Z[rng.integers(0, n)] = 0
    Z[rng.integers(0, n)] = 1
    X = (rng.random((n_train, V)) < dens).astype(np.uint8)
    if n_train > 2:
        X[0] = 0
        X[1] = 1
    return Z, X


def _map(tree, X, *, new_place, model, pzgne, n_samples):
    fm = FabMap2(tree, p_obs_given_absent=pzgne, new_place=new_place, model=model,
                 n_samples=n_samples, random_state=5)
    if new_place == "sampled":
        fm.add_training(X)
    return fm


def _check_index_equal(a, b):
    """Everything the per-frame add writes, equal between two indexes."""
    n = a.n
    assert b.n == n and b.s_all == a.s_all and b.recent == a.recent
    assert b.default_absmax == a.default_absmax
    for name in ("defaults", "dcode", "valid", "in_recent"):
        np.testing.assert_array_equal(getattr(b, name)[:n], getattr(a, name)[:n], err_msg=name)
    nb = -(-n // fm2._BLOCK)
    np.testing.assert_array_equal(b.blockmax[:nb], a.blockmax[:nb])
    np.testing.assert_array_equal(b.fwd_indptr[: n + 1], a.fwd_indptr[: n + 1])
    np.testing.assert_array_equal(b.fwd_indices[: a.fwd_indptr[n]],
                                  a.fwd_indices[: a.fwd_indptr[n]])
    for q in range(a.V):
        np.testing.assert_array_equal(b.pool[b.start[q]: b.start[q] + b.count[q]],
                                      a.pool[a.start[q]: a.start[q] + a.count[q]])


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), V=st.integers(1, 40), n=st.integers(1, 45),
       n_train=st.integers(1, 15), new_place=st.sampled_from(["sampled", "mean_field", None]),
       model=st.sampled_from(["chow_liu", "naive_bayes"]),
       pzgne=st.sampled_from([0.0, 0.005, 0.2]),
       regime=st.sampled_from(["plain", "dense", "cancel", "dense_training"]))
def test_match_trusted_equals_public_path(monkeypatch, seed, V, n, n_train, new_place, model,
                                          pzgne, regime):
    if regime == "dense":  # the places' dense branch of big maps, from the first place on
        monkeypatch.setattr(fm2, "_DENSE_MIN_PLACES", 1)
    elif regime == "cancel":  # the untouched training mass always summed directly
        monkeypatch.setattr(fm2, "_CANCEL_RATIO", -1.0)
    elif regime == "dense_training":  # a training index past the dense size: old new place
        monkeypatch.setattr(fm2, "_DENSE_MIN_PLACES", max(1, n_train // 2))
    rng = np.random.default_rng(seed)
    tree = random_tree(V, seed % 1000, correlated=True)
    Z, X = _case(rng, V, n, n_train)
    kw = dict(new_place=new_place, model=model, pzgne=pzgne, n_samples=max(1, n_train - 1))
    ref, fast = _map(tree, X, **kw), _map(tree, X, **kw)
    for i in range(n):
        z = Z[i]
        if new_place is None and i == 0:
            with pytest.raises(ValueError, match="probability 0"):
                fast.match_trusted(z)
        else:
            row = ref.compare(z[None, :])[0]
            ll, lp, p = fast.match_trusted(z)
            np.testing.assert_array_equal(ll, row)
            np.testing.assert_array_equal(lp, log_posterior(row))
            np.testing.assert_array_equal(p, posterior(row, smoothing=ref.smoothing))
            # into given buffers: the same bits, the same arrays back
            bufs = tuple(np.full(i + 1, np.nan) for _ in range(3))
            got = fast.match_trusted(z, out=bufs)
            assert all(g is b for g, b in zip(got, bufs))
            for g, want in zip(got, (ll, lp, p)):
                np.testing.assert_array_equal(g, want)
        ref.add(z[None, :], frame_ids=[3 * i])
        assert fast.add_trusted(z, frame_id=3 * i) == i
    _check_index_equal(ref._index, fast._index)
    assert fast.place_frames_ == ref.place_frames_


@pytest.mark.parametrize("n_places", [0, 1, 37, 300])
@pytest.mark.parametrize("new_place", ["sampled", "mean_field"])
def test_match_trusted_on_bigger_maps(n_places, new_place):
    rng = np.random.default_rng(n_places)
    V = 120
    tree = random_tree(V, 4, correlated=True)
    Z, X = _case(rng, V, n_places + 12, 200)
    fm = _map(tree, X, new_place=new_place, model="chow_liu", pzgne=0.0, n_samples=150)
    fm.add(Z[:n_places])
    for z in Z[n_places:]:
        row = fm.compare(z)[0]
        ll, lp, p = fm.match_trusted(z)
        np.testing.assert_array_equal(ll, row)
        np.testing.assert_array_equal(lp, log_posterior(row))
        np.testing.assert_array_equal(p, posterior(row, smoothing=fm.smoothing))
        np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-12)


def test_match_trusted_refuses_wrong_buffers_and_unfitted_map():
    tree = random_tree(10, 1)
    fm = FabMap2(tree, new_place="mean_field")
    fm.add(np.eye(10, dtype=np.uint8)[:3])
    z = np.zeros(10, dtype=np.uint8)
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        fm.match_trusted(z, out=(np.empty(4), np.empty(3), np.empty(4)))
    with pytest.raises(NotFittedError, match="add_training"):
        FabMap2(tree, new_place="sampled").match_trusted(z)


@pytest.mark.parametrize("window", [0, 2])
@pytest.mark.parametrize("new_place", ["sampled", "mean_field"])
def test_sequence_and_detector_equal_public_path(window, new_place):
    rng = np.random.default_rng(9)
    V = 50
    tree = random_tree(V, 2, correlated=True)
    Z, X = _case(rng, V, 40, 30)

    def make():
        return _map(tree, X, new_place=new_place, model="chow_liu", pzgne=0.0, n_samples=20)

    res = compare_sequence(make(), Z, window=window)
    det = LoopClosureDetector(make(), window=window, threshold=0.5)
    ref = make()
    for i in range(Z.shape[0]):
        j = i - 1 - window
        if j >= 0:
            ref.add(Z[j:j + 1], frame_ids=[j])
        row = ref.compare(Z[i:i + 1])[0]
        k = row.size
        np.testing.assert_array_equal(res.log_likelihood[i, :k], row)
        np.testing.assert_array_equal(res.posterior[i, :k], posterior(row, smoothing=ref.smoothing))
        r = det.process(Z[i])
        m = ref.localize(Z[i])
        np.testing.assert_array_equal(r.log_posterior, m.log_posterior)
        assert r.new_place_probability == m.new_place_probability
        if r.best_place >= 0:
            assert r.best_place == m.best_place
            assert r.probability == m.posterior[1 + r.best_place]
            assert r.log_odds == m.best_log_odds
            assert r.accepted == (r.probability >= det.threshold)


@pytest.mark.parametrize("n", list(range(0, 300)) + [511, 1024, 1025, 2001, 4099, 8192, 8193,
                                                     20000, 100003])
def test_pairwise_sum_is_numpy_sum(n):
    rng = np.random.default_rng(n)
    for x in (np.exp(rng.normal(0, 3, n)), rng.normal(0, 1, n)):
        assert _pairwise_sum_jit(x, 0, n) == x.sum()
        if n > 3:  # a range inside a longer buffer
            assert _pairwise_sum_jit(x, 2, n - 3) == x[2: n - 1].sum()


def test_logaddexp_is_numpy_logaddexp():
    rng = np.random.default_rng(0)
    x = rng.normal(-20, 10, 20000)
    y = x + rng.normal(0, 2, x.size)  # close values: the log1p correction matters
    y[:50] = x[:50]
    y[50:60] = -np.inf
    x[60:65] = -np.inf
    y[60:65] = -np.inf
    got = np.array([_logaddexp_jit(a, b) for a, b in zip(x, y)])
    np.testing.assert_array_equal(got, np.logaddexp(x, y))


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 400), ties=st.booleans(),
       special=st.sampled_from(["none", "ninf", "all_ninf", "nan", "pinf"]))
def test_logsumexp_except_is_logsumexp_rows_of_the_others(seed, n, ties, special):
    rng = np.random.default_rng(seed)
    a = rng.normal(-30, 15, n)
    if ties and n > 2:
        a[rng.integers(0, n, 3)] = a.max()
    if special == "ninf":
        a[rng.integers(0, n, max(1, n // 3))] = -np.inf
    elif special == "all_ninf":
        a[:] = -np.inf
    elif special in ("nan", "pinf"):
        a[rng.integers(0, n)] = np.nan if special == "nan" else np.inf
    for index in {0, n - 1, int(rng.integers(0, n)), int(np.argmax(a))}:
        others = np.concatenate((a[:index], a[index + 1:]))
        want = logsumexp_rows(others) if others.size else -np.inf
        got = logsumexp_except(a, index)
        np.testing.assert_array_equal(got, want)


def test_logsumexp_except_refuses_bad_input():
    with pytest.raises(ValueError, match="1-D float64"):
        logsumexp_except(np.zeros((2, 2)), 0)
    with pytest.raises(ValueError, match="index"):
        logsumexp_except(np.zeros(3), 3)


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), V=st.integers(1, 30), n=st.integers(1, 40),
       new_place=st.sampled_from(["sampled", "mean_field", None]),
       pzgne=st.sampled_from([0.0, 0.01]), dense=st.booleans())
def test_match_trusted_with_add_equals_compare_then_add(monkeypatch, seed, V, n, new_place,
                                                        pzgne, dense):
    if dense:
        monkeypatch.setattr(fm2, "_DENSE_MIN_PLACES", 1)
    rng = np.random.default_rng(seed)
    tree = random_tree(V, seed % 1000, correlated=True)
    Z, X = _case(rng, V, n, 9)
    kw = dict(new_place=new_place, model="chow_liu", pzgne=pzgne, n_samples=8)
    ref, fast = _map(tree, X, **kw), _map(tree, X, **kw)
    for i in range(n):
        z = Z[i]
        if new_place is None and i == 0:
            with pytest.raises(ValueError, match="probability 0"):
                fast.match_trusted(z, add=True, frame_id=0)
            assert fast.n_places == 0  # nothing added when the step fails
            fast.add_trusted(z, frame_id=0)
        else:
            row = ref.compare(z[None, :])[0]
            ll, lp, p = fast.match_trusted(z, add=True, frame_id=7 * i)
            np.testing.assert_array_equal(ll, row)
            np.testing.assert_array_equal(lp, log_posterior(row))
            np.testing.assert_array_equal(p, posterior(row, smoothing=ref.smoothing))
        ref.add(z[None, :], frame_ids=[7 * i])
        assert fast.n_places == ref.n_places == i + 1
    _check_index_equal(ref._index, fast._index)
    assert fast.place_frames_ == ref.place_frames_ and fast._n_frames == ref._n_frames
    # the map the fused step built answers every query as the one add built
    q = Z[n // 2]
    np.testing.assert_array_equal(fast.compare(q), ref.compare(q))
    assert fast.search(q, 3)[2] == ref.search(q, 3)[2]


@pytest.mark.parametrize("new_place", ["sampled", "mean_field", None])
def test_localize_goes_through_the_fused_step_with_the_same_bits(new_place):
    from fabplace.place_map import PlaceMap

    rng = np.random.default_rng(21)
    V = 30
    tree = random_tree(V, 8, correlated=True)
    Z, X = _case(rng, V, 25, 12)
    kw = dict(new_place=new_place, model="chow_liu", pzgne=0.005, n_samples=10)
    ref, fast = _map(tree, X, **kw), _map(tree, X, **kw)
    ref.add(Z[:1])
    fast.add(Z[:1])
    for i, z in enumerate(Z[1:]):
        want = PlaceMap.localize(ref, z, add=True, frame_id=i)  # the generic path
        got = fast.localize(z.astype(bool), add=True, frame_id=i)  # checked, then fused
        for name in ("log_likelihood", "log_posterior", "posterior"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        prior = np.log(rng.dirichlet(np.ones(ref.n_places + 1)))
        np.testing.assert_array_equal(fast.localize(z, log_prior=prior).posterior,
                                      PlaceMap.localize(ref, z, log_prior=prior).posterior)
    assert fast.place_frames_ == ref.place_frames_
    with pytest.raises(ValueError):
        fast.localize(np.full(V, 2))
