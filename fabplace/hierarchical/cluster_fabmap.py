"""FAB-MAP over a compact map: one place per cluster, then the member images of the best ones.

Any place-map variant (FabMap, FabMap2, FabMapLUT, FabMapFBO) works: the coupling uses only
the public place-map hooks (``log_likelihood(Z, places)``, ``same_model_as``,
``place_models``, ``empty_like``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..compact import EXCLUDED, relabel
from ..posterior import PlaceMatch, posterior
from .localizer import check_top_k, top_k_columns

logger = logging.getLogger(__name__)

__all__ = ["build_cluster_fabmap", "HierarchicalFabMap", "HierarchicalMatch", "HierarchicalComparison"]


def _place_map_cls():
    from ..place_map import PlaceMap  # lazy: keeps numba out of descriptor-only use

    return PlaceMap


def _members_csr(labels, n):
    lab, _ = relabel(labels, n)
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
    from ..maps import make_map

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
        self.top_k = check_top_k(top_k)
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
        chosen_idx = top_k_columns(C[:, 1:], k, self._first, largest=True)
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
        from ..place_map import place_match

        match = place_match(r.log_likelihood[0], log_prior[0],
                            smoothing=self.cluster_fabmap.smoothing)
        return HierarchicalMatch(place=int(r.place[0]), probability=float(r.probability[0]),
                                 cluster=int(r.cluster[0]), clusters=r.clusters[0],
                                 n_place_evaluations=int(r.n_place_evaluations[0]), match=match)
