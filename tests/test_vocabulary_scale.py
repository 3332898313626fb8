"""Scaling paths of fabplace.vocabulary: the k-means tree option and the float32 exact search.

References are brute-force float64 nearest-word searches and direct sums of squared distances.
"""
import numpy as np
import pytest

import fabplace.vocabulary as vmod
from fabplace.vocabulary import Vocabulary, _euclidean_nearest, _euclidean_nearest_f64


def ref_nearest(x, words):
    d = ((x[:, None, :].astype(np.float64) - words[None].astype(np.float64)) ** 2).sum(-1)
    return np.argmin(d, axis=1)


def ref_inertia(x, words):
    d = ((x[:, None, :].astype(np.float64) - words[None].astype(np.float64)) ** 2).sum(-1)
    return float(d.min(axis=1).sum())


def _blobs(n_centres, per, d, seed, spread=10.0, noise=0.3):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, spread, (n_centres, d))
    x = (np.repeat(centres, per, axis=0) + rng.normal(0, noise, (n_centres * per, d)))
    return x[rng.permutation(len(x))].astype(np.float32), centres


@pytest.fixture(scope="module")
def sift_like():
    """Clustered, non-negative 128-D descriptors with uneven cluster sizes (SIFT-like)."""
    rng = np.random.default_rng(0)
    centres = rng.gamma(0.6, 25.0, (150, 128))
    sizes = rng.zipf(1.6, 150).clip(1, 200)
    x = np.repeat(centres, sizes, axis=0) + rng.normal(0, 8.0, (sizes.sum(), 128))
    return np.maximum(x, 0).astype(np.float32)


# ----------------------------------------------------------------------------- k-means tree
def test_hierarchical_deterministic_and_seeded(sift_like):
    kw = dict(algorithm="hierarchical", n_init=2)
    a = Vocabulary(60, random_state=3, **kw).fit(sift_like)
    b = Vocabulary(60, random_state=3, **kw).fit(sift_like)
    c = Vocabulary(60, random_state=4, **kw).fit(sift_like)
    np.testing.assert_array_equal(a.words_, b.words_)
    assert a.inertia_ == b.inertia_ and a.n_iter_ == b.n_iter_
    assert not np.array_equal(a.words_, c.words_)
    assert a.words_.shape == (60, 128) and a.words_.dtype == np.float32
    assert a.n_words_ == 60 and a.metric_ == "euclidean"
    assert np.isfinite(a.words_).all()


def test_hierarchical_inertia_is_to_the_exact_nearest_word(sift_like):
    voc = Vocabulary(40, algorithm="hierarchical", branching=4, random_state=0).fit(sift_like)
    assert voc.inertia_ == pytest.approx(ref_inertia(sift_like, voc.words_), rel=1e-9)
    # three levels (4^3 >= 40) still give exactly n_words distinct-enough words
    assert len(np.unique(voc.words_, axis=0)) == 40


def test_hierarchical_quality_close_to_flat_kmeans():
    x, centres = _blobs(36, 40, 16, seed=1)
    tree = Vocabulary(36, algorithm="hierarchical", random_state=0).fit(x)
    flat = Vocabulary(36, random_state=0).fit(x)
    # Every true blob centre has a word nearby, and the distortion is near the noise level
    d = np.sqrt(((tree.words_[:, None].astype(float) - centres[None]) ** 2).sum(-1))
    assert (d.min(axis=0) < 1.0).mean() >= 0.9
    noise_inertia = 0.3**2 * x.size
    assert tree.inertia_ < 3.0 * noise_inertia
    assert tree.inertia_ < 1.5 * flat.inertia_ + noise_inertia


def test_hierarchical_as_many_words_as_points():
    x, _ = _blobs(5, 4, 8, seed=2)  # 20 points -> 20 words: the points themselves
    voc = Vocabulary(20, algorithm="hierarchical", random_state=0).fit(x)
    assert sorted(map(bytes, voc.words_)) == sorted(map(bytes, x))
    assert voc.inertia_ == 0.0


def test_hierarchical_quantize_exact_and_saved(sift_like, tmp_path):
    voc = Vocabulary(50, algorithm="hierarchical", random_state=1).fit(sift_like)
    base = sift_like[::3]
    q = base + np.random.default_rng(5).normal(0, 4, base.shape).astype(np.float32)
    np.testing.assert_array_equal(voc.quantize(q), ref_nearest(q, voc.words_))
    back = Vocabulary.load(voc.save(tmp_path / "voc"))
    assert back.get_params() == voc.get_params() and back.algorithm == "hierarchical"
    np.testing.assert_array_equal(back.quantize(q), voc.quantize(q))


def test_share_words_properties():
    rng = np.random.default_rng(0)
    for _ in range(300):
        b = int(rng.integers(1, 12))
        sizes = rng.integers(0, 50, b) * (rng.random(b) < 0.8)
        if sizes.sum() == 0:
            continue
        nonempty = int(np.count_nonzero(sizes))
        k = int(rng.integers(nonempty, sizes.sum() + 1))
        share = vmod._share_words(k, sizes)
        assert share.sum() == k
        assert np.all(share <= sizes) and np.all(share[sizes > 0] >= 1)
        assert np.all(share[sizes == 0] == 0)
        ideal = k * sizes / sizes.sum()
        if np.all(ideal[sizes > 0] >= 1) and np.all(np.ceil(ideal) <= sizes):
            assert np.all(np.abs(share - ideal) < 1.0)  # plain largest remainder


@pytest.mark.parametrize("params, exc, match", [
    ({"algorithm": "kd-tree"}, ValueError, "algorithm"),
    ({"algorithm": "hierarchical", "branching": 1}, ValueError, "branching"),
    ({"algorithm": "hierarchical", "branching": 2.5}, TypeError, "branching"),
])
def test_hierarchical_validation(params, exc, match, sift_like):
    with pytest.raises(exc, match=match):
        Vocabulary(10, **params).fit(sift_like)


def test_hierarchical_rejects_binary_descriptors():
    x = np.random.default_rng(0).integers(0, 256, (100, 32), dtype=np.uint8)
    with pytest.raises(ValueError, match="euclidean"):
        Vocabulary(10, algorithm="hierarchical").fit(x)


# ----------------------------------------------------------------------------- exact search
def test_float32_search_exact_on_ties_and_duplicates():
    rng = np.random.default_rng(3)
    words = rng.integers(-3, 4, (60, 24)).astype(np.float32)
    words[10] = words[3]  # duplicate word: the lower index must win
    mids = 0.5 * (words[rng.integers(0, 60, 200)] + words[rng.integers(0, 60, 200)])
    q = np.concatenate([words, mids, rng.integers(-3, 4, (300, 24))]).astype(np.float32)
    expected = ref_nearest(q, words)
    np.testing.assert_array_equal(_euclidean_nearest(q, words), expected)
    assert np.all(_euclidean_nearest(words[[3, 10]], words) == 3)
    # float64 queries that float32 cannot represent: still the float64 brute force
    q64 = q.astype(np.float64) + rng.normal(0, 1e-9, q.shape)
    np.testing.assert_array_equal(_euclidean_nearest(q64, words), ref_nearest(q64, words))


@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e4])
def test_float32_search_matches_float64_search(scale):
    rng = np.random.default_rng(int(np.log10(scale)) + 10)
    words = (rng.random((500, 128)) * scale).astype(np.float32)
    noise = rng.normal(0, 0.05 * scale, (2000, 128))
    q = (words[rng.integers(0, 500, 2000)] + noise).astype(np.float32)
    got = _euclidean_nearest(q, words)
    np.testing.assert_array_equal(got, _euclidean_nearest_f64(q, words))
    np.testing.assert_array_equal(got[:300], ref_nearest(q[:300], words))


def test_huge_values_fall_back_to_float64():
    rng = np.random.default_rng(4)
    words = rng.normal(0, 1e20, (30, 8))
    q = rng.normal(0, 1e20, (50, 8))
    np.testing.assert_array_equal(_euclidean_nearest(q, words), ref_nearest(q, words))


def test_single_word_vocabulary():
    q = np.random.default_rng(0).random((7, 5)).astype(np.float32)
    np.testing.assert_array_equal(_euclidean_nearest(q, q[:1]), np.zeros(7, np.int64))
