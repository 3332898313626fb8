"""Reading and validating images.

fabplace works on ``uint8`` images that are either grey ``(H, W)`` or colour
``(H, W, 3)`` in **RGB** order. OpenCV reads BGR and fails silently (``None``), so every
image entering the library passes through :func:`read_image` or :func:`as_image`,
which convert, validate and raise :class:`~fabplace.exceptions.ImageError` with the
reason.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from .exceptions import ImageError

logger = logging.getLogger(__name__)

__all__ = ["ImageDtypeError", "read_image", "as_image", "to_grey"]


class ImageDtypeError(ImageError, TypeError):
    """An image array has an unsupported dtype (both an ImageError and a TypeError)."""


# ANYCOLOR drops an alpha channel; ANYDEPTH keeps 16-bit data (converted by as_image);
# unlike IMREAD_UNCHANGED both still honour EXIF orientation.
_IMREAD_FLAGS = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as a ``uint8`` grey or RGB array.

    Parameters
    ----------
    path : path-like
        Any format OpenCV decodes (PNG, JPEG, PPM, TIFF, ...).

    Returns
    -------
    ndarray of uint8, shape (H, W) or (H, W, 3)
        Grey images stay 2-D; colour images are converted from OpenCV's BGR to RGB,
        an alpha channel is dropped and 16-bit data is scaled to 8 bits.

    Raises
    ------
    ImageError
        The file is missing, not a regular file, empty, not decodable (corrupt,
        truncated or not an image) or decodes to a zero-size image. The message
        names the file.
    """
    path = Path(path)
    if not path.exists():
        raise ImageError(f"{path}: no such image file")
    if not path.is_file():
        raise ImageError(f"{path}: not a regular file")
    try:
        # Decode from bytes rather than cv2.imread so non-ASCII paths work everywhere.
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise ImageError(f"{path}: cannot read file ({exc})") from exc
    if buf.size == 0:
        raise ImageError(f"{path}: file is empty (0 bytes)")
    try:
        image = cv2.imdecode(buf, _IMREAD_FLAGS)
    except cv2.error as exc:  # pragma: no cover - imdecode returns None in practice
        raise ImageError(f"{path}: OpenCV could not decode the file ({exc})") from exc
    if image is None:
        raise ImageError(
            f"{path}: OpenCV could not decode the file (corrupt, truncated or not an image)"
        )
    if image.size == 0:
        raise ImageError(f"{path}: image has zero size {image.shape}")
    if image.ndim == 3:
        if image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    try:
        return as_image(image)
    except ImageError as exc:
        raise type(exc)(f"{path}: {exc}") from exc


def as_image(image) -> np.ndarray:
    """Validate an in-memory image and convert it to ``uint8`` grey or RGB.

    Parameters
    ----------
    image : array-like, shape (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
        Colour channels are taken to be RGB(A); alpha is dropped. Accepted dtypes:
        ``uint8`` (used as is), ``uint16`` (scaled by 255/65535) and floating point
        with values in ``[0, 1]`` (scaled by 255 and rounded).

    Returns
    -------
    ndarray of uint8, shape (H, W) or (H, W, 3)
        C-contiguous; the input itself when it already is a valid ``uint8`` array.

    Raises
    ------
    ImageDtypeError
        (an ImageError and a TypeError) bool, object, complex, signed or other
        unsupported dtypes.
    ImageError
        Wrong number of dimensions or channels, an empty image, NaN/inf values, or
        float values outside ``[0, 1]``.
    """
    arr = np.asarray(image)
    if arr.dtype == object or arr.dtype.kind not in "uif":
        raise ImageDtypeError(
            f"image dtype {arr.dtype} is not supported; use uint8 (0..255), uint16 or "
            "float in [0, 1]"
        )
    if arr.ndim not in (2, 3):
        raise ImageError(
            f"image must have shape (H, W) or (H, W, C) with C in (1, 3, 4); got shape {arr.shape}"
        )
    if arr.ndim == 3 and arr.shape[2] not in (1, 3, 4):
        raise ImageError(
            f"image has {arr.shape[2]} channels (shape {arr.shape}); "
            "expected 1, 3 (RGB) or 4 (RGBA)"
        )
    if arr.size == 0:
        raise ImageError(f"image is empty (shape {arr.shape})")

    if arr.dtype == np.uint8:
        out = arr
    elif arr.dtype == np.uint16:
        # 65535 / 257 == 255 exactly, so this maps the full range onto the full range.
        out = np.rint(arr / 257.0).astype(np.uint8)
    elif arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise ImageError("image contains NaN or infinite values")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ImageError(
                f"float images must lie in [0, 1]; got values in [{lo:g}, {hi:g}] "
                "(divide by 255 or convert to uint8 first)"
            )
        out = np.rint(arr.astype(np.float64) * 255.0).astype(np.uint8)
    else:
        raise ImageDtypeError(
            f"image dtype {arr.dtype} is not supported; use uint8 (0..255), uint16 or "
            f"float in [0, 1] (e.g. image.astype(np.uint8) if values are 0..255)"
        )

    if out.ndim == 3:
        if out.shape[2] == 1:
            out = out[:, :, 0]
        elif out.shape[2] == 4:
            out = out[:, :, :3]
    return np.ascontiguousarray(out)


def to_grey(image) -> np.ndarray:
    """Convert an image to ``uint8`` grey.

    Parameters
    ----------
    image : array-like
        Anything :func:`as_image` accepts; colour is taken to be RGB.

    Returns
    -------
    ndarray of uint8, shape (H, W)
    """
    img = as_image(image)
    if img.ndim == 2:
        return img
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
