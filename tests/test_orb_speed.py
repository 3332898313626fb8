"""The fast ORB path gives exactly the answers of the slow one.

* ``ratio_matches_hamming`` (numba, geometry.py) equals OpenCV's ``BFMatcher(NORM_HAMMING)``
  k=2 matches + Lowe's ratio test (the previous implementation), including tie-heavy inputs;
* the Hamming kernels (transposed, vectorisable distance rows) equal numpy brute force, in
  their compiled, parallel and interpreted builds;
* on real lip6 frames with the shipped ORB bundle, the word lookup equals brute force and the
  online detector's results are the same, field by field, with the old matcher swapped back in.
"""
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace import geometry
from fabplace._kernels import hamming as hk
from fabplace.features import Features
from fabplace.geometry import ratio_matches_hamming, verify_pair

LIP6 = Path(__file__).resolve().parents[2] / "shared" / "data" / "lip6-outdoor" / "images"


def opencv_ratio_matches(da, db, ratio):
    """The previous implementation: OpenCV's brute-force Hamming k=2 matches, Lowe's test."""
    q, t = [], []
    for pair in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False).knnMatch(da, db, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            q.append(pair[0].queryIdx)
            t.append(pair[0].trainIdx)
    return np.asarray(q, dtype=np.int64), np.asarray(t, dtype=np.int64)


_POPCOUNT8 = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1).astype(np.int64)


def hamming_matrix(a, b):
    """Brute-force Hamming distances between the rows of two uint8 arrays, (n_a, n_b) int64."""
    out = np.empty((a.shape[0], b.shape[0]), np.int64)
    for i in range(a.shape[0]):  # row by row: bounded memory for ORB-sized inputs
        out[i] = _POPCOUNT8[a[i] ^ b].sum(axis=1)
    return out


def words64(d):
    """uint8 (n, B) -> uint64 (n, ceil(B/8)), zero padded (what the kernels take)."""
    n, b = d.shape
    buf = np.zeros((n, -(-b // 8) * 8), np.uint8)
    buf[:, :b] = d
    return buf.view(np.uint64)


def descriptors(rng, n, n_bytes, low_entropy):
    if low_entropy:  # few distinct bit patterns: many exact ties between distances
        return rng.choice(np.array([0, 1, 3, 255], np.uint8), size=(n, n_bytes))
    return rng.integers(0, 256, (n, n_bytes), dtype=np.uint8)


@settings(max_examples=60, deadline=None)
@given(n_a=st.integers(0, 40), n_b=st.integers(0, 40), n_bytes=st.sampled_from([1, 5, 8, 32, 61]),
       ratio=st.sampled_from([0.5, 0.7, 0.8, 0.95, 1.0]), low_entropy=st.booleans(),
       seed=st.integers(0, 2**31 - 1))
def test_ratio_matches_equal_opencv(n_a, n_b, n_bytes, ratio, low_entropy, seed):
    rng = np.random.default_rng(seed)
    da = descriptors(rng, n_a, n_bytes, low_entropy)
    db = descriptors(rng, n_b, n_bytes, low_entropy)
    q, t = ratio_matches_hamming(da, db, ratio)
    assert q.dtype == t.dtype == np.int64
    if n_a and n_b:
        q_ref, t_ref = opencv_ratio_matches(da, db, ratio)
    else:  # OpenCV refuses empty inputs; no match is the only answer
        q_ref = t_ref = np.zeros(0, np.int64)
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(t, t_ref)


def test_ratio_matches_real_size_equals_opencv():
    # ORB-sized: 1000 x 1000 descriptors of 32 bytes, near-duplicates so that many pass
    rng = np.random.default_rng(3)
    da = rng.integers(0, 256, (1000, 32), dtype=np.uint8)
    flips = np.packbits(rng.random((1000, 256)) < 0.1, axis=1)
    db = np.concatenate([da[rng.permutation(1000)[:600]] ^ flips[:600], flips[600:]])
    q, t = ratio_matches_hamming(da, db, 0.8)
    q_ref, t_ref = opencv_ratio_matches(da, db, 0.8)
    assert q.size > 300  # the test means something: many matches pass
    np.testing.assert_array_equal(q, q_ref)
    np.testing.assert_array_equal(t, t_ref)


def test_ratio_matches_bad_input():
    a = np.zeros((3, 32), np.uint8)
    with pytest.raises(ValueError, match="descriptor sizes differ"):
        ratio_matches_hamming(a, np.zeros((3, 16), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        ratio_matches_hamming(a.astype(np.float32), a)
    with pytest.raises(ValueError, match="ratio"):
        ratio_matches_hamming(a, a, 1.5)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 150), k=st.integers(0, 90), n_bytes=st.sampled_from([1, 8, 13, 32]),
       low_entropy=st.booleans(), seed=st.integers(0, 2**31 - 1))
def test_hamming_kernels_equal_brute_force(n, k, n_bytes, low_entropy, seed):
    rng = np.random.default_rng(seed)
    x = descriptors(rng, n, n_bytes, low_entropy)
    c = descriptors(rng, k, n_bytes, low_entropy)
    X, C = words64(x), words64(c)
    dm = hamming_matrix(x, c) if n and k else np.zeros((n, k), np.int64)
    builds = [hk._hamming_nearest, hk._hamming_nearest_parallel, hk._hamming_nearest.py_func]
    for kernel in builds:
        labels, dists = np.empty(n, np.int64), np.empty(n, np.int64)
        kernel(X, C, labels, dists)
        if k:
            np.testing.assert_array_equal(labels, dm.argmin(axis=1))  # argmin: lowest index on ties
            np.testing.assert_array_equal(dists, dm.min(axis=1))
        else:
            assert np.all(labels == -1)
    for kernel in (hk._hamming_two_nearest, hk._hamming_two_nearest.py_func):
        best, d1, d2 = (np.empty(n, np.int64) for _ in range(3))
        kernel(X, C, best, d1, d2)
        if k:
            srt = np.sort(dm, axis=1)
            np.testing.assert_array_equal(best, dm.argmin(axis=1))
            np.testing.assert_array_equal(d1, srt[:, 0])
            np.testing.assert_array_equal(d2, srt[:, 1] if k >= 2 else np.full(n, 1 << 62))
        else:
            assert np.all(best == -1)


@pytest.mark.parametrize("n", [0, 1, 2, 7, 64, 65, 129])
@pytest.mark.parametrize("k", [1, 2, 3, 40])
def test_256_bit_paths_equal_brute_force_interpreted_and_compiled(n, k):
    """The W = 4 fast paths (two rows per pass, packed keys), interpreted and compiled, against
    the distance matrix: odd row counts (the last row paired with itself), chunk borders, one
    or two centres, and tied minima (duplicated centres and rows on a centre)."""
    rng = np.random.default_rng(1000 * n + k)
    x = descriptors(rng, n, 32, True)
    c = descriptors(rng, k, 32, True)
    if k >= 3:
        c[2] = c[0]  # a tie between centres 0 and 2: 0 wins, d2 == d1
        x[: min(n, 3)] = c[0]
    X, C = words64(x), words64(c)
    dm = hamming_matrix(x, c) if n else np.zeros((0, k), np.int64)
    Ct = np.ascontiguousarray(C.T)
    for rows in (hk._nearest_rows_256, hk._nearest_rows_256.py_func):
        labels, dists = np.full(n, -7, np.int64), np.full(n, -7, np.int64)
        rows(X, 0, n, Ct, labels, dists)
        np.testing.assert_array_equal(labels, dm.argmin(axis=1) if n else labels)
        np.testing.assert_array_equal(dists, dm.min(axis=1) if n else dists)
    if k < 2:
        return
    srt = np.sort(dm, axis=1)
    for two in (hk._two_nearest_rows_256, hk._two_nearest_rows_256.py_func):
        best, d1, d2 = (np.full(n, -7, np.int64) for _ in range(3))
        two(X, Ct, best, d1, d2)
        if n:
            np.testing.assert_array_equal(best, dm.argmin(axis=1))
            np.testing.assert_array_equal(d1, srt[:, 0])
            np.testing.assert_array_equal(d2, srt[:, 1])


def _orb_bundle():
    from fabplace.training import load_models

    return load_models(None, "orb")


needs_lip6 = pytest.mark.skipif(not LIP6.is_dir(), reason="needs ../shared/data/lip6-outdoor")


@pytest.fixture(scope="module")
def lip6_orb():
    """The first 60 lip6 frames through the shipped ORB bundle: (models, features, bits)."""
    models = _orb_bundle()
    enc = models.encoder
    paths = sorted(LIP6.glob("*.png"))[:60]
    feats = [enc.extractor.extract(enc.load_image(p)[0]) for p in paths]
    return models, feats


@needs_lip6
def test_word_lookup_on_lip6_equals_brute_force(lip6_orb):
    models, feats = lip6_orb
    vocab = models.encoder.vocabulary
    words = vocab.words_
    assert vocab.assignment == "hard"  # one word per descriptor: its nearest
    for f in feats[::15]:
        nearest = hamming_matrix(f.descriptors, words).argmin(axis=1)  # lowest index on ties
        np.testing.assert_array_equal(vocab.quantize(f.descriptors), nearest)
        np.testing.assert_array_equal(vocab.transform_words(f.descriptors), np.unique(nearest))


@needs_lip6
def test_verify_pair_on_lip6_equals_opencv_matcher(lip6_orb, monkeypatch):
    _, feats = lip6_orb
    pairs = [(i, j) for i in range(0, 60, 7) for j in (i + 1, i + 5, 59 - i) if j < 60 and j != i]
    fast = [verify_pair(feats[i], feats[j], min_inliers=40) for i, j in pairs]
    monkeypatch.setattr(geometry, "ratio_matches_hamming", opencv_ratio_matches)
    slow = [verify_pair(feats[i], feats[j], min_inliers=40) for i, j in pairs]
    assert fast == slow
    assert any(c.n_inliers > 0 for c in fast)  # RANSAC ran on some pairs


@needs_lip6
def test_detector_on_lip6_identical_with_old_matcher(lip6_orb, monkeypatch):
    """Online detections on 60 lip6 frames: the fast matcher changes no answer."""
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import build_detector, build_fabmap

    models, feats = lip6_orb
    # a short window and eager verification, so that many frames are verified
    cfg = resolve_config(["loop_closure.min_inliers=40", "loop_closure.window=5",
                          "loop_closure.geometric_verification=true"])
    bits = [models.encoder.encode_features(f).bits for f in feats]

    def run():
        det = build_detector(build_fabmap(models.tree, cfg, models.training_observations), cfg)
        return [det.process(b, features=f) for b, f in zip(bits, feats)]

    fast = run()
    monkeypatch.setattr(geometry, "ratio_matches_hamming", opencv_ratio_matches)
    slow = run()
    assert sum(r.geometric is not None for r in fast) >= 40
    for a, b in zip(fast, slow):
        assert (a.best_place, a.accepted, a.geometric, a.consistent) == \
               (b.best_place, b.accepted, b.geometric, b.consistent)
        assert a.probability == b.probability and a.score == b.score
        np.testing.assert_array_equal(a.log_posterior, b.log_posterior)


def test_verify_pair_binary_features_without_matches():
    # fewer than two train features: rejected before any matching (no OpenCV call needed)
    rng = np.random.default_rng(0)
    kp = rng.random((5, 4)).astype(np.float32) * 100
    a = Features(kp, rng.integers(0, 256, (5, 32), dtype=np.uint8), True)
    b = Features(kp[:1], rng.integers(0, 256, (1, 32), dtype=np.uint8), True)
    check = verify_pair(a, b)
    assert (check.n_matches, check.n_inliers, check.accepted) == (0, 0, False)


@needs_lip6
def test_pairs_with_fewer_matches_than_min_inliers_skip_ransac_and_decide_the_same(lip6_orb, monkeypatch):
    """A pair with fewer ratio-test matches than ``min_inliers`` cannot pass, so RANSAC is not
    run on it; every decision equals the one RANSAC's inlier count gives (``min_inliers=0``
    runs RANSAC on every pair with >= 8 matches and leaves the decision to the count)."""
    _, feats = lip6_orb
    pairs = [(i, j) for i in range(0, 60, 3) for j in (i + 1, i + 4, 59 - i) if j < 60 and j != i]
    full = [verify_pair(feats[i], feats[j], min_inliers=0) for i, j in pairs]
    calls = []
    real = cv2.findFundamentalMat

    def spy(pts_a, *args):
        calls.append(len(pts_a))
        return real(pts_a, *args)

    monkeypatch.setattr(geometry.cv2, "findFundamentalMat", spy)
    for need in (20, 40):
        calls.clear()
        checks = [verify_pair(feats[i], feats[j], min_inliers=need) for i, j in pairs]
        few = [f.n_matches < need for f in full]
        assert any(few) and not all(few)  # both kinds of pair are present
        assert [c.accepted for c in checks] == [f.n_inliers >= need and f.n_matches >= 8 for f in full]
        assert [c.n_matches for c in checks] == [f.n_matches for f in full]
        for c, f, skipped in zip(checks, full, few):
            assert c.n_inliers == (0 if skipped else f.n_inliers)  # the same RANSAC otherwise
        assert len(calls) == sum(not s and f.n_matches >= 8 for s, f in zip(few, full))
        assert min(calls) >= need

