"""Coarse-to-fine localisation in compact maps (paper A; ALGORITHMS.md sections 16-17).

Global-descriptor localisation against a :class:`~fabplace.compact.CompactMap`:

1. coarse: the top-K cluster representatives nearest to the query;
2. fine: the nearest member image inside those clusters;
3. the position estimate is that image's capture position.

Also: the flat reference (:func:`brute_force_localize`), evaluation helpers (error in
metres, cluster hit rate, place accuracy), environment selection among several compact maps,
and a FAB-MAP coupling (:class:`HierarchicalFabMap`) where each cluster is one FAB-MAP place
and the fine step scores only the member images of the best clusters.

Cost is counted in distance (or place-likelihood) evaluations. A singleton cluster's
representative *is* its only member, so its fine-step distance is the coarse one and is not
counted twice: a query costs ``n_c + sum(|C_a| for chosen clusters with |C_a| > 1)``, which
is N for singleton clusters and n_c for the "downsample" baseline (kept images only).
"""
from __future__ import annotations

import logging
import numbers
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .compact import EXCLUDED, CompactMap
from .compact import as_descriptors as _as_descriptors, relabel as _relabel
from .descriptors.distances import check_metric as _check_metric
from .descriptors.distances import pairwise_distances
from .posterior import PlaceMatch, posterior

logger = logging.getLogger(__name__)

__all__ = [
    "LocalizationResult",
    "HierarchicalLocalizer",
    "brute_force_localize",
    "estimate_positions",
    "localization_error",
    "nearest_position_index",
    "cluster_hit_rate",
    "place_accuracy",
    "select_environment",
    "EnvironmentResult",
    "EnvironmentLocalizer",
    "build_cluster_fabmap",
    "HierarchicalFabMap",
    "HierarchicalMatch",
    "HierarchicalComparison",
]


def _check_top_k(top_k) -> int:
    if isinstance(top_k, (bool, np.bool_)) or not isinstance(top_k, numbers.Integral) or top_k < 1:
        raise ValueError(f"top_k must be an integer >= 1; got {top_k!r}")
    return int(top_k)


def _top_k(scores, k, first_member, *, largest=False):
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


def _coarse_to_fine(cm: CompactMap, Q, D_rep, top_k) -> LocalizationResult:
    """Fine step given the query-representative distances ``D_rep`` (n_q, n_c)."""
    n_q, n_c = D_rep.shape
    k = min(top_k, n_c)
    if n_q == 0:
        return _empty_result(k)
    sizes = cm.cluster_sizes
    first = cm.indices[cm.indptr[:-1]]  # smallest member (the only one of a singleton)
    chosen_idx = _top_k(D_rep, k, first)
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
        self.top_k = _check_top_k(top_k)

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
        Q = _as_descriptors(Q, "Q", n_features=cm.n_features, allow_empty=True)
        D_rep = pairwise_distances(Q, cm.representatives, cm.metric)
        return _coarse_to_fine(cm, Q, D_rep, self.top_k)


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
    X = _as_descriptors(descriptors)
    Q = _as_descriptors(Q, "Q", n_features=X.shape[1], allow_empty=True)
    D = pairwise_distances(Q, X, _check_metric(metric))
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


# --------------------------------------------------------------------------------------
# evaluation helpers (ALGORITHMS.md sections 16-17)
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
    lab = compact_map.labels[t.astype(np.int64)]
    hit = np.any(result.clusters == lab[:, None], axis=1) & (lab != EXCLUDED)
    return float(np.mean(hit))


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
    rows = gt.any(axis=1)
    if not rows.any():
        return float("nan")
    ok = (idx >= 0) & gt[np.arange(gt.shape[0]), np.clip(idx, 0, None)]
    return float(np.count_nonzero(ok & rows)) / int(np.count_nonzero(rows))


# --------------------------------------------------------------------------------------
# several environments (paper A, section 5.3.3)
def _check_maps(compact_maps) -> list[CompactMap]:
    maps = list(compact_maps)
    if not maps:
        raise ValueError("compact_maps is empty; give at least one CompactMap")
    for i, m in enumerate(maps):
        if not isinstance(m, CompactMap):
            raise TypeError(f"compact_maps[{i}] is a {type(m).__name__}, not a CompactMap")
    d = {m.n_features for m in maps}
    if len(d) != 1:
        raise ValueError(f"compact maps have different descriptor lengths {sorted(d)}")
    metrics = {m.metric for m in maps}
    if len(metrics) != 1:
        raise ValueError(f"compact maps use different metrics {sorted(metrics)}; their "
                         "distances are not comparable")
    return maps


def _rep_distances(Q, maps):
    Q = _as_descriptors(Q, "Q", n_features=maps[0].n_features, allow_empty=True)
    return Q, [pairwise_distances(Q, m.representatives, m.metric) for m in maps]


def _select(D_reps, n_q):
    if n_q == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    mins = np.stack([D.min(axis=1) for D in D_reps])  # (n_env, n_q)
    env = np.argmin(mins, axis=0).astype(np.int64)  # ties -> first environment
    return env, mins[env, np.arange(n_q)]


def select_environment(Q, compact_maps: Sequence[CompactMap]):
    """Choose the environment of each query: e* = argmin_e min_a dist(q, r_{e,a}).

    Parameters
    ----------
    Q : array-like of float, shape (n_q, D)
    compact_maps : sequence of CompactMap
        One per environment; same D and metric.

    Returns
    -------
    env_index : ndarray of int64, shape (n_q,)
        Ties go to the first environment.
    distance : ndarray of float64, shape (n_q,)
        Distance to the nearest representative of the chosen environment.
    """
    maps = _check_maps(compact_maps)
    Q, D_reps = _rep_distances(Q, maps)
    return _select(D_reps, Q.shape[0])


@dataclass(frozen=True, eq=False)
class EnvironmentResult:
    """Environment selection plus localisation inside the chosen environment.

    Attributes
    ----------
    environment : ndarray of int64, shape (n_q,)
    environment_distance : ndarray of float64, shape (n_q,)
        Distance to the nearest representative of the chosen environment.
    result : LocalizationResult
        ``map_index`` / ``cluster`` refer to the chosen environment's map;
        ``n_distance_evaluations`` includes every environment's representatives.
    """

    environment: np.ndarray
    environment_distance: np.ndarray
    result: LocalizationResult


class EnvironmentLocalizer:
    """Select an environment among several compact maps, then localise inside it.

    Parameters
    ----------
    maps : sequence of CompactMap
        Same D and metric.
    top_k : int >= 1, default=1
        Clusters searched in the chosen map (clipped to its n_c).
    """

    def __init__(self, maps, *, top_k=1):
        self.maps = _check_maps(maps)
        self.top_k = _check_top_k(top_k)

    def localize(self, Q) -> EnvironmentResult:
        """Localise queries.

        Parameters
        ----------
        Q : array-like of float, shape (n_q, D)

        Returns
        -------
        EnvironmentResult
        """
        Q, D_reps = _rep_distances(Q, self.maps)
        n_q = Q.shape[0]
        env, env_d = _select(D_reps, n_q)
        k = max(min(self.top_k, m.n_clusters) for m in self.maps)
        total_reps = sum(m.n_clusters for m in self.maps)
        map_index = np.zeros(n_q, dtype=np.int64)
        cluster = np.zeros(n_q, dtype=np.int64)
        dist = np.zeros(n_q)
        n_eval = np.zeros(n_q, dtype=np.int64)
        clusters = np.full((n_q, k), EXCLUDED, dtype=np.int64)
        cdist = np.full((n_q, k), np.inf)
        for e, m in enumerate(self.maps):
            sel = np.flatnonzero(env == e)
            if sel.size == 0:
                continue
            # the selection already computed this map's representative distances
            r = _coarse_to_fine(m, Q[sel], D_reps[e][sel], self.top_k)
            map_index[sel] = r.map_index
            cluster[sel] = r.cluster
            dist[sel] = r.distance
            n_eval[sel] = r.n_distance_evaluations - m.n_clusters + total_reps
            clusters[sel, : r.clusters.shape[1]] = r.clusters
            cdist[sel, : r.clusters.shape[1]] = r.cluster_distance
        res = LocalizationResult(map_index, cluster, dist, n_eval, clusters, cdist)
        return EnvironmentResult(environment=env, environment_distance=env_d, result=res)


# --------------------------------------------------------------------------------------
# FAB-MAP coupling: one place per cluster, exact fine step on the members
def _place_map_cls():
    from .place_map import PlaceMap  # lazy: keeps numba out of descriptor-only use

    return PlaceMap


def _members_csr(labels, n):
    lab, _ = _relabel(labels, n)
    keep = lab != EXCLUDED
    n_c = int(lab[keep].max()) + 1
    order = np.flatnonzero(keep)[np.argsort(lab[keep], kind="stable")].astype(np.int64)
    indptr = np.zeros(n_c + 1, dtype=np.int64)
    np.cumsum(np.bincount(lab[keep], minlength=n_c), out=indptr[1:])
    return lab, indptr, order


def build_cluster_fabmap(tree, observations, labels, *, training=None, variant="fabmap1",
                         **fabmap_kwargs):
    """A FAB-MAP with one place per cluster, its model built from all member images.

    Place a (cluster a after relabelling labels to 0..n_c-1 in increasing order) is created
    by ``add`` with its first member and then ``update_place`` with every other member, in
    increasing image order; frame ids are the image indices, so ``place_frames_[a]`` lists
    the members.

    Parameters
    ----------
    tree : ChowLiuTree
        Fitted tree over the V observation bits.
    observations : array-like of {0, 1}, shape (N, V)
        Binary observations of the map images.
    labels : array-like of int, shape (N,)
        Cluster of each image (any integers >= 0; -1 = in no cluster, not added).
    training : array-like of {0, 1}, shape (n_t, V), optional
        Passed to ``add_training`` (needed for ``new_place="sampled"``).
    variant : {"fabmap1", "fabmap2", "lut", "fbo"}, default="fabmap1"
        Place-map variant (:func:`fabplace.maps.make_map`); FabMap2 ORs the members' words.
    **fabmap_kwargs
        Passed to the variant's class (detector model, model, new_place, ...).

    Returns
    -------
    PlaceMap
        Of the variant, with n_c places.
    """
    from .maps import make_map

    fm = make_map(variant, tree, **fabmap_kwargs)
    Z = fm.check_observations(observations, name="observations", allow_1d=False)
    if Z.shape[0] == 0:
        raise ValueError("observations is empty; a cluster map needs at least one image")
    _, indptr, order = _members_csr(labels, Z.shape[0])
    firsts = order[indptr[:-1]]
    fm.add(Z[firsts], frame_ids=firsts)
    for a in range(indptr.size - 1):
        for m in order[indptr[a] + 1: indptr[a + 1]]:
            fm.update_place(a, Z[m], frame_id=int(m))
    if training is not None:
        fm.add_training(training)
    return fm


@dataclass(frozen=True, eq=False)
class HierarchicalComparison:
    """Hierarchical FAB-MAP scores of n_q queries against N member places.

    Attributes
    ----------
    log_likelihood : ndarray of float64, shape (n_q, 1 + N)
        Column 0 = new place, column j + 1 = map image j; -inf for places not evaluated
        (outside the chosen clusters). Feed it to the evaluation code like a
        ``FabMap.compare`` matrix.
    place : ndarray of int64, shape (n_q,)
        Best evaluated map image (the new place is never chosen here; see
        ``new_place_probability``).
    place_log_likelihood : ndarray of float64, shape (n_q,)
    probability : ndarray of float64, shape (n_q,)
        Smoothed posterior of ``place`` over {new place} U {evaluated places} (uniform prior,
        the smoothing of the cluster map).
    new_place_probability : ndarray of float64, shape (n_q,)
    cluster : ndarray of int64, shape (n_q,)
        Cluster of ``place``.
    clusters : ndarray of int64, shape (n_q, K)
        Clusters searched, most probable first.
    cluster_log_posterior : ndarray of float64, shape (n_q, K)
        Their unsmoothed coarse log-posterior over {new place, clusters}.
    n_place_evaluations : ndarray of int64, shape (n_q,)
        Place likelihoods computed: n_c + members of the searched clusters (a singleton
        whose cluster model equals its member model is not counted twice). Flat FAB-MAP
        costs N. The new-place term is not counted (both pay it once).
    """

    log_likelihood: np.ndarray
    place: np.ndarray
    place_log_likelihood: np.ndarray
    probability: np.ndarray
    new_place_probability: np.ndarray
    cluster: np.ndarray
    clusters: np.ndarray
    cluster_log_posterior: np.ndarray
    n_place_evaluations: np.ndarray

    def __len__(self) -> int:
        return int(self.place.shape[0])


@dataclass(frozen=True, eq=False)
class HierarchicalMatch:
    """Hierarchical FAB-MAP result for one query.

    Attributes
    ----------
    place : int
        Best evaluated map image.
    probability : float
        Its smoothed posterior (over the new place and the evaluated places).
    cluster : int
    clusters : ndarray of int64, shape (K,)
    n_place_evaluations : int
    match : PlaceMatch
        Over [new place, N map images]; non-evaluated places have log-likelihood -inf and
        posterior 0.
    """

    place: int
    probability: float
    cluster: int
    clusters: np.ndarray
    n_place_evaluations: int
    match: PlaceMatch


def _safe_log_normalise(ll):
    """Row-wise log-softmax; rows that are all -inf stay -inf (no error)."""
    top = np.max(ll, axis=1, keepdims=True)
    ok = np.isfinite(top)
    shifted = np.where(ok, ll - np.where(ok, top, 0.0), -np.inf)
    with np.errstate(divide="ignore"):
        lse = np.log(np.sum(np.exp(shifted), axis=1, keepdims=True))
    return np.where(ok, shifted - lse, -np.inf)


class HierarchicalFabMap:
    """Coarse-to-fine FAB-MAP: clusters as places, then the member images of the best ones.

    Parameters
    ----------
    cluster_fabmap : PlaceMap
        A place map of any variant (FabMap, FabMap2, FabMapLUT, FabMapFBO) with one place per
        cluster (e.g. from :func:`build_cluster_fabmap`); place a = cluster a after
        relabelling ``labels`` to 0..n_c-1 in increasing order. Its new-place model (and its
        training samples, for "sampled") gives the new-place column, and its ``smoothing``
        the posterior smoothing.
    members : PlaceMap or array-like of {0, 1}, shape (N, V)
        The member places: a place map whose place j is map image j, or the observations of
        the N images (then a map of one-image places of the cluster map's variant and
        settings is built, :meth:`~fabplace.place_map.PlaceMap.empty_like`). It must be the
        same observation model on the same score scale
        (:meth:`~fabplace.place_map.PlaceMap.same_model_as`).
    labels : array-like of int, shape (N,)
        Cluster of each image (-1 = in no cluster: never evaluated).
    top_k : int >= 1, default=1
        Clusters searched in the fine step (clipped to n_c).

    Notes
    -----
    Coarse: log-likelihoods of the query under every cluster place and the new place; the
    top-K clusters by likelihood (= by posterior under the uniform prior; ties -> the cluster
    with the smaller first image). Fine: the exact FAB-MAP log-likelihood against only the
    member places of those clusters (the maps' ``log_likelihood(Z, places)``; under FabMapFBO
    the bail-out then runs among those members). With singleton clusters and top_k = n_c the
    scores equal the flat ``compare`` of the member map. All scores carry the variant's
    per-query constant (:mod:`fabplace.place_map`), which the posteriors ignore.
    """

    def __init__(self, cluster_fabmap, members, labels, *, top_k=1):
        PlaceMap = _place_map_cls()
        if not isinstance(cluster_fabmap, PlaceMap):
            raise TypeError("cluster_fabmap must be a place map (FabMap, FabMap2, FabMapLUT or "
                            f"FabMapFBO); got {type(cluster_fabmap).__name__}")
        self.top_k = _check_top_k(top_k)
        cf = cluster_fabmap
        if isinstance(members, PlaceMap):
            mf = members
        else:
            Z = cf.check_observations(members, name="members", allow_1d=False)
            # new_place=None: the member map's new place is never used (the cluster map's is)
            mf = cf.empty_like(new_place=None)
            mf.add(Z)
        if not mf.same_model_as(cf):
            raise ValueError("the member map and the cluster map use different observation "
                             "models (tree, detector probabilities or model); build both from "
                             "the same tree and parameters")
        n = mf.n_places
        if n == 0:
            raise ValueError("the member map has no places")
        lab, indptr, order = _members_csr(labels, n)
        n_c = indptr.size - 1
        if cf.n_places != n_c:
            raise ValueError(f"labels define {n_c} clusters but cluster_fabmap has "
                             f"{cf.n_places} places; they must correspond one to one")
        sizes = np.diff(indptr)
        first = order[indptr[:-1]]
        # a singleton's fine score is its coarse one when both place models are identical
        reuse = sizes == 1
        if reuse.any():
            idx = np.flatnonzero(reuse)
            same = np.all(cf.place_models(idx) == mf.place_models(first[idx]), axis=1)
            reuse[idx] = same
        self.cluster_fabmap = cf
        self.member_fabmap = mf
        self.labels = lab
        self._indptr, self._order, self._first, self._reuse = indptr, order, first, reuse
        self._n_c, self._n = n_c, n

    @property
    def n_clusters(self) -> int:
        """Number of cluster places n_c."""
        return self._n_c

    @property
    def n_places(self) -> int:
        """Number of member places N."""
        return self._n

    def __repr__(self) -> str:
        return (f"HierarchicalFabMap(n_clusters={self._n_c}, n_places={self._n}, "
                f"top_k={self.top_k})")

    def compare_hierarchical(self, Z) -> HierarchicalComparison:
        """Score queries coarse-to-fine; never changes either map.

        Parameters
        ----------
        Z : array-like of {0, 1}, shape (n_q, V) or (V,)

        Returns
        -------
        HierarchicalComparison
        """
        return self._compare(self.cluster_fabmap.check_observations(Z))[0]

    def _compare(self, Z):
        """Scores plus the log prior used (0 = live hypothesis, -inf = not evaluated)."""
        cf, mf = self.cluster_fabmap, self.member_fabmap
        n_q, n_c, n = Z.shape[0], self._n_c, self._n
        k = min(self.top_k, n_c)
        C = cf.compare(Z)  # (n_q, 1 + n_c)
        scores = np.full((n_q, 1 + n), -np.inf)
        if n_q == 0:
            z = np.zeros(0, dtype=np.int64)
            return HierarchicalComparison(scores, z, np.zeros(0), np.zeros(0), np.zeros(0),
                                          z.copy(), np.zeros((0, k), np.int64), np.zeros((0, k)),
                                          z.copy()), scores.copy()
        scores[:, 0] = C[:, 0]
        chosen_idx = _top_k(C[:, 1:], k, self._first, largest=True)
        rows = np.arange(n_q)
        chosen = np.zeros((n_q, n_c), dtype=bool)
        chosen[rows[:, None], chosen_idx] = True
        n_eval = np.full(n_q, n_c, dtype=np.int64)
        evaluated = np.zeros((n_q, n), dtype=bool)
        ru = np.flatnonzero(self._reuse)
        if ru.size:
            qi, ai = np.nonzero(chosen[:, ru])
            scores[qi, 1 + self._first[ru[ai]]] = C[qi, 1 + ru[ai]]
            evaluated[qi, self._first[ru[ai]]] = True
        for a in np.flatnonzero(chosen.any(axis=0) & ~self._reuse):
            sel = np.flatnonzero(chosen[:, a])
            mem = self._order[self._indptr[a]:self._indptr[a + 1]]
            scores[sel[:, None], 1 + mem[None, :]] = mf.log_likelihood(Z[sel], places=mem)
            evaluated[sel[:, None], mem[None, :]] = True
            n_eval[sel] += mem.size
        place_sc = np.where(evaluated, scores[:, 1:], -np.inf)
        place = np.argmax(place_sc, axis=1)
        dead = ~np.isfinite(place_sc[rows, place])  # impossible under every evaluated place
        place[dead] = np.argmax(evaluated[dead], axis=1)
        live = np.concatenate([np.full((n_q, 1), cf.new_place is not None), evaluated], axis=1)
        log_prior = np.where(live, 0.0, -np.inf)
        probs = posterior(scores, log_prior, smoothing=cf.smoothing)
        coarse = _safe_log_normalise(C)
        return HierarchicalComparison(
            log_likelihood=scores,
            place=place.astype(np.int64),
            place_log_likelihood=scores[rows, 1 + place],
            probability=probs[rows, 1 + place],
            new_place_probability=probs[:, 0],
            cluster=self.labels[place].astype(np.int64),
            clusters=chosen_idx.astype(np.int64),
            cluster_log_posterior=np.take_along_axis(coarse[:, 1:], chosen_idx, axis=1),
            n_place_evaluations=n_eval,
        ), log_prior

    def localize(self, z) -> HierarchicalMatch:
        """Hierarchical match of one query.

        Parameters
        ----------
        z : array-like of {0, 1}, shape (V,) or (1, V)

        Returns
        -------
        HierarchicalMatch
        """
        Z = self.cluster_fabmap.check_observations(z, name="z")
        if Z.shape[0] != 1:
            raise ValueError(f"z must be one observation of shape ({Z.shape[1]},); got "
                             f"{Z.shape[0]} rows (use compare_hierarchical for many)")
        r, log_prior = self._compare(Z)
        from .place_map import place_match

        match = place_match(r.log_likelihood[0], log_prior[0],
                            smoothing=self.cluster_fabmap.smoothing)
        return HierarchicalMatch(place=int(r.place[0]), probability=float(r.probability[0]),
                                 cluster=int(r.cluster[0]), clusters=r.clusters[0],
                                 n_place_evaluations=int(r.n_place_evaluations[0]), match=match)
