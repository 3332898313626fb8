"""Coarse-to-fine localisation of global descriptors in a compact map (paper A; ALGORITHMS.md 16-17).

1. coarse: the top-K cluster representatives nearest to the query;
2. fine: the nearest member image inside those clusters;
3. the position estimate is that image's capture position.

Also the flat reference, :func:`brute_force_localize`. Cost is counted in distance
evaluations. A singleton cluster's representative *is* its only member, so its fine-step
distance is the coarse one and is not counted twice: a query costs
``n_c + sum(|C_a| for chosen clusters with |C_a| > 1)``, which is N for singleton clusters and
n_c for the "downsample" baseline (kept images only).
"""
from __future__ import annotations

import logging
import numbers
from dataclasses import dataclass

import numpy as np

from ..compact import EXCLUDED, CompactMap, as_descriptors
from ..descriptors.distances import check_metric, pairwise_distances

logger = logging.getLogger(__name__)

__all__ = ["LocalizationResult", "HierarchicalLocalizer", "brute_force_localize", "check_top_k",
           "top_k_columns", "coarse_to_fine"]


def check_top_k(top_k) -> int:
    if isinstance(top_k, (bool, np.bool_)) or not isinstance(top_k, numbers.Integral) or top_k < 1:
        raise ValueError(f"top_k must be an integer >= 1; got {top_k!r}")
    return int(top_k)


def top_k_columns(scores, k, first_member, *, largest=False):
    """Column indices of the k best entries per row, best first.

    Ties go to the cluster whose first member has the smaller image index, so singleton
    clusters reproduce brute force's "smallest index wins" exactly.
    """
    perm = np.argsort(first_member, kind="stable")
    key = -scores[:, perm] if largest else scores[:, perm]
    return perm[np.argsort(key, axis=1, kind="stable")[:, :k]]


# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LocalizationResult:
    """Localisation of n_q queries in a map of global descriptors.

    Attributes
    ----------
    map_index : ndarray of int64, shape (n_q,)
        Best map image (row of the map's descriptors) per query.
    cluster : ndarray of int64, shape (n_q,)
        Cluster of that image (-1 for :func:`brute_force_localize`).
    distance : ndarray of float64, shape (n_q,)
        Distance between the query and that image.
    n_distance_evaluations : ndarray of int64, shape (n_q,)
        Descriptor distances computed for the query (coarse + fine).
    clusters : ndarray of int64, shape (n_q, K)
        The clusters searched in the fine step, nearest representative first (K = 0 for
        brute force; -1 pads rows of an :class:`EnvironmentLocalizer` result whose map has
        fewer clusters than K).
    cluster_distance : ndarray of float64, shape (n_q, K)
        Distances to their representatives (inf for padding).
    """

    map_index: np.ndarray
    cluster: np.ndarray
    distance: np.ndarray
    n_distance_evaluations: np.ndarray
    clusters: np.ndarray
    cluster_distance: np.ndarray

    def __len__(self) -> int:
        return int(self.map_index.shape[0])


def _empty_result(k):
    z = np.zeros(0, dtype=np.int64)
    return LocalizationResult(z, z.copy(), np.zeros(0), z.copy(), np.zeros((0, k), np.int64),
                              np.zeros((0, k)))


def coarse_to_fine(cm: CompactMap, Q, D_rep, top_k) -> LocalizationResult:
    """Fine step given the query-representative distances ``D_rep`` (n_q, n_c)."""
    n_q, n_c = D_rep.shape
    k = min(top_k, n_c)
    if n_q == 0:
        return _empty_result(k)
    sizes = cm.cluster_sizes
    first = cm.indices[cm.indptr[:-1]]  # smallest member (the only one of a singleton)
    chosen_idx = top_k_columns(D_rep, k, first)
    rows = np.arange(n_q)
    chosen = np.zeros((n_q, n_c), dtype=bool)
    chosen[rows[:, None], chosen_idx] = True
    best_d = np.full(n_q, np.inf)
    best_j = np.full(n_q, np.iinfo(np.int64).max, dtype=np.int64)
    n_eval = np.full(n_q, n_c, dtype=np.int64)

    single = np.flatnonzero(sizes == 1)
    if single.size:
        # columns in increasing image order so argmin breaks ties towards the smaller image
        single = single[np.argsort(first[single], kind="stable")]
        D = np.where(chosen[:, single], D_rep[:, single], np.inf)
        arg = np.argmin(D, axis=1)
        d = D[rows, arg]
        has = np.isfinite(d)
        best_d[has] = d[has]
        best_j[has] = first[single[arg[has]]]

    X = cm.descriptors
    for a in np.flatnonzero(chosen.any(axis=0) & (sizes > 1)):
        sel = np.flatnonzero(chosen[:, a])
        mem = cm.members(a)
        D = pairwise_distances(Q[sel], X[mem], cm.metric)
        arg = np.argmin(D, axis=1)
        d = D[np.arange(sel.size), arg]
        j = mem[arg]
        better = (d < best_d[sel]) | ((d == best_d[sel]) & (j < best_j[sel]))
        best_d[sel[better]] = d[better]
        best_j[sel[better]] = j[better]
        n_eval[sel] += mem.size
    return LocalizationResult(
        map_index=best_j,
        cluster=cm.labels[best_j].astype(np.int64),
        distance=best_d,
        n_distance_evaluations=n_eval,
        clusters=chosen_idx.astype(np.int64),
        cluster_distance=np.take_along_axis(D_rep, chosen_idx, axis=1),
    )


class HierarchicalLocalizer:
    """Coarse-to-fine nearest-neighbour localisation in a compact map (paper A, section 4.3).

    Parameters
    ----------
    compact_map : CompactMap
    top_k : int >= 1, default=1
        Number of nearest clusters searched in the fine step (clipped to n_c; top_k = n_c
        searches every assigned image, i.e. brute force over them).

    Notes
    -----
    Ties (equal distances) go, in the coarse step, to the cluster whose first member has the
    smaller image index and, in the fine step, to the smaller image index; so singleton
    clusters give exactly :func:`brute_force_localize`, ties included.
    """

    def __init__(self, compact_map, *, top_k=1):
        if not isinstance(compact_map, CompactMap):
            raise TypeError(f"compact_map must be a CompactMap; got {type(compact_map).__name__}")
        self.compact_map = compact_map
        self.top_k = check_top_k(top_k)

    def __repr__(self) -> str:
        return f"HierarchicalLocalizer({self.compact_map!r}, top_k={self.top_k})"

    def localize(self, Q) -> LocalizationResult:
        """Localise queries.

        Parameters
        ----------
        Q : array-like of float, shape (n_q, D)
            Query descriptors (n_q may be 0).

        Returns
        -------
        LocalizationResult
        """
        cm = self.compact_map
        Q = as_descriptors(Q, "Q", n_features=cm.n_features, allow_empty=True)
        D_rep = pairwise_distances(Q, cm.representatives, cm.metric)
        return coarse_to_fine(cm, Q, D_rep, self.top_k)


def brute_force_localize(Q, descriptors, metric="euclidean") -> LocalizationResult:
    """Flat nearest-neighbour localisation (paper A, section 4.2): N distances per query.

    Parameters
    ----------
    Q : array-like of float, shape (n_q, D)
    descriptors : array-like of float, shape (N, D)
        Map descriptors (N >= 1).
    metric : {"euclidean", "cosine", "correlation"}, default="euclidean"

    Returns
    -------
    LocalizationResult
        ``cluster`` = -1 and ``clusters`` of shape (n_q, 0); ties go to the smaller index.
    """
    X = as_descriptors(descriptors)
    Q = as_descriptors(Q, "Q", n_features=X.shape[1], allow_empty=True)
    D = pairwise_distances(Q, X, check_metric(metric))
    n_q = Q.shape[0]
    if n_q == 0:
        return _empty_result(0)
    idx = np.argmin(D, axis=1).astype(np.int64)
    return LocalizationResult(
        map_index=idx,
        cluster=np.full(n_q, EXCLUDED, dtype=np.int64),
        distance=D[np.arange(n_q), idx],
        n_distance_evaluations=np.full(n_q, X.shape[0], dtype=np.int64),
        clusters=np.zeros((n_q, 0), dtype=np.int64),
        cluster_distance=np.zeros((n_q, 0)),
    )
