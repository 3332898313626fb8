"""Scores of a protocol run: the figures of an online sequence and of a query traverse.

Each scorer returns a typed record: the JSON-ready ``figures`` (what ``metrics.json``
reports) and the arrays behind them (precision-recall curve, per-query correctness, best
places, posteriors) that tables, ``detections.csv`` and plots are drawn from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..loop_closure import LoopClosureResult
from ..posterior import log_posterior, posterior
from .metrics import (
    PRCurve,
    confidence,
    detection_correct,
    dilate_ground_truth,
    median_confidence,
    precision_recall,
    recall_at_k,
    top1_accuracy,
)

__all__ = ["SequenceScores", "TraverseScores", "sequence_metrics", "traverse_metrics"]


@dataclass(frozen=True)
class SequenceScores:
    """Figures of an online run (:func:`sequence_metrics`).

    Attributes
    ----------
    figures : dict
        JSON-ready numbers (``accuracy``, ``recall_at_100_precision``, ...); ``scores[key]``
        reads ``scores.figures[key]``.
    curve : PRCurve
        Precision-recall over the frames' detection scores.
    correct : bool ndarray, shape (n_frames,)
        Whether each frame's best hypothesis is a true match (within the tolerance).
    """

    figures: dict[str, Any]
    curve: PRCurve
    correct: np.ndarray

    def __getitem__(self, key: str):
        return self.figures[key]


@dataclass(frozen=True)
class TraverseScores:
    """Figures of a query traverse against a reference map (:func:`traverse_metrics`).

    Attributes
    ----------
    figures : dict
        JSON-ready numbers; ``scores[key]`` reads ``scores.figures[key]``.
    curve : PRCurve
    correct : bool ndarray, shape (n_query,)
        Whether each query's detection is a true match.
    best : int ndarray, shape (n_query,)
        Most probable reference of each query before verification (-1: none).
    detections : int ndarray, shape (n_query,)
        The detection after verification (-1: every candidate rejected).
    posterior : ndarray, shape (n_query, n_map)
        Unsmoothed posterior of each reference (the new place left out).
    accepted : bool ndarray, shape (n_query,)
        Whether each query's detection passed the acceptance threshold (on the smoothed
        posterior): the queries counted in ``n_accepted``.
    """

    figures: dict[str, Any]
    curve: PRCurve
    correct: np.ndarray
    best: np.ndarray
    detections: np.ndarray
    posterior: np.ndarray
    accepted: np.ndarray

    def __getitem__(self, key: str):
        return self.figures[key]


def sequence_metrics(
    results: Sequence[LoopClosureResult], ground_truth: np.ndarray, *, tolerance: int, threshold: float,
    recall_at: Sequence[int] = (1, 5, 10),
) -> SequenceScores:
    """Precision-recall figures of an online run.

    Parameters
    ----------
    results : sequence of LoopClosureResult, one per frame
    ground_truth : bool ndarray of shape (n_frames, n_frames)
        ``ground_truth[i, j]``: frame j is a true match of query frame i.
    tolerance : int
        A detection (i, j) is true if a listed match of i lies within ``tolerance`` frames of j.
    threshold : float
        Acceptance threshold (reported precision and recall at it).
    recall_at : sequence of int
        K of the reported Recall@K (``recall_at_K``) over the eligible places.

    Returns
    -------
    SequenceScores
        Its ``figures``: ``recall_at_100_precision``, ``average_precision``, ``precision_at_threshold``,
        ``recall_at_threshold``, ``n_positives``, ``n_queries``, ``n_accepted``, and FAB-MAP's own ``accuracy`` (is the most probable eligible place, before any
        gate, a true match? over the frames that have one) and ``median_confidence``
        (best true over best wrong hypothesis, new place included, unsmoothed).
    """
    gt = np.asarray(ground_truth, dtype=bool)
    best = np.array([r.best_frame for r in results], dtype=np.int64)
    scores = np.array([r.score for r in results], dtype=np.float64)
    accepted = np.array([r.accepted for r in results], dtype=bool)
    gt_tol = dilate_ground_truth(gt, tolerance) if tolerance > 0 else gt
    correct = detection_correct(best, gt_tol)
    n_pos = int(gt.any(axis=1).sum())
    valid = np.isfinite(scores) | (scores == np.inf)
    curve = precision_recall(np.where(valid, scores, -np.inf), correct, n_pos)
    tp = int((accepted & correct).sum())
    n_acc = int(accepted.sum())
    # FAB-MAP alone (before any gate): top-1 accuracy and paper B's confidence
    n = len(results)
    lp = np.full((n, 1 + gt.shape[1]), -np.inf)
    for r in results:
        if r.log_posterior is not None:
            lp[r.frame, : r.log_posterior.size] = r.log_posterior
    top = np.where(lp[:, 1:].max(axis=1) > -np.inf, np.argmax(lp[:, 1:], axis=1), -1)
    has = gt.any(axis=1)
    top_ok = detection_correct(top, gt_tol)
    conf = confidence(lp, gt_tol & has[:, None], new_place_column=True)
    conf = np.where(has, conf, np.nan)
    mc = median_confidence(conf)
    recall = recall_at_k(lp[:, 1:], gt_tol & has[:, None], recall_at)
    figures = {
        "accuracy": float(top_ok[has].mean()) if has.any() else float("nan"),
        **{f"recall_at_{k}": v for k, v in recall.items() if k != 1},
        "median_confidence": float(mc["median"]),
        "median_log10_confidence": float(mc["median_log10"]),
        "recall_at_100_precision": float(curve.recall_at_100_precision),
        "average_precision": float(curve.average_precision),
        "precision_at_threshold": float(tp / n_acc) if n_acc else float("nan"),
        "recall_at_threshold": float(tp / n_pos) if n_pos else float("nan"),
        "threshold": float(threshold),
        "n_accepted": n_acc,
        "n_true_accepted": tp,
        "n_positives": n_pos,
        "n_queries": int(len(results)),
        "match_tolerance_frames": int(tolerance),
    }
    return SequenceScores(figures=figures, curve=curve, correct=correct)


def traverse_metrics(
    log_likelihood: np.ndarray,
    ground_truth: np.ndarray,
    *,
    smoothing: float,
    threshold: float,
    candidates: np.ndarray | None = None,
    score_evidence: np.ndarray | None = None,
) -> TraverseScores:
    """Accuracy, confidence and precision-recall for a query traverse.

    Parameters
    ----------
    log_likelihood : ndarray of shape (n_query, 1 + n_map)
        Column 0 = new place.
    ground_truth : bool ndarray of shape (n_query, n_map)
    smoothing : float
        Posterior smoothing factor (for the probability threshold only).
    threshold : float
        Acceptance threshold on the smoothed posterior.
    candidates : int ndarray of shape (n_query,), optional
        The detection of each query after geometric verification (-1 = every candidate
        rejected). Default: the most probable place, unverified.
    score_evidence : float ndarray of shape (n_query,), optional
        Added to each detection's ranking score (nats): the verified geometry's ``-ln NFA``
        (:func:`fabplace.evaluation.runners.verify_traverse`), as the online detector's
        ``geometric_evidence``. Default: the log-odds alone.

    Returns
    -------
    TraverseScores

    Notes
    -----
    ``accuracy`` (top-1) always uses the most probable place, before any verification.
    The precision-recall ranking uses the log-odds of each query's detection.
    """
    from scipy.special import logsumexp

    gt = np.asarray(ground_truth, dtype=bool)
    lp = log_posterior(log_likelihood)
    n = lp.shape[0]
    # a query with no finite place (a skipped frame) has no best place: -1, a miss
    best = np.where(np.isfinite(lp[:, 1:]).any(axis=1), np.argmax(lp[:, 1:], axis=1), -1)
    det = best.copy() if candidates is None else np.asarray(candidates, dtype=np.int64)
    if det.shape != (n,):
        raise ValueError(f"candidates must have shape ({n},), got {det.shape}")
    ok = det >= 0
    safe = np.where(ok, det, 0)
    lp_det = lp[np.arange(n), 1 + safe]
    rest = lp.copy()
    rest[np.arange(n), 1 + safe] = -np.inf
    scores = np.where(ok, lp_det - logsumexp(rest, axis=1), -np.inf)
    if score_evidence is not None:
        ev = np.asarray(score_evidence, dtype=np.float64)
        if ev.shape != (n,) or not np.isfinite(ev).all():
            raise ValueError(f"score_evidence must be {n} finite numbers, got shape {ev.shape}")
        scores = np.where(ok, scores + ev, -np.inf)
    correct = detection_correct(det, gt)
    n_pos = int(gt.any(axis=1).sum())
    curve = precision_recall(scores, correct, n_pos)
    probs = posterior(log_likelihood, smoothing=smoothing)
    accepted = ok & (probs[np.arange(n), 1 + safe] >= threshold)
    tp = int((accepted & correct).sum())
    conf = confidence(log_likelihood, gt, new_place_column=True)
    mc = median_confidence(conf)
    conf_places = confidence(log_likelihood[:, 1:], gt, new_place_column=False)
    mcp = median_confidence(conf_places)
    figures = {
        "accuracy": float(top1_accuracy(best, gt)),
        "median_confidence": float(mc["median"]),
        "median_log10_confidence": float(mc["median_log10"]),
        "median_confidence_places_only": float(mcp["median"]),
        "recall_at_100_precision": float(curve.recall_at_100_precision),
        "average_precision": float(curve.average_precision),
        "precision_at_threshold": float(tp / accepted.sum()) if accepted.sum() else float("nan"),
        "recall_at_threshold": float(tp / n_pos) if n_pos else float("nan"),
        "threshold": float(threshold),
        "n_accepted": int(accepted.sum()),
        "n_positives": n_pos,
        "n_queries": int(n),
    }
    return TraverseScores(figures=figures, curve=curve, correct=correct, best=best, detections=det,
                          posterior=np.exp(lp[:, 1:]), accepted=accepted)
