"""openFABMAP's LUT and fast bail-out variants (fabplace.fabmap_fast, fabplace._kernels.fast).

Oracles: openFABMAP's own LUT / FBO outputs (the vendored tests/data/openfabmap-fixture), the exact
FabMap, pure-Python re-implementations of openFABMAP's two algorithms written here, and the
analytic properties of the bail-out bound.
"""
import math
import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import logsumexp

from fabplace._kernels.fast import (
    _bennett,
    _fbo_log_likelihood,
    _fbo_log_likelihood_parallel,
    _fbo_log_likelihood_serial,
    _limit_bisection,
    _lut_log_likelihood,
    _lut_log_likelihood_parallel,
    _lut_log_likelihood_serial,
)
from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import FormatError
from fabplace.fabmap import FabMap
from fabplace.fabmap_fast import FabMapFBO, FabMapLUT, load
from fabplace.posterior import posterior
from helpers import load_fixture as _fixture
from helpers import correlated_random_tree as random_tree
from helpers import random_obs as binary
from naive import location_model_bruteforce

MODELS = ["chow_liu", "naive_bayes"]


def revisits(P, n, rng, keep=0.7, noise=0.03):
    src = rng.integers(0, P.shape[0], n)
    Q = (P[src] & (rng.random((n, P.shape[1])) < keep)).astype(np.uint8)
    return Q | (rng.random(Q.shape) < noise).astype(np.uint8), src


def build(cls, tree, places, *, updates=(), rng=None, **kw):
    fm = cls(tree, **kw)
    fm.add(places)
    for i in updates:
        fm.update_place(i, binary(1, tree.n_words_, rng)[0])
    return fm


# ------------------------------------------------------------- pure-Python references
def lut_reference(fm, Z, models, precision):
    """openFABMAP's LUT sum, term by term: -10^-p * sum_q -(int)(log f * 10^p)."""
    scale = 10.0 ** precision
    V = Z.shape[1]
    out = np.empty((Z.shape[0], models.shape[0]))
    for k, z in enumerate(Z.astype(np.intp)):
        t = fm._tables[np.arange(V), z, z[fm._kernel_parent]]  # (V, 2)
        f = t[None, :, 0] * (1.0 - models) + t[None, :, 1] * models
        for i in range(models.shape[0]):
            ints = [-int(math.log(x) * scale) for x in f[i]]
            out[k, i] = -(10.0 ** -precision) * float(sum(ints))
    return out


def bennett_reference(v, m, delta):
    x = delta * m / v
    f = math.asinh(x)
    return math.exp((v / m**2) * (math.cosh(f) - 1.0 - x * f))


def bisection_reference(v, m, psgd, start, its):
    lo, hi = 0.0, start
    lo_val = (bennett_reference(v, m, lo) if v > 0 else math.nan) - psgd
    for _ in range(its):
        mid = 0.5 * (lo + hi)
        mid_val = (bennett_reference(v, m, mid) if v > 0 else math.nan) - psgd
        if lo_val * mid_val > 0:
            lo, lo_val = mid, mid_val
        else:
            hi = mid
    return 0.5 * (lo + hi)


def fbo_word_stats(fm, z, *, rt, psgd, start, its):
    """openFABMAP's setWordStatistics: order, d_q, and delta_j for every position."""
    tree = fm.tree
    V = z.size
    z = z.astype(np.intp)
    zp = z[fm._kernel_parent]
    pzge = np.full(V, fm.p_obs_given_exists, dtype=float)
    pzgne = np.full(V, fm.p_obs_given_absent, dtype=float)
    pi1 = location_model_bruteforce(tree.p_, [np.ones(V)], pzge, pzgne)
    pi0 = location_model_bruteforce(tree.p_, [np.zeros(V)], pzge, pzgne)
    info = []
    for q in range(V):
        c = tree.p_[q] if tree.parent_[q] < 0 else (
            tree.p_given_parent_present_[q] if zp[q] else tree.p_given_parent_absent_[q])
        info.append(c if z[q] else 1.0 - c)
    order = sorted(range(V), key=lambda q: info[q])  # stable, like std::multiset

    def term(q, pi):
        t = fm._tables[q, z[q], zp[q]]
        return math.log(t[0] * (1.0 - pi) + t[1] * pi)

    d = np.array([term(q, pi1[q]) - term(q, pi0[q]) for q in range(V)])
    vs, ms, v, m = [0.0] * V, [0.0] * V, 0.0, 0.0
    for j in range(V - 1, -1, -1):
        q = order[j]
        v += d[q] ** 2 * 2 * (tree.p_[q] - tree.p_[q] ** 2)
        m = max(m, abs(d[q]))
        vs[j], ms[j] = v, m
    delta = [max(bisection_reference(vs[j], ms[j], psgd, start, its), -math.log(rt))
             for j in range(V)]
    return order, d, np.array(delta), term


def fbo_reference(fm, z, models, *, rt, psgd, start, its):
    """openFABMAP's FabMapFBO::getLikelihoods, transcribed with Python lists."""
    order, _, delta, term = fbo_word_stats(fm, z, rt=rt, psgd=psgd, start=start, its=its)
    lik = [0.0] * models.shape[0]
    alive = list(range(models.shape[0]))
    bailed = set()
    best = -math.inf
    for j, q in enumerate(order):
        best = -math.inf
        for i in alive:
            lik[i] += term(q, models[i, q])
            best = max(best, lik[i])
        if len(alive) == 1:
            continue
        for i in list(alive):
            if best - lik[i] > delta[j]:
                alive.remove(i)
                bailed.add(i)
    return np.array([best + math.log(rt) if i in bailed else lik[i] for i in range(len(lik))])


# ------------------------------------------------------------------ openFABMAP fixture
@pytest.fixture(scope="module")
def fixture_tree():
    return ChowLiuTree.from_openfabmap(_fixture("tree.npy"))


@pytest.mark.oracle
@pytest.mark.parametrize("variant", ["lut", "fbo"])
@pytest.mark.parametrize("run,model", [("chowliu_meanfield", "chow_liu"),
                                       ("naive_meanfield", "naive_bayes")])
def test_reproduces_openfabmap_fixture(fixture_tree, run, model, variant):
    # openFABMAP "all" mode: query i against the new place and rows 0..i-1, then add row i
    cls = FabMapLUT if variant == "lut" else FabMapFBO
    fm = cls(fixture_tree, p_obs_given_exists=0.39, p_obs_given_absent=0.0, model=model)
    test = _fixture("test.npy")
    n = test.shape[0]
    ll = np.full((n, n + 1), np.nan)
    prob = np.zeros((n, n + 1))
    for i in range(n):
        if i % 2:
            m = fm.localize(test[i], add=True)
            ll[i, : i + 1], prob[i, : i + 1] = m.log_likelihood, m.posterior
        else:
            ll[i, : i + 1] = fm.compare(test[i])[0]
            prob[i, : i + 1] = posterior(ll[i, : i + 1], smoothing=fm.smoothing)
            fm.add(test[i])
    ref = _fixture(f"{run}.{variant}.loglik.npy")
    exact = _fixture(f"{run}.fabmap1.loglik.npy")
    np.testing.assert_array_equal(np.isnan(ll), np.isnan(ref))
    # the new place (column 0) is exact in every variant, as in openFABMAP
    np.testing.assert_allclose(ll[:, 0], exact[:, 0], rtol=0, atol=1e-9)
    if variant == "lut":
        # integer sums of the same integer table: bit-identical (measured: max diff 0.0)
        np.testing.assert_array_equal(ll[:, 1:], ref[:, 1:])
    else:
        # same bail-out decisions; survivors differ by summation rounding (measured 4e-14)
        np.testing.assert_allclose(ll[:, 1:], ref[:, 1:], rtol=0, atol=1e-9)
        bailed = np.abs(ref - exact)[:, 1:] > 1e-6
        assert bailed.sum() > 1000 and (~bailed & ~np.isnan(ref[:, 1:])).sum() > 1000
    np.testing.assert_allclose(prob, _fixture(f"{run}.{variant}.prob.npy"), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- LUT
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("precision", [0, 3, 6])
def test_lut_within_quantisation_bound_of_exact(model, precision):
    V = 60
    rng = np.random.default_rng(precision)
    tree = random_tree(V, 3)
    P = binary(80, V, rng)
    kw = dict(p_obs_given_absent=0.005, model=model)
    exact = build(FabMap, tree, P, updates=(3, 3, 50), rng=np.random.default_rng(1), **kw)
    lut = build(FabMapLUT, tree, P, updates=(3, 3, 50), rng=np.random.default_rng(1),
                precision=precision, **kw)
    Z = binary(7, V, rng)
    diff = lut.compare(Z) - exact.compare(Z)
    assert np.all(diff[:, 1:] >= -1e-9)  # truncation toward zero only ever raises log p
    assert np.all(diff[:, 1:] < V * 10.0 ** -precision + 1e-9)
    np.testing.assert_allclose(diff[:, 0], 0.0, atol=1e-9)  # mean-field new place is exact
    if precision == 6:
        assert np.max(diff) > 0  # it does quantise


@pytest.mark.parametrize("model", MODELS)
def test_lut_kernel_equals_references(model):
    V = 25
    rng = np.random.default_rng(11)
    tree = random_tree(V, 5)
    fm = build(FabMapLUT, tree, binary(30, V, rng), updates=(4, 9), rng=rng, model=model,
               precision=5)
    Z = binary(4, V, rng)
    models = fm._buf[: fm.n_places]  # writable, as FabMap passes it (one numba signature)
    codes, binary_rows = fm._codes_for(models)
    assert binary_rows.sum() == 28  # the two updated places take the term-by-term path
    args = (Z, fm._kernel_parent, fm._tables, fm._itable, fm._impossible, codes, binary_rows,
            models, fm._scale, fm._inv_scale)
    ref = lut_reference(fm, Z, models, 5)
    np.testing.assert_array_equal(_lut_log_likelihood(*args), ref)  # the py_func
    np.testing.assert_array_equal(_lut_log_likelihood_serial(*args), ref)
    np.testing.assert_array_equal(_lut_log_likelihood_parallel(*args), ref)
    np.testing.assert_array_equal(fm.log_likelihood(Z), ref)


def test_lut_zero_probability_gives_minus_inf():
    # p(z=1|e=0) = 0 and a root with prior 0: observing that word is impossible everywhere
    V = 6
    parent = np.array([-1, 0, 0, 1, 1, 2])
    p = np.array([0.0, 0.3, 0.4, 0.2, 0.5, 0.3])
    tree = ChowLiuTree.from_arrays(parent, p, np.clip(p + 0.2, 0, 0.9), p * 0.5)
    kw = dict(p_obs_given_absent=0.0, model="naive_bayes")
    exact = FabMap(tree, **kw)
    lut = FabMapLUT(tree, **kw)
    P = np.array([[0, 1, 0, 1, 0, 1], [0, 0, 1, 1, 1, 0]], dtype=np.uint8)
    exact.add(P)
    lut.add(P)
    z = np.array([[1, 1, 0, 0, 0, 0], [0, 1, 0, 1, 0, 0]], dtype=np.uint8)
    with np.errstate(divide="ignore"):
        ref = exact.log_likelihood(z)
    got = lut.log_likelihood(z)
    np.testing.assert_array_equal(np.isneginf(got), np.isneginf(ref))
    assert np.isneginf(got[0]).all() and np.isfinite(got[1]).all()
    assert np.all(np.abs(got[1] - ref[1]) < V * 1e-6)


def test_lut_sampled_new_place_uses_the_table():
    V = 30
    rng = np.random.default_rng(2)
    tree = random_tree(V, 8)
    train = binary(40, V, rng)
    lut = FabMapLUT(tree, new_place="sampled", random_state=0).add_training(train)
    lut.add(binary(5, V, rng))
    Z = binary(3, V, rng)
    ll = lut.compare(Z)
    samples = lut_reference(lut, Z, np.ascontiguousarray(lut.sample_models_), 6)
    np.testing.assert_allclose(ll[:, 0], logsumexp(samples, axis=1) - np.log(40), atol=1e-12)


# ----------------------------------------------------------------------------- FBO
def test_bennett_bound_decreases_in_delta():
    deltas = np.linspace(0.0, 80.0, 401)
    for v, m in [(0.5, 0.3), (5.0, 1.0), (40.0, 2.5), (300.0, 4.0)]:
        B = np.array([_bennett(v, m, d) for d in deltas])
        assert B[0] == 1.0
        live = B > 1e-300  # below that it underflows to 0
        assert np.all(np.diff(B[live]) < 0)
        assert np.all(np.diff(B) <= 0)
        np.testing.assert_allclose([_bennett.py_func(v, m, d) for d in deltas[::40]],
                                   B[::40], rtol=1e-12)
        np.testing.assert_allclose([bennett_reference(v, m, d) for d in deltas[::40]],
                                   B[::40], rtol=1e-9)


@pytest.mark.parametrize("psgd", [1e-6, 1e-3, 1e-12])
def test_bisection_hits_the_target_within_its_resolution(psgd):
    start, its = 512.0, 9
    for v, m in [(0.5, 0.3), (5.0, 1.0), (40.0, 2.5), (300.0, 4.0), (2000.0, 6.0)]:
        def log_b(d):  # log B without the underflow of B itself
            x = d * m / v
            return (v / m**2) * (math.sqrt(1.0 + x * x) - 1.0 - x * math.asinh(x))

        root = brentq(lambda d: log_b(d) - math.log(psgd), 1e-9, start, xtol=1e-13)
        got = _limit_bisection(v, m, psgd, start, its)
        assert abs(got - root) <= start / 2**its
        assert abs(got - root) <= start / 2 ** (its + 1)  # the midpoint of the last bracket
        assert _limit_bisection.py_func(v, m, psgd, start, its) == got
        finer = _limit_bisection(v, m, psgd, start, 40)
        assert abs(finer - root) < 1e-9
    # openFABMAP's 0/0 (no variance left): NaN bounds, the bracket collapses to the left
    assert _limit_bisection(0.0, 0.0, psgd, start, its) == start / 2 ** (its + 1)


@pytest.mark.parametrize("model,V,n,rt", [("chow_liu", 30, 40, 1e-3),
                                           ("naive_bayes", 30, 40, 1e-3),
                                           ("chow_liu", 150, 60, 1e-6)])
def test_fbo_kernel_equals_python_transcription(model, V, n, rt):
    rng = np.random.default_rng(7)
    tree = random_tree(V, 2)
    P = binary(n, V, rng)
    fm = build(FabMapFBO, tree, P, updates=(5,), rng=rng, model=model,
               p_obs_given_exists=0.6, p_obs_given_absent=0.01, rejection_threshold=rt)
    Z, _ = revisits(P, 6, rng)
    models = fm._buf[: fm.n_places]  # writable, as FabMap passes it (one numba signature)
    codes, binary_rows = fm._codes_for(models)
    args = (Z, fm._kernel_parent, fm._tables, fm._ltab, fm._dtab, fm._cand_q, fm._cand_s,
            fm._pvar, codes, binary_rows, models, fm._log_rt, fm.psgd, fm.bisection_start,
            fm.bisection_iterations)
    ref = np.array([fbo_reference(fm, z, models, rt=rt, psgd=1e-6, start=512.0, its=9)
                    for z in Z])
    got = _fbo_log_likelihood_serial(*args)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(_fbo_log_likelihood_parallel(*args), got)
    if V <= 30:  # the pure-Python kernel is slow
        np.testing.assert_allclose(_fbo_log_likelihood(*args), got, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fm.log_likelihood(Z), got)
    ex = FabMap._kernel(fm, Z, models)  # the exact kernel on the same map
    bailed = np.abs(got - ex) > 1e-9
    assert 0 < bailed.sum() < bailed.size  # both paths are exercised
    # a bailed-out place gets best + ln(rejection threshold)
    expected = np.broadcast_to(got.max(1, keepdims=True) + math.log(rt), got.shape)
    np.testing.assert_allclose(got[bailed], expected[bailed], rtol=0, atol=1e-12)


@pytest.mark.parametrize("model", MODELS)
def test_fbo_with_tiny_thresholds_is_exact(model):
    V = 40
    rng = np.random.default_rng(4)
    tree = random_tree(V, 6)
    P = binary(50, V, rng)
    kw = dict(model=model, p_obs_given_absent=0.005)
    exact = build(FabMap, tree, P, updates=(1, 7), rng=np.random.default_rng(3), **kw)
    fbo = build(FabMapFBO, tree, P, updates=(1, 7), rng=np.random.default_rng(3),
                rejection_threshold=1e-300, psgd=1e-300, **kw)
    Z, _ = revisits(P, 8, rng)
    for z in Z:  # the whole possible swing stays below -ln(1e-300) = 690.8: no bail-out
        _, d, _, _ = fbo_word_stats(fbo, z, rt=1e-300, psgd=1e-300, start=512.0, its=9)
        assert np.abs(d).sum() < -math.log(1e-300)
    np.testing.assert_allclose(fbo.compare(Z), exact.compare(Z), rtol=0, atol=1e-9)


def test_fbo_keeps_the_exact_best_when_its_margin_exceeds_the_bound():
    # The exact best i* is dropped at word j only if a rival leads it by > delta_j then;
    # the remaining words can move their difference by at most R_j = sum_{k > j} |d_k|, so a
    # final margin >= max_j (R_j - delta_j) makes that impossible.
    V = 30
    rng = np.random.default_rng(12)
    tree = random_tree(V, 9, lo=0.05, hi=0.4)
    P = binary(30, V, rng, density=0.2)
    kw = dict(p_obs_given_exists=0.8, p_obs_given_absent=0.02)
    exact = build(FabMap, tree, P, **kw)
    fbo = build(FabMapFBO, tree, P, **kw)
    Z, _ = revisits(P, 100, rng, keep=0.95, noise=0.01)
    ex, got = exact.log_likelihood(Z), fbo.log_likelihood(Z)
    qualified = 0
    for k, z in enumerate(Z):
        order, d, delta, _ = fbo_word_stats(fbo, z, rt=1e-6, psgd=1e-6, start=512.0, its=9)
        rest = np.concatenate([np.cumsum(np.abs(d[order])[::-1])[::-1][1:], [0.0]])
        bound = max(0.0, float(np.max(rest - delta)))
        top2 = np.sort(ex[k])[-2:]
        if top2[1] - top2[0] > bound + 1e-9:
            qualified += 1
            best = int(np.argmax(ex[k]))
            assert int(np.argmax(got[k])) == best
            assert got[k, best] == pytest.approx(ex[k, best], abs=1e-9)
    assert qualified >= 30
    assert np.mean(np.abs(got - ex) > 1e-9) > 0.3  # with many places bailed out


def test_fbo_sampled_new_place_bails_out_among_samples():
    V = 30
    rng = np.random.default_rng(5)
    tree = random_tree(V, 1)
    train = binary(60, V, rng)
    fbo = FabMapFBO(tree, new_place="sampled", random_state=0, rejection_threshold=1e-2)
    fbo.add_training(train)
    fbo.add(binary(4, V, rng))
    Z, _ = revisits(train, 3, rng)
    samples = np.ascontiguousarray(fbo.sample_models_)
    ref = np.array([fbo_reference(fbo, z, samples, rt=1e-2, psgd=1e-6, start=512.0, its=9)
                    for z in Z])
    np.testing.assert_allclose(fbo.compare(Z)[:, 0], logsumexp(ref, axis=1) - np.log(60),
                               atol=1e-10)


# ------------------------------------------------------------------- API, caches, io
@pytest.mark.parametrize("cls", [FabMapLUT, FabMapFBO])
def test_state_codes_follow_map_changes(cls):
    V = 20
    rng = np.random.default_rng(9)
    tree = random_tree(V, 4)
    kw = dict(rejection_threshold=1e-300, psgd=1e-300) if cls is FabMapFBO else {}
    fm = cls(tree, **kw)
    exact = FabMap(tree)
    Z = binary(3, V, rng)
    assert fm.compare(Z).shape == (3, 1)  # empty map: only the new place
    assert fm.compare(np.zeros((0, V), np.uint8)).shape == (0, 1)
    tol = V * 1e-6 if cls is FabMapLUT else 1e-9
    for step in range(4):  # interleave adds, updates and queries: the cache must keep up
        P = binary(30, V, rng)
        fm.add(P)
        exact.add(P)
        z = binary(1, V, rng)[0]
        fm.update_place(step, z)
        exact.update_place(step, z)
        np.testing.assert_allclose(fm.compare(Z), exact.compare(Z), rtol=0, atol=tol)
    codes, b = fm._codes_for(fm._buf[: fm.n_places])
    assert b.sum() == fm.n_places - 4


@pytest.mark.parametrize("cls,params", [
    (FabMapLUT, {"precision": 4}),
    (FabMapFBO, {"rejection_threshold": 1e-4, "psgd": 1e-5, "bisection_start": 256.0,
                 "bisection_iterations": 12}),
])
def test_save_load_round_trip(tmp_path, cls, params):
    V = 25
    rng = np.random.default_rng(1)
    tree = random_tree(V, 7)
    fm = cls(tree, new_place="sampled", random_state=3, **params)
    fm.add_training(binary(20, V, rng))
    fm.add(binary(12, V, rng))
    fm.update_place(2, binary(1, V, rng)[0])
    Z = binary(4, V, rng)
    path = fm.save(tmp_path / "map")
    assert path.suffix == ".npz" and not list(tmp_path.glob(".*"))  # no temporary left
    for back in (load(path), cls.load(path)):
        assert type(back) is cls and back.variant == cls.variant
        for k, v in params.items():
            assert getattr(back, k) == v
        np.testing.assert_array_equal(back.compare(Z), fm.compare(Z))
    # a saved map never silently changes its answers: FabMap.load refuses it, load_map
    # restores the variant
    with pytest.raises(FormatError, match="load_map"):
        FabMap.load(path)
    from fabplace.maps import load_map

    again = load_map(path)
    assert type(again) is cls
    np.testing.assert_array_equal(again.compare(Z), fm.compare(Z))
    other = FabMapFBO if cls is FabMapLUT else FabMapLUT
    with pytest.raises(FormatError, match="use fabplace.fabmap_fast.load"):
        other.load(path)


def test_load_plain_fabmap_file(tmp_path):
    V = 15
    rng = np.random.default_rng(2)
    tree = random_tree(V, 3)
    fm = FabMap(tree)
    fm.add(binary(6, V, rng))
    path = fm.save(tmp_path / "exact.npz")
    assert type(load(path)) is FabMap
    lut = FabMapLUT.load(path)
    assert type(lut) is FabMapLUT and lut.precision == 6
    Z = binary(2, V, rng)
    assert np.all(np.abs(lut.compare(Z) - fm.compare(Z)) < V * 1e-6)
    with pytest.raises(FormatError):
        load(tmp_path / "missing.npz")


def test_localize_and_repr():
    V = 20
    rng = np.random.default_rng(3)
    tree = random_tree(V, 2)
    for cls in (FabMapLUT, FabMapFBO):
        fm = cls(tree)
        P = binary(10, V, rng)
        fm.add(P)
        m = fm.localize(P[4], add=True)
        assert m.posterior.shape == (11,) and m.posterior.sum() == pytest.approx(1.0)
        assert int(np.argmax(m.posterior)) == 5  # place 4 (column 0 is the new place)
        assert fm.n_places == 11
        assert repr(fm).startswith(cls.__name__) and cls.variant in ("lut", "fbo")
        assert isinstance(fm, FabMap)


@pytest.mark.parametrize("kw", [
    {"precision": -1}, {"precision": 10}, {"precision": 2.5}, {"precision": True},
    {"precision": "6"},
])
def test_invalid_lut_params(kw):
    with pytest.raises(ValueError, match="precision"):
        FabMapLUT(random_tree(5, 0), **kw)


@pytest.mark.parametrize("kw,name", [
    ({"rejection_threshold": 0.0}, "rejection_threshold"),
    ({"rejection_threshold": 1.0}, "rejection_threshold"),
    ({"rejection_threshold": float("nan")}, "rejection_threshold"),
    ({"rejection_threshold": "1e-6"}, "rejection_threshold"),
    ({"psgd": 0.0}, "psgd"), ({"psgd": 1.5}, "psgd"), ({"psgd": True}, "psgd"),
    ({"bisection_start": 0.0}, "bisection_start"),
    ({"bisection_start": float("inf")}, "bisection_start"),
    ({"bisection_iterations": -1}, "bisection_iterations"),
    ({"bisection_iterations": 2.0}, "bisection_iterations"),
])
def test_invalid_fbo_params(kw, name):
    with pytest.raises(ValueError, match=name):
        FabMapFBO(random_tree(5, 0), **kw)


@pytest.mark.parametrize("cls", [FabMapLUT, FabMapFBO])
def test_pickle_round_trip(cls):
    import pickle

    V = 12
    rng = np.random.default_rng(6)
    fm = cls(random_tree(V, 1))
    fm.add(binary(5, V, rng))
    Z = binary(2, V, rng)
    before = fm.compare(Z)
    back = pickle.loads(pickle.dumps(fm))
    np.testing.assert_array_equal(back.compare(Z), before)
    back.add(binary(1, V, rng))  # the restored lock and caches work
    assert back.compare(Z).shape == (2, 7)


@pytest.mark.parametrize("variant,vparams,match", [
    ("xyz", {"precision": 6}, "unknown FAB-MAP variant"),
    ("lut", {"precision": 99}, "invalid lut parameters"),
    ("lut", None, "no variant_params"),
])
def test_load_rejects_bad_variant_headers(tmp_path, variant, vparams, match):
    from fabplace.fabmap import _KIND, FORMAT_VERSION
    from fabplace.io import load_npz, save_npz

    fm = FabMapLUT(random_tree(8, 0))
    fm.add(binary(3, 8, np.random.default_rng(0)))
    path = fm.save(tmp_path / "m.npz")
    arrays, header = load_npz(path, _KIND, max_version=FORMAT_VERSION)
    params = dict(header["params"], variant=variant, variant_params=vparams)
    save_npz(path, _KIND, arrays, format_version=FORMAT_VERSION, params=params)
    with pytest.raises(FormatError, match=match):
        load(path)
