"""Fuzzing ``batch.load_observation_matrix`` in every format it reads.

``.npy`` (random arrays of every dtype, pickled object arrays, damaged headers and bytes),
fabplace ``.npz`` observation files, openFABMAP ``BOWImageDescs`` in ``.yml`` / ``.xml`` /
``.json`` (optionally gzipped) and unknown files. Each case gives a uint8 0/1 matrix or a
one-line FormatError naming the file.
"""
from __future__ import annotations

import gzip
import io as _pyio
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from fabplace.batch import load_observation_matrix
from fabplace.io import save_observations
from fabplace.openfabmap_io import write_bow_descriptors
from helpers import DAMAGE, damaged

RNG = np.random.RandomState(0)
X = (RNG.rand(6, 9) < 0.4).astype(np.uint8)


class _Bytes(dict):
    def __repr__(self):
        return f"<{len(self)} valid files>"


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """suffix -> bytes of a valid observation file holding X."""
    d = tmp_path_factory.mktemp("valid_obs")
    out = _Bytes()
    buf = _pyio.BytesIO()
    np.save(buf, X.astype(np.float32) * 3)
    out[".npy"] = buf.getvalue()
    out[".npz"] = save_observations(d / "o.npz", X).read_bytes()
    for suffix in (".yml", ".xml", ".json", ".yml.gz"):
        out[suffix] = write_bow_descriptors(d / f"o{suffix}", X).read_bytes()
    for suffix, raw in out.items():
        p = d / f"check{suffix}"
        p.write_bytes(raw)
        np.testing.assert_array_equal(load_observation_matrix(p), X)
    return out


def _load(fuzz_check, tmp_path_factory, suffix, raw):
    path = tmp_path_factory.getbasetemp() / f"fuzzed_obs{suffix}"
    path.write_bytes(raw)
    M = fuzz_check(load_observation_matrix, path)
    if M is not None:
        assert M.dtype == np.uint8 and M.ndim == 2 and (M.size == 0 or M.max() <= 1)
    return M


SUFFIXES = [".npy", ".npz", ".yml", ".xml", ".json", ".yml.gz"]


@pytest.mark.parametrize("suffix", SUFFIXES)
@settings(max_examples=150)
@given(DAMAGE)
def test_damaged_bytes(fuzz_check, tmp_path_factory, valid, suffix, damage):
    _load(fuzz_check, tmp_path_factory, suffix, damaged(valid[suffix], damage))


ARRAYS = hnp.arrays(
    st.sampled_from([np.bool_, np.int8, np.uint8, np.int16, np.uint32, np.int64, np.uint64,
                     np.float16, np.float32, np.float64, ">f4", np.complex128, "<U3", "S2",
                     "m8[s]", np.dtype([("a", "<i4"), ("b", "<f8")])]),
    hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
)


@settings(max_examples=400)
@given(ARRAYS, st.booleans())
def test_random_npy_arrays(fuzz_check, tmp_path_factory, arr, fortran):
    buf = _pyio.BytesIO()
    np.save(buf, np.asfortranarray(arr) if fortran else arr)
    M = _load(fuzz_check, tmp_path_factory, ".npy", buf.getvalue())
    if M is not None:  # accepted: exactly the numeric 2-D, finite, non-negative ones
        assert arr.ndim == 2 and arr.dtype.kind in "biuf"
        np.testing.assert_array_equal(M, arr > 0)


@settings(max_examples=20)
@given(st.lists(st.integers() | st.text(max_size=3) | st.none(), min_size=1, max_size=4))
def test_pickled_object_npy_is_refused(fuzz_check, tmp_path_factory, items):
    buf = _pyio.BytesIO()
    arr = np.empty((1, len(items)), dtype=object)
    arr[0, :] = items
    np.save(buf, arr, allow_pickle=True)
    assert _load(fuzz_check, tmp_path_factory, ".npy", buf.getvalue()) is None


_HEADER = re.compile(rb"\{.*?\}", re.S)
_FIELDS = st.sampled_from(["'descr': '<f4'", "'fortran_order': False", "'shape': (6, 9)"])
_VALUES = st.sampled_from([
    "'descr': '|O'", "'descr': '<q8'", "'descr': [('a', '<f4')]", "'descr': '<f4' + 1",
    "'shape': (9999999999, 9999999999)", "'shape': (-1, 9)", "'shape': (6.5, 9)",
    "'shape': (7, 9)", "'shape': (6,)", "'shape': ()", "'shape': ((((((((1,),),),),),),)",
    "'shape': (" + "(" * 300 + ")" * 300 + ")", "'fortran_order': 'yes'", "'fortran_order': True",
    "'shape': 10**100", "'shape': (1, 2**63)", "'extra': 1, 'shape': (6, 9)", "'sh\\xff': 1",
]) | st.text(max_size=20)


@settings(max_examples=400)
@given(_FIELDS, _VALUES)
def test_npy_header_fields(fuzz_check, tmp_path_factory, valid, field, value):
    """numpy's .npy header is a Python literal: feed its parser malformed ones."""
    raw = valid[".npy"]
    m = _HEADER.search(raw)
    header = m.group(0).decode("latin-1").replace(field, value)
    new = header.encode("latin-1", "replace")
    # keep numpy's header length field consistent, so the parser sees the new text
    pad = (64 - (10 + len(new) + 1) % 64) % 64
    body = new + b" " * pad + b"\n"
    data_start = m.end() + raw[m.end():].index(b"\n") + 1
    raw = raw[:8] + len(body).to_bytes(2, "little") + body + raw[data_start:]
    _load(fuzz_check, tmp_path_factory, ".npy", raw)


@settings(max_examples=160)
@given(st.binary(max_size=200), st.sampled_from([".npy", ".npz", ".yml", ".yaml.gz", ".xml",
                                                 ".json", ".txt", ".csv", ""]))
def test_random_files(fuzz_check, tmp_path_factory, raw, suffix):
    if suffix.endswith(".gz") and raw[:1] == b"x":
        raw = gzip.compress(raw[1:])  # also valid gzip around garbage
    _load(fuzz_check, tmp_path_factory, suffix, raw)
