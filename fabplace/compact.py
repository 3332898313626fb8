"""Compact maps of global-appearance descriptors (paper A; ALGORITHMS.md section 16).

A :class:`CompactMap` is the two-layer model of paper A: the N map descriptors (low level,
kept for the fine localisation step) grouped into n_c clusters, each summarised by a
representative r_a = the mean descriptor of its members (high level). Positions of the
capture points are optional ground truth: they are stored (with the mean position of each
cluster) for evaluation only and never used to build the map or to localise.

Build one from any labelling with :meth:`CompactMap.from_labels`, or cluster the
descriptors with :func:`build_compact_map` (spectral clustering, a self-organising map, or
paper A's "straightforward" baseline that keeps every floor(N / n_c)-th image).
Hierarchical localisation against a compact map lives in :mod:`fabplace.hierarchical`.
"""
from __future__ import annotations

import logging
import numbers
import os
from pathlib import Path
from typing import Any

import numpy as np

from .choices import CLUSTER_METHODS
from .clustering import SelfOrganizingMap, SpectralClustering, check_n_clusters
from .descriptors.distances import check_metric
from .exceptions import FormatError
from .io import load_npz, save_npz
from .validation import check_choice, check_matrix, jsonable_params, jsonable_random_state

logger = logging.getLogger(__name__)

__all__ = ["CompactMap", "build_compact_map", "METHODS", "as_descriptors", "check_metric", "relabel"]

FORMAT_VERSION = 1
_KIND = "compact_map"
#: Builders accepted by :func:`build_compact_map`.
METHODS = CLUSTER_METHODS  # declared once in fabplace.choices
#: Label of an image that belongs to no cluster (the non-kept images of "downsample").
EXCLUDED = -1


# --------------------------------------------------------------------------------------
# validation helpers (public: fabplace.hierarchical validates its queries with them)
def as_descriptors(X, name="descriptors", *, n_features=None, allow_empty=False) -> np.ndarray:
    """Validate descriptors for a compact map.

    Parameters
    ----------
    X : array-like, shape (n, D)
        Real values, finite.
    name : str
        Name used in error messages.
    n_features : int, optional
        Required ``D`` (that of the map).
    allow_empty : bool, default False
        Accept ``n == 0`` (a query batch may be empty; a map may not).

    Returns
    -------
    ndarray of float64, C-contiguous, shape (n, D)

    Raises
    ------
    TypeError
        Non-real dtype or sparse input.
    ValueError
        Not 2-D, NaN/inf, ``D == 0``, ``D != n_features``, or empty when not allowed.
    """
    arr = check_matrix(X, name)  # dtype, 2-D, finite
    if n_features is not None and arr.shape[1] != n_features:
        raise ValueError(f"{name} must have D = {n_features} columns (as the map); "
                         f"got shape {arr.shape}")
    if arr.shape[1] == 0:
        raise ValueError(f"{name} has no columns (shape {arr.shape}); descriptors need D >= 1")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty (shape {arr.shape}); a map needs at least one image")
    return arr


def _check_positions(positions, n, name="positions"):
    if positions is None:
        return None
    pos = np.asarray(positions)
    if pos.dtype == object or pos.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be a real numeric array; got dtype {pos.dtype}")
    if pos.ndim != 2 or pos.shape[0] != n or pos.shape[1] < 1:
        raise ValueError(f"{name} must have shape ({n}, P) (one row per map image, e.g. P = 2 "
                         f"for x, y in metres); got shape {pos.shape}")
    pos = np.ascontiguousarray(pos, dtype=np.float64)
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return pos


def relabel(labels, n):
    """Map arbitrary integer labels (-1 = excluded) to 0..n_c-1 in sorted label order.

    Parameters
    ----------
    labels : array-like of int, shape (n,)
        Cluster label of each image; -1 (:data:`EXCLUDED`) = the image is in no cluster.
    n : int
        Number of images.

    Returns
    -------
    new : ndarray of int64, shape (n,)
    values : ndarray of int64, shape (n_c,)
        Original label of each new cluster index.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1:
        raise ValueError(f"labels must be 1-D (N,); got shape {lab.shape}")
    if lab.shape[0] != n:
        raise ValueError(f"labels has {lab.shape[0]} entries but there are {n} map images; "
                         "give one label per descriptor row")
    if lab.dtype.kind == "f":
        if not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
            raise ValueError("labels must be integers (found NaN, inf or fractional values)")
    elif lab.dtype == object or lab.dtype.kind not in "iub":
        raise TypeError(f"labels must be integers; got dtype {lab.dtype}")
    lab = lab.astype(np.int64)
    if np.any(lab < EXCLUDED):
        bad = np.unique(lab[lab < EXCLUDED])[:5].tolist()
        raise ValueError(f"labels must be >= 0 (or -1 = image in no cluster); found {bad}")
    keep = lab != EXCLUDED
    if not keep.any():
        raise ValueError("every label is -1: no image is assigned to a cluster")
    values, inverse = np.unique(lab[keep], return_inverse=True)
    new = np.full(n, EXCLUDED, dtype=np.int64)
    new[keep] = inverse
    return new, values.astype(np.int64)



# --------------------------------------------------------------------------------------
class CompactMap:
    """A compact (two-layer) map: cluster representatives over the map descriptors.

    Usually built with :meth:`from_labels` or :func:`build_compact_map`; the constructor
    takes the same arguments as :meth:`from_labels` plus the builder's name and parameters.

    Parameters
    ----------
    descriptors : array-like of float, shape (N, D)
        Global descriptors of the N map images (finite).
    labels : array-like of int, shape (N,)
        Cluster of each image. Any integers >= 0 (relabelled to 0..n_c-1 in increasing label
        order, so they need not be contiguous); -1 = the image belongs to no cluster (it is
        kept in :attr:`descriptors` for evaluation but never localised against).
    positions : array-like of float, shape (N, P), optional
        Capture positions (ground truth, e.g. metres, P = 2). Never used to localise.
    metric : {"euclidean", "cosine", "correlation"}, default="euclidean"
        Distance used to localise (ALGORITHMS.md section 7).
    method : str, default="labels"
        How the labels were obtained (stored, informational).
    params : mapping, optional
        Builder parameters (stored in saved files; JSON-serialisable values only).

    Attributes
    ----------
    descriptors : ndarray of float64, shape (N, D)
    labels : ndarray of int64, shape (N,)
        Relabelled clusters in [0, n_clusters), or -1.
    label_values : ndarray of int64, shape (n_clusters,)
        Original label of each cluster.
    representatives : ndarray of float64, shape (n_clusters, D)
        r_a = mean descriptor of the members of cluster a.
    indptr : ndarray of int64, shape (n_clusters + 1,)
    indices : ndarray of int64, shape (n_assigned,)
        CSR layout of the members: ``indices[indptr[a]:indptr[a + 1]]`` are the images of
        cluster a, in increasing index order.
    cluster_sizes : ndarray of int64, shape (n_clusters,)
    positions : ndarray of float64, shape (N, P) or None
    cluster_positions : ndarray of float64, shape (n_clusters, P) or None
        Mean capture position of each cluster (ground truth only).
    metric, method : str
    params : dict
    n_clusters, n_images, n_features : int

    Notes
    -----
    Arrays are read-only views; the map does not change after construction.
    """

    def __init__(self, descriptors, labels, *, positions=None, metric="euclidean",
                 method="labels", params=None):
        X = as_descriptors(descriptors)
        n = X.shape[0]
        self._metric = check_metric(metric)
        lab, values = relabel(labels, n)
        pos = _check_positions(positions, n)
        n_c = values.size
        keep = lab != EXCLUDED
        # stable sort: members of each cluster stay in increasing image order
        order = np.flatnonzero(keep)[np.argsort(lab[keep], kind="stable")].astype(np.int64)
        sizes = np.bincount(lab[keep], minlength=n_c).astype(np.int64)
        indptr = np.zeros(n_c + 1, dtype=np.int64)
        np.cumsum(sizes, out=indptr[1:])
        # sum then divide: a singleton's representative is bit-identical to its descriptor
        reps = np.add.reduceat(X[order], indptr[:-1], axis=0) / sizes[:, None]
        self._X = X
        self._labels = lab
        self._values = values
        self._indptr = indptr
        self._indices = order
        self._sizes = sizes
        self._reps = np.ascontiguousarray(reps)
        self._pos = pos
        self._cpos = None if pos is None else np.ascontiguousarray(
            np.add.reduceat(pos[order], indptr[:-1], axis=0) / sizes[:, None])
        self._method = str(method)
        self._params = jsonable_params(params or {})
        for arr in (self._X, self._labels, self._values, self._indptr, self._indices,
                    self._sizes, self._reps, self._pos, self._cpos):
            if arr is not None:
                arr.flags.writeable = False

    # ----------------------------------------------------------------------------------
    @classmethod
    def from_labels(cls, descriptors, labels, *, positions=None,
                    metric="euclidean") -> "CompactMap":
        """Compact map from a given clustering.

        Parameters
        ----------
        descriptors : array-like of float, shape (N, D)
        labels : array-like of int, shape (N,)
            Any integers >= 0 (non-contiguous labels are relabelled 0..n_c-1 in increasing
            order); -1 = in no cluster.
        positions : array-like of float, shape (N, P), optional
            Ground-truth capture positions (evaluation only).
        metric : {"euclidean", "cosine", "correlation"}, default="euclidean"

        Returns
        -------
        CompactMap

        Raises
        ------
        ValueError
            Empty or non-finite descriptors, a labels/descriptors length mismatch, labels
            < -1, or no image in any cluster.
        """
        return cls(descriptors, labels, positions=positions, metric=metric, method="labels")

    # ----------------------------------------------------------------------------------
    @property
    def descriptors(self) -> np.ndarray:
        """Map descriptors, shape (N, D)."""
        return self._X

    @property
    def labels(self) -> np.ndarray:
        """Cluster of each map image in [0, n_clusters), -1 = none; shape (N,)."""
        return self._labels

    @property
    def label_values(self) -> np.ndarray:
        """Original label of each cluster, shape (n_clusters,)."""
        return self._values

    @property
    def representatives(self) -> np.ndarray:
        """Cluster representatives (member means), shape (n_clusters, D)."""
        return self._reps

    @property
    def indptr(self) -> np.ndarray:
        """CSR row pointers of the member lists, shape (n_clusters + 1,)."""
        return self._indptr

    @property
    def indices(self) -> np.ndarray:
        """Member image indices grouped by cluster, shape (n_assigned,)."""
        return self._indices

    @property
    def cluster_sizes(self) -> np.ndarray:
        """Number of members of each cluster, shape (n_clusters,)."""
        return self._sizes

    @property
    def positions(self):
        """Ground-truth capture positions, shape (N, P), or None."""
        return self._pos

    @property
    def cluster_positions(self):
        """Mean capture position of each cluster, shape (n_clusters, P), or None."""
        return self._cpos

    @property
    def metric(self) -> str:
        """Distance used to localise."""
        return self._metric

    @property
    def method(self) -> str:
        """Name of the builder ("labels", "spectral", "som" or "downsample")."""
        return self._method

    @property
    def params(self) -> dict:
        """Builder parameters (a copy)."""
        return dict(self._params)

    @property
    def n_clusters(self) -> int:
        """Number of clusters n_c."""
        return int(self._values.size)

    @property
    def n_images(self) -> int:
        """Number of map images N (assigned or not)."""
        return int(self._X.shape[0])

    @property
    def n_features(self) -> int:
        """Descriptor length D."""
        return int(self._X.shape[1])

    def members(self, cluster) -> np.ndarray:
        """Images of one cluster.

        Parameters
        ----------
        cluster : int in [0, n_clusters)

        Returns
        -------
        ndarray of int64, shape (|C_a|,)
            Image indices in increasing order (read-only view).
        """
        if isinstance(cluster, (bool, np.bool_)) or not isinstance(cluster, numbers.Integral) \
                or not 0 <= cluster < self.n_clusters:
            raise ValueError(f"cluster must be an integer in [0, {self.n_clusters}); "
                             f"got {cluster!r}")
        return self._indices[self._indptr[cluster]:self._indptr[cluster + 1]]

    def member_lists(self) -> list[np.ndarray]:
        """Members of every cluster: a list of n_clusters int64 arrays."""
        return [self.members(a) for a in range(self.n_clusters)]

    def __repr__(self) -> str:
        return (f"CompactMap(n_images={self.n_images}, n_clusters={self.n_clusters}, "
                f"n_features={self.n_features}, metric={self._metric!r}, method={self._method!r})")

    # ----------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Save the map (.npz, kind "compact_map", format version 1, no pickle).

        Parameters
        ----------
        path : path-like
            ``.npz`` is appended if missing.

        Returns
        -------
        Path
            The file written.
        """
        arrays = {
            "descriptors": self._X,
            "labels": self._labels,
            "label_values": self._values,
            "representatives": self._reps,
        }
        if self._pos is not None:
            arrays["positions"] = self._pos
        params = {"metric": self._metric, "method": self._method, "builder": self._params,
                  "n_images": self.n_images, "n_clusters": self.n_clusters,
                  "n_features": self.n_features}
        return save_npz(path, _KIND, arrays, format_version=FORMAT_VERSION, params=params)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "CompactMap":
        """Load a map written by :meth:`save`.

        Parameters
        ----------
        path : path-like

        Returns
        -------
        CompactMap
            Identical to the saved one.

        Raises
        ------
        FormatError
            Missing, truncated, corrupt or inconsistent file (e.g. shapes that disagree).
        """
        arrays, header = load_npz(path, _KIND, max_version=FORMAT_VERSION,
                                  required=("descriptors", "labels", "label_values",
                                            "representatives"))
        params = header["params"]
        try:
            X = arrays["descriptors"]
            lab = np.asarray(arrays["labels"])
            values = np.asarray(arrays["label_values"])
            reps = np.asarray(arrays["representatives"])
            if X.ndim != 2 or lab.shape != (X.shape[0],):
                raise ValueError(f"descriptors {X.shape} and labels {lab.shape} disagree")
            if lab.dtype.kind not in "iu" or values.dtype.kind not in "iu":
                raise ValueError("labels must be integer arrays")
            n_c = values.size
            if values.ndim != 1 or np.any(np.diff(values) <= 0):
                raise ValueError("label_values must be strictly increasing, shape (n_clusters,)")
            if lab.size and (lab.min() < EXCLUDED or lab.max() >= n_c):
                raise ValueError(f"labels outside [-1, {n_c})")
            if np.setdiff1d(np.arange(n_c), lab).size:
                raise ValueError("a cluster has no member")
            if reps.shape != (n_c, X.shape[1]):
                raise ValueError(f"representatives have shape {reps.shape}, expected "
                                 f"({n_c}, {X.shape[1]})")
            if n_c and values[0] < 0:
                raise ValueError("label_values must be >= 0")
            orig = np.where(lab == EXCLUDED, EXCLUDED, values[np.clip(lab, 0, None)]) \
                if n_c else lab
            cm = cls(X, orig, positions=arrays.get("positions"),
                     metric=params.get("metric", "euclidean"),
                     method=params.get("method", "labels"), params=params.get("builder", {}))
            if not np.array_equal(cm.representatives, reps):
                raise ValueError("stored representatives are not the means of the members")
        except (KeyError, ValueError, TypeError) as exc:
            raise FormatError(f"{path}: invalid compact map ({exc})") from exc
        return cm


# --------------------------------------------------------------------------------------
def _downsample_labels(n, n_clusters):
    """Paper A's straightforward model: image k * floor(N / n_c) for k = 0..n_c-1."""
    step = n // n_clusters
    kept = np.arange(n_clusters, dtype=np.int64) * step
    labels = np.full(n, EXCLUDED, dtype=np.int64)
    labels[kept] = np.arange(n_clusters)
    return labels, kept


def build_compact_map(descriptors, n_clusters, *, method="spectral", metric="euclidean",
                      positions=None, random_state=None, **method_params) -> CompactMap:
    """Cluster the map descriptors into a compact map (paper A, section 3).

    Parameters
    ----------
    descriptors : array-like of float, shape (N, D)
        Global descriptors of the map images.
    n_clusters : int in [1, N]
        Number of clusters n_c (for "som": neurons; empty neurons are dropped, so the map
        may end up with fewer clusters, see :attr:`CompactMap.n_clusters`).
    method : {"spectral", "som", "downsample"}, default="spectral"
        - "spectral": Ng-Jordan-Weiss spectral clustering
          (``fabplace.clustering.SpectralClustering``) with the same ``metric``;
        - "som": a self-organising map (``fabplace.clustering.SelfOrganizingMap``) on a
          ``grid`` (default ``(1, n_clusters)``; pass ``grid=(a, b)`` with a * b =
          n_clusters for another shape). The SOM itself is Euclidean; ``metric`` is used to
          localise;
        - "downsample": paper A's straightforward baseline: keep images
          0, s, 2s, ..., (n_c - 1) s with s = floor(N / n_c), exactly n_c images, each a
          singleton cluster whose representative is its own descriptor. The other images get
          label -1: they stay in :attr:`CompactMap.descriptors` (for ground-truth
          evaluation) but belong to no cluster, so localisation compares a query with the
          kept images only (n_c distance evaluations).
    metric : {"euclidean", "cosine", "correlation"}, default="euclidean"
        Distance for the clustering affinity (spectral) and for localisation.
    positions : array-like of float, shape (N, P), optional
        Ground-truth capture positions (evaluation only; never used for clustering).
    random_state : int, RandomState or None, default=None
        Seeds the clustering ("downsample" is deterministic).
    **method_params
        Passed to the clustering estimator (e.g. ``n_neighbors``, ``sigma`` for spectral).

    Returns
    -------
    CompactMap

    Raises
    ------
    ValueError
        Unknown method or metric, n_clusters outside [1, N], non-finite or empty descriptors,
        parameters given to "downsample".
    TypeError
        Non-integer n_clusters, non-numeric descriptors.
    """
    check_choice("method", method, METHODS)
    X = as_descriptors(descriptors)
    metric = check_metric(metric)
    n = X.shape[0]
    n_c = check_n_clusters(n_clusters, n)
    pos = _check_positions(positions, n)
    rs = jsonable_random_state(random_state, warn=False)  # an RNG object is not stored
    params: dict[str, Any] = {"n_clusters": n_c, "random_state": rs, **method_params}
    if method == "downsample":
        if method_params:
            raise ValueError(f"method 'downsample' takes no extra parameters; got "
                             f"{sorted(method_params)}")
        labels, kept = _downsample_labels(n, n_c)
        params["step"] = n // n_c
        logger.debug("downsample: kept %d of %d images (step %d)", n_c, n, n // n_c)
    elif method == "spectral":
        est = SpectralClustering(n_clusters=n_c, metric=metric, random_state=random_state,
                                 **method_params)
        labels = est.fit(X).labels_
    else:
        grid = method_params.pop("grid", (1, n_c))
        grid_t = tuple(int(g) for g in np.atleast_1d(grid))
        if int(np.prod(grid_t)) != n_c:
            raise ValueError(f"som grid {grid_t} has {int(np.prod(grid_t))} neurons; it must "
                             f"have n_clusters = {n_c}")
        params["grid"] = list(grid_t)
        est = SelfOrganizingMap(grid=grid_t, random_state=random_state, **method_params)
        labels = est.fit(X).labels_
        n_eff = int(getattr(est, "n_clusters_", np.unique(labels).size))
        if n_eff < n_c:
            logger.info("som: %d of %d neurons are empty; the compact map has %d clusters",
                        n_c - n_eff, n_c, n_eff)
    return CompactMap(X, labels, positions=pos, metric=metric, method=method, params=params)
