"""load_map opens every kind of saved place map as its own class."""
import numpy as np
import pytest

from fabplace.chow_liu import ChowLiuTree
from fabplace.exceptions import FormatError
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.fabmap_fast import FabMapFBO, FabMapLUT
from fabplace.io import save_npz
from fabplace.maps import load_map


@pytest.mark.parametrize("cls", [FabMap, FabMap2, FabMapLUT, FabMapFBO])
def test_load_map_restores_the_class_and_its_answers(tmp_path, cls):
    rng = np.random.default_rng(0)
    X = (rng.random((40, 15)) < 0.3).astype(np.uint8)
    fm = cls(ChowLiuTree().fit(X))
    fm.add(X[:10])
    path = fm.save(tmp_path / "m.npz")
    back = load_map(path)
    assert type(back) is cls
    np.testing.assert_array_equal(back.compare(X[10:15]), fm.compare(X[10:15]))


def test_load_map_rejects_other_files(tmp_path):
    save_npz(tmp_path / "x.npz", "something_else", {"a": np.zeros(3)}, format_version=1)
    with pytest.raises(FormatError):
        load_map(tmp_path / "x.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(FormatError):
        load_map(tmp_path / "junk.npz")
    with pytest.raises(FormatError):
        load_map(tmp_path / "missing.npz")
