"""Chow-Liu tree over binary word observations (Chow & Liu 1968; openFABMAP ``chowliutree.cpp``).

The tree approximates the joint distribution of the V binary observation variables by the
maximum-mutual-information spanning tree: p(Z) = p(z_root) * prod_q p(z_q | z_parent(q)).
FAB-MAP (:mod:`fabplace.fabmap`) conditions each word on its parent in this tree.
"""
from __future__ import annotations

import logging
import os
import time
from collections import deque
from pathlib import Path

import numpy as np

from ._kernels.mutual_info import (
    _mirror_upper_jit,
    _mutual_information_inplace_jit,
    _prim_max_forest_jit,
    _sparse_cooccurrence_jit,
)
from .estimator import EstimatorBase
from .exceptions import FormatError, NotFittedError
from .threads import limit_threads
from .io import HeaderParams, float_array, int_array, load_npz, save_npz
from .validation import check_observations

logger = logging.getLogger(__name__)

__all__ = ["ChowLiuTree", "mutual_information"]

FORMAT_VERSION = 1
_KIND = "chow_liu_tree"
_MST_BACKENDS = ("auto", "dense", "networkx", "scipy")
# elements per float32 block of X^T X: counts stay exact (< 2**24) and the block stays small
_BLOCK_ELEMENTS = 1 << 23
# one scatter increment costs about as much as this many multiply-adds of float32 BLAS
_SCATTER_VS_GEMM = 100.0


# The observation check is package-wide (fabplace.validation); this alias keeps the old
# private name working for callers not yet moved to check_observations.
_check_binary = check_observations


def _count_dtype(n_samples):
    """Smallest unsigned integer type holding counts up to ``n_samples`` (memory: V^2 of it)."""
    if n_samples <= np.iinfo(np.uint16).max:
        return np.uint16
    if n_samples <= np.iinfo(np.uint32).max:
        return np.uint32
    return np.uint64


def _cooccurrence_counts(X):
    """Exact pair counts of a binary matrix.

    Parameters
    ----------
    X : ndarray of uint8 or scipy.sparse.csr_matrix (canonical, uint8 data), shape (n, V)

    Returns
    -------
    C : ndarray of unsigned int, shape (V, V)
        Symmetric, ``C[a, b]`` = #rows with a and b both 1, zero diagonal; uint16 when
        n < 65536 (200 MB at V = 10000).
    n1 : ndarray of float64, shape (V,)
        #rows with each word 1.

    Notes
    -----
    Sparse rows (the usual few-percent bag-of-words density) go through a scatter kernel
    costing sum_rows nnz^2 / 2; dense data through float32 BLAS on column blocks of the upper
    triangle (exact for block counts < 2**24), never holding a float V x V product.
    """
    import scipy.sparse as sp  # here, not at module level: loading a tree needs no scipy

    n, V = X.shape
    C = np.zeros((V, V), dtype=_count_dtype(n))
    if sp.issparse(X):
        Xs = X
        n1 = np.bincount(Xs.indices, minlength=V).astype(np.float64)
        nnz_rows = np.diff(Xs.indptr).astype(np.float64)
    else:
        n1 = np.count_nonzero(X, axis=0).astype(np.float64)
        nnz_rows = np.count_nonzero(X, axis=1).astype(np.float64) if n else np.zeros(0)
        Xs = None
    if n == 0 or V == 0:
        return C, n1
    scatter_cost = float(np.sum(nnz_rows * (nnz_rows - 1.0))) / 2.0
    gemm_cost = float(n) * V * V / 2.0
    if scatter_cost * _SCATTER_VS_GEMM < gemm_cost:
        if Xs is None:
            Xs = sp.csr_matrix(X)
        _sparse_cooccurrence_jit(Xs.indptr.astype(np.int64, copy=False),
                                 Xs.indices.astype(np.int64, copy=False), C)
    else:
        rows = max(1, min(1 << 23, _BLOCK_ELEMENTS // max(V, 1)))  # float32-exact counts
        cols = max(1, _BLOCK_ELEMENTS // max(V, 1))
        for r0 in range(0, n, rows):
            B = X[r0:r0 + rows]
            B = (B.toarray() if sp.issparse(B) else B).astype(np.float32)
            for c0 in range(0, V, cols):
                c1 = min(V, c0 + cols)
                # only rows < c1 of this column block hold upper-triangle entries
                block = B[:, :c1].T @ B[:, c0:c1]
                C[:c1, c0:c1] += block.astype(C.dtype)
    _mirror_upper_jit(C)  # the lower triangle is overwritten from the upper one
    np.fill_diagonal(C, 0)
    return C, n1


def _cooccurrence(X):
    """Return (C, n1): C (V, V) float64 with C[a, b] = #rows with a and b both 1; n1 = diag."""
    counts, n1 = _cooccurrence_counts(X)
    C = counts.astype(np.float64)
    del counts
    np.fill_diagonal(C, n1)
    return C, n1


def _mi_from_counts(C, n1, n_samples):
    """Overwrite the co-occurrence matrix ``C`` with mutual information (numba kernel)."""
    return _mutual_information_inplace_jit(C, np.ascontiguousarray(n1, dtype=np.float64),
                                           float(n_samples))


def mutual_information(X) -> np.ndarray:
    """Pairwise mutual information of binary variables.

    Parameters
    ----------
    X : array-like of {0, 1} or scipy.sparse matrix, shape (N, V)
        Observations (rows) of V binary variables (columns).

    Returns
    -------
    ndarray of float64, shape (V, V)
        MI_ab = sum_{s,t} p_st ln(p_st / (p_s p_t)) in nats from raw frequencies (0 ln 0 = 0);
        symmetric, zero diagonal, clipped at 0.

    Notes
    -----
    Counts come from one product XᵀX (ALGORITHMS.md section 9); openFABMAP mixes raw joints with
    smoothed marginals, which can give values slightly below 0; fabplace does not.
    """
    X = check_observations(X, allow_sparse=True)
    n = X.shape[0]
    if n == 0:
        raise ValueError("X has no rows; mutual information needs at least one observation")
    C, n1 = _cooccurrence(X)
    return _mi_from_counts(C, n1, n)


# --------------------------------------------------------------------------------------
# spanning forest
def _spanning_forest_networkx(MI, threshold):
    import networkx as nx

    V = MI.shape[0]
    G = nx.Graph()
    G.add_nodes_from(range(V))
    a, b = np.nonzero(np.triu(MI >= threshold, 1))
    G.add_weighted_edges_from(zip(a.tolist(), b.tolist(), MI[a, b].tolist()))
    T = nx.maximum_spanning_tree(G, weight="weight", algorithm="kruskal")
    edges = np.array(sorted((min(u, v), max(u, v)) for u, v in T.edges()), dtype=np.int64)
    return edges.reshape(-1, 2)


def _spanning_forest_scipy(MI, threshold):
    """scipy's Kruskal on (max MI + 1e-9) - MI (``MI`` is only read)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import minimum_spanning_tree

    V = MI.shape[0]
    # scipy reads 0 as "no edge": shift so every kept pair has a positive weight
    offset = float(MI.max()) + 1e-9
    # CSR of the strict upper triangle built row block by row block (no dense V x V
    # temporaries); pass CSR, not a dense array: scipy's dense path masks values within 1e-8
    # of 0 (np.ma.masked_values), which would silently drop the highest-MI edges (~1e-9)
    indptr = np.zeros(V + 1, dtype=np.int64)
    data, indices = [], []
    step = max(1, _BLOCK_ELEMENTS // max(V, 1))
    for r0 in range(0, V, step):
        r1 = min(V, r0 + step)
        blk = MI[r0:r1]
        keep = np.triu(np.ones(blk.shape, dtype=bool), r0 + 1)
        if threshold > 0:
            keep &= blk >= threshold
        r, c = np.nonzero(keep)
        data.append(offset - blk[r, c])
        indices.append(c.astype(np.int32))
        indptr[r0 + 1:r1 + 1] = np.cumsum(np.bincount(r, minlength=r1 - r0))
        indptr[r0 + 1:r1 + 1] += indptr[r0]
    W = sp.csr_matrix((np.concatenate(data), np.concatenate(indices), indptr), shape=(V, V))
    del data, indices
    T = minimum_spanning_tree(W, overwrite=True).tocoo()
    a = np.minimum(T.row, T.col).astype(np.int64)
    b = np.maximum(T.row, T.col).astype(np.int64)
    edges = np.stack([a, b], axis=1)
    return edges[np.lexsort((edges[:, 1], edges[:, 0]))]


def _spanning_forest_dense(counts, n1, n_samples, threshold):
    """Prim's algorithm on the count matrix (numba); returns (edges, weights), edges sorted."""
    V = counts.shape[0]
    link = np.empty(V, dtype=np.int64)
    link_mi = np.empty(V, dtype=np.float64)
    _prim_max_forest_jit(counts, np.ascontiguousarray(n1, dtype=np.float64), float(n_samples),
                         float(threshold), link, link_mi)
    child = np.flatnonzero(link >= 0)
    edges = np.stack([np.minimum(child, link[child]), np.maximum(child, link[child])], axis=1)
    weights = link_mi[child]
    rank = np.lexsort((edges[:, 1], edges[:, 0]))
    return edges[rank].astype(np.int64).reshape(-1, 2), weights[rank]


def _orient(V, edges, edge_weight):
    """Root each component and orient its edges by BFS.

    Root of a component = the smaller endpoint of its highest-weight edge (ties: the
    lexicographically first edge); components are visited in order of that edge, then the
    isolated nodes in index order. Returns (parent (V,) int64 with -1 for roots, order (V,)).
    """
    adj = [[] for _ in range(V)]
    for a, b in edges.tolist():
        adj[a].append(b)
        adj[b].append(a)
    for lst in adj:
        lst.sort()
    parent = np.full(V, -1, dtype=np.int64)
    seen = np.zeros(V, dtype=bool)
    order = []
    if len(edges):
        rank = np.lexsort((edges[:, 1], edges[:, 0], -np.asarray(edge_weight)))
        roots = [int(edges[k, 0]) for k in rank]
    else:
        roots = []
    for r in roots + list(range(V)):
        if seen[r]:
            continue
        seen[r] = True
        queue = deque([r])
        while queue:
            u = queue.popleft()
            order.append(u)
            for w in adj[u]:
                if not seen[w]:
                    seen[w] = True
                    parent[w] = u
                    queue.append(w)
    return parent, np.asarray(order, dtype=np.int64)


def _bfs_order(parent):
    """BFS order of a parent array (-1 = root); raises ValueError on a cycle."""
    V = parent.size
    children = [[] for _ in range(V)]
    roots = []
    for q, p in enumerate(parent.tolist()):
        if p < 0:
            roots.append(q)
        else:
            children[p].append(q)
    order = []
    queue = deque(roots)
    while queue:
        u = queue.popleft()
        order.append(u)
        queue.extend(children[u])
    if len(order) != V:
        on_cycle = sorted(set(range(V)) - set(order))[:10]
        raise ValueError(f"parents do not form a tree/forest: words {on_cycle} lie on or below a "
                         "cycle (every word must reach a root by following parents)")
    return np.asarray(order, dtype=np.int64)


def _smoothed(count, total, eps):
    """(1 - 2 eps) count / total + eps, and eps where total == 0 (openFABMAP's rule)."""
    count = np.asarray(count, dtype=np.float64)
    total = np.asarray(total, dtype=np.float64)
    out = np.full(np.broadcast(count, total).shape, eps, dtype=np.float64)
    ok = total > 0
    # same operation order as openFABMAP: (0.98 * count) / total + 0.01
    out[ok] = ((1.0 - 2.0 * eps) * count[ok]) / total[ok] + eps
    return out


def _check_prob(name, a, V):
    a = np.asarray(a)
    if a.dtype == object or a.dtype.kind not in "biuf":
        raise TypeError(f"{name} has dtype {a.dtype}; expected floats")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.shape != (V,):
        raise ValueError(f"{name} must have shape ({V},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    if np.any((a < 0) | (a > 1)):
        raise ValueError(f"{name} must lie in [0, 1]; found values in [{a.min()}, {a.max()}]")
    return a


# --------------------------------------------------------------------------------------
class ChowLiuTree(EstimatorBase):
    """Chow-Liu tree (maximum mutual-information spanning tree) over binary observations.

    Parameters
    ----------
    smoothing_eps : float, default=0.01
        Probabilities are smoothed as (1 - 2 eps) n / t + eps (openFABMAP: 0.98 n / t + 0.01),
        so they lie in [eps, 1 - eps]. A conditional whose parent state never occurs is eps.
        0 gives raw frequencies (then the joint is a proper, root-invariant distribution).
    info_threshold : float, default=0.0
        Word pairs with mutual information strictly below this are not candidate edges
        (openFABMAP's ``LowerInfoBound``, e.g. 0.0005). Above 0 the result may be a forest.
    mst_backend : {"auto", "dense", "networkx", "scipy"}, default="auto"
        "dense": Prim's algorithm in a numba kernel on the co-occurrence counts, each pair's MI
        computed once on the fly; O(V^2) time, memory one V x V integer matrix (uint16 when
        N < 65536: 200 MB at V = 10000) and no V x V float or edge list. Edges are ordered by
        (MI descending, endpoint pair ascending), the order networkx's Kruskal uses, so the
        tree equals the "networkx" one exactly, ties included.
        "networkx": ``networkx.maximum_spanning_tree`` (Kruskal) on the complete graph
        (a Python object per pair: use for small V only);
        "scipy": ``scipy.sparse.csgraph.minimum_spanning_tree`` on (max MI + 1e-9) - MI
        (needs the dense MI matrix and an edge list; ties may be broken differently);
        "auto": "dense".

    Attributes
    ----------
    parent_ : ndarray of int64, shape (V,)
        Parent word of each word, -1 for a root.
    p_ : ndarray of float64, shape (V,)
        p(z_q = 1).
    p_given_parent_present_ : ndarray of float64, shape (V,)
        p(z_q = 1 | z_parent = 1); equals ``p_`` for roots.
    p_given_parent_absent_ : ndarray of float64, shape (V,)
        p(z_q = 1 | z_parent = 0); equals ``p_`` for roots.
    order_ : ndarray of int64, shape (V,)
        Breadth-first order, parents before children.
    edge_mi_ : ndarray of float64, shape (V,)
        Mutual information (nats) of the edge (q, parent_[q]); 0 for roots, NaN when the tree
        was built from arrays (unknown).
    n_words_ : int
        V.
    n_samples_ : int
        Number of training rows (0 when built from arrays).

    Notes
    -----
    Root of each component: the smaller endpoint of its highest-MI edge (openFABMAP's rule),
    chosen because the smoothed joint is not root-invariant. The V x V mutual-information
    matrix is not kept; use :func:`mutual_information` to get it.
    """

    def __init__(self, *, smoothing_eps=0.01, info_threshold=0.0, mst_backend="auto"):
        self.smoothing_eps = smoothing_eps
        self.info_threshold = info_threshold
        self.mst_backend = mst_backend

    # ----------------------------------------------------------------------------------
    def _validate_params(self):
        eps = self.smoothing_eps
        if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating, np.integer)) \
                or not np.isfinite(eps) or not 0.0 <= eps < 0.5:
            raise ValueError(f"smoothing_eps must be a float in [0, 0.5), got {eps!r}")
        thr = self.info_threshold
        if isinstance(thr, bool) or not isinstance(thr, (int, float, np.floating, np.integer)) \
                or not np.isfinite(thr) or thr < 0:
            raise ValueError(f"info_threshold must be a finite float >= 0, got {thr!r}")
        if self.mst_backend not in _MST_BACKENDS:
            raise ValueError(f"mst_backend must be one of {_MST_BACKENDS}, got "
                             f"{self.mst_backend!r}")

    # BLAS threads (co-occurrence blocks) only on free CPUs: see fabplace.threads
    @limit_threads()
    def fit(self, X, y=None) -> "ChowLiuTree":
        """Learn the tree from training observations.

        Parameters
        ----------
        X : array-like of {0, 1} or scipy.sparse matrix, shape (N, V)
            Training observations, N >= 2, V >= 2.
        y : ignored

        Returns
        -------
        self
        """
        self._validate_params()
        X = check_observations(X, allow_sparse=True)
        n, V = X.shape
        if n < 2:
            raise ValueError(f"X has {n} row(s); a Chow-Liu tree needs at least 2 observations")
        if V < 2:
            raise ValueError(f"X has {V} column(s); a Chow-Liu tree needs at least 2 words")
        t0 = time.perf_counter()
        counts, n1 = _cooccurrence_counts(X)
        backend = "dense" if self.mst_backend == "auto" else self.mst_backend
        thr = float(self.info_threshold)
        if backend == "dense":
            edges, weights = _spanning_forest_dense(counts, n1, n, thr)
        else:
            MI = _mi_from_counts(counts.astype(np.float64), n1, n)  # reads the upper triangle
            if backend == "networkx":
                edges = _spanning_forest_networkx(MI, thr)
            else:
                edges = _spanning_forest_scipy(MI, thr)
            weights = MI[edges[:, 0], edges[:, 1]]
            del MI
        parent, order = _orient(V, edges, weights)
        child = np.flatnonzero(parent >= 0)
        par = parent[child]
        edge_mi = np.zeros(V, dtype=np.float64)
        if child.size:
            # weight of the undirected edge {child, parent} from the sorted edge list
            keys = edges[:, 0] * V + edges[:, 1]
            q = np.minimum(child, par) * V + np.maximum(child, par)
            edge_mi[child] = weights[np.searchsorted(keys, q)]
        n11 = counts[child, par].astype(np.float64)
        del counts

        eps = float(self.smoothing_eps)
        p = _smoothed(n1, float(n), eps)
        c1 = p.copy()
        c0 = p.copy()
        c1[child] = _smoothed(n11, n1[par], eps)
        c0[child] = _smoothed(n1[child] - n11, n - n1[par], eps)

        self.parent_ = parent
        self.p_ = p
        self.p_given_parent_present_ = c1
        self.p_given_parent_absent_ = c0
        self.order_ = order
        self.edge_mi_ = edge_mi
        self.n_words_ = int(V)
        self.n_samples_ = int(n)
        logger.debug("Chow-Liu tree: %d words, %d rows, %d edges (%s) in %.3f s", V, n,
                     child.size, backend, time.perf_counter() - t0)
        return self

    # ----------------------------------------------------------------------------------
    def _check_fitted(self):
        if not hasattr(self, "parent_"):
            raise NotFittedError(
                "This ChowLiuTree instance is not fitted yet. Call 'fit' with training "
                "observations, or build one with from_arrays/from_openfabmap/load.")

    @property
    def n_edges_(self) -> int:
        """Number of tree edges (V - number of roots)."""
        self._check_fitted()
        return int(np.count_nonzero(self.parent_ >= 0))

    @classmethod
    def _from_validated(cls, parent, p, c1, c0, *, order, edge_mi, n_samples, params=None):
        tree = cls(**(params or {}))
        tree.parent_ = parent
        tree.p_ = p
        tree.p_given_parent_present_ = c1
        tree.p_given_parent_absent_ = c0
        tree.order_ = order
        tree.edge_mi_ = edge_mi
        tree.n_words_ = int(parent.size)
        tree.n_samples_ = int(n_samples)
        return tree

    @classmethod
    def from_arrays(cls, parent, p, p_given_parent_present, p_given_parent_absent) -> "ChowLiuTree":
        """Build a fitted tree from its four arrays.

        Parameters
        ----------
        parent : array-like of int, shape (V,)
            Parent of each word, -1 for roots; must form a tree or forest.
        p, p_given_parent_present, p_given_parent_absent : array-like of float, shape (V,)
            p(z=1), p(z=1 | z_parent=1), p(z=1 | z_parent=0), all in [0, 1].

        Returns
        -------
        ChowLiuTree
            With ``edge_mi_`` NaN for non-roots and ``n_samples_ = 0`` (unknown).
        """
        par = np.asarray(parent)
        if par.ndim != 1:
            raise ValueError(f"parent must be 1-D, got shape {par.shape}")
        if par.dtype.kind == "f":
            if not np.all(np.isfinite(par)) or np.any(par != np.round(par)):
                raise ValueError("parent must hold integer word indices")
        elif par.dtype.kind not in "iu":
            raise TypeError(f"parent has dtype {par.dtype}; expected integers")
        par = par.astype(np.int64)
        V = par.size
        if V < 1:
            raise ValueError("parent is empty; a tree needs at least one word")
        if np.any((par < -1) | (par >= V)):
            raise ValueError(f"parent indices must be -1 (root) or in [0, {V}); found range "
                             f"[{par.min()}, {par.max()}]")
        if np.any(par == np.arange(V)):
            raise ValueError("a word cannot be its own parent in from_arrays (use -1 for roots; "
                             "from_openfabmap accepts openFABMAP's self-parent convention)")
        order = _bfs_order(par)
        p = _check_prob("p", p, V)
        c1 = _check_prob("p_given_parent_present", p_given_parent_present, V)
        c0 = _check_prob("p_given_parent_absent", p_given_parent_absent, V)
        edge_mi = np.where(par >= 0, np.nan, 0.0)
        return cls._from_validated(par, p, c1, c0, order=order, edge_mi=edge_mi, n_samples=0)

    @classmethod
    def from_openfabmap(cls, array) -> "ChowLiuTree":
        """Build a fitted tree from openFABMAP's (4, V) matrix.

        Parameters
        ----------
        array : array-like of float, shape (4, V)
            Row 0 = parent index (a root is its own parent), rows 1-3 = p(z=1),
            p(z=1 | z_parent=1), p(z=1 | z_parent=0).

        Returns
        -------
        ChowLiuTree
        """
        a = np.asarray(array)
        if a.dtype == object or a.dtype.kind not in "biuf":
            raise TypeError(f"array has dtype {a.dtype}; expected floats")
        a = a.astype(np.float64)
        if a.ndim != 2 or a.shape[0] != 4:
            raise ValueError(f"an openFABMAP tree has shape (4, V), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("openFABMAP tree contains NaN or inf")
        V = a.shape[1]
        par = a[0]
        if np.any(par != np.round(par)) or np.any((par < 0) | (par >= V)):
            raise ValueError(f"row 0 must hold integer parent indices in [0, {V})")
        par = par.astype(np.int64)
        par[par == np.arange(V)] = -1
        return cls.from_arrays(par, a[1], a[2], a[3])

    def to_openfabmap(self) -> np.ndarray:
        """Return openFABMAP's (4, V) float64 tree matrix (a root is its own parent)."""
        self._check_fitted()
        V = self.n_words_
        par = np.where(self.parent_ >= 0, self.parent_, np.arange(V))
        return np.stack([par.astype(np.float64), self.p_, self.p_given_parent_present_,
                         self.p_given_parent_absent_])

    def to_networkx(self):
        """Return the tree as a ``networkx.DiGraph``.

        Nodes 0..V-1 carry ``p``, ``p_given_parent_present``, ``p_given_parent_absent`` and
        ``root`` (bool); edges parent -> child carry ``mi``, ``p_given_parent_present``,
        ``p_given_parent_absent`` (of the child).
        """
        import networkx as nx

        self._check_fitted()
        G = nx.DiGraph()
        for q in range(self.n_words_):
            G.add_node(q, p=float(self.p_[q]),
                       p_given_parent_present=float(self.p_given_parent_present_[q]),
                       p_given_parent_absent=float(self.p_given_parent_absent_[q]),
                       root=bool(self.parent_[q] < 0))
        for q in np.flatnonzero(self.parent_ >= 0).tolist():
            G.add_edge(int(self.parent_[q]), q, mi=float(self.edge_mi_[q]),
                       p_given_parent_present=float(self.p_given_parent_present_[q]),
                       p_given_parent_absent=float(self.p_given_parent_absent_[q]))
        G.graph["roots"] = np.flatnonzero(self.parent_ < 0).tolist()
        return G

    def log_joint(self, X) -> np.ndarray:
        """log p(Z) under the tree for each row.

        Parameters
        ----------
        X : array-like of {0, 1}, shape (N, V) or (V,)

        Returns
        -------
        ndarray of float64, shape (N,)
            log p(z_root) + sum over non-roots of log p(z_q | z_parent(q)); -inf where a
            factor is 0 (only possible without smoothing).
        """
        self._check_fitted()
        Z = check_observations(X, allow_1d=True, n_words=self.n_words_)
        root = self.parent_ < 0
        par = np.where(root, np.arange(self.n_words_), self.parent_)
        zp = Z[:, par].astype(bool)
        cond = np.where(zp, self.p_given_parent_present_, self.p_given_parent_absent_)
        cond = np.where(root, self.p_, cond)
        prob = np.where(Z.astype(bool), cond, 1.0 - cond)
        with np.errstate(divide="ignore"):
            return np.log(prob).sum(axis=1)

    # ----------------------------------------------------------------------------------
    def _arrays(self):
        return {"parent": self.parent_, "p": self.p_,
                "p_given_parent_present": self.p_given_parent_present_,
                "p_given_parent_absent": self.p_given_parent_absent_,
                "order": self.order_, "edge_mi": self.edge_mi_}

    def _header_params(self):
        return {"smoothing_eps": float(self.smoothing_eps),
                "info_threshold": float(self.info_threshold),
                "mst_backend": str(self.mst_backend), "n_samples": int(self.n_samples_)}

    def to_arrays(self) -> dict:
        """The fitted arrays as :meth:`save` stores them (the tree's own arrays, not copies).

        Returns
        -------
        dict of str to ndarray
            ``parent``, ``p``, ``p_given_parent_present``, ``p_given_parent_absent``,
            ``order``, ``edge_mi``, each of shape (V,); read them with :meth:`from_saved`.
        """
        self._check_fitted()
        return self._arrays()

    def save_params(self) -> dict:
        """The JSON-safe parameters :meth:`save` puts in the file header (for :meth:`from_saved`)."""
        self._check_fitted()
        return self._header_params()

    @classmethod
    def from_saved(cls, arrays, params, path, *, prefix: str = "") -> "ChowLiuTree":
        """A fitted tree from arrays and header params saved inside another model's file.

        Parameters
        ----------
        arrays : mapping of str to ndarray
            Holds ``prefix + name`` for every name of :meth:`to_arrays`.
        params : dict or fabplace.io.HeaderParams
            What :meth:`save_params` returned.
        path : path-like
            The file, named in error messages.
        prefix : str, default=""
            Prefix of the tree's array names in ``arrays`` (e.g. ``"tree_"``).

        Raises
        ------
        FormatError
            Missing, ill-typed or inconsistent arrays or parameters.
        """
        return cls._from_saved(arrays, params, path, prefix=prefix)

    def degenerate_words(self) -> np.ndarray:
        """Words whose FAB-MAP Chow-Liu term is 0/0 whatever the detector model.

        For a non-root word q the term p(z_q | e_q, z_parent) has the denominator
        ``p(z_q=a) p(z_q=!a | e_q) p(z_q=!a | z_p=b) + p(z_q=!a) p(z_q=a | e_q) p(z_q=a | z_p=b)``
        (ALGORITHMS.md section 10); with detector probabilities inside (0, 1) it is 0 exactly
        when both products lose a factor to a marginal or conditional of exactly 0 or 1, e.g.
        p = p(z=1 | parent) = 1. Smoothed trees (``smoothing_eps > 0``) never have such words.

        Returns
        -------
        ndarray of int64, shape (n_degenerate,)
            Sorted word indices; empty for a tree FAB-MAP can always use.
        """
        self._check_fitted()
        marg = (1.0 - self.p_, self.p_)  # p(z_q = a)
        c = (self.p_given_parent_absent_, self.p_given_parent_present_)  # p(z_q = 1 | z_p = b)
        bad = np.zeros(self.n_words_, dtype=bool)
        for a in (0, 1):
            for b in (0, 1):
                cond_a = c[b] if a == 1 else 1.0 - c[b]  # p(z_q = a | z_p = b)
                cond_not_a = 1.0 - cond_a
                bad |= ((marg[a] == 0) | (cond_not_a == 0)) & ((marg[1 - a] == 0) | (cond_a == 0))
        bad &= self.parent_ >= 0
        return np.flatnonzero(bad).astype(np.int64)

    @classmethod
    def _from_saved(cls, arrays, params, path, prefix=""):
        """A tree from the arrays and header params of a saved file (FormatError naming it)."""
        hp = params if isinstance(params, HeaderParams) else HeaderParams(params, path)
        try:
            names = [prefix + n for n in ("parent", "p", "p_given_parent_present",
                                          "p_given_parent_absent")]
            par = int_array(arrays, names[0], path, low=-1)
            V = par.size
            probs = [float_array(arrays, n, path, shape=(V,), low=0.0, high=1.0)
                     for n in names[1:]]
            tree = cls.from_arrays(par, *probs)
            order = int_array(arrays, prefix + "order", path)
            if order.shape != (V,) or not np.array_equal(np.sort(order), np.arange(V)):
                raise ValueError(f"{prefix}order is not a permutation of the {V} words")
            pos = np.empty(V, dtype=np.int64)
            pos[order] = np.arange(V)
            child = np.flatnonzero(par >= 0)
            if np.any(pos[par[child]] >= pos[child]):
                raise ValueError(f"{prefix}order does not list every parent before its children")
            edge_mi = float_array(arrays, prefix + "edge_mi", path, shape=(V,), allow_nan=True)
        except FormatError:
            raise
        except (KeyError, ValueError, TypeError) as exc:  # from_arrays' checks
            raise FormatError(f"{path}: invalid Chow-Liu tree ({exc})") from exc
        tree.order_ = order
        tree.edge_mi_ = edge_mi
        tree.n_samples_ = hp.integer("n_samples", low=0, default=0)
        tree.smoothing_eps = hp.real("smoothing_eps", low=0.0, high=0.5,
                                     default=tree.smoothing_eps)
        tree.info_threshold = hp.real("info_threshold", low=0.0, default=tree.info_threshold)
        tree.mst_backend = hp.choice("mst_backend", _MST_BACKENDS, default=tree.mst_backend)
        try:
            tree._validate_params()  # e.g. smoothing_eps = 0.5 exactly
        except ValueError as exc:
            raise FormatError(f"{path}: invalid Chow-Liu tree parameters ({exc})") from exc
        return tree

    def save(self, path: str | os.PathLike) -> Path:
        """Save to ``path`` (.npz, kind "chow_liu_tree", format version 1); returns the path."""
        self._check_fitted()
        return save_npz(path, _KIND, self._arrays(), format_version=FORMAT_VERSION,
                        params=self._header_params())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ChowLiuTree":
        """Load a tree written by :meth:`save`."""
        arrays, header = load_npz(path, _KIND, max_version=FORMAT_VERSION,
                                  required=("parent", "p", "p_given_parent_present",
                                            "p_given_parent_absent", "order", "edge_mi"))
        tree = cls._from_saved(arrays, header["params"], path)
        bad = tree.degenerate_words()
        # An unsmoothed fit (smoothing_eps = 0) can legitimately give such words and must
        # round-trip; anything else with them is damaged or hand-made, and would only fail
        # later, inside FAB-MAP, with a message that no longer names this file.
        if bad.size and not (tree.smoothing_eps == 0 and tree.n_samples_ > 0):
            raise FormatError(_degenerate_message(path, tree, bad))
        return tree


def _degenerate_message(path, tree, bad) -> str:
    q = int(bad[0])
    return (f"{path}: degenerate Chow-Liu tree: {bad.size} word(s) (first: word {q}, p = "
            f"{tree.p_[q]:g}, p|parent=1 = {tree.p_given_parent_present_[q]:g}, p|parent=0 = "
            f"{tree.p_given_parent_absent_[q]:g}) have probabilities of exactly 0 or 1 that "
            "make FAB-MAP's observation model 0/0; use a smoothed tree (smoothing_eps > 0)")
