"""Fuzzing the openFABMAP readers (OpenCV FileStorage YAML / XML / JSON, plain-text results).

Generated matrix nodes whose ``rows`` / ``cols`` / ``dt`` / ``data`` disagree or are of the
wrong type, missing nodes, damaged and truncated files, random text. Each case gives the
object the reader promises or a one-line FormatError naming the file, never a cv2.error.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace import openfabmap_io as ofio
from fabplace.chow_liu import ChowLiuTree
from fabplace.vocabulary import Vocabulary
from helpers import DAMAGE, damaged

RNG = np.random.RandomState(0)
X = (RNG.rand(30, 5) < 0.4).astype(np.uint8)

READERS = {
    ofio.VOCABULARY_NODE: ofio.read_vocabulary,
    ofio.TREE_NODE: ofio.read_chow_liu_tree,
    ofio.BOW_NODE: ofio.read_bow_descriptors,
    ofio.RESULTS_NODE: ofio.read_results,
}


def _use(node, obj):
    if node == ofio.VOCABULARY_NODE:
        assert obj.words_.dtype == np.float32 and obj.words_.ndim == 2
        obj.quantize(np.zeros((1, obj.descriptor_size_), np.float32))
    elif node == ofio.TREE_NODE:
        assert obj.to_openfabmap().shape == (4, obj.n_words_)
        assert obj.degenerate_words().size == 0
    elif node == ofio.BOW_NODE:
        assert obj.dtype == np.uint8 and obj.ndim == 2
    else:
        assert obj.shape[1] == obj.shape[0] + 1 and np.isfinite(obj).all()


class _Files(dict):
    def __repr__(self):
        return f"<{len(self)} valid files>"


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """(node, suffix) -> bytes of a valid file."""
    d = tmp_path_factory.mktemp("valid_ofm")
    tree = ChowLiuTree().fit(X)
    voc = Vocabulary.from_words(RNG.rand(3, 4).astype(np.float32))
    post = np.zeros((3, 4))
    post[:, 0] = 1.0
    out = _Files()
    for suffix in (".yml", ".xml", ".json"):
        for node, write in ((ofio.VOCABULARY_NODE, lambda p: ofio.write_vocabulary(p, voc)),
                            (ofio.TREE_NODE, lambda p: ofio.write_chow_liu_tree(p, tree)),
                            (ofio.BOW_NODE, lambda p: ofio.write_bow_descriptors(p, X[:4])),
                            (ofio.RESULTS_NODE, lambda p: ofio.write_results(p, post))):
            p = write(d / f"{node}{suffix}")
            _use(node, READERS[node](p))
            out[node, suffix] = p.read_bytes()
    return out


def _read(fuzz_check, tmp_path_factory, node, suffix, raw):
    path = tmp_path_factory.getbasetemp() / f"fuzzed_{node}{suffix}"
    path.write_bytes(raw)
    obj = fuzz_check(READERS[node], path)
    if obj is not None:
        _use(node, obj)


NODES = sorted(READERS)
KEYS = [(n, s) for s in (".yml", ".xml", ".json") for n in NODES]


_SYNTAX = st.sampled_from([b"[", b"]", b"{", b"}", b":", b"<", b">", b"\"", b"-1", b"1e999",
                           b"nan", b"\x00", b"\n", b"rows: 9", b"dt: q"])


@pytest.mark.parametrize("key", KEYS, ids=[f"{n}{s}" for n, s in KEYS])
@settings(max_examples=60)
@given(DAMAGE, st.integers(0, 2**20), _SYNTAX, st.booleans())
def test_damaged_files(fuzz_check, tmp_path_factory, valid, key, damage, where, token, by_line):
    """Bytes damaged at random, a syntax token inserted, or a whole line deleted."""
    raw = valid[key]
    if by_line:
        lines = raw.split(b"\n")
        if damage[0] == "flip":
            lines.insert(where % len(lines), token)
        else:
            del lines[where % len(lines)]
        raw = b"\n".join(lines)
    else:
        raw = damaged(raw, damage)
    _read(fuzz_check, tmp_path_factory, key[0], key[1], raw)


_NUMBER = (st.integers(-5, 5) | st.floats(allow_nan=True, allow_infinity=True, width=32)
           | st.sampled_from([0.0, 1.0, 0.5, 0.01, 0.99, 2.0, -0.0]))
_TOKEN = st.sampled_from(["a", "''", "[]", "{}", "1e999", "-.inf", ".nan", "0x10", "~", "!!str 1"])


@st.composite
def _yaml_matrix(draw):
    """A YAML ``!!opencv-matrix`` node with independently drawn header and data."""
    node = draw(st.sampled_from(NODES + ["Other"]))
    rows = draw(st.integers(-2, 6) | st.sampled_from([2**31 - 1, 10**9, 4]) | _TOKEN)
    cols = draw(st.integers(-2, 6) | st.sampled_from([2**31 - 1, 10**9, 5]) | _TOKEN)
    dt = draw(st.sampled_from(["f", "d", "u", "c", "w", "s", "i", "h", "q", "3f", "2d", "x",
                               "", "ff", "'d'"]))
    values = draw(st.lists(_NUMBER, max_size=30))
    if values and draw(st.integers(0, 4)) == 0:  # one value that is not a number
        values[draw(st.integers(0, len(values) - 1))] = draw(_TOKEN)
    parts = {"rows": f"   rows: {rows}\n", "cols": f"   cols: {cols}\n", "dt": f"   dt: {dt}\n",
             "data": "   data: [ " + ", ".join(str(v) for v in values) + " ]\n"}
    for k in draw(st.lists(st.sampled_from(sorted(parts)), max_size=2, unique=True)):
        del parts[k]
    body = "".join(parts.values())
    tag = draw(st.sampled_from(["!!opencv-matrix", "!!opencv-matrix", "", "!!opencv-nd-matrix"]))
    return node, f"%YAML:1.0\n---\n{node}: {tag}\n{body}"


@settings(max_examples=800)
@given(_yaml_matrix(), st.sampled_from(NODES))
def test_generated_yaml_nodes(fuzz_check, tmp_path_factory, doc, reader_node):
    """rows/cols that disagree with the data, unknown dt codes, missing keys, wrong types."""
    _, text = doc
    _read(fuzz_check, tmp_path_factory, reader_node, ".yml", text.encode())


def test_generated_yaml_can_be_valid(tmp_path):
    """The generator is not only producing garbage: a consistent node reads back exactly."""
    text = ("%YAML:1.0\n---\nBOWImageDescs: !!opencv-matrix\n   rows: 2\n   cols: 3\n   dt: f\n"
            "   data: [ 0., 1., 2., 0., 0., 0.5 ]\n")
    (tmp_path / "b.yml").write_text(text)
    np.testing.assert_array_equal(ofio.read_bow_descriptors(tmp_path / "b.yml"),
                                  [[0, 1, 1], [0, 0, 1]])


@settings(max_examples=100)
@given(st.binary(max_size=120) | st.text(max_size=120).map(str.encode),
       st.sampled_from([".yml", ".xml", ".json", ".yml.gz", ".yaml"]), st.sampled_from(NODES))
def test_random_content(fuzz_check, tmp_path_factory, raw, suffix, node):
    _read(fuzz_check, tmp_path_factory, node, suffix, raw)


_CELL = (st.floats(allow_nan=True, allow_infinity=True).map(repr)
         | st.sampled_from(["0", "1", "0.5", "-0", "1e-3", "x", "", "1,0", "nan"]))


@settings(max_examples=250)
@given(st.lists(st.lists(_CELL, max_size=5), max_size=6), st.booleans())
def test_text_results(fuzz_check, tmp_path_factory, rows, latin1):
    text = "\n".join(" ".join(r) for r in rows)
    path = tmp_path_factory.getbasetemp() / "fuzzed_results.txt"
    path.write_bytes(text.encode("latin-1" if latin1 else "utf-8", "replace") + b"\xff" * latin1)
    P = fuzz_check(ofio.read_text_results, path)
    if P is not None:
        assert P.shape == (len(P), len(P) + 1) and np.isfinite(P).all()
