"""Metrics of localisation against a compact map: position error, cluster hit rate, place accuracy.

For :mod:`fabplace.hierarchical` results (ALGORITHMS.md sections 16-17).
"""
from __future__ import annotations

import numpy as np

from ..compact import CompactMap
from ..descriptors.distances import pairwise_distances
from ..hierarchical import LocalizationResult
from .metrics import cluster_hit_rate as metrics_cluster_hit_rate
from .metrics import top1_accuracy

__all__ = ["estimate_positions", "localization_error", "nearest_position_index", "cluster_hit_rate",
           "place_accuracy"]


def _as_positions(x, name):
    arr = np.asarray(x)
    if arr.dtype == object or arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be a real numeric array; got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"{name} must be 2-D (n, P); got shape {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def estimate_positions(result: LocalizationResult, compact_map: CompactMap, *,
                       level="image") -> np.ndarray:
    """Position estimate of each query.

    Parameters
    ----------
    result : LocalizationResult
        From a localiser over ``compact_map``.
    compact_map : CompactMap
        Must hold positions.
    level : {"image", "cluster"}, default="image"
        "image": capture position of the chosen map image (coarse-to-fine); "cluster": mean
        position of the nearest cluster (paper A's coarse-only estimate).

    Returns
    -------
    ndarray of float64, shape (n_q, P)
    """
    if compact_map.positions is None:
        raise ValueError("the compact map has no positions; build it with positions=...")
    if level == "image":
        return compact_map.positions[result.map_index]
    if level == "cluster":
        if result.clusters.shape[1] == 0:
            raise ValueError("level='cluster' needs a hierarchical result (clusters searched)")
        return compact_map.cluster_positions[result.clusters[:, 0]]
    raise ValueError(f"level must be 'image' or 'cluster'; got {level!r}")


def localization_error(pred_positions, true_positions) -> np.ndarray:
    """Euclidean distance between estimated and true positions (metres if they are).

    Parameters
    ----------
    pred_positions : array-like of float, shape (n_q, P)
    true_positions : array-like of float, shape (n_q, P)

    Returns
    -------
    ndarray of float64, shape (n_q,)
    """
    p = _as_positions(pred_positions, "pred_positions")
    t = _as_positions(true_positions, "true_positions")
    if p.shape != t.shape:
        raise ValueError(f"pred_positions {p.shape} and true_positions {t.shape} differ in shape")
    return np.sqrt(np.sum((p - t) ** 2, axis=1))


def nearest_position_index(query_positions, map_positions) -> np.ndarray:
    """Geometrically nearest map image of each query position (ground truth helper).

    Parameters
    ----------
    query_positions : array-like of float, shape (n_q, P)
    map_positions : array-like of float, shape (N, P), N >= 1

    Returns
    -------
    ndarray of int64, shape (n_q,)
        Ties go to the smaller index.
    """
    q = _as_positions(query_positions, "query_positions")
    m = _as_positions(map_positions, "map_positions")
    if m.shape[0] == 0:
        raise ValueError("map_positions is empty")
    if q.shape[1] != m.shape[1]:
        raise ValueError(f"query_positions {q.shape} and map_positions {m.shape} differ in P")
    if q.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    return np.argmin(pairwise_distances(q, m, "euclidean"), axis=1).astype(np.int64)


def cluster_hit_rate(result: LocalizationResult, compact_map: CompactMap,
                     nearest_true_index) -> float:
    """Fraction of queries whose true map image lies in a searched cluster.

    Parameters
    ----------
    result : LocalizationResult
        From :class:`HierarchicalLocalizer` over ``compact_map``.
    compact_map : CompactMap
    nearest_true_index : array-like of int, shape (n_q,)
        The geometrically nearest (or otherwise true) map image of each query, e.g. from
        :func:`nearest_position_index`. An image in no cluster (label -1, a non-kept image
        of "downsample") counts as a miss.

    Returns
    -------
    float
        NaN when there are no queries.
    """
    t = np.asarray(nearest_true_index)
    n_q = len(result)
    if t.ndim != 1 or t.shape[0] != n_q:
        raise ValueError(f"nearest_true_index must have shape ({n_q},); got {t.shape}")
    if t.size and (t.dtype.kind not in "iu" or t.min() < 0 or t.max() >= compact_map.n_images):
        raise ValueError(f"nearest_true_index must hold integers in [0, {compact_map.n_images})")
    if result.clusters.shape[1] == 0:
        raise ValueError("cluster_hit_rate needs a hierarchical result (no clusters searched)")
    if n_q == 0:
        return float("nan")
    # one true image per query: the general rate over a ground-truth matrix
    gt = np.zeros((n_q, compact_map.n_images), dtype=bool)
    gt[np.arange(n_q), t.astype(np.int64)] = True
    return metrics_cluster_hit_rate(result.clusters, compact_map.labels, gt)


def place_accuracy(map_index, ground_truth) -> float:
    """Fraction of queries (with a true match) whose chosen map image is a true match.

    Parameters
    ----------
    map_index : array-like of int, shape (n_q,)
        Chosen image per query (-1 = none, always wrong).
    ground_truth : array-like of bool, shape (n_q, N)

    Returns
    -------
    float
        Queries without any true match are left out; NaN if none has one (the convention
        of :func:`fabplace.evaluation.metrics.top1_accuracy`).
    """
    gt = np.asarray(ground_truth)
    idx = np.asarray(map_index)
    if gt.ndim != 2 or gt.dtype.kind not in "bui":
        raise ValueError(f"ground_truth must be a 2-D boolean matrix (n_q, N); got {gt.shape} {gt.dtype}")
    gt = gt.astype(bool)
    if idx.shape != (gt.shape[0],) or (idx.size and idx.dtype.kind not in "iu"):
        raise ValueError(f"map_index must hold {gt.shape[0]} integers; got shape {idx.shape}")
    if idx.size and idx.max() >= gt.shape[1]:
        raise ValueError(f"map_index holds {int(idx.max())}, outside the {gt.shape[1]} map images")
    return top1_accuracy(idx, gt)
