"""Place-recognition metrics: precision-recall, accuracy and FAB-MAP confidence.

Convention: every matrix is ``(n_query, n_map)``, one row per query (the orientation of
:attr:`fabplace.datasets.Dataset.ground_truth`). A loop-closure or localisation run gives
one detection per query, its best candidate ``best_match[i]`` (``-1`` = no detection /
new place) with a score; a detection is correct when the ground truth (possibly dilated by
a frame tolerance) lists the pair.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "PRCurve",
    "dilate_ground_truth",
    "precision_recall",
    "recall_at_k",
    "detection_correct",
    "n_with_match",
    "top1_accuracy",
    "confidence",
    "median_confidence",
    "pr_summary",
    "dilate_by_frames",
    "cluster_hit_rate",
    "frame_error",
]

_LN10 = math.log(10.0)


def _as_gt(gt, name: str = "gt") -> np.ndarray:
    gt = np.asarray(gt)
    if gt.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (n_query, n_map) array, got shape {gt.shape}")
    if gt.dtype != bool:
        if not np.issubdtype(gt.dtype, np.number):
            raise TypeError(f"{name} must be boolean, got dtype {gt.dtype}")
        if not np.all(np.isin(gt, (0, 1))):
            raise ValueError(f"{name} must be boolean (or 0/1), got other values")
        gt = gt.astype(bool)
    return gt


def dilate_ground_truth(gt, tolerance: int) -> np.ndarray:
    """Widen every true pair by ``tolerance`` map frames along each row.

    Parameters
    ----------
    gt : array_like of bool, shape (n_query, n_map)
        Listed true pairs.
    tolerance : int
        Non-negative frame tolerance (e.g. ``Dataset.match_tolerance_frames``).

    Returns
    -------
    ndarray of bool, shape (n_query, n_map)
        ``out[i, j]`` is True when some ``gt[i, m]`` is True with ``|m - j| <= tolerance``.
        Rows without a true pair stay empty, so the set of queries with a match is unchanged.
    """
    gt = _as_gt(gt)
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, np.integer)):
        raise TypeError(f"tolerance must be an int, got {type(tolerance).__name__}")
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    if tolerance == 0 or gt.size == 0:
        return gt.copy()
    from scipy.ndimage import maximum_filter1d

    # a running maximum over a centred window of 2t+1 is exactly the 1-D binary dilation,
    # in O(n) per row whatever the tolerance (van Herk / Gil-Werman)
    size = 2 * int(tolerance) + 1
    out = maximum_filter1d(gt.view(np.uint8), size=size, axis=1, mode="constant", cval=0)
    return out.astype(bool)


@dataclass(frozen=True)
class PRCurve:
    """Precision-recall curve of one detection per query, one point per distinct score.

    Attributes
    ----------
    precision, recall : ndarray of float, shape (n_points,)
        At point k, over the detections with ``score >= thresholds[k]``.
        ``recall = true positives / n_positives``.
    thresholds : ndarray of float, shape (n_points,)
        Distinct detection scores, descending (tied scores enter together).
    n_positives : int
        Recall denominator: the number of queries that have at least one true match.
    n_detections : int
        Number of valid (finite or +inf) detection scores.
    true_positives, false_positives : ndarray of int, shape (n_points,), optional
        Cumulative counts at each point.
    """

    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray
    n_positives: int
    n_detections: int | None = None
    true_positives: np.ndarray | None = None
    false_positives: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.thresholds)

    @property
    def average_precision(self) -> float:
        """Step-wise AP: sum over points of ``(R_k - R_{k-1}) * P_k`` with ``R_0 = 0``.

        Equals :func:`sklearn.metrics.average_precision_score` on the detections when
        every positive is detected correctly at some threshold (``n_positives`` equal to
        the number of correct detections); otherwise it is that value scaled by
        ``correct detections / n_positives``. NaN when ``n_positives == 0``; 0.0 when
        there is no detection.
        """
        if self.n_positives == 0:
            return float("nan")
        if len(self.recall) == 0:
            return 0.0
        steps = np.diff(self.recall, prepend=0.0)
        return float(np.sum(steps * self.precision))

    @property
    def recall_at_100_precision(self) -> float:
        """Largest recall among points with precision exactly 1 (0.0 if none; NaN if no positives)."""
        if self.n_positives == 0:
            return float("nan")
        if self.false_positives is not None:
            perfect = self.false_positives == 0
        else:
            perfect = self.precision == 1.0
        if len(self.recall) == 0 or not np.any(perfect):
            return 0.0
        return float(np.max(self.recall[perfect]))

    def at_threshold(self, threshold: float) -> tuple[float, float]:
        """Precision and recall of the detections with ``score >= threshold``.

        Returns
        -------
        (precision, recall) : tuple of float
            Precision is NaN when no detection passes (recall is then 0).
        """
        threshold = float(threshold)
        if math.isnan(threshold):
            raise ValueError("threshold must not be NaN")
        # thresholds are descending: the passing points are a prefix
        k = int(np.searchsorted(-self.thresholds, -threshold, side="right")) - 1
        if k < 0:
            rec = float("nan") if self.n_positives == 0 else 0.0
            return float("nan"), rec
        return float(self.precision[k]), float(self.recall[k])


def precision_recall(scores, correct, n_positives: int) -> PRCurve:
    """Exact precision-recall curve of one scored detection per query.

    Parameters
    ----------
    scores : array_like of float, shape (n,)
        Score of each query's detection (higher = more confident). NaN or ``-inf`` means
        "no detection" and the entry is dropped; ``+inf`` is a valid, maximal score.
    correct : array_like of bool, shape (n,)
        Whether that detection is a true pair (see :func:`detection_correct`).
    n_positives : int
        Recall denominator: the number of queries with at least one true match (see
        :func:`n_with_match`). Unlike :func:`sklearn.metrics.precision_recall_curve`,
        whose denominator is the number of *correct detections*, this counts every query
        that should have been detected, so queries whose best candidate is wrong, or that
        gave no detection, lower the recall.

    Returns
    -------
    PRCurve
        One point per distinct valid score, thresholds descending; empty arrays when no
        score is valid.

    Raises
    ------
    ValueError
        Shapes differ, ``n_positives`` is negative, or there are more correct detections
        than ``n_positives``.
    """
    scores = np.asarray(scores, dtype=float)
    correct = np.asarray(correct)
    if scores.ndim != 1 or correct.ndim != 1:
        raise ValueError(
            f"scores and correct must be 1-D, got shapes {scores.shape} and {correct.shape}"
        )
    if scores.shape != correct.shape:
        raise ValueError(
            f"scores and correct must have the same length, got {scores.shape[0]} and {correct.shape[0]}"
        )
    if correct.dtype != bool:
        if not np.all(np.isin(correct, (0, 1))):
            raise ValueError("correct must be boolean (or 0/1)")
        correct = correct.astype(bool)
    if isinstance(n_positives, bool) or not isinstance(n_positives, (int, np.integer)):
        raise TypeError(f"n_positives must be an int, got {type(n_positives).__name__}")
    if n_positives < 0:
        raise ValueError(f"n_positives must be >= 0, got {n_positives}")

    valid = ~np.isnan(scores) & (scores != -np.inf)
    s = scores[valid]
    c = correct[valid]
    n_correct = int(np.count_nonzero(c))
    if n_correct > n_positives:
        raise ValueError(
            f"{n_correct} correct detections but n_positives={n_positives}; n_positives must "
            "count every query with a true match (at least the correct detections)"
        )
    if s.size == 0:
        empty = np.empty(0)
        return PRCurve(empty, empty.copy(), empty.copy(), int(n_positives), 0,
                       np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64))

    order = np.argsort(-s, kind="stable")
    s = s[order]
    c = c[order]
    tp = np.cumsum(c, dtype=np.int64)
    fp = np.cumsum(~c, dtype=np.int64)
    # last index of each run of equal scores: a threshold admits all tied scores at once
    last = np.flatnonzero(np.r_[s[1:] != s[:-1], True])
    tp, fp = tp[last], fp[last]
    precision = tp / (tp + fp)
    if n_positives > 0:
        recall = tp / float(n_positives)
    else:
        recall = np.full(tp.shape, np.nan)
    return PRCurve(precision, recall, s[last].copy(), int(n_positives), int(s.size), tp, fp)


def _as_best_match(best_match, n_query: int, n_map: int) -> np.ndarray:
    best = np.asarray(best_match)
    if best.ndim != 1:
        raise ValueError(f"best_match must be 1-D (n_query,), got shape {best.shape}")
    if best.size and not np.issubdtype(best.dtype, np.integer):
        raise TypeError(f"best_match must hold integer indices (-1 = none), got dtype {best.dtype}")
    if best.shape[0] != n_query:
        raise ValueError(
            f"best_match has {best.shape[0]} entries but the ground truth has {n_query} query rows"
        )
    if best.size and (best.min() < -1 or best.max() >= n_map):
        raise ValueError(
            f"best_match entries must lie in [-1, {n_map}), got range [{best.min()}, {best.max()}]"
        )
    return best.astype(np.intp, copy=False)


def detection_correct(best_match, gt_dilated) -> np.ndarray:
    """Whether each query's detection is a true pair.

    Parameters
    ----------
    best_match : array_like of int, shape (n_query,)
        Detected map index per query; ``-1`` = no detection (never correct).
    gt_dilated : array_like of bool, shape (n_query, n_map)
        Ground truth, usually widened by :func:`dilate_ground_truth`.

    Returns
    -------
    ndarray of bool, shape (n_query,)
    """
    gt = _as_gt(gt_dilated, "gt_dilated")
    best = _as_best_match(best_match, *gt.shape)
    out = np.zeros(best.shape[0], dtype=bool)
    has = best >= 0
    out[has] = gt[np.flatnonzero(has), best[has]]
    return out


def n_with_match(gt) -> int:
    """Number of queries (rows of ``gt``, shape (n_query, n_map)) with at least one true match."""
    return int(np.count_nonzero(_as_gt(gt).any(axis=1)))


def top1_accuracy(best_match, gt) -> float:
    """Fraction of the queries that have a true match whose detection is correct.

    Parameters
    ----------
    best_match : array_like of int, shape (n_query,)
        Best map index per query (argmax place); ``-1`` counts as wrong.
    gt : array_like of bool, shape (n_query, n_map)
        Ground truth (dilate it first to apply a frame tolerance).

    Returns
    -------
    float
        ``correct among queries with a match / n_with_match(gt)``. Queries without any true
        match are left out (they have no correct answer to pick); NaN if there is none.
    """
    gt = _as_gt(gt)
    ok = detection_correct(best_match, gt)
    rows = gt.any(axis=1)
    n = int(np.count_nonzero(rows))
    if n == 0:
        return float("nan")
    return float(np.count_nonzero(ok & rows)) / n


def recall_at_k(scores, gt, ks=(1, 5, 10)) -> dict[int, float]:
    """Recall@K of a ranking: is a true match among the K highest-scored places?

    Parameters
    ----------
    scores : array_like of float, shape (n_query, n_map)
        Higher = better; ``-inf`` marks a place not ranked. NaN is refused.
    gt : array_like of bool, shape (n_query, n_map)
        Ground truth (dilate it first to apply a frame tolerance).
    ks : iterable of int
        Each K >= 1 (a K above ``n_map`` counts every place).

    Returns
    -------
    dict
        ``{K: fraction of the queries that have a true match with one in their top K}``;
        NaN when no query has a match. Ties are broken by the lower place index, so the
        figure never depends on luck.
    """
    gt = _as_gt(gt)
    S = np.asarray(scores, dtype=np.float64)
    if S.shape != gt.shape:
        raise ValueError(f"scores of shape {S.shape} do not match gt of shape {gt.shape}")
    if np.isnan(S).any():
        raise ValueError("scores contain NaN")
    ks = [int(k) for k in ks]
    if any(k < 1 for k in ks):
        raise ValueError(f"every K must be >= 1, got {ks}")
    rows = np.flatnonzero(gt.any(axis=1))
    if rows.size == 0:
        return {k: float("nan") for k in ks}
    # rank of the best true match = number of places scored above it (stable: lower index first)
    order = np.argsort(-S[rows], axis=1, kind="stable")
    hit_rank = np.argmax(gt[rows[:, None], order], axis=1)
    ranked = S[rows, order[np.arange(rows.size), hit_rank]] > -np.inf  # an unranked match is no hit
    return {k: float(np.count_nonzero((hit_rank < k) & ranked)) / rows.size for k in ks}


def confidence(log_likelihood, gt, *, new_place_column: bool = True) -> np.ndarray:
    """FAB-MAP confidence of each query, ``c_k = exp(l_true - l_wrong)``, as ``log10 c_k``.

    Under uniform priors ``c_k = P(true) / P(best wrong)`` (ALGORITHMS.md section 17). The
    ratio is returned in log10 so that it cannot overflow.

    Parameters
    ----------
    log_likelihood : array_like of float, shape (n_query, n_map + 1) or (n_query, n_map)
        Natural-log likelihoods (or log posteriors under uniform priors) of each hypothesis.
        With ``new_place_column`` column 0 is the "new place" hypothesis and column
        ``j + 1`` is map place ``j``. ``-inf`` marks an excluded hypothesis; NaN is refused.
    gt : array_like of bool, shape (n_query, n_map)
        True pairs (dilated if a tolerance applies).
    new_place_column : bool, default True
        Whether column 0 of ``log_likelihood`` is the new-place hypothesis, which always
        counts as wrong for a query that has a true match.

    Returns
    -------
    ndarray of float, shape (n_query,)
        ``log10 c_k = (l_true - l_wrong) / ln 10`` with ``l_true`` the best true place and
        ``l_wrong`` the best invalid hypothesis (including "new"). NaN for queries without a
        true match, ``+inf`` when no wrong hypothesis exists, NaN when both are ``-inf``.
        ``log10 c_k < 0`` (``c_k < 1``) is a failure; a tie gives 0.
    """
    gt = _as_gt(gt)
    ll = np.asarray(log_likelihood, dtype=float)
    n_query, n_map = gt.shape
    want = n_map + 1 if new_place_column else n_map
    if ll.ndim != 2 or ll.shape != (n_query, want):
        extra = " (column 0 = new place)" if new_place_column else ""
        raise ValueError(
            f"log_likelihood must have shape ({n_query}, {want}){extra} to match gt "
            f"{gt.shape}, got {ll.shape}"
        )
    if np.isnan(ll).any():
        raise ValueError("log_likelihood contains NaN; use -inf for excluded hypotheses")
    if np.isposinf(ll).any():
        raise ValueError("log_likelihood contains +inf")
    places = ll[:, 1:] if new_place_column else ll
    with np.errstate(invalid="ignore"):
        l_true = np.where(gt, places, -np.inf).max(axis=1, initial=-np.inf)
        l_wrong = np.where(gt, -np.inf, places).max(axis=1, initial=-np.inf)
        if new_place_column:
            l_wrong = np.maximum(l_wrong, ll[:, 0])
        out = (l_true - l_wrong) / _LN10
    out[~gt.any(axis=1)] = np.nan
    return out


def median_confidence(log10_conf) -> dict:
    """Median FAB-MAP confidence, ignoring NaN (queries without a true match).

    Parameters
    ----------
    log10_conf : array_like of float, shape (n,)
        Output of :func:`confidence`.

    Returns
    -------
    dict
        ``median_log10``: median of ``log10 c_k``; ``median``: ``10 ** median_log10``
        (for an even count this is the geometric, not arithmetic, mean of the two middle
        ``c_k``; may be ``inf``); ``n``: number of non-NaN values; ``fraction_failed``:
        share with ``c_k < 1``. NaN values when ``n == 0``.
    """
    x = np.asarray(log10_conf, dtype=float).ravel()
    x = x[~np.isnan(x)]
    if x.size == 0:
        return {"median": float("nan"), "median_log10": float("nan"), "n": 0,
                "fraction_failed": float("nan")}
    m = float(np.median(x))
    with np.errstate(over="ignore"):
        med = float(np.power(10.0, m))
    return {"median": med, "median_log10": m, "n": int(x.size),
            "fraction_failed": float(np.mean(x < 0))}


def pr_summary(curve: PRCurve, threshold: float | None = None) -> dict:
    """Headline numbers of a :class:`PRCurve` as a flat dict (for tables and JSON).

    Parameters
    ----------
    curve : PRCurve
    threshold : float, optional
        If given, also report precision and recall of the detections with score >= it.

    Returns
    -------
    dict
        ``recall_at_100_precision``, ``average_precision``, ``n_positives``,
        ``n_detections`` and, with a threshold, ``threshold``, ``precision``, ``recall``.
    """
    n_det = curve.n_detections
    if n_det is None:
        n_det = int(curve.true_positives[-1] + curve.false_positives[-1]) if (
            curve.true_positives is not None and len(curve.true_positives)) else None
    out = {
        "recall_at_100_precision": curve.recall_at_100_precision,
        "average_precision": curve.average_precision,
        "n_positives": int(curve.n_positives),
        "n_detections": n_det,
    }
    if threshold is not None:
        p, r = curve.at_threshold(threshold)
        out.update(threshold=float(threshold), precision=p, recall=r)
    return out


def dilate_by_frames(gt, map_frames, tolerance: int) -> np.ndarray:
    """Widen every true pair by ``tolerance`` frames of the dataset, not columns of the map.

    :func:`dilate_ground_truth` counts map columns; when the map leaves frames out
    (subsampled, or frames dropped), a column step spans several frames and would stretch
    the tolerance. Here the distance is measured on each column's frame index instead.

    Parameters
    ----------
    gt : array_like of bool, shape (n_query, n_map)
        Listed true pairs.
    map_frames : array_like of int, shape (n_map,)
        Frame index (>= 0) of each map column in the dataset's own image list.
    tolerance : int
        Non-negative tolerance in frames.

    Returns
    -------
    ndarray of bool, shape (n_query, n_map)
        ``out[i, j]`` is True when some ``gt[i, m]`` is True with
        ``|map_frames[m] - map_frames[j]| <= tolerance``. With ``map_frames = arange(n_map)``
        this is :func:`dilate_ground_truth`.
    """
    gt = _as_gt(gt)
    frames = np.asarray(map_frames)
    if frames.ndim != 1 or frames.shape[0] != gt.shape[1]:
        raise ValueError(f"map_frames must have shape ({gt.shape[1]},), got {frames.shape}")
    if frames.size and (not np.issubdtype(frames.dtype, np.integer) or frames.min() < 0):
        raise ValueError("map_frames must hold non-negative integer frame indices")
    if gt.size == 0:
        return gt.copy()
    # place the listed pairs on the full frame axis, dilate there, read the map columns back
    on_frames = np.zeros((gt.shape[0], int(frames.max()) + 1), dtype=bool)
    rows, cols = np.nonzero(gt)
    on_frames[rows, frames[cols]] = True
    return dilate_ground_truth(on_frames, tolerance)[:, frames]


def cluster_hit_rate(searched_clusters, labels, gt) -> float:
    """Fraction of the queries with a true match whose searched clusters hold one.

    The coarse step of a hierarchical localisation can only succeed when a searched cluster
    contains a true map image: this is the upper bound of its accuracy.

    Parameters
    ----------
    searched_clusters : array_like of int, shape (n_query, k)
        Clusters searched per query (``k`` >= 0; entries < 0 are padding, never a hit).
    labels : array_like of int, shape (n_map,)
        Cluster of each map image (< 0 = in no cluster).
    gt : array_like of bool, shape (n_query, n_map)

    Returns
    -------
    float
        NaN when ``k == 0`` or no query has a true match.
    """
    gt = _as_gt(gt)
    clusters = np.asarray(searched_clusters)
    labels = np.asarray(labels)
    if clusters.ndim != 2 or clusters.shape[0] != gt.shape[0]:
        raise ValueError(f"searched_clusters must have shape ({gt.shape[0]}, k), got {clusters.shape}")
    if labels.shape != (gt.shape[1],):
        raise ValueError(f"labels must have shape ({gt.shape[1]},), got {labels.shape}")
    has = gt.any(axis=1)
    if clusters.shape[1] == 0 or not has.any():
        return float("nan")
    # contains[i, c]: query i has a true map image in cluster c (clusters >= 0 only)
    n_c = int(max(labels.max(initial=-1), clusters.max(initial=-1))) + 1
    member = np.zeros((gt.shape[1], n_c), dtype=bool)
    inside = labels >= 0
    member[np.flatnonzero(inside), labels[inside]] = True
    contains = (gt.astype(np.int64) @ member.astype(np.int64)) > 0
    valid = clusters >= 0
    hit = (np.take_along_axis(contains, np.where(valid, clusters, 0), axis=1) & valid).any(axis=1)
    return float(np.count_nonzero(hit & has)) / int(np.count_nonzero(has))


def frame_error(estimated_frames, gt, map_frames) -> np.ndarray:
    """Distance in frames from each estimate to the query's nearest true map frame.

    None of the shared datasets has metric positions; the frame index along the traverse
    stands in for the position, so this is a localisation error in frames (comparable only
    within one dataset).

    Parameters
    ----------
    estimated_frames : array_like of float, shape (n_query,)
        Estimated frame index per query (a map frame, or e.g. a cluster's mean frame).
    gt : array_like of bool, shape (n_query, n_map)
        True pairs (usually the strict ones).
    map_frames : array_like of int, shape (n_map,)
        Frame index of each map column.

    Returns
    -------
    ndarray of float64, shape (n_query,)
        ``min_j |map_frames[j] - estimated_frames[i]|`` over the true ``j``; NaN for a query
        without a true pair.
    """
    gt = _as_gt(gt)
    est = np.asarray(estimated_frames, dtype=np.float64)
    frames = np.asarray(map_frames, dtype=np.float64)
    if est.shape != (gt.shape[0],) or frames.shape != (gt.shape[1],):
        raise ValueError(f"estimated_frames must have shape ({gt.shape[0]},) and map_frames "
                         f"({gt.shape[1]},), got {est.shape} and {frames.shape}")
    if gt.shape[1] == 0:
        return np.full(gt.shape[0], np.nan)
    d = np.where(gt, np.abs(frames[None, :] - est[:, None]), np.inf).min(axis=1)
    d[~gt.any(axis=1)] = np.nan
    return d
