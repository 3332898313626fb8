import math

import numpy as np
import pytest

from fabplace.posterior import PlaceMatch, log_odds, log_posterior, posterior, smooth


def _softmax_direct(row):
    """exp / sum in plain floats (only for moderate values)."""
    e = [math.exp(x) for x in row]
    s = sum(e)
    return np.array([x / s for x in e])


def test_log_posterior_normalises_rows():
    rng = np.random.default_rng(0)
    ll = rng.normal(-50, 5, size=(7, 12))
    lp = log_posterior(ll)
    np.testing.assert_allclose(np.exp(lp).sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.exp(lp[2]), _softmax_direct(ll[2]), rtol=1e-10)
    assert lp.shape == ll.shape
    one = log_posterior(ll[3])
    np.testing.assert_array_equal(one, lp[3])


def test_constant_shift_invariance():
    rng = np.random.default_rng(1)
    ll = rng.normal(0, 3, size=(4, 9))
    base = log_posterior(ll)
    for c in (-1e5, -37.5, 12.0):
        np.testing.assert_allclose(log_posterior(ll + c), base, atol=1e-9)
        np.testing.assert_allclose(posterior(ll + c), posterior(ll), atol=1e-12)


def test_prior_is_applied():
    ll = np.array([-1.0, -2.0, -3.0])
    prior = np.log([0.9, 0.05, 0.05])
    expected = np.exp(ll) * np.exp(prior)
    expected /= expected.sum()
    np.testing.assert_allclose(np.exp(log_posterior(ll, prior)), expected, rtol=1e-12)
    # an unnormalised prior gives the same posterior
    np.testing.assert_allclose(log_posterior(ll, prior + 5.0), log_posterior(ll, prior), atol=1e-12)
    # broadcast of one prior row over several queries
    two = log_posterior(np.stack([ll, ll - 1]), prior)
    np.testing.assert_allclose(two[0], two[1], atol=1e-12)


def test_extreme_values_stay_finite():
    ll = np.array([-1e5, -1e5 - 3.0, -2e5, -np.inf])
    lp = log_posterior(ll)
    assert np.all(np.isfinite(lp[:3])) and lp[3] == -np.inf
    p = posterior(ll)
    assert np.all(np.isfinite(p))
    assert p.sum() == pytest.approx(1.0, abs=1e-12)
    # -inf entry still receives the smoothing mass, as in openFABMAP
    assert p[3] == pytest.approx(0.01 / 4)


def test_all_impossible_row_raises():
    with pytest.raises(ValueError, match="probability 0"):
        log_posterior(np.array([[0.0, 1.0], [-np.inf, -np.inf]]))
    with pytest.raises(ValueError, match="probability 0"):
        log_posterior(np.array([0.0, 1.0]), np.array([-np.inf, -np.inf]))


@pytest.mark.parametrize("bad, match", [(np.array([0.0, np.nan]), "NaN"),
                                        (np.array([0.0, np.inf]), r"\+inf"),
                                        (np.zeros((2, 2, 2)), "1-D"),
                                        (np.zeros((2, 0)), "no hypotheses")])
def test_bad_log_likelihoods(bad, match):
    with pytest.raises(ValueError, match=match):
        log_posterior(bad)


def test_prior_shape_mismatch():
    with pytest.raises(ValueError, match="does not match"):
        log_posterior(np.zeros(3), np.zeros(4))


def test_empty_rows_give_empty_result():
    assert log_posterior(np.zeros((0, 5))).shape == (0, 5)
    assert posterior(np.zeros((0, 5))).shape == (0, 5)


def test_smooth_formula():
    p = np.array([[0.7, 0.2, 0.1], [1.0, 0.0, 0.0]])
    s = smooth(p, 0.99)
    np.testing.assert_allclose(s, 0.99 * p + 0.01 / 3, atol=1e-15)
    np.testing.assert_allclose(s.sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_array_equal(smooth(p, 1.0), p)
    np.testing.assert_allclose(smooth(p, 0.0), 1 / 3)
    for bad in (1.5, -0.1, np.nan):
        with pytest.raises(ValueError):
            smooth(p, bad)


def test_posterior_is_smoothed_softmax():
    rng = np.random.default_rng(3)
    ll = rng.normal(-20, 4, size=(3, 6))
    expected = 0.99 * np.exp(log_posterior(ll)) + 0.01 / 6
    np.testing.assert_allclose(posterior(ll), expected, atol=1e-15)
    np.testing.assert_allclose(posterior(ll, smoothing=0.5).sum(axis=1), 1.0, atol=1e-12)


def test_impossible_prior_hypotheses_are_not_smoothed():
    ll = np.array([0.0, -1.0, -2.0, -3.0])
    prior = np.array([-np.inf, 0.0, 0.0, 0.0])
    p = posterior(ll, prior, smoothing=0.9)
    assert p[0] == 0.0
    sm = np.exp(ll[1:]) / np.exp(ll[1:]).sum()
    np.testing.assert_allclose(p[1:], 0.9 * sm + 0.1 / 3, atol=1e-15)
    assert p.sum() == pytest.approx(1.0, abs=1e-15)


def test_log_odds_matches_direct_and_is_stable():
    row = np.array([-3.0, -1.0, -2.5, -4.0])
    p = _softmax_direct(row)
    for i in range(4):
        assert log_odds(row, i) == pytest.approx(math.log(p[i] / (1 - p[i])), abs=1e-12)
    assert log_odds(row, -1) == log_odds(row, 3)
    # far beyond the 0.99 smoothing cap, still ranks matches: p/(1-p) ~ e^50
    huge = np.array([-1e4, -1e4 - 50.0, -1e4 - 60.0])
    assert log_odds(huge, 0) == pytest.approx(50.0 - math.log1p(math.exp(-10.0)), abs=1e-9)
    assert log_odds(np.array([0.0, -np.inf]), 0) == np.inf
    assert log_odds(np.array([-np.inf, 0.0]), 0) == -np.inf
    with pytest.raises(ValueError):
        log_odds(row, 4)
    with pytest.raises(ValueError):
        log_odds(np.array([-np.inf, -np.inf]), 0)
    # with a prior = log-odds of the posterior
    prior = np.log([0.5, 0.2, 0.2, 0.1])
    lp = log_posterior(row, prior)
    q = np.exp(lp)
    assert log_odds(row, 1, log_prior=prior) == pytest.approx(math.log(q[1] / (1 - q[1])), abs=1e-12)


def test_place_match_properties():
    ll = np.array([-10.0, -12.0, -9.0, -30.0])
    lp = log_posterior(ll)
    m = PlaceMatch(log_likelihood=ll, log_posterior=lp, posterior=posterior(ll))
    assert m.n_places == 3
    assert m.best_place == 1  # column 2 = place 1
    assert m.best_probability == pytest.approx(0.99 * np.exp(lp[2]) + 0.01 / 4)
    assert m.new_place_probability == pytest.approx(0.99 * np.exp(lp[0]) + 0.01 / 4)
    p = np.exp(lp[2])
    assert m.best_log_odds == pytest.approx(math.log(p / (1 - p)), abs=1e-12)
    with pytest.raises(AttributeError):
        m.posterior = None  # frozen
    empty = PlaceMatch(log_likelihood=np.array([-5.0]), log_posterior=np.array([0.0]),
                       posterior=np.array([1.0]))
    assert empty.best_place == -1 and empty.best_probability == 0.0
    assert empty.best_log_odds == -np.inf and empty.new_place_probability == 1.0
    with pytest.raises(ValueError, match="share one shape"):
        PlaceMatch(log_likelihood=np.zeros(2), log_posterior=np.zeros(3), posterior=np.zeros(2))
