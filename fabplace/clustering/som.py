"""Self-organising map (Kohonen) clustering, as in paper A (ALGORITHMS.md section 15).

Online Kohonen training in a numba kernel (:mod:`fabplace._kernels.som`) with explicit
decay schedules, so results depend on nothing but the inputs and the seed (minisom's
defaults changed between versions; MATLAB's ``selforgmap`` is not available).
"""
from __future__ import annotations

import logging
import numbers

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin

from ..exceptions import NotFittedError
from ..validation import check_choice, check_float, check_int, check_matrix, check_random_state

logger = logging.getLogger(__name__)

__all__ = ["SelfOrganizingMap", "grid_positions", "grid_distances"]

_TOPOLOGIES = ("hexagonal", "rectangular")
#: Final learning rate as a fraction of ``learning_rate`` (exponential decay).
FINAL_LEARNING_RATE_FRACTION = 0.01
#: Final neighbourhood width, in grid units (capped at ``initial_neighborhood``).
FINAL_NEIGHBORHOOD = 0.5


def _resolve_grid(grid) -> tuple[int, int]:
    if isinstance(grid, numbers.Integral) and not isinstance(grid, bool):
        grid = (1, int(grid))
    try:
        rows, cols = grid
    except (TypeError, ValueError):
        raise ValueError(f"grid must be an int n (a 1 x n map) or a pair (rows, cols); "
                         f"got {grid!r}") from None
    return check_int("grid rows", rows, 1), check_int("grid cols", cols, 1)


def grid_positions(grid, topology: str = "hexagonal") -> np.ndarray:
    """Plane coordinates of the neurons of a SOM grid.

    Parameters
    ----------
    grid : int or (int, int)
        ``(rows, cols)``; an int ``n`` means ``(1, n)``.
    topology : {"hexagonal", "rectangular"}, default "hexagonal"
        ``"rectangular"``: neuron ``(r, c)`` at ``(c, r)``. ``"hexagonal"``: offset rows,
        ``(c + 0.5 (r mod 2), r sqrt(3)/2)``, so all six neighbours are at distance 1
        (MATLAB ``hextop`` layout).

    Returns
    -------
    ndarray of float64, shape (rows * cols, 2)
        ``(x, y)`` of each neuron; neuron index ``j = r * cols + c`` (row-major).
    """
    check_choice("topology", topology, _TOPOLOGIES)
    rows, cols = _resolve_grid(grid)
    r, c = np.divmod(np.arange(rows * cols), cols)
    if topology == "rectangular":
        return np.column_stack([c, r]).astype(np.float64)
    return np.column_stack([c + 0.5 * (r % 2), r * (np.sqrt(3.0) / 2.0)])


def grid_distances(grid, topology: str = "hexagonal") -> np.ndarray:
    """Euclidean distances between the neurons of a SOM grid.

    Parameters
    ----------
    grid : int or (int, int)
        ``(rows, cols)``; an int ``n`` means ``(1, n)``.
    topology : {"hexagonal", "rectangular"}, default "hexagonal"
        See :func:`grid_positions`.

    Returns
    -------
    ndarray of float64, shape (rows * cols, rows * cols)
    """
    p = grid_positions(grid, topology)
    diff = p[:, None, :] - p[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def _pca_init(x: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Linear initialisation on the plane of the first two principal components.

    The longer grid axis follows PC1; each axis spans +-1 standard deviation of its PC
    around the mean (MATLAB ``initsompc`` style; deterministic, eigen-signs fixed so the
    largest-magnitude loading is positive).
    """
    n, d = x.shape
    m = positions.shape[0]
    mu = x.mean(axis=0)
    W = np.tile(mu, (m, 1))
    if n < 2:
        return W
    _, s, vt = np.linalg.svd(x - mu, full_matrices=False)
    std = s / np.sqrt(n)
    pivot = np.argmax(np.abs(vt), axis=1)
    vt = vt * np.where(vt[np.arange(vt.shape[0]), pivot] < 0, -1.0, 1.0)[:, None]
    extent = np.ptp(positions, axis=0)
    axes = np.argsort(-extent, kind="stable")  # longer grid axis first
    for pc, axis in enumerate(axes[: min(2, vt.shape[0])]):
        if extent[axis] == 0 or std[pc] == 0:
            continue
        mid = positions[:, axis].min() + extent[axis] / 2.0
        a = (positions[:, axis] - mid) / (extent[axis] / 2.0)  # in [-1, 1]
        W += np.outer(a * std[pc], vt[pc])
    return W


class SelfOrganizingMap(ClusterMixin, BaseEstimator):
    """Kohonen self-organising map used as a clustering method.

    Each sample belongs to its best-matching unit (BMU); neurons that win no training
    sample are dropped, so the number of clusters is the number of non-empty neurons.

    Parameters
    ----------
    grid : int or (int, int), default (8, 8)
        ``(rows, cols)`` of the neuron grid; an int ``n`` means ``(1, n)``. A ``1 x n_c``
        grid asks for (at most) ``n_c`` clusters.
    topology : {"hexagonal", "rectangular"}, default "hexagonal"
        Neuron layout; the neighbourhood uses Euclidean distance on it
        (:func:`grid_distances`).
    n_epochs : int, default 100
        Passes over the training set (MATLAB's "cover steps").
    initial_neighborhood : float, default 3.0
        Initial Gaussian neighbourhood width ``sigma_0``, in grid units.
    learning_rate : float, default 0.5
        Initial learning rate ``eta_0``, in ``(0, 1]``.
    standardize : bool, default True
        Z-score each feature with the training mean and standard deviation first
        (constant features are only centred).
    random_state : int, RandomState instance or None, default None
        Seed of the sample order (the only random step).

    Attributes
    ----------
    labels_ : ndarray of int64, shape (N,)
        Cluster of each training sample, contiguous in ``0 .. n_clusters_ - 1``.
    n_clusters_ : int
        Number of non-empty neurons (<= ``rows * cols``).
    neuron_of_cluster_ : ndarray of int64, shape (n_clusters_,)
        Neuron index (row-major) of each cluster, increasing.
    cluster_of_neuron_ : ndarray of int64, shape (n_neurons,)
        Cluster of each neuron, ``-1`` for empty neurons.
    weights_ : ndarray of float64, shape (n_neurons, D)
        Neuron weights, in the standardised space when ``standardize=True``.
    quantization_errors_ : ndarray of float64, shape (n_epochs,)
        Mean Euclidean distance of the training samples to their BMU after each epoch
        (standardised space).
    mean_, scale_ : ndarray of float64, shape (D,)
        The standardisation (``0`` and ``1`` when ``standardize=False``).
    grid_ : (int, int)
        ``(rows, cols)``.
    neuron_positions_ : ndarray of float64, shape (n_neurons, 2)
        Grid coordinates (:func:`grid_positions`).
    n_features_in_ : int
        ``D``.

    Notes
    -----
    *Training* (online Kohonen). Weights start on the plane of the first two principal
    components (:func:`_pca_init`). Every epoch visits all samples once, in a fresh
    ``random_state`` permutation. At global step ``t = 0 .. T - 1`` (``T = n_epochs N``,
    ``f = t / (T - 1)``) the BMU ``c`` of sample ``x`` and every neuron ``j`` move by
    ``w_j += eta(t) h_cj(t) (x - w_j)`` with ``h_cj = exp(-g_cj^2 / (2 sigma(t)^2))``,
    ``eta(t) = eta_0 (0.01)^f`` and ``sigma(t) = sigma_0 (sigma_end / sigma_0)^f``,
    ``sigma_end = min(sigma_0, 0.5)`` (exponential decays, fixed here rather than
    borrowed from a library). BMU ties go to the lowest neuron index.

    *Empty neurons.* Neurons that are nobody's BMU at the end of training are dropped
    (logged at INFO). :meth:`predict` searches the BMU among the non-empty neurons only,
    i.e. a new sample joins the cluster of the nearest non-empty neuron in the
    (standardised) input space; on the training data this equals ``labels_``.
    """

    def __init__(self, grid=(8, 8), *, topology="hexagonal", n_epochs=100,
                 initial_neighborhood=3.0, learning_rate=0.5, standardize=True,
                 random_state=None):
        self.grid = grid
        self.topology = topology
        self.n_epochs = n_epochs
        self.initial_neighborhood = initial_neighborhood
        self.learning_rate = learning_rate
        self.standardize = standardize
        self.random_state = random_state

    def _validate_params(self) -> tuple[int, int]:
        grid = _resolve_grid(self.grid)
        check_choice("topology", self.topology, _TOPOLOGIES)
        check_int("n_epochs", self.n_epochs, 1)
        check_float("initial_neighborhood", self.initial_neighborhood, 0, strict_low=True)
        check_float("learning_rate", self.learning_rate, 0, 1, strict_low=True)
        return grid

    def fit(self, X, y=None) -> "SelfOrganizingMap":
        """Train the map and assign every sample to a cluster.

        Parameters
        ----------
        X : array-like, shape (N, D), N >= 1
            Descriptors.
        y : ignored

        Returns
        -------
        self : SelfOrganizingMap

        Raises
        ------
        ValueError
            Bad parameters, empty or non-2-D ``X``, NaN/inf.
        """
        from .._kernels import som as _ks

        grid = self._validate_params()
        x = check_matrix(X, min_features=1)
        n, d = x.shape
        if n == 0:
            raise ValueError("SelfOrganizingMap.fit needs at least one sample; got X of shape "
                             f"{x.shape}")
        rng = check_random_state(self.random_state)
        if self.standardize:
            mean = x.mean(axis=0)
            scale = x.std(axis=0)
            scale[scale == 0] = 1.0  # constant feature: centre only
        else:
            mean, scale = np.zeros(d), np.ones(d)
        xs = np.ascontiguousarray((x - mean) / scale)

        positions = grid_positions(grid, self.topology)
        g = grid_distances(grid, self.topology)
        grid_d2 = np.ascontiguousarray(g * g)
        W = np.ascontiguousarray(_pca_init(xs, positions))
        lr0 = float(self.learning_rate)
        sig0 = float(self.initial_neighborhood)
        lr_end = lr0 * FINAL_LEARNING_RATE_FRACTION
        sig_end = min(sig0, FINAL_NEIGHBORHOOD)
        n_total = int(self.n_epochs) * n

        bmu = np.empty(n, dtype=np.int64)
        dist = np.empty(n, dtype=np.float64)
        qe = np.empty(int(self.n_epochs), dtype=np.float64)
        for epoch in range(int(self.n_epochs)):
            order = rng.permutation(n).astype(np.int64)
            _ks._train_epoch(xs, W, grid_d2, order, epoch * n, n_total, lr0, lr_end, sig0,
                             sig_end)
            _ks._bmu(xs, W, bmu, dist)
            qe[epoch] = dist.mean()

        m = W.shape[0]
        counts = np.bincount(bmu, minlength=m)
        neuron_of_cluster = np.flatnonzero(counts > 0).astype(np.int64)
        cluster_of_neuron = np.full(m, -1, dtype=np.int64)
        cluster_of_neuron[neuron_of_cluster] = np.arange(neuron_of_cluster.size)
        if neuron_of_cluster.size < m:
            logger.info("SOM %dx%d: %d of %d neurons are empty; %d effective clusters",
                        grid[0], grid[1], m - neuron_of_cluster.size, m,
                        neuron_of_cluster.size)

        self.weights_ = W
        self.labels_ = cluster_of_neuron[bmu]
        self.n_clusters_ = int(neuron_of_cluster.size)
        self.neuron_of_cluster_ = neuron_of_cluster
        self.cluster_of_neuron_ = cluster_of_neuron
        self.quantization_errors_ = qe
        self.mean_ = mean
        self.scale_ = scale
        self.grid_ = grid
        self.neuron_positions_ = positions
        self.n_features_in_ = d
        return self

    def predict(self, X) -> np.ndarray:
        """Cluster of new samples: their nearest non-empty neuron.

        Parameters
        ----------
        X : array-like, shape (n, D)

        Returns
        -------
        ndarray of int64, shape (n,)
            Cluster index in ``0 .. n_clusters_ - 1``; empty for ``n = 0``.

        Raises
        ------
        NotFittedError
            Before :meth:`fit`.
        ValueError
            Wrong ``D``, non-2-D ``X``, NaN/inf.
        """
        from .._kernels import som as _ks

        if not hasattr(self, "weights_"):
            raise NotFittedError("This SelfOrganizingMap instance is not fitted yet. Call "
                                 "'fit' with training descriptors first.")
        x = check_matrix(X)
        if x.shape[1] != self.n_features_in_:
            raise ValueError(f"X has {x.shape[1]} features, but SelfOrganizingMap is "
                             f"expecting {self.n_features_in_} features as input")
        xs = np.ascontiguousarray((x - self.mean_) / self.scale_)
        W = np.ascontiguousarray(self.weights_[self.neuron_of_cluster_])
        idx = np.empty(x.shape[0], dtype=np.int64)
        dist = np.empty(x.shape[0], dtype=np.float64)
        if x.shape[0]:
            _ks._bmu(xs, W, idx, dist)
        return idx
