"""Coarse-to-fine localisation in compact maps (paper A; ALGORITHMS.md sections 16-17).

- :mod:`.localizer`: global-descriptor localisation against a
  :class:`~fabplace.compact.CompactMap` (:class:`HierarchicalLocalizer`) and the flat
  reference :func:`brute_force_localize`;
- :mod:`.environment`: environment selection among several compact maps;
- :mod:`.cluster_fabmap`: FAB-MAP with one place per cluster (:class:`HierarchicalFabMap`).

Their metrics (position error, cluster hit rate, place accuracy) are in
:mod:`fabplace.evaluation.localization_metrics`.
"""
from .cluster_fabmap import HierarchicalComparison, HierarchicalFabMap, HierarchicalMatch, build_cluster_fabmap
from .environment import EnvironmentLocalizer, EnvironmentResult, select_environment
from .localizer import (
    HierarchicalLocalizer,
    LocalizationResult,
    brute_force_localize,
    GapRule,
    calibrate_gap_ratio,
    calibrate_gap_rule,
    clusters_searched,
    default_n_clusters,
    fine_step_per_query,
)

__all__ = [
    "LocalizationResult",
    "HierarchicalLocalizer",
    "brute_force_localize",
    "fine_step_per_query",
    "clusters_searched",
    "GapRule",
    "calibrate_gap_ratio",
    "calibrate_gap_rule",
    "default_n_clusters",
    "select_environment",
    "EnvironmentResult",
    "EnvironmentLocalizer",
    "build_cluster_fabmap",
    "HierarchicalFabMap",
    "HierarchicalMatch",
    "HierarchicalComparison",
]
