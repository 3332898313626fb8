"""Observation matrices in, posterior matrices out: fabplace.batch and ``fabplace run --observations``.

The openFABMAP fixture is the oracle: the CLI, fed the fixture's test matrix and tree, must write
openFABMAP's own posteriors.
"""
import json

import numpy as np
import pytest

from fabplace.batch import compare_sequence, compare_to_map, load_observation_matrix
from fabplace.chow_liu import ChowLiuTree
from fabplace.cli import main
from fabplace.exceptions import FormatError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.io import save_observations
from fabplace.openfabmap_io import (
    read_text_results,
    write_bow_descriptors,
    write_chow_liu_tree,
)
from fabplace.posterior import posterior
from helpers import OPENFABMAP_FIXTURE as FIXTURE
from helpers import train_test_observations
from naive import fabmap_posteriors_bruteforce


@pytest.fixture(scope="module")
def small():
    train, test = train_test_observations(3, 60, 9)
    test[5] = test[1]  # a revisit
    return ChowLiuTree().fit(train), train, test


# ------------------------------------------------------------------- loading matrices
def test_load_formats_agree(tmp_path, small):
    _, train, _ = small
    counts = train * np.arange(1, 13)  # BoW counts: value > 0 = observed
    np.save(tmp_path / "a.npy", counts.astype(np.float32))
    save_observations(tmp_path / "b.npz", train)
    write_bow_descriptors(tmp_path / "c.yml", train)
    for name in ("a.npy", "b.npz", "c.yml"):
        X = load_observation_matrix(tmp_path / name)
        assert X.dtype == np.uint8
        np.testing.assert_array_equal(X, train, err_msg=name)


@pytest.mark.parametrize("array, match", [
    (np.array([[0.0, np.nan]]), "NaN"),
    (np.array([[1, -1]]), "negative"),
    (np.zeros(5), "2-D"),
    (np.array([["a", "b"]]), "dtype"),
])
def test_load_rejects_bad_arrays(tmp_path, array, match):
    np.save(tmp_path / "x.npy", array)
    with pytest.raises(FormatError, match=match):
        load_observation_matrix(tmp_path / "x.npy")


def test_load_rejects_pickles_truncation_and_unknown_suffix(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FormatError, match="numeric"):
        load_observation_matrix(tmp_path / "obj.npy")
    np.save(tmp_path / "t.npy", np.ones((50, 50)))
    data = (tmp_path / "t.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError):
        load_observation_matrix(tmp_path / "t.npy")
    (tmp_path / "x.csv").write_text("1,0\n")
    with pytest.raises(FormatError, match="unknown observation format"):
        load_observation_matrix(tmp_path / "x.csv")
    with pytest.raises(FormatError, match="no such"):
        load_observation_matrix(tmp_path / "missing.npy")


# ------------------------------------------------------------------- batch comparison
def _brute_sequence(tree, test, window):
    """Reference: rebuild the map from scratch for every query."""
    n = test.shape[0]
    ll = np.full((n, n + 1), np.nan)
    post = np.zeros((n, n + 1))
    for i in range(n):
        fm = FabMap(tree)
        m = max(i - window, 0)
        if m:
            fm.add(test[:m])
        row = fm.compare(test[i])[0]
        ll[i, : m + 1] = row
        post[i, : m + 1] = posterior(row, smoothing=fm.smoothing)
    return ll, post


@pytest.mark.parametrize("window", [0, 2])
def test_compare_sequence_matches_rebuilding_the_map(small, window):
    tree, _, test = small
    res = compare_sequence(FabMap(tree), test, window=window)
    ll, post = _brute_sequence(tree, test, window)
    np.testing.assert_allclose(res.log_likelihood, ll, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.posterior, post, rtol=0, atol=1e-14)
    np.testing.assert_allclose(res.posterior.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(res.n_places, np.maximum(np.arange(test.shape[0]) - window, 0))
    assert res.compare_seconds.shape == (test.shape[0],) and (res.compare_seconds >= 0).all()


def test_compare_sequence_needs_an_empty_map_and_a_valid_window(small):
    tree, _, test = small
    fm = FabMap(tree)
    fm.add(test[:1])
    with pytest.raises(ValueError, match="empty map"):
        compare_sequence(fm, test)
    with pytest.raises(ValueError, match="window"):
        compare_sequence(FabMap(tree), test, window=-1)


def test_fabmap2_sequence_posteriors_equal_fabmap1(small):
    tree, _, test = small
    a = compare_sequence(FabMap(tree), test)
    b = compare_sequence(FabMap2(tree), test)
    np.testing.assert_allclose(b.posterior, a.posterior, rtol=0, atol=1e-10)
    # scores differ from the log-likelihood by one constant per query
    diff = b.log_likelihood - a.log_likelihood
    np.testing.assert_array_equal(np.isnan(diff), np.isnan(a.log_likelihood))
    centred = diff - np.nanmean(diff, axis=1, keepdims=True)
    np.testing.assert_allclose(np.nan_to_num(centred), 0.0, rtol=0, atol=1e-9)


def test_compare_to_map_equals_compare(small):
    tree, train, test = small
    fm = FabMap(tree)
    fm.add(train[:20])
    res = compare_to_map(fm, test)
    np.testing.assert_array_equal(res.log_likelihood, fm.compare(test))
    assert fm.n_places == 20  # unchanged
    np.testing.assert_allclose(res.posterior, posterior(fm.compare(test), smoothing=fm.smoothing))
    # and against the formulas term by term, not through FabMap.compare
    ref = fabmap_posteriors_bruteforce(test, tree, places=train[:20], pzge=fm.p_obs_given_exists,
                                       pzgne=fm.p_obs_given_absent, smoothing=fm.smoothing)
    np.testing.assert_allclose(res.posterior, ref, rtol=0, atol=1e-12)


# ------------------------------------------------------------------- CLI
@pytest.mark.oracle
@pytest.mark.parametrize("run, pzgne", [("chowliu_meanfield", 0.0),
                                        ("chowliu_meanfield_pzgne0.005", 0.005)])
def test_cli_reproduces_openfabmap_on_its_fixture(tmp_path, capsys, run, pzgne):
    write_chow_liu_tree(tmp_path / "tree.yml", ChowLiuTree.from_openfabmap(np.load(FIXTURE / "tree.npy")))
    out = tmp_path / "out"
    assert main(["run", "--observations", str(FIXTURE / "test.npy"), "--tree", str(tmp_path / "tree.yml"),
                 "--set", f"fabmap.p_obs_given_absent={pzgne}", "--out", str(out), "-q"]) == 0
    P = np.load(out / "posteriors.npy", allow_pickle=False)
    ref = np.load(FIXTURE / f"{run}.fabmap1.prob.npy")
    assert P.shape == ref.shape == (160, 161)
    np.testing.assert_allclose(P, np.nan_to_num(ref, nan=0.0), rtol=0, atol=1e-12)
    ll = np.load(out / "log_likelihoods.npy")
    ref_ll = np.load(FIXTURE / f"{run}.fabmap1.loglik.npy")
    np.testing.assert_array_equal(np.isnan(ll), np.isnan(ref_ll))
    np.testing.assert_allclose(ll, ref_ll, rtol=0, atol=1e-10)
    # openFABMAP's plain-text layout holds the same posteriors
    np.testing.assert_allclose(read_text_results(out / "results.txt"), P, rtol=0, atol=1e-15)
    timings = (out / "timings.csv").read_text().splitlines()
    assert timings[0] == "query,n_places,compare_ms,add_ms" and len(timings) == 161
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_queries"] == 160 and summary["variant"] == "fabmap1"


def test_cli_learns_the_tree_from_training_observations(tmp_path, small, capsys):
    tree, train, test = small
    np.save(tmp_path / "train.npy", train)
    np.save(tmp_path / "test.npy", test)
    for variant in ("fabmap1", "fabmap2"):
        assert main(["run", "--observations", str(tmp_path / "test.npy"), "--train-observations",
                     str(tmp_path / "train.npy"), "--variant", variant, "--out", str(tmp_path / variant),
                     "-q"]) == 0
    # independent reference: the CLI's defaults (detector 0.39 / 0.005, mean-field new place,
    # smoothing 0.99), each likelihood computed word by word from the learnt tree
    expected = fabmap_posteriors_bruteforce(test, ChowLiuTree().fit(train))
    assert expected.shape == (test.shape[0], test.shape[0] + 1)
    for variant in ("fabmap1", "fabmap2"):
        P = np.load(tmp_path / variant / "posteriors.npy")
        np.testing.assert_allclose(P, expected, rtol=0, atol=1e-10, err_msg=variant)
    assert np.argmax(P[5]) == 1 + 1  # the revisit (row 5 = row 1) finds its place


def test_cli_sampled_new_place_and_fixed_map(tmp_path, small, capsys):
    tree, train, test = small
    np.save(tmp_path / "train.npy", train)
    np.save(tmp_path / "test.npy", test)
    np.save(tmp_path / "map.npy", train[:15])
    assert main(["run", "--observations", str(tmp_path / "test.npy"), "--train-observations",
                 str(tmp_path / "train.npy"), "--map-observations", str(tmp_path / "map.npy"),
                 "--new-place", "sampled", "--out", str(tmp_path / "o"), "-q"]) == 0
    P = np.load(tmp_path / "o" / "posteriors.npy")
    assert P.shape == (test.shape[0], 16)
    np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)
    # 60 training rows < n_samples: the sampled new place averages over all of them, so the
    # result is deterministic and equals the term-by-term reference
    expected = fabmap_posteriors_bruteforce(test, ChowLiuTree().fit(train), places=train[:15],
                                            training=train)
    np.testing.assert_allclose(P, expected, rtol=0, atol=1e-10)
    # the map rows are training rows, so the sampled new place competes with their own models:
    # the answer differs from the mean-field one
    assert not np.allclose(P, fabmap_posteriors_bruteforce(test, ChowLiuTree().fit(train),
                                                           places=train[:15]), atol=1e-3)
    assert not (tmp_path / "o" / "results.txt").exists()  # the text layout is for sequences only


def test_cli_tree_from_observations(tmp_path, small, capsys):
    tree, train, _ = small
    np.save(tmp_path / "train.npy", train)
    assert main(["tree", "--observations", str(tmp_path / "train.npy"), "--out", str(tmp_path / "t.npz")]) == 0
    assert main(["tree", "--observations", str(tmp_path / "train.npy"), "--out", str(tmp_path / "t.yml")]) == 0
    a = ChowLiuTree.load(tmp_path / "t.npz")
    from fabplace.openfabmap_io import read_chow_liu_tree

    b = read_chow_liu_tree(tmp_path / "t.yml")
    np.testing.assert_array_equal(a.parent_, tree.parent_)
    np.testing.assert_array_equal(b.to_openfabmap(), tree.to_openfabmap())


def test_cli_matrix_errors_are_clean(tmp_path, small, capsys):
    tree, train, test = small
    np.save(tmp_path / "test.npy", test)
    np.save(tmp_path / "wide.npy", np.zeros((5, 13), np.uint8))
    write_chow_liu_tree(tmp_path / "tree.yml", tree)
    with pytest.raises(SystemExit, match="--tree FILE or --train-observations"):
        main(["run", "--observations", str(tmp_path / "test.npy"), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="13 words per row but the tree has 12"):
        main(["run", "--observations", str(tmp_path / "wide.npy"), "--tree", str(tmp_path / "tree.yml"),
              "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="not with images"):
        main(["run", str(tmp_path), "--tree", str(tmp_path / "tree.yml"), "--out", str(tmp_path / "o")])
    (tmp_path / "bad.npy").write_bytes(b"not a numpy file")
    assert main(["run", "--observations", str(tmp_path / "bad.npy"), "--tree", str(tmp_path / "tree.yml"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "bad.npy" in capsys.readouterr().err


@pytest.mark.oracle
@pytest.mark.parametrize("variant", ["lut", "fbo"])
def test_cli_variants_reproduce_openfabmap_lut_and_fbo(tmp_path, capsys, variant):
    write_chow_liu_tree(tmp_path / "tree.yml", ChowLiuTree.from_openfabmap(np.load(FIXTURE / "tree.npy")))
    out = tmp_path / variant
    assert main(["run", "--observations", str(FIXTURE / "test.npy"), "--tree", str(tmp_path / "tree.yml"),
                 "--variant", variant, "--set", "fabmap.p_obs_given_absent=0", "--out", str(out), "-q"]) == 0
    ll = np.load(out / "log_likelihoods.npy")
    ref = np.load(FIXTURE / f"chowliu_meanfield.{variant}.loglik.npy")
    np.testing.assert_allclose(ll, ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.load(out / "posteriors.npy"),
                               np.nan_to_num(np.load(FIXTURE / f"chowliu_meanfield.{variant}.prob.npy")),
                               rtol=0, atol=1e-9)
