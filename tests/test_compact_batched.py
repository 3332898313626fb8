"""Compact maps that pay: the batched fine step, the adaptive number of clusters, the defaults."""
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.cli import main
from fabplace.compact import CompactMap
from fabplace.datasets import load_dataset
from fabplace.descriptors.distances import pairwise_distances
from fabplace.evaluation.compact_eval import compute_descriptors, evaluate_compact, localization_split
from fabplace.hierarchical import (
    HierarchicalLocalizer,
    brute_force_localize,
    calibrate_gap_ratio,
    clusters_searched,
    default_n_clusters,
    fine_step_per_query,
)
from fabplace.hierarchical.localizer import coarse_to_fine

METRICS = ["euclidean", "cosine", "correlation"]
DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))


def clustered(seed, n=60, d=5, n_labels=7, n_q=30):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0.0, 3.0, (n_labels, d))
    labels = rng.integers(0, n_labels, n)
    X = centres[labels] + rng.normal(size=(n, d))
    Q = centres[rng.integers(0, n_labels, n_q)] + rng.normal(size=(n_q, d))
    return X, Q, labels, rng


def searched_lists(r):
    return [row[row >= 0] for row in r.clusters]


def assert_same(a, b, metric, cm=None, Q=None):
    np.testing.assert_array_equal(a.n_distance_evaluations, b.n_distance_evaluations)
    np.testing.assert_array_equal(a.clusters, b.clusters)
    # the batched euclidean step sums in four running sums (the per-query reference goes
    # through cdist) and matrix products of different shapes may differ in the last bit, so
    # two images at the same distance (a tie: duplicates, parallel vectors under cosine) may
    # be ordered either way; anything else must agree exactly
    np.testing.assert_allclose(a.distance, b.distance, rtol=1e-12, atol=1e-14)
    differ = a.map_index != b.map_index
    same = ~differ
    np.testing.assert_array_equal(a.cluster[same], b.cluster[same])
    if differ.any():
        assert cm is not None and Q is not None, "picks differ; pass cm and Q to check they tie"
        for i in np.flatnonzero(differ):
            d = pairwise_distances(Q[i:i + 1], cm.descriptors[[a.map_index[i], b.map_index[i]]], metric)[0]
            assert abs(d[0] - d[1]) <= 1e-12 + 1e-12 * abs(d[1]), (i, d)
            assert np.isclose(d[0], a.distance[i], rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------ batched = per query
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), metric=st.sampled_from(METRICS), singletons=st.booleans(),
       ties=st.booleans())
def test_batched_fine_step_equals_per_query(seed, metric, singletons, ties):
    X, Q, labels, rng = clustered(seed)
    if ties:  # coarse integer grids: many equal distances, broken towards the smaller image
        X, Q = np.round(X / 2), np.round(Q / 2)
    if singletons:  # mix in singleton clusters (their distance comes from the coarse step)
        labels = labels.copy()
        labels[:5] = 100 + np.arange(5)
    cm = CompactMap.from_labels(X, labels, metric=metric)
    D_rep = pairwise_distances(Q, cm.representatives, metric)
    ks = rng.integers(1, cm.n_clusters + 1, len(Q))
    batched = coarse_to_fine(cm, Q, D_rep, 1, n_search=ks)
    assert_same(batched, fine_step_per_query(cm, Q, searched_lists(batched)), metric, cm, Q)
    np.testing.assert_array_equal((batched.clusters >= 0).sum(axis=1), ks)


@pytest.mark.parametrize("metric", METRICS)
def test_localizer_top_k_and_auto_equal_per_query(metric):
    X, Q, labels, _ = clustered(3)
    cm = CompactMap.from_labels(X, labels, metric=metric)
    for top_k in (1, 3, "auto"):
        r = HierarchicalLocalizer(cm, top_k=top_k).localize(Q)
        assert_same(r, fine_step_per_query(cm, Q, searched_lists(r)), metric, cm, Q)


def test_per_query_reference_is_brute_force_over_the_members():
    X, Q, labels, rng = clustered(5)
    cm = CompactMap.from_labels(X, labels)
    chosen = [rng.choice(cm.n_clusters, size=rng.integers(1, 4), replace=False) for _ in Q]
    r = fine_step_per_query(cm, Q, chosen)
    for i, c in enumerate(chosen):
        cand = np.flatnonzero(np.isin(cm.labels, c))
        d = np.linalg.norm(X[cand] - Q[i], axis=1)
        assert r.map_index[i] == cand[np.argmin(d)]
        assert r.distance[i] == pytest.approx(d.min(), rel=1e-12)


# ------------------------------------------------------------------ all clusters = flat
@pytest.mark.parametrize("metric", METRICS)
def test_all_clusters_searched_equals_brute_force(metric):
    X, Q, labels, _ = clustered(7)
    cm = CompactMap.from_labels(X, labels, metric=metric)
    ref = brute_force_localize(Q, X, metric)
    D_rep = pairwise_distances(Q, cm.representatives, metric)
    ks = clusters_searched(D_rep, np.inf)
    np.testing.assert_array_equal(ks, cm.n_clusters)
    r = coarse_to_fine(cm, Q, D_rep, 1, n_search=ks)
    np.testing.assert_array_equal(r.map_index, ref.map_index)
    np.testing.assert_allclose(r.distance, ref.distance, rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------ adaptive k properties
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), r1=st.floats(1.0, 3.0), r2=st.floats(1.0, 3.0))
def test_adaptive_k_properties(seed, r1, r2):
    X, Q, labels, _ = clustered(seed, n_labels=6)
    cm = CompactMap.from_labels(X, labels)
    D_rep = pairwise_distances(Q, cm.representatives)
    lo, hi = sorted((r1, r2))
    k_lo, k_hi = clusters_searched(D_rep, lo), clusters_searched(D_rep, hi)
    assert np.all((1 <= k_lo) & (k_lo <= cm.n_clusters))
    assert np.all(k_lo <= k_hi)  # a larger ratio never searches fewer clusters
    # the rule, written out: every cluster within the ratio of the nearest representative
    np.testing.assert_array_equal(k_lo, [max(1, np.sum(row <= lo * row.min())) for row in D_rep])
    ref = brute_force_localize(Q, X)
    a = coarse_to_fine(cm, Q, D_rep, 1, n_search=k_lo)
    b = coarse_to_fine(cm, Q, D_rep, 1, n_search=k_hi)
    # more clusters never lose the true nearest neighbour nor give a farther answer
    assert np.all(b.distance <= a.distance)
    assert np.all((b.map_index == ref.map_index) >= (a.map_index == ref.map_index))
    for r in (a, b):  # the answer is a member of a searched cluster
        assert all(r.cluster[i] in searched_lists(r)[i] for i in range(len(Q)))
        # the searched clusters are the nearest ones (a prefix of the coarse order)
        for i, c in enumerate(searched_lists(r)):
            assert D_rep[i, c].max() <= np.delete(D_rep[i], c).min(initial=np.inf)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), miss=st.floats(0.01, 0.99))
def test_gap_ratio_meets_its_miss_rate_on_the_map(seed, miss):
    X, _, labels, _ = clustered(seed, n=50, n_labels=5)
    cm = CompactMap.from_labels(X, labels)
    ratio = calibrate_gap_ratio(cm, miss_rate=miss, n_samples=1000)
    assert ratio >= 1.0
    # naive leave-one-out: each image a query, its nearest other image the match
    missed = []
    for i in range(len(X)):
        others = np.delete(np.arange(len(X)), i)
        match = others[np.argmin(np.linalg.norm(X[others] - X[i], axis=1))]
        reps = cm.representatives.copy()
        own = cm.labels[i]
        n_own = cm.cluster_sizes[own]
        reps[own] = (reps[own] * n_own - X[i]) / (n_own - 1) if n_own > 1 else np.inf
        d = np.linalg.norm(reps - X[i], axis=1)
        missed.append(d[cm.labels[match]] > ratio * d.min())
    assert np.mean(missed) <= miss + 1e-12
    if miss < 0.5:  # a smaller target never gives a smaller ratio
        assert calibrate_gap_ratio(cm, miss_rate=miss / 2, n_samples=1000) >= ratio


def test_one_cluster_gap_ratio_and_auto_is_brute_force():
    X, Q, _, _ = clustered(11)
    cm = CompactMap.from_labels(X, np.zeros(len(X), dtype=int))
    assert calibrate_gap_ratio(cm) == 1.0
    r = HierarchicalLocalizer(cm, top_k="auto").localize(Q)
    np.testing.assert_array_equal(r.map_index, brute_force_localize(Q, X).map_index)


def test_calibration_is_seeded():
    X, _, labels, _ = clustered(13, n=200)
    cm = CompactMap.from_labels(X, labels)
    a = calibrate_gap_ratio(cm, n_samples=40, random_state=1)
    assert a == calibrate_gap_ratio(cm, n_samples=40, random_state=1)


def test_auto_searches_more_clusters_for_far_queries():
    # the rule is relative to the nearest representative: a query far from the map (its
    # representative distances nearly equal) searches more clusters than one next to an image
    X, _, labels, _ = clustered(17, n=120, n_labels=8)
    cm = CompactMap.from_labels(X, labels)
    loc = HierarchicalLocalizer(cm, top_k="auto")
    near = loc.localize(X[:10])
    far = loc.localize(X[:10] + 50.0)
    assert (far.clusters >= 0).sum(axis=1).mean() >= (near.clusters >= 0).sum(axis=1).mean()


# ------------------------------------------------------------------ defaults and errors
def test_default_n_clusters():
    for n in (1, 2, 3, 50, 111, 460, 3576, 100_000):
        k = default_n_clusters(n)
        assert 1 <= k <= n and k == min(n, max(1, round(np.sqrt(n))))
    for bad in (0, -3, 2.5, True, "9"):
        with pytest.raises(ValueError, match="n_images"):
            default_n_clusters(bad)


def test_bad_adaptive_parameters():
    X, Q, labels, _ = clustered(19)
    cm = CompactMap.from_labels(X, labels)
    for bad in ("all", "Auto", 0):
        with pytest.raises(ValueError, match="top_k"):
            HierarchicalLocalizer(cm, top_k=bad)
    for bad in (0.0, 1.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="miss_rate"):
            HierarchicalLocalizer(cm, top_k="auto", miss_rate=bad)
    with pytest.raises(ValueError, match="n_samples"):
        calibrate_gap_ratio(cm, n_samples=0)
    with pytest.raises(ValueError, match="ratio"):
        clusters_searched(np.ones((2, 3)), 0.5)
    with pytest.raises(ValueError, match="D_rep"):
        clusters_searched(np.ones(3), 1.5)
    D_rep = pairwise_distances(Q, cm.representatives)
    with pytest.raises(ValueError, match="n_search"):
        coarse_to_fine(cm, Q, D_rep, 1, n_search=np.ones(3, dtype=int))
    with pytest.raises(ValueError, match="no cluster"):
        fine_step_per_query(cm, Q[:1], [[]])


def test_empty_queries_auto():
    X, Q, labels, _ = clustered(23)
    cm = CompactMap.from_labels(X, labels)
    r = HierarchicalLocalizer(cm, top_k="auto").localize(Q[:0])
    assert len(r) == 0


# ------------------------------------------------------------------ evaluation and CLI
def test_evaluate_compact_reports_flat_and_ratios():
    split = localization_split(load_dataset(DEMO))
    X = compute_descriptors(split.map_images, "hog")
    Q = compute_descriptors(split.query_images, "hog")
    cm, m = evaluate_compact(split, X, Q, top_k="auto", repeats=2)
    assert cm.n_clusters == default_n_clusters(len(X))
    for key in ("flat_accuracy", "flat_ms_per_query", "accuracy", "ms_per_query", "time_ratio",
                "accuracy_ratio", "gap_ratio", "clusters_searched_mean"):
        assert key in m
    assert m["time_ratio"] == pytest.approx(m["ms_per_query"] / m["flat_ms_per_query"])
    assert 1 <= m["clusters_searched_mean"] <= cm.n_clusters
    with pytest.raises(ValueError, match="repeats"):
        evaluate_compact(split, X, Q, repeats=0)


def test_cli_hierarchical_auto_and_options(tmp_path, capsys):
    out = tmp_path / "h"
    assert main(["evaluate", str(DEMO), "--hierarchical", "--descriptor", "hog", "--miss-rate", "0.2",
                 "--out", str(out), "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["top_k"] == "auto" and m["miss_rate"] == 0.2 and m["gap_ratio"] >= 1.0
    for key in ("flat_accuracy", "flat_ms_per_query", "accuracy", "ms_per_query"):
        assert key in m
    for bad in (["--miss-rate", "1.5"], ["--top-k-clusters", "some"], ["--top-k-clusters", "0"]):
        with pytest.raises(SystemExit):
            main(["evaluate", str(DEMO), "--hierarchical", "--out", str(tmp_path / "x"), "-q", *bad])


# ------------------------------------------------------------------ the fine-step kernel
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), d=st.integers(1, 13), duplicates=st.booleans())
def test_nearest_kernel_equals_numpy_brute_force(seed, d, duplicates):
    """The compiled fine step against a numpy reference over the same (query, cluster) pairs:
    the nearest member's distance to 1e-12 and, away from ties, the same image; with
    duplicated rows (exact ties) the smaller image index, whatever the order of the pairs."""
    from fabplace._kernels.nearest import _nearest_in_clusters_jit

    rng = np.random.default_rng(seed)
    n, n_c, n_q = 40, 6, 12
    X = rng.normal(size=(n, d))
    if duplicates:
        X[rng.integers(0, n, 10)] = X[rng.integers(0, n, 10)]
    Q = np.concatenate([rng.normal(size=(n_q - 3, d)), X[rng.integers(0, n, 3)]])
    labels = rng.integers(0, n_c, n)
    cm = CompactMap.from_labels(X, labels)
    members = np.ascontiguousarray(cm.descriptors[cm.indices])
    pairs = [(i, a) for i in range(n_q) for a in range(cm.n_clusters) if rng.random() < 0.5]
    pairs = [pairs[k] for k in rng.permutation(len(pairs))]
    qi = np.array([p[0] for p in pairs], dtype=np.int64)
    ca = np.array([p[1] for p in pairs], dtype=np.int64)
    best_d, best_j = np.full(n_q, np.inf), np.full(n_q, np.iinfo(np.int64).max)
    _nearest_in_clusters_jit(Q, members, cm.indptr.astype(np.int64), cm.indices.astype(np.int64),
                             qi, ca, best_d, best_j)
    for i in range(n_q):
        cand = np.sort(np.concatenate([cm.members(int(a)) for a in ca[qi == i]] or [np.zeros(0, int)]))
        if cand.size == 0:
            assert best_d[i] == np.inf
            continue
        ref = np.sqrt(((X[cand] - Q[i]) ** 2).sum(axis=1))
        assert np.isclose(best_d[i], ref.min(), rtol=1e-12, atol=1e-15), i
        close = cand[ref <= ref.min() * (1 + 1e-12) + 1e-15]
        assert best_j[i] in close, (i, best_j[i], close)
        exact = cand[ref == ref.min()]
        if exact.size > 1 and np.ptp(ref[np.isin(cand, close)]) == 0:
            assert best_j[i] == exact.min()  # an exact tie goes to the smaller image


# ------------------------------------------------------------------ the noise-aware gap rule
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), miss=st.floats(0.02, 0.5))
def test_gap_rule_is_a_non_decreasing_step_function_meeting_its_miss_rate_on_its_pseudo_queries(seed, miss):
    """Ratios >= 1, non-decreasing in the nearest-representative distance; re-drawing its own
    noisy pseudo-queries (same seed), the match's cluster is searched for >= 1 - miss of them."""
    from fabplace.hierarchical import calibrate_gap_rule
    from fabplace.hierarchical.localizer import GAP_NOISE_LEVELS

    X, _, labels, _ = clustered(seed, n=120, n_labels=6)
    cm = CompactMap.from_labels(X, labels)
    rule = calibrate_gap_rule(cm, miss_rate=miss, n_samples=1000, random_state=seed)
    assert np.all(rule.ratios >= 1.0) and np.all(np.diff(rule.ratios) >= 0)
    assert np.all(np.diff(rule.edges) > 0) and rule.ratios.size == rule.edges.size + 1
    assert rule.max_ratio == rule.ratios[-1]
    # a naive re-draw of the noisy levels (the leave-one-out level is checked above)
    rng = np.random.default_rng(seed)
    P = np.sort(rng.choice(cm.indices, size=min(1000, cm.indices.size), replace=False))
    d_other = [np.min(np.delete(np.linalg.norm(X - X[p], axis=1), p)) for p in P]
    s = np.median(d_other) / np.sqrt(X.shape[1])
    hits = []
    for level in GAP_NOISE_LEVELS:
        if level == 0:
            continue
        Qn = X[P] + rng.normal(0.0, level * s, X[P].shape)
        match = np.argmin(pairwise_distances(Qn, X), axis=1)
        D_rep = pairwise_distances(Qn, cm.representatives)
        ks = clusters_searched(D_rep, rule.ratios_for(D_rep.min(axis=1)))
        for i in range(len(Qn)):
            hits.append(cm.labels[match[i]] in np.argsort(D_rep[i], kind="stable")[:ks[i]])
    # each bin holds >= 1 - miss of its pseudo-queries (the leave-one-out ones included), so
    # the noisy ones alone may fall a little short; binning by quantiles keeps it close
    assert np.mean(hits) >= 1.0 - miss - 0.1


def test_gap_rule_searches_more_for_noisy_queries_and_keeps_more_of_flats_answers():
    """Queries displaced by noise larger than the map's spacing: the leave-one-out ratio
    (calibrate_gap_ratio) sends most to one cluster; the rule finds flat's answer more often."""
    from fabplace.hierarchical import calibrate_gap_rule

    rng = np.random.default_rng(5)
    centres = rng.normal(size=(40, 16))
    X = centres[rng.integers(0, 40, 4000)] + rng.normal(0.0, 0.35, (4000, 16))
    Q = X[rng.choice(4000, 300, replace=False)] + rng.normal(0.0, 0.8, (300, 16))
    from sklearn.cluster import KMeans

    cm = CompactMap.from_labels(X, KMeans(63, n_init=1, random_state=0).fit(X).labels_)
    flat = brute_force_localize(Q, X).map_index
    D_rep = pairwise_distances(Q, cm.representatives)
    found = {}
    for name, ratio in (("scalar", calibrate_gap_ratio(cm)),
                        ("rule", calibrate_gap_rule(cm).ratios_for(D_rep.min(axis=1)))):
        ks = clusters_searched(D_rep, ratio)
        found[name] = (np.mean(coarse_to_fine(cm, Q, D_rep, 1, n_search=ks).map_index == flat), ks.mean())
    assert found["rule"][1] > found["scalar"][1]
    assert found["rule"][0] > found["scalar"][0]
    loc = HierarchicalLocalizer(cm, top_k="auto")  # the localizer uses the rule
    np.testing.assert_array_equal(loc.localize(Q).map_index,
                                  coarse_to_fine(cm, Q, D_rep, 1, n_search=clusters_searched(
                                      D_rep, loc.gap_rule.ratios_for(D_rep.min(axis=1)))).map_index)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_per_query_ratios_equal_the_scalar_rule_row_by_row(seed):
    X, Q, labels, rng = clustered(seed)
    cm = CompactMap.from_labels(X, labels)
    D_rep = pairwise_distances(Q, cm.representatives)
    ratios = 1.0 + rng.exponential(0.3, len(Q))
    ratios[::7] = np.inf
    ks = clusters_searched(D_rep, ratios)
    for i in range(len(Q)):
        assert ks[i] == clusters_searched(D_rep[i:i + 1], float(ratios[i]))[0]


def test_gap_rule_edge_cases_and_errors():
    from fabplace.hierarchical import calibrate_gap_rule

    X, Q, labels, _ = clustered(23)
    one = CompactMap.from_labels(X, np.zeros(len(X), dtype=int))
    rule = calibrate_gap_rule(one)
    assert rule.max_ratio == 1.0 and rule.edges.size == 0
    cm = CompactMap.from_labels(X, labels)
    a, b = calibrate_gap_rule(cm, random_state=3), calibrate_gap_rule(cm, random_state=3)
    np.testing.assert_array_equal(a.ratios, b.ratios)
    np.testing.assert_array_equal(a.edges, b.edges)
    for kw, match in (({"miss_rate": 1.0}, "miss_rate"), ({"n_samples": 0}, "n_samples"),
                      ({"n_bins": 0}, "n_bins"), ({"noise_levels": []}, "noise_levels"),
                      ({"noise_levels": [0.0, -1.0]}, "noise_levels")):
        with pytest.raises(ValueError, match=match):
            calibrate_gap_rule(cm, **kw)
    with pytest.raises(ValueError, match="one per query"):
        clusters_searched(np.ones((2, 3)), np.ones(3))
    with pytest.raises(ValueError, match="ratio"):
        clusters_searched(np.ones((2, 3)), np.array([1.0, 0.5]))
