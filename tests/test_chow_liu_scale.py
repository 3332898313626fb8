"""Scaling path of fabplace.chow_liu: integer co-occurrence counts and Prim's forest (numba).

Known answers come from brute-force references: X^T X in int64, the dense MI matrix and
networkx's Kruskal maximum spanning tree.
"""
import tracemalloc

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

import fabplace.chow_liu as cl
from fabplace._kernels import mutual_info as mk
from fabplace.chow_liu import ChowLiuTree, mutual_information
from naive import random_tree_parents, sample_tree_data, undirected_edges

TREE_ATTRS = ("parent_", "order_", "edge_mi_", "p_", "p_given_parent_present_",
              "p_given_parent_absent_")


def _zipf_data(n, V, seed, density=0.03):
    """Bag-of-words-like data: Zipf word popularity, half the words copying another word."""
    rng = np.random.default_rng(seed)
    p = 1.0 / (rng.permutation(V) + 1.0) ** 0.8
    p = np.clip(p * density * V / p.sum(), 0, 0.6)
    X = rng.random((n, V)) < p
    child = rng.choice(V, V // 2, replace=False)
    X[:, child] |= X[:, rng.integers(0, V, child.size)] & (rng.random((n, child.size)) < 0.6)
    return X.astype(np.uint8)


def _tie_heavy(seed):
    """Few rows and duplicated columns: many exactly equal MI values."""
    rng = np.random.default_rng(seed)
    V = int(rng.integers(2, 30))
    n = int(rng.integers(2, 12))
    X = (rng.random((n, V)) < rng.uniform(0.1, 0.7)).astype(np.uint8)
    if seed % 2:
        X[:, rng.integers(0, V, V // 3)] = X[:, rng.integers(0, V, V // 3)]
    return X


def _assert_same_tree(a, b):
    for name in TREE_ATTRS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def _tree_weight(parent, mi):
    return sum(mi[q, p] for q, p in enumerate(parent) if p >= 0)


# ------------------------------------------------------------------ counts
@pytest.mark.parametrize("scatter", [True, False])
def test_counts_equal_bruteforce_both_paths(monkeypatch, scatter):
    X = _zipf_data(120, 70, 0, density=0.2)
    ref = X.astype(np.int64).T @ X.astype(np.int64)
    # force the scatter kernel or the BLAS path, with several row and column blocks
    monkeypatch.setattr(cl, "_SCATTER_VS_GEMM", 0.0 if scatter else 1e30)
    monkeypatch.setattr(cl, "_BLOCK_ELEMENTS", 70 * 16)
    for inp in (X, sp.csr_matrix(X)):
        C, n1 = cl._cooccurrence_counts(cl._check_binary(inp, allow_sparse=True))
        assert C.dtype == np.uint16 and C.shape == (70, 70)
        np.testing.assert_array_equal(n1, np.diag(ref))
        off = ref.copy()
        np.fill_diagonal(off, 0)
        np.testing.assert_array_equal(C, off)


def test_count_dtype_grows_with_rows():
    assert cl._count_dtype(65535) == np.uint16
    assert cl._count_dtype(65536) == np.uint32
    assert cl._count_dtype(2**32) == np.uint64
    # counts above 65535 really are held exactly (uint32 path, BLAS blocks)
    rng = np.random.default_rng(1)
    X = (rng.random((70000, 4)) < [0.99, 0.98, 0.5, 0.01]).astype(np.uint8)
    C, n1 = cl._cooccurrence_counts(X)
    ref = X.astype(np.int64).T @ X.astype(np.int64)
    assert C.dtype == np.uint32 and C[0, 1] > 65535
    np.testing.assert_array_equal(C[~np.eye(4, dtype=bool)], ref[~np.eye(4, dtype=bool)])
    np.testing.assert_array_equal(n1, np.diag(ref))


def test_mirror_kernel_matches_numpy():
    rng = np.random.default_rng(2)
    for V in (1, 5, 64, 130):
        U = np.triu(rng.integers(0, 100, (V, V)), 1).astype(np.uint16)
        got = mk._mirror_upper_jit(U.copy())
        np.testing.assert_array_equal(got, U + U.T)
        np.testing.assert_array_equal(mk._mirror_upper(U.copy()), U + U.T)  # interpreted


# ------------------------------------------------------------------ Prim's forest
@pytest.mark.parametrize("seed", range(60))
def test_dense_backend_equals_networkx_with_ties(seed):
    X = _tie_heavy(seed)
    thr = 0.0 if seed % 3 else [0.01, 0.05, 0.2][seed % 9 // 3]
    a = ChowLiuTree(mst_backend="networkx", info_threshold=thr).fit(X)
    b = ChowLiuTree(mst_backend="dense", info_threshold=thr).fit(X)
    c = ChowLiuTree(info_threshold=thr).fit(sp.csr_matrix(X))  # auto, sparse input
    _assert_same_tree(a, b)
    _assert_same_tree(a, c)


def test_dense_backend_equals_networkx_on_bag_of_words():
    X = _zipf_data(400, 300, 3)
    a = ChowLiuTree(mst_backend="networkx").fit(X)
    b = ChowLiuTree(mst_backend="dense").fit(X)
    _assert_same_tree(a, b)
    assert b.n_edges_ == 299


def test_prim_weights_are_the_mi_matrix_and_tree_is_maximum():
    X = _zipf_data(300, 120, 4, density=0.1)
    mi = mutual_information(X)
    C, n1 = cl._cooccurrence_counts(X)
    edges, w = cl._spanning_forest_dense(C, n1, X.shape[0], 0.0)
    assert edges.shape == (119, 2) and np.all(edges[:, 0] < edges[:, 1])
    np.testing.assert_array_equal(w, mi[edges[:, 0], edges[:, 1]])  # bit for bit
    G = nx.from_numpy_array(mi)
    best = nx.maximum_spanning_tree(G).size(weight="weight")
    assert w.sum() == pytest.approx(best, rel=0, abs=1e-12)
    # the scipy backend finds a tree of the same total weight
    s = ChowLiuTree(mst_backend="scipy").fit(X)
    assert _tree_weight(s.parent_, mi) == pytest.approx(best, rel=0, abs=1e-12)


def test_prim_kernel_interpreted_equals_compiled():
    X = _tie_heavy(7)
    C, n1 = cl._cooccurrence_counts(X)
    V = C.shape[0]
    out = []
    for fn in (mk._prim_max_forest_jit, mk._prim_max_forest):
        link, lmi = np.empty(V, np.int64), np.empty(V, np.float64)
        fn(C, n1, float(X.shape[0]), 0.0, link, lmi)
        out.append((link, lmi))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])


def test_threshold_forest_dense_matches_networkx():
    rng = np.random.default_rng(5)
    pa = np.array([-1, 0, 1, 2, 2])
    X = np.hstack([sample_tree_data(pa, 3000, rng, flip=0.1) for _ in range(3)])
    mi = mutual_information(X)
    within = [mi[a + 5 * blk, b + 5 * blk] for blk in range(3) for a, b in undirected_edges(pa)]
    thr = 0.5 * min(within)
    assert mi[:5, 5:].max() < thr and mi[5:10, 10:].max() < thr  # three separate blocks
    a = ChowLiuTree(info_threshold=thr, mst_backend="networkx").fit(X)
    b = ChowLiuTree(info_threshold=thr, mst_backend="dense").fit(X)
    _assert_same_tree(a, b)
    assert np.count_nonzero(b.parent_ < 0) == 3


# ------------------------------------------------------------------ inputs and memory
@pytest.mark.parametrize("scatter", [True, False])
def test_sparse_and_dense_inputs_give_identical_trees(monkeypatch, scatter):
    monkeypatch.setattr(cl, "_SCATTER_VS_GEMM", 0.0 if scatter else 1e30)
    rng = np.random.default_rng(6)
    parent = random_tree_parents(40, rng)
    X = sample_tree_data(parent, 800, rng, flip=0.2)
    ref = ChowLiuTree().fit(X)
    for inp in (sp.csr_matrix(X), sp.csc_matrix(X), sp.coo_matrix(X.astype(float)),
                X.astype(bool), X.astype(np.float32)):
        _assert_same_tree(ref, ChowLiuTree().fit(inp))
    assert undirected_edges(ref.parent_) == undirected_edges(parent)


def test_fit_memory_is_one_small_integer_matrix():
    V, n = 3000, 300
    X = sp.csr_matrix(_zipf_data(n, V, 8))
    ChowLiuTree().fit(X[:, :50])  # compile outside the measurement
    tracemalloc.start()
    tree = ChowLiuTree().fit(X)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert tree.n_edges_ == V - 1
    # uint16 counts are V^2 * 2 = 18 MB; one float64 V x V would be 72 MB on its own
    assert peak < 0.6 * V * V * 8, f"peak {peak / 1e6:.1f} MB"
