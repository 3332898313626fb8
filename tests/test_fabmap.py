import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.special import logsumexp

from fabplace._kernels.likelihood import (
    _log_likelihood,
    _log_likelihood_parallel,
    _log_likelihood_serial,
)
from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import FormatError, NotFittedError
from fabplace.fabmap import FabMap
from fabplace.posterior import log_posterior
from helpers import random_obs, random_tree
from naive import (
    fabmap_loglik_bruteforce,
    fabmap_loglik_numpy,
    location_model_bruteforce,
    random_tree_parents,
    sample_tree_data,
    term_bruteforce,
)

MODELS = ["chow_liu", "naive_bayes"]


def tree_kwargs(tree):
    return dict(parent=tree.parent_, p=tree.p_, c1=tree.p_given_parent_present_,
                c0=tree.p_given_parent_absent_)


def detector_arrays(fm):
    return np.broadcast_to(fm.p_obs_given_exists, (fm.n_words,)).astype(float), \
        np.broadcast_to(fm.p_obs_given_absent, (fm.n_words,)).astype(float)


# ------------------------------------------------------------------ exactness
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("pzgne", [0.0, 0.005])
def test_log_likelihood_matches_bruteforce(model, pzgne):
    V = 9
    rng = np.random.default_rng(42)
    tree = random_tree(V, 1)
    fm = FabMap(tree, p_obs_given_exists=0.39, p_obs_given_absent=pzgne, model=model)
    fm.add(random_obs(4, V, rng))
    fm.update_place(2, random_obs(1, V, rng)[0])
    fm.update_place(2, random_obs(1, V, rng)[0])
    Z = random_obs(6, V, rng, density=0.5)
    ll = fm.log_likelihood(Z)
    assert ll.shape == (6, 4)
    pzge, pzgne_a = detector_arrays(fm)
    kw = dict(tree_kwargs(tree), pzge=pzge, pzgne=pzgne_a, model=model)
    for k, z in enumerate(Z):
        for i in range(4):
            ref = fabmap_loglik_bruteforce(z, fm.location_models_[i], **kw)
            assert ll[k, i] == pytest.approx(ref, abs=1e-9)
        ref_new = fabmap_loglik_bruteforce(z, tree.p_, **kw)
        assert fm.new_place_log_likelihood(z)[0] == pytest.approx(ref_new, abs=1e-9)


def test_per_bit_detector_matches_bruteforce():
    V = 8
    rng = np.random.default_rng(5)
    tree = random_tree(V, 2)
    pzge = rng.uniform(0.2, 0.9, V)
    pzgne = rng.uniform(0.0, 0.1, V)
    pzgne[0] = 0.0
    fm = FabMap(tree, p_obs_given_exists=pzge, p_obs_given_absent=pzgne)
    fm.add(random_obs(3, V, rng))
    Z = random_obs(4, V, rng, density=0.5)
    ll = fm.compare(Z)
    kw = dict(tree_kwargs(tree), pzge=pzge, pzgne=pzgne, model="chow_liu")
    for k, z in enumerate(Z):
        assert ll[k, 0] == pytest.approx(fabmap_loglik_bruteforce(z, tree.p_, **kw), abs=1e-9)
        for i in range(3):
            ref = fabmap_loglik_bruteforce(z, fm.location_models_[i], **kw)
            assert ll[k, 1 + i] == pytest.approx(ref, abs=1e-9)
    obs = random_obs(2, V, np.random.default_rng(6))
    fm.add(obs)
    for i in (3, 4):
        ref = location_model_bruteforce(tree.p_, [obs[i - 3]], pzge, pzgne)
        np.testing.assert_allclose(fm.location_models_[i], ref, atol=1e-15)


@pytest.mark.parametrize("model", MODELS)
def test_terms_are_conditional_distributions(model):
    V = 7
    tree = random_tree(V, 3)
    pzge = np.full(V, 0.39)
    pzgne = np.full(V, 0.005)
    kw = dict(tree_kwargs(tree), pzge=pzge, pzgne=pzgne, model=model)
    fm = FabMap(tree, model=model)
    for q in range(V):
        for b in (0, 1):
            for s in (0, 1):
                total = sum(term_bruteforce(q, a, b, s, **kw) for a in (0, 1))
                assert total == pytest.approx(1.0, abs=1e-14)
                for a in (0, 1):
                    assert fm._tables[q, a, b, s] == pytest.approx(term_bruteforce(q, a, b, s, **kw),
                                                                   abs=1e-14)
    # root reduction: the formula with the root conditioned on itself (rows = its marginal)
    root = int(np.flatnonzero(tree.parent_ < 0)[0])
    p = tree.p_[root]
    for a, s in itertools.product((0, 1), (0, 1)):
        pa = p if a else 1 - p
        pe_a = (0.39 if s else 0.005) if a else 1 - (0.39 if s else 0.005)
        alpha = pa * (1 - pe_a) * (1 - pa)
        beta = (1 - pa) * pe_a * pa
        assert beta / (alpha + beta) == pytest.approx(fm._tables[root, a, 0, s], abs=1e-15)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("pzgne", [0.0, 0.005])
def test_likelihood_sums_to_one_over_all_observations(model, pzgne):
    # each per-word term is a proper conditional p(z_q | z_parent), so their product is a
    # tree-structured distribution over Z (verified numerically before asserting)
    V = 9
    rng = np.random.default_rng(8)
    tree = random_tree(V, 4)
    fm = FabMap(tree, p_obs_given_absent=pzgne, model=model)
    fm.add(random_obs(3, V, rng))
    states = np.array(list(itertools.product([0, 1], repeat=V)), dtype=np.uint8)
    total = np.exp(fm.compare(states)).sum(axis=0)  # new place and each place
    np.testing.assert_allclose(total, 1.0, atol=1e-12)


@pytest.mark.parametrize("shape", [(1, 5, 3), (4, 37, 60), (3, 300, 1)])
@pytest.mark.parametrize("pzgne", [0.0, 0.005, "per_bit"])
@pytest.mark.parametrize("model", MODELS)
def test_kernel_equals_numpy_reference(shape, pzgne, model):
    n_query, V, n_places = shape
    rng = np.random.default_rng(sum(shape))
    tree = random_tree(V, V)
    if pzgne == "per_bit":
        pzge, pzgne = rng.uniform(0.1, 0.9, V), rng.uniform(0.0, 0.05, V)
    else:
        pzge = 0.39
    fm = FabMap(tree, p_obs_given_exists=pzge, p_obs_given_absent=pzgne, model=model)
    fm.add(random_obs(n_places, V, rng, 0.2))
    for i in range(0, n_places, 3):
        fm.update_place(i, random_obs(1, V, rng, 0.2)[0])
    Z = random_obs(n_query, V, rng, 0.25)
    ref = fabmap_loglik_numpy(Z, fm._kernel_parent, fm._tables, fm.location_models_)
    args = (Z, fm._kernel_parent, fm._tables, np.ascontiguousarray(fm.location_models_))
    np.testing.assert_allclose(fm.log_likelihood(Z), ref, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(_log_likelihood_serial(*args), ref, rtol=1e-13, atol=1e-10)
    np.testing.assert_array_equal(_log_likelihood_parallel(*args), _log_likelihood_serial(*args))
    if V * n_places * n_query <= 20000:  # the uncompiled Python source is the same function
        np.testing.assert_allclose(_log_likelihood(*args), ref, rtol=1e-13, atol=1e-10)


def test_parallel_path_is_used_for_many_places_and_agrees():
    V = 40
    rng = np.random.default_rng(0)
    tree = random_tree(V, 6)
    fm = FabMap(tree)
    fm.add(random_obs(600, V, rng))
    Z = random_obs(2, V, rng)
    ref = fabmap_loglik_numpy(Z, fm._kernel_parent, fm._tables, fm.location_models_)
    np.testing.assert_allclose(fm.log_likelihood(Z), ref, rtol=1e-13, atol=1e-10)


def test_no_nan_or_inf_with_many_words():
    V = 50_000
    rng = np.random.default_rng(1)
    parent = np.arange(V) - 1  # a chain
    p = rng.uniform(0.01, 0.3, V)
    tree = ChowLiuTree.from_arrays(parent, p, rng.uniform(0.01, 0.99, V), rng.uniform(0.01, 0.99, V))
    for pzgne in (0.0, 0.005):
        fm = FabMap(tree, p_obs_given_absent=pzgne)
        fm.add(random_obs(5, V, rng, 0.3))
        Z = random_obs(2, V, rng, 0.4)
        Z[1] = fm.location_models_[0] > 0.5  # a revisit-like query with many words
        ll = fm.compare(Z)
        assert np.all(np.isfinite(ll))
        assert ll.min() < -1e4  # really in the underflow regime
        lp = log_posterior(ll)
        assert np.all(np.isfinite(lp))
        assert np.argmax(ll[1]) == 1  # the revisit finds place 0


@pytest.mark.parametrize("model", MODELS)
def test_identical_query_ranks_its_place_first(model):
    rng = np.random.default_rng(3)
    V = 200
    parent = random_tree_parents(V, rng)
    X = sample_tree_data(parent, 400, rng, p_root=0.2, flip=0.15)
    tree = ChowLiuTree().fit(X[:200])
    fm = FabMap(tree, model=model)
    places = X[200:240]
    fm.add(places)
    ll = fm.log_likelihood(places)
    np.testing.assert_array_equal(np.argmax(ll, axis=1), np.arange(40))
    for j in (0, 17):
        match = fm.localize(places[j])
        assert match.best_place == j
        assert match.best_probability > 0.5


def test_compare_does_not_mutate():
    rng = np.random.default_rng(4)
    V = 30
    fm = FabMap(random_tree(V, 7), new_place="sampled", random_state=0).add_training(
        random_obs(20, V, rng))
    fm.add(random_obs(5, V, rng))
    fm.update_place(1, random_obs(1, V, rng)[0])
    before = (fm.location_models_.copy(), fm.place_frames_, fm.n_places, fm.sample_models_.copy())
    Z = random_obs(3, V, rng)
    first = fm.compare(Z)
    fm.log_likelihood(Z)
    fm.new_place_log_likelihood(Z)
    fm.localize(Z[0])
    np.testing.assert_array_equal(fm.compare(Z), first)
    np.testing.assert_array_equal(fm.location_models_, before[0])
    assert fm.place_frames_ == before[1] and fm.n_places == before[2]
    np.testing.assert_array_equal(fm.sample_models_, before[3])
    with pytest.raises(ValueError):
        fm.location_models_[0, 0] = 0.5  # read-only view


@pytest.mark.parametrize("pzgne", [0.0, 0.005])
def test_location_models_follow_the_recursive_update(pzgne):
    V = 25
    rng = np.random.default_rng(5)
    tree = random_tree(V, 8)
    fm = FabMap(tree, p_obs_given_absent=pzgne)
    obs = random_obs(4, V, rng)
    new = fm.add(obs[:2], frame_ids=[10, 11])
    np.testing.assert_array_equal(new, [0, 1])
    fm.update_place(0, obs[2], frame_id=12)
    fm.update_place(0, obs[3][None, :])
    pzge_a, pzgne_a = detector_arrays(fm)
    ref0 = location_model_bruteforce(tree.p_, [obs[0], obs[2], obs[3]], pzge_a, pzgne_a)
    ref1 = location_model_bruteforce(tree.p_, [obs[1]], pzge_a, pzgne_a)
    np.testing.assert_allclose(fm.location_models_[0], ref0, atol=1e-15)
    np.testing.assert_allclose(fm.location_models_[1], ref1, atol=1e-15)
    assert fm.place_frames_ == [[10, 12, 3], [11]]  # default id = observations added before
    # one-image closed forms of ALGORITHMS.md section 10
    p = tree.p_
    expect = np.where(obs[1] == 1, 0.39 * p / (0.39 * p + pzgne * (1 - p)),
                      0.61 * p / (0.61 * p + (1 - pzgne) * (1 - p)))
    np.testing.assert_allclose(fm.location_models_[1], expect, atol=1e-15)


def test_swapping_detector_probabilities_inverts_the_evidence():
    # with p(z|e) swapped, T'[.., s] = T[.., 1 - s], so a model pi scores like 1 - pi did,
    # and the update maps pi to 1 - update(1 - pi)
    V = 20
    rng = np.random.default_rng(6)
    tree = random_tree(V, 9)
    a = FabMap(tree, p_obs_given_exists=0.39, p_obs_given_absent=0.005)
    b = FabMap(tree, p_obs_given_exists=0.005, p_obs_given_absent=0.39)
    np.testing.assert_allclose(b._tables, a._tables[..., ::-1], atol=1e-15)
    obs = random_obs(3, V, rng)
    a.add(obs)
    b.add(obs)
    Z = random_obs(4, V, rng)
    pi = a.location_models_.copy()
    lb = _log_likelihood_serial(Z, b._kernel_parent, b._tables, np.ascontiguousarray(pi))
    la = _log_likelihood_serial(Z, a._kernel_parent, a._tables, np.ascontiguousarray(1.0 - pi))
    np.testing.assert_allclose(lb, la, atol=1e-9)
    # a word seen at a place makes its existence more likely under a, less likely under b
    seen = obs == 1
    assert np.all((a.location_models_ > tree.p_)[seen]) and np.all((b.location_models_ < tree.p_)[seen])
    # so a query identical to a place prefers that place under a and not under b
    la_self = a.log_likelihood(obs)
    lb_self = b.log_likelihood(obs)
    assert np.all(np.argmax(la_self, axis=1) == np.arange(3))
    assert np.all(np.diag(lb_self) < np.diag(la_self))


# ------------------------------------------------------------------ new place
def test_sampled_new_place():
    V = 15
    rng = np.random.default_rng(7)
    tree = random_tree(V, 10)
    train = random_obs(50, V, rng)
    fm = FabMap(tree, new_place="sampled", n_samples=20, random_state=3)
    with pytest.raises(NotFittedError, match="add_training"):
        fm.compare(train[0])
    fm.add_training(train)
    idx = fm.training_indices_
    assert idx.size == 20 and np.unique(idx).size == 20  # without replacement
    again = FabMap(tree, new_place="sampled", n_samples=20, random_state=3).add_training(train)
    np.testing.assert_array_equal(again.training_indices_, idx)
    other = FabMap(tree, new_place="sampled", n_samples=20, random_state=4).add_training(train)
    assert not np.array_equal(other.training_indices_, idx)
    Z = random_obs(3, V, rng)
    mf = FabMap(tree)
    mf.add(train[idx])
    expected = logsumexp(mf.log_likelihood(Z), axis=1) - np.log(20)
    np.testing.assert_allclose(fm.new_place_log_likelihood(Z), expected, atol=1e-12)
    np.testing.assert_allclose(fm.compare(Z)[:, 0], expected, atol=1e-12)
    # fewer rows than n_samples: all rows, in order
    small = FabMap(tree, new_place="sampled", n_samples=100).add_training(train)
    np.testing.assert_array_equal(small.training_indices_, np.arange(50))


def test_mean_field_new_place_is_the_prior_model():
    V = 12
    rng = np.random.default_rng(8)
    tree = random_tree(V, 11)
    fm = FabMap(tree)
    Z = random_obs(4, V, rng)
    ref = fabmap_loglik_numpy(Z, fm._kernel_parent, fm._tables, tree.p_[None, :])[:, 0]
    np.testing.assert_allclose(fm.new_place_log_likelihood(Z), ref, rtol=1e-13)
    # an empty map: only the new-place column
    out = fm.compare(Z)
    assert out.shape == (4, 1)
    m = fm.localize(Z[0])
    assert m.best_place == -1 and m.new_place_probability == 1.0


def test_no_new_place():
    V = 12
    rng = np.random.default_rng(9)
    fm = FabMap(random_tree(V, 12), new_place=None, smoothing=0.9)
    z = random_obs(1, V, rng)[0]
    with pytest.raises(ValueError, match="no places"):
        fm.localize(z)
    fm.add(random_obs(3, V, rng))
    ll = fm.compare(z)
    assert ll[0, 0] == -np.inf
    m = fm.localize(z)
    assert m.posterior[0] == 0.0 and m.new_place_probability == 0.0
    assert m.posterior.sum() == pytest.approx(1.0, abs=1e-14)
    assert m.posterior[1:].min() >= 0.1 / 3 - 1e-15  # smoothing spread over the 3 places only
    m2 = fm.localize(z, log_prior=np.log([0.9, 0.05, 0.05, 0.9]))
    assert m2.posterior[0] == 0.0


def test_localize_adds_after_matching_and_applies_prior():
    V = 20
    rng = np.random.default_rng(10)
    fm = FabMap(random_tree(V, 13))
    obs = random_obs(3, V, rng)
    fm.add(obs[:2])
    m = fm.localize(obs[2], add=True, frame_id=99)
    assert m.log_likelihood.shape == (3,) and fm.n_places == 3
    assert fm.place_frames_[2] == [99]
    np.testing.assert_allclose(m.log_likelihood, fm.compare(obs[2])[0, :3])
    np.testing.assert_allclose(np.exp(m.log_posterior).sum(), 1.0, atol=1e-14)
    prior = np.log([0.1, 0.1, 0.8])
    mp = fm.localize(obs[0], log_prior=np.log([0.2, 0.2, 0.3, 0.3]))
    assert mp.log_posterior.shape == (4,)
    with pytest.raises(ValueError, match="1 \\+ n_places"):
        fm.localize(obs[0], log_prior=prior)
    with pytest.raises(ValueError, match="one observation"):
        fm.localize(obs[:2])


# ------------------------------------------------------------------ IO and validation
@pytest.mark.parametrize("variant", ["mean_field", "sampled", "per_bit_none"])
def test_save_load_round_trip_is_bit_exact(tmp_path, variant):
    V = 18
    rng = np.random.default_rng(11)
    tree = random_tree(V, 14)
    if variant == "per_bit_none":
        fm = FabMap(tree, p_obs_given_exists=rng.uniform(0.2, 0.6, V), p_obs_given_absent=0.0,
                    new_place=None, model="naive_bayes", smoothing=0.95)
    else:
        fm = FabMap(tree, new_place=variant, n_samples=7, random_state=5)
    if variant == "sampled":
        fm.add_training(random_obs(30, V, rng))
    fm.add(random_obs(4, V, rng), frame_ids=[3, 1, 4, 1])
    fm.update_place(2, random_obs(1, V, rng)[0], frame_id=5)
    path = fm.save(tmp_path / "map.npz")
    back = FabMap.load(path)
    Z = random_obs(5, V, rng)
    np.testing.assert_array_equal(back.compare(Z), fm.compare(Z))
    np.testing.assert_array_equal(back.location_models_, fm.location_models_)
    assert back.place_frames_ == fm.place_frames_ == [[3], [1], [4, 5], [1]]
    for attr in ("model", "new_place", "n_samples", "smoothing", "random_state", "n_words"):
        assert getattr(back, attr) == getattr(fm, attr)
    np.testing.assert_array_equal(back.tree.to_openfabmap(), tree.to_openfabmap())
    # the loaded map keeps working the same way
    z = random_obs(1, V, rng)
    back.add(z)
    fm.add(z)
    assert back.place_frames_ == fm.place_frames_
    np.testing.assert_array_equal(back.compare(Z), fm.compare(Z))


def test_load_rejects_wrong_kind(tmp_path):
    tree = random_tree(5, 0)
    path = tree.save(tmp_path / "tree.npz")
    with pytest.raises(FormatError, match="place_map"):
        FabMap.load(path)


def test_observation_validation():
    V = 10
    fm = FabMap(random_tree(V, 15))
    with pytest.raises(ValueError, match="observation has 12 columns but the tree has 10 words"):
        fm.compare(np.zeros((1, 12), dtype=np.uint8))
    with pytest.raises(ValueError, match="binary"):
        fm.add(np.full((1, V), 2))
    with pytest.raises(ValueError, match="NaN"):
        fm.compare(np.full(V, np.nan))
    with pytest.raises(ValueError, match="shape"):
        fm.compare(np.zeros((1, 1, V)))
    with pytest.raises(TypeError):
        fm.compare(np.array(["a"] * V))
    with pytest.raises(ValueError, match="place must be"):
        fm.update_place(0, np.zeros(V))
    assert fm.compare(np.zeros((0, V))).shape == (0, 1)
    assert fm.add(np.zeros((0, V))).shape == (0,)
    rng = np.random.default_rng(0)
    Z = random_obs(4, V, rng)
    fm.add(Z[:2])
    dense = fm.compare(Z)
    np.testing.assert_array_equal(fm.compare(sp.csr_matrix(Z)), dense)
    np.testing.assert_array_equal(fm.compare(Z.astype(bool)), dense)
    np.testing.assert_array_equal(fm.compare(Z.astype(np.float64)), dense)
    np.testing.assert_array_equal(fm.compare(Z[1]), dense[1:2])
    with pytest.raises(ValueError, match="frame_ids"):
        fm.add(Z[:2], frame_ids=[1])


@pytest.mark.parametrize("kwargs, exc", [
    ({"p_obs_given_exists": 1.2}, ValueError),
    ({"p_obs_given_absent": -0.1}, ValueError),
    ({"p_obs_given_absent": np.full(3, 0.1)}, ValueError),
    ({"p_obs_given_exists": np.nan}, ValueError),
    ({"model": "bayes"}, ValueError),
    ({"new_place": "sample"}, ValueError),
    ({"n_samples": 0}, ValueError),
    ({"smoothing": 1.5}, ValueError),
    ({"p_obs_given_exists": "x"}, TypeError),
])
def test_parameter_validation(kwargs, exc):
    with pytest.raises(exc):
        FabMap(random_tree(10, 16), **kwargs)


def test_tree_must_be_fitted():
    with pytest.raises(NotFittedError):
        FabMap(ChowLiuTree())
    with pytest.raises(TypeError):
        FabMap(np.zeros((4, 10)))


def test_degenerate_tree_is_rejected_with_advice():
    # an unsmoothed tree with p(z=1 | parent) = 1 and a perfect detector gives 0/0 terms
    tree = ChowLiuTree.from_arrays([-1, 0], [0.5, 1.0], [0.5, 1.0], [0.5, 1.0])
    with pytest.raises(ValueError, match="smoothing_eps"):
        FabMap(tree, p_obs_given_exists=1.0, p_obs_given_absent=0.0)
