"""Tests for fabplace.vocabulary and the Hamming kernels (against numpy references)."""
import pickle
import zipfile

import numpy as np
import pytest

from fabplace._kernels import hamming as hk
from fabplace.exceptions import FormatError, NotFittedError
from fabplace.vocabulary import (
    Vocabulary,
    _euclidean_nearest,
    _k_majority,
    _pack_words,
    _unpack_words,
)


# ----------------------------------------------------------------------------- references
def ref_euclidean_nearest(x, words):
    d = ((x[:, None, :].astype(np.float64) - words[None].astype(np.float64)) ** 2).sum(-1)
    return np.argmin(d, axis=1)


def ref_hamming_matrix(x, words):
    bx = np.unpackbits(x, axis=1).astype(bool)
    bw = np.unpackbits(words, axis=1).astype(bool)
    return (bx[:, None, :] != bw[None, :, :]).sum(-1)


def ref_hamming_nearest(x, words):
    return np.argmin(ref_hamming_matrix(x, words), axis=1)


def ref_majority(x, labels, old_words):
    """Bitwise majority per cluster; ties keep the old bit; empty clusters keep the old word."""
    bits = np.unpackbits(x, axis=1).astype(np.int64)
    old = np.unpackbits(old_words, axis=1)
    new = old.copy()
    for c in range(old_words.shape[0]):
        members = bits[labels == c]
        m = members.shape[0]
        if m == 0:
            continue
        twice = 2 * members.sum(axis=0)
        new[c] = np.where(twice > m, 1, np.where(twice < m, 0, old[c]))
    return np.packbits(new.astype(np.uint8), axis=1)


def ref_k_majority(x, init_words, max_iter):
    """Pure-numpy k-majority with the same empty-cluster rule as the library."""
    words = init_words.copy()
    prev = None
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        dm = ref_hamming_matrix(x, words)
        labels = np.argmin(dm, axis=1)
        dists = dm[np.arange(len(x)), labels]
        sizes = np.bincount(labels, minlength=len(words))
        order = np.argsort(-dists, kind="stable")
        for j, p in zip(np.flatnonzero(sizes == 0), order):
            if dists[p] <= 0:
                break
            words[j] = x[p]
            labels[p] = j
            dists[p] = 0
        if prev is not None and np.array_equal(labels, prev):
            break
        words = ref_majority(x, labels, words)
        prev = labels
    dm = ref_hamming_matrix(x, words)
    return words, np.argmin(dm, axis=1), int(dm.min(axis=1).sum()), n_iter


def _fitted(words, metric):
    """A Vocabulary with hand-made words (for known-answer quantisation tests)."""
    voc = Vocabulary(n_words=len(words), metric=metric)
    voc.words_ = np.ascontiguousarray(words)
    voc.n_words_ = len(words)
    voc.metric_ = metric
    voc.descriptor_size_ = words.shape[1]
    return voc


def _blobs(n_centres=6, per=40, d=16, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 10, (n_centres, d))
    x = np.concatenate([c + rng.normal(0, 0.5, (per, d)) for c in centres]).astype(np.float32)
    return x, centres


def _binary_clusters(n_centres=8, per=50, n_bytes=32, flip=0.05, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.integers(0, 256, (n_centres, n_bytes), dtype=np.uint8)
    cb = np.unpackbits(centres, axis=1)
    pts = []
    for c in cb:
        flips = rng.random((per, c.size)) < flip
        pts.append(np.packbits(np.where(flips, 1 - c, c).astype(np.uint8), axis=1))
    x = np.concatenate(pts)
    return x[rng.permutation(len(x))], centres


@pytest.fixture(scope="module")
def sift_like():
    return np.random.default_rng(1).random((600, 128)).astype(np.float32) * 100


@pytest.fixture(scope="module")
def orb_like():
    return np.random.default_rng(2).integers(0, 256, (600, 32), dtype=np.uint8)


# ----------------------------------------------------------------------------- kernels
def test_popcount_known_values():
    vals = np.array([0, 1, 3, 255, 2**63, 2**64 - 1, 0x5555555555555555], dtype=np.uint64)
    for v in vals:
        assert hk._popcount64(v) == bin(int(v)).count("1")


@pytest.mark.parametrize("n_bytes", [32, 8, 5, 61])
def test_hamming_nearest_kernel_equals_reference(n_bytes):
    rng = np.random.default_rng(n_bytes)
    x = rng.integers(0, 256, (150, n_bytes), dtype=np.uint8)
    words = rng.integers(0, 256, (40, n_bytes), dtype=np.uint8)
    words[7] = words[3]  # exact tie: the lower index must win
    x[:5] = words[3]
    x64, w64 = _pack_words(x), _pack_words(words)
    labels = np.empty(len(x), np.int64)
    dists = np.empty(len(x), np.int64)
    hk._hamming_nearest(x64, w64, labels, dists)
    dm = ref_hamming_matrix(x, words)
    np.testing.assert_array_equal(labels, np.argmin(dm, axis=1))
    np.testing.assert_array_equal(dists, dm.min(axis=1))
    assert np.all(labels[:5] == 3)
    full = np.empty((len(x), len(words)), np.int64)
    hk._hamming_distances(x64, w64, full)
    np.testing.assert_array_equal(full, dm)
    # The parallel build and the interpreted source agree with the serial build.
    lp, dp = np.empty_like(labels), np.empty_like(dists)
    hk._hamming_nearest_parallel(x64, w64, lp, dp)
    np.testing.assert_array_equal(lp, labels)
    li, di = np.empty_like(labels[:10]), np.empty_like(dists[:10])
    py_nearest = getattr(hk._hamming_nearest, "py_func", hk._hamming_nearest)
    py_nearest(x64[:10], w64, li, di)
    np.testing.assert_array_equal(li, labels[:10])


def test_pack_unpack_roundtrip():
    x = np.random.default_rng(0).integers(0, 256, (9, 13), dtype=np.uint8)
    np.testing.assert_array_equal(_unpack_words(_pack_words(x), 13), x)


def test_majority_kernel_equals_reference():
    rng = np.random.default_rng(5)
    x = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    k = 9
    labels = rng.integers(0, k - 1, len(x)).astype(np.int64)  # cluster k-1 stays empty
    labels[:4] = 0
    old = rng.integers(0, 256, (k, 32), dtype=np.uint8)
    counts = np.zeros(k, np.int64)
    new64 = hk._majority_update(_pack_words(x), labels, _pack_words(old), counts)
    expected = ref_majority(x, labels, old)
    np.testing.assert_array_equal(_unpack_words(new64, 32), expected)
    np.testing.assert_array_equal(counts, np.bincount(labels, minlength=k))
    np.testing.assert_array_equal(_unpack_words(new64, 32)[k - 1], old[k - 1])
    # Tie case: two members differing everywhere -> the old word is kept bit for bit.
    pair = np.array([[0x00] * 32, [0xFF] * 32], np.uint8)
    lab = np.zeros(2, np.int64)
    keep = rng.integers(0, 256, (1, 32), dtype=np.uint8)
    out = hk._majority_update(_pack_words(pair), lab, _pack_words(keep), np.zeros(1, np.int64))
    np.testing.assert_array_equal(_unpack_words(out, 32), keep)
    # The interpreted source gives the same answer.
    py_majority = getattr(hk._majority_update, "py_func", hk._majority_update)
    py = py_majority(_pack_words(x[:30]), labels[:30], _pack_words(old), counts.copy())
    np.testing.assert_array_equal(
        _unpack_words(py, 32), ref_majority(x[:30], labels[:30], old)
    )


def test_k_majority_loop_equals_reference():
    x, _ = _binary_clusters(n_centres=6, per=30, flip=0.2, seed=3)
    rng = np.random.default_rng(0)
    k = 10
    init = x[rng.choice(len(x), k, replace=False)].copy()
    init[9] = init[8]  # duplicate centre -> an empty cluster that must be re-seeded
    words64, labels, inertia, n_iter = _k_majority(_pack_words(x), _pack_words(init), 50)
    rw, rl, ri, rn = ref_k_majority(x, init, 50)
    np.testing.assert_array_equal(_unpack_words(words64, 32), rw)
    np.testing.assert_array_equal(labels, rl)
    assert inertia == ri and n_iter == rn


def test_kmeanspp_seeding_properties():
    x, _ = _binary_clusters(n_centres=5, per=20, flip=0.02, seed=4)
    x64 = _pack_words(x)
    u = np.random.default_rng(1).random(5)
    idx = hk._kmeanspp_hamming(x64, 5, 0, u)
    py_seed = getattr(hk._kmeanspp_hamming, "py_func", hk._kmeanspp_hamming)
    np.testing.assert_array_equal(idx, py_seed(x64, 5, 0, u))
    assert idx[0] == 0
    # Well-separated clusters: D^2 seeding picks one point from each cluster.
    dm = ref_hamming_matrix(x[idx], x[idx])
    assert dm[np.triu_indices(5, 1)].min() > 60


# ----------------------------------------------------------------------------- fit
def test_fit_binary_recovers_clusters():
    x, centres = _binary_clusters()
    voc = Vocabulary(8, random_state=0).fit(x)
    assert voc.metric_ == "hamming" and voc.words_.dtype == np.uint8
    assert voc.words_.shape == (8, 32) and voc.descriptor_size_ == 32 and voc.n_words_ == 8
    got = {w.tobytes() for w in voc.words_}
    assert got == {c.tobytes() for c in centres}


def test_fit_float_recovers_blobs():
    x, centres = _blobs()
    voc = Vocabulary(6, random_state=0, n_init=3).fit(x)
    assert voc.metric_ == "euclidean" and voc.words_.dtype == np.float32
    d = np.sqrt(((voc.words_[:, None].astype(float) - centres[None]) ** 2).sum(-1))
    assert sorted(np.argmin(d, axis=1)) == list(range(6))
    assert d.min(axis=1).max() < 1.0


@pytest.mark.parametrize("kind", ["sift", "orb"])
def test_fit_deterministic_for_seed(kind, sift_like, orb_like):
    x = sift_like if kind == "sift" else orb_like
    a = Vocabulary(20, random_state=7, max_descriptors=400).fit(x)
    b = Vocabulary(20, random_state=7, max_descriptors=400).fit(x)
    np.testing.assert_array_equal(a.words_, b.words_)
    c = Vocabulary(20, random_state=8, max_descriptors=400).fit(x)
    assert not np.array_equal(a.words_, c.words_)
    assert a.n_training_descriptors_ == 400


def test_fit_list_equals_concatenation(orb_like):
    parts = [orb_like[:100], orb_like[100:100], orb_like[100:]]
    a = Vocabulary(15, random_state=1).fit(parts)
    b = Vocabulary(15, random_state=1).fit(orb_like)
    np.testing.assert_array_equal(a.words_, b.words_)


def test_fit_errors(sift_like, orb_like):
    with pytest.raises(ValueError, match="at least as many"):
        Vocabulary(50).fit(sift_like[:49])
    bad = sift_like[:100].copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Vocabulary(10).fit(bad)
    bad[3, 4] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        Vocabulary(10).fit(bad)
    with pytest.raises(TypeError, match="hamming"):
        Vocabulary(10, metric="hamming").fit(sift_like)
    with pytest.raises(TypeError, match="euclidean"):
        Vocabulary(10, metric="euclidean").fit(orb_like)
    with pytest.raises(TypeError, match="dtype"):
        Vocabulary(10).fit(orb_like.astype(np.int32))
    with pytest.raises(ValueError, match="disagree on D"):
        Vocabulary(10).fit([orb_like[:50], orb_like[:50, :16]])
    with pytest.raises(ValueError, match="metric"):
        Vocabulary(10, metric="cosine").fit(sift_like)
    with pytest.raises(ValueError, match="max_descriptors"):
        Vocabulary(10, max_descriptors=5).fit(sift_like)
    with pytest.raises(ValueError, match="empty"):
        Vocabulary(10).fit([])


# ----------------------------------------------------------------------------- quantize
def test_quantize_euclidean_equals_brute_force(sift_like):
    voc = Vocabulary(30, random_state=0).fit(sift_like)
    q = np.random.default_rng(9).random((300, 128)).astype(np.float32) * 100
    labels = voc.quantize(q)
    assert labels.dtype == np.int64 and labels.shape == (300,)
    np.testing.assert_array_equal(labels, ref_euclidean_nearest(q, voc.words_))
    np.testing.assert_array_equal(voc.quantize(q.astype(np.float64)), labels)


def test_quantize_euclidean_exact_near_ties():
    # Large common offset + a few float32 ulps of noise: many exact ties and differences
    # far below the rounding error of |a|^2 - 2ab + |b|^2; brute force is exact here.
    rng = np.random.default_rng(0)
    base = np.float32(30000.0)
    ulp = np.spacing(base)
    words = (base + ulp * rng.integers(-2, 3, (25, 128))).astype(np.float32)
    q = (base + ulp * rng.integers(-2, 3, (400, 128))).astype(np.float32)
    expected = ref_euclidean_nearest(q, words)
    # The plain float64 expansion really does get some of these wrong ...
    w64, q64 = words.astype(np.float64), q.astype(np.float64)
    naive = (q64**2).sum(1)[:, None] - 2 * q64 @ w64.T + (w64**2).sum(1)[None]
    assert (np.argmin(naive, axis=1) != expected).any()
    # ... and quantisation must not.
    np.testing.assert_array_equal(_euclidean_nearest(q, words), expected)
    np.testing.assert_array_equal(_fitted(words, "euclidean").quantize(q), expected)


def test_quantize_ties_go_to_lowest_index():
    words = np.array([[5.0, 5.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]], np.float32)
    voc = _fitted(words, "euclidean")
    q = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.5]], np.float32)
    np.testing.assert_array_equal(voc.quantize(q), [1, 1, 1])


def test_quantize_hamming_equals_brute_force(orb_like):
    voc = Vocabulary(25, random_state=0).fit(orb_like)
    q = np.random.default_rng(10).integers(0, 256, (200, 32), dtype=np.uint8)
    np.testing.assert_array_equal(voc.quantize(q), ref_hamming_nearest(q, voc.words_))


def test_binary_vocabulary_uses_hamming_not_byte_euclidean():
    # Query byte 0b00000000. Word 0: 0b10000000 (Hamming 1, byte difference 128).
    # Word 1: 0b00000111 (Hamming 3, byte difference 7). Hamming says word 0.
    rest = np.random.default_rng(0).integers(0, 256, 31, dtype=np.uint8)
    w0 = np.concatenate([[0b10000000], rest]).astype(np.uint8)
    w1 = np.concatenate([[0b00000111], rest]).astype(np.uint8)
    q = np.concatenate([[0], rest]).astype(np.uint8)[None]
    words = np.stack([w0, w1])
    byte_euclid = ref_euclidean_nearest(q.astype(np.float32), words.astype(np.float32))
    assert byte_euclid[0] == 1  # the two metrics really disagree
    assert ref_hamming_nearest(q, words)[0] == 0
    voc = _fitted(words, "hamming")
    assert voc.quantize(q)[0] == 0


def test_quantize_validation(sift_like, orb_like):
    with pytest.raises(NotFittedError, match="fit"):
        Vocabulary(5).quantize(sift_like)
    voc = Vocabulary(10, random_state=0).fit(sift_like)
    with pytest.raises(ValueError, match="D=128 but descriptors have 32 columns"):
        voc.quantize(sift_like[:, :32])
    bad = sift_like[:5].copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        voc.quantize(bad)
    with pytest.raises(TypeError, match="euclidean"):
        voc.quantize(np.zeros((3, 128), np.uint8))
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        voc.quantize(sift_like[0])
    for empty in (np.zeros((0, 128), np.float32), np.zeros(0), np.zeros((0, 0))):
        out = voc.quantize(empty)
        assert out.shape == (0,) and out.dtype == np.int64
    vb = Vocabulary(10, random_state=0).fit(orb_like)
    with pytest.raises(TypeError, match="hamming"):
        vb.quantize(orb_like.astype(np.float32))
    with pytest.raises(ValueError, match="D=32"):
        vb.quantize(sift_like)


def test_transform(orb_like):
    voc = Vocabulary(20, random_state=0).fit(orb_like)
    images = [orb_like[:40], np.zeros((0, 32), np.uint8), orb_like[40:45], orb_like[45:200]]
    z = voc.transform(images)
    assert z.shape == (4, 20) and z.dtype == np.uint8
    for row, d in zip(z, images):
        expected = np.zeros(20, np.uint8)
        expected[ref_hamming_nearest(d, voc.words_) if len(d) else []] = 1
        np.testing.assert_array_equal(row, expected)
        np.testing.assert_array_equal(voc.transform_words(d), np.flatnonzero(expected))
    assert voc.transform([]).shape == (0, 20)
    assert voc.transform_words(orb_like[:0]).dtype == np.int64
    with pytest.raises(TypeError, match="list"):
        voc.transform(orb_like)


def test_quantize_accepts_features(orb_like):
    from fabplace.features import Features

    voc = Vocabulary(10, random_state=0).fit(orb_like)
    f = Features(np.zeros((50, 4), np.float32), orb_like[:50], binary=True)
    np.testing.assert_array_equal(voc.quantize(f), voc.quantize(orb_like[:50]))


# ----------------------------------------------------------------------------- persistence
@pytest.mark.parametrize("kind", ["sift", "orb"])
def test_save_load_roundtrip(kind, tmp_path, sift_like, orb_like):
    x = sift_like if kind == "sift" else orb_like
    voc = Vocabulary(20, random_state=3).fit(x)
    path = voc.save(tmp_path / "voc")
    assert path.suffix == ".npz"
    loaded = Vocabulary.load(path)
    assert loaded.words_.dtype == voc.words_.dtype
    assert loaded.words_.tobytes() == voc.words_.tobytes()
    assert (loaded.metric_, loaded.n_words_, loaded.descriptor_size_) == (
        voc.metric_, voc.n_words_, voc.descriptor_size_,
    )
    assert loaded.get_params() == voc.get_params()
    np.testing.assert_array_equal(loaded.quantize(x), voc.quantize(x))
    clone = pickle.loads(pickle.dumps(loaded))
    np.testing.assert_array_equal(clone.quantize(x), voc.quantize(x))


def test_load_is_one_binary_read_and_no_computation(tmp_path, monkeypatch):
    """Loading stays cheap for big vocabularies (checked by structure, not by a clock).

    The words are one binary array member of the archive, the JSON header does not grow
    with the vocabulary, and load neither refits nor quantises anything.
    """
    words = np.random.default_rng(0).random((2000, 128)).astype(np.float32)
    path = _fitted(words, "euclidean").save(tmp_path / "big.npz")
    small = _fitted(words[:20], "euclidean").save(tmp_path / "small.npz")
    sizes = {}
    for name, p in (("big", path), ("small", small)):
        with zipfile.ZipFile(p) as zf:
            members = {info.filename: info.file_size for info in zf.infolist()}
        assert set(members) == {"words.npy", "__header__.npy"}, members
        sizes[name] = members
    assert sizes["big"]["words.npy"] >= words.nbytes  # raw float32, not text
    # only the digits of n_words differ between the two headers
    assert abs(sizes["big"]["__header__.npy"] - sizes["small"]["__header__.npy"]) <= 8, sizes

    def forbidden(*args, **kwargs):
        raise AssertionError("Vocabulary.load must not compute on the words")

    for method in ("fit", "quantize", "transform"):
        monkeypatch.setattr(Vocabulary, method, forbidden)
    loaded = Vocabulary.load(path)
    assert loaded.words_.dtype == np.float32 and loaded.words_.flags.c_contiguous
    assert loaded.words_.tobytes() == words.tobytes()


def test_load_truncated_file_raises(tmp_path, orb_like):
    voc = Vocabulary(10, random_state=0).fit(orb_like)
    path = voc.save(tmp_path / "voc.npz")
    data = path.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError):
        Vocabulary.load(bad)
    with pytest.raises(FormatError):
        Vocabulary.load(tmp_path / "missing.npz")


def test_load_rejects_inconsistent_header(tmp_path):
    from fabplace import io

    words = np.zeros((4, 8), np.float32)
    path = io.save_npz(
        tmp_path / "v.npz", "vocabulary", {"words": words}, format_version=1,
        params={"metric": "hamming", "descriptor_size": 8, "n_words": 4},
    )
    with pytest.raises(FormatError, match="uint8"):
        Vocabulary.load(path)
    path = io.save_npz(
        tmp_path / "w.npz", "vocabulary", {"words": words}, format_version=1,
        params={"metric": "euclidean", "descriptor_size": 16, "n_words": 4},
    )
    with pytest.raises(FormatError, match="shape"):
        Vocabulary.load(path)


def test_save_before_fit_raises(tmp_path):
    with pytest.raises(NotFittedError):
        Vocabulary(3).save(tmp_path / "x.npz")
