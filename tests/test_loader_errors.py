"""Regression tests of the "Robust in the field" loader findings: one per finding.

Each test builds the exact bad input that escaped as a raw exception (or loaded garbage)
before, and checks it now gives one clear FabplaceError naming the file. The fuzz tests
(``tests/test_fuzz_*.py``) cover the same ground at random; these pin the known cases.
"""
from __future__ import annotations

import io as _pyio
import json
import os
import re
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zipfile

import cv2
import numpy as np
import pytest

from fabplace import openfabmap_io as ofio
from fabplace.batch import load_observation_matrix
from fabplace.chow_liu import ChowLiuTree
from fabplace.datasets import load_dataset
from fabplace.encoder import ObservationEncoder
from fabplace.exceptions import DatasetError, FormatError, ImageError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.fabmap_fast import load as load_fast
from fabplace.images import read_image
from fabplace.io import HEADER_KEY, atomic_write, load_observations, save_npz, save_observations
from fabplace.maps import load_map
from fabplace.training import load_models, save_models
from fabplace.vocabulary import Vocabulary

V = 8
RNG = np.random.RandomState(0)
X = (RNG.rand(40, V) < 0.35).astype(np.uint8)


@pytest.fixture(scope="module")
def tree():
    return ChowLiuTree().fit(X)


def _names(exc_info, path):
    msg = str(exc_info.value)
    assert str(path) in msg, msg
    assert "\n" not in msg, msg
    return msg


# ------------------------------------------------------------------ 1. zip / npy decoding
def _central_entries(raw: bytes):
    """Offsets of the central-directory records ("PK\\x01\\x02") of a zip file."""
    return [m.start() for m in re.finditer(rb"PK\x01\x02", raw)]


@pytest.mark.parametrize("field, value, old_error", [
    (6, b"\xff", "NotImplementedError: zip file version"),          # version needed
    (8, b"\x20", "NotImplementedError: compressed patched data"),   # flag bit 5
    (10, b"\x63", "NotImplementedError: compression method"),       # method 99 (AES)
    (10, b"\x0e", "LZMA member without an LZMA stream"),            # method 14
])
def test_zip_fields_nobody_supports_are_format_errors(tmp_path, tree, field, value, old_error):
    path = tree.save(tmp_path / "t.npz")
    raw = bytearray(path.read_bytes())
    for off in _central_entries(bytes(raw)):
        raw[off + field: off + field + len(value)] = value
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError) as exc:
        ChowLiuTree.load(path)
    _names(exc, path)


def _repad(header: bytes, old: bytes, new: bytes) -> bytes:
    """``header`` (an .npy header: text, space padding, newline) with ``old`` -> ``new``,
    re-padded to its length so the sizes around it stay valid and only the text is bad."""
    text = header.rstrip(b"\n").rstrip(b" ")
    assert old in text
    text = text.replace(old, new, 1)
    assert len(text) < len(header)
    return text.ljust(len(header) - 1) + b"\n"


def _edit_first_npy_header(raw: bytes, old: bytes, new: bytes) -> bytes:
    start = raw.index(b"\x93NUMPY")
    hlen = struct.unpack("<H", raw[start + 8: start + 10])[0]
    header = raw[start + 10: start + 10 + hlen]
    return raw[: start + 10] + _repad(header, old, new) + raw[start + 10 + hlen:]


def _stored_observations(path, old, new):
    """An observations npz whose 'shape' member has its .npy header text edited; the zip
    itself is rebuilt around it (sizes and CRCs right), so only numpy's parser sees damage."""
    members = {"shape": np.array([1, 3], np.int64), "indptr": np.zeros(2, np.int64),
               "indices": np.zeros(0, np.int32),
               HEADER_KEY: np.frombuffer(json.dumps({"format": "fabplace", "kind": "observations",
                                                     "format_version": 1}).encode(), np.uint8)}
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for name, arr in members.items():
            buf = _pyio.BytesIO()
            np.lib.format.write_array(buf, arr)
            raw = buf.getvalue()
            zf.writestr(name + ".npy", _edit_first_npy_header(raw, old, new) if name == "shape"
                        else raw)
    return path


def test_npy_header_token_error(tmp_path):
    """An unclosed bracket: tokenize.TokenError escaped from numpy's header parser."""
    path = _stored_observations(tmp_path / "o.npz", b"}", b"(")
    with pytest.raises(FormatError) as exc:
        load_observations(path)
    _names(exc, path)


def test_huge_declared_shape_is_refused_before_allocating(tmp_path):
    """A damaged shape made numpy allocate 8 TB for a zip member (MemoryError)."""
    path = _stored_observations(tmp_path / "o.npz", b"(2,)", b"(999999999999,)")
    t0 = time.perf_counter()
    with pytest.raises(FormatError, match="declares shape") as exc:
        load_observations(path)
    assert time.perf_counter() - t0 < 5
    _names(exc, path)


def test_npy_file_with_huge_shape(tmp_path):
    buf = _pyio.BytesIO()
    np.save(buf, np.ones((2, 3), np.float32))
    path = tmp_path / "x.npy"
    path.write_bytes(_edit_first_npy_header(buf.getvalue(), b"(2, 3)", b"(999999999999, 3)"))
    with pytest.raises(FormatError, match="declares shape") as exc:
        load_observation_matrix(path)
    _names(exc, path)


# ------------------------------------------------------------------ 2. header params
def _rewrite_header(path, change):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays.pop(HEADER_KEY).tobytes())
    change(header)
    arrays[HEADER_KEY] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    np.savez_compressed(path, **arrays)
    return path


@pytest.mark.parametrize("loader", [FabMap.load, load_map, load_fast])
def test_params_list_in_map(tmp_path, tree, loader):
    fm = FabMap(tree)
    fm.add(X[:3])
    path = _rewrite_header(fm.save(tmp_path / "m.npz"), lambda h: h.update(params=[]))
    with pytest.raises(FormatError, match="must be a JSON object") as exc:
        loader(path)
    _names(exc, path)


@pytest.mark.parametrize("key, value, match", [
    ("n_samples", "3000", "n_samples"), ("n_samples", -2, "n_samples"),
    ("smoothing", float("nan"), "smoothing"), ("model", ["chow_liu"], "model"),
    ("random_state", "seed", "random_state"), ("n_frames", float("inf"), "n_frames"),
    ("tree", [1, 2], "tree"), ("n_places", 99, "places"), ("variant", ["lut"], "variant"),
])
def test_bad_map_params(tmp_path, tree, key, value, match):
    fm = FabMap(tree, new_place="sampled", n_samples=4, random_state=1)
    fm.add_training(X[10:])
    fm.add(X[:3])
    path = _rewrite_header(fm.save(tmp_path / "m.npz"), lambda h: h["params"].update({key: value}))
    with pytest.raises(FormatError, match=match) as exc:
        load_map(path)
    _names(exc, path)


@pytest.mark.parametrize("key, value", [("n_samples", float("inf")), ("n_samples", -1),
                                        ("smoothing_eps", "0.01"), ("mst_backend", "magic"),
                                        ("info_threshold", float("nan"))])
def test_bad_tree_params(tmp_path, tree, key, value):
    path = _rewrite_header(tree.save(tmp_path / "t.npz"),
                           lambda h: h["params"].update({key: value}))
    with pytest.raises(FormatError, match=key) as exc:
        ChowLiuTree.load(path)
    _names(exc, path)


def test_tree_order_must_be_a_parent_first_permutation(tmp_path, tree):
    path = tree.save(tmp_path / "t.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["order"] = np.zeros(V, np.int64)
    np.savez_compressed(path, **arrays)
    with pytest.raises(FormatError, match="order") as exc:
        ChowLiuTree.load(path)
    _names(exc, path)


def test_fabmap2_params_and_normaliser(tmp_path, tree):
    fm = FabMap2(tree)
    fm.add(X[:4])
    path = fm.save(tmp_path / "f.npz")
    bad = _rewrite_header(path, lambda h: h.update(params="x"))
    with pytest.raises(FormatError, match="JSON object") as exc:
        FabMap2.load(bad)
    _names(exc, bad)
    path = fm.save(tmp_path / "g.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["log_sum_defaults"] = np.asarray(-np.inf)  # claims an empty map
    np.savez_compressed(path, **arrays)
    with pytest.raises(FormatError, match="log_sum_defaults") as exc:
        FabMap2.load(path)
    _names(exc, path)


def test_sample_models_must_be_probabilities(tmp_path, tree):
    fm = FabMap(tree, new_place="sampled", n_samples=4)
    fm.add_training(X[10:])
    path = fm.save(tmp_path / "m.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["sample_models"] = arrays["sample_models"] * 7  # accepted silently before
    np.savez_compressed(path, **arrays)
    with pytest.raises(FormatError, match="sample_models") as exc:
        FabMap.load(path)
    _names(exc, path)


@pytest.mark.parametrize("key, value", [("inertia", "big"), ("n_iter", float("inf")),
                                        ("n_words", -3), ("descriptor_size", "4"),
                                        ("estimator_params", [1, 2]),
                                        ("estimator_params", {"batch_size": 0})])
def test_bad_vocabulary_params(tmp_path, key, value):
    voc = Vocabulary.from_words(RNG.rand(5, 4).astype(np.float32))
    path = _rewrite_header(voc.save(tmp_path / "v.npz"),
                           lambda h: h["params"].update({key: value}))
    with pytest.raises(FormatError) as exc:
        Vocabulary.load(path)
    _names(exc, path)


@pytest.mark.parametrize("change", [
    lambda c: c["extractor"]["params"].update(sigma=-1.0),      # loaded, failed on first image
    lambda c: c["extractor"].update(params=[1]),
    lambda c: c["vocabulary"].update(metric="hamming"),          # float words cast to uint8
    lambda c: c.update(layout={"bow": [0, 3]}),
    lambda c: c.update(groups={"a": 1}),
])
def test_bad_encoder_config(tmp_path, change):
    from fabplace.features import make_extractor

    enc = ObservationEncoder(make_extractor("sift"),
                             Vocabulary.from_words(RNG.rand(6, 128).astype(np.float32)))
    path = _rewrite_header(enc.save(tmp_path / "e.npz"), lambda h: change(h["params"]))
    with pytest.raises(FormatError) as exc:
        ObservationEncoder.load(path)
    _names(exc, path)


@pytest.mark.parametrize("name, value", [
    ("indptr", np.array([0, 3, 1, 2], np.int64)),   # decreasing: np.repeat ValueError before
    ("indices", np.array([0.5, 1.0], np.float64)),  # float indices: IndexError before
    ("shape", np.array([[3, 5]], np.int64)),         # 2-D shape array: TypeError before
    ("shape", np.array([3, 2**40], np.int64)),       # 3 TB dense matrix
])
def test_bad_observation_arrays(tmp_path, name, value):
    path = save_observations(tmp_path / "o.npz", X[:3])
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays[name] = value
    np.savez_compressed(path, **arrays)
    with pytest.raises(FormatError) as exc:
        load_observations(path)
    _names(exc, path)


def test_format_version_bool_is_refused(tmp_path, tree):
    path = _rewrite_header(tree.save(tmp_path / "t.npz"), lambda h: h.update(format_version=True))
    with pytest.raises(FormatError, match="format_version"):
        ChowLiuTree.load(path)


def test_model_bundle_mismatch_names_the_bundle(tmp_path, tree):
    from fabplace.features import make_extractor
    from fabplace.training import Models

    words = RNG.randint(0, 255, (V + 1, 32)).astype(np.uint8)
    enc = ObservationEncoder(make_extractor("orb"), Vocabulary.from_words(words))
    save_models(Models(enc, tree, X, "test"), tmp_path, "m")
    with pytest.raises(FormatError, match="disagree") as exc:
        load_models(tmp_path, "m")
    assert "m.*.npz" in str(exc.value)


# ------------------------------------------------------------------ 3. openFABMAP YAML
@pytest.mark.parametrize("body, match", [
    ("   rows: 3\n   cols: 2\n   dt: d\n   data: [ 1., 2., 3., 4. ]\n", "rows=3 x cols=2"),
    ("   rows: 2\n   cols: 2\n   dt: q\n   data: [ 1., 2., 3., 4. ]\n", "dt='q'"),
    ("   rows: 2\n   cols: 2\n   data: [ 1., 2., 3., 4. ]\n", "dt=None"),
    ("   rows: 2\n   cols: 2\n   dt: d\n", "readable"),
    ("   rows: -2\n   cols: 2\n   dt: d\n   data: [ 1., 2., 3., 4. ]\n", "negative"),
    ("   rows: 100000000\n   cols: 100000000\n   dt: d\n   data: [ 1. ]\n", "declares"),
    ("   rows: 2\n   cols: 2\n   dt: d\n   data: [ a, 2., 3., 4. ]\n", "readable"),
    ("   rows: 2.5\n   cols: 2\n   dt: d\n   data: [ 1., 2., 3., 4., 5. ]\n", "integer"),
])
def test_yaml_matrix_headers(tmp_path, body, match):
    path = tmp_path / "b.yml"
    path.write_text(f"%YAML:1.0\n---\nBOWImageDescs: !!opencv-matrix\n{body}")
    with pytest.raises(FormatError, match=match) as exc:
        ofio.read_bow_descriptors(path)
    _names(exc, path)


@pytest.mark.parametrize("text", ["%YAML:1.0\nBOWImageDescs: !!opencv-matrix\n   rows: 2\n   cols:",
                                  "\x00\x01garbage", "", "%YAML:1.0\n", "%YAML:1.0\nOther: 3\n",
                                  "%YAML:1.0\nBOWImageDescs: [1, 2]\n",
                                  "%YAML:1.0\n\xc3(: 1\n"])
def test_yaml_garbage(tmp_path, text):
    path = tmp_path / "b.yml"
    path.write_bytes(text.encode("utf-8", "surrogateescape") if "\xc3(" not in text
                     else b"%YAML:1.0\n\xc3(: 1\n")
    with pytest.raises(FormatError) as exc:
        load_observation_matrix(path)
    _names(exc, path)


def test_text_results_shape_checked_before_allocating(tmp_path):
    """200 000 lines of one value each used to allocate a 320 GB matrix first."""
    path = tmp_path / "r.txt"
    path.write_text("1\n" * 200_000)
    t0 = time.perf_counter()
    with pytest.raises(FormatError, match="square") as exc:
        ofio.read_text_results(path)
    assert time.perf_counter() - t0 < 10
    _names(exc, path)


# ------------------------------------------------------------------ 4. degenerate trees
def _all_ones(tree):
    return ChowLiuTree.from_arrays(tree.parent_, np.ones(V), np.ones(V), np.ones(V))


def test_degenerate_tree_file_names_the_file(tmp_path, tree):
    path = _all_ones(tree).save(tmp_path / "ones.npz")
    with pytest.raises(FormatError, match="degenerate") as exc:
        ChowLiuTree.load(path)
    _names(exc, path)
    yml = ofio.write_chow_liu_tree(tmp_path / "ones.yml", _all_ones(tree))
    with pytest.raises(FormatError, match="degenerate") as exc:
        ofio.read_chow_liu_tree(yml)
    _names(exc, yml)


def test_degenerate_tree_through_the_cli_names_the_file(tmp_path, tree, capsys):
    from fabplace.cli import main

    np.save(tmp_path / "obs.npy", X)
    path = _all_ones(tree).save(tmp_path / "ones.npz")
    rc = main(["run", "--observations", str(tmp_path / "obs.npy"), "--tree", str(path),
               "--out", str(tmp_path / "out"), "-q"])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(path) in err and "degenerate" in err


def test_unsmoothed_fit_still_round_trips(tmp_path):
    """An unsmoothed fit can have exact 0/1 probabilities; it must still reload."""
    Xc = X.copy()
    Xc[:, 0] = 1  # word 0 in every image: p = 1 exactly without smoothing
    Xc[:, 1] = 1
    t = ChowLiuTree(smoothing_eps=0.0).fit(Xc)
    assert t.degenerate_words().size  # the case this test is about
    back = ChowLiuTree.load(t.save(tmp_path / "raw.npz"))
    np.testing.assert_array_equal(back.to_openfabmap(), t.to_openfabmap())


def test_degenerate_words_matches_fabmap(tree):
    """degenerate_words is exactly the set of words FabMap refuses (detectors in (0, 1))."""
    rng = np.random.RandomState(3)
    outcomes = set()
    for _ in range(60):
        vals = [rng.choice([0.0, 1.0, 0.3, 0.3, 0.6, 0.6, 0.9], V) for _ in range(3)]
        t = ChowLiuTree.from_arrays(tree.parent_, *vals)
        bad = t.degenerate_words()
        try:
            FabMap(t, p_obs_given_exists=0.4, p_obs_given_absent=0.1)
            assert bad.size == 0
            outcomes.add("usable")
        except ValueError as exc:
            word = int(re.search(r"for word (\d+)", str(exc)).group(1))
            assert word in bad
            outcomes.add("refused")
    assert outcomes == {"usable", "refused"}


# ------------------------------------------------------------------ 5. stale temp files
_CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from fabplace.io import save_npz
    big = np.random.RandomState(0).rand(1_500_000)  # 12 MB that deflate cannot shrink
    print("ready", flush=True)
    while True:
        save_npz(sys.argv[1], "thing", {"a": big}, format_version=1)
""")


def _temps(folder, name):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{name}.")
                  and ".tmp" in p.name)


def test_killed_saves_leave_no_temp_behind(tmp_path):
    """kill -9 in the middle of save_npz, three times; then one normal save cleans up."""
    from fabplace.io import load_npz

    target = tmp_path / "m.npz"
    rng = np.random.RandomState(0)
    left = []
    for trial in range(3):
        child = subprocess.Popen([sys.executable, "-c", _CHILD, str(target)],
                                 stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            deadline = time.monotonic() + 60
            while not _temps(tmp_path, target.name) and time.monotonic() < deadline:
                time.sleep(0.002)
            time.sleep(rng.uniform(0, 0.05))  # somewhere inside the write
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait()
        left = _temps(tmp_path, target.name)
        assert left, "the child was killed outside a save; the test proves nothing"
        assert all(f".{child.pid}." in n for n in left)  # the writer's pid is in the name
        if target.exists():  # never damaged: either absent or a complete earlier save
            arrays, _ = load_npz(target, "thing", max_version=1, required=("a",))
            assert arrays["a"].shape == (1_500_000,)
    save_npz(target, "thing", {"a": np.arange(3.0)}, format_version=1)
    assert _temps(tmp_path, target.name) == []
    arrays, _ = load_npz(target, "thing", max_version=1, required=("a",))
    np.testing.assert_array_equal(arrays["a"], np.arange(3.0))


def test_live_writers_and_other_targets_are_left_alone(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        keep = [f".m.npz.{live.pid}.abcd1234.tmp", f".m.npz.{os.getpid()}.zzzz9999.tmp",
                f".other.npz.{dead.pid}.abcd1234.tmp", ".m.npz.abcd1234.tmp",
                f".m.npz.{dead.pid}.abcd1234.tmp.npz.x.y.z", "m.npz.bak"]
        gone = [f".m.npz.{dead.pid}.abcd1234.tmp", f".m.npz.{dead.pid}.q_1xyz00.tmp"]
        for n in keep + gone:
            (tmp_path / n).write_bytes(b"partial")
        with atomic_write(tmp_path / "m.npz") as fh:
            fh.write(b"new")
        names = {p.name for p in tmp_path.iterdir()}
        assert set(keep) <= names and not set(gone) & names
        assert (tmp_path / "m.npz").read_bytes() == b"new"
    finally:
        live.kill()
        live.wait()


def test_openfabmap_writer_cleans_its_stale_temps(tmp_path, tree):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".t.yml.{dead.pid}.abcd1234.tmp.yml"
    stale.write_text("%YAML:1.0\n")
    path = ofio.write_chow_liu_tree(tmp_path / "t.yml", tree)
    assert not stale.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.yml"]
    assert ofio.read_chow_liu_tree(path).n_words_ == V


# ------------------------------------------------------------------ 6. images
@pytest.mark.parametrize("dtype", [np.int16, np.float64, np.int32])
def test_unusual_tiff_depths_are_image_errors(tmp_path, dtype):
    ok, buf = cv2.imencode(".tiff", (RNG.rand(4, 5, 3) * 100).astype(dtype))
    assert ok
    path = tmp_path / "x.tiff"
    path.write_bytes(buf.tobytes())
    with pytest.raises(ImageError) as exc:
        read_image(path)
    _names(exc, path)


def test_image_over_opencv_pixel_limit_is_one_line(tmp_path):
    path = tmp_path / "big.ppm"
    path.write_bytes(b"P6\n100000 100000\n255\n" + b"\x00" * 30)
    with pytest.raises(ImageError) as exc:
        read_image(path)
    _names(exc, path)


# ------------------------------------------------------------------ 7. datasets
@pytest.mark.parametrize("raw", [
    b'{"layout_version": ' + b"9" * 5000 + b', "kind": "sequence"}',  # ValueError before
    b"[" * 100_000 + b"]" * 100_000,                                   # RecursionError before
])
def test_dataset_json_limits(tmp_path, raw):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.png").write_bytes(b"")
    (tmp_path / "loops.csv").write_text("query,match\n")
    (tmp_path / "dataset.json").write_bytes(raw)
    with pytest.raises(DatasetError) as exc:
        load_dataset(tmp_path)
    assert "dataset.json" in str(exc.value) and "\n" not in str(exc.value)


def test_dataset_json_with_bom_is_read(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.png").write_bytes(b"")
    (tmp_path / "loops.csv").write_text("query,match\n")
    (tmp_path / "dataset.json").write_bytes(
        "\ufeff".encode() + json.dumps({"kind": "sequence", "layout_version": 1}).encode())
    assert load_dataset(tmp_path).n_map == 1
