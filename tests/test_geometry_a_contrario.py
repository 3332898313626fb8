"""The a-contrario (ORSA) acceptance of geometric verification: log10_false_alarms and
verify_pair(max_false_alarms=...)."""
from __future__ import annotations

import math
from fractions import Fraction

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.config import resolve_config
from fabplace.features import Features, OrbExtractor, SiftExtractor
from fabplace.geometry import log10_false_alarms, verify_pair


def _exact_log10_nfa(n, k, alpha):
    """NFA written out with exact integers and fractions: 3 (n - 7) C(n, k) C(k, 7) alpha^(k-7)."""
    nfa = 3 * (n - 7) * math.comb(n, k) * math.comb(k, 7) * Fraction(alpha) ** (k - 7)
    # log10 of the integers themselves: the ratio can be far below the smallest float
    return math.log10(nfa.numerator) - math.log10(nfa.denominator)


@settings(max_examples=200, deadline=None)
@given(n=st.integers(8, 300), data=st.data(), alpha=st.floats(1e-4, 1.0))
def test_equals_the_exact_combinatorial_count(n, data, alpha):
    k = data.draw(st.integers(8, n))
    assert log10_false_alarms(n, k, alpha) == pytest.approx(_exact_log10_nfa(n, k, alpha), abs=1e-9, rel=1e-8)


@settings(max_examples=100, deadline=None)
@given(n=st.integers(9, 400), data=st.data(), alpha=st.floats(1e-3, 0.5))
def test_more_inliers_are_less_likely_by_chance_more_matches_more(n, data, alpha):
    k = data.draw(st.integers(8, n - 1))
    # one more inlier among the same matches multiplies NFA by (n - k) / (k - 6) * alpha
    step = log10_false_alarms(n, k + 1, alpha) - log10_false_alarms(n, k, alpha)
    ratio = Fraction(n - k, k + 1) * Fraction(k + 1, k - 6) * Fraction(alpha)
    assert step == pytest.approx(math.log10(ratio), abs=1e-9)
    # the same inliers among more matches: more ways to find them by chance
    assert log10_false_alarms(n + 1, k, alpha) > log10_false_alarms(n, k, alpha)


def test_degenerate_counts_are_never_significant():
    for n, k in [(7, 7), (20, 7), (20, 0), (5, 5), (10, 11)]:
        assert log10_false_alarms(n, k, 0.01) == math.inf


def _texture(h=192, w=240, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 4, w // 4), dtype=np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


@pytest.mark.parametrize("ex", [SiftExtractor(), OrbExtractor()], ids=["sift", "orb"])
def test_true_geometry_passes_random_matches_do_not(ex):
    img = _texture()
    a = ex.extract(img)
    same = verify_pair(a, ex.extract(np.ascontiguousarray(img[5:, 11:])), max_false_alarms=1.0)
    assert same.accepted and same.log10_nfa < -10
    other = verify_pair(a, ex.extract(_texture(seed=99)), max_false_alarms=1.0)
    assert not other.accepted and (other.n_inliers == 0 or other.log10_nfa > 0)


def test_the_bound_only_ever_removes_acceptances():
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 200, (120, 2)).astype(np.float32)
    desc = rng.integers(0, 256, (120, 32), dtype=np.uint8)
    kp = np.column_stack([pts, np.full(120, 7.0, np.float32), np.zeros(120, np.float32)])
    a = Features(kp, desc, True)
    # b: the first 60 points moved by a translation (a true geometry), the rest shuffled
    pts_b = pts.copy()
    pts_b[:60] += np.float32([3.0, 1.5])
    pts_b[60:] = rng.uniform(0, 200, (60, 2)).astype(np.float32)
    b = Features(np.column_stack([pts_b, kp[:, 2:]]), desc.copy(), True)
    plain = verify_pair(a, b, min_inliers=8)
    assert plain.accepted and plain.n_inliers >= 60
    for bound in (1e-30, 1e-6, 1.0, 1e6):
        bounded = verify_pair(a, b, min_inliers=8, max_false_alarms=bound)
        assert bounded.n_inliers == plain.n_inliers and bounded.log10_nfa == plain.log10_nfa
        assert bounded.accepted == (plain.accepted and plain.log10_nfa <= math.log10(bound))
    # a tiny enough bound refuses even this geometry
    assert not verify_pair(a, b, min_inliers=8, max_false_alarms=10.0 ** (plain.log10_nfa - 1)).accepted


@pytest.mark.parametrize("bad", [0, -1, float("nan"), float("inf"), "1", True])
def test_bad_bounds_are_refused_in_one_line(bad):
    f = Features.empty(32, True)
    with pytest.raises((TypeError, ValueError)) as err:
        verify_pair(f, f, max_false_alarms=bad)
    assert "max_false_alarms" in str(err.value) and "\n" not in str(err.value)


def test_config_key_reaches_the_detector():
    from fabplace.evaluation.protocol import build_detector, build_fabmap
    from fabplace.training import load_models

    models = load_models()
    for text, want in (("none", None), ("1", 1.0), ("0.01", 0.01)):
        cfg = resolve_config([f"loop_closure.max_false_alarms={text}"])
        det = build_detector(build_fabmap(models.tree, cfg, models.training_observations), cfg)
        assert det.max_false_alarms == want
    with pytest.raises(ValueError, match="max_false_alarms"):
        resolve_config(["loop_closure.max_false_alarms=0"])


def test_evidence_is_ln_one_over_nfa_of_accepted_geometries_only():
    from fabplace.geometry import GeometricCheck

    ok = GeometricCheck(60, 40, True, 40 / 60, -12.5)
    assert ok.evidence == pytest.approx(12.5 * math.log(10.0), rel=1e-15)
    assert GeometricCheck(60, 40, False, 40 / 60, -12.5).evidence == 0.0  # rejected
    assert GeometricCheck(10, 7, True, 0.7).evidence == 0.0  # bound undefined (inf)
    assert GeometricCheck(60, 25, True, 25 / 60, 3.0).evidence == pytest.approx(-3.0 * math.log(10.0))
