import itertools

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp

from fabplace.chow_liu import ChowLiuTree, mutual_information
from fabplace.exceptions import FormatError, NotFittedError
from naive import (
    log_joint_bruteforce,
    mutual_information_bruteforce,
    random_tree_parents,
    sample_tree_data,
    undirected_edges,
)


def _tree_data(V, n, seed, flip=0.1):
    rng = np.random.default_rng(seed)
    parent = random_tree_parents(V, rng)
    return parent, sample_tree_data(parent, n, rng, flip=flip)


def _all_states(V):
    return np.array(list(itertools.product([0, 1], repeat=V)), dtype=np.uint8)


# ------------------------------------------------------------------ mutual information
@pytest.mark.parametrize("seed", [0, 1])
def test_mutual_information_matches_bruteforce(seed):
    rng = np.random.default_rng(seed)
    X = (rng.random((300, 9)) < rng.uniform(0.05, 0.6, 9)).astype(np.uint8)
    X[:, 3] = X[:, 1] ^ (rng.random(300) < 0.05)  # a dependent pair
    X[:, 7] = 0  # a word never seen (0 ln 0 terms)
    X[:, 8] = 1  # a word always seen
    mi = mutual_information(X)
    ref = mutual_information_bruteforce(X)
    np.testing.assert_allclose(mi, ref, rtol=0, atol=1e-12)
    assert mi.dtype == np.float64 and mi.shape == (9, 9)
    np.testing.assert_array_equal(mi, mi.T)
    assert np.all(mi >= 0)
    np.testing.assert_array_equal(np.diag(mi), 0.0)
    assert mi[1, 3] == mi[1].max() > 0.05  # the dependent pair stands out
    np.testing.assert_array_equal(mi[7], 0.0)


def test_mutual_information_input_types_agree():
    rng = np.random.default_rng(3)
    X = (rng.random((200, 12)) < 0.3).astype(np.uint8)
    ref = mutual_information(X)
    np.testing.assert_allclose(mutual_information(X.astype(bool)), ref, atol=1e-15)
    np.testing.assert_allclose(mutual_information(X.astype(np.float32)), ref, atol=1e-15)
    np.testing.assert_allclose(mutual_information(sp.csr_matrix(X)), ref, atol=1e-15)
    np.testing.assert_allclose(mutual_information(sp.csc_matrix(X.astype(float))), ref, atol=1e-15)


def test_mutual_information_independent_is_near_zero_and_clipped():
    X = np.array(list(itertools.product([0, 1], repeat=4)) * 5, dtype=np.uint8)  # exactly independent
    mi = mutual_information(X)
    assert np.all(mi >= 0)
    assert mi.max() < 1e-15


# ------------------------------------------------------------------ structure
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("backend", ["networkx", "scipy"])
def test_recovers_generating_tree(seed, backend):
    V = 8 + seed  # 8..11 words
    parent, X = _tree_data(V, 5000, seed)
    tree = ChowLiuTree(mst_backend=backend).fit(X)
    assert undirected_edges(tree.parent_) == undirected_edges(parent)


def test_recovers_chain():
    rng = np.random.default_rng(7)
    V = 12
    parent = np.arange(V) - 1  # 0 <- 1 <- 2 ...
    X = sample_tree_data(parent, 5000, rng, flip=0.15)
    tree = ChowLiuTree().fit(X)
    assert undirected_edges(tree.parent_) == {(q - 1, q) for q in range(1, V)}


def test_spanning_tree_shape_and_order():
    parent, X = _tree_data(10, 2000, 5, flip=0.3)
    tree = ChowLiuTree().fit(X)
    assert tree.n_words_ == 10 and tree.n_samples_ == 2000
    assert np.count_nonzero(tree.parent_ < 0) == 1  # V - 1 edges
    assert tree.n_edges_ == 9
    G = tree.to_networkx()
    assert G.number_of_edges() == 9 and nx.is_arborescence(G)
    assert nx.is_connected(G.to_undirected())
    # BFS order: a permutation with every parent before its children
    assert sorted(tree.order_.tolist()) == list(range(10))
    pos = {q: k for k, q in enumerate(tree.order_.tolist())}
    assert all(pos[p] < pos[q] for q, p in enumerate(tree.parent_) if p >= 0)
    for u, v, data in G.edges(data=True):
        assert tree.parent_[v] == u
        assert data["p_given_parent_present"] == tree.p_given_parent_present_[v]
    assert G.nodes[3]["p"] == tree.p_[3]


def test_root_rule_and_edge_mi():
    parent, X = _tree_data(10, 3000, 11)
    tree = ChowLiuTree().fit(X)
    mi = mutual_information(X)
    child = np.flatnonzero(tree.parent_ >= 0)
    np.testing.assert_array_equal(tree.edge_mi_[child], mi[child, tree.parent_[child]])
    np.testing.assert_array_equal(tree.edge_mi_[tree.parent_ < 0], 0.0)
    # root = smaller endpoint of the highest-MI tree edge
    best = child[np.argmax(tree.edge_mi_[child])]
    root = int(np.flatnonzero(tree.parent_ < 0)[0])
    assert root == min(best, tree.parent_[best])


def test_smoothed_probabilities_match_counts():
    rng = np.random.default_rng(4)
    X = (rng.random((400, 6)) < 0.4).astype(np.uint8)
    X[:, 1] = X[:, 0] & (rng.random(400) < 0.8)
    for eps in (0.01, 0.05, 0.0):
        tree = ChowLiuTree(smoothing_eps=eps).fit(X)
        n = X.shape[0]
        np.testing.assert_allclose(tree.p_, (1 - 2 * eps) * X.mean(0) + eps, atol=1e-15)
        for q, pq in enumerate(tree.parent_):
            if pq < 0:
                assert tree.p_given_parent_present_[q] == tree.p_[q]
                assert tree.p_given_parent_absent_[q] == tree.p_[q]
                continue
            on = X[:, pq] == 1
            c1 = (1 - 2 * eps) * X[on, q].mean() + eps
            c0 = (1 - 2 * eps) * X[~on, q].mean() + eps
            assert tree.p_given_parent_present_[q] == pytest.approx(c1, abs=1e-14)
            assert tree.p_given_parent_absent_[q] == pytest.approx(c0, abs=1e-14)
        assert n == tree.n_samples_


def test_parent_state_never_seen_gives_eps():
    rng = np.random.default_rng(0)
    X = np.zeros((50, 2), dtype=np.uint8)
    X[:, 1] = rng.random(50) < 0.5  # word 0 never seen: MI 0, the only edge is (0, 1)
    tree = ChowLiuTree(smoothing_eps=0.02).fit(X)
    assert tree.parent_.tolist() == [-1, 0]  # root = smaller endpoint
    assert tree.p_given_parent_present_[1] == 0.02  # z_0 = 1 never occurs
    assert tree.p_[0] == 0.02


def test_info_threshold_gives_forest_with_roots_per_component():
    rng = np.random.default_rng(2)
    pa = np.array([-1, 0, 1, 2])
    A = sample_tree_data(pa, 4000, rng, flip=0.1)
    B = sample_tree_data(pa, 4000, rng, flip=0.2)
    X = np.hstack([B, A])  # two independent blocks: words 0-3 and 4-7
    mi = mutual_information(X)
    within = min(mi[q, q + 1] for q in (0, 1, 2, 4, 5, 6))
    across = mi[:4, 4:].max()
    assert across < within
    thr = (across + within) / 2
    for backend in ("networkx", "scipy"):
        tree = ChowLiuTree(info_threshold=thr, mst_backend=backend).fit(X)
        roots = np.flatnonzero(tree.parent_ < 0)
        assert len(roots) == 2
        assert undirected_edges(tree.parent_) == {(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (6, 7)}
        for block in (range(4), range(4, 8)):
            edges = [(mi[q, q + 1], q) for q in list(block)[:-1]]
            assert min(max(edges)[1], max(edges)[1] + 1) in roots
        # the component with the strongest edge comes first, then the other one, whole
        first = 0 if mi[:4, :4].max() > mi[4:, 4:].max() else 4
        assert tree.order_[0] in roots and first <= tree.order_[0] < first + 4
        assert set(tree.order_[:4].tolist()) == set(range(first, first + 4))
    # without the threshold it is one spanning tree
    assert np.count_nonzero(ChowLiuTree().fit(X).parent_ < 0) == 1


@pytest.mark.parametrize("seed", [0, 1])
def test_backends_agree_without_ties(seed):
    rng = np.random.default_rng(seed)
    parent = random_tree_parents(30, rng)
    X = sample_tree_data(parent, 3000, rng, flip=0.3)
    a = ChowLiuTree(mst_backend="networkx").fit(X)
    b = ChowLiuTree(mst_backend="scipy").fit(X)
    c = ChowLiuTree(mst_backend="auto").fit(X)
    np.testing.assert_array_equal(a.parent_, b.parent_)
    np.testing.assert_array_equal(a.order_, b.order_)
    np.testing.assert_array_equal(a.p_given_parent_absent_, b.p_given_parent_absent_)
    np.testing.assert_array_equal(a.parent_, c.parent_)


def test_sparse_and_dense_fit_agree():
    parent, X = _tree_data(12, 1000, 8, flip=0.25)
    a = ChowLiuTree().fit(X)
    b = ChowLiuTree().fit(sp.csr_matrix(X))
    for name in ("parent_", "p_", "p_given_parent_present_", "p_given_parent_absent_", "edge_mi_"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-15)


# ------------------------------------------------------------------ the joint
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_sums_to_one_without_smoothing(seed):
    V = 8 + seed
    parent, X = _tree_data(V, 500, seed, flip=0.3)
    tree = ChowLiuTree(smoothing_eps=0.0).fit(X)
    states = _all_states(V)
    lj = tree.log_joint(states)
    assert np.exp(lj).sum() == pytest.approx(1.0, abs=1e-12)
    ref = [log_joint_bruteforce(z, tree.parent_, tree.p_, tree.p_given_parent_present_,
                                tree.p_given_parent_absent_) for z in states]
    np.testing.assert_allclose(lj, ref, atol=1e-12)
    # the smoothed tree is also a distribution (each factor is a proper conditional)
    smoothed = ChowLiuTree().fit(X)
    assert np.exp(smoothed.log_joint(states)).sum() == pytest.approx(1.0, abs=1e-12)


def _reroot(tree, root, X):
    """Same undirected tree, oriented from ``root``, conditionals re-estimated without smoothing."""
    V = tree.n_words_
    G = nx.Graph(list(undirected_edges(tree.parent_)))
    G.add_nodes_from(range(V))
    parent = np.full(V, -1)
    for u, v in nx.bfs_edges(G, root):
        parent[v] = u
    X = X.astype(bool)
    p = X.mean(0)
    c1, c0 = p.copy(), p.copy()
    for q in np.flatnonzero(parent >= 0):
        on = X[:, parent[q]]
        c1[q] = X[on, q].mean() if on.any() else 0.0
        c0[q] = X[~on, q].mean() if (~on).any() else 0.0
    return ChowLiuTree.from_arrays(parent, p, c1, c0)


def test_joint_is_root_invariant_without_smoothing():
    parent, X = _tree_data(9, 800, 21, flip=0.3)
    tree = ChowLiuTree(smoothing_eps=0.0).fit(X)
    states = _all_states(9)
    ref = tree.log_joint(states)
    spread_smoothed = 0.0
    smoothed = ChowLiuTree().fit(X)
    for r in range(9):
        np.testing.assert_allclose(_reroot(tree, r, X).log_joint(states), ref, atol=1e-10)
        # the same re-rooting of the smoothed tree, smoothed again, changes the joint
        alt = _reroot(smoothed, r, X)
        for name in ("p_", "p_given_parent_present_", "p_given_parent_absent_"):
            setattr(alt, name, 0.98 * getattr(alt, name) + 0.01)
        spread_smoothed = max(spread_smoothed,
                              np.abs(alt.log_joint(X) - smoothed.log_joint(X)).max())
    assert spread_smoothed > 1e-6  # why the root rule must be fixed


# ------------------------------------------------------------------ conversion and IO
def test_openfabmap_round_trip():
    parent, X = _tree_data(10, 500, 3, flip=0.3)
    tree = ChowLiuTree().fit(X)
    arr = tree.to_openfabmap()
    assert arr.shape == (4, 10) and arr.dtype == np.float64
    root = int(np.flatnonzero(tree.parent_ < 0)[0])
    assert arr[0, root] == root
    back = ChowLiuTree.from_openfabmap(arr)
    np.testing.assert_array_equal(back.parent_, tree.parent_)
    np.testing.assert_array_equal(back.to_openfabmap(), arr)
    pos = {q: k for k, q in enumerate(back.order_.tolist())}
    assert all(pos[p] < pos[q] for q, p in enumerate(back.parent_) if p >= 0)
    assert np.isnan(back.edge_mi_[back.parent_ >= 0]).all() and back.n_samples_ == 0


def test_save_load_bit_exact(tmp_path):
    parent, X = _tree_data(11, 600, 9, flip=0.3)
    tree = ChowLiuTree(smoothing_eps=0.02, info_threshold=0.001, mst_backend="scipy").fit(X)
    path = tree.save(tmp_path / "tree")
    assert path.suffix == ".npz"
    back = ChowLiuTree.load(path)
    for name in ("parent_", "p_", "p_given_parent_present_", "p_given_parent_absent_",
                 "order_", "edge_mi_"):
        a, b = getattr(tree, name), getattr(back, name)
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert back.n_samples_ == 600 and back.n_words_ == 11
    assert back.get_params() == tree.get_params()
    np.testing.assert_array_equal(back.log_joint(X), tree.log_joint(X))


def test_load_rejects_other_files(tmp_path):
    from fabplace.io import save_npz

    other = save_npz(tmp_path / "x.npz", "vocabulary", {"a": np.zeros(3)}, format_version=1)
    with pytest.raises(FormatError, match="expected a 'chow_liu_tree'"):
        ChowLiuTree.load(other)
    bad = save_npz(tmp_path / "y.npz", "chow_liu_tree",
                   {"parent": np.array([1, 0]), "p": np.zeros(2), "p_given_parent_present": np.zeros(2),
                    "p_given_parent_absent": np.zeros(2), "order": np.zeros(2), "edge_mi": np.zeros(2)},
                   format_version=1)
    with pytest.raises(FormatError, match="cycle"):
        ChowLiuTree.load(bad)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize("X, exc, match", [
    (np.array([[0, 2], [1, 0]]), ValueError, "binary"),
    (np.array([[0.0, np.nan], [1.0, 0.0]]), ValueError, "NaN"),
    (np.array([[0.5, 1.0], [1.0, 0.0]]), ValueError, "binary"),
    (np.array([[0, 1, 1]]), ValueError, "at least 2 observations"),
    (np.array([[0], [1], [1]]), ValueError, "at least 2 words"),
    (np.zeros((3,)), ValueError, "shape"),
    (np.array([["a", "b"], ["c", "d"]]), TypeError, "dtype"),
    (sp.csr_matrix(np.array([[0, 3], [1, 0]])), ValueError, "binary"),
])
def test_fit_rejects_bad_input(X, exc, match):
    with pytest.raises(exc, match=match):
        ChowLiuTree().fit(X)


@pytest.mark.parametrize("params", [{"smoothing_eps": 0.5}, {"smoothing_eps": -0.1},
                                    {"info_threshold": -1.0}, {"info_threshold": np.nan},
                                    {"mst_backend": "prim"}])
def test_fit_rejects_bad_params(params):
    X = np.array([[0, 1], [1, 1], [0, 0]])
    with pytest.raises(ValueError):
        ChowLiuTree(**params).fit(X)


def test_not_fitted():
    tree = ChowLiuTree()
    for call in (tree.to_openfabmap, tree.to_networkx, lambda: tree.log_joint(np.zeros((1, 2))),
                 lambda: tree.save("/tmp/never")):
        with pytest.raises(NotFittedError, match="not fitted"):
            call()


def test_from_arrays_and_openfabmap_validation():
    ok = dict(p=[0.5, 0.5, 0.5], p_given_parent_present=[0.5, 0.9, 0.1],
              p_given_parent_absent=[0.5, 0.2, 0.3])
    tree = ChowLiuTree.from_arrays([-1, 0, 1], **ok)
    assert tree.order_.tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="cycle"):
        ChowLiuTree.from_arrays([2, 0, 1], **ok)
    with pytest.raises(ValueError, match="own parent"):
        ChowLiuTree.from_arrays([0, 0, 1], **ok)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ChowLiuTree.from_arrays([-1, 0, 1], **{**ok, "p": [0.5, 1.5, 0.5]})
    with pytest.raises(ValueError, match="shape"):
        ChowLiuTree.from_arrays([-1, 0, 1], **{**ok, "p": [0.5, 0.5]})
    with pytest.raises(ValueError, match="range"):
        ChowLiuTree.from_arrays([-1, 0, 3], **ok)
    arr = tree.to_openfabmap()
    with pytest.raises(ValueError, match=r"\(4, V\)"):
        ChowLiuTree.from_openfabmap(arr[:3])
    bad = arr.copy()
    bad[2, 1] = -0.1
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ChowLiuTree.from_openfabmap(bad)
    bad = arr.copy()
    bad[0] = [1, 2, 0]
    with pytest.raises(ValueError, match="cycle"):
        ChowLiuTree.from_openfabmap(bad)
    bad = arr.copy()
    bad[0, 1] = 0.5
    with pytest.raises(ValueError, match="integer"):
        ChowLiuTree.from_openfabmap(bad)


def test_log_joint_checks_width():
    tree = ChowLiuTree.from_arrays([-1, 0], [0.5, 0.5], [0.5, 0.9], [0.5, 0.1])
    with pytest.raises(ValueError, match="3 columns but the tree has 2 words"):
        tree.log_joint(np.zeros((1, 3), dtype=np.uint8))
    assert tree.log_joint(np.zeros((0, 2), dtype=np.uint8)).shape == (0,)
