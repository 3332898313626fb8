"""Recall@K and the thumbnail baseline's metrics, against literal per-query loops.

Every expected value is computed here from scratch (no call into fabplace.evaluation for the
figure under test).
"""
import math

import numpy as np
import pytest

from fabplace.evaluation.baseline import baseline_metrics
from fabplace.evaluation.metrics import recall_at_k


# ----------------------------------------------------------------------------- references
def _brute_recall(S, gt, ks):
    """For each query with a true match: rank the scored (> -inf) places by score, higher
    first, ties by lower index; a hit when a true match is among the first K."""
    S = np.asarray(S, dtype=float)
    gt = np.asarray(gt, dtype=bool)
    n_q, n_m = gt.shape
    queries = [i for i in range(n_q) if any(gt[i, j] for j in range(n_m))]
    out = {}
    for k in ks:
        if not queries:
            out[k] = float("nan")
            continue
        hits = 0
        for i in queries:
            ranked = sorted((j for j in range(n_m) if S[i, j] != -math.inf), key=lambda j: (-S[i, j], j))
            if any(gt[i, j] for j in ranked[:k]):
                hits += 1
        out[k] = hits / len(queries)
    return out


def _brute_dilate(gt, tol):
    gt = np.asarray(gt, dtype=bool)
    out = np.zeros_like(gt)
    n_q, n_m = gt.shape
    for i in range(n_q):
        for j in range(n_m):
            out[i, j] = any(gt[i, jj] for jj in range(max(0, j - tol), min(n_m, j + tol + 1)))
    return out


def _assert_same(got, want):
    assert set(got) == set(want)
    for k in want:
        if math.isnan(want[k]):
            assert math.isnan(got[k]), (k, got[k])
        else:
            assert got[k] == pytest.approx(want[k], abs=1e-15), (k, got[k], want[k])


def _random_case(rng, n_q, n_m, *, levels=None, p_inf=0.2, p_gt=0.08, p_norow=0.3):
    if levels is None:
        S = rng.normal(size=(n_q, n_m))
    else:  # few distinct values: many ties
        S = rng.integers(0, levels, size=(n_q, n_m)).astype(float)
    S[rng.random((n_q, n_m)) < p_inf] = -np.inf
    gt = rng.random((n_q, n_m)) < p_gt
    gt[rng.random(n_q) < p_norow] = False  # rows with no true match at all
    return S, gt


# ----------------------------------------------------------------------------- recall_at_k
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("levels", [None, 2, 4])
def test_recall_at_k_matches_brute_force(seed, levels):
    rng = np.random.default_rng(seed)
    n_q, n_m = int(rng.integers(1, 25)), int(rng.integers(1, 30))
    S, gt = _random_case(rng, n_q, n_m, levels=levels)
    ks = [1, 2, 3, 5, 10, n_m, n_m + 7, 1000]  # K larger than n_map counts every place
    _assert_same(recall_at_k(S, gt, ks), _brute_recall(S, gt, ks))


def test_recall_at_k_ties_go_to_the_lower_index():
    # three places tied at the top; the true match is the last of them
    S = np.array([[1.0, 1.0, 1.0, 0.0]])
    gt = np.array([[False, False, True, False]])
    r = recall_at_k(S, gt, [1, 2, 3, 4])
    assert r == {1: 0.0, 2: 0.0, 3: 1.0, 4: 1.0}
    # the same tie with the match first
    assert recall_at_k(S, np.array([[True, False, False, False]]), [1]) == {1: 1.0}


def test_recall_at_k_unscored_match_is_never_a_hit():
    S = np.array([[0.5, -np.inf, 0.1], [-np.inf, -np.inf, -np.inf]])
    gt = np.array([[False, True, False], [True, False, False]])
    # K above n_map: every scored place is in, but the only true matches are unscored
    assert recall_at_k(S, gt, [1, 3, 50]) == {1: 0.0, 3: 0.0, 50: 0.0}


def test_recall_at_k_rows_without_match_are_left_out():
    S = np.array([[3.0, 2.0], [3.0, 2.0], [1.0, 5.0]])
    gt = np.array([[True, False], [False, False], [False, False]])
    # only query 0 counts: 1 of 1
    assert recall_at_k(S, gt, [1]) == {1: 1.0}
    r = recall_at_k(S, np.zeros_like(gt), [1, 5])
    assert set(r) == {1, 5} and all(math.isnan(v) for v in r.values())


def test_recall_at_k_is_monotone_in_k():
    rng = np.random.default_rng(11)
    S, gt = _random_case(rng, 40, 30, levels=3)
    r = recall_at_k(S, gt, range(1, 40))
    vals = [r[k] for k in range(1, 40)]
    assert all(a <= b for a, b in zip(vals, vals[1:]))


def test_recall_at_k_refuses_bad_input():
    S = np.zeros((3, 4))
    gt = np.zeros((3, 4), dtype=bool)
    gt[0, 0] = True
    bad = S.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        recall_at_k(bad, gt)
    for ks in ([0], [1, 0], [-3]):
        with pytest.raises(ValueError, match="K"):
            recall_at_k(S, gt, ks)
    for shape in ((3, 5), (2, 4), (12,)):
        with pytest.raises(ValueError):
            recall_at_k(np.zeros(shape), gt)


# ----------------------------------------------------------------------------- baseline
def _unit_rows(rng, n, D):
    """Random descriptors with the thumbnail baseline's normalisation: zero mean, unit norm."""
    X = rng.normal(size=(n, D))
    X -= X.mean(axis=1, keepdims=True)
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def _accuracy(best, gt):
    rows = [i for i in range(gt.shape[0]) if gt[i].any()]
    if not rows:
        return float("nan")
    return sum(1 for i in rows if best[i] >= 0 and gt[i, best[i]]) / len(rows)


@pytest.mark.parametrize("seed, tolerance", [(0, 0), (1, 0), (2, 2), (3, 5)])
def test_baseline_traverses_is_nearest_neighbour_by_correlation(seed, tolerance):
    rng = np.random.default_rng(seed)
    n_map, n_q, D = 40, 30, 24
    M = _unit_rows(rng, n_map, D)
    truth = rng.integers(0, n_map, n_q)
    # each query a noisy copy of its true reference (some very noisy: not all correct)
    Q = _unit_rows(rng, n_q, D) * rng.uniform(0.5, 3.0, (n_q, 1)) + M[truth]
    Q -= Q.mean(axis=1, keepdims=True)
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    gt = np.zeros((n_q, n_map), dtype=bool)
    gt[np.arange(n_q), truth] = True
    gt[rng.random(n_q) < 0.2] = False  # queries with no true match
    ks = [1, 3, 10]
    m = baseline_metrics("traverses", M, Q, gt, tolerance=tolerance, recall_at=ks)

    # independent: Pearson correlation of every pair, nearest reference
    C = np.corrcoef(Q, M)[:n_q, n_q:]
    best = C.argmax(axis=1)
    gt_tol = _brute_dilate(gt, tolerance)
    want = _accuracy(best, gt_tol)
    assert 0.0 < want < 1.0  # the case is not trivial
    assert m["accuracy"] == pytest.approx(want, abs=1e-12)
    _assert_same({int(k): v for k, v in m["recall_at"].items()}, _brute_recall(C, gt_tol, ks))
    assert m["recall_at"]["1"] == m["accuracy"]
    assert m["n_queries"] == n_q and m["n_positives"] == int(gt.any(axis=1).sum())
    assert m["match_tolerance_frames"] == tolerance


@pytest.mark.parametrize("window, tolerance", [(0, 0), (3, 0), (6, 1)])
def test_baseline_sequence_is_nearest_older_frame_by_correlation(window, tolerance):
    rng = np.random.default_rng(10 + window)
    n, D = 40, 16
    X = _unit_rows(rng, n, D)
    gt = np.zeros((n, n), dtype=bool)
    for i in range(15, n):  # revisits of frames 0..24, some inside the window, noisy copies
        j = i - int(rng.integers(1, 15))
        X[i] = X[j] + rng.uniform(0.2, 1.5) * _unit_rows(rng, 1, D)[0]
        gt[i, j] = True
    X -= X.mean(axis=1, keepdims=True)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    ks = [1, 2, 5]
    m = baseline_metrics("sequence", X, None, gt, window=window, tolerance=tolerance, recall_at=ks)
    # independent: per frame, candidates are the frames j < i - window, nearest by correlation
    C = np.full((n, n), -np.inf)
    best = np.full(n, -1)
    for i in range(n):
        cand = list(range(i - window))
        for j in cand:
            C[i, j] = float(np.corrcoef(X[i], X[j])[0, 1])
        if cand:
            best[i] = max(cand, key=lambda j: (C[i, j], -j))
    gt_tol = _brute_dilate(gt, tolerance)
    assert m["accuracy"] == pytest.approx(_accuracy(best, gt_tol), abs=1e-12)
    _assert_same({int(k): v for k, v in m["recall_at"].items()}, _brute_recall(C, gt_tol, ks))
    assert m["n_queries"] == n and m["n_positives"] == int(gt.any(axis=1).sum())


@pytest.mark.parametrize("lag", [1, 3, 4])
def test_baseline_sequence_rejects_the_identical_frame_inside_the_window(lag):
    rng = np.random.default_rng(5)
    n, D, window = 12, 20, 4
    X = _unit_rows(rng, n, D)
    X[10] = X[10 - lag]  # the only identical pair, inside the window (lag <= window)
    gt = np.zeros((n, n), dtype=bool)
    gt[10, 10 - lag] = True
    m = baseline_metrics("sequence", X, None, gt, window=window, recall_at=[1, 5, 100])
    # the identical frame (correlation 1, the best there is) was never a candidate:
    # a miss at every K, however large
    assert m["accuracy"] == 0.0
    assert m["recall_at"] == {"1": 0.0, "5": 0.0, "100": 0.0}
    # with a window just below the lag the same pair is the top match
    m = baseline_metrics("sequence", X, None, gt, window=lag - 1, recall_at=[1])
    assert m["accuracy"] == 1.0 and m["recall_at"] == {"1": 1.0}


def test_baseline_unknown_kind():
    with pytest.raises(ValueError, match="kind"):
        baseline_metrics("loops", np.zeros((2, 3)), None, np.zeros((2, 2), bool))
