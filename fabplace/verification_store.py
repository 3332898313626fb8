"""Compact store of the map's local features for geometric verification.

Geometric verification (:func:`fabplace.geometry.verify_pair`) needs, for every place of the
map, the keypoints and descriptors of its image. Kept as :class:`~fabplace.features.Features`
objects they cost about 0.2 MB per place (SIFT: 128 float32 per keypoint), so a 100k-frame
run needs some 20 GB. :class:`VerificationStore` keeps the same information compactly:

* **lossless uint8 SIFT descriptors.** OpenCV's SIFT writes ``saturate_cast<uchar>`` values
  into its float32 descriptors, so every component is an integer in [0, 255] and one byte
  holds it exactly (4x smaller). Descriptors that are not (another extractor, rescaled
  values) are kept as float32; binary descriptors (ORB) are kept as they are. A place read
  back is equal to the Features that went in, so verification answers do not change.
* **records in RAM or in an append-only file.** With ``path=None`` each place is one
  ``bytes`` record in RAM; with a path the records go to that file and RAM holds 13 bytes
  per place (offset, keypoint count, encoding), so memory no longer grows with the
  features. Records are read back with one seek and read per verified candidate.

The store's state (:meth:`get_state`) is small for a file-backed store: the file is
append-only, so a checkpoint records how many bytes of it are committed (after
:meth:`sync`), and :meth:`from_state` truncates anything written after that checkpoint.
"""
from __future__ import annotations

import logging
import os
import uuid
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from .exceptions import FormatError
from .features import Features

logger = logging.getLogger(__name__)

__all__ = ["VerificationStore"]

#: First bytes of a store file, then 32 ASCII hex characters of the store's token.
FILE_MAGIC = b"FPVSTOR1"
_HEADER_SIZE = len(FILE_MAGIC) + 32
STATE_VERSION = 1

# per-record descriptor encodings
_U8 = 0  # real-valued descriptors that are integers in [0, 255], stored as uint8 (exact)
_F32 = 1  # real-valued descriptors stored as float32
_BIN = 2  # packed binary descriptors (uint8), stored as they are


def _exact_uint8(desc: np.ndarray) -> bool:
    """True when every value of a float descriptor array is an integer in [0, 255]."""
    if desc.size == 0:
        return True
    # NaN fails every comparison, so it falls back to float32 as it should
    return bool(np.all((desc >= 0) & (desc <= 255) & (desc == np.floor(desc))))


class VerificationStore:
    """Keypoints and descriptors of each place, compact, in RAM or in an append-only file.

    Parameters
    ----------
    path : path-like, optional
        None keeps the records in RAM. A path keeps them in that file (created; an existing
        empty file or store file there is replaced, any other file is refused).

    Attributes
    ----------
    path : Path or None
        The backing file, if any.

    Notes
    -----
    Not thread-safe (as :class:`~fabplace.loop_closure.LoopClosureDetector`). The first
    :meth:`add` fixes the descriptor kind (binary or real-valued) and size.
    """

    def __init__(self, path: str | os.PathLike | None = None):
        self.path = None if path is None else Path(path)
        self._offsets = array("q")  # byte offset of each record (file: from the start)
        self._counts = array("i")  # keypoints per record
        self._codes = array("B")  # descriptor encoding per record
        self._chunks: list[bytes] = []  # RAM backend: one record per place
        self._end = 0  # bytes used (file: including the header)
        self._descriptor_size: int | None = None
        self._binary: bool | None = None
        self._fh = None
        self.token = uuid.uuid4().hex  # identifies the file a checkpoint belongs to
        if self.path is not None:
            self._create_file()

    # ---------------------------------------------------------------- file backend
    def _create_file(self) -> None:
        p = self.path
        if p.exists():
            if not p.is_file():
                raise ValueError(f"{p}: not a regular file; cannot hold a verification store")
            with open(p, "rb") as fh:
                head = fh.read(len(FILE_MAGIC))
            if head and head != FILE_MAGIC:
                raise ValueError(f"{p} exists and is not a verification store; refusing to overwrite it")
        p.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(p, "w+b", buffering=0)
        self._fh.write(FILE_MAGIC + self.token.encode("ascii"))
        self._end = _HEADER_SIZE

    def _open_existing(self, committed: int) -> None:
        p = self.path
        if not p.is_file():
            raise FormatError(f"{p}: verification store file is missing")
        self._fh = open(p, "r+b", buffering=0)
        head = self._fh.read(_HEADER_SIZE)
        if len(head) < _HEADER_SIZE or head[: len(FILE_MAGIC)] != FILE_MAGIC:
            self.close()
            raise FormatError(f"{p}: not a verification store file")
        if head[len(FILE_MAGIC):].decode("ascii", "replace") != self.token:
            self.close()
            raise FormatError(f"{p}: this verification store belongs to another run (token differs)")
        size = os.fstat(self._fh.fileno()).st_size
        if size < committed:
            self.close()
            raise FormatError(f"{p}: verification store is truncated ({size} bytes, the checkpoint "
                              f"needs {committed})")
        if size > committed:
            # records written after the checkpoint: the resumed run writes them again
            self._fh.truncate(committed)
        self._end = committed

    def sync(self) -> None:
        """Make the records written so far durable (file backend: flush and fsync)."""
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def close(self) -> None:
        """Close the backing file (the store can no longer be read or extended)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> "VerificationStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- sizes
    @property
    def n_places(self) -> int:
        """Number of places stored."""
        return len(self._counts)

    def __len__(self) -> int:
        return self.n_places

    @property
    def descriptor_size(self) -> int | None:
        """Descriptor length D (bytes for binary ones), None before the first :meth:`add`."""
        return self._descriptor_size

    @property
    def binary(self) -> bool | None:
        """True for binary descriptors, None before the first :meth:`add`."""
        return self._binary

    @property
    def nbytes(self) -> int:
        """Bytes of the records (in RAM or on disk), the file header excluded."""
        return self._end - (_HEADER_SIZE if self.path is not None else 0)

    @property
    def ram_nbytes(self) -> int:
        """Approximate bytes of RAM the store holds (records in RAM plus per-place index)."""
        index = 13 * self.n_places
        if self.path is None:
            return index + self.nbytes + 33 * len(self._chunks)  # bytes object headers
        return index

    def __repr__(self) -> str:
        where = "RAM" if self.path is None else str(self.path)
        return f"VerificationStore(n_places={self.n_places}, nbytes={self.nbytes}, {where})"

    # ---------------------------------------------------------------- records
    def add(self, features: Features) -> int:
        """Append the features of the next place.

        Parameters
        ----------
        features : Features
            Keypoints (N, 4) and descriptors (N, D) of the place's image (N may be 0).

        Returns
        -------
        int
            Index of the place in the store.

        Raises
        ------
        TypeError
            Not a :class:`~fabplace.features.Features`.
        ValueError
            Binary vs real-valued, or a descriptor size different from the first place's.
        """
        if not isinstance(features, Features):
            raise TypeError(f"VerificationStore.add needs Features, got {type(features).__name__}")
        if self._fh is None and self.path is not None:
            raise ValueError(f"verification store {self.path} is closed")
        if self._binary is None:
            self._binary = bool(features.binary)
            self._descriptor_size = int(features.descriptor_size)
        elif features.binary != self._binary or features.descriptor_size != self._descriptor_size:
            raise ValueError(
                f"features are {'binary' if features.binary else 'real'} of size {features.descriptor_size}; "
                f"the store holds {'binary' if self._binary else 'real'} descriptors of size "
                f"{self._descriptor_size} (use one extractor for the whole map)")
        desc = features.descriptors
        if features.binary:
            code, payload = _BIN, desc.tobytes()
        elif _exact_uint8(desc):
            code, payload = _U8, desc.astype(np.uint8).tobytes()
        else:
            code, payload = _F32, desc.astype(np.float32).tobytes()
        record = features.keypoints.astype(np.float32, copy=False).tobytes() + payload
        offset = self._end
        if self.path is None:
            self._chunks.append(record)
        else:
            self._fh.seek(offset)
            self._fh.write(record)
        self._end += len(record)
        self._offsets.append(offset)
        self._counts.append(features.n)
        self._codes.append(code)
        return self.n_places - 1

    def _record(self, i: int) -> bytes:
        if self.path is None:
            return self._chunks[i]
        if self._fh is None:
            raise ValueError(f"verification store {self.path} is closed")
        start = self._offsets[i]
        stop = self._offsets[i + 1] if i + 1 < self.n_places else self._end
        self._fh.seek(start)
        data = self._fh.read(stop - start)
        if len(data) != stop - start:
            raise FormatError(f"{self.path}: record {i} is truncated")
        return data

    def get(self, i: int) -> Features:
        """The features of place ``i``, equal to what :meth:`add` was given.

        Parameters
        ----------
        i : int
            Place index in [0, n_places).

        Returns
        -------
        Features
            Its arrays may be read-only views of the stored record.
        """
        i = int(i)
        if not 0 <= i < self.n_places:
            raise IndexError(f"place {i} is not in the store (0..{self.n_places - 1})")
        data = self._record(i)
        n, code, D = self._counts[i], self._codes[i], self._descriptor_size
        kp = np.frombuffer(data, dtype=np.float32, count=4 * n).reshape(n, 4)
        rest = data[16 * n:]
        if code == _F32:
            desc = np.frombuffer(rest, dtype=np.float32).reshape(n, D)
        else:
            desc = np.frombuffer(rest, dtype=np.uint8).reshape(n, D)
            if code == _U8:
                desc = desc.astype(np.float32)
        return Features(kp, desc, code == _BIN)

    # ---------------------------------------------------------------- state
    def get_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Everything needed to rebuild the store, as numeric arrays and JSON parameters.

        A file-backed store is synced first and its records stay in the file: the state
        holds the per-place index and the number of committed bytes, so it is small.

        Returns
        -------
        arrays : dict of str to ndarray
            ``offsets`` (int64, (n,)), ``counts`` (int32, (n,)), ``codes`` (uint8, (n,)) and,
            in RAM, ``records`` (uint8, (nbytes,)).
        params : dict
            ``backend`` ("ram" or "file"), ``path``, ``token``, ``end``, ``descriptor_size``,
            ``binary``, ``version``.
        """
        arrays = {
            "offsets": np.frombuffer(self._offsets, dtype=np.int64).copy() if self.n_places else np.zeros(0, np.int64),
            "counts": np.frombuffer(self._counts, dtype=np.int32).copy() if self.n_places else np.zeros(0, np.int32),
            "codes": np.frombuffer(self._codes, dtype=np.uint8).copy() if self.n_places else np.zeros(0, np.uint8),
        }
        if self.path is None:
            arrays["records"] = np.frombuffer(b"".join(self._chunks), dtype=np.uint8)
        else:
            self.sync()
        params = {
            "version": STATE_VERSION, "backend": "ram" if self.path is None else "file",
            "path": None if self.path is None else str(self.path), "token": self.token,
            "end": int(self._end), "descriptor_size": self._descriptor_size, "binary": self._binary,
        }
        return arrays, params

    @classmethod
    def from_state(cls, arrays: dict, params: dict, *, path: str | os.PathLike | None = None
                   ) -> "VerificationStore":
        """Rebuild a store from :meth:`get_state`.

        Parameters
        ----------
        arrays, params
            As returned by :meth:`get_state`.
        path : path-like, optional
            File of a file-backed store, if it moved (default: the path in ``params``).
            Records written to it after the state was taken are truncated.

        Returns
        -------
        VerificationStore

        Raises
        ------
        FormatError
            Inconsistent state, or a missing, foreign or truncated store file.
        """
        try:
            if int(params.get("version", 0)) > STATE_VERSION:
                raise FormatError(f"verification store state version {params['version']} is newer than "
                                  f"this fabplace understands ({STATE_VERSION})")
            backend = params["backend"]
            offsets = np.asarray(arrays["offsets"], dtype=np.int64)
            counts = np.asarray(arrays["counts"], dtype=np.int32)
            codes = np.asarray(arrays["codes"], dtype=np.uint8)
            end = int(params["end"])
            D = params["descriptor_size"]
            binary = params["binary"]
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, FormatError):
                raise
            raise FormatError(f"invalid verification store state ({exc})") from exc
        n = offsets.size
        if counts.shape != (n,) or codes.shape != (n,) or np.any(counts < 0) or np.any(codes > _BIN):
            raise FormatError("invalid verification store state (index arrays disagree)")
        if n and (D is None or binary is None):
            raise FormatError("invalid verification store state (no descriptor kind for stored places)")
        store = cls.__new__(cls)
        store._offsets, store._counts, store._codes = array("q"), array("i"), array("B")
        store._chunks, store._fh = [], None
        store._descriptor_size = None if D is None else int(D)
        store._binary = None if binary is None else bool(binary)
        store.token = str(params.get("token", ""))
        if backend == "ram":
            store.path = None
            records = np.asarray(arrays.get("records", np.zeros(0, np.uint8)), dtype=np.uint8)
            if records.size != end:
                raise FormatError("invalid verification store state (records and size disagree)")
            base = 0
        elif backend == "file":
            store.path = Path(path if path is not None else params["path"])
            base = _HEADER_SIZE
        else:
            raise FormatError(f"invalid verification store state (backend {backend!r})")
        sizes = _record_sizes(counts, codes, store._descriptor_size or 0)
        expected = base + np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        if not np.array_equal(offsets, expected[:-1]) or int(expected[-1]) != end:
            raise FormatError("invalid verification store state (offsets do not match the records)")
        if backend == "ram":
            blob = records.tobytes()
            store._chunks = [blob[int(a):int(b)] for a, b in zip(expected[:-1], expected[1:])]
            store._end = end
        else:
            store._open_existing(end)
        store._offsets.frombytes(offsets.tobytes())
        store._counts.frombytes(counts.tobytes())
        store._codes.frombytes(codes.tobytes())
        return store


def _record_sizes(counts: np.ndarray, codes: np.ndarray, D: int) -> np.ndarray:
    """Bytes of each record: 16 per keypoint, then D (uint8 / binary) or 4 D (float32)."""
    per_desc = np.where(codes == _F32, 4 * D, D)
    return counts.astype(np.int64) * (16 + per_desc)
