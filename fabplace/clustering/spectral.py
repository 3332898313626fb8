"""Normalised spectral clustering (Ng, Jordan & Weiss 2001), as in paper A.

ALGORITHMS.md section 14. scikit-learn's ``SpectralClustering`` / ``spectral_embedding``
are deliberately not used: they return ``D^{-1/2}``-scaled (random-walk) eigenvectors,
not the row-normalised NJW embedding.
"""
from __future__ import annotations

import logging
import warnings

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg
from sklearn.base import BaseEstimator, ClusterMixin
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning

from ..descriptors.distances import METRICS, pairwise_distances
from ..validation import check_choice, check_float, check_int, check_matrix, check_random_state
from .quality import check_n_clusters

logger = logging.getLogger(__name__)

__all__ = ["SpectralClustering"]

_SPECTRAL_METRICS = (*METRICS, "precomputed")
_EIGEN_SOLVERS = ("auto", "dense", "arpack")
#: ``eigen_solver="auto"`` uses dense ``eigh`` up to this many samples.
DENSE_MAX_SAMPLES = 3000
#: Seed of the fixed ARPACK start vector (independent of ``random_state`` so the spectrum
#: does not change with the k-means seed).
_V0_SEED = 20010601
# Embedding rows with norm <= this times the largest row norm count as zero rows.
_ZERO_ROW_RTOL = 1e-12
# Rows per block of the kNN search: keeps the (block, N) distance block near 32 MB.
_BLOCK_ELEMENTS = 1 << 22


def _knn(x: np.ndarray, k: int, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest other samples of every sample, ties to the lowest index.

    Returns ``(indices, distances)``, each ``(N, k)``, rows sorted by column index (not
    by distance). Computed in row blocks so memory stays O(block * N).
    """
    n = x.shape[0]
    idx = np.empty((n, k), dtype=np.int64)
    dst = np.empty((n, k), dtype=np.float64)
    if k == 0:
        return idx, dst
    block = max(1, _BLOCK_ELEMENTS // max(n, 1))
    for start in range(0, n, block):
        stop = min(n, start + block)
        if metric == "precomputed":
            d = np.array(x[start:stop], dtype=np.float64, copy=True)
        else:
            d = pairwise_distances(x[start:stop], x, metric)
        rows = np.arange(stop - start)
        d[rows, rows + start] = np.inf  # a sample is not its own neighbour
        kth = np.partition(d, k - 1, axis=1)[:, k - 1]
        # exact tie-breaking: everything strictly closer than the k-th distance, then the
        # lowest-index samples at exactly that distance (argpartition alone is arbitrary)
        less = d < kth[:, None]
        eq = d == kth[:, None]
        need = k - less.sum(axis=1)
        sel = less | (eq & (np.cumsum(eq, axis=1) <= need[:, None]))
        r, c = np.nonzero(sel)
        idx[start:stop] = c.reshape(-1, k)
        dst[start:stop] = d[r, c].reshape(-1, k)
    return idx, dst


def _resolve_sigma(knn_dist: np.ndarray) -> float:
    """Default scale: the median kNN distance, guarded against 0 (see class Notes)."""
    if knn_dist.size == 0:
        return 1.0
    sigma = float(np.median(knn_dist))
    if sigma > 0:
        return sigma
    positive = knn_dist[knn_dist > 0]
    if positive.size:
        sigma = float(np.median(positive))
        logger.warning(
            "median kNN distance is 0 (duplicated samples); using the median positive "
            "kNN distance sigma=%g", sigma)
        return sigma
    logger.warning("all kNN distances are 0 (identical samples); using sigma=1 (any "
                   "positive value gives the same weights, exp(0) = 1)")
    return 1.0


def _affinity(knn_idx: np.ndarray, knn_dist: np.ndarray, sigma: float) -> sp.csr_matrix:
    """Symmetric kNN Gaussian affinity ``S`` (max-symmetrised, zero diagonal), CSR."""
    n, k = knn_idx.shape
    w = np.exp(-(knn_dist ** 2) / (2.0 * sigma * sigma))
    rows = np.repeat(np.arange(n, dtype=np.int64), k)
    W = sp.csr_matrix((w.ravel(), (rows, knn_idx.ravel())), shape=(n, n))
    S = W.maximum(W.T).tocsr()
    S.eliminate_zeros()  # underflowed weights are no edges
    S.sort_indices()
    return S


def _top_eigenvectors(M: sp.csr_matrix, k: int, solver: str) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` largest eigenpairs of symmetric ``M``, eigenvalues descending."""
    n = M.shape[0]
    if solver == "arpack" and k >= n:
        logger.info("ARPACK needs n_clusters < N (%d >= %d); using dense eigh", k, n)
        solver = "dense"
    if solver == "arpack":
        v0 = np.random.default_rng(_V0_SEED).uniform(-1.0, 1.0, n)
        try:
            vals, vecs = scipy.sparse.linalg.eigsh(M, k=k, which="LA", v0=v0, tol=0.0)
        except scipy.sparse.linalg.ArpackNoConvergence:
            logger.warning("ARPACK did not converge for N=%d, k=%d; falling back to dense "
                           "eigh (O(N^2) memory)", n, k)
            solver = "dense"
    if solver == "dense":
        vals, vecs = scipy.linalg.eigh(M.toarray(), subset_by_index=[n - k, n - 1])
    order = np.argsort(-vals, kind="stable")
    vals, vecs = vals[order], vecs[:, order]
    # the sign of an eigenvector is arbitrary: make the entry of largest magnitude positive
    # (first such entry), so the embedding is reproducible across solvers
    pivot = np.argmax(np.abs(vecs), axis=0)
    signs = np.sign(vecs[pivot, np.arange(k)])
    signs[signs == 0] = 1.0
    return vals, np.ascontiguousarray(vecs * signs)


class SpectralClustering(ClusterMixin, BaseEstimator):
    """Ng–Jordan–Weiss normalised spectral clustering on a kNN Gaussian graph.

    Steps (ALGORITHMS.md section 14): kNN graph with weights
    ``S_ij = exp(-d_ij^2 / (2 sigma^2))``, symmetrised with ``max`` and ``S_ii = 0``;
    ``M = D^{-1/2} S D^{-1/2}``; the ``n_clusters`` largest eigenvectors ``U`` of ``M``;
    rows normalised, ``T_i = U_i / ||U_i||``; k-means on the rows of ``T``.

    Parameters
    ----------
    n_clusters : int, default 8
        Number of clusters ``n_c``, ``1 <= n_c <= N``.
    n_neighbors : int, default 10
        ``k`` of the kNN graph; clipped to ``N - 1`` (with a logged warning).
    sigma : float or None, default None
        Gaussian scale. ``None``: the median of the ``N k`` kNN distances (see Notes).
    metric : {"euclidean", "cosine", "correlation", "precomputed"}, default "euclidean"
        Distance of ALGORITHMS.md section 7 (:func:`fabplace.descriptors.distances.pairwise_distances`).
        ``"precomputed"``: ``X`` is an ``(N, N)`` non-negative distance matrix (its
        diagonal is ignored; row ``i`` gives the distances used for ``i``'s neighbours).
    eigen_solver : {"auto", "dense", "arpack"}, default "auto"
        ``"dense"``: :func:`scipy.linalg.eigh`; ``"arpack"``:
        :func:`scipy.sparse.linalg.eigsh` (``which="LA"``, fixed deterministic start
        vector); ``"auto"``: dense for ``N <= 3000``, ARPACK above.
    n_init : int, default 10
        k-means restarts.
    random_state : int, RandomState instance or None, default None
        Seed of k-means (the only random step).

    Attributes
    ----------
    labels_ : ndarray of int64, shape (N,)
        Cluster of each sample, contiguous in ``0 .. n_clusters_ - 1``.
    embedding_ : ndarray of float64, shape (N, n_clusters)
        The row-normalised eigenvectors ``T``; unit rows, except zero rows for isolated
        samples (degree 0) and other numerically zero rows (see Notes).
    eigenvalues_ : ndarray of float64, shape (n_clusters,)
        The eigenvalues of ``M`` belonging to ``embedding_``'s columns, descending (<= 1).
    affinity_ : scipy.sparse.csr_matrix, shape (N, N)
        The symmetric affinity ``S``.
    sigma_ : float
        The Gaussian scale used.
    n_neighbors_ : int
        The ``k`` used, ``min(n_neighbors, N - 1)``.
    n_clusters_ : int
        Number of non-empty clusters; equal to ``n_clusters`` except in degenerate cases
        (fewer distinct embedding rows than clusters, e.g. identical samples), which are
        logged.
    n_features_in_ : int
        ``D`` (``N`` for ``"precomputed"``).

    Notes
    -----
    *sigma guard.* If the median kNN distance is 0 (more than half the neighbour pairs
    are duplicates), the median of the positive kNN distances is used; if every kNN
    distance is 0, ``sigma = 1`` (all weights are then ``exp(0) = 1`` whatever sigma is).
    Both cases are logged.

    *Isolated samples and zero rows.* Weights can underflow to 0 (an extreme outlier, or
    a tiny user-given ``sigma``), leaving a sample of degree 0. ``D^{-1/2}`` is taken as
    the pseudo-inverse (0 for degree 0), so nothing is divided by zero and ``M`` on the
    other samples is exactly NJW. An isolated sample's eigenvector entries are 0 for every
    non-zero eigenvalue, so its row of ``U`` is set to exactly 0. More generally, rows of
    ``U`` with norm <= 1e-12 times the largest row norm (isolated samples, or a whole
    connected component that the ``n_clusters`` eigenvectors do not reach when the graph
    has more components than clusters) are rounding noise: their ``embedding_`` row is
    exactly 0 (never NaN), they are left out of k-means and each gets the label of its
    nearest sample with a non-zero row, in the input metric (ties: lowest index). If no
    row is non-zero (no edges at all), all samples form one cluster. These cases are
    logged. Duplicated samples are at distance 0, i.e. weight 1, and are never isolated.
    A graph with up to ``n_clusters`` connected components needs no special treatment:
    each component gives an eigenvalue 1 and the components separate in the embedding.

    References
    ----------
    A. Y. Ng, M. I. Jordan, Y. Weiss, "On spectral clustering: analysis and an algorithm",
    NIPS 2001.
    """

    def __init__(self, n_clusters=8, *, n_neighbors=10, sigma=None, metric="euclidean",
                 eigen_solver="auto", n_init=10, random_state=None):
        self.n_clusters = n_clusters
        self.n_neighbors = n_neighbors
        self.sigma = sigma
        self.metric = metric
        self.eigen_solver = eigen_solver
        self.n_init = n_init
        self.random_state = random_state

    def _validate_params(self) -> None:
        check_int("n_neighbors", self.n_neighbors, 1)
        check_int("n_init", self.n_init, 1)
        if self.sigma is not None:  # None = the median kNN distance, resolved in fit
            check_float("sigma", self.sigma, 0, strict_low=True)
        check_choice("metric", self.metric, _SPECTRAL_METRICS)
        check_choice("eigen_solver", self.eigen_solver, _EIGEN_SOLVERS)

    def fit(self, X, y=None) -> "SpectralClustering":
        """Cluster the samples.

        Parameters
        ----------
        X : array-like, shape (N, D), or (N, N) when ``metric="precomputed"``
            Descriptors (or distances).
        y : ignored

        Returns
        -------
        self : SpectralClustering

        Raises
        ------
        ValueError
            Bad parameters, ``n_clusters`` outside ``[1, N]``, non-2-D ``X``, NaN/inf,
            non-square or negative precomputed distances.
        """
        self._validate_params()
        x = check_matrix(X, min_features=1)
        n = x.shape[0]
        if self.metric == "precomputed":
            if x.shape[1] != n:
                raise ValueError(
                    f"metric='precomputed' needs a square (N, N) distance matrix; got {x.shape}")
            if (x < 0).any():
                raise ValueError("precomputed distances must be non-negative")
        n_clusters = check_n_clusters(self.n_clusters, n)
        rng = check_random_state(self.random_state)

        k = min(int(self.n_neighbors), n - 1)
        if k < self.n_neighbors:
            logger.warning("n_neighbors=%d clipped to N - 1 = %d", self.n_neighbors, k)
        knn_idx, knn_dist = _knn(x, k, self.metric)
        sigma = float(self.sigma) if self.sigma is not None else _resolve_sigma(knn_dist)
        S = _affinity(knn_idx, knn_dist, sigma)

        degree = np.asarray(S.sum(axis=1)).ravel()
        isolated = degree <= 0
        inv_sqrt = np.zeros(n)
        inv_sqrt[~isolated] = 1.0 / np.sqrt(degree[~isolated])
        Dm = sp.diags(inv_sqrt)
        M = (Dm @ S @ Dm).tocsr()
        M = ((M + M.T) * 0.5).tocsr()  # exact symmetry for eigh/eigsh

        solver = self.eigen_solver
        if solver == "auto":
            solver = "dense" if n <= DENSE_MAX_SAMPLES else "arpack"
        vals, U = _top_eigenvectors(M, n_clusters, solver)
        U[isolated] = 0.0  # exactly 0 mathematically (for non-zero eigenvalues)
        norms = np.linalg.norm(U, axis=1)
        # rows this small are rounding noise: normalising them would give a random direction
        zero = norms <= _ZERO_ROW_RTOL * norms.max()
        T = np.zeros_like(U)
        T[~zero] = U[~zero] / norms[~zero, None]

        labels = np.zeros(n, dtype=np.int64)
        active = np.flatnonzero(~zero)
        if active.size == 0:
            logger.warning("the spectral embedding is all zero (no graph edges: sigma=%g too "
                           "small?); all %d samples put in one cluster", sigma, n)
        else:
            k_eff = min(n_clusters, active.size)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", ConvergenceWarning)
                km = KMeans(n_clusters=k_eff, n_init=self.n_init, random_state=rng)
                labels[active] = km.fit_predict(T[active])
            for w in caught:
                logger.warning("k-means on the spectral embedding: %s", w.message)
            if zero.any():
                labels[zero] = self._nearest_active_labels(x, np.flatnonzero(zero), active,
                                                           labels)
                logger.warning(
                    "%d sample(s) with a zero embedding row (%d isolated, degree 0; the others "
                    "in graph components the %d eigenvectors do not reach) given the cluster "
                    "of their nearest sample with a non-zero row", int(zero.sum()),
                    int(isolated.sum()), n_clusters)
        _, labels = np.unique(labels, return_inverse=True)
        labels = labels.reshape(-1).astype(np.int64)
        n_found = int(labels.max()) + 1
        if n_found < n_clusters:
            logger.warning("only %d non-empty clusters of the %d requested", n_found,
                           n_clusters)

        self.labels_ = labels
        self.embedding_ = T
        self.eigenvalues_ = vals
        self.affinity_ = S
        self.sigma_ = sigma
        self.n_neighbors_ = k
        self.n_clusters_ = n_found
        self.n_features_in_ = x.shape[1]
        return self

    def _nearest_active_labels(self, x, rows, active, labels) -> np.ndarray:
        """Label of the nearest ``active`` sample of each of ``rows`` (ties: lowest index)."""
        out = np.empty(rows.size, dtype=np.int64)
        block = max(1, _BLOCK_ELEMENTS // max(active.size, 1))
        for start in range(0, rows.size, block):
            r = rows[start:start + block]
            if self.metric == "precomputed":
                d = x[np.ix_(r, active)]
            else:
                d = pairwise_distances(x[r], x[active], self.metric)
            out[start:start + block] = labels[active[np.argmin(d, axis=1)]]
        return out
