"""Package-wide argument checks, random-state handling and JSON conversion (Base layer).

Every layer validates its inputs with these functions, so that one kind of mistake gets
one kind of message everywhere:

- scalars: :func:`check_int`, :func:`check_float`, :func:`check_probability`,
  :func:`check_bool`, :func:`check_choice`;
- arrays: :func:`check_observations` (binary FAB-MAP observations, dense or sparse) and
  :func:`check_matrix` (real ``(n, D)`` matrices such as global descriptors);
- seeds: :func:`check_random_state` (numpy only: scikit-learn's rule without importing
  scikit-learn) and :func:`jsonable_random_state` (what a file header can store);
- JSON: :func:`to_jsonable`, :func:`is_jsonable` and :func:`jsonable_params`.

Checks raise ``TypeError`` for a wrong type and ``ValueError`` for a wrong value, each with
a one-line message that names the argument. They return the value converted to its plain
Python / numpy form, so callers write ``n = check_int("n", n, 1)``.

This module imports nothing of fabplace, so any layer (even :mod:`fabplace.io`) may use it.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import numbers
import os
from typing import Any, Mapping

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "check_int",
    "check_float",
    "check_probability",
    "check_bool",
    "check_choice",
    "check_observations",
    "check_matrix",
    "check_random_state",
    "jsonable_random_state",
    "to_jsonable",
    "is_jsonable",
    "jsonable_params",
]


# --------------------------------------------------------------------------- scalars
def _is_bool(value) -> bool:
    return isinstance(value, (bool, np.bool_))


def _range_text(low, high, strict_low: bool, strict_high: bool) -> str:
    """``">= 0"``, ``"> 0"``, ``"<= 1"`` or ``"in [0, 1)"``-style text for a range."""
    if low is not None and high is not None:
        return f"in {'(' if strict_low else '['}{low}, {high}{')' if strict_high else ']'}"
    if low is not None:
        return f"{'>' if strict_low else '>='} {low}"
    if high is not None:
        return f"{'<' if strict_high else '<='} {high}"
    return ""


def check_int(name: str, value, low: int | None = None, high: int | None = None) -> int:
    """Validate an integer parameter (``bool`` is refused, numpy integers are accepted).

    Parameters
    ----------
    name : str
        Argument name, used in the messages.
    value : object
        The value to check.
    low, high : int, optional
        Inclusive bounds.

    Returns
    -------
    int
        ``value`` as a Python ``int``.

    Raises
    ------
    TypeError
        ``value`` is not an integer (floats such as ``3.0`` and booleans included).
    ValueError
        ``value`` lies outside ``[low, high]``.
    """
    if _is_bool(value) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer; got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{name} must be {_range_text(low, high, False, False)}; got {value}")
    return int(value)


def check_float(
    name: str,
    value,
    low: float | None = None,
    high: float | None = None,
    *,
    strict_low: bool = False,
    strict_high: bool = False,
) -> float:
    """Validate a finite real parameter (``bool`` is refused, integers are accepted).

    Parameters
    ----------
    name, value
        As in :func:`check_int`.
    low, high : float, optional
        Bounds; inclusive unless ``strict_low`` / ``strict_high``.
    strict_low, strict_high : bool, default False
        Exclude the bound itself (``strict_low=True, low=0`` means "> 0").

    Returns
    -------
    float
        ``value`` as a Python ``float``.

    Raises
    ------
    TypeError
        ``value`` is not a real number.
    ValueError
        ``value`` is NaN, infinite or outside the range.
    """
    if _is_bool(value) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number; got {value!r}")
    value = float(value)
    bounds = _range_text(low, high, strict_low, strict_high)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite{' and ' + bounds if bounds else ''}; got {value}")
    if low is not None and (value < low or (strict_low and value == low)):
        raise ValueError(f"{name} must be {bounds}; got {value}")
    if high is not None and (value > high or (strict_high and value == high)):
        raise ValueError(f"{name} must be {bounds}; got {value}")
    return value


def check_probability(
    name: str, value, *, strict_low: bool = False, strict_high: bool = False
) -> float:
    """Validate a probability: a finite real in ``[0, 1]`` (ends excluded on request).

    Parameters
    ----------
    name, value
        As in :func:`check_int`.
    strict_low, strict_high : bool, default False
        Exclude 0 / 1 (``strict_low=strict_high=True`` asks for the open interval (0, 1)).

    Returns
    -------
    float

    Raises
    ------
    TypeError
        ``value`` is not a real number.
    ValueError
        ``value`` is NaN or outside the interval.
    """
    return check_float(name, value, 0, 1, strict_low=strict_low, strict_high=strict_high)


def check_bool(name: str, value) -> bool:
    """Validate a flag: ``True``/``False`` or a numpy bool (not 0/1, not strings).

    Returns
    -------
    bool

    Raises
    ------
    TypeError
        ``value`` is not a boolean.
    """
    if not _is_bool(value):
        raise TypeError(f"{name} must be True or False; got {value!r}")
    return bool(value)


def check_choice(name: str, value, choices):
    """Validate that ``value`` is one of ``choices``.

    Parameters
    ----------
    name : str
        Argument name, used in the message.
    value : object
        The value to check. When every choice is a string, ``value`` must be a string too.
    choices : sequence
        The accepted values (shown in the message).

    Returns
    -------
    object
        ``value`` unchanged.

    Raises
    ------
    ValueError
        ``value`` is not one of ``choices`` (unhashable values included).
    """
    choices = tuple(choices)
    ok = not (all(isinstance(c, str) for c in choices) and not isinstance(value, str))
    if ok:
        try:
            ok = value in choices
        except TypeError:  # e.g. an array compared with strings
            ok = False
    if not ok:
        raise ValueError(f"{name} must be one of {choices}; got {value!r}")
    return value


# --------------------------------------------------------------------------- arrays
def _looks_sparse(X) -> bool:
    # scipy.sparse matrices and arrays (and look-alikes), recognised without importing scipy
    return hasattr(X, "tocsr") or hasattr(X, "tocoo")


def _sparse_module(X):
    """``scipy.sparse`` when ``X`` is one of its matrices, else None."""
    if not _looks_sparse(X):
        return None
    import scipy.sparse as sp  # only here: this module stays cheap to import

    return sp if sp.issparse(X) else None


def check_observations(X, *, name="X", allow_sparse=False, allow_1d=False, n_words=None,
                       words_name="the tree"):
    """Validate a binary observation matrix and coerce it once.

    Parameters
    ----------
    X : array-like or scipy.sparse matrix, shape (n, V) (or (V,) if ``allow_1d``)
        Values must be 0/1 (bool or any integer/float dtype holding only 0 and 1).
    name : str
        Name used in error messages.
    allow_sparse : bool
        Return sparse input as CSR with uint8 data instead of densifying it.
    allow_1d : bool
        Accept one observation of shape (V,) and return it as (1, V).
    n_words : int, optional
        Required number of columns.
    words_name : str
        What ``n_words`` belongs to, for the mismatch message.

    Returns
    -------
    ndarray of uint8, C-contiguous, shape (n, V), or scipy.sparse.csr_matrix
        Sparse input comes back canonical (summed duplicates, no explicit zeros).

    Raises
    ------
    TypeError
        Non-numeric dtype.
    ValueError
        Wrong shape, NaN/inf, values other than 0 and 1, or a column count other than
        ``n_words``.
    """
    sp = _sparse_module(X)
    if sp is not None:
        X = sp.csr_matrix(X, copy=True)
        X.sum_duplicates()
        if X.ndim != 2:
            raise ValueError(f"{name} must be 2-D, got shape {X.shape}")
        data = X.data
        if not (np.issubdtype(data.dtype, np.number) or data.dtype == bool) or np.iscomplexobj(data):
            raise TypeError(f"{name} has dtype {data.dtype}; expected a binary (bool/int/float) matrix")
        if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
            raise ValueError(f"{name} contains NaN or inf; observations must be 0/1")
        if data.size and not np.all((data == 0) | (data == 1)):
            bad = np.unique(data[(data != 0) & (data != 1)])[:5]
            raise ValueError(f"{name} must be binary (0/1), found values {bad.tolist()}; "
                             "binarise it first (e.g. X > 0)")
        X.data = data.astype(np.uint8)
        X.eliminate_zeros()
        if not allow_sparse:
            X = np.ascontiguousarray(X.toarray(), dtype=np.uint8)
    else:
        X = np.asarray(X)
        if X.dtype == object or X.dtype.kind not in "biuf":
            raise TypeError(f"{name} has dtype {X.dtype}; expected a binary (bool/int/float) array")
        if X.ndim == 1 and allow_1d:
            X = X[None, :]
        if X.ndim != 2:
            expect = "(n, V) or (V,)" if allow_1d else "(n, V)"
            raise ValueError(f"{name} must have shape {expect}, got shape {X.shape}")
        if X.dtype == bool:
            X = X.view(np.uint8)
        elif X.size:
            if X.dtype.kind == "f" and not np.all(np.isfinite(X)):
                raise ValueError(f"{name} contains NaN or inf; observations must be 0/1")
            if X.dtype == np.uint8:
                ok = X.max() <= 1
            else:
                ok = np.all((X == 0) | (X == 1))
            if not ok:
                bad = np.unique(X[(X != 0) & (X != 1)])[:5]
                raise ValueError(f"{name} must be binary (0/1), found values {bad.tolist()}; "
                                 "binarise it first (e.g. X > 0)")
        X = np.ascontiguousarray(X, dtype=np.uint8)
    if n_words is not None and X.shape[1] != n_words:
        raise ValueError(f"{name}: observation has {X.shape[1]} columns but {words_name} has "
                         f"{n_words} words")
    return X


def check_matrix(X, name: str = "X", *, min_features: int = 0) -> np.ndarray:
    """Validate a dense real matrix (descriptors, points) and coerce it once.

    Parameters
    ----------
    X : array-like, shape (N, D)
        Integer or float values (``bool``, complex and object arrays are refused).
        ``N`` may be 0.
    name : str
        Name used in error messages.
    min_features : int, default 0
        Smallest accepted ``D``.

    Returns
    -------
    ndarray of float64, C-contiguous, shape (N, D)

    Raises
    ------
    TypeError
        Sparse input or a non-real dtype.
    ValueError
        Not 2-D, fewer than ``min_features`` columns, or NaN/inf values.
    """
    if _looks_sparse(X):  # np.asarray would box it in an object array
        raise TypeError(f"{name} is a sparse matrix; sparse input is not supported, pass a "
                        f"dense array ({name}.toarray())")
    arr = np.asarray(X)
    if arr.dtype == object or arr.dtype.kind not in "iuf":
        raise TypeError(f"{name} must be a real numeric array; got dtype {arr.dtype}")
    if arr.ndim != 2:
        hint = ""
        if arr.ndim == 1:
            hint = (f"; use {name}[None, :] for one sample or {name}.reshape(-1, 1) for one "
                    "feature")
        raise ValueError(f"{name} must be 2-D (n_samples, n_features); got shape {arr.shape}{hint}")
    if arr.shape[1] < min_features:
        raise ValueError(f"{name} has {arr.shape[1]} feature(s) (shape={arr.shape}) while a "
                         f"minimum of {min_features} is required.")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if arr.size and not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=1)))
        raise ValueError(f"{name} contains NaN or infinite values ({bad} row(s)); "
                         "remove or repair them")
    return arr


# --------------------------------------------------------------------------- random state
def check_random_state(seed) -> np.random.RandomState:
    """Turn ``seed`` into a ``numpy.random.RandomState`` (scikit-learn's rule, numpy only).

    Same rule and same random streams as ``sklearn.utils.check_random_state``, so results
    stay bit-identical, without importing scikit-learn (about a second at start-up).

    Parameters
    ----------
    seed : None, int or numpy.random.RandomState
        ``None`` (or the ``numpy.random`` module) gives numpy's global RandomState; an int
        a new ``RandomState(seed)``; a RandomState is returned as it is (shared, so draws
        advance it).

    Returns
    -------
    numpy.random.RandomState

    Raises
    ------
    ValueError
        Any other value (``numpy.random.Generator`` included: the kernels and the saved
        models rely on RandomState streams).
    """
    if seed is None or seed is np.random:
        return np.random.mtrand._rand
    if isinstance(seed, numbers.Integral):
        return np.random.RandomState(seed)
    if isinstance(seed, np.random.RandomState):
        return seed
    raise ValueError(f"{seed!r} cannot be used to seed a numpy.random.RandomState instance")


def jsonable_random_state(random_state, *, warn: bool = True) -> int | None:
    """What a file header can store of a ``random_state`` parameter: an int or None.

    A RandomState object (or anything else that is not an integer) cannot be written to
    JSON; it is stored as None, with a warning when ``warn``.

    Parameters
    ----------
    random_state : None, int or numpy.random.RandomState
    warn : bool, default True
        Log a warning when the value is dropped.

    Returns
    -------
    int or None
    """
    if random_state is None:
        return None
    if isinstance(random_state, numbers.Integral) and not _is_bool(random_state):
        return int(random_state)
    if warn:
        logger.warning("random_state %r cannot be saved; storing None", random_state)
    return None


# --------------------------------------------------------------------------- JSON
def to_jsonable(obj: Any, *, allow_nan: bool = False, _where: str = "obj") -> Any:
    """Convert ``obj`` to plain JSON types.

    numpy scalars and arrays become Python numbers and (nested) lists, paths become
    strings, tuples and sets lists, dataclasses dicts; dict keys become strings. NaN and
    +-inf become ``None`` (JSON has no such numbers) unless ``allow_nan``.

    Parameters
    ----------
    obj : object
    allow_nan : bool, default False
        Keep non-finite floats as floats (Python's ``json`` writes them as ``NaN`` /
        ``Infinity``; strict JSON readers refuse them).

    Returns
    -------
    object
        Built from ``None``, ``bool``, ``int``, ``float``, ``str``, ``list`` and ``dict``.

    Raises
    ------
    TypeError
        For any other type, naming where in ``obj`` it sits.
    """
    if obj is None or isinstance(obj, (str, bool)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, numbers.Integral):
        return int(obj)
    if isinstance(obj, numbers.Real):
        x = float(obj)
        return x if (allow_nan or math.isfinite(x)) else None
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"{_where}: cannot write an array of dtype {obj.dtype} to JSON")
        if obj.dtype.kind == "f" and not allow_nan:
            # object array so NaN/inf can become None without a Python loop per element
            out = obj.astype(object)
            out[~np.isfinite(obj)] = None
            return out.tolist()
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        return to_jsonable(fields, allow_nan=allow_nan, _where=_where)
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if isinstance(k, str):
                key = k
            elif isinstance(k, (bool, int, float, np.generic)):
                key = str(to_jsonable(k, allow_nan=allow_nan, _where=f"{_where} key"))
            else:
                raise TypeError(f"{_where}: dict key {k!r} cannot be a JSON key")
            out[key] = to_jsonable(v, allow_nan=allow_nan, _where=f"{_where}[{k!r}]")
        return out
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=repr) if isinstance(obj, (set, frozenset)) else obj
        return [to_jsonable(v, allow_nan=allow_nan, _where=f"{_where}[{i}]")
                for i, v in enumerate(items)]
    raise TypeError(f"{_where}: cannot write {type(obj).__name__} to JSON")


def is_jsonable(value) -> bool:
    """True when ``json.dumps(value)`` succeeds as it is (no conversion)."""
    try:
        json.dumps(value)
        return True
    except (TypeError, ValueError):
        return False


def jsonable_params(params: Mapping[str, Any], *, what: str = "parameter") -> dict[str, Any]:
    """Parameters for a file header: each value through :func:`to_jsonable`, or left out.

    A value that cannot be converted (an RNG object, a callable) is not stored; a warning
    names it. Non-finite floats are kept (Python's ``json`` writes ``NaN``).

    Parameters
    ----------
    params : mapping of str to object
    what : str, default "parameter"
        Word used in the warning.

    Returns
    -------
    dict
    """
    out = {}
    for k, v in params.items():
        try:
            out[k] = to_jsonable(v, allow_nan=True, _where=str(k))
        except TypeError:
            logger.warning("%s %s=%r is not JSON-serialisable; not stored", what, k, v)
    return out
