"""The package-wide checks of fabplace.validation and the parameter mixin of fabplace.params."""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from fabplace.params import ParamsMixin
from fabplace.validation import (
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_matrix,
    check_observations,
    check_probability,
    check_random_state,
    is_jsonable,
    jsonable_params,
    jsonable_random_state,
    to_jsonable,
)

NOT_NUMBERS = [None, "3", [3], (3,), object(), 3j]


# ----------------------------------------------------------------------------- check_int
@given(st.integers(-10**6, 10**6), st.integers(-100, 100), st.integers(0, 200))
def test_check_int_accepts_exactly_the_range(value, low, width):
    high = low + width
    if low <= value <= high:
        out = check_int("n", value, low, high)
        assert out == value and type(out) is int
    else:
        with pytest.raises(ValueError, match=r"^n must be in \["):
            check_int("n", value, low, high)


@pytest.mark.parametrize("value", [np.int8(3), np.int64(3), np.uint16(3), 3])
def test_check_int_returns_python_int(value):
    out = check_int("n", value, 1)
    assert out == 3 and type(out) is int


@pytest.mark.parametrize("value", [True, False, np.bool_(True), 3.0, np.float64(3), *NOT_NUMBERS])
def test_check_int_refuses_non_integers(value):
    with pytest.raises(TypeError, match="n_words must be an integer"):
        check_int("n_words", value, 1)


def test_check_int_messages_name_the_bound():
    with pytest.raises(ValueError, match=r"^n_bins must be >= 2; got 1$"):
        check_int("n_bins", 1, 2)
    with pytest.raises(ValueError, match=r"^k must be <= 5; got 6$"):
        check_int("k", 6, high=5)
    assert check_int("k", -(10**20)) == -(10**20)  # no bounds: any integer


# ----------------------------------------------------------------------------- check_float
@given(st.floats(allow_nan=False, allow_infinity=False), st.floats(-1e6, 1e6),
       st.booleans())
def test_check_float_lower_bound(value, low, strict):
    ok = value > low if strict else value >= low
    if ok:
        assert check_float("x", value, low, strict_low=strict) == value
    else:
        with pytest.raises(ValueError, match=">" if strict else ">="):
            check_float("x", value, low, strict_low=strict)


@given(st.floats(allow_nan=False, allow_infinity=False), st.booleans(), st.booleans())
def test_check_float_interval(value, strict_low, strict_high):
    lo_ok = value > -1 if strict_low else value >= -1
    hi_ok = value < 2 if strict_high else value <= 2
    if lo_ok and hi_ok:
        assert check_float("x", value, -1, 2, strict_low=strict_low, strict_high=strict_high) == value
    else:
        text = f"{'(' if strict_low else '['}-1, 2{')' if strict_high else ']'}"
        with pytest.raises(ValueError, match=re.escape(f"x must be in {text}")):
            check_float("x", value, -1, 2, strict_low=strict_low, strict_high=strict_high)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float32("nan")])
def test_check_float_refuses_non_finite(value):
    with pytest.raises(ValueError, match="sigma must be finite and > 0"):
        check_float("sigma", value, 0, strict_low=True)
    with pytest.raises(ValueError, match=r"^t must be finite; got"):
        check_float("t", value)


@pytest.mark.parametrize("value", [True, np.bool_(False), *NOT_NUMBERS])
def test_check_float_refuses_non_numbers(value):
    with pytest.raises(TypeError, match="scale must be a number"):
        check_float("scale", value)


def test_check_float_accepts_integers_and_numpy_floats():
    for value in (2, np.int32(2), np.float32(2.0), 2.0):
        out = check_float("x", value, 0.0)
        assert out == 2.0 and type(out) is float
    assert check_float("x", 0.0, 0.0) == 0.0  # inclusive by default
    with pytest.raises(ValueError, match=r"^x must be > 0.0; got 0.0$"):
        check_float("x", 0.0, 0.0, strict_low=True)


# ----------------------------------------------------------------------------- probability
@given(st.floats(-2, 3, allow_nan=False), st.booleans(), st.booleans())
def test_check_probability(value, strict_low, strict_high):
    ok = (value > 0 if strict_low else value >= 0) and (value < 1 if strict_high else value <= 1)
    if ok:
        assert check_probability("p", value, strict_low=strict_low, strict_high=strict_high) == value
    else:
        with pytest.raises(ValueError, match="p must be in"):
            check_probability("p", value, strict_low=strict_low, strict_high=strict_high)


def test_check_probability_ends_and_types():
    assert check_probability("p", 0) == 0.0 and check_probability("p", 1) == 1.0
    with pytest.raises(ValueError, match=re.escape("p must be in (0, 1)")):
        check_probability("p", 1.0, strict_low=True, strict_high=True)
    with pytest.raises(ValueError, match="finite"):
        check_probability("p", math.nan)
    with pytest.raises(TypeError):
        check_probability("p", "0.5")


# ----------------------------------------------------------------------------- bool, choice
def test_check_bool():
    assert check_bool("flag", True) is True
    assert check_bool("flag", np.bool_(False)) is False
    for bad in (0, 1, "True", None, 1.0, np.int64(1)):
        with pytest.raises(TypeError, match="flag must be True or False"):
            check_bool("flag", bad)


def test_check_choice():
    modes = ("median", "nonzero")
    assert check_choice("mode", "median", modes) == "median"
    assert check_choice("k", 2, [1, 2, None]) == 2
    assert check_choice("k", None, [1, 2, None]) is None
    for bad in ("Median", "", None, 1, ["median"], np.array(["median"])):
        with pytest.raises(ValueError, match=r"mode must be one of \('median', 'nonzero'\)"):
            check_choice("mode", bad, modes)
    with pytest.raises(ValueError, match="one of"):
        check_choice("k", [1], [1, 2])  # unhashable and not a choice


# ----------------------------------------------------------------------------- observations
@given(hnp.arrays(np.uint8, hnp.array_shapes(min_dims=2, max_dims=2, min_side=0, max_side=6),
                  elements=st.integers(0, 1)),
       st.sampled_from([np.bool_, np.uint8, np.int64, np.float32, np.float64]))
def test_check_observations_coerces_binary_input(bits, dtype):
    X = bits.astype(dtype)
    out = check_observations(X)
    assert out.dtype == np.uint8 and out.flags.c_contiguous and out.shape == X.shape
    np.testing.assert_array_equal(out, X.astype(np.uint8))
    sparse = check_observations(sp.csr_matrix(X), allow_sparse=True)
    assert sp.issparse(sparse) and sparse.dtype == np.uint8
    np.testing.assert_array_equal(sparse.toarray(), out)
    np.testing.assert_array_equal(check_observations(sp.coo_matrix(X)), out)


@given(hnp.arrays(np.float64, (3, 4), elements=st.floats(-3, 3)))
def test_check_observations_refuses_non_binary(X):
    if np.all((X == 0) | (X == 1)):
        return
    with pytest.raises(ValueError, match="Z must be binary"):
        check_observations(X, name="Z")
    with pytest.raises(ValueError, match="Z must be binary"):
        check_observations(sp.csr_matrix(X), name="Z")


def test_check_observations_errors():
    with pytest.raises(ValueError, match="NaN or inf"):
        check_observations(np.array([[0.0, np.nan]]))
    with pytest.raises(TypeError, match="dtype"):
        check_observations(np.array([["0", "1"]]))
    with pytest.raises(ValueError, match=r"shape \(n, V\), got shape \(3,\)"):
        check_observations(np.array([0, 1, 1]))
    assert check_observations(np.array([0, 1, 1]), allow_1d=True).shape == (1, 3)
    with pytest.raises(ValueError, match="has 3 columns but the map has 4 words"):
        check_observations(np.zeros((2, 3)), n_words=4, words_name="the map")


def test_chow_liu_alias_is_the_package_check():
    import fabplace.chow_liu as cl

    assert cl._check_binary is check_observations


# ----------------------------------------------------------------------------- matrices
def test_check_matrix():
    X = np.arange(6, dtype=np.int32).reshape(3, 2)
    out = check_matrix(X)
    assert out.dtype == np.float64 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, X)
    assert check_matrix(np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(TypeError, match="sparse"):
        check_matrix(sp.csr_matrix(X))
    for bad in (X > 0, X.astype(complex), np.array([["a"]])):
        with pytest.raises(TypeError, match="real numeric"):
            check_matrix(bad)
    with pytest.raises(ValueError, match=r"2-D.*A\[None, :\]"):
        check_matrix(np.zeros(3), "A")
    with pytest.raises(ValueError, match="0 feature"):
        check_matrix(np.zeros((3, 0)), min_features=1)
    bad = np.ones((4, 2))
    bad[1, 0], bad[3, 1] = np.nan, np.inf
    with pytest.raises(ValueError, match=re.escape("NaN or infinite values (2 row(s))")):
        check_matrix(bad)


# ----------------------------------------------------------------------------- random state
@pytest.mark.parametrize("seed", [0, 1, 42, 2**32 - 1, np.int64(7)])
def test_check_random_state_streams_equal_sklearn(seed):
    from sklearn.utils import check_random_state as sk_check

    ours, theirs = check_random_state(seed), sk_check(seed)
    assert ours is not theirs
    np.testing.assert_array_equal(ours.random_sample(20), theirs.random_sample(20))
    np.testing.assert_array_equal(ours.permutation(50), theirs.permutation(50))
    np.testing.assert_array_equal(ours.choice(100, 10, replace=False),
                                  theirs.choice(100, 10, replace=False))


def test_check_random_state_none_and_instances_match_sklearn():
    from sklearn.utils import check_random_state as sk_check

    assert check_random_state(None) is sk_check(None) is np.random.mtrand._rand
    assert check_random_state(np.random) is np.random.mtrand._rand
    rs = np.random.RandomState(3)
    assert check_random_state(rs) is rs and sk_check(rs) is rs


@pytest.mark.parametrize("seed", ["0", 1.5, np.random.default_rng(0), [1]])
def test_check_random_state_refuses_what_sklearn_refuses(seed):
    from sklearn.utils import check_random_state as sk_check

    with pytest.raises(ValueError):
        sk_check(seed)
    with pytest.raises(ValueError, match="cannot be used to seed"):
        check_random_state(seed)


def test_validation_imports_neither_sklearn_nor_scipy():
    code = ("import sys, fabplace.validation, fabplace.params; "
            "print(sorted(m for m in ('sklearn', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_jsonable_random_state(caplog):
    assert jsonable_random_state(None) is None
    assert jsonable_random_state(5) == 5 and type(jsonable_random_state(np.int64(5))) is int
    with caplog.at_level(logging.WARNING, logger="fabplace.validation"):
        assert jsonable_random_state(np.random.RandomState(0)) is None
    assert "cannot be saved" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fabplace.validation"):
        assert jsonable_random_state(np.random.RandomState(0), warn=False) is None
        assert jsonable_random_state(True, warn=False) is None
    assert caplog.text == ""


# ----------------------------------------------------------------------------- JSON
@dataclasses.dataclass
class _Point:
    x: float
    tags: tuple


def test_to_jsonable_conversions():
    obj = {
        "i": np.int64(3), "f": np.float32(0.5), "b": np.bool_(True), "nan": math.nan,
        "arr": np.array([[1.0, np.inf], [2.0, 3.0]]), "ints": np.arange(3),
        "path": Path("a/b"), "tup": (1, (2, 3)), "set": {3, 1, 2}, "pt": _Point(1.0, ("a",)),
        1: "int key", np.int64(2): "numpy key",
    }
    out = to_jsonable(obj)
    assert out == {
        "i": 3, "f": 0.5, "b": True, "nan": None, "arr": [[1.0, None], [2.0, 3.0]],
        "ints": [0, 1, 2], "path": str(Path("a/b")), "tup": [1, [2, 3]], "set": [1, 2, 3],
        "pt": {"x": 1.0, "tags": ["a"]}, "1": "int key", "2": "numpy key",
    }
    assert type(out["i"]) is int and type(out["b"]) is bool
    json.dumps(out, allow_nan=False)
    kept = to_jsonable({"nan": math.nan, "a": np.array([np.nan])}, allow_nan=True)
    assert math.isnan(kept["nan"]) and math.isnan(kept["a"][0])


def test_to_jsonable_names_where_it_fails():
    with pytest.raises(TypeError, match=r"obj\['a'\]\[1\]: cannot write object"):
        to_jsonable({"a": [1, object()]})
    with pytest.raises(TypeError, match="dtype <U1"):
        to_jsonable(np.array(["x"]))
    with pytest.raises(TypeError, match="JSON key"):
        to_jsonable({(1, 2): 3})


_json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(), st.text(max_size=4),
    st.integers(-100, 100).map(np.int64), st.floats(width=32).map(np.float32),
    hnp.arrays(np.float64, st.integers(0, 3)),
)
_json_tree = st.recursive(
    _json_leaf,
    lambda kids: st.one_of(st.lists(kids, max_size=3), st.tuples(kids, kids),
                           st.dictionaries(st.text(max_size=3), kids, max_size=3)),
    max_leaves=10,
)


@settings(max_examples=60)
@given(_json_tree)
def test_to_jsonable_output_is_strict_json(obj):
    out = to_jsonable(obj)
    text = json.dumps(out, allow_nan=False)  # raises if anything non-JSON survived
    assert json.loads(text) == out
    assert to_jsonable(out) == out  # idempotent


def test_is_jsonable_and_jsonable_params(caplog):
    assert is_jsonable({"a": [1, 2.5, None]}) and not is_jsonable({"a": np.int64(1)})
    with caplog.at_level(logging.WARNING, logger="fabplace.validation"):
        out = jsonable_params({"k": np.int64(4), "grid": (2, 3), "rng": np.random.RandomState(0),
                               "x": math.nan})
    assert out["k"] == 4 and out["grid"] == [2, 3] and math.isnan(out["x"])
    assert "rng" not in out and "rng=" in caplog.text


# ----------------------------------------------------------------------------- ParamsMixin
class _Thing(ParamsMixin):
    def __init__(self, size=3, *, shape=(2, 2), rate=0.5):
        self.size = size
        self.shape = shape
        self.rate = rate


def test_params_mixin():
    t = _Thing(np.int64(4), shape=(1, 2))
    assert t.get_params() == {"size": 4, "shape": [1, 2], "rate": 0.5}
    assert type(t.get_params()["size"]) is int
    assert repr(t) == "_Thing(size=4, shape=[1, 2], rate=0.5)"
    assert _Thing(**t.get_params()) == t and hash(_Thing(**t.get_params())) == hash(t)
    assert t != _Thing(4, shape=(1, 3)) and t != "_Thing"
    assert t.set_params(rate=0.25) is t and t.rate == 0.25
    with pytest.raises(ValueError, match=r"invalid parameter 'speed' for _Thing; valid: \['rate'"):
        t.set_params(speed=1)
    t.set_params(rate=object())  # an odd value is kept as it is, not refused
    assert isinstance(t.get_params()["rate"], object)


def test_descriptors_and_extractors_share_the_mixin():
    from fabplace.descriptors import DESCRIPTORS
    from fabplace.features import EXTRACTORS

    for cls in (*DESCRIPTORS.values(), *EXTRACTORS.values()):
        assert issubclass(cls, ParamsMixin), cls
        assert cls.get_params is ParamsMixin.get_params, cls
        obj = cls()
        assert cls(**json.loads(json.dumps(obj.get_params()))) == obj


def test_single_definitions():
    from fabplace import binarize, presets
    from fabplace.evaluation import compact_eval

    assert presets.BINARIZATION_MODES is binarize.MODES
    assert compact_eval.DESCRIPTOR_PARAMS is presets.PRESET_DESCRIPTOR_PARAMS
    with pytest.raises(AttributeError):
        presets.NO_SUCH_NAME  # noqa: B018
