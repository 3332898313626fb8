"""Batch encoding of an image collection into an observation matrix, resumable, in this process or on Dask.

:func:`encode_collection` encodes every image as :meth:`ObservationEncoder.encode_image`
does (the bits ``fabplace run`` uses), either one after the other here or as one task per
image on a ``distributed.Client`` (:func:`fabplace.cluster.dask_client`). Each encoded row
is kept in a per-image cache: ``CACHE/<key>.npy`` (uint8 bits, written atomically), the key
a SHA-256 of the image's absolute path, size and modification time and of the encoder's
fingerprint (:func:`encoder_fingerprint`). A run that is killed keeps what it finished;
running again encodes only the images without a valid cache entry, and the matrix is the
same as an uninterrupted run's.

On Dask the workers read the images by path and the encoder from a file in the cache
folder, so both must be on a filesystem the workers see (a local cluster always does); the
cache entries are written by this process as the answers arrive.
"""
from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .choices import BAD_IMAGE_POLICIES
from .exceptions import FabplaceError, FormatError, ImageError
from .io import atomic_write, read_npy
from .progress import progress_bar

logger = logging.getLogger(__name__)

__all__ = ["EncodedCollection", "encoder_fingerprint", "cache_key", "encode_collection"]

# tasks kept in flight per Dask worker: enough to hide the round trips, few enough that a
# huge collection is not all submitted at once
_IN_FLIGHT_PER_WORKER = 4


@dataclass
class EncodedCollection:
    """The result of :func:`encode_collection`.

    Attributes
    ----------
    observations : ndarray of uint8, shape (n_images, n_bits)
        Row i = image i (zero for a skipped image).
    images : list of Path
        In row order.
    n_encoded : int
        Images encoded by this call.
    n_cached : int
        Images whose row came from the cache.
    skipped : dict of int to str
        Row -> why the image could not be encoded (``on_bad_image="skip"``); never cached,
        so a later run tries them again.
    fingerprint : str
        :func:`encoder_fingerprint` of the encoder.
    """

    observations: np.ndarray
    images: list
    n_encoded: int
    n_cached: int
    skipped: dict = field(default_factory=dict)
    fingerprint: str = ""


def encoder_fingerprint(encoder) -> str:
    """SHA-256 (hex) of everything that decides an encoder's bits.

    The configuration (extractor and descriptor parameters, layout, working resolution),
    the vocabulary words and every binariser's fitted state
    (:meth:`fabplace.encoder.ObservationEncoder.fingerprint`).

    Parameters
    ----------
    encoder : ObservationEncoder

    Returns
    -------
    str
    """
    return encoder.fingerprint()


def cache_key(path, fingerprint: str) -> str:
    """The cache name of one image: SHA-256 of its absolute path, size, mtime and the encoder.

    Parameters
    ----------
    path : path-like
        An existing image file.
    fingerprint : str
        :func:`encoder_fingerprint` of the encoder.

    Returns
    -------
    str
        40 hex digits.

    Raises
    ------
    OSError
        The file cannot be examined.
    """
    p = Path(path).resolve()
    st = p.stat()
    text = "\0".join([str(p), str(st.st_size), str(st.st_mtime_ns), fingerprint])
    return hashlib.sha256(text.encode("utf-8", "surrogateescape")).hexdigest()[:40]


def _read_cached(path: Path, n_bits: int):
    """A cached row (uint8 (n_bits,) of {0, 1}), or None if absent or unusable."""
    if not path.is_file():
        return None
    try:
        row = read_npy(path)
    except FormatError as exc:
        logger.warning("ignoring a damaged cache entry (encoding the image again): %s", exc)
        return None
    if row.shape != (n_bits,) or row.dtype != np.uint8 or (row.size and row.max() > 1):
        logger.warning("ignoring cache entry %s: not %d bits (encoding the image again)", path, n_bits)
        return None
    return row


def _write_cached(path: Path, row: np.ndarray) -> None:
    with atomic_write(path) as fh:
        np.save(fh, np.ascontiguousarray(row, dtype=np.uint8), allow_pickle=False)


def _encode_one(encoder, image) -> np.ndarray:
    return np.ascontiguousarray(encoder.encode_image(image)[0].bits, dtype=np.uint8)


# encoders loaded on a Dask worker, by fingerprint (each worker process reads the file once)
_WORKER_ENCODERS: dict = {}


def _encode_on_worker(encoder_path: str, fingerprint: str, image: str) -> np.ndarray:
    """One image's bits on a Dask worker (the task's function)."""
    enc = _WORKER_ENCODERS.get(fingerprint)
    if enc is None:
        from .encoder import ObservationEncoder

        enc = ObservationEncoder.load(encoder_path)
        _WORKER_ENCODERS.clear()  # one collection at a time: do not keep old encoders around
        _WORKER_ENCODERS[fingerprint] = enc
    return _encode_one(enc, image)


def encode_collection(encoder, images: Sequence, *, cache_dir=None, client=None,
                      on_bad_image: str = "error", progress: bool = False) -> EncodedCollection:
    """Encode images into an observation matrix, reusing and filling a per-image cache.

    Parameters
    ----------
    encoder : ObservationEncoder
        Fitted; its bits are :meth:`~fabplace.encoder.ObservationEncoder.encode_image`'s.
    images : sequence of path-like
        Image files, in row order.
    cache_dir : path-like, optional
        Folder of the per-image cache (created if needed). None = no cache (nothing is
        resumable).
    client : distributed.Client, optional
        Encode on its workers, one task per image. None = in this process, one by one.
    on_bad_image : {"error", "skip"}, default="error"
        ``"error"``: the first image that cannot be encoded raises
        :class:`~fabplace.exceptions.ImageError` naming it (the rows finished so far stay
        cached). ``"skip"``: log it, leave its row zero, record it in ``skipped``.
    progress : bool, default=False
        Show a progress bar on stderr over the images still to encode (cached rows are
        read before it starts), in this process or as the Dask answers arrive.

    Returns
    -------
    EncodedCollection

    Raises
    ------
    ImageError
        With ``on_bad_image="error"``, an image that cannot be read or encoded.
    ValueError
        Unknown ``on_bad_image``.
    """
    from .encoder import bad_image_reason  # lazy: the encoder brings OpenCV

    if on_bad_image not in BAD_IMAGE_POLICIES:
        raise ValueError(f"on_bad_image must be one of {BAD_IMAGE_POLICIES}, got {on_bad_image!r}")
    images = [Path(p) for p in images]
    n_bits = encoder.n_bits
    fp = encoder_fingerprint(encoder)
    X = np.zeros((len(images), n_bits), dtype=np.uint8)
    cache = None if cache_dir is None else Path(cache_dir)
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    entries: dict[int, Path] = {}
    todo: list[int] = []
    skipped: dict[int, str] = {}

    def bad(i, exc):
        reason = bad_image_reason(images[i], i, exc)
        if on_bad_image == "error":
            raise ImageError(reason) from exc
        logger.warning("skipping a bad image: %s", reason)
        skipped[i] = reason

    for i, p in enumerate(images):
        if cache is not None:
            try:
                entries[i] = cache / f"{cache_key(p, fp)}.npy"
            except OSError as exc:  # a missing or unreadable file: the encoder says why
                logger.debug("cannot examine %s: %s", p, exc)
            else:
                row = _read_cached(entries[i], n_bits)
                if row is not None:
                    X[i] = row
                    continue
        todo.append(i)
    n_cached = len(images) - len(todo)
    logger.info("%d images: %d from the cache, %d to encode", len(images), n_cached, len(todo))

    def done(i, row):
        X[i] = row
        if i in entries:
            _write_cached(entries[i], row)

    if client is None:
        for i in progress_bar(todo, enabled=progress, desc="encoding", total=len(todo)):
            try:
                row = _encode_one(encoder, images[i])
            except (FabplaceError, ValueError, OSError) as exc:
                bad(i, exc)
                continue
            done(i, row)
    elif todo:
        _encode_on_dask(client, encoder, fp, images, todo, cache, done, bad, progress)
    n_encoded = len(todo) - len(skipped)
    logger.info("encoded %d images (%d from the cache, %d skipped)", n_encoded, n_cached, len(skipped))
    return EncodedCollection(observations=X, images=images, n_encoded=n_encoded, n_cached=n_cached,
                             skipped=skipped, fingerprint=fp)


def _encode_on_dask(client, encoder, fp, images, todo, cache, done, bad, progress=False) -> None:
    """Encode rows ``todo`` on the client's workers, a bounded number of tasks in flight."""
    from .cluster import require_distributed

    distributed = require_distributed("encoding on Dask")
    with tempfile.TemporaryDirectory(prefix="fabplace-encoder-") as tmp:
        # the workers load the encoder from a file: beside the cache (shared with them), or a
        # temporary folder of this machine (enough for a local cluster)
        folder = cache if cache is not None else Path(tmp)
        enc_path = folder / f"encoder-{fp[:16]}.npz"
        if not enc_path.is_file():
            encoder.save(enc_path)
        n_workers = max(1, len(client.scheduler_info()["workers"]))
        window = _IN_FLIGHT_PER_WORKER * n_workers
        queue = iter(todo)
        inflight: dict = {}  # future -> row
        pending = distributed.as_completed()

        def submit_next() -> None:
            i = next(queue, None)
            if i is not None:
                fut = client.submit(_encode_on_worker, os.fspath(enc_path), fp, os.fspath(images[i]),
                                    pure=False, retries=0)
                inflight[fut] = i
                pending.add(fut)

        for _ in range(window):
            submit_next()
        try:
            # the bar counts answers in arrival order; ``pending`` grows as tasks are
            # submitted, so its length is not the total: give it explicitly
            for fut in progress_bar(pending, enabled=progress, desc="encoding (Dask)", total=len(todo)):
                i = inflight.pop(fut)
                try:
                    row = fut.result()
                except (FabplaceError, ValueError, OSError) as exc:
                    bad(i, exc)
                else:
                    done(i, row)
                fut.release()
                submit_next()
        finally:
            if inflight:  # an error stops the run: drop the tasks still out
                client.cancel(list(inflight))
