"""Multiple assignment of descriptors to words (fabplace.assignment, Vocabulary.assign)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from fabplace import config as fconfig
from fabplace.assignment import ASSIGNMENTS, AssignmentRule, k_nearest_words, rule_from_config
from fabplace.encoder import ObservationEncoder
from fabplace.exceptions import FormatError
from fabplace.features import make_extractor
from fabplace.io import save_npz
from fabplace.vocabulary import Vocabulary

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- brute force
def _brute_distances(x, words, metric):
    """All (descriptor, word) distances: float64 squared Euclidean, or integer Hamming."""
    if metric == "hamming":
        xor = np.bitwise_xor(x[:, None, :], words[None, :, :])
        return np.unpackbits(xor, axis=2).sum(axis=2).astype(np.float64)
    diff = x.astype(np.float64)[:, None, :] - words.astype(np.float64)[None, :, :]
    return np.sum(diff * diff, axis=2)


def _brute_k_nearest(x, words, metric, k, ratio=None):
    """Per descriptor, the set of words it must set: sorted by (distance, index), first k,
    then the ratio rule on distances (squared for euclidean)."""
    d = _brute_distances(x, words, metric)
    out = []
    for i in range(x.shape[0]):
        order = sorted(range(words.shape[0]), key=lambda j: (d[i, j], j))[:k]
        if ratio is not None:
            r = ratio if metric == "hamming" else ratio * ratio
            order = [order[0]] + [j for j in order[1:] if d[i, j] <= r * d[i, order[0]]]
        out.append(order)
    return out


def _as_lists(labels):
    return [[int(v) for v in row if v >= 0] for row in labels]


@st.composite
def _problem(draw, metric):
    """Descriptors and words with many exact ties: small integer values."""
    n_words = draw(st.integers(1, 12))
    n = draw(st.integers(0, 15))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.RandomState(seed)
    if metric == "hamming":
        dim = draw(st.sampled_from([1, 4, 32]))
        words = rng.randint(0, 256, (n_words, dim)).astype(np.uint8)
        x = rng.randint(0, 256, (n, dim)).astype(np.uint8)
        if n and draw(st.booleans()):  # descriptors equal to words: distance 0
            x[: min(n, n_words)] = words[: min(n, n_words)]
    else:
        dim = draw(st.integers(1, 6))
        hi = draw(st.sampled_from([2, 5, 1000]))
        words = rng.randint(-hi, hi + 1, (n_words, dim)).astype(np.float32)
        x = rng.randint(-hi, hi + 1, (n, dim)).astype(np.float32)
    k = draw(st.integers(1, n_words))
    ratio = draw(st.one_of(st.none(), st.floats(1.0, 3.0)))
    return x, words, k, ratio


# ----------------------------------------------------------------------------- k nearest
@pytest.mark.parametrize("metric", ["euclidean", "hamming"])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_each_descriptor_gets_exactly_its_k_nearest_words(metric, data):
    x, words, k, _ = data.draw(_problem(metric))
    labels = k_nearest_words(x, words, metric, k)
    assert labels.shape == (x.shape[0], k)
    assert _as_lists(labels) == _brute_k_nearest(x, words, metric, k)


@pytest.mark.parametrize("metric", ["euclidean", "hamming"])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_ratio_rule_matches_brute_force(metric, data):
    x, words, k, ratio = data.draw(_problem(metric))
    got = _as_lists(k_nearest_words(x, words, metric, k, ratio))
    assert got == _brute_k_nearest(x, words, metric, k, ratio)


@pytest.mark.parametrize("metric", ["euclidean", "hamming"])
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_k1_and_first_column_equal_hard_quantisation(metric, data):
    x, words, k, _ = data.draw(_problem(metric))
    voc = Vocabulary.from_words(words, metric=metric)
    hard = voc.quantize(x)
    np.testing.assert_array_equal(k_nearest_words(x, words, metric, 1)[:, 0], hard)
    np.testing.assert_array_equal(k_nearest_words(x, words, metric, k)[:, 0], hard)


def test_float32_near_ties_resolve_exactly():
    # words closer together than float32 resolves at this magnitude: only the exact float64
    # differences order them, as the brute force does
    rng = np.random.RandomState(3)
    base = rng.randn(1, 16) * 1e3
    words = np.vstack([base + rng.randn(1, 16) * s for s in (1e-4, 2e-4, 3e-4, 1.0, 1e-4)])
    words = words.astype(np.float32)
    x = (base + rng.randn(40, 16) * 1e-4).astype(np.float32)
    for k in (1, 2, 3, 5):
        assert _as_lists(k_nearest_words(x, words, "euclidean", k)) == \
            _brute_k_nearest(x, words, "euclidean", k)


def test_huge_magnitudes_use_the_float64_ranking():
    rng = np.random.RandomState(4)
    words = (rng.randn(20, 8) * 1e17).astype(np.float32)
    x = (rng.randn(30, 8) * 1e17).astype(np.float32)
    assert _as_lists(k_nearest_words(x, words, "euclidean", 3)) == \
        _brute_k_nearest(x, words, "euclidean", 3)


def test_many_rows_cross_chunks():
    # more rows than one chunk of the search: chunk borders must not change anything
    rng = np.random.RandomState(5)
    words = rng.randn(1500, 4).astype(np.float32)
    x = rng.randn(3000, 4).astype(np.float32)
    labels = k_nearest_words(x, words, "euclidean", 2)
    d = _brute_distances(x, words, "euclidean")
    ref = np.argsort(d, axis=1, kind="stable")[:, :2]
    np.testing.assert_array_equal(labels, ref)


# ----------------------------------------------------------------------------- vocabulary
def _float_vocab(rule=None, n_words=30, dim=8, seed=0):
    words = np.random.RandomState(seed).randn(n_words, dim).astype(np.float32)
    return Vocabulary.from_words(words, assignment=rule)


@pytest.mark.parametrize("metric", ["euclidean", "hamming"])
def test_transform_sets_the_union_of_each_descriptors_words(metric):
    rng = np.random.RandomState(1)
    if metric == "hamming":
        words = rng.randint(0, 256, (25, 32)).astype(np.uint8)
        images = [rng.randint(0, 256, (n, 32)).astype(np.uint8) for n in (7, 0, 12)]
    else:
        words = rng.randn(25, 6).astype(np.float32)
        images = [rng.randn(n, 6).astype(np.float32) for n in (7, 0, 12)]
    rule = AssignmentRule("multiple", 3, 1.3)
    voc = Vocabulary.from_words(words, metric=metric, assignment=rule)
    hard = Vocabulary.from_words(words, metric=metric)
    obs = voc.transform(images)
    obs_hard = hard.transform(images)
    for i, x in enumerate(images):
        want = sorted({j for row in _brute_k_nearest(x, words, metric, 3, 1.3) for j in row})
        assert np.flatnonzero(obs[i]).tolist() == want
        assert voc.transform_words(x).tolist() == want
    assert (obs >= obs_hard).all()  # a superset of the hard observation
    assert obs.sum() > obs_hard.sum()  # and here strictly larger: the option does something


def test_multiple_with_k1_is_hard():
    rng = np.random.RandomState(2)
    images = [rng.randn(n, 8).astype(np.float32) for n in (5, 9)]
    hard = _float_vocab()
    one = _float_vocab(AssignmentRule("multiple", 1))
    np.testing.assert_array_equal(one.transform(images), hard.transform(images))
    np.testing.assert_array_equal(one.assign(images[0]), hard.quantize(images[0])[:, None])


def test_vocabulary_save_load_keeps_the_rule(tmp_path):
    voc = _float_vocab(AssignmentRule("multiple", 3, 1.2))
    back = Vocabulary.load(voc.save(tmp_path / "v.npz"))
    assert back.assignment_rule == AssignmentRule("multiple", 3, 1.2)
    x = np.random.RandomState(0).randn(20, 8).astype(np.float32)
    np.testing.assert_array_equal(back.transform([x]), voc.transform([x]))


def test_vocabulary_file_without_the_rule_loads_as_hard(tmp_path):
    voc = _float_vocab()
    params = {"metric": "euclidean", "descriptor_size": 8, "n_words": 30,
              "descriptor_dtype": "float32", "estimator_params": {"n_words": 30}}
    path = save_npz(tmp_path / "old.npz", "vocabulary", {"words": voc.words_}, format_version=1,
                    params=params)
    assert Vocabulary.load(path).assignment_rule == AssignmentRule()


def test_vocabulary_file_with_a_bad_rule_is_a_format_error(tmp_path):
    voc = _float_vocab()
    params = {"metric": "euclidean", "descriptor_size": 8, "n_words": 30,
              "estimator_params": {"n_words": 30, "assignment": "multiple", "assignment_k": 99}}
    path = save_npz(tmp_path / "bad.npz", "vocabulary", {"words": voc.words_}, format_version=1,
                    params=params)
    with pytest.raises(FormatError, match="assignment_k"):
        Vocabulary.load(path)


def _sift_encoder(rule=None):
    words = np.random.RandomState(0).rand(40, 128).astype(np.float32)
    return ObservationEncoder(make_extractor("sift"), Vocabulary.from_words(words, assignment=rule))


def test_encoder_save_load_keeps_the_rule(tmp_path):
    enc = _sift_encoder(AssignmentRule("multiple", 2, 1.5))
    back = ObservationEncoder.load(enc.save(tmp_path / "e.npz"))
    assert back.vocabulary.assignment_rule == AssignmentRule("multiple", 2, 1.5)
    assert back.get_config() == enc.get_config()


def test_hard_encoder_header_is_unchanged_and_shipped_bundle_loads_as_hard(tmp_path):
    enc = _sift_encoder()
    assert "assignment" not in enc.get_config()["vocabulary"]  # old fingerprints stay valid
    shipped = ObservationEncoder.load(ROOT / "vocab" / "bow.encoder.npz")  # written before the rule
    assert shipped.vocabulary.assignment_rule == AssignmentRule()


def test_encoder_with_a_bad_saved_rule_is_a_format_error(tmp_path):
    enc = _sift_encoder(AssignmentRule("multiple", 2))
    cfg = enc.get_config()
    cfg["vocabulary"]["assignment"] = {"assignment": "multiple", "k": 0, "ratio": None}
    path = save_npz(tmp_path / "e.npz", "observation_encoder", {"words": enc.vocabulary.words_},
                    format_version=1, params=cfg)
    with pytest.raises(FormatError, match="assignment k"):
        ObservationEncoder.load(path)


def test_encoded_image_words_follow_the_rule():
    rng = np.random.RandomState(7)
    img = (rng.rand(120, 160) * 255).astype(np.uint8)
    img = np.kron(img[::8, ::8], np.ones((8, 8), np.uint8))  # blocky: SIFT finds corners
    hard, multi = _sift_encoder(), _sift_encoder(AssignmentRule("multiple", 2))
    h, m = hard.encode(img), multi.encode(img)
    assert m.features.descriptors.shape[0] > 0
    want = sorted({j for row in _brute_k_nearest(m.features.descriptors, multi.vocabulary.words_,
                                                 "euclidean", 2) for j in row})
    assert m.words.tolist() == want and np.flatnonzero(m.bits).tolist() == want
    assert set(h.words.tolist()) <= set(m.words.tolist())


# ----------------------------------------------------------------------------- bad settings
@pytest.mark.parametrize("kwargs, exc, text", [
    ({"assignment": "soft"}, ValueError, "assignment"),
    ({"assignment": "multiple", "assignment_k": 0}, ValueError, "assignment k"),
    ({"assignment": "multiple", "assignment_k": 17}, ValueError, "assignment k"),
    ({"assignment": "multiple", "assignment_k": 2.0}, TypeError, "assignment k"),
    ({"assignment": "multiple", "assignment_k": True}, TypeError, "assignment k"),
    ({"assignment": "multiple", "assignment_ratio": 0.5}, ValueError, "assignment ratio"),
    ({"assignment": "multiple", "assignment_ratio": float("nan")}, ValueError, "assignment ratio"),
])
def test_bad_settings_are_refused_in_one_line(kwargs, exc, text):
    voc = _float_vocab()
    voc.set_params(**kwargs)
    x = np.zeros((3, 8), np.float32)
    for call in (lambda: voc.transform([x]), lambda: voc.transform_words(x),
                 lambda: voc.fit(np.random.RandomState(0).randn(40, 8))):
        with pytest.raises(exc, match=text) as info:
            call()
        assert "\n" not in str(info.value)


def test_k_larger_than_the_vocabulary_is_refused():
    with pytest.raises(ValueError, match="exceeds the vocabulary's 3 words"):
        k_nearest_words(np.zeros((1, 2), np.float32), np.zeros((3, 2), np.float32), "euclidean", 4)


def test_config_keys_are_typed_and_match_the_choices():
    assert tuple(fconfig.SCHEMA["words"]["assignment"].choices) == ASSIGNMENTS
    cfg = fconfig.resolve_config(["words.assignment=multiple", "words.k=3", "words.ratio=1.2"])
    assert rule_from_config(cfg, AssignmentRule()) == AssignmentRule("multiple", 3, 1.2)
    assert rule_from_config(fconfig.resolve_config([]), AssignmentRule("multiple", 2)) == \
        AssignmentRule("multiple", 2)  # none = the encoder's own
    for bad in ("words.k=0", "words.k=2.5", "words.ratio=0.9", "words.assignment=soft"):
        with pytest.raises(fconfig.ConfigError, match="words."):
            fconfig.resolve_config([bad])


def test_evaluation_copy_leaves_the_callers_encoder_alone():
    from fabplace.evaluation.run import with_assignment

    enc = _sift_encoder()
    cfg = fconfig.resolve_config(["words.assignment=multiple", "words.k=3"])
    out = with_assignment(enc, cfg)
    assert out.vocabulary.assignment_rule == AssignmentRule("multiple", 3)
    assert enc.vocabulary.assignment_rule == AssignmentRule()
    assert with_assignment(enc, fconfig.resolve_config([])) is enc


def test_evaluation_reports_the_assignment_used(tmp_path):
    import cv2

    from fabplace.evaluation.runners import extraction_report

    rng = np.random.RandomState(8)
    paths = []
    for i in range(2):
        img = np.kron((rng.rand(15, 20) * 255).astype(np.uint8), np.ones((8, 8), np.uint8))
        paths.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(paths[-1]), img)
    for rule, text in ((None, "hard"), (AssignmentRule("multiple", 3, 1.2), "multiple (k=3, ratio 1.2)")):
        enc = _sift_encoder(rule)
        feats = [enc.extractor.extract(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in paths]
        assert extraction_report(enc, paths, feats)["word_assignment"] == text
