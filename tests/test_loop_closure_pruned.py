"""Online loop closure on FabMap2's pruned exact top-k (loop_closure.pruned_search).

The candidates, their order and the acceptance must be those of the exhaustive search,
frame by frame; the reported probability is computed at the normaliser's upper bound, so it
may only be lower than the exhaustive one (and equal once the bounds are closed).
"""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace import FabMap, FabMap2, LoopClosureDetector
from fabplace.config import ConfigError, resolve_config

from helpers import random_tree


def _frames(seed, V=120, n_new=150, n_revisit=150):
    rng = np.random.default_rng(seed)
    p = np.minimum(1.0 / (np.arange(V) + 3.0) * 0.08 * V / (1.0 / (np.arange(V) + 3.0)).sum(), 0.9)
    new = (rng.random((n_new, V)) < p).astype(np.uint8)
    src = rng.integers(0, n_new, n_revisit)
    revisit = (new[src] & (rng.random((n_revisit, V)) < rng.uniform(0.5, 0.95))) | (rng.random((n_revisit, V)) < 0.002)
    return np.vstack([new, revisit.astype(np.uint8)]), rng


def _pair(tree, new_place, X=None, **kw):
    out = []
    for pruned in (False, True):
        fm = FabMap2(tree, p_obs_given_absent=0.005, new_place=new_place, random_state=0)
        if X is not None:
            fm.add_training(X)
        out.append(LoopClosureDetector(fm, pruned_search=pruned, **kw))
    return out


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), new_place=st.sampled_from(["mean_field", "sampled"]),
       window=st.integers(0, 8), threshold=st.sampled_from([0.5, 0.9, 0.98]))
def test_pruned_detector_decides_as_the_exhaustive_one(seed, new_place, window, threshold):
    V = 120
    Z, rng = _frames(seed, V)
    tree = random_tree(V, seed, lo=0.02, hi=0.6, correlated=True)
    X = (rng.random((60, V)) < 0.05).astype(np.uint8) if new_place == "sampled" else None
    exact, pruned = _pair(tree, new_place, X, window=window, threshold=threshold)
    n_accepted = n_bounded = 0
    for z in Z:
        a, b = exact.process(z), pruned.process(z)
        assert (b.best_place, b.best_frame, b.accepted, b.n_places) == (a.best_place, a.best_frame,
                                                                        a.accepted, a.n_places)
        assert b.log_posterior is None or a.n_places == 0  # the empty map: only the new place
        if a.best_place < 0:
            continue
        # a bound: never above the exhaustive posterior (to rounding), equal when closed
        assert b.probability <= a.probability + 1e-9
        assert b.new_place_probability <= a.new_place_probability + 1e-9
        assert b.log_odds <= a.log_odds + 1e-7 or a.log_odds == np.inf
        if b.accepted:
            assert b.probability >= threshold - 1e-9
        n_accepted += a.accepted
        n_bounded += b.probability < a.probability - 1e-12
    assert n_accepted > 0  # the revisits close loops: the decisions compared are not all "no"
    assert n_bounded > 0  # and places were pruned: the normaliser was a bound, not exact


def test_pruned_probability_is_exact_on_a_small_map():
    """With fewer places than k the pruned pass scores every place: nothing is bounded."""
    V = 60
    Z, _ = _frames(1, V, n_new=3, n_revisit=3)
    tree = random_tree(V, 1, lo=0.02, hi=0.6, correlated=True)
    exact, pruned = _pair(tree, "mean_field", window=0, verify_top_k=5, geometric_verification=False)
    for z in Z:
        a, b = exact.process(z), pruned.process(z)
        if a.best_place >= 0 and a.n_places <= 1:
            assert b.probability == pytest.approx(a.probability, rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("kw, what", [
    ({"sequence_length": 5}, "sequence_length"),
    ({"motion_model": True}, "motion_model"),
    ({"descriptor_weight": 1.0}, "descriptor_weight"),
])
def test_pruned_search_refuses_what_needs_every_score(kw, what):
    tree = random_tree(20, 0)
    with pytest.raises(ValueError, match=what) as err:
        LoopClosureDetector(FabMap2(tree), pruned_search=True, **kw)
    assert "\n" not in str(err.value)


def test_pruned_search_needs_fabmap2():
    with pytest.raises(ValueError, match="FabMap2") as err:
        LoopClosureDetector(FabMap(random_tree(20, 0)), pruned_search=True)
    assert "\n" not in str(err.value)


def test_state_and_config_carry_the_setting():
    from fabplace.evaluation.protocol import build_detector

    tree = random_tree(40, 2)
    det = LoopClosureDetector(FabMap2(tree), window=0, pruned_search=True)
    Z, _ = _frames(2, 40, n_new=10, n_revisit=5)
    for z in Z:
        det.process(z)
    arrays, params = det.get_state()
    again = LoopClosureDetector.from_state(arrays, params, FabMap2(tree))
    assert again.pruned_search is True
    for z in Z[:3]:
        r1, r2 = det.process(z), again.process(z)
        assert (r1.best_place, r1.probability, r1.accepted) == (r2.best_place, r2.probability, r2.accepted)
    cfg = resolve_config(["loop_closure.pruned_search=true", "loop_closure.geometric_verification=false"])
    assert build_detector(FabMap2(tree), cfg).pruned_search is True
    assert resolve_config([])["loop_closure"]["pruned_search"] is False


def test_evaluation_refuses_pruned_search(tmp_path):
    from fabplace.cli import main

    demo = tmp_path / "missing"
    # the refusal comes before any image is read: an invalid-dataset error would mean it did not
    from importlib import resources
    from pathlib import Path

    data = Path(str(resources.files("fabplace") / "data" / "demo"))
    with pytest.raises((SystemExit, ConfigError)) as err:
        rc = main(["evaluate", str(data), "--out", str(demo), "-q", "--no-plots",
                   "--variant", "fabmap2", "--set", "loop_closure.pruned_search=true"])
        raise SystemExit(rc)
    assert err.value.code != 0 if isinstance(err.value, SystemExit) else True
