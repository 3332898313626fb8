"""Saving and loading fabplace models: ``.npz`` archives with a JSON header.

Every saved model is one ``.npz`` file holding named numeric arrays plus an array
``__header__`` with a UTF-8 JSON document::

    {"format": "fabplace", "kind": "<vocabulary|chow_liu_tree|place_map|...>",
     "format_version": <int>, "fabplace_version": "<x.y.z>", "params": {...}}

Files are written atomically (temporary file ``.NAME.<pid>.<random>.tmp`` in the same
folder, then ``os.replace``) so a crash never leaves a half-written model in place of a good
one; a writer killed outright leaves its temporary file, which the next save to the same
target removes once that pid is gone (:func:`remove_stale_temps`).

Loading never unpickles and trusts nothing in the file: every ``.npy`` member's declared
shape is checked against the bytes present before anything is allocated
(:func:`read_npy_stream`), only plain numeric dtypes are accepted, and every failure,
whatever the zip, zlib or numpy layer raised, becomes a :class:`FormatError` that names the
file and the problem. :class:`HeaderParams`, :func:`int_array` and :func:`float_array` give
the loaders typed, range-checked access to header parameters and arrays.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import numbers
import os
import re
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import numpy.lib.format as npy_format

from .exceptions import FormatError

logger = logging.getLogger(__name__)

FORMAT_NAME = "fabplace"
HEADER_KEY = "__header__"

_NPY_MAGIC = b"\x93NUMPY"
# deflate expands data by at most ~1032:1, so a member claiming more is corrupt; checking it
# before reading bounds what a damaged size field can make us allocate
_MAX_DEFLATE_RATIO = 1100
_READ_CHUNK = 1 << 24
# temporary files of atomic_write: .NAME.<writer pid>.<random>.tmp[<suffix>]
_TEMP_RE = r"\.(?P<pid>[0-9]{1,10})\.[A-Za-z0-9_]{4,16}\.tmp"


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (a process we may not signal counts as alive)."""
    if pid <= 0:
        return True  # not a real writer id: never treat its file as stale
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, OSError):
        return True
    return True


def remove_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Delete temporary files of earlier saves to ``path`` whose writer process is gone.

    :func:`atomic_write` names its temporary file ``.NAME.<pid>.<random>.tmp`` (plus a
    suffix for writers that need one, e.g. ``.yml`` for OpenCV). A writer killed before it
    could clean up (``kill -9``, power loss) leaves that file behind; this removes every such
    file of the same target whose pid no longer exists. Files of live writers (including
    other threads of this process) are never touched, nor files of other targets.

    Parameters
    ----------
    path : path-like
        The save target (not the temporary file).

    Returns
    -------
    list of Path
        The files removed. Failures (a file vanishing, permissions) are logged, not raised:
        cleaning up must never make a save fail.
    """
    path = Path(path)
    # an optional suffix of at most two short parts (".yml", ".yml.gz"): never a whole
    # file name, so the temporary files of another target cannot match
    pattern = re.compile(re.escape("." + path.name) + _TEMP_RE + r"(\.[A-Za-z0-9]{1,8}){0,2}$")
    removed = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError as exc:
        logger.debug("cannot list %s for stale temporary files: %s", path.parent, exc)
        return removed
    for entry in entries:
        m = pattern.match(entry.name)
        if m is None or _pid_alive(int(m.group("pid"))):
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            os.unlink(entry.path)
        except FileNotFoundError:
            continue  # another writer cleaned it up first
        except OSError as exc:
            logger.warning("cannot remove stale temporary file %s: %s", entry.path, exc)
            continue
        logger.info("removed %s, left by an interrupted save (process %s)", entry.path,
                    m.group("pid"))
        removed.append(Path(entry.path))
    return removed


def make_temp_file(path: str | os.PathLike, suffix: str = "") -> tuple[int, str]:
    """Create the temporary file of an atomic save to ``path`` (after removing stale ones).

    Parameters
    ----------
    path : path-like
        The save target; its folder is created if needed.
    suffix : str
        Appended after ``.tmp`` (OpenCV picks its format from the name, e.g. ``.yml``).

    Returns
    -------
    fd : int
        Open descriptor (mode 0600) of the new, empty file.
    name : str
        Its path, ``.NAME.<pid>.<random>.tmp<suffix>`` beside ``path``: the pid lets
        :func:`remove_stale_temps` tell a dead writer's leftovers from a live writer's file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    return tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp" + suffix,
                            dir=path.parent)


def publish_temp_file(tmp: str | os.PathLike, path: str | os.PathLike) -> None:
    """Give a finished temporary file the usual permissions and rename it onto ``path``."""
    # mkstemp creates 0600 files; give the result the usual permissions
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_temp_file(path: str | os.PathLike, suffix: str = ""):
    """The temporary file of an atomic save: published onto ``path`` on success, else removed.

    The caller writes the file (and syncs it to disk) inside the ``with`` block; a clean exit
    then gives it the usual permissions and renames it onto ``path``
    (:func:`publish_temp_file`), while any exception (``KeyboardInterrupt`` included) deletes
    it and leaves an existing ``path`` untouched.

    Parameters
    ----------
    path : path-like
        The save target; its folder is created if needed.
    suffix : str
        As in :func:`make_temp_file`.

    Yields
    ------
    fd : int
        Open descriptor of the new, empty file; the caller closes it.
    name : str
        Its path.
    """
    fd, tmp = make_temp_file(path, suffix=suffix)
    try:
        yield fd, tmp
        publish_temp_file(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", **open_kwargs):
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    A failure inside the ``with`` block removes the temporary file and leaves any
    existing ``path`` untouched, so a crash never destroys a saved model or result. A
    writer killed outright leaves its temporary file behind; the next save to the same
    ``path`` removes it (see :func:`remove_stale_temps`).

    Parameters
    ----------
    path : path-like
        Final destination (its folder is created if needed).
    mode : {"wb", "w"}
        Binary or text.
    **open_kwargs
        Passed to :func:`os.fdopen` (e.g. ``encoding``, ``newline``).
    """
    with atomic_temp_file(path) as (fd, _), os.fdopen(fd, mode, **open_kwargs) as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`).

    Line ends are written as they are in ``text`` (no ``\\n`` translation).

    Returns
    -------
    Path
        ``path``.
    """
    with atomic_write(path, "w", encoding=encoding, newline="") as fh:
        fh.write(text)
    return Path(path)


def peek_header(path) -> dict:
    """The JSON header of a fabplace ``.npz`` without loading its arrays.

    Returns ``{}`` when the file cannot be read as one: :func:`load_npz` then reports the
    problem properly. Used to decide which class should load a file.
    """
    try:
        raw = _read_npz(Path(path), only=HEADER_KEY).get(HEADER_KEY)
        header = _decode_header(raw)
    except Exception:  # noqa: BLE001 - any failure is reported by load_npz afterwards
        return {}
    return header if isinstance(header, dict) else {}


def peek_params(path) -> dict:
    """The header ``params`` of a fabplace ``.npz`` (``{}`` if unreadable or not an object)."""
    params = peek_header(path).get("params", {})
    return params if isinstance(params, dict) else {}


def _one_line(exc: BaseException, limit: int = 200) -> str:
    """``exc`` as a short single line (parsers put newlines and whole inputs in messages)."""
    text = " ".join(str(exc).split())
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _short_repr(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_npy_stream(fh, size: int) -> np.ndarray:
    """Read one ``.npy`` stream of ``size`` bytes (header + data) without trusting it.

    Unlike :func:`numpy.load`, the declared shape is checked against the bytes actually
    present *before* anything is allocated, so a damaged header cannot ask for terabytes;
    only plain numeric dtypes (bool, integers, floats) are accepted, never objects.

    Parameters
    ----------
    fh : binary file object
        Positioned at the start of the stream (a real file or a zip member).
    size : int
        Length of the stream in bytes.

    Returns
    -------
    ndarray
        In native byte order.

    Raises
    ------
    ValueError
        (or whatever the numpy header parser raises) on any malformed stream.
    """
    version = npy_format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = npy_format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = npy_format.read_array_header_2_0(fh)
    else:  # 3.0 only adds utf-8 field names, which plain numeric arrays never have
        raise ValueError(f"unsupported .npy format version {version}")
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None \
            or dtype.kind not in "biuf":
        raise ValueError(f"dtype {dtype} is not a plain numeric type")
    count = math.prod(shape)  # Python integers: no overflow
    nbytes = count * dtype.itemsize
    left = size - fh.tell()
    if nbytes != left:
        raise ValueError(f"header declares shape {shape} of {dtype} ({nbytes} bytes) but "
                         f"{left} bytes of data follow")
    out = np.empty(count, dtype=dtype)
    view = memoryview(out.view(np.uint8))
    pos = 0
    while pos < nbytes:
        got = fh.readinto(view[pos: pos + _READ_CHUNK])
        if not got:
            raise ValueError(f"data ends after {pos} of {nbytes} bytes")
        pos += got
    if fh.read(1):  # also makes zipfile verify the member's CRC
        raise ValueError("data continues past the declared shape")
    out = out.reshape(shape, order="F" if fortran else "C")
    if not out.dtype.isnative:
        out = out.astype(out.dtype.newbyteorder("="))
    return out


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Read a plain numeric ``.npy`` file without trusting its header (see
    :func:`read_npy_stream`); never unpickles.

    Raises
    ------
    FormatError
        Missing, unreadable, truncated or corrupt file, or a non-numeric dtype; the
        message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    try:
        with open(path, "rb") as fh:
            return read_npy_stream(fh, os.fstat(fh.fileno()).st_size)
    except Exception as exc:  # noqa: BLE001 - decoding a foreign file, as in load_npz
        raise FormatError(f"{path}: not a readable numeric .npy array ({_one_line(exc)})") \
            from exc


def _read_npz(path: Path, only: str | None = None) -> dict[str, np.ndarray]:
    """Arrays of an ``.npz`` (only the member ``only`` if given), every member checked.

    Raises whatever zipfile / zlib / numpy's header parser raise on malformed bytes, or
    ValueError for what :func:`read_npy_stream` and the member checks refuse.
    """
    archive_size = path.stat().st_size
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            name = info.filename
            if not name.endswith(".npy"):
                raise ValueError(f"member {name!r} is not an .npy array")
            key = name[:-4]
            if only is not None and key != only:
                continue
            if key in out:
                raise ValueError(f"member {name!r} appears twice")
            if info.flag_bits & 0x1:
                raise ValueError(f"member {name!r} is encrypted")
            if info.compress_size > archive_size:
                raise ValueError(f"member {name!r} claims {info.compress_size} bytes, more "
                                 f"than the whole file ({archive_size})")
            if info.compress_type == zipfile.ZIP_STORED:
                if info.file_size != info.compress_size:
                    raise ValueError(f"stored member {name!r} has inconsistent sizes")
            elif info.compress_type == zipfile.ZIP_DEFLATED:
                if info.file_size > _MAX_DEFLATE_RATIO * info.compress_size + 4096:
                    raise ValueError(f"member {name!r} claims an impossible compression "
                                     f"ratio ({info.file_size} from {info.compress_size} bytes)")
            else:
                raise ValueError(f"member {name!r} uses compression method "
                                 f"{info.compress_type}; fabplace writes deflate")
            with zf.open(info) as fh:
                out[key] = read_npy_stream(fh, info.file_size)
    return out


def _decode_header(raw) -> Any:
    """The JSON value stored in the header array (ValueError/RecursionError if corrupt)."""
    if raw is None or raw.dtype != np.uint8 or raw.ndim != 1:
        raise ValueError("the header is not a 1-D uint8 array")
    return json.loads(raw.tobytes().decode("utf-8"))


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
        with open(path, "rb") as fh:
            magic = fh.read(len(_NPY_MAGIC))
    except OSError as exc:
        raise FormatError(f"{path}: cannot read file ({_one_line(exc)})") from exc
    if magic == _NPY_MAGIC:
        raise FormatError(f"{path}: not an .npz archive (a bare .npy array?)")
    try:
        arrays = _read_npz(path)
    except Exception as exc:  # noqa: BLE001 - see below
        # Decoding a foreign file: zipfile, zlib and numpy's header parser (tokenize,
        # ast.literal_eval) raise a long, undocumented tail of exception types on damaged
        # bytes (BadZipFile, NotImplementedError, tokenize.TokenError, SyntaxError,
        # struct.error, OverflowError, zlib.error, EOFError, UnicodeDecodeError,
        # MemoryError, RecursionError, ...). This block runs no fabplace logic, only that
        # decoding (read_npy_stream is covered by every round-trip test), so any failure
        # here means "not a readable archive".
        raise FormatError(f"{path}: unreadable, truncated or corrupt file ({_one_line(exc)})") \
            from exc
    if HEADER_KEY not in arrays:
        raise FormatError(f"{path}: no fabplace header; not a fabplace file")
    raw = arrays.pop(HEADER_KEY)
    try:
        header = _decode_header(raw)
    except (ValueError, RecursionError) as exc:  # bad UTF-8, bad JSON, 5000-digit ints
        raise FormatError(f"{path}: corrupt header ({_one_line(exc)})") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise FormatError(f"{path}: header does not name format {FORMAT_NAME!r}")
    found_kind = header.get("kind")
    if found_kind != kind:
        raise FormatError(f"{path}: holds a {_short_repr(found_kind)}, expected a {kind!r}")
    version = header.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int):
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
    params = header.setdefault("params", {})
    if not isinstance(params, dict):
        raise FormatError(f"{path}: header 'params' must be a JSON object, got "
                          f"{type(params).__name__} {_short_repr(params)}")
    return arrays, header


_REQUIRED = object()


class HeaderParams:
    """Typed access to the ``params`` of a loaded file; every problem names file and key.

    A loader wraps ``header["params"]`` in this and asks for each value with the type and
    range it needs, so a hand-edited or damaged header gives one clear
    :class:`~fabplace.exceptions.FormatError` instead of an ``AttributeError`` or a
    silently wrong object. JSON allows ``NaN`` and ``Infinity``; :meth:`real` refuses them.

    Parameters
    ----------
    params : object
        The decoded JSON value; must be a JSON object (dict).
    path : path-like
        The file, for messages.
    prefix : str
        Dotted position of ``params`` inside the header (for nested sections).
    """

    def __init__(self, params, path, prefix: str = ""):
        self.path = path
        self.prefix = prefix
        if not isinstance(params, Mapping):
            where = f"header section {prefix!r}" if prefix else "header 'params'"
            raise FormatError(f"{path}: {where} must be a JSON object, got "
                              f"{type(params).__name__} {_short_repr(params)}")
        self.params = params

    def _label(self, key):
        return f"{self.prefix}.{key}" if self.prefix else key

    def _bad(self, key, value, expected):
        return FormatError(f"{self.path}: header parameter {self._label(key)!r} must be "
                           f"{expected}, got {_short_repr(value)}")

    def __contains__(self, key) -> bool:
        return key in self.params

    def raw(self, key, default=None):
        """The unvalidated value (for JSON values passed on to a validating constructor)."""
        return self.params.get(key, default)

    def _value(self, key, default):
        if key in self.params:
            return self.params[key]
        if default is _REQUIRED:
            raise FormatError(f"{self.path}: header lacks parameter {self._label(key)!r}")
        return default

    def _number(self, key, what, is_number, low, high, default, none_ok):
        """The value of ``key`` if ``is_number(value)`` (never a bool) and it lies in
        [low, high]; None only if ``none_ok``. ``what`` names the type in the message."""
        value = self._value(key, default)
        if value is None and none_ok:
            return None
        if isinstance(value, bool) or not is_number(value) \
                or (low is not None and value < low) or (high is not None and value > high):
            expected = what + (f" >= {low}" if low is not None else "") \
                + (f" and <= {high}" if high is not None else "")
            raise self._bad(key, value, expected)
        return value

    def integer(self, key, *, low=None, high=None, default=_REQUIRED, none_ok=False):
        """An integer (not a bool, not a float) in [low, high]; None only if ``none_ok``."""
        value = self._number(key, "an integer", lambda v: isinstance(v, numbers.Integral),
                             low, high, default, none_ok)
        return None if value is None else int(value)

    def real(self, key, *, low=None, high=None, default=_REQUIRED, none_ok=False):
        """A finite number (int or float, not a bool) in [low, high]."""
        value = self._number(key, "a finite number",
                             lambda v: isinstance(v, numbers.Real) and math.isfinite(v),
                             low, high, default, none_ok)
        return None if value is None else float(value)

    def choice(self, key, choices, *, default=_REQUIRED):
        """One of ``choices`` (compared by type and value: True is not 1)."""
        value = self._value(key, default)
        if not any(type(value) is type(c) and value == c for c in choices):
            raise self._bad(key, value, "one of " + ", ".join(map(repr, choices)))
        return value

    def string(self, key, *, default=_REQUIRED):
        value = self._value(key, default)
        if not isinstance(value, str):
            raise self._bad(key, value, "a string")
        return value

    def section(self, key, *, default=_REQUIRED) -> "HeaderParams":
        """A nested JSON object, itself as :class:`HeaderParams`."""
        value = self._value(key, {} if default is _REQUIRED else default)
        if key not in self.params and default is _REQUIRED:
            raise FormatError(f"{self.path}: header lacks section {self._label(key)!r}")
        return HeaderParams(value, self.path, self._label(key))


def int_array(arrays, name, path, *, ndim=1, low=None, high=None) -> np.ndarray:
    """``arrays[name]`` as int64 after checking it holds integers of ``ndim`` dims in range.

    Floats are refused (no silent truncation) and the range is checked in the stored
    dtype, so a uint64 value above 2**63 cannot wrap around into range.
    """
    a = arrays[name]
    if a.dtype.kind not in "iu" or a.ndim != ndim:
        raise FormatError(f"{path}: array {name!r} must be {ndim}-D integers, got {a.dtype} "
                          f"of shape {a.shape}")
    if a.size:
        lo, hi = a.min(), a.max()
        if (low is not None and lo < low) or (high is not None and hi > high) \
                or hi > np.iinfo(np.int64).max:
            rng = f"[{low if low is not None else '-inf'}, {high if high is not None else 'inf'}]"
            raise FormatError(f"{path}: array {name!r} has values in [{lo}, {hi}], outside {rng}")
    return a.astype(np.int64)


def float_array(arrays, name, path, *, shape=None, low=None, high=None,
                allow_nan=False) -> np.ndarray:
    """``arrays[name]`` as float64 after checking its shape, finiteness and range."""
    a = arrays[name]
    if a.dtype.kind not in "biuf":
        raise FormatError(f"{path}: array {name!r} has dtype {a.dtype}; expected numbers")
    if shape is not None and a.shape != tuple(shape):
        raise FormatError(f"{path}: array {name!r} has shape {a.shape}, expected {tuple(shape)}")
    a = np.asarray(a, dtype=np.float64, order="C")  # keeps 0-d arrays 0-d
    bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
    if bad.any():
        raise FormatError(f"{path}: array {name!r} contains {'inf' if allow_nan else 'NaN or inf'}")
    ok = a[~np.isnan(a)] if allow_nan else a
    if ok.size and ((low is not None and ok.min() < low) or (high is not None and ok.max() > high)):
        raise FormatError(f"{path}: array {name!r} has values in [{ok.min()}, {ok.max()}], "
                          f"outside [{low}, {high}]")
    return a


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
    """Load a matrix written by :func:`save_observations` as dense uint8 (n_images, n_bits).

    Raises
    ------
    FormatError
        Unreadable file, or sparse arrays that do not describe an (n_images, n_bits) 0/1
        matrix (wrong dtypes, decreasing row pointers, column indices out of range).
    """
    arrays, header = load_npz(
        path, OBSERVATIONS_KIND, max_version=OBSERVATIONS_VERSION, required=("indptr", "indices", "shape")
    )
    # column indices are stored as int32, so no valid file has more columns than this
    shape = int_array(arrays, "shape", path, low=0, high=np.iinfo(np.int32).max + 1)
    if shape.shape != (2,):
        raise FormatError(f"{path}: array 'shape' must hold (n_images, n_bits), got "
                          f"{shape.tolist()}")
    n, V = (int(v) for v in shape)
    indptr = int_array(arrays, "indptr", path, low=0)
    indices = int_array(arrays, "indices", path, low=0, high=max(V - 1, 0))
    if indptr.shape != (n + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0) \
            or indptr[-1] != indices.size or (indices.size and V == 0):
        raise FormatError(f"{path}: inconsistent sparse observation arrays (row pointers do not "
                          f"describe {n} rows over {indices.size} column indices)")
    try:
        X = np.zeros((n, V), dtype=np.uint8)
    except MemoryError:
        raise FormatError(f"{path}: declares a {n} x {V} observation matrix "
                          f"({n * V / 1e9:.1f} GB dense), too large for this machine") from None
    rows = np.repeat(np.arange(n), np.diff(indptr))
    X[rows, indices] = 1
    return X, header
