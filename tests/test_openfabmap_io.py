"""openFABMAP FileStorage interoperability: round trips, hand-written files, bad files."""
import os
from pathlib import Path

import numpy as np
import pytest

from fabplace import openfabmap_io as ofio
from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import FormatError
from fabplace.fabmap import FabMap
from fabplace.vocabulary import Vocabulary
from helpers import OPENFABMAP_FIXTURE as FIXTURE
from helpers import random_tree

SUFFIXES = [".yml", ".yaml", ".xml", ".yml.gz"]


def tree_arrays(t):
    return [t.parent_, t.p_, t.p_given_parent_present_, t.p_given_parent_absent_]


def assert_same_tree(a, b):
    for x, y in zip(tree_arrays(a), tree_arrays(b)):
        np.testing.assert_array_equal(x, y)
        assert x.dtype == y.dtype


# ------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("suffix", SUFFIXES)
def test_tree_round_trip_bit_exact(tmp_path, suffix):
    tree = random_tree(57, seed=3)
    path = ofio.write_chow_liu_tree(tmp_path / f"tree{suffix}", tree)
    back = ofio.read_chow_liu_tree(path)
    assert_same_tree(tree, back)
    np.testing.assert_array_equal(back.to_openfabmap(), tree.to_openfabmap())


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_vocabulary_round_trip_bit_exact(tmp_path, suffix):
    rng = np.random.default_rng(1)
    # full-mantissa float32 values, with extremes, so any decimal rounding would show
    words = (rng.standard_normal((13, 128)) * 10.0 ** rng.integers(-8, 8, (13, 128))).astype(np.float32)
    words[0, :3] = [np.finfo(np.float32).max, np.finfo(np.float32).tiny,
                    np.finfo(np.float32).smallest_subnormal]
    voc = Vocabulary.from_words(words, metric="euclidean")
    back = ofio.read_vocabulary(ofio.write_vocabulary(tmp_path / f"vocab{suffix}", voc))
    assert back.words_.dtype == np.float32 and back.metric_ == "euclidean"
    assert back.words_.tobytes() == words.tobytes()
    desc = rng.standard_normal((40, 128)).astype(np.float32)
    np.testing.assert_array_equal(back.quantize(desc), voc.quantize(desc))


def test_negative_zero_becomes_zero(tmp_path):
    # OpenCV's writer prints -0.0 as "0."; the only value that is not bit-exact (documented)
    P = np.array([[-0.0, 1.0]])
    back = ofio.read_results(ofio.write_results(tmp_path / "r.yml", P))
    np.testing.assert_array_equal(back, P)
    assert not np.signbit(back[0, 0])


def test_vocabulary_writes_float32_node(tmp_path):
    import cv2

    words = np.random.default_rng(0).random((4, 128), dtype=np.float32)
    path = ofio.write_vocabulary(tmp_path / "v.yml", Vocabulary.from_words(words))
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    mat = fs.getNode("Vocabulary").mat()
    fs.release()
    assert mat.dtype == np.float32 and mat.shape == (4, 128)
    assert "dt: f" in path.read_text()


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_bow_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(2)
    Z = (rng.random((31, 77)) < 0.2).astype(np.uint8)
    path = ofio.write_bow_descriptors(tmp_path / f"bow{suffix}", Z)
    back = ofio.read_bow_descriptors(path)
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, Z)


def test_bow_counts_and_custom_node(tmp_path):
    import cv2

    counts = np.array([[0, 3, 1], [2, 0, 0]])
    path = ofio.write_bow_descriptors(tmp_path / "b.yml", counts, node="TestImageDescs")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    raw = fs.getNode("TestImageDescs").mat()
    fs.release()
    assert raw.dtype == np.float32
    np.testing.assert_array_equal(raw, (counts > 0).astype(np.float32))
    np.testing.assert_array_equal(ofio.read_bow_descriptors(path, node="TestImageDescs"),
                                  (counts > 0).astype(np.uint8))
    with pytest.raises(FormatError, match="has no node 'BOWImageDescs'"):
        ofio.read_bow_descriptors(path)


def test_bow_empty_keeps_word_count(tmp_path):
    back = ofio.read_bow_descriptors(ofio.write_bow_descriptors(tmp_path / "e.yml",
                                                                np.zeros((0, 9))))
    assert back.shape == (0, 9) and back.dtype == np.uint8


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_results_round_trip_bit_exact(tmp_path, suffix):
    rng = np.random.default_rng(4)
    n = 12
    P = rng.random((n, n + 1))
    P /= P.sum(axis=1, keepdims=True)
    P[0, 1] = 1e-300
    back = ofio.read_results(ofio.write_results(tmp_path / f"res{suffix}", P))
    assert back.dtype == np.float64
    assert back.tobytes() == P.tobytes()


def test_results_empty(tmp_path):
    back = ofio.read_results(ofio.write_results(tmp_path / "r.yml", np.zeros((0, 1))))
    assert back.shape == (0, 1)


# ------------------------------------------------------------------- hand-written files
HAND_TREE = np.array([
    [1.0, 1.0, 1.0],        # word 1 is the root (its own parent)
    [0.3, 0.6, 0.2],
    [0.55, 0.6, 0.125],
    [0.1, 0.6, 0.35],
])

HAND_TREE_YML = """%YAML:1.0
ChowLiuTree: !!opencv-matrix
   rows: 4
   cols: 3
   dt: d
   data: [ 1., 1., 1., 3.0000000000000000e-01, 6.0e-01, 0.2,
       0.55, 0.6, 1.25e-01, 0.1, 0.6, 0.35 ]
"""


def test_hand_written_tree_is_read(tmp_path):
    path = tmp_path / "tree.yml"
    path.write_text(HAND_TREE_YML)
    tree = ofio.read_chow_liu_tree(path)
    np.testing.assert_array_equal(tree.parent_, [1, -1, 1])
    np.testing.assert_array_equal(tree.p_, HAND_TREE[1])
    np.testing.assert_array_equal(tree.p_given_parent_present_, HAND_TREE[2])
    np.testing.assert_array_equal(tree.p_given_parent_absent_, HAND_TREE[3])
    assert_same_tree(tree, ChowLiuTree.from_openfabmap(HAND_TREE))


@pytest.mark.parametrize("model", ["chow_liu", "naive_bayes"])
def test_hand_written_tree_gives_same_likelihoods(tmp_path, model):
    path = tmp_path / "tree.yml"
    path.write_text(HAND_TREE_YML)
    Z = np.array([[b >> k & 1 for k in range(3)] for b in range(8)], dtype=np.uint8)
    places = Z[[1, 6, 7]]
    ll = []
    for tree in (ofio.read_chow_liu_tree(path), ChowLiuTree.from_openfabmap(HAND_TREE)):
        fm = FabMap(tree, p_obs_given_absent=0.0, model=model)
        fm.add(places)
        ll.append(fm.compare(Z))
    assert ll[0].shape == (8, 4) and np.isfinite(ll[0][:, 0]).all()
    np.testing.assert_array_equal(ll[0], ll[1])
    # the likelihoods depend on the tree: a different tree must change them
    other = HAND_TREE.copy()
    other[2, 0] = 0.9
    fm = FabMap(ChowLiuTree.from_openfabmap(other), p_obs_given_absent=0.0, model=model)
    fm.add(places)
    if model == "chow_liu":
        assert not np.array_equal(fm.compare(Z), ll[0])


def test_hand_written_vocabulary_and_bow(tmp_path):
    vpath = tmp_path / "vocab.yml"
    vpath.write_text("%YAML:1.0\n---\nVocabulary: !!opencv-matrix\n   rows: 2\n   cols: 3\n"
                     "   dt: f\n   data: [ 0., 1.5, -2., 3.25, 4., 5. ]\n")
    voc = ofio.read_vocabulary(vpath)
    np.testing.assert_array_equal(voc.words_, np.array([[0, 1.5, -2], [3.25, 4, 5]], np.float32))
    bpath = tmp_path / "bow.yml"
    bpath.write_text("%YAML:1.0\nBOWImageDescs: !!opencv-matrix\n   rows: 2\n   cols: 4\n"
                     "   dt: f\n   data: [ 0., 0.25, 0., 0.75, 1., 0., 0., 0. ]\n")
    np.testing.assert_array_equal(ofio.read_bow_descriptors(bpath), [[0, 1, 0, 1], [1, 0, 0, 0]])


# --------------------------------------------------------------------------- fixture
@pytest.mark.oracle
def test_fixture_tree_through_yaml(tmp_path):
    raw = np.load(FIXTURE / "tree.npy")
    expected = ChowLiuTree.from_openfabmap(raw)
    back = ofio.read_chow_liu_tree(ofio.write_chow_liu_tree(tmp_path / "tree.yml", expected))
    assert_same_tree(back, expected)
    np.testing.assert_array_equal(back.to_openfabmap(), raw)
    # and a file written directly from the raw openFABMAP matrix, as openFABMAP would
    import cv2

    fs = cv2.FileStorage(str(tmp_path / "raw.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("ChowLiuTree", raw)
    fs.release()
    assert_same_tree(ofio.read_chow_liu_tree(tmp_path / "raw.yml"), expected)


# -------------------------------------------------------------------------- bad files
def _yml(tmp_path, body, name="bad.yml"):
    path = tmp_path / name
    path.write_text("%YAML:1.0\n" + body)
    return path


def _matrix(node, rows, cols, dt, data):
    return (f"{node}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: {dt}\n"
            f"   data: [ {', '.join(map(str, data))} ]\n")


@pytest.mark.parametrize("reader", [ofio.read_vocabulary, ofio.read_chow_liu_tree,
                                    ofio.read_bow_descriptors, ofio.read_results])
def test_missing_file(tmp_path, reader):
    with pytest.raises(FormatError, match="no such file") as info:
        reader(tmp_path / "nope.yml")
    assert "nope.yml" in str(info.value)


def test_unparsable_file(tmp_path):
    path = _yml(tmp_path, "ChowLiuTree: [1, 2\n")
    with pytest.raises(FormatError, match="bad.yml"):
        ofio.read_chow_liu_tree(path)


def test_node_absent(tmp_path):
    path = _yml(tmp_path, _matrix("Tree", 4, 1, "d", [0, 0.5, 0.5, 0.5]))
    with pytest.raises(FormatError, match=r"bad\.yml has no node 'ChowLiuTree'"):
        ofio.read_chow_liu_tree(path)


def test_node_not_matrix(tmp_path):
    with pytest.raises(FormatError, match="not an !!opencv-matrix"):
        ofio.read_chow_liu_tree(_yml(tmp_path, "ChowLiuTree: 3\n"))


def test_tree_wrong_rows(tmp_path):
    path = _yml(tmp_path, _matrix("ChowLiuTree", 3, 2, "d", [1, 1, 0.5, 0.5, 0.5, 0.5]))
    with pytest.raises(FormatError, match=r"bad\.yml.*shape \(3, 2\).*4 rows"):
        ofio.read_chow_liu_tree(path)


def test_tree_wrong_dtype(tmp_path):
    path = _yml(tmp_path, _matrix("ChowLiuTree", 4, 1, "i", [0, 1, 1, 1]))
    with pytest.raises(FormatError, match=r"bad\.yml.*dtype int32"):
        ofio.read_chow_liu_tree(path)


@pytest.mark.parametrize("bad", [".nan", ".inf"])
def test_tree_nan(tmp_path, bad):
    path = _yml(tmp_path, _matrix("ChowLiuTree", 4, 1, "d", [0, bad, 0.5, 0.5]))
    with pytest.raises(FormatError, match=r"bad\.yml.*NaN"):
        ofio.read_chow_liu_tree(path)


@pytest.mark.parametrize("data", [[0, 1.5, 0.5, 0.5], [3, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, 0.5]])
def test_tree_invalid_values(tmp_path, data):
    path = _yml(tmp_path, _matrix("ChowLiuTree", 4, 1, "d", data))
    with pytest.raises(FormatError, match=r"bad\.yml.*not a valid tree"):
        ofio.read_chow_liu_tree(path)


def test_vocabulary_bad(tmp_path):
    with pytest.raises(FormatError, match="dtype float64"):
        ofio.read_vocabulary(_yml(tmp_path, _matrix("Vocabulary", 1, 2, "d", [0, 1])))
    with pytest.raises(FormatError, match="NaN"):
        ofio.read_vocabulary(_yml(tmp_path, _matrix("Vocabulary", 1, 2, "f", [0, ".nan"])))


def test_bow_bad(tmp_path):
    with pytest.raises(FormatError, match="dtype uint8"):
        ofio.read_bow_descriptors(_yml(tmp_path, _matrix("BOWImageDescs", 1, 2, "u", [0, 1])))
    with pytest.raises(FormatError, match="negative"):
        ofio.read_bow_descriptors(_yml(tmp_path, _matrix("BOWImageDescs", 1, 2, "f", [0, -1])))
    with pytest.raises(FormatError, match="NaN"):
        ofio.read_bow_descriptors(_yml(tmp_path, _matrix("BOWImageDescs", 1, 2, "f",
                                                          [0, ".nan"])))


def test_results_bad(tmp_path):
    with pytest.raises(FormatError, match=r"shape \(2, 2\)"):
        ofio.read_results(_yml(tmp_path, _matrix("Results", 2, 2, "d", [1, 0, 0, 1])))
    with pytest.raises(FormatError, match="dtype float32"):
        ofio.read_results(_yml(tmp_path, _matrix("Results", 1, 2, "f", [1, 0])))


def test_write_validation(tmp_path):
    with pytest.raises(ValueError, match=r"\(n, n \+ 1\)"):
        ofio.write_results(tmp_path / "r.yml", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        ofio.write_results(tmp_path / "r.yml", np.full((1, 2), np.nan))
    with pytest.raises(ValueError, match="NaN"):
        ofio.write_bow_descriptors(tmp_path / "b.yml", np.full((1, 2), np.nan))
    with pytest.raises(ValueError, match="2-D"):
        ofio.write_bow_descriptors(tmp_path / "b.yml", np.zeros(3))
    with pytest.raises(ValueError, match="unsupported file name ending"):
        ofio.write_chow_liu_tree(tmp_path / "tree.npy", random_tree(3, 0))
    with pytest.raises(TypeError):
        ofio.write_chow_liu_tree(tmp_path / "t.yml", HAND_TREE)
    hamming = Vocabulary.from_words(np.zeros((2, 32), np.uint8), metric="hamming")
    with pytest.raises(ValueError, match="euclidean"):
        ofio.write_vocabulary(tmp_path / "v.yml", hamming)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- atomicity
def test_write_goes_through_temp_file_with_same_suffix(tmp_path, monkeypatch):
    seen = []
    real_replace = os.replace

    def spy(src, dst):
        seen.append((Path(src), Path(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(ofio.os, "replace", spy)
    dst = tmp_path / "tree.yml.gz"
    ofio.write_chow_liu_tree(dst, random_tree(5, 1))
    (src, final), = seen
    assert final == dst and src.parent == dst.parent and src != dst
    assert src.name.endswith(".yml.gz") and not src.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["tree.yml.gz"]


def test_failed_write_keeps_old_file(tmp_path, monkeypatch):
    import cv2

    dst = ofio.write_chow_liu_tree(tmp_path / "tree.yml", random_tree(6, 2))
    before = dst.read_bytes()

    class Broken:
        FILE_STORAGE_WRITE = cv2.FILE_STORAGE_WRITE

        class FileStorage:
            def __init__(self, path, mode):
                self.fs = cv2.FileStorage(path, mode)
                self.fs.write("partial", np.zeros((1, 1)))

            def isOpened(self):
                return True

            def write(self, *args):
                raise RuntimeError("disk full")

            def release(self):
                self.fs.release()

    monkeypatch.setattr(ofio, "_cv2", lambda: Broken)
    with pytest.raises(RuntimeError, match="disk full"):
        ofio.write_chow_liu_tree(dst, random_tree(9, 3))
    assert dst.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["tree.yml"]
