"""fabplace's exact FAB-MAP 1.0 against outputs of the C++ openFABMAP (external oracle).

The fixture is vendored in tests/data/openfabmap-fixture: its README.md says what each file holds,
PROVENANCE.md how it was produced, and MANIFEST.sha256 pins every byte (checked below).
"""
import hashlib

import numpy as np
import pytest

from fabplace.chow_liu import (
    ChowLiuTree,
    _orient,
    _smoothed,
    _spanning_forest_networkx,
    mutual_information,
)
from fabplace.fabmap import FabMap
from fabplace.posterior import posterior
from helpers import OPENFABMAP_FIXTURE as FIXTURE
from naive import fabmap_posteriors_bruteforce, mutual_information_openfabmap, undirected_edges

pytestmark = pytest.mark.oracle

RUNS = {
    "chowliu_meanfield.fabmap1": dict(model="chow_liu", p_obs_given_absent=0.0),
    "naive_meanfield.fabmap1": dict(model="naive_bayes", p_obs_given_absent=0.0),
    "chowliu_meanfield_pzgne0.005.fabmap1": dict(model="chow_liu", p_obs_given_absent=0.005),
}


def _load(name):
    return np.load(FIXTURE / name)


@pytest.fixture(scope="module")
def tree():
    return ChowLiuTree.from_openfabmap(_load("tree.npy"))


def _run_all_mode(fm, test, *, use_localize=False):
    """openFABMAP "all" mode: query i against the new place and rows 0..i-1, then add row i."""
    n = test.shape[0]
    ll = np.full((n, n + 1), np.nan)
    prob = np.zeros((n, n + 1))
    for i in range(n):
        if use_localize:
            m = fm.localize(test[i], add=True)
            ll[i, : i + 1], prob[i, : i + 1] = m.log_likelihood, m.posterior
        else:
            row = fm.compare(test[i])[0]
            ll[i, : i + 1], prob[i, : i + 1] = row, posterior(row, smoothing=fm.smoothing)
            fm.add(test[i])
    return ll, prob


def test_vendored_fixture_matches_manifest():
    """Every file of the vendored fixture is listed in MANIFEST.sha256 with its hash, and no
    listed file is missing: a changed, added or lost byte fails here, not in an oracle."""
    lines = (FIXTURE / "MANIFEST.sha256").read_text().splitlines()
    listed = {name: digest for digest, name in (line.split("  ", 1) for line in lines if line)}
    present = {p.name for p in FIXTURE.iterdir()} - {"MANIFEST.sha256", "PROVENANCE.md"}
    assert set(listed) == present, f"not in manifest: {sorted(present - set(listed))}, " \
        f"missing: {sorted(set(listed) - present)}"
    wrong = [name for name, digest in listed.items()
             if hashlib.sha256((FIXTURE / name).read_bytes()).hexdigest() != digest]
    assert not wrong, f"fixture files differ from MANIFEST.sha256: {wrong}"
    # the inputs and outputs the oracle tests read, with the README's shapes
    assert len(listed) == 21 and "README.md" in listed
    assert np.load(FIXTURE / "tree.npy").shape == (4, 200)
    assert np.load(FIXTURE / "test.npy").shape == (160, 200)
    assert np.load(FIXTURE / "chowliu_sampled.fabmap2.prob.npy").shape == (160, 161)


def test_bruteforce_reference_reproduces_openfabmap(tree):
    """The term-by-term reference other tests trust (naive.fabmap_posteriors_bruteforce) is
    itself checked against openFABMAP, on the first rows of the sequence."""
    k = 14
    ours = fabmap_posteriors_bruteforce(_load("test.npy")[:k], tree, pzge=0.39, pzgne=0.0)
    ref = np.nan_to_num(_load("chowliu_meanfield.fabmap1.prob.npy")[:k, : k + 1], nan=0.0)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_tree_round_trip(tree):
    raw = _load("tree.npy")
    np.testing.assert_array_equal(tree.to_openfabmap(), raw)
    assert tree.n_words_ == 200
    assert np.flatnonzero(tree.parent_ < 0).tolist() == [122]  # README: word 122 is the root


@pytest.mark.parametrize("name", list(RUNS))
def test_fabmap1_matches_openfabmap(tree, name):
    ref_ll = _load(f"{name}.loglik.npy")
    ref_p = _load(f"{name}.prob.npy")
    test = _load("test.npy")
    fm = FabMap(tree, p_obs_given_exists=0.39, new_place="mean_field", **RUNS[name])
    ll, prob = _run_all_mode(fm, test, use_localize=name.startswith("chowliu_meanfield."))
    np.testing.assert_array_equal(np.isnan(ll), np.isnan(ref_ll))
    np.testing.assert_allclose(ll, ref_ll, rtol=0, atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(prob, ref_p, rtol=0, atol=1e-12)
    assert fm.n_places == test.shape[0]


def test_sampled_new_place_matches_fabmap2(tree):
    # openFABMAP's FabMap2 scores are the exact log-likelihood minus a per-query constant, and
    # its sampled new-place term is the mean likelihood over all training rows (what we compute
    # with n_samples >= 120), so the posteriors agree up to rounding. Measured: max |dp| 4e-14
    # and a per-row spread of the log-likelihood offset of 3e-14; asserted with margin.
    ref_ll = _load("chowliu_sampled.fabmap2.loglik.npy")
    ref_p = _load("chowliu_sampled.fabmap2.prob.npy")
    test, train = _load("test.npy"), _load("train.npy")
    fm = FabMap(tree, p_obs_given_exists=0.39, p_obs_given_absent=0.0, new_place="sampled",
                n_samples=3000, random_state=0).add_training(train)
    np.testing.assert_array_equal(fm.training_indices_, np.arange(120))
    ll, prob = _run_all_mode(fm, test)
    np.testing.assert_allclose(prob, ref_p, rtol=0, atol=1e-12)
    offset = ll - ref_ll  # constant along each row
    spread = np.nanmax(offset, axis=1) - np.nanmin(offset, axis=1)
    assert spread.max() < 1e-10


def test_fast_variants_are_close_but_not_exact(tree):
    # openFABMAP's LUT rounds each log term; our exact values sit within its rounding error
    ref = _load("chowliu_meanfield.lut.loglik.npy")
    exact = _load("chowliu_meanfield.fabmap1.loglik.npy")
    test = _load("test.npy")
    ll, _ = _run_all_mode(FabMap(tree, p_obs_given_exists=0.39, p_obs_given_absent=0.0), test)
    diff = np.nanmax(np.abs(ll - ref))
    assert 0 < diff < 200 * 1e-6  # at most 1e-6 per word (V = 200)
    np.testing.assert_allclose(ll, exact, atol=1e-9, equal_nan=True)


def test_openfabmap_tree_rebuilt_from_its_own_mutual_information():
    # openFABMAP's tree.npy follows from train.npy by: its MI (smoothed marginals, raw joints),
    # edges with MI > 0.0005, Kruskal, root = first endpoint of the best edge, BFS orientation,
    # and 0.98 n / t + 0.01 smoothing. Our spanning-forest/orientation code reproduces it exactly.
    raw = _load("tree.npy")
    X = _load("train.npy")
    mi = mutual_information_openfabmap(X)
    mi_kept = np.where(mi > 0.0005, mi, 0.0)
    edges = _spanning_forest_networkx(mi_kept, np.nextafter(0.0, 1.0))
    parent, _ = _orient(200, edges, mi[edges[:, 0], edges[:, 1]])
    np.testing.assert_array_equal(np.where(parent < 0, np.arange(200), parent), raw[0])
    n, n1 = X.shape[0], X.sum(0).astype(float)
    child = np.flatnonzero(parent >= 0)
    par = parent[child]
    n11 = np.count_nonzero(X[:, child] & X[:, par], axis=0)
    np.testing.assert_array_equal(_smoothed(n1, n, 0.01), raw[1])
    np.testing.assert_array_equal(_smoothed(n11, n1[par], 0.01), raw[2, child])
    np.testing.assert_array_equal(_smoothed(n1[child] - n11, n - n1[par], 0.01), raw[3, child])


def test_report_our_tree_vs_openfabmap(tree):
    # fabplace uses the textbook MI (raw marginals), so its tree need not equal openFABMAP's;
    # this documents the difference rather than asserting equality.
    X = _load("train.npy")
    ours = ChowLiuTree(info_threshold=0.0005).fit(X)
    spanning = ChowLiuTree().fit(X)
    ref_edges = undirected_edges(tree.parent_)
    our_edges = undirected_edges(spanning.parent_)
    unseen = set(np.flatnonzero(X.sum(axis=0) == 0).tolist())
    seen_ref = {e for e in ref_edges if not set(e) & unseen}
    print(f"\nopenFABMAP edges: {len(ref_edges)}; fabplace spanning tree shares "
          f"{len(our_edges & ref_edges)}; edges between seen words: {len(seen_ref)}, shared "
          f"{len(seen_ref & our_edges)}; never-seen words: {len(unseen)} (MI 0: ties); "
          f"fabplace with info_threshold=0.0005: {ours.n_edges_} edges, "
          f"{np.count_nonzero(ours.parent_ < 0)} roots")
    assert np.flatnonzero(spanning.parent_ < 0).tolist() == [122]  # same root rule, same best pair
    np.testing.assert_array_equal(spanning.p_, tree.p_)
    # ours is a maximum spanning tree for the textbook MI, so it cannot score below openFABMAP's
    mi = mutual_information(X)
    assert sum(mi[e] for e in our_edges) >= sum(mi[e] for e in ref_edges) - 1e-12
