"""The online loop's fast path (issue 12, item 1): the same bits as the validated path.

``compare_trusted`` / ``add_trusted`` (one checked observation, no re-validation, fused
kernels, amortised index growth), ``localize(add=True)``, ``compare_sequence`` and
``LoopClosureDetector.process`` must give exactly what ``compare`` / ``add`` give, for every
variant setting; the maps they build must save, load, round-trip through ``get_state`` and
take ``update_place`` exactly like maps built by ``add``. ``posterior.logsumexp_rows`` must be
scipy's ``logsumexp`` bit for bit.
"""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp

import fabplace.fabmap2 as fm2
from fabplace.batch import compare_sequence
from fabplace.exceptions import NotFittedError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.loop_closure import LoopClosureDetector
from fabplace.posterior import logsumexp_rows, posterior

from helpers import random_tree

SETTINGS = dict(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _case(seed, V, n, n_train):
    rng = np.random.default_rng(seed)
    tree = random_tree(V, seed, correlated=True)
    dens = rng.uniform(0.05, 0.5)
    Z = (rng.random((n, V)) < dens).astype(np.uint8)
    Z[rng.integers(0, n)] = 0  # an empty observation
    if n > 4:  # revisits: earlier frames with words dropped
        Z[n // 2:] = Z[: n - n // 2] & (rng.random((n - n // 2, V)) < 0.7)
    X = (rng.random((n_train, V)) < dens).astype(np.uint8)
    return tree, Z, X


def _map(cls, tree, X, *, new_place, model, pzgne):
    fm = cls(tree, p_obs_given_absent=pzgne, new_place=new_place, model=model,
             n_samples=max(1, len(X) - 1), random_state=3)
    if new_place == "sampled":
        fm.add_training(X)
    return fm


def _old_dense(ix, z):
    """The index scores as the array code gave them before the fast path (query + scatter)."""
    ids, scores, _, _, _ = ix.query(z)
    out = ix.defaults[: ix.n].copy()
    out[ids] = scores
    return out


variants = st.fixed_dictionaries({
    "new_place": st.sampled_from(["sampled", "mean_field", None]),
    "model": st.sampled_from(["chow_liu", "naive_bayes"]),
    "pzgne": st.sampled_from([0.0, 0.005, 0.2]),
})


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), V=st.integers(1, 40), n=st.integers(1, 40),
       n_train=st.integers(1, 12), var=variants, dense=st.booleans())
def test_trusted_path_equals_validated_path(monkeypatch, seed, V, n, n_train, var, dense):
    if dense:  # the per-query dense branch of big maps, taken here from the first place on
        monkeypatch.setattr(fm2, "_DENSE_MIN_PLACES", 1)
    tree, Z, X = _case(seed, V, n, n_train)
    slow = _map(FabMap2, tree, X, **var)
    fast = _map(FabMap2, tree, X, **var)
    fused = _map(FabMap2, tree, X, **var)
    for i in range(n):
        z = Z[i]
        a = slow.compare(z[None, :])[0]
        b = fast.compare_trusted(z)
        np.testing.assert_array_equal(b, a)
        assert a.dtype == b.dtype == np.float64 and a.shape == (1 + i,)
        # the place scores as the query code forms them, and the new place through query()
        np.testing.assert_array_equal(b[1:], _old_dense(slow._index, z))
        if var["new_place"] == "sampled":
            tix = slow._train_index
            assert b[0] == tix.query(z, norm=True)[4] - np.log(tix.n)
        if var["new_place"] is None and i == 0:  # nothing to localize against yet
            fused.add(z, frame_ids=[0])
        else:
            m = fused.localize(z, add=True, frame_id=10 * i)
            np.testing.assert_array_equal(m.log_likelihood, a)
        slow.add(z[None, :], frame_ids=[10 * i])
        assert fast.add_trusted(z, frame_id=10 * i) == i
    for other in (fast, fused):
        assert other.place_frames_ == slow.place_frames_
        assert other._n_frames == slow._n_frames
        ix, jx = slow._index, other._index
        np.testing.assert_array_equal(jx.defaults[: jx.n], ix.defaults[: ix.n])
        assert jx.s_all == ix.s_all and jx.recent == ix.recent
        np.testing.assert_array_equal(jx.order, ix.order)
        for q in range(V):  # the same postings in the same order, whatever the pool layout
            np.testing.assert_array_equal(jx.pool[jx.start[q]: jx.start[q] + jx.count[q]],
                                          ix.pool[ix.start[q]: ix.start[q] + ix.count[q]])
        np.testing.assert_array_equal(other.place_models(), slow.place_models())
        q = Z[n // 2]
        np.testing.assert_array_equal(other.search(q, 3)[1], slow.search(q, 3)[1])
        assert other.search(q, 3)[2] == slow.search(q, 3)[2]


@settings(**SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), V=st.integers(1, 30), n=st.integers(1, 30),
       var=variants, cls=st.sampled_from([FabMap2, FabMap]), window=st.integers(0, 3))
def test_compare_sequence_equals_public_loop(seed, V, n, var, cls, window):
    if var["new_place"] is None:  # the first row would have no hypothesis at all
        var = {**var, "new_place": "mean_field"}
    tree, Z, X = _case(seed, V, n, 6)
    res = compare_sequence(_map(cls, tree, X, **var), Z, window=window)
    ref = _map(cls, tree, X, **var)
    for i in range(n):
        if i - 1 - window >= 0:
            j = i - 1 - window
            ref.add(Z[j:j + 1], frame_ids=[j])
        row = ref.compare(Z[i:i + 1])[0]
        np.testing.assert_array_equal(res.log_likelihood[i, : row.size], row)
        np.testing.assert_array_equal(res.posterior[i, : row.size],
                                      posterior(row, smoothing=ref.smoothing))


def test_amortised_growth_many_places_and_compaction():
    # enough places for segments to move many times, the pool to grow and be compacted
    tree, Z, X = _case(7, 60, 700, 5)
    slow = _map(FabMap2, tree, X, new_place="sampled", model="chow_liu", pzgne=0.0)
    fast = _map(FabMap2, tree, X, new_place="sampled", model="chow_liu", pzgne=0.0)
    slow.add(Z)
    for z in Z:
        fast.add_trusted(z)
    assert fast._index.pool_used <= fast._index.pool.size
    for z in Z[::37]:
        np.testing.assert_array_equal(fast.compare_trusted(z), slow.compare(z)[0])
    assert fast.postings_nnz == slow.postings_nnz == int(Z.sum())


@pytest.mark.parametrize("new_place", ["sampled", "mean_field"])
def test_trusted_map_saves_loads_and_updates_exactly(tmp_path, new_place):
    tree, Z, X = _case(11, 25, 60, 8)
    slow = _map(FabMap2, tree, X, new_place=new_place, model="chow_liu", pzgne=0.005)
    fast = _map(FabMap2, tree, X, new_place=new_place, model="chow_liu", pzgne=0.005)
    for i, z in enumerate(Z[:40]):
        slow.add(z[None, :], frame_ids=[i])
        fast.add_trusted(z, frame_id=i)
    for place, z in ((3, Z[45]), (17, Z[50]), (3, Z[55])):
        slow.update_place(place, z)
        fast.update_place(place, z)
    for i, z in enumerate(Z[40:]):
        slow.add_trusted(z)
        fast.add_trusted(z)
    loaded = FabMap2.load(fast.save(tmp_path / "fast.npz"))
    for q in Z[::7]:
        a = slow.compare(q)[0]
        np.testing.assert_array_equal(fast.compare(q)[0], a)
        np.testing.assert_array_equal(loaded.compare_trusted(q), a)
    assert loaded.place_frames_ == slow.place_frames_
    loaded.add_trusted(Z[0])
    slow.add(Z[:1])
    np.testing.assert_array_equal(loaded.compare(Z[1])[0], slow.compare(Z[1])[0])


@pytest.mark.parametrize("cls", [FabMap2, FabMap])
def test_detector_state_round_trip_on_the_fast_path(cls):
    tree, Z, X = _case(5, 30, 60, 8)

    def detector():
        fm = _map(cls, tree, X, new_place="sampled", model="chow_liu", pzgne=0.0)
        return LoopClosureDetector(fm, window=3, threshold=0.5)

    whole = detector()
    ref = [whole.process(z) for z in Z]
    first = detector()
    for z in Z[:25]:
        first.process(z)
    arrays, params = first.get_state()
    resumed = LoopClosureDetector.from_state(
        arrays, params, _map(cls, tree, X, new_place="sampled", model="chow_liu", pzgne=0.0))
    rest = [resumed.process(z) for z in Z[25:]]
    for a, b in zip(ref[25:], rest):
        np.testing.assert_array_equal(a.log_posterior, b.log_posterior)
        assert (a.best_place, a.probability, a.log_odds, a.accepted) == \
            (b.best_place, b.probability, b.log_odds, b.accepted)
    # and the detector's map equals one built through the public methods
    ref_map = _map(cls, tree, X, new_place="sampled", model="chow_liu", pzgne=0.0)
    n_in = len(Z) - 4  # the window (3) and the last frame are still queued
    assert resumed.fabmap.n_places == n_in
    ref_map.add(Z[:n_in], frame_ids=list(range(n_in)))
    np.testing.assert_array_equal(resumed.fabmap.compare(Z[0])[0], ref_map.compare(Z[0])[0])


def test_public_methods_still_validate():
    tree, Z, X = _case(2, 10, 5, 3)
    fm = _map(FabMap2, tree, X, new_place="mean_field", model="chow_liu", pzgne=0.0)
    with pytest.raises(ValueError, match="binary"):
        fm.compare(Z[0] * 2)
    with pytest.raises(ValueError, match="columns"):
        fm.add(Z[:, :5])
    with pytest.raises(ValueError, match="binary"):
        fm.localize(Z[0] * 3, add=True)
    assert fm.n_places == 0
    det = LoopClosureDetector(fm, window=0)
    det.process(Z[0])
    with pytest.raises(ValueError, match="binary"):
        det.process(Z[1] * 2)
    assert det.n_frames == 1 and fm.n_places == 0  # nothing moved into the map
    det.process(Z[1].astype(bool))  # other binary dtypes are still accepted
    assert fm.n_places == 1
    unfitted = FabMap2(tree, new_place="sampled")
    with pytest.raises(NotFittedError):
        unfitted.compare_trusted(Z[0])


def test_detector_keeps_its_own_copy_of_the_frame():
    tree, Z, X = _case(4, 12, 6, 3)
    fm = _map(FabMap2, tree, X, new_place="mean_field", model="chow_liu", pzgne=0.0)
    det = LoopClosureDetector(fm, window=1)
    z = Z[0].copy()
    det.process(z)
    z[:] = 1 - z  # the caller reuses its buffer
    det.process(Z[1])
    det.process(Z[2])  # frame 0 leaves the window and joins the map
    np.testing.assert_array_equal(fm.place_models()[0], Z[0])


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), rows=st.integers(0, 3),
       scale=st.sampled_from([1e-6, 1.0, 40.0, 1e5]), ninf=st.floats(0, 1), ties=st.booleans())
def test_logsumexp_rows_is_scipy_bit_for_bit(seed, n, rows, scale, ninf, ties):
    rng = np.random.default_rng(seed)
    shape = (n,) if rows == 0 else (rows, n)
    a = rng.normal(size=shape) * scale
    a[rng.random(shape) < ninf] = -np.inf
    if ties:
        a[..., : max(1, n // 3)] = np.max(a, axis=-1, keepdims=True)
    for keepdims in (False, True):
        want = logsumexp(a, axis=-1, keepdims=keepdims)
        got = logsumexp_rows(a, keepdims=keepdims)
        assert type(got) is type(want)
        np.testing.assert_array_equal(got, want)


def test_sampled_new_place_both_normaliser_branches():
    # naive Bayes (a query touches only the samples sharing a word with it): 250 one-word
    # samples over words 0-24, 10 samples holding all of words 25-49 (very low defaults).
    # A query on words 0-24 leaves only the low ones untouched (the cancellation-prone
    # branch of the normaliser); one on words 25-49 touches few (the subtraction branch).
    tree, _, _ = _case(9, 50, 2, 2)
    rng = np.random.default_rng(9)
    X = np.zeros((260, 50), dtype=np.uint8)
    X[np.arange(250), rng.integers(0, 25, 250)] = 1
    X[250:, 25:] = 1
    kw = dict(new_place="sampled", model="naive_bayes", pzgne=0.005)
    fm, ref = _map(FabMap2, tree, X, **kw), _map(FabMap2, tree, X, **kw)
    tix = fm._train_index
    qa = np.zeros(50, np.uint8)
    qa[:25] = 1
    qb = np.zeros(50, np.uint8)
    qb[25:] = rng.random(25) < 0.6
    fallbacks = []
    for z in (qa, qb, np.ones(50, np.uint8), np.zeros(50, np.uint8)):
        before = tix.n_fallbacks
        a = fm.compare_trusted(z)[0]
        assert a == ref._train_index.query(z, norm=True)[4] - np.log(tix.n)
        assert a == ref.compare(z)[0, 0]
        fallbacks.append(tix.n_fallbacks - before)
    assert fallbacks == [1, 0, 0, 0]


@pytest.mark.parametrize("new_place", ["sampled", "mean_field"])
def test_trusted_path_on_a_large_map(new_place):
    # hundreds of distinct scores: a change in any summation order shows in the last bits
    tree, Z, X = _case(21, 300, 400, 600)
    kw = dict(new_place=new_place, model="chow_liu", pzgne=0.0)
    fast, slow = _map(FabMap2, tree, X, **kw), _map(FabMap2, tree, X, **kw)
    for i, z in enumerate(Z):
        if i % 25 == 0:
            np.testing.assert_array_equal(fast.compare_trusted(z), slow.compare(z)[0])
        fast.add_trusted(z)
        slow.add(z)
    assert fast._index.s_all == slow._index.s_all


@pytest.mark.parametrize("a", [np.zeros(3, dtype=np.int64), np.arange(5), np.zeros(0),
                               np.zeros((2, 0)), np.array([-np.inf, -np.inf]),
                               np.array([[1.0, -np.inf], [-np.inf, -np.inf]]),
                               np.array([2.0, 2.0, 2.0])])
def test_logsumexp_rows_edge_cases_are_scipy(a):
    for keepdims in (False, True):
        want = logsumexp(a, axis=-1, keepdims=keepdims)
        got = logsumexp_rows(a, keepdims=keepdims)
        assert np.shape(got) == np.shape(want)
        np.testing.assert_array_equal(got, want)
