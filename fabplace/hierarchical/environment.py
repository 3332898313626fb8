"""Environment selection among several compact maps (paper A, section 5.3.3).

The query goes to the environment whose cluster representatives are nearest, then is
localised coarse-to-fine inside it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..compact import EXCLUDED, CompactMap, as_descriptors
from ..descriptors.distances import pairwise_distances
from .localizer import LocalizationResult, check_top_k, coarse_to_fine

__all__ = ["select_environment", "EnvironmentResult", "EnvironmentLocalizer"]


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
    Q = as_descriptors(Q, "Q", n_features=maps[0].n_features, allow_empty=True)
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
        self.top_k = check_top_k(top_k)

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
            r = coarse_to_fine(m, Q[sel], D_reps[e][sel], self.top_k)
            map_index[sel] = r.map_index
            cluster[sel] = r.cluster
            dist[sel] = r.distance
            n_eval[sel] = r.n_distance_evaluations - m.n_clusters + total_reps
            clusters[sel, : r.clusters.shape[1]] = r.clusters
            cdist[sel, : r.clusters.shape[1]] = r.cluster_distance
        res = LocalizationResult(map_index, cluster, dist, n_eval, clusters, cdist)
        return EnvironmentResult(environment=env, environment_distance=env_d, result=res)
