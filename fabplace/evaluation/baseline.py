"""The trivial baseline every place-recognition table should show beside the method.

``thumbnail``: each image shrunk to a 16 x 12 grey thumbnail, zero mean and unit norm over
the whole thumbnail, the nearest reference by correlation (Milford's "how low can you go"
observation: tiny images already recognise places). Traverses: every query against the
reference run. Sequences: every frame against the frames older than the window, as the
loop-closure protocol does. No model, no training, no threshold.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..choices import BASELINES  # declared once there
from ..descriptors import Thumbnail
from ..fusion import similarity_matrix
from .metrics import dilate_ground_truth, recall_at_k, top1_accuracy

__all__ = ["BASELINES", "thumbnail_descriptor", "baseline_metrics"]

#: Baselines offered by ``fabplace evaluate --baseline``.


def thumbnail_descriptor() -> Thumbnail:
    """The baseline thumbnail: 16 x 12, whole-image zero mean, unit norm."""
    return Thumbnail(width=16, height=12, patch=None)


def baseline_metrics(
    kind: str,
    map_descriptors: np.ndarray,
    query_descriptors: np.ndarray | None,
    ground_truth: np.ndarray,
    *,
    tolerance: int = 0,
    window: int = 0,
    recall_at: Sequence[int] = (1, 5, 10),
) -> dict[str, Any]:
    """Top-1 accuracy and Recall@K of nearest-neighbour matching by correlation.

    Parameters
    ----------
    kind : {"traverses", "sequence"}
    map_descriptors : ndarray of shape (n_map, D)
        Reference descriptors (sequences: every frame).
    query_descriptors : ndarray of shape (n_query, D) or None
        Query descriptors (None for sequences).
    ground_truth : bool ndarray of shape (n_query, n_map)
    tolerance : int
        Match tolerance in frames.
    window : int
        Sequences: the most recent ``window`` frames are not candidates.
    recall_at : sequence of int

    Returns
    -------
    dict
        ``accuracy`` (= Recall@1), ``recall_at`` {K: value}, ``n_queries``, ``n_positives``.
    """
    gt = np.asarray(ground_truth, dtype=bool)
    gt_tol = dilate_ground_truth(gt, int(tolerance)) if tolerance else gt
    if kind == "traverses":
        S = similarity_matrix(query_descriptors, map_descriptors, similarity="correlation")
    elif kind == "sequence":
        S = similarity_matrix(map_descriptors, map_descriptors, similarity="correlation")
        n = S.shape[0]
        # frame i may match frames j < i - window only (older than the window)
        eligible = np.arange(n)[None, :] < (np.arange(n)[:, None] - int(window))
        S = np.where(eligible, S, -np.inf)
    else:
        raise ValueError(f"unknown dataset kind {kind!r}")
    has = gt.any(axis=1)
    best = np.where(np.isfinite(S).any(axis=1), np.argmax(S, axis=1), -1)
    recall = recall_at_k(S, gt_tol & has[:, None], recall_at)
    return {
        "method": "thumbnail baseline (16x12, correlation)",
        "accuracy": float(top1_accuracy(best, gt_tol)),
        "recall_at": {str(k): v for k, v in recall.items()},
        "n_queries": int(S.shape[0]),
        "n_positives": int(has.sum()),
        "match_tolerance_frames": int(tolerance),
    }
