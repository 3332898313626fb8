"""Fuzzing every ``.npz`` loader: byte flips, truncation, random headers, random arrays.

Small valid files are written once per module with the real ``save`` functions (a tree,
both kinds of vocabulary, an exact / sampled / LUT / FBO / FAB-MAP 2.0 map, an
observation matrix, an encoder); each generated case damages a copy and loads it. The
loader must return a working object (checked by using it) or raise a one-line
FabplaceError that names the file; any other exception fails.
"""
from __future__ import annotations

import copy
import io as _pyio
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.binarize import DescriptorBinarizer
from fabplace.chow_liu import ChowLiuTree
from fabplace.descriptors import make_descriptor
from fabplace.encoder import DescriptorGroup, ObservationEncoder
from fabplace.exceptions import NotFittedError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.fabmap_fast import FabMapFBO, FabMapLUT
from fabplace.features import make_extractor
from fabplace.io import HEADER_KEY, load_observations, save_observations
from fabplace.maps import load_map
from fabplace.vocabulary import Vocabulary

V = 10
RNG = np.random.RandomState(0)
X = (RNG.rand(40, V) < 0.3).astype(np.uint8)
Z = (RNG.rand(3, V) < 0.3).astype(np.uint8)


def _use_tree(t):
    assert t.log_joint(Z).shape == (3,)


def _use_map(m):
    z = Z[:, : m.n_words] if m.n_words <= V else np.zeros((3, m.n_words), np.uint8)
    try:
        out = m.compare(z)
    except NotFittedError:
        # a sampled new place whose training samples are not in the file: a state a saved
        # map can legitimately be in (add_training after loading)
        assert m.new_place == "sampled"
        return
    assert out.shape == (3, 1 + m.n_places)
    assert not np.isnan(out).any()


def _use_vocab(v):
    d = np.zeros((2, v.descriptor_size_), dtype=v.words_.dtype)
    assert v.quantize(d).shape == (2,)


def _use_obs(res):
    Xl, _ = res
    assert Xl.dtype == np.uint8 and Xl.ndim == 2 and (Xl.size == 0 or Xl.max() <= 1)


def _use_encoder(e):
    sl = e.group_slices()
    assert max(s.stop for s in sl.values()) == e.n_bits


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """name -> (bytes of a valid file, loader, check of the loaded object)."""
    d = tmp_path_factory.mktemp("valid")
    tree = ChowLiuTree().fit(X)
    out = {"tree": (tree.save(d / "tree.npz"), ChowLiuTree.load, _use_tree)}
    rng = np.random.RandomState(1)
    voc = Vocabulary.from_words(rng.rand(6, 4).astype(np.float32))
    out["vocab_euclidean"] = (voc.save(d / "ve.npz"), Vocabulary.load, _use_vocab)
    voc = Vocabulary.from_words(rng.randint(0, 256, (5, 4)).astype(np.uint8))
    out["vocab_hamming"] = (voc.save(d / "vh.npz"), Vocabulary.load, _use_vocab)
    for name, fm in (("map_exact", FabMap(tree)),
                     ("map_sampled", FabMap(tree, new_place="sampled", n_samples=5,
                                            random_state=3, p_obs_given_exists=np.full(V, 0.4))),
                     ("map_lut", FabMapLUT(tree, precision=4)),
                     ("map_fbo", FabMapFBO(tree, new_place="sampled", n_samples=6)),
                     ("map_fabmap2", FabMap2(tree, new_place="sampled", n_samples=5))):
        if fm.new_place == "sampled":
            fm.add_training(X[20:])
        fm.add(X[:4])
        fm.update_place(1, X[5])
        out[name] = (fm.save(d / f"{name}.npz"), load_map, _use_map)
    out["observations"] = (save_observations(d / "obs.npz", X[:7], params={"src": "fuzz"}),
                           load_observations, _use_obs)
    ext = make_extractor("orb")
    bvoc = Vocabulary.from_words(rng.randint(0, 256, (6, 32)).astype(np.uint8))
    binz = DescriptorBinarizer(n_bins=3).fit(rng.rand(30, 4))
    enc = ObservationEncoder(ext, bvoc, [DescriptorGroup(make_descriptor("colour", bins=2,
                                                                         channels="rg"), binz)])
    out["encoder"] = (enc.save(d / "enc.npz"), ObservationEncoder.load, _use_encoder)
    # every fixture must load and work before it is damaged
    for path, load, use in out.values():
        use(load(path))
    return _Files({k: (p.read_bytes(), load, use) for k, (p, load, use) in out.items()})


class _Files(dict):
    def __repr__(self):  # hypothesis prints the test's arguments on failure
        return f"<{len(self)} valid files>"


KINDS = ["tree", "vocab_euclidean", "vocab_hamming", "map_exact", "map_sampled", "map_lut",
         "map_fbo", "map_fabmap2", "observations", "encoder"]


def _check(fuzz_check, tmp_path_factory, files, kind, data: bytes):
    _, load, use = files[kind]
    path = tmp_path_factory.getbasetemp() / f"fuzzed_{kind}.npz"
    path.write_bytes(data)
    obj = fuzz_check(load, path)
    if obj is not None:
        use(obj)


def _npz_bytes(arrays: dict, header, compress=False) -> bytes:
    """An npz of ``arrays`` and a JSON ``header`` (stored, not deflated, unless ``compress``:
    faster, and it exercises the loader's other member type)."""
    buf = _pyio.BytesIO()
    payload = dict(arrays)
    payload[HEADER_KEY] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    (np.savez_compressed if compress else np.savez)(buf, **payload)
    return buf.getvalue()


_UNPACKED = {}


def _unpack(files, kind):
    """(arrays, header) of a valid fixture file: fresh copies, safe to mutate."""
    if kind not in _UNPACKED:
        with np.load(_pyio.BytesIO(files[kind][0]), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        _UNPACKED[kind] = (arrays, json.loads(arrays.pop(HEADER_KEY).tobytes().decode()))
    arrays, header = _UNPACKED[kind]
    return dict(arrays), copy.deepcopy(header)


# ---------------------------------------------------------------- raw bytes
# A flip is (where, xor): ``where`` picks either any byte of the file or, half of the time,
# a byte of one of its zip records (local headers, central directory, end record), where
# the damage reaches zipfile's rarely used code paths (versions, flags, methods, sizes).
_FLIPS = st.lists(st.tuples(st.booleans(), st.integers(0, 2**24), st.integers(1, 255)),
                  min_size=1, max_size=3)


def _zip_record_bytes(raw: bytes) -> list[int]:
    out = []
    for sig in (b"PK\x03\x04", b"PK\x01\x02", b"PK\x05\x06"):
        start = 0
        while (i := raw.find(sig, start)) >= 0:
            out.extend(range(i, min(len(raw), i + 46)))
            start = i + 1
    return out


def _flipped(raw: bytes, flips) -> bytes:
    records = _zip_record_bytes(raw)
    out = bytearray(raw)
    for in_record, where, xor in flips:
        i = records[where % len(records)] if in_record and records else where % len(out)
        out[i] ^= xor
    return bytes(out)


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=110)
@given(_FLIPS)
def test_byte_flips(fuzz_check, tmp_path_factory, files, kind, flips):
    _check(fuzz_check, tmp_path_factory, files, kind, _flipped(files[kind][0], flips))


_CUTS = st.tuples(st.sampled_from(["truncate", "append", "garbage", "splice"]),
                  st.integers(0, 2**24), st.integers(0, 40), st.binary(max_size=64))


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=20)
@given(_CUTS)
def test_truncation_and_garbage(fuzz_check, tmp_path_factory, files, kind, cut):
    how, where, length, blob = cut
    raw = files[kind][0]
    i = where % len(raw)
    if how == "truncate":
        raw = raw[:i]
    elif how == "append":
        raw = raw + blob
    elif how == "garbage":
        raw = blob * (1 + length)
    else:  # a block of the file replaced by random bytes of another length
        raw = raw[:i] + blob[:length] + raw[i + length:]
    _check(fuzz_check, tmp_path_factory, files, kind, raw)


# ---------------------------------------------------------------- headers
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6)
    | st.sampled_from([0, 1, -1, 0.5, 2, "chow_liu", "sampled", "euclidean", "lut", "fbo"]),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=6), c, max_size=3),
    max_leaves=6,
)


def _key_paths(obj, prefix=()):
    """Every key path inside nested dicts / lists (lists by index)."""
    out = []
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) \
        else []
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(_key_paths(v, prefix + (k,)))
    return out


_HEADER_EDITS = st.lists(st.tuples(st.integers(0, 2**20), st.sampled_from(["set", "set", "delete"]),
                                   JSON), min_size=1, max_size=2)


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=70)
@given(_HEADER_EDITS)
def test_random_header_values(fuzz_check, tmp_path_factory, files, kind, edits):
    """Any key of the header (params, nested sections, format fields) set to a random JSON
    value of any type, or removed."""
    arrays, header = _unpack(files, kind)
    paths = _key_paths(header)
    for where, action, value in edits:
        where = paths[where % len(paths)]
        try:
            target = header
            for k in where[:-1]:
                target = target[k]
            if action == "delete":
                del target[where[-1]]
            else:
                target[where[-1]] = value
        except (KeyError, IndexError, TypeError):
            pass  # an earlier edit replaced a parent of this path
    _check(fuzz_check, tmp_path_factory, files, kind, _npz_bytes(arrays, header))


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=15)
@given(st.data())
def test_random_whole_header(fuzz_check, tmp_path_factory, files, kind, data):
    arrays, header = _unpack(files, kind)
    how = data.draw(st.sampled_from(["params", "header", "bytes"]))
    if how == "params":
        header["params"] = data.draw(JSON)
        raw = _npz_bytes(arrays, header)
    elif how == "header":
        raw = _npz_bytes(arrays, data.draw(JSON))
    else:  # not JSON, or not UTF-8, or not uint8
        buf = _pyio.BytesIO()
        blob = data.draw(st.binary(max_size=50))
        dtype = data.draw(st.sampled_from([np.uint8, np.int64, np.float32]))
        np.savez_compressed(buf, **arrays, **{HEADER_KEY: np.frombuffer(blob, np.uint8)
                                              .astype(dtype)})
        raw = buf.getvalue()
    _check(fuzz_check, tmp_path_factory, files, kind, raw)


# ---------------------------------------------------------------- arrays
DTYPES = st.sampled_from([np.bool_, np.int8, np.uint8, np.int32, np.int64, np.uint64,
                          np.float16, np.float32, np.float64, np.complex64, ">f8", "<U2"])
_SPECIALS = [np.nan, np.inf, -np.inf, -1.0, 2.0, 1e300, 0.0, 1.0, 2**40, -(2**40), 2**63]
_ARRAY_EDITS = st.lists(st.tuples(
    st.integers(0, 2**20),  # which array
    st.sampled_from(["random", "random", "special", "special", "shorten", "dtype", "delete"]),
    st.sampled_from(["like", "like", "scalar", "empty", "flat", "2x3", "0xV", "nxV+1"]),
    DTYPES,
    st.lists(st.integers(-(2**40), 2**40) | st.floats(allow_nan=True, allow_infinity=True),
             min_size=1, max_size=12),
    st.integers(0, 2**20),  # element or length
    st.sampled_from(_SPECIALS),
), min_size=1, max_size=2)


def _edited_array(like, how, shape, dtype, values, k, special):
    """A replacement for array ``like`` (None = delete it)."""
    import warnings

    if how == "delete":
        return None
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        if how == "random":
            n0 = like.shape[0] if like.ndim else 1
            shape = {"like": like.shape, "scalar": (), "empty": (0,), "flat": (like.size,),
                     "2x3": (2, 3), "0xV": (0, V), "nxV+1": (n0, V + 1)}[shape]
            return np.resize(np.array(values, dtype=np.float64), shape).astype(dtype)
        if how == "special" and like.size:
            a = like.astype(np.float64)
            a.flat[k % a.size] = special
            # integer arrays keep their dtype when the value fits it (range errors, not dtype)
            return a.astype(like.dtype) if like.dtype.kind in "iu" and np.isfinite(special) \
                and abs(special) < 2**62 else a
        if how == "shorten" and like.size > 1:
            return like.reshape(-1)[: k % like.size]
        return like.astype(dtype)


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=70)
@given(_ARRAY_EDITS)
def test_random_arrays(fuzz_check, tmp_path_factory, files, kind, edits):
    """Arrays replaced by others of any dtype and shape, given NaN / inf / out-of-range
    values, shortened, or removed."""
    arrays, header = _unpack(files, kind)
    names = sorted(arrays)
    for which, *edit in edits:
        name = names[which % len(names)]
        new = _edited_array(arrays.get(name, np.zeros(3)), *edit)
        if new is None:
            arrays.pop(name, None)
        else:
            arrays[name] = new
    _check(fuzz_check, tmp_path_factory, files, kind, _npz_bytes(arrays, header))


# ---------------------------------------------------------------- bundles
@settings(max_examples=40)
@given(st.data())
def test_model_bundle(fuzz_check, tmp_path_factory, files, data):
    """load_models on a folder whose three files come from different (or damaged) models."""
    from fabplace.training import load_models

    d = tmp_path_factory.getbasetemp() / "bundle"
    d.mkdir(exist_ok=True)
    pool = {"encoder": ["encoder", "tree", "observations"],
            "tree": ["tree", "encoder", "observations"],
            "train": ["observations", "tree", "encoder"]}
    for part, choices in pool.items():
        raw = bytearray(files[data.draw(st.sampled_from(choices))][0])
        if data.draw(st.booleans()):
            raw[data.draw(st.integers(0, len(raw) - 1))] ^= 0xFF
        (d / f"m.{part}.npz").write_bytes(bytes(raw))
    if data.draw(st.booleans()):
        (d / f"m.{data.draw(st.sampled_from(sorted(pool)))}.npz").unlink()
    fuzz_check(load_models, d, "m", names=["m."])

