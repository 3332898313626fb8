"""Coarse-to-fine localisation of global descriptors in a compact map (paper A; ALGORITHMS.md 16-17).

1. coarse: the top-K cluster representatives nearest to the query (K fixed, or per query by
   the calibrated gap rule: :func:`clusters_searched`, :func:`calibrate_gap_ratio`);
2. fine: the nearest member image inside those clusters, batched (:func:`coarse_to_fine`):
   euclidean in one compiled loop over every (query, searched cluster) pair, cosine and
   correlation in one distance call per searched cluster over all its queries
   (:func:`fine_step_per_query` is the per-query reference it equals, up to ties);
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

from .._kernels.nearest import _nearest_in_clusters_jit
from ..compact import EXCLUDED, CompactMap, as_descriptors
from ..descriptors.distances import check_metric, pairwise_distances

logger = logging.getLogger(__name__)

__all__ = ["LocalizationResult", "HierarchicalLocalizer", "brute_force_localize", "check_top_k",
           "top_k_columns", "coarse_to_fine", "fine_step_per_query", "clusters_searched",
           "calibrate_gap_ratio", "default_n_clusters"]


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


def clusters_searched(D_rep, ratio) -> np.ndarray:
    """Adaptive number of clusters per query: the gap rule.

    Query i searches every cluster whose representative is at most ``ratio`` times as far as
    its nearest one: ``k_i = #{a : D_rep[i, a] <= ratio * min_b D_rep[i, b]}``. The searched
    clusters are the k_i nearest (a prefix of the coarse order), so k_i in [1, n_c] and a
    larger ``ratio`` never searches fewer clusters.

    Parameters
    ----------
    D_rep : ndarray of float, shape (n_q, n_c)
        Query-representative distances (n_c >= 1).
    ratio : float >= 1, or ndarray of float >= 1, shape (n_q,)
        From :func:`calibrate_gap_ratio`, or one per query from :meth:`GapRule.ratios`
        (inf searches every cluster).

    Returns
    -------
    ndarray of int64, shape (n_q,)
    """
    D = np.asarray(D_rep, dtype=np.float64)
    if D.ndim != 2 or D.shape[1] == 0:
        raise ValueError(f"D_rep must have shape (n_q, n_c) with n_c >= 1; got {D.shape}")
    r = np.asarray(ratio, dtype=np.float64)
    if r.ndim > 1 or (r.ndim == 1 and r.shape != (D.shape[0],)):
        raise ValueError(f"ratio must be a number or one per query ({D.shape[0]},); got shape {r.shape}")
    if not np.all(r >= 1.0):
        raise ValueError(f"ratio must be >= 1 (or inf); got {ratio!r}")
    if D.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    d1 = D.min(axis=1, keepdims=True)
    r = np.broadcast_to(r, (D.shape[0],))[:, None]
    with np.errstate(invalid="ignore"):  # inf * 0 (a query on a representative): search all
        bound = np.where(np.isinf(r), np.inf, r * d1)
    return np.count_nonzero(D <= bound, axis=1).astype(np.int64).clip(1, None)


def calibrate_gap_ratio(cm: CompactMap, *, miss_rate=0.1, n_samples=500, random_state=0) -> float:
    """Gap ratio of :func:`clusters_searched` from the map itself (leave-one-out).

    Each of up to ``n_samples`` sampled map images stands in for a query: its nearest *other*
    map image is the match, and its own cluster's representative is recomputed without it
    (a query is not in the map). The ratio, for that pseudo-query, between the distance to
    the representative of the match's cluster and the distance to the nearest
    representative is the smallest gap ratio that still searches the match's cluster. The
    result is the ``1 - miss_rate`` quantile of these ratios: the match's cluster is searched
    for a fraction ``1 - miss_rate`` of the map's own images. Queries far from the map (a
    small nearest-representative distance relative to the gaps does not hold) search more
    clusters, since the rule is relative to each query's nearest representative.

    Parameters
    ----------
    cm : CompactMap
    miss_rate : float in (0, 1), default=0.1
        Target fraction of pseudo-queries whose match's cluster is not searched.
    n_samples : int >= 1, default=500
        Map images used as pseudo-queries (all of them when the map has fewer).
    random_state : int, Generator or None, default=0

    Returns
    -------
    float >= 1
        1.0 for a map with one cluster or one assigned image.
    """
    # the noise-free level of the rule, in one bin: the same sampled images and quantile
    return calibrate_gap_rule(cm, miss_rate=miss_rate, n_samples=n_samples, random_state=random_state,
                              noise_levels=(0.0,), n_bins=1).max_ratio


#: Noise levels of :func:`calibrate_gap_rule`'s pseudo-queries, in units of the map's own
#: neighbour spacing per dimension (0 = the leave-one-out pseudo-queries of
#: :func:`calibrate_gap_ratio`): a revisit is rarely as close to its match as two
#: neighbouring map images are, and up to four times farther covers queries for which flat
#: search itself mostly fails (synthetic 100k: 20 % of those find their source).
GAP_NOISE_LEVELS = (0.0, 1.0, 2.0, 4.0)
#: Bins of the nearest-representative distance over which the ratio is calibrated.
GAP_BINS = 8


@dataclass(frozen=True)
class GapRule:
    """The gap ratio as a function of a query's distance to its nearest representative.

    Query i uses ``ratios[searchsorted(edges, d1_i)]``: a query far from every representative
    (a noisy revisit, a changed scene) gets the ratio calibrated on pseudo-queries as far,
    one close to the map the ratio of the map's own images.

    Attributes
    ----------
    edges : ndarray of float, shape (n_bins - 1,)
        Increasing bin edges of the nearest-representative distance.
    ratios : ndarray of float, shape (n_bins,)
        Gap ratio per bin, >= 1 and non-decreasing (a farther query never searches fewer
        clusters for the same distances).
    """

    edges: np.ndarray
    ratios: np.ndarray

    def ratios_for(self, d1) -> np.ndarray:
        """Per-query gap ratios for nearest-representative distances ``d1`` (n_q,)."""
        return self.ratios[np.searchsorted(self.edges, np.asarray(d1, dtype=np.float64))]

    @property
    def max_ratio(self) -> float:
        """The largest ratio (what the farthest queries use)."""
        return float(self.ratios[-1])


def calibrate_gap_rule(cm: CompactMap, *, miss_rate=0.1, n_samples=500, random_state=0,
                       noise_levels=GAP_NOISE_LEVELS, n_bins=GAP_BINS) -> GapRule:
    """Gap ratios of :func:`clusters_searched` calibrated on pseudo-queries of several noise levels.

    :func:`calibrate_gap_ratio` samples the map's own images: their nearest other image is
    nearly always in their own, nearest cluster, so its ratio is often 1 and a query
    noisier than the map's neighbours (every revisit under other light or weather) searches
    one cluster and misses its match more often than ``miss_rate``. Here the sampled images
    are also displaced by isotropic Gaussian noise of ``level * s`` per dimension, ``s`` the
    median distance from a sampled image to its nearest other image over sqrt(D), and their
    match is then their nearest map image (flat search's answer, which the fine step should
    reproduce). The pooled pseudo-queries are binned by their distance to the nearest
    representative, the one thing known of a real query before the fine step; each bin's
    ratio is the ``1 - miss_rate`` quantile of the ratios its pseudo-queries need.

    Parameters
    ----------
    cm : CompactMap
    miss_rate : float in (0, 1), default=0.1
    n_samples : int >= 1, default=500
        Map images sampled (each used at every noise level).
    random_state : int, Generator or None, default=0
    noise_levels : sequence of float >= 0, default :data:`GAP_NOISE_LEVELS`
        0 stands for the leave-one-out pseudo-queries of :func:`calibrate_gap_ratio`.
    n_bins : int >= 1, default :data:`GAP_BINS`

    Returns
    -------
    GapRule
        One bin of ratio 1 for a map with one cluster or one assigned image.
    """
    miss_rate = float(miss_rate)
    if not 0.0 < miss_rate < 1.0:
        raise ValueError(f"miss_rate must be in (0, 1); got {miss_rate!r}")
    for name, v, low in (("n_samples", n_samples, 1), ("n_bins", n_bins, 1)):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Integral) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}; got {v!r}")
    levels = np.asarray(noise_levels, dtype=np.float64)
    if levels.ndim != 1 or levels.size == 0 or not np.all(np.isfinite(levels) & (levels >= 0)):
        raise ValueError(f"noise_levels must be a non-empty sequence of finite values >= 0; got {noise_levels!r}")
    assigned = cm.indices
    if cm.n_clusters == 1 or assigned.size < 2:
        return GapRule(np.zeros(0), np.ones(1))
    rng = np.random.default_rng(random_state)
    m = min(int(n_samples), assigned.size)
    P = np.sort(rng.choice(assigned, size=m, replace=False))
    X = cm.descriptors
    XP = X[P]
    rows = np.arange(m)
    nearest = _nearest_other(XP, P, X, assigned, cm.metric)  # each sampled image's nearest other
    spacing = float(np.median(np.linalg.norm(X[nearest] - XP, axis=1))) / np.sqrt(X.shape[1])
    t_all, need_all = [], []
    for level in levels:
        if level == 0.0:
            D_rep, match = _leave_one_out_distances(cm, P, XP), nearest
        else:
            Qn = XP + rng.normal(0.0, level * spacing, XP.shape)
            match = _nearest_other(Qn, np.full(m, -1), X, assigned, cm.metric)  # nothing excluded
            D_rep = pairwise_distances(Qn, cm.representatives, cm.metric)
        d1 = D_rep.min(axis=1)
        d_match = D_rep[rows, cm.labels[match]]
        with np.errstate(divide="ignore", invalid="ignore"):
            need = np.where(d_match <= d1, 1.0, d_match / d1)
        t_all.append(d1)
        need_all.append(need)
    t = np.concatenate(t_all)
    need = np.concatenate(need_all)
    k = int(min(n_bins, max(1, t.size // 50)))  # >= 50 pseudo-queries per bin
    edges = np.unique(np.quantile(t, np.linspace(0.0, 1.0, k + 1)[1:-1])) if k > 1 else np.zeros(0)
    bins = np.searchsorted(edges, t)
    ratios = np.ones(edges.size + 1)
    for b in range(edges.size + 1):
        inside = need[bins == b]
        if inside.size:
            ratios[b] = max(1.0, float(np.quantile(inside, 1.0 - miss_rate, method="higher")))
    ratios = np.maximum.accumulate(ratios)
    logger.debug("gap rule from %d pseudo-queries (miss rate %.3g): edges %s ratios %s",
                 t.size, miss_rate, np.round(edges, 4), np.round(ratios, 4))
    return GapRule(edges, ratios)


def _leave_one_out_distances(cm: CompactMap, P, XP):
    """Distances (len(P), n_c) from map images ``P`` (descriptors ``XP``), standing in for
    queries, to the representatives, each one's own cluster's recomputed without it (a query
    is not in the map)."""
    D_rep = pairwise_distances(XP, cm.representatives, cm.metric)
    own = cm.labels[P]
    n_own = cm.cluster_sizes[own]
    rows = np.arange(P.size)
    multi = n_own > 1
    loo = (cm.representatives[own[multi]] * n_own[multi, None] - XP[multi]) / (n_own[multi, None] - 1)
    D_rep[rows[multi], own[multi]] = np.diagonal(pairwise_distances(XP[multi], loo, cm.metric)) \
        if multi.any() else np.zeros(0)
    D_rep[rows[~multi], own[~multi]] = np.inf  # a singleton without its image is empty
    return D_rep


def _nearest_other(XP, P, X, assigned, metric, block=2_000_000):
    """Nearest assigned map image of each row of ``XP`` (map images ``P``), itself excluded.

    Euclidean distances are ranked by the BLAS expansion |x|^2 + |y|^2 - 2 x.y (this only
    picks the match; its distances are recomputed exactly by the caller).
    """
    Y = X[assigned]
    out = np.empty(P.size, dtype=np.int64)
    step = max(1, block // max(Y.shape[0], 1))
    yy = np.einsum("ij,ij->i", Y, Y) if metric == "euclidean" else None
    for s in range(0, P.size, step):
        A = XP[s:s + step]
        if metric == "euclidean":
            D = yy[None, :] - 2.0 * (A @ Y.T)  # + |a|^2, constant per row
        else:
            D = pairwise_distances(A, Y, metric)
        D[assigned[None, :] == P[s:s + step, None]] = np.inf
        out[s:s + step] = assigned[np.argmin(D, axis=1)]
    return out


def _sorted_members(cm: CompactMap) -> np.ndarray:
    """Map descriptors in cluster order (cluster a = rows indptr[a]:indptr[a + 1])."""
    return np.ascontiguousarray(cm.descriptors[cm.indices])


def coarse_to_fine(cm: CompactMap, Q, D_rep, top_k, *, n_search=None,
                   members=None) -> LocalizationResult:
    """Batched fine step given the query-representative distances ``D_rep`` (n_q, n_c).

    Query i searches its ``n_search[i]`` nearest clusters (default ``top_k`` for every
    query, clipped to n_c). Euclidean: one compiled loop over every (query, searched
    cluster) pair (a distance call per cluster cost ~20 us of fixed overhead, more than its
    arithmetic on maps of a few hundred images); cosine and correlation: the queries grouped
    by searched cluster, one distance call per cluster. The result equals
    :func:`fine_step_per_query` up to the last bit of the distances (the loop sums four
    running sums, cdist one): images at equal distance may be picked either way, every
    other pick is the same.

    Parameters
    ----------
    cm : CompactMap
    Q : ndarray of float64, shape (n_q, D)
        Validated queries.
    D_rep : ndarray of float64, shape (n_q, n_c)
    top_k : int >= 1
    n_search : ndarray of int, shape (n_q,), optional
        Clusters searched per query (each clipped to [1, n_c]); overrides ``top_k``.
    members : ndarray of float64, shape (n_assigned, D), optional
        ``cm.descriptors[cm.indices]``, cached by the caller.

    Returns
    -------
    LocalizationResult
        ``clusters`` has K = max searched columns; -1 / inf pad the rows of queries that
        searched fewer.
    """
    n_q, n_c = D_rep.shape
    if n_search is None:
        ks = np.full(n_q, min(top_k, n_c), dtype=np.int64)
    else:
        ks = np.clip(np.asarray(n_search, dtype=np.int64), 1, n_c)
        if ks.shape != (n_q,):
            raise ValueError(f"n_search must have shape ({n_q},); got {ks.shape}")
    k = int(ks.max()) if n_q else min(top_k, n_c)
    if n_q == 0:
        return _empty_result(k)
    sizes = cm.cluster_sizes
    first = cm.indices[cm.indptr[:-1]]  # smallest member (the only one of a singleton)
    order = top_k_columns(D_rep, k, first)
    searched = np.arange(k)[None, :] < ks[:, None]
    qi, pos = np.nonzero(searched)
    ca = order[qi, pos]
    n_eval = n_c + np.bincount(qi, weights=np.where(sizes[ca] > 1, sizes[ca], 0),
                               minlength=n_q).astype(np.int64)
    one = sizes[ca] == 1
    # candidates (query, distance, image): a singleton's representative is its image, so its
    # distance is the coarse one; every other searched cluster gives each of its queries one
    cq, cd, cj = qi[one], D_rep[qi[one], ca[one]], first[ca[one]]
    # per query: the smallest distance, then among equal ones the smallest image index
    best_d = np.full(n_q, np.inf)
    np.minimum.at(best_d, cq, cd)
    tie = cd == best_d[cq]
    best_j = np.full(n_q, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(best_j, cq[tie], cj[tie])
    qi, ca = qi[~one], ca[~one]
    if qi.size:
        Xs = _sorted_members(cm) if members is None else members
        if cm.metric == "euclidean":  # one compiled loop over the (query, cluster) pairs
            _nearest_in_clusters_jit(np.ascontiguousarray(Q, dtype=np.float64), Xs,
                                     cm.indptr.astype(np.int64, copy=False),
                                     cm.indices.astype(np.int64, copy=False),
                                     qi.astype(np.int64, copy=False), ca.astype(np.int64, copy=False),
                                     best_d, best_j)
        else:  # one distance call per cluster (the unit-row products of cosine / correlation)
            _nearest_per_cluster(cm, Q, Xs, qi, ca, best_d, best_j)
    clusters = np.where(searched, order, EXCLUDED).astype(np.int64)
    rep_dist = np.where(searched, np.take_along_axis(D_rep, order, axis=1), np.inf)
    return LocalizationResult(
        map_index=best_j,
        cluster=cm.labels[best_j].astype(np.int64),
        distance=best_d,
        n_distance_evaluations=n_eval,
        clusters=clusters,
        cluster_distance=rep_dist,
    )


def _nearest_per_cluster(cm: CompactMap, Q, Xs, qi, ca, best_d, best_j) -> None:
    """The fine step's nearest members, one :func:`pairwise_distances` call per searched
    cluster over all its queries; updates ``best_d`` / ``best_j`` in place (ties: the
    smaller image index), as :func:`_nearest_in_clusters_jit` does for euclidean."""
    g = np.argsort(ca, kind="stable")
    qi, ca = qi[g], ca[g]
    bounds = np.flatnonzero(np.diff(ca)) + 1
    for sel, a in zip(np.split(qi, bounds), ca[np.concatenate(([0], bounds))]):
        lo, hi = cm.indptr[a], cm.indptr[a + 1]
        D = pairwise_distances(Q[sel], Xs[lo:hi], cm.metric)
        arg = np.argmin(D, axis=1)  # members in increasing image order: ties -> smaller
        d, j = D[np.arange(sel.size), arg], cm.indices[lo + arg]
        better = (d < best_d[sel]) | ((d == best_d[sel]) & (j < best_j[sel]))
        best_d[sel[better]], best_j[sel[better]] = d[better], j[better]


def fine_step_per_query(cm: CompactMap, Q, clusters) -> LocalizationResult:
    """Reference fine step: one distance call per query over its searched clusters' members.

    Parameters
    ----------
    cm : CompactMap
    Q : array-like of float, shape (n_q, D)
    clusters : sequence of n_q sequences of int
        Clusters searched by each query (non-empty).

    Returns
    -------
    LocalizationResult
        ``clusters`` / ``cluster_distance`` padded with -1 / inf; ties go to the smaller
        image index. Slow: for tests and as the per-query baseline of benchmarks.
    """
    Q = as_descriptors(Q, "Q", n_features=cm.n_features, allow_empty=True)
    n_q = Q.shape[0]
    if len(clusters) != n_q:
        raise ValueError(f"clusters must have one entry per query ({n_q}); got {len(clusters)}")
    k = max((len(c) for c in clusters), default=0)
    out = [np.zeros(n_q, np.int64), np.zeros(n_q), np.zeros(n_q, np.int64)]
    cl = np.full((n_q, k), EXCLUDED, dtype=np.int64)
    cd = np.full((n_q, k), np.inf)
    sizes = cm.cluster_sizes
    for i in range(n_q):
        c = np.asarray(clusters[i], dtype=np.int64)
        if c.size == 0:
            raise ValueError(f"query {i} searches no cluster")
        cand = np.sort(np.concatenate([cm.members(int(a)) for a in c]))
        d = pairwise_distances(Q[i:i + 1], cm.descriptors[cand], cm.metric)[0]
        j = int(np.argmin(d))
        out[0][i], out[1][i] = cand[j], d[j]
        out[2][i] = cm.n_clusters + int(sizes[c][sizes[c] > 1].sum())
        cl[i, :c.size] = c
        cd[i, :c.size] = pairwise_distances(Q[i:i + 1], cm.representatives[c], cm.metric)[0]
    return LocalizationResult(out[0], cm.labels[out[0]].astype(np.int64), out[1], out[2], cl, cd)


class HierarchicalLocalizer:
    """Coarse-to-fine nearest-neighbour localisation in a compact map (paper A, section 4.3).

    Parameters
    ----------
    compact_map : CompactMap
    top_k : int >= 1 or "auto", default=1
        Number of nearest clusters searched in the fine step (clipped to n_c; top_k = n_c
        searches every assigned image, i.e. brute force over them). "auto": an adaptive
        number per query, the gap rule of :func:`clusters_searched` with per-query ratios
        from :func:`calibrate_gap_rule` (computed once, from the map).
    miss_rate : float in (0, 1), default=0.1
        With "auto": the target fraction of pseudo-queries (the map's own images, as they are
        and displaced by noise) whose match lies in an unsearched cluster.
    n_calibration : int >= 1, default=500
        With "auto": map images used as pseudo-queries.
    random_state : int, Generator or None, default=0
        With "auto": which map images are sampled.

    Attributes
    ----------
    gap_rule : GapRule or None
        The calibrated ratios ("auto"), else None.
    gap_ratio : float or None
        ``gap_rule.max_ratio``: the ratio of the queries farthest from the map ("auto").

    Notes
    -----
    Ties (equal distances) go, in the coarse step, to the cluster whose first member has the
    smaller image index and, in the fine step, to the smaller image index; so singleton
    clusters give exactly :func:`brute_force_localize`, ties included. The fine step is
    batched (:func:`coarse_to_fine`), over a copy of
    the assigned descriptors in cluster order kept by the localizer (n_assigned x D float64).
    """

    def __init__(self, compact_map, *, top_k=1, miss_rate=0.1, n_calibration=500, random_state=0):
        if not isinstance(compact_map, CompactMap):
            raise TypeError(f"compact_map must be a CompactMap; got {type(compact_map).__name__}")
        self.compact_map = compact_map
        self.adaptive = isinstance(top_k, str) and top_k == "auto"
        self.top_k = "auto" if self.adaptive else check_top_k(top_k)
        self.gap_rule = self.gap_ratio = None
        if self.adaptive:
            self.gap_rule = calibrate_gap_rule(compact_map, miss_rate=miss_rate,
                                               n_samples=n_calibration, random_state=random_state)
            self.gap_ratio = self.gap_rule.max_ratio
        self._members = _sorted_members(compact_map)

    def __repr__(self) -> str:
        return f"HierarchicalLocalizer({self.compact_map!r}, top_k={self.top_k!r})"

    def localize(self, Q) -> LocalizationResult:
        """Localise queries.

        Parameters
        ----------
        Q : array-like of float, shape (n_q, D)
            Query descriptors (n_q may be 0).

        Returns
        -------
        LocalizationResult
            With ``top_k="auto"``, ``clusters`` has as many columns as the most clusters
            any query searched, padded with -1 (``cluster_distance`` with inf).
        """
        cm = self.compact_map
        Q = as_descriptors(Q, "Q", n_features=cm.n_features, allow_empty=True)
        D_rep = pairwise_distances(Q, cm.representatives, cm.metric)
        if self.adaptive:
            ks = (clusters_searched(D_rep, self.gap_rule.ratios_for(D_rep.min(axis=1)))
                  if Q.shape[0] else None)
            return coarse_to_fine(cm, Q, D_rep, 1, n_search=ks, members=self._members)
        return coarse_to_fine(cm, Q, D_rep, self.top_k, members=self._members)


def default_n_clusters(n_images) -> int:
    """Default number of clusters of a compact map: round(sqrt(N)), in [1, N].

    With n_c = sqrt(N) clusters of about sqrt(N) images, a query searching k clusters costs
    about (k + 1) sqrt(N) distances instead of N: the coarse and the fine step are balanced.

    Parameters
    ----------
    n_images : int >= 1

    Returns
    -------
    int
    """
    if isinstance(n_images, (bool, np.bool_)) or not isinstance(n_images, numbers.Integral) \
            or n_images < 1:
        raise ValueError(f"n_images must be an integer >= 1; got {n_images!r}")
    return int(min(n_images, max(1, round(float(np.sqrt(n_images))))))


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
