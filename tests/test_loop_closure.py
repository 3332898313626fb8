"""Online loop-closure detector: window, acceptance, consistency, motion prior."""
import numpy as np
import pytest
from scipy.special import logsumexp

from fabplace.chow_liu import ChowLiuTree
from fabplace.fabmap import FabMap
from fabplace.loop_closure import LoopClosureDetector

V = 120


def _places(n, rng, density=0.08):
    return (rng.random((n, V)) < density).astype(np.uint8)


def _noisy(z, rng, flip=0.01, drop=0.2):
    out = z.copy()
    on = np.flatnonzero(z)
    out[rng.choice(on, size=int(drop * on.size), replace=False)] = 0
    out[rng.random(V) < flip] = 1
    return out


@pytest.fixture(scope="module")
def tree():
    rng = np.random.default_rng(1)
    return ChowLiuTree().fit(_places(300, rng))


def _sequence(rng, n_first=30, revisit=range(5, 20)):
    first = _places(n_first, rng)
    frames = list(first) + [_noisy(first[j], rng) for j in revisit]
    truth = [-1] * n_first + list(revisit)
    return np.array(frames), truth


def test_window_excludes_recent_frames(tree):
    rng = np.random.default_rng(0)
    frames, _ = _sequence(rng)
    det = LoopClosureDetector(FabMap(tree), window=7)
    for i, z in enumerate(frames):
        r = det.process(z)
        assert r.n_places == max(0, i - 7)
        assert r.best_frame < i - 7 + 1 or r.best_frame == -1
        if r.n_places:
            assert r.log_posterior.shape == (1 + r.n_places,)
            assert np.isclose(np.exp(r.log_posterior).sum(), 1.0)


def test_revisits_detected_and_first_visits_not(tree):
    rng = np.random.default_rng(0)
    frames, truth = _sequence(rng)
    det = LoopClosureDetector(FabMap(tree), window=5, threshold=0.98)
    res = [det.process(z) for z in frames]
    revisit = [r for r, t in zip(res, truth) if t >= 0]
    assert all(r.best_frame == t for r, t in zip(revisit, [t for t in truth if t >= 0]))
    assert sum(r.accepted for r in revisit) >= 0.8 * len(revisit)
    # distinct random places: a first visit should not be accepted as a loop
    assert not any(r.accepted for r, t in zip(res, truth) if t < 0)
    # and the ranking separates them: every revisit outranks every first visit
    first = [r.log_odds for r, t in zip(res, truth) if t < 0 and r.n_places]
    assert min(r.log_odds for r in revisit) > max(first)


def test_repeated_frame_immediately_is_not_a_loop(tree):
    # the same observation twice in a row lies inside the window: never a hypothesis
    rng = np.random.default_rng(3)
    z = _places(1, rng)[0]
    det = LoopClosureDetector(FabMap(tree), window=3)
    assert det.process(z).best_place == -1
    assert det.process(z).best_place == -1


def test_consistency_needs_k_agreeing_frames(tree):
    rng = np.random.default_rng(0)
    frames, truth = _sequence(rng)
    res1 = [r for r in _run(tree, frames, consistency=1)]
    res3 = [r for r in _run(tree, frames, consistency=3)]
    first_revisit = truth.index(5)
    # the first two frames of a revisit run cannot be consistent yet
    assert res1[first_revisit].accepted
    assert not res3[first_revisit].accepted and not res3[first_revisit + 1].accepted
    assert res3[first_revisit + 2].accepted
    # the gated score is the weakest link of the run
    k = first_revisit + 2
    assert res3[k].score == pytest.approx(min(r.score for r in res1[k - 2 : k + 1]))
    assert sum(r.accepted for r in res3) <= sum(r.accepted for r in res1)


def _run(tree, frames, **kw):
    det = LoopClosureDetector(FabMap(tree), window=5, threshold=0.98, **kw)
    return [det.process(z) for z in frames]


def test_motion_prior_is_a_distribution_and_moves_forward(tree):
    det = LoopClosureDetector(FabMap(tree), motion_model=True, p_new_place=0.5, motion_bias=1.0)
    n = 10
    prev = np.full(n + 1, -np.inf)
    prev[1 + 4] = 0.0  # all mass on place 4
    det._prev_log_post = prev
    prior = np.exp(det._motion_log_prior(n + 1))
    assert prior.sum() == pytest.approx(1.0)
    assert prior[0] == pytest.approx(0.5)
    # with bias 1: a third stays at 4, two thirds move to 5, nothing goes back
    assert prior[1 + 4] == pytest.approx(0.5 / 3)
    assert prior[1 + 5] == pytest.approx(0.5 * 2 / 3)
    assert prior[1 + 3] == 0.0


def _motion_log_prior_bruteforce(prev_log_post, n_places, p_new, bias):
    """openFABMAP's motion model, one hypothesis at a time (independent of the detector).

    Each place k of the previous posterior sends 1/3 of its mass to itself, 2/3 * bias to
    k + 1 and 2/3 * (1 - bias) to k - 1 (a move off either end of the map stays at k); the
    previous new-place mass is spread evenly; the places share 1 - p_new, the new place p_new.
    """
    if prev_log_post is None or len(prev_log_post) <= 1:
        places = [1.0 / n_places] * n_places
    else:
        prev = np.exp(prev_log_post)
        places = [prev[0] / n_places] * n_places
        for k in range(len(prev) - 1):
            for step, share in ((0, 1 / 3), (1, 2 / 3 * bias), (-1, 2 / 3 * (1 - bias))):
                dest = k + step if 0 <= k + step < n_places else k
                places[dest] += share * prev[1 + k]
        total = sum(places)
        places = [p / total for p in places]
    with np.errstate(divide="ignore"):
        return np.log([p_new] + [(1 - p_new) * p for p in places])


def _log_odds_of(r, place):
    """log p(place | z) - log p(any other place | z), the new place left out."""
    others = np.delete(r.log_posterior[1:], place)
    return r.log_posterior[1 + place] - logsumexp(others)


@pytest.mark.parametrize("bias", [1.0, 0.5])
def test_motion_model_matches_bruteforce_and_favours_the_predicted_place(tree, bias):
    rng = np.random.default_rng(0)
    frames, truth = _sequence(rng)
    det = LoopClosureDetector(FabMap(tree), window=5, threshold=0.98, motion_model=True,
                              p_new_place=0.6, motion_bias=bias)
    prev, res = None, []
    for z in frames:
        r = det.process(z)
        res.append(r)
        # the frame itself is still pending, so the map holds exactly the places it was scored on
        loglik = det.fabmap.compare(z[None, :])[0]
        assert loglik.shape == (1 + r.n_places,)
        if r.n_places:
            joint = loglik + _motion_log_prior_bruteforce(prev, r.n_places, 0.6, bias)
        else:
            joint = loglik
        expected = joint - logsumexp(joint)
        np.testing.assert_allclose(r.log_posterior, expected, rtol=0, atol=1e-9)
        prev = expected
    assert all(r.best_frame == t for r, t in zip(res, truth) if t >= 0)
    # against the uniform prior: along the revisit run (places 5, 6, ... in order) the motion
    # prior predicts the next place, so that place gains log-odds over the other places
    plain = _run(tree, frames)
    revisits = [i for i, t in enumerate(truth) if t >= 0]
    gains = [_log_odds_of(res[i], truth[i]) - _log_odds_of(plain[i], truth[i])
             for i in revisits[1:]]
    assert min(gains) > 0.0 and np.median(gains) > 3.0, np.round(gains, 2)
    # a first visit is not favoured: the motion prior has no place to predict it
    assert _log_odds_of(res[revisits[0]], 5) == pytest.approx(
        _log_odds_of(plain[revisits[0]], 5), abs=0.5)


def test_bad_parameters():
    with pytest.raises(ValueError):
        LoopClosureDetector(None, window=-1)
    with pytest.raises(ValueError):
        LoopClosureDetector(None, threshold=1.5)
    with pytest.raises(ValueError):
        LoopClosureDetector(None, consistency=0)


def test_geometric_verification_needs_features(tree):
    det = LoopClosureDetector(FabMap(tree), geometric_verification=True)
    with pytest.raises(ValueError, match="features"):
        det.process(np.zeros(V, np.uint8))


def test_lazy_verification_accepts_exactly_the_same_loops(monkeypatch):
    """Real images (the embedded lip6 sample): lazy RANSAC changes scores, not decisions."""
    from importlib import resources

    import fabplace.geometry as geometry
    from fabplace.datasets import load_dataset
    from fabplace.training import load_models

    ds = load_dataset(str(resources.files("fabplace") / "data" / "demo"))
    models = load_models(name="bow")
    obs, feats = models.encoder.encode_many(ds.map_images)
    calls = {"n": 0}
    real_verify = geometry.verify_pair  # the detector verifies through geometry.verify_candidates

    def counting(*a, **k):
        calls["n"] += 1
        return real_verify(*a, **k)

    monkeypatch.setattr(geometry, "verify_pair", counting)
    runs = {}
    for lazy in (False, True):
        calls["n"] = 0
        det = LoopClosureDetector(FabMap(models.tree), window=5, geometric_verification=True,
                                  lazy_verification=lazy)
        res = [det.process(o, features=f) for o, f in zip(obs, feats)]
        runs[lazy] = ([(r.frame, r.best_frame) for r in res if r.accepted], calls["n"],
                      [r.score for r in res])
    assert runs[False][0] == runs[True][0]
    assert len(runs[True][0]) > 0  # the sample has revisits that are accepted
    assert runs[True][1] < runs[False][1]
    # accepted frames keep their score; the others may drop to -inf
    for a, b in zip(runs[False][2], runs[True][2]):
        assert b == a or b == -np.inf
