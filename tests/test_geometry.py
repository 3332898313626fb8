"""Tests for fabplace.geometry.verify_pair (RANSAC fundamental-matrix verification)."""
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace.features import Features, OrbExtractor, SiftExtractor
from fabplace.geometry import GeometricCheck, verify_pair
from fabplace.images import read_image

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LIP6 = DATA / "lip6-outdoor" / "images"
CORRIDOR = DATA / "corridor" / "reference"

EXTRACTORS = [SiftExtractor(), OrbExtractor()]
IDS = ["sift", "orb"]


def _lip6(index: int) -> np.ndarray:
    path = LIP6 / f"outdoor_kennedylong_{index:06d}.png"
    if not path.exists():
        pytest.skip(f"lip6-outdoor data not found at {LIP6}")
    return read_image(path)


def _texture(h=192, w=240, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 4, w // 4), dtype=np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def _check_consistent(res: GeometricCheck):
    assert 0 <= res.n_inliers <= res.n_matches
    assert res.accepted == (res.n_inliers >= 20)
    if res.n_matches:
        assert res.inlier_ratio == pytest.approx(res.n_inliers / res.n_matches)
    else:
        assert res.inlier_ratio == 0.0


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_image_vs_shifted_crop_accepted(ex):
    img = _lip6(0)
    a = ex.extract(img)
    b = ex.extract(img[8:, 8:])  # the same view, shifted by 8 px
    res = verify_pair(a, b)
    _check_consistent(res)
    assert res.accepted
    assert res.n_inliers >= 100
    assert res.inlier_ratio > 0.8


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_unrelated_images_rejected(ex):
    a = ex.extract(_lip6(0))
    far = verify_pair(a, ex.extract(_lip6(500)))
    _check_consistent(far)
    assert not far.accepted
    corridor = CORRIDOR / "0000000.jpg"
    if corridor.exists():
        res = verify_pair(a, ex.extract(read_image(corridor)))
        _check_consistent(res)
        assert not res.accepted


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_synthetic_shift_accepted_and_reproducible(ex):
    img = _texture()
    a = ex.extract(img)
    b = ex.extract(np.ascontiguousarray(img[5:, 11:]))
    r1 = verify_pair(a, b)
    r2 = verify_pair(a, b)
    assert r1 == r2
    assert r1.accepted and r1.n_inliers >= 50
    other = ex.extract(_texture(seed=99))
    assert not verify_pair(a, other).accepted


def test_inlier_count_matches_manual_pipeline():
    img = _texture()
    a = SiftExtractor().extract(img)
    b = SiftExtractor().extract(np.ascontiguousarray(img[3:, 7:]))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2)
    good = [m for m, n in knn if m.distance < 0.8 * n.distance]
    pa = np.float32([a.keypoints[m.queryIdx, :2] for m in good])
    pb = np.float32([b.keypoints[m.trainIdx, :2] for m in good])
    cv2.setRNGSeed(0)
    _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 3.0, 0.99, 2000)
    res = verify_pair(a, b)
    assert res.n_matches == len(good)
    assert res.n_inliers == int(mask.sum())


@pytest.mark.parametrize("ex", EXTRACTORS, ids=IDS)
def test_empty_and_tiny_features_not_accepted(ex):
    full = ex.extract(_texture())
    empty = Features.empty(ex.descriptor_size, ex.binary)
    one = Features(full.keypoints[:1], full.descriptors[:1], ex.binary)
    for a, b in [(empty, full), (full, empty), (empty, empty), (one, full), (full, one)]:
        res = verify_pair(a, b)
        assert res == GeometricCheck(0, 0, False, 0.0)


def test_fewer_than_eight_matches_not_accepted():
    full = SiftExtractor().extract(_texture())
    few = Features(full.keypoints[:5], full.descriptors[:5])
    res = verify_pair(few, full)
    assert res.n_matches == 5  # each of the 5 matches itself exactly
    assert not res.accepted and res.n_inliers == 0


def test_min_inliers_threshold():
    img = _texture()
    a = OrbExtractor().extract(img)
    b = OrbExtractor().extract(np.ascontiguousarray(img[4:, 4:]))
    base = verify_pair(a, b)
    assert base.n_inliers > 0
    assert verify_pair(a, b, min_inliers=base.n_inliers).accepted
    assert not verify_pair(a, b, min_inliers=base.n_inliers + 1).accepted


def test_mismatched_descriptor_kinds_raise():
    img = _texture()
    s, o = SiftExtractor().extract(img), OrbExtractor().extract(img)
    with pytest.raises(ValueError, match="binary"):
        verify_pair(s, o)
    f16 = Features(s.keypoints, s.descriptors[:, :16])
    with pytest.raises(ValueError, match="sizes differ"):
        verify_pair(s, f16)
    with pytest.raises(TypeError):
        verify_pair(s, s.descriptors)


@pytest.mark.parametrize(
    "kwargs",
    [{"ratio": 0.0}, {"ratio": 1.5}, {"min_inliers": -1}, {"ransac_threshold": 0},
     {"confidence": 1.0}, {"max_iters": 0}],
)
def test_bad_parameters(kwargs):
    f = SiftExtractor().extract(_texture())
    with pytest.raises(ValueError):
        verify_pair(f, f, **kwargs)
