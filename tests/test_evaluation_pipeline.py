"""Evaluation as a pipeline: shared candidate verification, typed scores, runners and one writer."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fabplace import geometry
from fabplace.datasets import load_dataset
from fabplace.evaluation import outputs, runners
from fabplace.evaluation.metrics import PRCurve
from fabplace.evaluation.run import evaluate_dataset, prepare_settings
from fabplace.evaluation.scores import SequenceScores, TraverseScores, sequence_metrics, traverse_metrics
from fabplace.features import Features
from fabplace.geometry import GeometricCheck
from fabplace.posterior import top_k

DEMO = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo"


# --------------------------------------------------------------------- shared verification
def _fake_features(tag: int) -> Features:
    kp = np.zeros((1, 4), dtype=np.float32)
    kp[0, 0] = tag  # the fake verifier reads the reference's identity from here
    return Features(kp, np.zeros((1, 128), dtype=np.float32))


@pytest.fixture
def fake_verifier(monkeypatch):
    """verify_pair replaced by a rule: a reference passes when its tag is in ``passing``."""
    calls: list[int] = []
    passing: set[int] = set()

    def fake(a, b, **kwargs):
        tag = int(b.keypoints[0, 0])
        calls.append(tag)
        ok = tag in passing
        return GeometricCheck(n_matches=50, n_inliers=30 if ok else tag, accepted=ok, inlier_ratio=0.5)

    monkeypatch.setattr(geometry, "verify_pair", fake)
    return calls, passing


def test_verify_candidates_takes_the_first_passing_in_order(fake_verifier):
    calls, passing = fake_verifier
    passing.update({4, 7})
    refs = [_fake_features(i) for i in range(10)]
    place, check = geometry.verify_candidates(_fake_features(0), [2, 7, 4], refs.__getitem__)
    assert place == 7 and check.accepted and check.n_inliers == 30
    assert calls == [2, 7]  # stops at the first pass: 4 is never tried


def test_verify_candidates_none_passing_reports_the_first_check(fake_verifier):
    calls, _ = fake_verifier
    refs = [_fake_features(i) for i in range(10)]
    place, check = geometry.verify_candidates(_fake_features(0), [3, 5, 1], refs.__getitem__)
    assert place == -1 and not check.accepted
    assert check.n_inliers == 3  # the first (most probable) candidate's check
    assert calls == [3, 5, 1]
    assert geometry.verify_candidates(_fake_features(0), [], refs.__getitem__) == (-1, None)


def test_verify_traverse_uses_the_top_k_most_likely_in_order(fake_verifier):
    calls, passing = fake_verifier
    passing.add(1)
    refs = [_fake_features(i) for i in range(4)]
    # query 0: order 2, 1, 3, 0 -> top-2 = 2, 1 -> 1 passes; query 1: order 0, 3 -> none passes
    loglik = np.array([[0.0, -4.0, -2.0, -1.0, -3.0],
                       [0.0, -1.0, -9.0, -8.0, -2.0]])
    lc = {"verify_top_k": 2, "ratio": 0.8, "min_inliers": 20}
    out = runners.verify_traverse(loglik, [_fake_features(9)] * 2, refs, lc, random_state=0)
    np.testing.assert_array_equal(out, [1, -1])
    assert calls == [2, 1, 0, 3]


@given(st.lists(st.integers(-3, 3), min_size=0, max_size=30), st.integers(0, 35))
def test_top_k_is_the_stable_argsort_prefix(values, k):
    x = np.array(values, dtype=np.float64)
    np.testing.assert_array_equal(top_k(x, k), np.argsort(-x, kind="stable")[:k])


def test_top_k_refuses_bad_input():
    with pytest.raises(ValueError, match="k must be >= 0"):
        top_k(np.zeros(3), -1)
    with pytest.raises(ValueError, match="1-D"):
        top_k(np.zeros((2, 2)), 1)


# --------------------------------------------------------------------- typed scores
def test_traverse_scores_are_typed_and_consistent():
    rng = np.random.default_rng(0)
    ll = np.hstack([np.zeros((6, 1)), rng.normal(size=(6, 5))])
    gt = np.zeros((6, 5), dtype=bool)
    gt[np.arange(6), np.arange(6) % 5] = True
    s = traverse_metrics(ll, gt, smoothing=0.99, threshold=0.5)
    assert isinstance(s, TraverseScores) and isinstance(s.curve, PRCurve)
    assert not any(k.startswith("_") for k in s.figures)  # no hidden channel in the figures
    np.testing.assert_array_equal(s.best, np.argmax(ll[:, 1:], axis=1))
    assert s["accuracy"] == pytest.approx(np.mean(gt[np.arange(6), s.best]))
    np.testing.assert_allclose(s.posterior.sum(axis=1) + np.exp(ll[:, 0] - np.logaddexp.reduce(ll, axis=1)), 1.0)
    json.dumps(s.figures)  # JSON-ready as it is


# --------------------------------------------------------------------- runners and writer
@pytest.fixture(scope="module")
def demo_eval(tmp_path_factory):
    from fabplace.training import load_models

    models = load_models()
    ds = load_dataset(DEMO)
    from fabplace.config import resolve_config

    config = resolve_config(overrides=["loop_closure.window=10"])
    out = tmp_path_factory.mktemp("demo_eval")
    metrics = evaluate_dataset(ds, models, config, out, plots=False)
    return ds, models, config, out, metrics


def test_runner_is_chosen_by_kind_and_its_figures_are_written(demo_eval):
    ds, models, config, out, metrics = demo_eval
    assert set(runners.RUNNERS) == {"sequence", "traverses"}
    settings = prepare_settings(ds, models, config, posterior_matrix=False)
    ev = runners.RUNNERS[ds.kind](ds, models, settings)
    assert isinstance(ev, runners.Evaluation) and ev.kind == "sequence"
    volatile = {"median_ms_per_query", "median_ms_encode_per_image"}
    for k, v in ev.metrics.items():
        if k not in volatile:
            assert json.loads(json.dumps(metrics[k])) == json.loads(json.dumps(v)), k
    assert len(ev.detections) == len(ds.map_images)
    written = [r["frame"] for r in _read_csv(out / "detections.csv")]
    assert written == [str(d["frame"]) for d in ev.detections]
    # the writer's table has both scorings of a sequence run
    assert [r["tolerance"] for r in _read_csv(out / "metrics.csv")] == [str(settings.tolerance), "0"]


def test_sequence_scores_match_the_detections(demo_eval):
    ds, models, config, out, metrics = demo_eval
    rows = _read_csv(out / "detections.csv")
    accepted = [r for r in rows if r["accepted"] == "True"]
    assert metrics["n_accepted"] == len(accepted)
    assert metrics["n_true_accepted"] == sum(r["correct"] == "True" for r in accepted)


def test_writer_needs_the_posterior_for_plots(demo_eval, tmp_path):
    ds, models, config, out, metrics = demo_eval
    settings = prepare_settings(ds, models, config, posterior_matrix=False)
    ev = runners.evaluate_sequence(ds, models, settings)
    assert ev.posterior is None
    with pytest.raises(ValueError, match="posterior matrix"):
        outputs.write_evaluation(ev, metrics, tmp_path / "o", title="demo", plots=True)


def test_sequence_metrics_is_typed(demo_eval):
    ds, models, config, out, metrics = demo_eval
    settings = prepare_settings(ds, models, config, posterior_matrix=False)
    from fabplace.evaluation.protocol import build_detector, build_fabmap, run_sequence

    batch = settings.encoder.encode_batch(ds.map_images)
    det = build_detector(build_fabmap(models.tree, settings.config, models.training_observations), settings.config)
    results = run_sequence(det, batch.observations, batch.features)
    s = sequence_metrics(results, ds.ground_truth, tolerance=settings.tolerance, threshold=0.98)
    assert isinstance(s, SequenceScores) and s.correct.shape == (len(results),)
    assert s["recall_at_100_precision"] == pytest.approx(metrics["recall_at_100_precision"])


def _read_csv(path):
    import csv

    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
