import numpy as np
import pytest

from fabplace.chow_liu import ChowLiuTree
from fabplace.compact import CompactMap, build_compact_map
from fabplace.descriptors.distances import pairwise_distances
from fabplace.fabmap import FabMap
from fabplace.evaluation.localization_metrics import (
    cluster_hit_rate,
    estimate_positions,
    localization_error,
    nearest_position_index,
    place_accuracy,
)
from fabplace.hierarchical import (
    EnvironmentLocalizer,
    HierarchicalFabMap,
    HierarchicalLocalizer,
    brute_force_localize,
    build_cluster_fabmap,
    select_environment,
)
from fabplace.posterior import log_posterior

METRICS = ["euclidean", "cosine", "correlation"]


def data(n=40, d=6, n_q=25, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.normal(size=(n_q, d)), rng


def blobs(n_blobs=4, per=8, d=5, spread=0.05, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 10.0, size=(n_blobs, d))
    X = np.vstack([c + rng.normal(0.0, spread, (per, d)) for c in centres])
    labels = np.repeat(np.arange(n_blobs), per)
    return X, labels, centres


# ------------------------------------------------------------------ equivalence with brute force
@pytest.mark.parametrize("metric", METRICS)
def test_singleton_clusters_equal_brute_force(metric):
    X, Q, rng = data(seed=1)
    labels = rng.permutation(X.shape[0]) * 3 + 2  # singletons, non-contiguous, shuffled
    cm = CompactMap.from_labels(X, labels, metric=metric)
    r = HierarchicalLocalizer(cm).localize(Q)
    ref = brute_force_localize(Q, X, metric)
    np.testing.assert_array_equal(r.map_index, ref.map_index)
    np.testing.assert_allclose(r.distance, ref.distance, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(r.n_distance_evaluations, np.full(len(Q), X.shape[0]))
    np.testing.assert_array_equal(ref.n_distance_evaluations, np.full(len(Q), X.shape[0]))
    np.testing.assert_array_equal(r.cluster, cm.labels[ref.map_index])


@pytest.mark.parametrize("metric", METRICS)
def test_one_cluster_is_brute_force(metric):
    X, Q, _ = data(seed=2)
    cm = CompactMap.from_labels(X, np.full(X.shape[0], 5), metric=metric)
    r = HierarchicalLocalizer(cm, top_k=3).localize(Q)
    ref = brute_force_localize(Q, X, metric)
    np.testing.assert_array_equal(r.cluster, 0)
    np.testing.assert_array_equal(r.clusters, np.zeros((len(Q), 1)))
    np.testing.assert_array_equal(r.map_index, ref.map_index)
    np.testing.assert_allclose(r.distance, ref.distance, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(r.n_distance_evaluations, 1 + X.shape[0])


@pytest.mark.parametrize("metric", METRICS)
def test_top_k_all_clusters_equals_brute_force(metric):
    X, Q, rng = data(seed=3)
    labels = rng.integers(0, 7, X.shape[0])
    cm = CompactMap.from_labels(X, labels, metric=metric)
    ref = brute_force_localize(Q, X, metric)
    for k in (cm.n_clusters, cm.n_clusters + 5):  # larger top_k is clipped
        r = HierarchicalLocalizer(cm, top_k=k).localize(Q)
        np.testing.assert_array_equal(r.map_index, ref.map_index)
        np.testing.assert_allclose(r.distance, ref.distance, rtol=1e-12, atol=1e-14)
        assert r.clusters.shape == (len(Q), cm.n_clusters)


@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_fine_step_is_nearest_member_of_chosen_clusters(metric, top_k):
    X, Q, rng = data(n=50, seed=4)
    labels = rng.integers(0, 6, X.shape[0])
    labels[:3] = 9  # one small cluster, one label gap
    cm = CompactMap.from_labels(X, labels, metric=metric)
    r = HierarchicalLocalizer(cm, top_k=top_k).localize(Q)
    D_rep = pairwise_distances(Q, cm.representatives, metric)
    for i in range(len(Q)):
        chosen = np.argsort(D_rep[i], kind="stable")[:top_k]
        np.testing.assert_array_equal(r.clusters[i], chosen)
        np.testing.assert_allclose(r.cluster_distance[i], D_rep[i, chosen])
        cand = np.sort(np.concatenate([cm.members(a) for a in chosen]))
        d = pairwise_distances(Q[i:i + 1], X[cand], metric)[0]
        assert r.map_index[i] == cand[np.argmin(d)]
        assert r.distance[i] == pytest.approx(d.min(), rel=1e-12, abs=1e-14)
        assert r.cluster[i] in chosen
        sizes = cm.cluster_sizes[chosen]
        assert r.n_distance_evaluations[i] == cm.n_clusters + sizes[sizes > 1].sum()


def test_distance_evaluation_counts_hand_example():
    # clusters of sizes 1, 3, 5 far apart; a query next to the size-3 cluster
    X = np.vstack([np.zeros((1, 2)), np.full((3, 2), 10.0) + np.arange(3)[:, None] * 0.1,
                   np.full((5, 2), -10.0) + np.arange(5)[:, None] * 0.1])
    labels = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
    cm = CompactMap.from_labels(X, labels)
    q = np.array([[10.05, 10.05]])
    r1 = HierarchicalLocalizer(cm, top_k=1).localize(q)
    assert r1.n_distance_evaluations[0] == 3 + 3
    r2 = HierarchicalLocalizer(cm, top_k=2).localize(q)  # + the singleton: its rep is itself
    assert r2.n_distance_evaluations[0] == 3 + 3
    r3 = HierarchicalLocalizer(cm, top_k=3).localize(q)
    assert r3.n_distance_evaluations[0] == 3 + 3 + 5
    for r in (r1, r2, r3):
        assert r.map_index[0] in (1, 2)
        assert r.cluster[0] == 1


@pytest.mark.parametrize("metric", METRICS)
def test_query_equal_to_map_image(metric):
    X, labels, _ = blobs(seed=5)
    pos = np.random.default_rng(0).uniform(0, 20, (X.shape[0], 2))
    cm = CompactMap.from_labels(X, labels, positions=pos, metric=metric)
    idx = np.array([0, 9, 17, 31])
    r = HierarchicalLocalizer(cm).localize(X[idx])
    np.testing.assert_array_equal(r.map_index, idx)
    np.testing.assert_allclose(r.distance, 0.0, atol=1e-12)
    err = localization_error(estimate_positions(r, cm), pos[idx])
    np.testing.assert_array_equal(err, 0.0)


def test_downsample_localises_against_kept_images_only():
    X, Q, _ = data(n=37, seed=6)
    cm = build_compact_map(X, 6, method="downsample")
    kept = np.arange(6) * (37 // 6)
    r = HierarchicalLocalizer(cm).localize(Q)
    ref = brute_force_localize(Q, X[kept])
    np.testing.assert_array_equal(r.map_index, kept[ref.map_index])
    np.testing.assert_allclose(r.distance, ref.distance, rtol=1e-12)
    np.testing.assert_array_equal(r.n_distance_evaluations, 6)
    assert np.all(np.isin(r.map_index, kept))


def test_ties_go_to_smaller_index():
    X = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    q = np.array([[1.0, 0.0]])
    assert brute_force_localize(q, X).map_index[0] == 0
    cm = CompactMap.from_labels(X, [1, 0, 0, 1])  # image 0 in cluster 1, image 2 in cluster 0
    r = HierarchicalLocalizer(cm, top_k=2).localize(q)
    assert r.map_index[0] == 0
    single = CompactMap.from_labels(X, [3, 2, 1, 0])
    assert HierarchicalLocalizer(single).localize(q).map_index[0] == 0


def test_empty_queries_give_empty_results():
    X, _, _ = data()
    cm = CompactMap.from_labels(X, np.arange(X.shape[0]) % 4)
    r = HierarchicalLocalizer(cm, top_k=2).localize(np.zeros((0, X.shape[1])))
    assert len(r) == 0 and r.clusters.shape == (0, 2)
    assert len(brute_force_localize(np.zeros((0, X.shape[1])), X)) == 0


def test_invalid_queries_and_parameters():
    X, Q, _ = data()
    cm = CompactMap.from_labels(X, np.arange(X.shape[0]) % 4)
    loc = HierarchicalLocalizer(cm)
    bad = Q.copy()
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        loc.localize(bad)
    with pytest.raises(ValueError, match="D = 6"):
        loc.localize(Q[:, :4])
    with pytest.raises(ValueError, match="2-D"):
        loc.localize(Q[0])
    for k in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="top_k"):
            HierarchicalLocalizer(cm, top_k=k)
    with pytest.raises(TypeError, match="CompactMap"):
        HierarchicalLocalizer(X)
    with pytest.raises(ValueError, match="metric"):
        brute_force_localize(Q, X, "hamming")


# ------------------------------------------------------------------ metrics
def test_localization_error_and_nearest_position():
    err = localization_error([[3.0, 4.0], [1.0, 1.0]], [[0.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(err, [5.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        localization_error([[0.0, 0.0]], [[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="NaN"):
        localization_error([[np.nan, 0.0]], [[0.0, 0.0]])
    idx = nearest_position_index([[0.1, 0.0], [5.0, 5.2]], [[0.0, 0.0], [5.0, 5.0], [9.0, 9.0]])
    np.testing.assert_array_equal(idx, [0, 1])


def test_cluster_hit_rate_hand_example():
    X = np.array([[0.0], [0.1], [5.0], [5.1], [9.0]])
    cm = CompactMap.from_labels(X, [0, 0, 1, 1, -1])
    r = HierarchicalLocalizer(cm).localize(np.array([[0.05], [5.05], [0.2]]))
    np.testing.assert_array_equal(r.clusters[:, 0], [0, 1, 0])
    # true images: 1 (cluster 0, hit), 0 (cluster 0, miss), 4 (no cluster, miss)
    assert cluster_hit_rate(r, cm, [1, 0, 4]) == pytest.approx(1 / 3)
    r2 = HierarchicalLocalizer(cm, top_k=2).localize(np.array([[0.05], [5.05], [0.2]]))
    assert cluster_hit_rate(r2, cm, [1, 0, 4]) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="shape"):
        cluster_hit_rate(r, cm, [0, 1])
    with pytest.raises(ValueError, match="hierarchical"):
        cluster_hit_rate(brute_force_localize(X[:2], X), cm, [0, 1])


def test_estimate_positions_cluster_level():
    X = np.array([[0.0], [0.1], [5.0], [5.1]])
    pos = np.array([[0.0, 0.0], [2.0, 0.0], [10.0, 10.0], [12.0, 10.0]])
    cm = CompactMap.from_labels(X, [0, 0, 1, 1], positions=pos)
    r = HierarchicalLocalizer(cm).localize(np.array([[5.09]]))
    np.testing.assert_allclose(estimate_positions(r, cm), [[12.0, 10.0]])
    np.testing.assert_allclose(estimate_positions(r, cm, level="cluster"), [[11.0, 10.0]])


def test_place_accuracy():
    gt = np.array([[1, 0, 0], [0, 1, 1], [0, 0, 0], [0, 0, 1]], dtype=bool)
    assert place_accuracy(np.array([0, 2, 1, 0]), gt) == pytest.approx(2 / 3)
    assert place_accuracy(np.array([-1, 1, 1, 2]), gt) == pytest.approx(2 / 3)


# ------------------------------------------------------------------ environments
def two_environments(seed=7):
    rng = np.random.default_rng(seed)
    maps, queries = [], []
    for e, offset in enumerate((0.0, 50.0)):
        X = offset + rng.normal(size=(30, 5))
        maps.append(CompactMap.from_labels(X, rng.integers(0, 5, 30) + 10 * e))
        queries.append(X[rng.choice(30, 6, replace=False)] + rng.normal(0, 0.1, (6, 5)))
    return maps, queries


def test_select_environment_picks_right_map():
    maps, queries = two_environments()
    Q = np.vstack(queries)
    env, dist = select_environment(Q, maps)
    np.testing.assert_array_equal(env, np.repeat([0, 1], 6))
    for e, m in enumerate(maps):
        d = pairwise_distances(Q[env == e], m.representatives).min(axis=1)
        np.testing.assert_allclose(dist[env == e], d)


def test_environment_localizer_matches_single_map_localizer():
    maps, queries = two_environments()
    Q = np.vstack(queries)
    res = EnvironmentLocalizer(maps, top_k=2).localize(Q)
    np.testing.assert_array_equal(res.environment, np.repeat([0, 1], 6))
    total = sum(m.n_clusters for m in maps)
    for e, m in enumerate(maps):
        sel = res.environment == e
        ref = HierarchicalLocalizer(m, top_k=2).localize(Q[sel])
        np.testing.assert_array_equal(res.result.map_index[sel], ref.map_index)
        np.testing.assert_array_equal(res.result.clusters[sel], ref.clusters)
        np.testing.assert_array_equal(res.result.n_distance_evaluations[sel],
                                      ref.n_distance_evaluations - m.n_clusters + total)


def test_environment_input_errors():
    maps, queries = two_environments()
    with pytest.raises(ValueError, match="empty"):
        select_environment(queries[0], [])
    other = CompactMap.from_labels(np.zeros((3, 4)) + np.arange(3)[:, None], [0, 1, 2])
    with pytest.raises(ValueError, match="descriptor lengths"):
        select_environment(queries[0], [maps[0], other])
    cos = CompactMap.from_labels(maps[1].descriptors, maps[1].labels, metric="cosine")
    with pytest.raises(ValueError, match="metrics"):
        EnvironmentLocalizer([maps[0], cos])
    with pytest.raises(TypeError):
        select_environment(queries[0], [maps[0], "map"])


# ------------------------------------------------------------------ FAB-MAP coupling
V = 14


@pytest.fixture(scope="module")
def tree():
    rng = np.random.default_rng(11)
    base = rng.random((300, 1)) < 0.5
    X = (rng.random((300, V)) < np.where(base, 0.6, 0.15)).astype(np.uint8)
    return ChowLiuTree().fit(X)


def binary(n, seed, density=0.3):
    return (np.random.default_rng(seed).random((n, V)) < density).astype(np.uint8)


def test_cluster_place_equals_manual_add_and_update(tree):
    Z = binary(12, 1)
    labels = np.array([4, 4, 1, 4, 9, 1, 9, 9, 4, 1, 30, 4])
    cf = build_cluster_fabmap(tree, Z, labels, p_obs_given_absent=0.01)
    manual = FabMap(tree, p_obs_given_absent=0.01)
    for a, value in enumerate(np.unique(labels)):
        members = np.flatnonzero(labels == value)
        manual.add(Z[members[0]], frame_ids=[members[0]])
        for m in members[1:]:
            manual.update_place(a, Z[m], frame_id=m)
    np.testing.assert_array_equal(cf.location_models_, manual.location_models_)
    assert cf.place_frames_ == manual.place_frames_
    assert cf.place_frames_[0] == [2, 5, 9]
    assert cf.p_obs_given_absent == 0.01


@pytest.mark.parametrize("model", ["chow_liu", "naive_bayes"])
def test_singleton_hierarchical_fabmap_equals_flat(tree, model):
    Z, Zq = binary(16, 2), binary(9, 3)
    labels = np.random.default_rng(4).permutation(16) * 2
    flat = FabMap(tree, model=model)
    flat.add(Z)
    ref = flat.compare(Zq)
    cf = build_cluster_fabmap(tree, Z, labels, model=model)
    for members in (Z, flat):  # observations, or a ready member map
        full = HierarchicalFabMap(cf, members, labels, top_k=16).compare_hierarchical(Zq)
        np.testing.assert_allclose(full.log_likelihood, ref, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(full.n_place_evaluations, 16)
        top1 = HierarchicalFabMap(cf, members, labels).compare_hierarchical(Zq)
        np.testing.assert_array_equal(top1.place, np.argmax(ref[:, 1:], axis=1))
        np.testing.assert_allclose(top1.place_log_likelihood, ref[:, 1:].max(axis=1), atol=1e-10)
        np.testing.assert_array_equal(top1.n_place_evaluations, 16)
        assert np.sum(np.isfinite(top1.log_likelihood[:, 1:]), axis=1).tolist() == [1] * 9
        np.testing.assert_allclose(top1.log_likelihood[:, 0], ref[:, 0], atol=1e-10)


@pytest.mark.parametrize("top_k", [1, 2, 4])
def test_hierarchical_fabmap_fine_step_is_exact_on_members(tree, top_k):
    Z, Zq = binary(20, 5), binary(7, 6)
    labels = np.random.default_rng(7).integers(0, 5, 20) * 10
    labels[0] = 77  # a singleton
    flat = FabMap(tree)
    flat.add(Z)
    ref = flat.compare(Zq)
    cf = build_cluster_fabmap(tree, Z, labels)
    h = HierarchicalFabMap(cf, Z, labels, top_k=top_k)
    r = h.compare_hierarchical(Zq)
    coarse = cf.compare(Zq)[:, 1:]
    sizes = np.bincount(h.labels[h.labels >= 0])
    for i in range(len(Zq)):
        chosen = np.argsort(-coarse[i], kind="stable")[:top_k]
        np.testing.assert_array_equal(r.clusters[i], chosen)
        members = np.flatnonzero(np.isin(h.labels, chosen))
        finite = np.flatnonzero(np.isfinite(r.log_likelihood[i, 1:]))
        np.testing.assert_array_equal(finite, members)
        np.testing.assert_allclose(r.log_likelihood[i, 1 + members], ref[i, 1 + members],
                                   atol=1e-10)
        assert r.place[i] == members[np.argmax(ref[i, 1 + members])]
        assert r.cluster[i] == h.labels[r.place[i]]
        s = sizes[chosen]
        assert r.n_place_evaluations[i] == h.n_clusters + s[s > 1].sum()
    # the score matrix is a valid input of the posterior / evaluation code
    lp = log_posterior(r.log_likelihood)
    np.testing.assert_allclose(np.exp(lp).sum(axis=1), 1.0)
    assert np.all((r.probability > 0) & (r.probability <= 1))


def test_score_matrix_feeds_traverse_metrics(tree):
    from fabplace.evaluation import protocol
    Z = binary(12, 8)
    labels = np.arange(12) // 3
    h = HierarchicalFabMap(build_cluster_fabmap(tree, Z, labels), Z, labels, top_k=2)
    r = h.compare_hierarchical(Z)  # queries = map images: the true match is j = i
    gt = np.eye(12, dtype=bool)
    out = protocol.traverse_metrics(r.log_likelihood, gt, smoothing=0.99, threshold=0.5)
    assert out["accuracy"] == pytest.approx(place_accuracy(r.place, gt))


def test_localize_one_query_consistent_with_batch(tree):
    Z, Zq = binary(15, 9), binary(3, 10)
    labels = np.arange(15) % 4
    h = HierarchicalFabMap(build_cluster_fabmap(tree, Z, labels), Z, labels, top_k=2)
    batch = h.compare_hierarchical(Zq)
    for i in range(3):
        m = h.localize(Zq[i])
        assert m.place == batch.place[i] == m.match.best_place
        assert m.probability == pytest.approx(batch.probability[i])
        assert m.probability == pytest.approx(m.match.best_probability)
        assert m.match.posterior.sum() == pytest.approx(1.0)
        not_eval = ~np.isfinite(m.match.log_likelihood[1:])
        np.testing.assert_array_equal(m.match.posterior[1:][not_eval], 0.0)
        np.testing.assert_array_equal(m.clusters, batch.clusters[i])
    empty = h.compare_hierarchical(np.zeros((0, V), dtype=np.uint8))
    assert len(empty) == 0 and empty.log_likelihood.shape == (0, 16)


def test_hierarchical_fabmap_input_errors(tree):
    Z = binary(10, 12)
    labels = np.arange(10) % 3
    cf = build_cluster_fabmap(tree, Z, labels)
    other = FabMap(tree, p_obs_given_exists=0.5)
    other.add(Z)
    with pytest.raises(ValueError, match="observation models"):
        HierarchicalFabMap(cf, other, labels)
    with pytest.raises(ValueError, match="3 places"):
        HierarchicalFabMap(cf, Z, np.arange(10) % 4)
    with pytest.raises(ValueError, match="10 map images"):
        HierarchicalFabMap(cf, Z, labels[:9])
    with pytest.raises(TypeError, match="FabMap"):
        HierarchicalFabMap(Z, Z, labels)
    with pytest.raises(ValueError, match="top_k"):
        HierarchicalFabMap(cf, Z, labels, top_k=0)
    h = HierarchicalFabMap(cf, Z, labels)
    with pytest.raises(ValueError):
        h.compare_hierarchical(binary(2, 1)[:, :5])
    with pytest.raises(ValueError):
        h.localize(binary(2, 1))
    with pytest.raises(ValueError):
        build_cluster_fabmap(tree, Z * 2, labels)
    with pytest.raises(ValueError, match="labels"):
        build_cluster_fabmap(tree, Z, labels[:-1])


def test_place_accuracy_equals_the_evaluation_metric():
    from fabplace.evaluation.metrics import top1_accuracy
    from fabplace.evaluation.localization_metrics import place_accuracy as acc

    rng = np.random.default_rng(5)
    gt = rng.random((40, 30)) < 0.1
    gt[:5] = False  # queries without a true match are left out
    idx = rng.integers(-1, 30, 40)
    assert acc(idx, gt) == top1_accuracy(idx, gt)
    with pytest.raises(ValueError):
        acc(np.array([0, 31]), np.ones((2, 30), bool))


@pytest.mark.parametrize("method", ["spectral", "downsample"])
def test_cluster_hit_rate_against_brute_force(method):
    """One true image per query: hit when its cluster (never 'no cluster') was searched."""
    rng = np.random.default_rng(1)
    X, Q = rng.normal(size=(40, 5)), rng.normal(size=(15, 5))
    cm = build_compact_map(X, 8, method=method, random_state=0)
    r = HierarchicalLocalizer(cm, top_k=2).localize(Q)
    for t in (rng.integers(0, 40, 15), r.map_index):  # random truths, and the chosen images (always hit)
        lab = cm.labels[t]
        expected = np.mean([lab[i] >= 0 and lab[i] in r.clusters[i] for i in range(15)])
        assert cluster_hit_rate(r, cm, t) == pytest.approx(expected)
    assert cluster_hit_rate(r, cm, r.map_index) == pytest.approx(1.0)
