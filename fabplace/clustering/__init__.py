"""Clustering for compact hierarchical maps (paper A; ALGORITHMS.md sections 14, 15, 17).

- :class:`SpectralClustering`: Ng–Jordan–Weiss normalised spectral clustering.
- :class:`SelfOrganizingMap`: Kohonen self-organising map; clusters are non-empty neurons.
- :func:`moment_of_inertia`, :func:`silhouette`, :func:`cluster_purity`: quality measures.
- :func:`check_n_clusters`: shared validation of a requested number of clusters.
"""
from .quality import check_n_clusters, cluster_purity, moment_of_inertia, silhouette
from .som import SelfOrganizingMap
from .spectral import SpectralClustering

__all__ = [
    "SpectralClustering",
    "SelfOrganizingMap",
    "moment_of_inertia",
    "silhouette",
    "cluster_purity",
    "check_n_clusters",
]
