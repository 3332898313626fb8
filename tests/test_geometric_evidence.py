"""The verified geometry's evidence in the ranking score (loop_closure.geometric_evidence).

FAB-MAP's posterior saturates near 1 for many frames; among those, the appearance log-odds
alone ranked weakly verified false closures above strongly verified true ones. With the
evidence on, a verified detection's score is log-odds + ln(1 / NFA) of its geometry; the
posterior, the acceptance and ``log_odds`` stay what they were.
"""
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace import FabMap, LoopClosureDetector
from fabplace.config import resolve_config
from fabplace.evaluation.scores import traverse_metrics
from fabplace.training import load_models

DEMO = sorted((resources.files("fabplace") / "data" / "demo" / "images").iterdir())


@pytest.fixture(scope="module")
def demo_frames():
    models = load_models()
    frames = [models.encoder.encode(p) for p in DEMO]
    return models, frames


def _run(models, frames, **kw):
    det = LoopClosureDetector(FabMap(models.tree), window=5, geometric_verification=True, **kw)
    return det, [det.process(o.bits, features=o.features) for o in frames]


def test_score_is_log_odds_plus_the_geometry_evidence(demo_frames):
    models, frames = demo_frames
    _, on = _run(models, frames)
    _, off = _run(models, frames, geometric_evidence=False)
    n_verified = 0
    for a, b in zip(on, off):
        # everything but the ranking score is the same
        assert (a.best_place, a.probability, a.log_odds, a.accepted) == \
            (b.best_place, b.probability, b.log_odds, b.accepted)
        assert b.score == (a.log_odds if b.score > -np.inf else -np.inf)
        g = a.geometric
        if a.score > -np.inf and g is not None and g.accepted:
            n_verified += 1
            assert math.isfinite(g.log10_nfa)
            assert a.score == pytest.approx(a.log_odds - g.log10_nfa * math.log(10.0), rel=1e-12)
            assert a.score > a.log_odds  # a passing geometry is far from chance here
        else:
            assert a.score == b.score
    assert n_verified >= 10  # the demo's revisits verify


def test_state_keeps_the_setting_and_old_states_rank_as_before(demo_frames):
    models, frames = demo_frames
    det, _ = _run(models, frames[:30], geometric_evidence=False)
    arrays, params = det.get_state()
    assert LoopClosureDetector.from_state(arrays, params, FabMap(models.tree)).geometric_evidence is False
    old = {**params, "config": {k: v for k, v in params["config"].items() if k != "geometric_evidence"}}
    assert LoopClosureDetector.from_state(arrays, old, FabMap(models.tree)).geometric_evidence is False
    det_on, _ = _run(models, frames[:30])
    arrays, params = det_on.get_state()
    assert LoopClosureDetector.from_state(arrays, params, FabMap(models.tree)).geometric_evidence is True


def test_config_key_reaches_the_detector():
    from fabplace.evaluation.protocol import build_detector, build_fabmap

    models = load_models()
    for text, want in (("true", True), ("false", False)):
        cfg = resolve_config([f"loop_closure.geometric_evidence={text}"])
        det = build_detector(build_fabmap(models.tree, cfg, models.training_observations), cfg)
        assert det.geometric_evidence is want
    assert resolve_config([])["loop_closure"]["geometric_evidence"] is True


def _traverse(seed):
    """Four queries, each sure of one reference (equal log-odds): 0-2 right, 3 wrong."""
    rng = np.random.default_rng(seed)
    ll = np.full((4, 5), -50.0) + rng.normal(0, 1e-3, (4, 5))
    ll[:, 0] = -60.0
    best = np.array([0, 1, 2, 0])
    ll[np.arange(4), 1 + best] = 0.0
    gt = np.zeros((4, 4), dtype=bool)
    gt[np.arange(4), np.arange(4)] = True
    return ll, gt, best


def test_traverse_evidence_reorders_the_ranking_only():
    ll, gt, best = _traverse(0)
    plain = traverse_metrics(ll, gt, smoothing=0.99, threshold=0.5, candidates=best)
    zero = traverse_metrics(ll, gt, smoothing=0.99, threshold=0.5, candidates=best,
                            score_evidence=np.zeros(4))
    assert plain.figures == zero.figures
    # the wrong detection (query 3) has the weakest geometry: it drops below the right ones
    weak_wrong = traverse_metrics(ll, gt, smoothing=0.99, threshold=0.5, candidates=best,
                                  score_evidence=np.array([40.0, 50.0, 60.0, 1.0]))
    assert weak_wrong.figures["recall_at_100_precision"] == pytest.approx(0.75)
    # ... and when it has the strongest, nothing is found at 100 % precision
    strong_wrong = traverse_metrics(ll, gt, smoothing=0.99, threshold=0.5, candidates=best,
                                    score_evidence=np.array([1.0, 2.0, 3.0, 90.0]))
    assert strong_wrong.figures["recall_at_100_precision"] == 0.0
    for key in ("accuracy", "n_accepted", "precision_at_threshold"):
        assert weak_wrong.figures[key] == strong_wrong.figures[key] == plain.figures[key]


@pytest.mark.parametrize("bad", [np.zeros(3), np.array([0.0, np.nan, 0.0, 0.0])])
def test_traverse_evidence_of_the_wrong_shape_is_refused(bad):
    ll, gt, best = _traverse(1)
    with pytest.raises(ValueError, match="score_evidence") as err:
        traverse_metrics(ll, gt, smoothing=0.99, threshold=0.5, candidates=best, score_evidence=bad)
    assert "\n" not in str(err.value)


def test_detections_csv_shows_the_evidence_added_to_each_score(tmp_path):
    import csv

    from fabplace.cli import main

    demo = Path(str(resources.files("fabplace") / "data" / "demo"))
    out_on, out_off = tmp_path / "on", tmp_path / "off"
    assert main(["evaluate", str(demo), "--out", str(out_on), "-q", "--no-plots", "--set", "loop_closure.window=5"]) == 0
    assert main(["evaluate", str(demo), "--out", str(out_off), "-q", "--no-plots", "--set", "loop_closure.window=5",
                 "--set", "loop_closure.geometric_evidence=false"]) == 0
    on = list(csv.DictReader((out_on / "detections.csv").open()))
    off = list(csv.DictReader((out_off / "detections.csv").open()))
    with_evidence = [r for r in on if r["geometric_evidence"] != ""]
    assert len(with_evidence) >= 10
    for r in with_evidence:
        assert float(r["score"]) == pytest.approx(float(r["log_odds"]) + float(r["geometric_evidence"]), rel=1e-9)
    assert all(r["geometric_evidence"] == "" for r in off)
    assert [r["accepted"] for r in on] == [r["accepted"] for r in off]
