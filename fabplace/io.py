"""Saving and loading fabplace models: ``.npz`` archives with a JSON header.

Every saved model is one ``.npz`` file holding named numeric arrays plus an array
``__header__`` with a UTF-8 JSON document::

    {"format": "fabplace", "kind": "<vocabulary|chow_liu_tree|place_map|...>",
     "format_version": <int>, "fabplace_version": "<x.y.z>", "params": {...}}

Files are written atomically (temporary file in the same folder, then ``os.replace``) so
a crash never leaves a half-written model in place of a good one. Loading never
unpickles (``allow_pickle=False``) and turns every failure into a :class:`FormatError`
that names the file and the problem.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .exceptions import FormatError

logger = logging.getLogger(__name__)

FORMAT_NAME = "fabplace"
HEADER_KEY = "__header__"


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", **open_kwargs):
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    A failure inside the ``with`` block removes the temporary file and leaves any
    existing ``path`` untouched, so a crash never destroys a saved model or result.

    Parameters
    ----------
    path : path-like
        Final destination (its folder is created if needed).
    mode : {"wb", "w"}
        Binary or text.
    **open_kwargs
        Passed to :func:`os.fdopen` (e.g. ``encoding``, ``newline``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **open_kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates 0600 files; give the result the usual permissions
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def peek_header(path) -> dict:
    """The JSON header of a fabplace ``.npz`` without loading its arrays.

    Returns ``{}`` when the file cannot be read as one: :func:`load_npz` then reports the
    problem properly. Used to decide which class should load a file.
    """
    try:
        with np.load(Path(path), allow_pickle=False) as data:
            raw = data[HEADER_KEY]
        header = json.loads(bytes(raw.astype(np.uint8)).decode("utf-8"))
        return header if isinstance(header, dict) else {}
    except Exception:  # noqa: BLE001 - any failure is reported by load_npz afterwards
        return {}


def _fabplace_version() -> str:
    from . import __version__

    return __version__


def save_npz(
    path: str | os.PathLike,
    kind: str,
    arrays: Mapping[str, np.ndarray],
    *,
    format_version: int,
    params: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``arrays`` and a JSON header to ``path`` atomically.

    Parameters
    ----------
    path : path-like
        Destination; ``.npz`` is appended if missing.
    kind : str
        What the file holds (checked again by :func:`load_npz`).
    arrays : mapping of str to ndarray
        Numeric arrays only (object arrays are refused: they would need pickle).
    format_version : int
        Version of this kind's layout.
    params : mapping, optional
        JSON-serialisable parameters stored in the header.

    Returns
    -------
    Path
        The path written.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    header = {
        "format": FORMAT_NAME,
        "kind": kind,
        "format_version": int(format_version),
        "fabplace_version": _fabplace_version(),
        "params": dict(params or {}),
    }
    payload: dict[str, np.ndarray] = {}
    for name, value in arrays.items():
        if name == HEADER_KEY:
            raise ValueError(f"array name {HEADER_KEY!r} is reserved")
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; only numeric arrays can be saved")
        payload[name] = arr
    payload[HEADER_KEY] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    with atomic_write(path, "wb") as fh:
        np.savez_compressed(fh, **payload)
    logger.debug("saved %s (%s v%d) to %s", kind, FORMAT_NAME, format_version, path)
    return path


def load_npz(
    path: str | os.PathLike,
    kind: str,
    *,
    max_version: int,
    required: tuple[str, ...] = (),
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save_npz` and check what it is.

    Parameters
    ----------
    path : path-like
        File to read.
    kind : str
        Expected kind; a different kind raises :class:`FormatError`.
    max_version : int
        Newest layout version this fabplace understands; newer files are refused.
    required : tuple of str
        Array names that must be present.

    Returns
    -------
    arrays : dict of str to ndarray
        All arrays (fully read into memory).
    header : dict
        The decoded JSON header.

    Raises
    ------
    FormatError
        Missing, truncated, corrupt, wrong-kind, future-version or incomplete file.
    """
    path = Path(path)
    if not path.exists():
        raise FormatError(f"{path}: no such file")
    if not path.is_file():
        raise FormatError(f"{path}: not a regular file")
    try:
        data = np.load(path, allow_pickle=False)
        if not hasattr(data, "files"):
            raise FormatError(f"{path}: not an .npz archive (a bare .npy array?)")
        with data:  # closes the archive on every path out, errors included
            names = list(data.files)
            if HEADER_KEY not in names:
                raise FormatError(f"{path}: no fabplace header; not a fabplace file")
            raw = data[HEADER_KEY]
            arrays = {n: data[n] for n in names if n != HEADER_KEY}
    except FormatError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zlib_error()) as exc:
        raise FormatError(f"{path}: unreadable or truncated file ({type(exc).__name__}: {exc})") from exc
    try:
        header = json.loads(bytes(raw.astype(np.uint8)).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: corrupt header ({exc})") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise FormatError(f"{path}: header does not name format {FORMAT_NAME!r}")
    found_kind = header.get("kind")
    if found_kind != kind:
        raise FormatError(f"{path}: holds a {found_kind!r}, expected a {kind!r}")
    version = header.get("format_version")
    if not isinstance(version, int):
        raise FormatError(f"{path}: header has no integer format_version")
    if version > max_version:
        raise FormatError(
            f"{path}: {kind} format version {version} is newer than this fabplace "
            f"({_fabplace_version()}) understands (<= {max_version}); upgrade fabplace"
        )
    if version < 1:
        raise FormatError(f"{path}: invalid format_version {version}")
    missing = [n for n in required if n not in arrays]
    if missing:
        raise FormatError(f"{path}: {kind} file lacks arrays {missing}")
    header.setdefault("params", {})
    return arrays, header


def zlib_error():
    import zlib

    return zlib.error


OBSERVATIONS_KIND = "observations"
OBSERVATIONS_VERSION = 1


def save_observations(path, observations, *, params: Mapping[str, Any] | None = None) -> Path:
    """Save a binary observation matrix sparsely (CSR row pointers + column indices).

    Parameters
    ----------
    path : path-like
    observations : array-like of shape (n_images, n_bits)
        Values > 0 count as observed.
    params : mapping, optional
        Provenance stored in the header.
    """
    import scipy.sparse as sp

    X = sp.csr_matrix(observations)
    X.eliminate_zeros()
    X.sort_indices()
    return save_npz(
        path,
        OBSERVATIONS_KIND,
        {
            "indptr": X.indptr.astype(np.int64),
            "indices": X.indices.astype(np.int32),
            "shape": np.asarray(X.shape, dtype=np.int64),
        },
        format_version=OBSERVATIONS_VERSION,
        params=params,
    )


def load_observations(path) -> tuple[np.ndarray, dict[str, Any]]:
    """Load a matrix written by :func:`save_observations` as dense uint8 (n_images, n_bits)."""
    arrays, header = load_npz(
        path, OBSERVATIONS_KIND, max_version=OBSERVATIONS_VERSION, required=("indptr", "indices", "shape")
    )
    shape = tuple(int(s) for s in arrays["shape"])
    indptr, indices = arrays["indptr"], arrays["indices"]
    if len(shape) != 2 or indptr.shape != (shape[0] + 1,) or (indices.size and (indices.min() < 0 or indices.max() >= shape[1])) or indptr[-1] != indices.size:
        raise FormatError(f"{path}: inconsistent sparse observation arrays")
    X = np.zeros(shape, dtype=np.uint8)
    rows = np.repeat(np.arange(shape[0]), np.diff(indptr))
    X[rows, indices] = 1
    return X, header
