"""Persistence primitives: atomic npz + JSON header, clear errors on bad files."""
import json
import os

import numpy as np
import pytest

from fabplace.exceptions import FormatError
from fabplace.io import load_npz, load_observations, save_npz, save_observations


def _save(tmp_path, **kw):
    arrays = {"a": np.arange(10, dtype=np.float64), "b": np.eye(3, dtype=np.uint8)}
    return save_npz(tmp_path / "m.npz", "thing", arrays, format_version=1, params={"k": 3}, **kw), arrays


def test_round_trip_bit_exact(tmp_path):
    path, arrays = _save(tmp_path)
    got, header = load_npz(path, "thing", max_version=1, required=("a", "b"))
    assert header["kind"] == "thing" and header["params"] == {"k": 3}
    assert header["format_version"] == 1 and header["fabplace_version"]
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v)


def test_suffix_added_and_no_temp_left(tmp_path):
    path = save_npz(tmp_path / "model", "thing", {"a": np.ones(2)}, format_version=1)
    assert path.name == "model.npz"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]


def test_failed_write_keeps_old_file(tmp_path):
    path, _ = _save(tmp_path)
    before = path.read_bytes()
    with pytest.raises(TypeError):
        save_npz(path, "thing", {"bad": np.array([object()], dtype=object)}, format_version=1)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]


def test_missing_file(tmp_path):
    with pytest.raises(FormatError, match="no such file"):
        load_npz(tmp_path / "nope.npz", "thing", max_version=1)


def test_truncated_file(tmp_path):
    path, _ = _save(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match=str(path.name)):
        load_npz(path, "thing", max_version=1)


def test_corrupt_file(tmp_path):
    path = tmp_path / "garbage.npz"
    path.write_bytes(os.urandom(500))
    with pytest.raises(FormatError, match="garbage.npz"):
        load_npz(path, "thing", max_version=1)


def test_wrong_kind(tmp_path):
    path, _ = _save(tmp_path)
    with pytest.raises(FormatError, match="expected a 'other'"):
        load_npz(path, "other", max_version=1)


def test_future_version(tmp_path):
    path = save_npz(tmp_path / "f.npz", "thing", {"a": np.ones(1)}, format_version=7)
    with pytest.raises(FormatError, match="newer"):
        load_npz(path, "thing", max_version=1)


def test_missing_array(tmp_path):
    path, _ = _save(tmp_path)
    with pytest.raises(FormatError, match="lacks arrays"):
        load_npz(path, "thing", max_version=1, required=("a", "zzz"))


def test_plain_npz_without_header(tmp_path):
    path = tmp_path / "plain.npz"
    np.savez(path, a=np.ones(3))
    with pytest.raises(FormatError, match="no fabplace header"):
        load_npz(path, "thing", max_version=1)


def test_bare_npy(tmp_path):
    path = tmp_path / "plain.npy"
    np.save(path, np.ones(3))
    with pytest.raises(FormatError):
        load_npz(path, "thing", max_version=1)


def test_object_array_in_file_is_refused(tmp_path):
    # A hand-made file with a pickled object array must not be unpickled.
    path = tmp_path / "evil.npz"
    header = np.frombuffer(json.dumps({"format": "fabplace", "kind": "thing", "format_version": 1}).encode(), np.uint8)
    np.savez(path, __header__=header, a=np.array([{"x": 1}], dtype=object))
    with pytest.raises(FormatError):
        load_npz(path, "thing", max_version=1)


def test_observations_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    X = (rng.random((13, 57)) < 0.1).astype(np.uint8)
    X[3] = 0  # an image without words
    path = save_observations(tmp_path / "obs.npz", X, params={"src": "test"})
    Y, header = load_observations(path)
    assert Y.dtype == np.uint8 and np.array_equal(X, Y)
    assert header["params"]["src"] == "test"
