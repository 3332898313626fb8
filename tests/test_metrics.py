"""Tests of fabplace.evaluation.metrics against brute-force references and hand examples."""
from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from fabplace.evaluation.metrics import (
    PRCurve,
    confidence,
    detection_correct,
    dilate_ground_truth,
    median_confidence,
    n_with_match,
    pr_summary,
    precision_recall,
    top1_accuracy,
)


def brute_force_pr(scores, correct, n_positives):
    """One point per distinct valid threshold, by direct counting."""
    scores = np.asarray(scores, float)
    valid = np.isfinite(scores) | (scores == np.inf)
    s, c = scores[valid], np.asarray(correct, bool)[valid]
    pts = []
    for t in sorted(set(s.tolist()), reverse=True):
        sel = s >= t
        tp = int(np.sum(c & sel))
        fp = int(np.sum(~c & sel))
        pts.append((t, tp / (tp + fp), tp / n_positives))
    return pts


def brute_force_dilate(gt, tol):
    out = np.zeros_like(gt)
    n, m = gt.shape
    for i in range(n):
        for j in range(m):
            lo, hi = max(0, j - tol), min(m, j + tol + 1)
            out[i, j] = gt[i, lo:hi].any()
    return out


# ----------------------------------------------------------------------------- dilation


@pytest.mark.parametrize("tol", [0, 1, 3, 10, 40])
def test_dilate_matches_brute_force(tol):
    rng = np.random.default_rng(tol)
    gt = rng.random((13, 30)) < 0.05
    out = dilate_ground_truth(gt, tol)
    assert out.dtype == bool and out.shape == gt.shape
    np.testing.assert_array_equal(out, brute_force_dilate(gt, tol))


def test_dilate_edges_and_validation():
    gt = np.zeros((2, 5), bool)
    gt[0, 0] = True
    np.testing.assert_array_equal(dilate_ground_truth(gt, 2)[0], [1, 1, 1, 0, 0])
    assert not dilate_ground_truth(gt, 2)[1].any()
    assert dilate_ground_truth(np.zeros((0, 4), bool), 3).shape == (0, 4)
    with pytest.raises(ValueError, match=">= 0"):
        dilate_ground_truth(gt, -1)
    with pytest.raises(ValueError, match="2-D"):
        dilate_ground_truth(gt[0], 1)


# ----------------------------------------------------------------------------- PR curve


@pytest.mark.parametrize("seed", range(6))
def test_pr_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 60
    scores = rng.integers(0, 12, n).astype(float)  # many ties
    scores[rng.random(n) < 0.1] = np.nan
    scores[rng.random(n) < 0.05] = -np.inf
    scores[rng.random(n) < 0.05] = np.inf
    correct = rng.random(n) < 0.6
    n_pos = int(correct[~np.isnan(scores) & (scores != -np.inf)].sum()) + int(rng.integers(0, 5))
    curve = precision_recall(scores, correct, n_pos)
    ref = brute_force_pr(scores, correct, n_pos)
    assert len(curve) == len(ref)
    np.testing.assert_array_equal(curve.thresholds, [t for t, _, _ in ref])
    np.testing.assert_allclose(curve.precision, [p for _, p, _ in ref])
    np.testing.assert_allclose(curve.recall, [r for _, _, r in ref])
    assert np.all(np.diff(curve.thresholds) < 0)
    # step-wise AP from the brute-force points
    ap, prev = 0.0, 0.0
    for _, p, r in ref:
        ap += (r - prev) * p
        prev = r
    assert curve.average_precision == pytest.approx(ap)
    # at_threshold agrees with direct counting at every threshold and between them
    for t, p, r in ref:
        assert curve.at_threshold(t) == pytest.approx((p, r))
        assert curve.at_threshold(np.nextafter(t, -np.inf) if np.isfinite(t) else t) == pytest.approx((p, r))


@pytest.mark.parametrize("seed", range(5))
def test_ap_equals_sklearn(seed):
    rng = np.random.default_rng(100 + seed)
    n = 80
    scores = np.round(rng.normal(size=n), 1)  # rounding creates ties
    correct = rng.random(n) < 0.5
    correct[0] = True
    n_correct = int(correct.sum())
    curve = precision_recall(scores, correct, n_correct)
    assert curve.average_precision == pytest.approx(average_precision_score(correct, scores))
    # more positives than correct detections: AP scales by n_correct / n_positives
    bigger = precision_recall(scores, correct, 3 * n_correct)
    assert bigger.average_precision == pytest.approx(average_precision_score(correct, scores) / 3)


def test_ties_block_recall_at_100_precision():
    # two tied top scores, one right one wrong: no threshold isolates the right one
    curve = precision_recall([0.9, 0.9, 0.5], [True, False, True], 2)
    assert len(curve) == 2
    assert curve.recall_at_100_precision == 0.0
    np.testing.assert_allclose(curve.precision, [0.5, 2 / 3])
    # untied, the correct one can be taken alone
    curve = precision_recall([0.91, 0.9, 0.5], [True, False, True], 2)
    assert curve.recall_at_100_precision == 0.5


@pytest.mark.parametrize(
    "scores, correct, n_pos, expected",
    [
        ([3, 2, 1], [True, True, False], 4, 0.5),  # first two right, out of 4 positives
        ([3, 2, 1], [True, True, True], 3, 1.0),
        ([3, 2, 1], [False, True, True], 3, 0.0),  # the top detection is wrong
        ([3, 2, 1, 0], [True, False, True, True], 5, 0.2),  # the first wrong one stops it
        ([np.nan, 2, -np.inf], [True, True, False], 2, 0.5),  # NaN / -inf are dropped
    ],
)
def test_recall_at_100_precision_hand(scores, correct, n_pos, expected):
    assert precision_recall(scores, correct, n_pos).recall_at_100_precision == pytest.approx(expected)


def test_pr_empty_and_no_positive():
    curve = precision_recall([np.nan, -np.inf], [True, False], 3)
    assert len(curve) == 0 and curve.n_detections == 0
    assert curve.average_precision == 0.0 and curve.recall_at_100_precision == 0.0
    p, r = curve.at_threshold(0.0)
    assert math.isnan(p) and r == 0.0
    none = precision_recall([1.0, 2.0], [False, False], 0)
    assert math.isnan(none.average_precision) and math.isnan(none.recall_at_100_precision)
    assert none.precision.tolist() == [0.0, 0.0]


def test_pr_validation():
    with pytest.raises(ValueError, match="same length"):
        precision_recall([1.0, 2.0], [True], 1)
    with pytest.raises(ValueError, match="1-D"):
        precision_recall([[1.0]], [[True]], 1)
    with pytest.raises(ValueError, match="correct detections but n_positives"):
        precision_recall([1.0, 2.0], [True, True], 1)
    with pytest.raises(ValueError, match=">= 0"):
        precision_recall([1.0], [False], -1)
    with pytest.raises(TypeError):
        precision_recall([1.0], [False], 1.5)
    with pytest.raises(ValueError, match="NaN"):
        precision_recall([1.0], [True], 1).at_threshold(float("nan"))


def test_pr_summary():
    curve = precision_recall([3, 2, 1, 0], [True, False, True, True], 5)
    s = pr_summary(curve)
    assert s["recall_at_100_precision"] == pytest.approx(0.2)
    assert s["average_precision"] == pytest.approx(curve.average_precision)
    assert s["n_positives"] == 5 and s["n_detections"] == 4
    assert "precision" not in s
    s = pr_summary(curve, threshold=1.5)
    assert s["precision"] == pytest.approx(0.5) and s["recall"] == pytest.approx(0.2)
    assert s["threshold"] == 1.5


def test_prcurve_constructed_by_hand():
    # a curve built without counts still answers its properties
    c = PRCurve(np.array([1.0, 0.5]), np.array([0.5, 0.5]), np.array([2.0, 1.0]), 2)
    assert c.recall_at_100_precision == 0.5
    assert c.average_precision == pytest.approx(0.5)


# ----------------------------------------------------------------------------- detections, accuracy


def test_detection_correct_and_accuracy():
    gt = np.zeros((4, 5), bool)
    gt[0, 1] = gt[1, 3] = gt[1, 4] = True  # queries 2, 3 have no true match
    best = np.array([1, 2, 0, -1])
    np.testing.assert_array_equal(detection_correct(best, gt), [True, False, False, False])
    assert n_with_match(gt) == 2
    assert top1_accuracy(best, gt) == 0.5
    assert top1_accuracy(np.array([1, 4, -1, -1]), gt) == 1.0
    # brute force on random data
    rng = np.random.default_rng(0)
    gt = rng.random((30, 20)) < 0.1
    best = rng.integers(-1, 20, 30)
    ok = [b >= 0 and gt[i, b] for i, b in enumerate(best)]
    np.testing.assert_array_equal(detection_correct(best, gt), ok)
    rows = gt.any(axis=1)
    assert top1_accuracy(best, gt) == pytest.approx(np.sum(np.array(ok) & rows) / rows.sum())
    assert math.isnan(top1_accuracy(np.array([0]), np.zeros((1, 3), bool)))


def test_detection_validation():
    gt = np.zeros((2, 3), bool)
    with pytest.raises(ValueError, match=r"\[-1, 3\)"):
        detection_correct(np.array([0, 3]), gt)
    with pytest.raises(ValueError, match="2 query rows"):
        detection_correct(np.array([0]), gt)
    with pytest.raises(TypeError, match="integer"):
        detection_correct(np.array([0.0, 1.0]), gt)


# ----------------------------------------------------------------------------- confidence


def test_confidence_three_places():
    # columns: new place, place 0, place 1, place 2
    ll = np.array([
        [-5.0, -1.0, -3.0, -2.0],   # true place 0: c = exp(-1 - -2) = e
        [-0.5, -4.0, -1.0, -9.0],   # true places 0 and 1 -> best true -1; wrong = new (-0.5)
        [-2.0, -1.0, -1.0, -1.0],   # tie between true 2 and wrong 0/1 -> c = 1
        [-1.0, -1.0, -1.0, -1.0],   # no true match -> NaN
    ])
    gt = np.array([[1, 0, 0], [1, 1, 0], [0, 0, 1], [0, 0, 0]], bool)
    out = confidence(ll, gt)
    assert out[0] == pytest.approx(1.0 / math.log(10))
    assert out[1] == pytest.approx((-1.0 - -0.5) / math.log(10))
    assert out[2] == 0.0
    assert math.isnan(out[3])
    # without a new-place column the same places give the same answer for row 0,
    # but row 1 now has place 2 as the best wrong hypothesis
    out2 = confidence(ll[:, 1:], gt, new_place_column=False)
    assert out2[0] == pytest.approx(out[0])
    assert out2[1] == pytest.approx((-1.0 - -9.0) / math.log(10))


def test_confidence_no_overflow_and_edges():
    ll = np.array([[-2000.0, 0.0], [-np.inf, -np.inf]])
    gt = np.array([[True], [True]])
    out = confidence(ll, gt)
    assert out[0] == pytest.approx(2000.0 / math.log(10))  # exp(2000) would overflow
    assert math.isnan(out[1])
    # every place valid and no new-place column: nothing wrong to beat
    assert confidence(np.array([[0.0, 1.0]]), np.array([[True, True]]), new_place_column=False)[0] == np.inf
    with pytest.raises(ValueError, match="shape"):
        confidence(ll[:, :1], gt)
    with pytest.raises(ValueError, match="NaN"):
        confidence(np.array([[np.nan, 0.0]]), np.array([[True]]))


def test_confidence_brute_force():
    rng = np.random.default_rng(3)
    gt = rng.random((25, 8)) < 0.2
    ll = rng.normal(size=(25, 9)) * 50
    out = confidence(ll, gt)
    for i in range(25):
        if not gt[i].any():
            assert math.isnan(out[i])
            continue
        true = max(ll[i, j + 1] for j in range(8) if gt[i, j])
        wrong = max([ll[i, 0]] + [ll[i, j + 1] for j in range(8) if not gt[i, j]])
        assert out[i] == pytest.approx((true - wrong) / math.log(10))


def test_median_confidence():
    d = median_confidence([np.nan, -1.0, 2.0, 3.0])
    assert d["median_log10"] == 2.0 and d["median"] == pytest.approx(100.0)
    assert d["n"] == 3 and d["fraction_failed"] == pytest.approx(1 / 3)
    d = median_confidence([np.nan])
    assert d["n"] == 0 and math.isnan(d["median"])
    assert median_confidence([400.0])["median"] == np.inf
