"""Cluster quality measures for compact maps (paper A; ALGORITHMS.md section 17).

- :func:`moment_of_inertia`: average spread of each cluster around its mean.
- :func:`silhouette`: mean silhouette (Rousseeuw 1987) under the section 7 distances.
- :func:`cluster_purity`: agreement of a clustering with known classes.
- :func:`check_n_clusters`: the shared validation of a requested number of clusters.

Used with capture positions (Euclidean) they measure spatial compactness ("inertia /
silhouette of points"); used with descriptors and a section 7 metric they measure
appearance compactness ("silhouette of descriptors").
"""
from __future__ import annotations

import logging

import numpy as np

from ..descriptors.distances import METRICS, pairwise_distances
from ..validation import check_choice, check_int, check_matrix

logger = logging.getLogger(__name__)

__all__ = ["check_n_clusters", "moment_of_inertia", "silhouette", "cluster_purity"]

_NORMALIZE = ("cluster", "point")
_SILHOUETTE_METRICS = (*METRICS, "precomputed")


# ----------------------------------------------------------------------------- validation
def check_n_clusters(n_clusters, n_samples) -> int:
    """Validate a requested number of clusters against the number of samples.

    Parameters
    ----------
    n_clusters : int
        Requested number of clusters.
    n_samples : int
        Number of samples ``N`` that will be clustered.

    Returns
    -------
    int
        ``n_clusters`` as a Python ``int``.

    Raises
    ------
    TypeError
        ``n_clusters`` is not an integer (``bool`` and floats are rejected).
    ValueError
        ``n_clusters < 1`` or ``n_clusters > n_samples``.
    """
    n_clusters = check_int("n_clusters", n_clusters, 1)
    n_samples = int(n_samples)
    if n_clusters > n_samples:
        raise ValueError(
            f"n_clusters={n_clusters} is larger than the number of samples N={n_samples}; "
            f"ask for at most {n_samples} clusters or give more samples"
        )
    return n_clusters


def _check_labels(labels, n: int, name: str = "labels") -> np.ndarray:
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"{name} must be 1-D (n_samples,); got shape {lab.shape}")
    if lab.shape[0] != n:
        raise ValueError(f"{name} has {lab.shape[0]} entries but there are {n} samples")
    if lab.dtype.kind == "f" and lab.size and not np.isfinite(lab).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return lab


# ----------------------------------------------------------------------------- measures
def moment_of_inertia(X, labels, *, normalize: str = "cluster", squared: bool = True) -> float:
    """Average moment of inertia of a clustering.

    Parameters
    ----------
    X : array-like, shape (N, D)
        Points (capture positions or descriptors).
    labels : array-like, shape (N,)
        Cluster of each point; any integer (or other sortable) values, not necessarily
        contiguous. Every distinct value, including e.g. ``-1``, is one cluster.
    normalize : {"cluster", "point"}, default "cluster"
        ``"cluster"``: ``(1/n_c) sum_a (1/|C_a|) sum_{i in C_a} ||x_i - mu_a||^2``
        (the mean over clusters of the mean spread, ALGORITHMS.md section 17);
        ``"point"``: ``(1/N) sum_i ||x_i - mu_{a(i)}||^2``.
    squared : bool, default True
        Use the squared distance (the section 17 formula). ``False`` uses the plain
        Euclidean distance ``||x_i - mu_a||``, the reading of paper A's text ("the
        Euclidean distance between the representative and the position").

    Returns
    -------
    float
        The inertia (0 for identical points). ``nan`` for ``N = 0``.

    Raises
    ------
    ValueError
        Bad ``normalize``, non-2-D ``X``, mismatched lengths, NaN/inf.
    """
    check_choice("normalize", normalize, _NORMALIZE)
    x = check_matrix(X)
    lab = _check_labels(labels, x.shape[0])
    if x.shape[0] == 0:
        return float("nan")
    _, inv = np.unique(lab, return_inverse=True)
    inv = inv.reshape(-1)
    n_c = int(inv.max()) + 1
    sizes = np.bincount(inv, minlength=n_c).astype(np.float64)
    sums = np.zeros((n_c, x.shape[1]))
    np.add.at(sums, inv, x)
    means = sums / sizes[:, None]
    dev = x - means[inv]
    dist = np.einsum("ij,ij->i", dev, dev)
    if not squared:
        dist = np.sqrt(dist)
    if normalize == "point":
        return float(dist.mean())
    per_cluster = np.bincount(inv, weights=dist, minlength=n_c) / sizes
    return float(per_cluster.mean())


def silhouette(X, labels, *, metric: str = "euclidean") -> float:
    """Mean silhouette coefficient (Rousseeuw 1987).

    ``s_i = (b_i - a_i) / max(a_i, b_i)`` with ``a_i`` the mean distance to the other
    members of its cluster and ``b_i`` the smallest mean distance to another cluster;
    ``s_i = 0`` for members of singleton clusters (scikit-learn's convention).

    Parameters
    ----------
    X : array-like, shape (N, D), or (N, N) when ``metric="precomputed"``
        Points, or a distance matrix with a zero diagonal.
    labels : array-like, shape (N,)
        Cluster of each point.
    metric : {"euclidean", "cosine", "correlation", "precomputed"}, default "euclidean"
        Distance of ALGORITHMS.md section 7. Euclidean goes straight to
        :func:`sklearn.metrics.silhouette_score`; cosine and correlation use the distance
        matrix of :func:`fabplace.descriptors.distances.pairwise_distances` (so all-zero or
        constant vectors get the defined distance 1 rather than NaN).

    Returns
    -------
    float
        Mean of ``s_i`` over all points, in ``[-1, 1]``. ``nan`` (with a logged warning)
        when the silhouette is undefined: fewer than 2 clusters or as many clusters as
        points (scikit-learn raises there). ``nan`` for ``N = 0``.

    Raises
    ------
    ValueError
        Unknown metric, bad shapes, mismatched lengths, NaN/inf.

    Notes
    -----
    The cosine/correlation path builds the full ``(N, N)`` matrix (``8 N^2`` bytes).
    """
    from sklearn.metrics import silhouette_score

    check_choice("metric", metric, _SILHOUETTE_METRICS)
    x = check_matrix(X)
    n = x.shape[0]
    if metric == "precomputed" and x.shape[1] != n:
        raise ValueError(f"metric='precomputed' needs a square (N, N) distance matrix; got {x.shape}")
    lab = _check_labels(labels, n)
    if n == 0:
        return float("nan")
    n_labels = np.unique(lab).size
    if not 2 <= n_labels <= n - 1:
        logger.warning(
            "silhouette is undefined for %d cluster(s) of %d points (needs 2 <= n_clusters "
            "<= N - 1); returning nan", n_labels, n)
        return float("nan")
    if metric == "euclidean":
        return float(silhouette_score(x, lab, metric="euclidean"))
    if metric == "precomputed":
        return float(silhouette_score(x, lab, metric="precomputed"))
    dist = pairwise_distances(x, x, metric)
    # an all-zero/constant row gets the "undefined" distance even to itself: a point is
    # always at distance 0 from itself
    np.fill_diagonal(dist, 0.0)
    return float(silhouette_score(dist, lab, metric="precomputed"))


def cluster_purity(labels, classes) -> float:
    """Purity of a clustering against known classes.

    ``purity = (1/N) sum_a max_c |C_a intersect K_c|``: each cluster is credited with its
    most frequent class.

    Parameters
    ----------
    labels : array-like, shape (N,)
        Cluster of each sample.
    classes : array-like, shape (N,)
        True class of each sample (any sortable values).

    Returns
    -------
    float
        In ``(0, 1]``; 1 when every cluster holds a single class (in particular for
        singleton clusters). ``nan`` for ``N = 0``.

    Raises
    ------
    ValueError
        Non-1-D inputs or different lengths.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels must be 1-D (n_samples,); got shape {lab.shape}")
    cls = _check_labels(classes, lab.shape[0], "classes")
    n = lab.shape[0]
    if n == 0:
        return float("nan")
    _, li = np.unique(lab, return_inverse=True)
    _, ci = np.unique(cls, return_inverse=True)
    li, ci = li.reshape(-1), ci.reshape(-1)
    n_c = int(ci.max()) + 1
    table = np.bincount(li * n_c + ci, minlength=(int(li.max()) + 1) * n_c).reshape(-1, n_c)
    return float(table.max(axis=1).sum() / n)
