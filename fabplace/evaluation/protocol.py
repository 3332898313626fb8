"""The evaluation protocols: online loop closure over a sequence, localisation of a query
traverse against a reference traverse. Both write the same family of outputs."""
from __future__ import annotations

import logging
import time
from typing import Any, Sequence

import numpy as np

from ..fabmap import FabMap
from ..loop_closure import LoopClosureDetector, LoopClosureResult
from ..posterior import log_posterior, posterior
from ..progress import progress_bar
from .metrics import (
    confidence,
    detection_correct,
    dilate_ground_truth,
    median_confidence,
    precision_recall,
    recall_at_k,
    top1_accuracy,
)

logger = logging.getLogger(__name__)


#: FAB-MAP inference variants selectable with ``fabmap.variant`` / ``--variant``.
VARIANTS = ("fabmap1", "fabmap2", "lut", "fbo")


def build_fabmap(tree, config: dict, training_observations: np.ndarray | None = None):
    """Make an empty :class:`FabMap` (or ``FabMap2``) from the ``fabmap`` section of a configuration.

    Parameters
    ----------
    tree : ChowLiuTree
    config : dict
        Full configuration (see :data:`fabplace.config.DEFAULT_CONFIG`).
    training_observations : ndarray of shape (n_train, n_bits), optional
        Needed by the sampled new-place model; must not contain the map's frames.
    """
    f = config["fabmap"]
    variant = f.get("variant", "fabmap1")
    if variant == "fabmap1":
        cls = FabMap
    elif variant == "fabmap2":
        from ..fabmap2 import FabMap2 as cls
    elif variant == "lut":
        from ..fabmap_fast import FabMapLUT as cls
    elif variant == "fbo":
        from ..fabmap_fast import FabMapFBO as cls
    else:
        raise ValueError(f"fabmap.variant must be one of {VARIANTS}, got {variant!r}")
    fm = cls(
        tree,
        p_obs_given_exists=f["p_obs_given_exists"],
        p_obs_given_absent=f["p_obs_given_absent"],
        model=f["model"],
        new_place=f["new_place"],
        n_samples=f["n_samples"],
        smoothing=f["smoothing"],
        random_state=config.get("random_state", 0),
    )
    if f["new_place"] == "sampled":
        if training_observations is None:
            raise ValueError("new_place='sampled' needs training observations disjoint from the map")
        fm.add_training(training_observations)
    return fm


#: Descriptor weight when ``descriptor.weight`` is None, per protocol. Against a reference
#: map: w = 2, the weight with the largest worst-case gain over the thumbnail baseline on the
#: shared traverse sets (top-1 / baseline: corridor 2.10 and nordland 2.67 at w = 2, 2.20 and
#: 1.81 at w = 1, 2.10 and 0.81 at w = 0.5). Loop closure within one run: FAB-MAP alone, since
#: the fused descriptor lowered lip6-outdoor's recall at 100 % precision from 0.922 to 0.892
#: (w = 0.5) and 0.758 (w = 1). See docs/generalisation.md.
AUTO_DESCRIPTOR_WEIGHT = {"traverses": 2.0, "sequence": 0.0}


def descriptor_weight(config: dict, kind: str) -> float:
    """The fusion weight of the ``descriptor`` section for a protocol (``"traverses"``, ``"sequence"``)."""
    d = config["descriptor"]
    if d["name"] in (None, "none"):
        return 0.0
    if d["weight"] is None:
        return AUTO_DESCRIPTOR_WEIGHT[kind]
    w = float(d["weight"])
    if not (np.isfinite(w) and w >= 0):
        raise ValueError(f"descriptor.weight must be >= 0 (or none = by protocol), got {d['weight']!r}")
    return w


def build_descriptor(config: dict, kind: str):
    """The whole-image descriptor fused with FAB-MAP for a protocol, or None when its weight is 0."""
    d = config["descriptor"]
    if descriptor_weight(config, kind) == 0:
        return None
    from ..descriptors import make_descriptor

    return make_descriptor(d["name"], **d.get("params", {}))


def sequence_velocities(config: dict) -> np.ndarray:
    """Velocities of the ``sequence`` section (forward only unless ``reverse``)."""
    from ..sequence import default_velocities

    return default_velocities(reverse=bool(config["sequence"]["reverse"]))


def build_detector(fabmap: FabMap, config: dict) -> LoopClosureDetector:
    """A :class:`LoopClosureDetector` from the ``loop_closure``, ``descriptor`` and
    ``sequence`` sections of a configuration."""
    lc = config["loop_closure"]
    d = config["descriptor"]
    seq = config["sequence"]
    return LoopClosureDetector(
        fabmap,
        window=lc["window"],
        threshold=lc["threshold"],
        geometric_verification=lc["geometric_verification"],
        min_inliers=lc["min_inliers"],
        ratio=lc["ratio"],
        verify_top_k=lc["verify_top_k"],
        lazy_verification=lc.get("lazy_verification", False),
        consistency=lc["consistency"],
        consistency_tolerance=lc["consistency_tolerance"],
        motion_model=lc["motion_model"],
        p_new_place=lc["p_new_place"],
        motion_bias=lc["motion_bias"],
        random_state=config.get("random_state", 0),
        descriptor_weight=descriptor_weight(config, "sequence"),
        similarity=d["similarity"],
        sequence_length=int(seq["length"]),
        sequence_velocities=sequence_velocities(config),
        sequence_temperature=float(seq["temperature"]),
        sequence_contrast_window=seq["contrast_window"],
    )


def run_sequence(
    detector: LoopClosureDetector,
    observations: np.ndarray,
    features: Sequence | None = None,
    *,
    descriptors: np.ndarray | None = None,
    progress: bool = False,
) -> list[LoopClosureResult]:
    """Feed a sequence of observations (capture order) through ``detector``.

    Parameters
    ----------
    observations : ndarray of uint8, shape (n_frames, n_bits)
    features : sequence of Features, optional
        Needed for geometric verification.
    descriptors : ndarray of shape (n_frames, D), optional
        Whole-image descriptors, needed when the detector fuses them.

    Returns
    -------
    list of LoopClosureResult, one per frame
    """
    out = []
    for i in progress_bar(range(len(observations)), enabled=progress, desc="loop closure"):
        out.append(detector.process(observations[i], features=None if features is None else features[i],
                                    descriptor=None if descriptors is None else descriptors[i], frame_id=i))
    return out


def rescore_traverse(
    log_likelihood: np.ndarray,
    config: dict,
    *,
    map_descriptors: np.ndarray | None = None,
    query_descriptors: np.ndarray | None = None,
) -> np.ndarray:
    """Add descriptor evidence and sequence matching to a traverse's FAB-MAP log-likelihoods.

    The queries are taken in capture order and each row only uses rows before it, exactly
    as an online run with the same map would (the sequence step is
    :class:`fabplace.sequence.SequenceMatcher`, pushed row by row).

    Parameters
    ----------
    log_likelihood : ndarray of shape (n_query, 1 + n_map)
        Column 0 = new place.
    config : dict
        Uses the ``descriptor`` and ``sequence`` sections.
    map_descriptors, query_descriptors : ndarray of shape (n, D), optional
        Needed when the descriptor is fused.

    Returns
    -------
    ndarray of shape (n_query, 1 + n_map)
    """
    from ..fusion import fuse_descriptor_similarity, similarity_matrix
    from ..sequence import SequenceMatcher

    ll = np.asarray(log_likelihood, dtype=np.float64)
    d = config["descriptor"]
    w = descriptor_weight(config, "traverses")
    if w > 0:
        if map_descriptors is None or query_descriptors is None:
            raise ValueError("descriptor fusion needs the map's and the queries' descriptors")
        sim = similarity_matrix(query_descriptors, map_descriptors, similarity=d["similarity"])
        ll = fuse_descriptor_similarity(ll, sim, w)
    seq = config["sequence"]
    if int(seq["length"]) > 0:
        matcher = SequenceMatcher(int(seq["length"]), velocities=sequence_velocities(config),
                                  temperature=float(seq["temperature"]),
                                  contrast_window=seq["contrast_window"])
        ll = np.vstack([matcher.push(row) for row in ll]) if len(ll) else ll
    return ll


def sequence_metrics(
    results: Sequence[LoopClosureResult], ground_truth: np.ndarray, *, tolerance: int, threshold: float,
    recall_at: Sequence[int] = (1, 5, 10),
) -> dict[str, Any]:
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
    dict
        ``recall_at_100_precision``, ``average_precision``, ``precision_at_threshold``,
        ``recall_at_threshold``, ``n_positives``, ``n_queries``, ``n_accepted``, the curve,
        and FAB-MAP's own ``accuracy`` (is the most probable eligible place, before any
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
    return {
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
        "_curve": curve,
        "_correct": correct,
    }


def localize_traverse(
    fabmap: FabMap,
    map_observations: np.ndarray,
    query_observations: np.ndarray,
    *,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Build a map from the reference run and compare every query with it (no insertion).

    Returns
    -------
    log_likelihood : ndarray of shape (n_query, 1 + n_map)
        Column 0 = new place, column j + 1 = reference image j.
    ms_per_query : ndarray of shape (n_query,)
    """
    if fabmap.n_places:
        raise ValueError("localize_traverse needs an empty map")
    fabmap.add(map_observations, frame_ids=list(range(len(map_observations))))
    rows = []
    times = []
    for i in progress_bar(range(len(query_observations)), enabled=progress, desc="localising"):
        t0 = time.perf_counter()
        rows.append(fabmap.compare(query_observations[i][None, :])[0])
        times.append((time.perf_counter() - t0) * 1e3)
    return np.vstack(rows) if rows else np.zeros((0, 1 + fabmap.n_places)), np.asarray(times)


def traverse_metrics(
    log_likelihood: np.ndarray,
    ground_truth: np.ndarray,
    *,
    smoothing: float,
    threshold: float,
    candidates: np.ndarray | None = None,
) -> dict[str, Any]:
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

    Notes
    -----
    ``accuracy`` (top-1) always uses the most probable place, before any verification.
    The precision-recall ranking uses the log-odds of each query's detection.
    """
    from scipy.special import logsumexp

    gt = np.asarray(ground_truth, dtype=bool)
    lp = log_posterior(log_likelihood)
    n = lp.shape[0]
    best = np.argmax(lp[:, 1:], axis=1)
    det = best.copy() if candidates is None else np.asarray(candidates, dtype=np.int64)
    if det.shape != (n,):
        raise ValueError(f"candidates must have shape ({n},), got {det.shape}")
    ok = det >= 0
    safe = np.where(ok, det, 0)
    lp_det = lp[np.arange(n), 1 + safe]
    rest = lp.copy()
    rest[np.arange(n), 1 + safe] = -np.inf
    scores = np.where(ok, lp_det - logsumexp(rest, axis=1), -np.inf)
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
    return {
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
        "_curve": curve,
        "_correct": correct,
        "_best": best,
        "_detections": det,
        "_posterior": np.exp(lp[:, 1:]),
    }
