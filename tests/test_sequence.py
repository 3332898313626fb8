"""Tests of causal sequence matching (SeqSLAM; ALGORITHMS.md section 18).

Deliberate deviation from ALGORITHMS.md checked here: terms that fall off the map (or places
that did not exist yet) count 0 and the sum is divided by K = min(L, i + 1), the same K for
every column. Rounding is round-half-up, floor(x + 0.5).
"""
import math

import numpy as np
import pytest

from fabplace.posterior import log_posterior
from fabplace.sequence import (
    DEFAULT_VELOCITIES,
    SequenceMatcher,
    contrast_normalize,
    default_velocities,
    sequence_log_likelihood,
    sequence_scores,
)

VELOCITY_SETS = [
    list(DEFAULT_VELOCITIES),
    list(default_velocities(reverse=True)),
    [0.5, -1.5, 2.0, 0.0, -0.5],  # exact half steps exercise round-half-up
    [1.0],
]


# ----------------------------------------------------------------------------- references
def _brute_sequence(Z, L, velocities):
    """Literal loop over (i, j, v, k); first maximising velocity wins ties."""
    n, m = len(Z), len(Z[0])
    score = [[0.0] * m for _ in range(n)]
    vel = [[0.0] * m for _ in range(n)]
    for i in range(n):
        K = min(L, i + 1)
        for j in range(m):
            best, best_v = None, None
            for v in velocities:
                total = 0.0
                for k in range(K):
                    jj = math.floor(j - v * k + 0.5)
                    if 0 <= jj < m:
                        total += float(Z[i - k][jj])
                if best is None or total > best:
                    best, best_v = total, v
            score[i][j] = best / K
            vel[i][j] = best_v
    return np.array(score), np.array(vel)


def _brute_zscore(row):
    """Whole-row z-score over finite entries (population std), 0 elsewhere."""
    row = np.asarray(row, dtype=np.float64)
    out = np.zeros_like(row)
    ok = np.isfinite(row)
    if ok.sum() >= 2:
        x = row[ok]
        sd = math.sqrt(sum((a - x.mean()) ** 2 for a in x) / len(x))
        if sd > 0:
            out[ok] = (x - x.mean()) / sd
    return out


def _brute_local_zscore(row, window):
    """Each finite entry z-scored over the finite entries within ``window`` places of it."""
    row = np.asarray(row, dtype=np.float64)
    m = row.size
    out = np.zeros(m)
    for j in range(m):
        if not np.isfinite(row[j]):
            continue
        vals = [row[q] for q in range(max(0, j - window), min(m, j + window + 1))
                if np.isfinite(row[q])]
        if len(vals) < 2:
            continue
        mu = sum(vals) / len(vals)
        sd = math.sqrt(sum((a - mu) ** 2 for a in vals) / len(vals))
        if sd > 1e-9 * (1 + abs(mu)):
            out[j] = (row[j] - mu) / sd
    return out


def _random_ll(n, m, seed):
    """Log-likelihood rows (column 0 = new place) with some structure."""
    rng = np.random.default_rng(seed)
    return rng.normal(-40.0, 4.0, size=(n, m + 1))


# ----------------------------------------------------------------------------- 1. brute force
@pytest.mark.parametrize("L", [1, 3, 5, 20])
@pytest.mark.parametrize("vset", range(len(VELOCITY_SETS)))
def test_sequence_scores_match_brute_force(L, vset):
    velocities = VELOCITY_SETS[vset]
    Z = np.random.default_rng(100 + L + 7 * vset).normal(size=(12, 15))
    score, vel = sequence_scores(Z, L, velocities)
    ref_score, ref_vel = _brute_sequence(Z.tolist(), L, velocities)
    assert score.shape == vel.shape == (12, 15)
    np.testing.assert_allclose(score, ref_score, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(vel, ref_vel)


def test_returned_velocity_is_first_maximiser_on_ties():
    # a constant matrix: every velocity whose path stays on the map ties
    Z = np.ones((6, 10))
    vels = [1.0, 0.5, 2.0, -1.0]
    _, vel = sequence_scores(Z, 4, vels)
    # at (5, 9): v=1, 0.5, 2 stay on the map going left; v=-1 runs off -> 1.0 (first) wins
    assert vel[5, 9] == 1.0
    # at (5, 0): only v = -1 (path 0, 1, 2, 3) keeps all terms; positive speeds run off
    assert vel[5, 0] == -1.0
    # listing order decides between exact ties
    _, vel2 = sequence_scores(Z, 4, [0.5, 1.0, 2.0, -1.0])
    assert vel2[5, 9] == 0.5
    # a single-velocity L = 1 case: every velocity ties -> the first
    _, vel1 = sequence_scores(np.random.default_rng(0).normal(size=(3, 4)), 1, [1.25, -0.8])
    np.testing.assert_array_equal(vel1, 1.25)


def test_off_map_terms_count_zero_and_divide_by_K():
    # Z = 1 everywhere; a path of K terms with p on the map scores p / K
    Z = np.ones((5, 4))
    score, _ = sequence_scores(Z, 5, [3.0])  # steps of 3 columns to the left
    # row 4, column 3: path columns 3, 0, -3, ... -> 2 of 5 terms on the map
    assert score[4, 3] == pytest.approx(2 / 5)
    # row 1 (K = 2), column 2: columns 2, -1 -> 1 of 2
    assert score[1, 2] == pytest.approx(1 / 2)
    # row 0 (K = 1): always the own term
    np.testing.assert_allclose(score[0], 1.0)


def test_round_half_up():
    # v = 0.5: at k = 1 the path is at j - 0.5 -> floor(j - 0.5 + 0.5) = j (not banker's / down)
    Z = np.zeros((2, 5))
    Z[0, 2] = 10.0
    score, _ = sequence_scores(Z, 2, [0.5])
    assert score[1, 2] == pytest.approx(5.0)  # (0 + Z[0, 2]) / 2
    assert score[1, 1] == 0.0 and score[1, 3] == 0.0
    # v = -0.5: j + 0.5 -> j + 1
    score, _ = sequence_scores(Z, 2, [-0.5])
    assert score[1, 1] == pytest.approx(5.0)
    assert score[1, 2] == 0.0


# ----------------------------------------------------------------------------- 2. causality
@pytest.mark.parametrize("L", [1, 4, 20])
def test_future_rows_never_change_past_scores(L):
    rng = np.random.default_rng(L)
    S = rng.normal(size=(12, 15))
    vels = default_velocities(reverse=True)
    base, base_v = sequence_scores(contrast_normalize(S), L, vels)
    for i in range(S.shape[0] - 1):
        for poison in (1e6, np.nan, -np.inf):
            P = S.copy()
            P[i + 1 :] = poison
            P[i + 1 :, ::3] = -1e6 if np.isfinite(poison) else 0.0  # not a constant row
            got, got_v = sequence_scores(contrast_normalize(P), L, vels)
            np.testing.assert_array_equal(got[: i + 1], base[: i + 1])
            np.testing.assert_array_equal(got_v[: i + 1], base_v[: i + 1])
        # poisoning the already-normalised matrix directly, too
        Zp = contrast_normalize(S)
        Zp[i + 1 :] = 1e6
        got, _ = sequence_scores(Zp, L, vels)
        np.testing.assert_array_equal(got[: i + 1], base[: i + 1])
        assert not np.array_equal(got[i + 1], base[i + 1])  # the poison did reach row i + 1


@pytest.mark.parametrize("L", [1, 3, 6])
@pytest.mark.parametrize("window, mode", [(None, "blend"), (3, "local"), (3, "blend")])
def test_matcher_online_equals_offline(L, window, mode):
    n, m = 14, 15
    ll = _random_ll(n, m, seed=L)
    vels = default_velocities(reverse=True)
    offline, _ = sequence_scores(contrast_normalize(ll[:, 1:], window=window, mode=mode), L, vels)
    assert np.all(np.abs(offline).max(axis=1) > 0.1)  # real scores, not a zero matrix
    sm = SequenceMatcher(L, velocities=vels, contrast_window=window, contrast=mode)
    outputs, scores = [], []
    for i in range(n):
        out = sm.push(ll[i])
        assert out.shape == (m + 1,)
        np.testing.assert_allclose(sm.last_score_, offline[i], rtol=1e-12, atol=1e-12)
        outputs.append(out)
        scores.append(sm.last_score_)
    kept_out = [o.copy() for o in outputs]
    kept_sc = [s.copy() for s in scores]
    # a huge (but not constant) row afterwards changes nothing already answered
    sm.push(np.r_[1e6, 1e6 * np.random.default_rng(9).normal(size=m)])
    sm.push(np.full(m + 1, 1e6))
    for a, b in zip(outputs, kept_out):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(scores, kept_sc):
        np.testing.assert_array_equal(a, b)
    # and a fresh matcher fed only the prefix agrees with what was answered
    sm2 = SequenceMatcher(L, velocities=vels, contrast_window=window, contrast=mode)
    for i in range(n):
        np.testing.assert_array_equal(sm2.push(ll[i]), kept_out[i])


def test_matcher_log_likelihood_row_built_independently():
    """Columns 1.. = Seq * K * median spread / T; column 0 = mean new-place z * same scale
    (whole-row z-scores; the blend's new-place term: test_length_one_is_single_frame_score)."""
    L, n, m, T = 4, 9, 11, 2.5
    ll = _random_ll(n, m, seed=3)
    sm = SequenceMatcher(L, temperature=T, contrast_window=None)
    for i in range(n):
        out = sm.push(ll[i])
        rows = ll[max(0, i - L + 1) : i + 1]
        K = rows.shape[0]
        mu = rows[:, 1:].mean(axis=1)
        sd = rows[:, 1:].std(axis=1)
        z_new = (rows[:, 0] - mu) / sd
        scale = K * np.median(sd)
        np.testing.assert_allclose(out[0], z_new.mean() * scale / T, rtol=1e-10)
        np.testing.assert_allclose(out[1:], sm.last_score_ * scale / T, rtol=1e-10)
    # temperature only divides
    a, b = SequenceMatcher(L, temperature=1.0), SequenceMatcher(L, temperature=4.0)
    for i in range(n):
        np.testing.assert_allclose(a.push(ll[i]), 4.0 * b.push(ll[i]), rtol=1e-12)


def test_sequence_log_likelihood_layout():
    seq = np.array([[0.5, -1.0, 2.0], [0.0, 1.0, -0.5]])
    out = sequence_log_likelihood(seq, [0.25, -0.5], [2.0, 4.0], temperature=2.0)
    np.testing.assert_allclose(out[:, 0], [0.25 * 2 / 2, -0.5 * 4 / 2])
    np.testing.assert_allclose(out[0, 1:], seq[0] * 2 / 2)
    np.testing.assert_allclose(out[1, 1:], seq[1] * 4 / 2)
    one = sequence_log_likelihood(seq[1], -0.5, 4.0, temperature=2.0)
    np.testing.assert_array_equal(one, out[1])
    with pytest.raises(ValueError, match="temperature"):
        sequence_log_likelihood(seq, 0.0, 1.0, temperature=0.0)


# ----------------------------------------------------------------------------- 3. L = 1
def test_length_one_is_single_frame_score():
    rng = np.random.default_rng(5)
    S = rng.normal(3.0, 2.0, size=(10, 13))
    S[2, 4] = -np.inf
    Z = contrast_normalize(S)
    score, vel = sequence_scores(Z, 1, default_velocities(reverse=True))
    np.testing.assert_array_equal(score, Z)
    np.testing.assert_array_equal(vel, default_velocities(reverse=True)[0])
    for i in range(S.shape[0]):
        np.testing.assert_allclose(score[i], _brute_zscore(S[i]), rtol=1e-12, atol=1e-12)
    # the online matcher too, with the whole-row z-score and with the default blend
    sm = SequenceMatcher(1, contrast_window=None)
    ll = np.c_[rng.normal(size=10), S]
    for i in range(10):
        sm.push(ll[i])
        np.testing.assert_allclose(sm.last_score_, _brute_zscore(S[i]), rtol=1e-12, atol=1e-12)
    sm = SequenceMatcher(1)
    for i in range(10):
        out = sm.push(ll[i])
        np.testing.assert_allclose(sm.last_score_, contrast_normalize(S[i:i + 1], window=10, mode="blend")[0],
                                   rtol=1e-12, atol=1e-12)
        # the new place goes through the blend's affine map with a local term of 0
        ok = np.isfinite(S[i])
        zr, zl = _brute_zscore(S[i]), _brute_local_zscore(S[i], 10)
        both = (zr + zl)[ok]
        z_new = (ll[i, 0] - S[i, ok].mean()) / S[i, ok].std()
        z_new_blend = (z_new - both.mean()) / both.std()
        # sequence_log_likelihood puts score - new-place term on the log-likelihood scale
        ratio = (out[1:][ok] - out[0]) / (sm.last_score_[ok] - z_new_blend)
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)


# ----------------------------------------------------------------------------- 4. recovery
def _true_column(j0, v, i):
    return math.floor(j0 + v * i + 0.5)


@pytest.mark.parametrize("reverse", [False, True])
def test_diagonal_plus_noise_is_recovered_for_every_velocity(reverse):
    n, m, L = 60, 80, 10
    vels = default_velocities(reverse=reverse)
    for iv, v in enumerate(vels):
        if v < 0 and not reverse:
            continue
        rng = np.random.default_rng(1000 + iv)
        j0 = 2 if v > 0 else m - 3
        S = rng.normal(size=(n, m))
        truth = np.array([_true_column(j0, v, i) for i in range(n)])
        assert truth.min() >= 0 and truth.max() < m
        S[np.arange(n), truth] += 3.0
        score, best_v = sequence_scores(contrast_normalize(S), L, vels)
        rows = np.arange(L, n)
        found = score[rows].argmax(axis=1)
        err = np.abs(found - truth[rows])
        assert err.max() <= 1, (v, np.flatnonzero(err > 1))
        # the winning path's speed has the true direction and is close to the true one
        # (not necessarily equal: over L = 10 frames, e.g. 0.95 and 1.0 visit the same cells,
        # and the first listed wins the tie)
        w = best_v[rows, found]
        assert np.all(np.sign(w) == np.sign(v)) and np.all(np.abs(w - v) <= 0.25), v
        # the sequence helps: the single-frame argmax is much worse on this noise level
        single = S[rows].argmax(axis=1)
        assert np.mean(np.abs(single - truth[rows]) <= 1) < 0.95


# ----------------------------------------------------------------------------- 5. normalisation
def test_contrast_normalize_rows():
    rng = np.random.default_rng(11)
    S = rng.normal(-20.0, 7.0, size=(8, 17))
    S[1, [0, 5, 9]] = -np.inf
    S[2, 3] = np.nan
    S[3] = 4.2                      # constant row
    S[4] = -np.inf
    S[4, 6] = 1.0                   # a single finite entry
    S[5, :] = 1e4 + rng.normal(size=17)  # a large offset must not hurt
    Z = contrast_normalize(S)
    assert Z.shape == S.shape and np.all(np.isfinite(Z))
    for i in (0, 1, 2, 5, 6, 7):
        ok = np.isfinite(S[i])
        assert Z[i, ok].mean() == pytest.approx(0.0, abs=1e-9)
        assert Z[i, ok].std() == pytest.approx(1.0, rel=1e-9)
        np.testing.assert_allclose(Z[i], _brute_zscore(S[i]), rtol=1e-7, atol=1e-7)
    np.testing.assert_array_equal(Z[1, [0, 5, 9]], 0.0)
    assert Z[2, 3] == 0.0
    np.testing.assert_array_equal(Z[3], 0.0)
    np.testing.assert_array_equal(Z[4], 0.0)
    # invariant to a positive affine change of the scores
    np.testing.assert_allclose(contrast_normalize(3.0 * S[[0, 1, 6]] - 50.0), Z[[0, 1, 6]],
                               rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("window", [1, 3, 7, 40])
def test_contrast_blend_matches_brute_force(window):
    """blend = the whole-row z-score of (row z-score + local z-score), over the finite entries."""
    rng = np.random.default_rng(100 + window)
    S = rng.normal(-300.0, 4.0, size=(5, 23))
    S[1, [0, 7, 8]] = -np.inf
    S[2, :9] += np.linspace(0, 30, 9)  # a drift along the map: what the local part removes
    S[3] = 2.0  # constant
    Z = contrast_normalize(S, window=window, mode="blend")
    assert Z.shape == S.shape and np.all(np.isfinite(Z))
    for i, row in enumerate(S):
        ok = np.isfinite(row)
        if i == 3:
            np.testing.assert_array_equal(Z[i], 0.0)
            continue
        both = np.where(ok, _brute_zscore(row) + _brute_local_zscore(row, window), np.nan)
        np.testing.assert_allclose(Z[i], _brute_zscore(both), rtol=1e-7, atol=1e-7)
        assert Z[i, ok].std() == pytest.approx(1.0, rel=1e-9)  # the posterior's scale is kept
        np.testing.assert_array_equal(Z[i, ~ok], 0.0)
    if 2 * window + 1 < S.shape[1]:  # it differs from both of its parts (a drifting row)
        assert not np.allclose(Z[2], contrast_normalize(S[2:3])[0])
        assert not np.allclose(Z[2], contrast_normalize(S[2:3], window=window)[0])
    else:  # a window over the whole row: local = row, and the blend is the row z-score
        np.testing.assert_allclose(Z, contrast_normalize(S), rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="mode"):
        contrast_normalize(S, window=window, mode="global")


@pytest.mark.parametrize("window", [1, 3, 7, 40])
def test_contrast_normalize_window_matches_brute_force(window):
    rng = np.random.default_rng(window)
    S = rng.normal(5.0, 3.0, size=(6, 25))
    S[1, [2, 3, 4, 10]] = -np.inf
    S[2, ::2] = np.nan
    S[3] = -7.5  # constant
    S[4, :12] = 2.0  # locally constant part
    S[5] -= 1e3  # log-likelihood-like level: no cancellation in the windowed variance
    Z = contrast_normalize(S, window=window)
    assert Z.shape == S.shape and np.all(np.isfinite(Z))
    ref = np.array([_brute_local_zscore(r, window) for r in S])
    np.testing.assert_allclose(Z, ref, rtol=1e-7, atol=1e-7)
    assert np.any(Z != 0.0)
    np.testing.assert_array_equal(Z[3], 0.0)
    # a window covering the whole row is the whole-row z-score
    if window >= S.shape[1]:
        np.testing.assert_allclose(Z, contrast_normalize(S), rtol=1e-9, atol=1e-9)


def test_contrast_normalize_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\+inf"):
        contrast_normalize([[1.0, np.inf, 2.0]])
    with pytest.raises(ValueError, match="2-D"):
        contrast_normalize([1.0, 2.0, 3.0])
    for w in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="window"):
            contrast_normalize([[1.0, 2.0, 3.0]], window=w)


# ----------------------------------------------------------------------------- 6. online use
def test_matcher_growing_map_matches_padded_offline():
    L, n = 4, 10
    rng = np.random.default_rng(21)
    sizes = [3 + 2 * i for i in range(n)]  # places in the map when frame i was seen
    vels = default_velocities(reverse=True)
    m = sizes[-1]
    Zpad = np.zeros((n, m))
    sm = SequenceMatcher(L, velocities=vels, contrast_window=None)
    for i, s in enumerate(sizes):
        row = np.r_[rng.normal(-30, 3), rng.normal(-30, 3, size=s)]
        Zpad[i, :s] = _brute_zscore(row[1:])
        out = sm.push(row)
        assert out.shape == (s + 1,)
        assert sm.last_score_.shape == (s,)
        ref, _ = sequence_scores(Zpad[:, :s], L, vels)
        np.testing.assert_allclose(sm.last_score_, ref[i], rtol=1e-10, atol=1e-12)
        p = np.exp(log_posterior(out))
        assert p.sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(p >= 0)


def test_missing_places_count_zero():
    # frame 0 saw places 0, 1; frame 1 sees 0, 1, 2. With v = -1 the path from (1, j) goes
    # to (0, j + 1): place 2 did not exist for frame 0 -> 0; place 3 is off the map -> 0.
    sm = SequenceMatcher(2, velocities=[-1.0])
    sm.push([-5.0, -1.0, -3.0])  # z over places: [+1, -1]
    sm.push([-5.0, -2.0, -1.0, -6.0])
    z1 = _brute_zscore([-2.0, -1.0, -6.0])
    np.testing.assert_allclose(sm.last_score_, [(z1[0] - 1.0) / 2, z1[1] / 2, z1[2] / 2],
                               rtol=1e-12)


def test_matcher_empty_map_and_reset():
    sm = SequenceMatcher(3)
    out = sm.push([-10.0])
    np.testing.assert_array_equal(out, [0.0])
    assert sm.last_score_.shape == (0,)
    assert np.exp(log_posterior(out)).sum() == pytest.approx(1.0)
    ll = _random_ll(5, 6, seed=4)
    fresh = SequenceMatcher(3)
    first = fresh.push(ll[0])
    sm.push(ll[1])
    sm.push(ll[2])
    sm.reset()
    assert sm.last_score_ is None
    np.testing.assert_array_equal(sm.push(ll[0]), first)


def test_matcher_new_place_minus_inf_and_not_compared_places():
    sm = SequenceMatcher(2)
    row = np.array([-np.inf, -3.0, -np.inf, -1.0, -2.0])
    out = sm.push(row)
    # a place this frame was not compared with stays impossible; the rest is finite
    assert out[2] == -np.inf
    assert np.all(np.isfinite(np.delete(out, 2)))
    np.testing.assert_allclose(sm.last_score_, _brute_zscore(row[1:]), atol=1e-12)
    p = np.exp(log_posterior(out))
    assert p.sum() == pytest.approx(1.0) and p[2] == 0.0
    # the next frame compares with it again: its sequence score is finite, the missing
    # term counts 0
    out2 = sm.push(np.array([-2.0, -3.0, -1.0, -1.5, -2.5]))
    assert np.all(np.isfinite(out2))


def test_bad_inputs_raise():
    sm = SequenceMatcher(3)
    with pytest.raises(ValueError, match="NaN"):
        sm.push([0.0, np.nan, 1.0])
    with pytest.raises(ValueError, match=r"\+inf"):
        sm.push([0.0, np.inf, 1.0])
    with pytest.raises(ValueError, match="row"):
        sm.push(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="row"):
        sm.push([])
    with pytest.raises(ValueError, match=">= 1"):
        SequenceMatcher(0)
    with pytest.raises(TypeError, match="integer"):
        SequenceMatcher(2.5)
    with pytest.raises(TypeError, match="integer"):
        SequenceMatcher(True)
    for t in (0, 0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="temperature"):
            SequenceMatcher(3, temperature=t)
    with pytest.raises(ValueError, match="velocities"):
        SequenceMatcher(3, velocities=[])
    with pytest.raises(ValueError, match="finite"):
        SequenceMatcher(3, velocities=[1.0, np.nan])
    Z = np.zeros((3, 4))
    with pytest.raises(ValueError, match="finite"):
        sequence_scores(np.where(np.eye(3, 4) > 0, np.nan, Z), 2)
    with pytest.raises(ValueError, match="2-D"):
        sequence_scores(np.zeros(4), 2)
    with pytest.raises(ValueError, match=">= 1"):
        sequence_scores(Z, 0)
    with pytest.raises(TypeError, match="integer"):
        sequence_scores(Z, 2.0)
    with pytest.raises(ValueError, match="velocities"):
        sequence_scores(Z, 2, [[1.0, 2.0]])


def test_empty_matrices():
    score, vel = sequence_scores(np.zeros((0, 5)), 3)
    assert score.shape == vel.shape == (0, 5)
    score, vel = sequence_scores(np.zeros((4, 0)), 3)
    assert score.shape == (4, 0)


def test_default_velocities():
    v = default_velocities()
    assert v.min() == pytest.approx(0.8) and v.max() == pytest.approx(1.25)
    assert np.all(np.diff(v) > 0) and 1.0 in v
    r = default_velocities(reverse=True)
    np.testing.assert_array_equal(r, np.r_[v, -v])
