"""Every place-map variant, built through the registry, honours the one PlaceMap protocol.

The protocol (fabplace.place_map): add / update_place / add_training / compare /
log_likelihood / localize / save + load behave alike in every variant; ``compare`` is
log p(Z | hypothesis) up to a per-query constant (``log_likelihood_offset``: 0 for FAB-MAP 1.0,
the empty-place score for FAB-MAP 2.0); the posterior does not depend on that constant; the
hierarchical, batch and online layers work over any variant.
"""
import numpy as np
import pytest

from fabplace.batch import compare_to_map
from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import FormatError
from fabplace.hierarchical import HierarchicalFabMap, build_cluster_fabmap
from fabplace.loop_closure import LoopClosureDetector
from fabplace.maps import VARIANTS, load_map, make_map, map_class
from fabplace.place_map import PlaceMap, place_match
from fabplace.posterior import log_posterior, posterior, smoothed_posterior

V = 24


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(11)
    common = rng.random(V) < 0.3
    X = (rng.random((260, V)) < np.where(common, 0.55, 0.12)).astype(np.uint8)
    return ChowLiuTree().fit(X[:150]), X[150:200], X[200:230], X[230:]  # tree, map, query, train


def build(variant, tree, M, T=None, **kw):
    fm = make_map(variant, tree, **kw)
    if T is not None:
        fm.add_training(T)
    fm.add(M, frame_ids=np.arange(M.shape[0]) * 10)
    return fm


# ------------------------------------------------------------------------ the registry
def test_registry_is_the_one_list_of_variants():
    from fabplace import choices
    from fabplace.config import SCHEMA
    from fabplace.evaluation import protocol

    assert VARIANTS == ("fabmap1", "fabmap2", "lut", "fbo")
    assert protocol.VARIANTS is VARIANTS
    # the names' one declaration (Base), which the configuration and the CLI offer
    assert choices.VARIANTS == VARIANTS and SCHEMA["fabmap"]["variant"].choices is choices.VARIANTS
    names = {v: map_class(v).__name__ for v in VARIANTS}
    assert names == {"fabmap1": "FabMap", "fabmap2": "FabMap2", "lut": "FabMapLUT",
                     "fbo": "FabMapFBO"}
    for v in VARIANTS:
        assert issubclass(map_class(v), PlaceMap) and map_class(v).variant == v
    with pytest.raises(ValueError, match="variant must be one of"):
        map_class("fabmap3")


def test_make_map_passes_parameters(data):
    tree = data[0]
    lut = make_map("lut", tree, precision=3, p_obs_given_exists=0.5)
    assert lut.precision == 3 and lut.p_obs_given_exists == 0.5
    assert lut.get_params()["precision"] == 3
    fbo = make_map("fbo", tree, rejection_threshold=1e-3)
    assert fbo.empty_like().rejection_threshold == 1e-3
    with pytest.raises(TypeError):
        make_map("fabmap2", tree, precision=3)  # not a FabMap2 parameter


def test_build_fabmap_is_the_registry(data):
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import build_fabmap

    for v in VARIANTS:
        fm = build_fabmap(data[0], resolve_config([f"fabmap.variant={v}"]))
        assert type(fm) is map_class(v) and fm.n_places == 0


def test_fabmap_fast_load_is_load_map(tmp_path, data):
    from fabplace.fabmap_fast import load

    tree, M, Q, _ = data
    for v in VARIANTS:
        path = build(v, tree, M).save(tmp_path / f"{v}.npz")
        a, b = load(path), load_map(path)
        assert type(a) is type(b) is map_class(v)
        np.testing.assert_array_equal(a.compare(Q), b.compare(Q))


# ------------------------------------------------------------------------ the protocol
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("new_place", ["mean_field", "sampled", None])
def test_every_variant_honours_the_protocol(tmp_path, data, variant, new_place):
    tree, M, Q, T = data
    fm = build(variant, tree, M, T if new_place == "sampled" else None, new_place=new_place,
               n_samples=20, random_state=5)
    n = M.shape[0]
    assert isinstance(fm, PlaceMap) and fm.n_places == n and fm.n_words == V
    assert fm.place_frames_ == [[10 * i] for i in range(n)]
    if new_place == "sampled":
        assert fm.training_indices_.shape == (20,)
    C = fm.compare(Q)
    assert C.shape == (Q.shape[0], 1 + n) and fm.n_places == n  # compare does not add
    np.testing.assert_array_equal(fm.compare(Q), C)
    np.testing.assert_array_equal(C[:, 0], fm.new_place_log_likelihood(Q))
    if new_place is None:
        assert np.all(C[:, 0] == -np.inf)
    ll = fm.log_likelihood(Q)
    np.testing.assert_array_equal(ll, C[:, 1:])
    np.testing.assert_array_equal(fm.log_likelihood(Q, places=np.arange(n)), C[:, 1:])
    if variant != "fbo":  # FBO's bail-out depends on which places compete
        sub = np.array([7, 2, 40])
        np.testing.assert_array_equal(fm.log_likelihood(Q, places=sub), C[:, 1 + sub])
    assert fm.log_likelihood_offset(Q).shape == (Q.shape[0],)
    # localize = the posterior of compare's row, bit for bit; add=True appends the query
    m = fm.localize(Q[0])
    np.testing.assert_array_equal(m.log_likelihood, C[0])
    prior = None if new_place is not None else np.r_[-np.inf, np.zeros(n)]
    np.testing.assert_array_equal(m.posterior, posterior(C[0], prior, smoothing=fm.smoothing))
    np.testing.assert_array_equal(m.log_posterior, log_posterior(C[0], prior))
    lp = np.log(np.linspace(0.1, 1.0, 1 + n))
    m2 = fm.localize(Q[1], add=True, frame_id=999, log_prior=lp)
    if new_place is not None:
        np.testing.assert_array_equal(m2.posterior, posterior(C[1], lp, smoothing=fm.smoothing))
    assert fm.n_places == n + 1 and fm.place_frames_[-1] == [999]
    fm.update_place(3, Q[2], frame_id=1000)
    assert fm.place_frames_[3] == [30, 1000]
    # save / load: the same class and the same answers, bit for bit
    back = load_map(fm.save(tmp_path / "m.npz"))
    assert type(back) is type(fm) and back.get_params() == fm.get_params()
    assert back.place_frames_ == fm.place_frames_
    np.testing.assert_array_equal(back.compare(Q), fm.compare(Q))
    np.testing.assert_array_equal(back.place_models(), fm.place_models())
    # an empty copy scores with the same model
    empty = fm.empty_like()
    assert type(empty) is type(fm) and empty.n_places == 0 and empty.same_model_as(fm)


@pytest.mark.parametrize("variant", VARIANTS)
def test_observation_checks_are_shared(data, variant):
    tree, M, Q, _ = data
    fm = build(variant, tree, M[:5])
    np.testing.assert_array_equal(fm.check_observations(Q[0]), Q[:1])
    with pytest.raises(ValueError, match="one observation"):
        fm.check_observation(Q[:2])
    with pytest.raises(ValueError, match="observations must be 1|must have shape"):
        fm.check_observations(Q[0], allow_1d=False)
    with pytest.raises(ValueError, match="words"):
        fm.compare(Q[:, :5])
    with pytest.raises(ValueError, match="binary"):
        fm.add(Q * 2)
    with pytest.raises(ValueError, match=r"places must lie in \[0, 5\)"):
        fm.log_likelihood(Q, places=[0, 5])
    with pytest.raises(ValueError, match="integer place indices"):
        fm.log_likelihood(Q, places=[0.5])
    with pytest.raises(ValueError, match="place must be an integer"):
        fm.update_place(5, Q[0])
    with pytest.raises(ValueError, match="frame_ids has 1 entries for 2"):
        fm.add(Q[:2], frame_ids=[1])
    assert fm.n_places == 5 and len(fm.place_frames_) == 5  # a refused add leaves no trace


# ------------------------------------------------------------------------ one meaning of compare
@pytest.mark.parametrize("model", ["chow_liu", "naive_bayes"])
@pytest.mark.parametrize("new_place", ["mean_field", "sampled"])
def test_compare_means_the_same_in_fabmap_and_fabmap2(data, model, new_place):
    """One-image places: FAB-MAP 1.0 and 2.0 are the same model; their compare rows differ
    by the per-query constant only, which log_likelihood_offset returns."""
    tree, M, Q, T = data
    kw = dict(model=model, new_place=new_place, n_samples=15, random_state=2)
    training = T if new_place == "sampled" else None
    f1, f2 = build("fabmap1", tree, M, training, **kw), build("fabmap2", tree, M, training, **kw)
    c1, c2 = f1.compare(Q), f2.compare(Q)
    np.testing.assert_array_equal(f1.log_likelihood_offset(Q), 0.0)
    off = f2.log_likelihood_offset(Q)
    assert np.all(off < -1.0)  # a real constant: log p(Z | empty place)
    np.testing.assert_allclose(c2 + off[:, None], c1, rtol=0, atol=1e-9)
    # log-likelihood ratios (between places, and against the new place) need no offset
    np.testing.assert_allclose(c2[:, 1:] - c2[:, 2:3], c1[:, 1:] - c1[:, 2:3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(c2 - c2[:, :1], c1 - c1[:, :1], rtol=0, atol=1e-9)
    # the posterior does not see the constant
    for k in range(Q.shape[0]):
        p1, p2 = f1.localize(Q[k]), f2.localize(Q[k])
        np.testing.assert_allclose(p2.posterior, p1.posterior, rtol=0, atol=1e-12)
        assert p1.best_place == p2.best_place
    np.testing.assert_array_equal(f2.baseline(Q), off)  # the FAB-MAP 2.0 names
    np.testing.assert_array_equal(f2.scores(Q), c2[:, 1:])
    np.testing.assert_array_equal(f2.new_place_score(Q), c2[:, 0])


def test_lut_and_fbo_scores_are_log_likelihoods(data):
    tree, M, Q, _ = data
    ex, lut, fbo = (build(v, tree, M) for v in ("fabmap1", "lut", "fbo"))
    c = ex.compare(Q)
    d = lut.compare(Q) - c
    assert np.all(d >= 0) and np.all(d < V * 1e-6) and np.any(d > 0)
    np.testing.assert_array_equal(lut.log_likelihood_offset(Q), 0.0)
    cf = fbo.compare(Q)
    best = np.argmax(c[:, 1:], axis=1)
    rows = np.arange(Q.shape[0])
    # the best place survives the bail-out here, with its exact log-likelihood
    np.testing.assert_allclose(cf[rows, 1 + best], c[rows, 1 + best], rtol=0, atol=1e-9)


def test_place_match_is_log_posterior_and_posterior_bit_for_bit():
    rng = np.random.default_rng(3)
    for _ in range(20):
        ll = rng.normal(-50, 20, 12)
        prior = np.where(rng.random(12) < 0.2, -np.inf, rng.normal(0, 1, 12))
        prior[1] = 0.0
        for lp in (None, prior):
            m = place_match(ll, lp, smoothing=0.97)
            np.testing.assert_array_equal(m.log_posterior, log_posterior(ll, lp))
            np.testing.assert_array_equal(m.posterior, posterior(ll, lp, smoothing=0.97))
            np.testing.assert_array_equal(
                smoothed_posterior(log_posterior(ll, lp), lp, smoothing=0.97), m.posterior)
    with pytest.raises(ValueError, match="smoothing"):
        smoothed_posterior(np.zeros(3), smoothing=2.0)


# ------------------------------------------------------------------------ same model
def test_same_model_as(data):
    tree, M, _, _ = data
    ex = build("fabmap1", tree, M)
    assert ex.same_model_as(build("lut", tree, M[:3]))  # the approximation is not the model
    assert ex.same_model_as(ex.empty_like(new_place=None))
    assert not ex.same_model_as(ex.empty_like(p_obs_given_exists=0.5))
    assert not ex.same_model_as(ex.empty_like(model="naive_bayes"))
    assert not ex.same_model_as(build("fabmap2", tree, M))  # another score offset
    assert not ex.same_model_as(M)
    f2 = build("fabmap2", tree, M)
    assert f2.same_model_as(f2.empty_like()) and f2.score_offset == "empty_place"


# ------------------------------------------------------------------------ layers over any variant
@pytest.mark.parametrize("variant", VARIANTS)
def test_hierarchical_fabmap_over_every_variant(data, variant):
    tree, M, Q, _ = data
    n = M.shape[0]
    # singletons, every cluster searched: the flat compare of the member map
    labels = np.random.default_rng(4).permutation(n) * 3
    flat = build(variant, tree, M)
    cf = build_cluster_fabmap(tree, M, labels, variant=variant)
    assert type(cf) is map_class(variant)
    for members in (M, flat):
        h = HierarchicalFabMap(cf, members, labels, top_k=n)
        assert type(h.member_fabmap) is map_class(variant)
        r = h.compare_hierarchical(Q)
        np.testing.assert_array_equal(r.log_likelihood, flat.compare(Q))
    # clusters of 5, top 2: members of the chosen clusters get the member map's own scores
    labels = np.arange(n) // 5
    cf = build_cluster_fabmap(tree, M, labels, variant=variant)
    if variant == "fabmap2":  # a cluster place ORs its members' words
        np.testing.assert_array_equal(cf.place_models([1])[0], M[5:10].max(axis=0))
    h = HierarchicalFabMap(cf, flat, labels, top_k=2)
    r = h.compare_hierarchical(Q)
    C = cf.compare(Q)
    for i in range(Q.shape[0]):
        chosen = np.argsort(-C[i, 1:], kind="stable")[:2]
        np.testing.assert_array_equal(r.clusters[i], chosen)
        mem = np.flatnonzero(np.isin(labels, chosen))
        np.testing.assert_array_equal(np.flatnonzero(np.isfinite(r.log_likelihood[i, 1:])), mem)
        np.testing.assert_array_equal(r.log_likelihood[i, 1 + mem],
                                      flat.log_likelihood(Q[i], places=mem)[0])
        assert r.log_likelihood[i, 0] == C[i, 0]
        m = h.localize(Q[i])
        assert m.place == r.place[i] and 0 < m.probability <= 1
        np.testing.assert_allclose(m.match.posterior.sum(), 1.0)


def test_hierarchical_fabmap_refuses_mixed_score_scales(data):
    tree, M, _, _ = data
    labels = np.arange(M.shape[0]) // 5
    cf = build_cluster_fabmap(tree, M, labels, variant="fabmap2")
    with pytest.raises(ValueError, match="observation models"):
        HierarchicalFabMap(cf, build("fabmap1", tree, M), labels)
    with pytest.raises(TypeError, match="place map"):
        HierarchicalFabMap(M, M, labels)


@pytest.mark.parametrize("variant", VARIANTS)
def test_batch_and_loop_closure_over_every_variant(data, variant):
    tree, M, Q, _ = data
    fm = build(variant, tree, M)
    r = compare_to_map(fm, Q)
    np.testing.assert_array_equal(r.log_likelihood, fm.compare(Q))
    np.testing.assert_array_equal(r.posterior, posterior(fm.compare(Q), smoothing=fm.smoothing))
    det = LoopClosureDetector(make_map(variant, tree), window=2, geometric_verification=False)
    for i in range(25):
        z = M[i % 12]
        res = det.process(z)
        # the frame is still queued: the map is the one it was scored against
        ref = det.fabmap.localize(z)
        np.testing.assert_array_equal(res.log_posterior, ref.log_posterior)
        assert res.new_place_probability == ref.new_place_probability
        if res.best_place >= 0:
            assert res.probability == ref.posterior[1 + res.best_place]


def test_load_map_refuses_an_unknown_variant(tmp_path, data):
    from fabplace.fabmap import _KIND, FORMAT_VERSION
    from fabplace.io import load_npz, save_npz

    path = build("fabmap1", data[0], data[1]).save(tmp_path / "m.npz")
    arrays, header = load_npz(path, _KIND, max_version=FORMAT_VERSION)
    save_npz(path, _KIND, arrays, format_version=FORMAT_VERSION,
             params=dict(header["params"], variant="fabmap2"))  # not a place_map variant
    with pytest.raises(FormatError, match="unknown FAB-MAP variant"):
        load_map(path)
