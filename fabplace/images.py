"""Reading and validating images.

fabplace works on ``uint8`` images that are either grey ``(H, W)`` or colour
``(H, W, 3)`` in **RGB** order. OpenCV reads BGR and fails silently (``None``), so every
image entering the library passes through :func:`read_image` or :func:`as_image`,
which convert, validate and raise :class:`~fabplace.exceptions.ImageError` with the
reason.

Working resolution
------------------
Feature extraction costs memory and time in proportion to the pixel count (OpenCV's SIFT
doubles the image and keeps a float32 scale space: about 240 bytes per input pixel, so
one 8000 x 6000 photograph needs 11 GB and 40 s). Every image is therefore read at a
bounded *working resolution*: when its longer side exceeds ``max_side`` (default
:data:`DEFAULT_MAX_SIDE`) it is shrunk, aspect ratio kept, by ``cv2.INTER_AREA`` so that
its longer side is ``max_side``. JPEG files are decoded directly at 1/2, 1/4 or 1/8 of
their size when that still leaves at least ``max_side`` pixels (libjpeg's DCT scaling,
read from the file header first), so a huge JPEG is never held at full size.
``max_side=0`` (or None) turns the bound off.
"""
from __future__ import annotations

import logging
import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .exceptions import ImageError

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_MAX_SIDE",
    "ImageDtypeError",
    "ImageInfo",
    "bgr_to_rgb",
    "check_max_side",
    "read_image",
    "read_image_info",
    "limit_side",
    "as_image",
    "as_rgb",
    "to_grey",
    "wrap_ratio",
    "looks_panoramic",
    "PANORAMA_MIN_ASPECT",
    "PANORAMA_MAX_WRAP_RATIO",
]

#: Default bound on the longer side of the working image, in pixels (``image.max_side``).
#: 1600 keeps the encoding of one image under about 0.5 GB above the loaded models
#: (``benchmarks/bench_huge_image.py``: 8000 x 6000 JPEG, 11.1 GB unbounded, 0.44 GB at
#: 1600) and leaves every shared dataset at its own size (the largest, lip6-outdoor, is
#: 240 x 192), so none of their figures changes.
DEFAULT_MAX_SIDE = 1600


class ImageDtypeError(ImageError, TypeError):
    """An image array has an unsupported dtype (both an ImageError and a TypeError)."""


# ANYCOLOR drops an alpha channel; ANYDEPTH keeps 16-bit data (converted by as_image);
# unlike IMREAD_UNCHANGED both still honour EXIF orientation.
_IMREAD_FLAGS = cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH
# dtypes cv2.cvtColor converts (others, e.g. int16 or float64 TIFFs, are swapped by numpy)
_CVTCOLOR_DEPTHS = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))


@dataclass(frozen=True)
class ImageInfo:
    """How an image file was read.

    Attributes
    ----------
    original_shape : tuple of int
        ``(H, W)`` of the image as stored (after EXIF orientation).
    shape : tuple of int
        ``(H, W)`` of the array returned (the working resolution).
    decode_reduction : int
        1, or 2, 4 or 8 when a JPEG was decoded directly at that fraction of its size.
    """

    original_shape: tuple[int, int]
    shape: tuple[int, int]
    decode_reduction: int = 1

    @property
    def downscaled(self) -> bool:
        """True when the returned image is smaller than the stored one."""
        return tuple(self.shape) != tuple(self.original_shape)

    @property
    def scale(self) -> float:
        """Working longer side over stored longer side (1.0 when not downscaled)."""
        return max(self.shape) / max(self.original_shape)


def check_max_side(max_side) -> int:
    """Validate a working-resolution bound.

    Parameters
    ----------
    max_side : int or None
        Longest side allowed, in pixels; 0 or None = no bound.

    Returns
    -------
    int
        ``max_side`` (0 for no bound).

    Raises
    ------
    ValueError
        Not an integer, or negative.
    """
    if max_side is None:
        return 0
    if isinstance(max_side, (bool, np.bool_)) or not isinstance(max_side, numbers.Integral):
        raise ValueError(f"max_side must be an integer number of pixels (0 = no limit), got {max_side!r}")
    if max_side < 0:
        raise ValueError(f"max_side must be >= 0 pixels (0 = no limit), got {max_side}")
    return int(max_side)


def _target_shape(h: int, w: int, max_side: int) -> tuple[int, int]:
    """(H, W) with the longer side ``max_side`` and the aspect ratio kept (never 0)."""
    scale = max_side / max(h, w)
    return max(1, int(round(h * scale))), max(1, int(round(w * scale)))


def limit_side(image: np.ndarray, max_side: int | None = DEFAULT_MAX_SIDE) -> np.ndarray:
    """Shrink an image whose longer side exceeds ``max_side`` (aspect ratio kept).

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, C)
        Any dtype ``cv2.resize`` takes (uint8, uint16, float32, ...).
    max_side : int or None, default DEFAULT_MAX_SIDE
        0 or None = no bound.

    Returns
    -------
    ndarray, shape (H', W') or (H', W', C)
        ``image`` itself when it is small enough; otherwise resized with ``cv2.INTER_AREA``
        (pixel-area averaging, the alias-free choice for shrinking) so that
        ``max(H', W') == max_side``.
    """
    max_side = check_max_side(max_side)
    h, w = image.shape[:2]
    if max_side == 0 or max(h, w) <= max_side:
        return image
    th, tw = _target_shape(h, w, max_side)
    return _resize_area(image, th, tw)


def _resize_area(image: np.ndarray, th: int, tw: int) -> np.ndarray:
    out = cv2.resize(image, (tw, th), interpolation=cv2.INTER_AREA)
    if image.ndim == 3 and out.ndim == 2:  # cv2 drops a single channel axis
        out = out[:, :, None]
    return out


# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic); C4 (DHT),
# C8 (JPG) and CC (DAC) share the range but are not frames.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_REDUCED = {  # (reduction, colour?) -> flag; these flags decode 8-bit grey or BGR only
    (2, False): cv2.IMREAD_REDUCED_GRAYSCALE_2, (2, True): cv2.IMREAD_REDUCED_COLOR_2,
    (4, False): cv2.IMREAD_REDUCED_GRAYSCALE_4, (4, True): cv2.IMREAD_REDUCED_COLOR_4,
    (8, False): cv2.IMREAD_REDUCED_GRAYSCALE_8, (8, True): cv2.IMREAD_REDUCED_COLOR_8,
}


def _jpeg_header(buf: np.ndarray) -> tuple[int, int, int] | None:
    """``(height, width, n_components)`` from a JPEG's frame header, or None.

    Walks the marker segments by their lengths (EXIF thumbnails are skipped, not read), so
    it costs a few dozen byte reads. None for anything that is not a well-formed JPEG up to
    its frame header; the caller then decodes the file the ordinary way.
    """
    n = buf.size
    if n < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:
        if buf[i] != 0xFF:
            return None
        marker = int(buf[i + 1])
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # stand-alone markers
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        length = (int(buf[i + 2]) << 8) | int(buf[i + 3])
        if marker in _JPEG_SOF:
            if i + 10 > n or length < 8:
                return None
            h = (int(buf[i + 5]) << 8) | int(buf[i + 6])
            w = (int(buf[i + 7]) << 8) | int(buf[i + 8])
            nc = int(buf[i + 9])
            return (h, w, nc) if h > 0 and w > 0 and nc > 0 else None
        if length < 2:
            return None
        i += 2 + length
    return None


class _QuietOpenCV:
    """Silence OpenCV's own decoder warnings (e.g. "PNG input buffer is incomplete").

    A file OpenCV cannot decode is reported by :func:`read_image_info` as one ImageError
    naming it; OpenCV's extra line on stderr would only repeat it without the file name.
    The level is process-wide, so a concurrent decode in another thread may be quiet too:
    harmless, it only concerns OpenCV's log output.
    """

    def __enter__(self):
        self._level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(min(self._level, cv2.utils.logging.LOG_LEVEL_ERROR))

    def __exit__(self, *exc):
        cv2.utils.logging.setLogLevel(self._level)
        return False


def _decode(buf: np.ndarray, path: Path, max_side: int) -> tuple[np.ndarray, tuple[int, int], int]:
    """Decode, using JPEG DCT-domain reduction when the bound allows it.

    Returns the decoded array (OpenCV channel order), the stored (H, W) and the reduction.
    """
    header = _jpeg_header(buf) if max_side else None
    if header is not None:
        h, w, nc = header
        reduction = next((r for r in (8, 4, 2) if max(h, w) // r >= max_side), 1)
        if reduction > 1:
            image = cv2.imdecode(buf, _REDUCED[(reduction, nc != 1)])
            if image is not None and image.size:
                # EXIF orientation may have turned the image: report the stored size turned too
                rh, rw = image.shape[:2]
                turned = abs(rh - h / reduction) > 1 or abs(rw - w / reduction) > 1
                logger.debug("%s: %dx%d JPEG decoded at 1/%d", path, w, h, reduction)
                return image, ((w, h) if turned else (h, w)), reduction
            # anything odd (e.g. a header this parser misread): decode the ordinary way
    image = cv2.imdecode(buf, _IMREAD_FLAGS)
    if image is None:
        return None, (0, 0), 1
    return image, tuple(int(x) for x in image.shape[:2]), 1


def bgr_to_rgb(image: np.ndarray) -> np.ndarray:
    """OpenCV's channel order to fabplace's: BGR(A) -> RGB, an alpha channel dropped.

    Parameters
    ----------
    image : ndarray, shape (H, W, C), C >= 3
        Any dtype: the depths ``cv2.cvtColor`` has kernels for (uint8, uint16, float32) with 3
        or 4 channels go through it (a 240 x 192 frame: 0.05 ms against 0.4 ms), the others
        (a signed or float64 TIFF, on which cvtColor raises) through numpy; the same pixels.

    Returns
    -------
    ndarray, shape (H, W, 3), C-contiguous, same dtype
    """
    if image.dtype in _CVTCOLOR_DEPTHS and image.shape[2] in (3, 4):
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    return np.ascontiguousarray(image[:, :, 2::-1])


def read_image_info(path: str | os.PathLike, *, max_side: int | None = DEFAULT_MAX_SIDE
                    ) -> tuple[np.ndarray, ImageInfo]:
    """Read an image file at a bounded working resolution, and say how it was read.

    Parameters
    ----------
    path : path-like
        Any format OpenCV decodes (PNG, JPEG, PPM, TIFF, ...).
    max_side : int or None, default DEFAULT_MAX_SIDE
        Longest side of the returned image, in pixels; 0 or None = the stored size.

    Returns
    -------
    image : ndarray of uint8, shape (H, W) or (H, W, 3)
        As :func:`read_image`.
    info : ImageInfo
        Stored and returned sizes.

    Raises
    ------
    ImageError
        As :func:`read_image`.
    """
    max_side = check_max_side(max_side)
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
        with _QuietOpenCV():
            image, stored, reduction = _decode(buf, path, max_side)
    except cv2.error as exc:  # e.g. a header declaring more than CV_IO_MAX_IMAGE_PIXELS
        msg = " ".join(str(exc).split())  # cv2 messages end in a newline: keep one line
        raise ImageError(f"{path}: OpenCV could not decode the file ({msg})") from exc
    if image is None:
        raise ImageError(
            f"{path}: OpenCV could not decode the file (corrupt, truncated or not an image)"
        )
    if image.size == 0:
        raise ImageError(f"{path}: image has zero size {image.shape}")
    if image.ndim == 3 and image.shape[2] in (3, 4):
        # BGR(A) -> RGB by reversing the first three channels (alpha dropped): unlike
        # cv2.cvtColor this works for every depth a file can hold (a signed or float64 TIFF
        # made cvtColor raise cv2.error); as_image then accepts or refuses the dtype
        image = bgr_to_rgb(image)
    if max_side and max(stored) > max_side:
        th, tw = _target_shape(stored[0], stored[1], max_side)
        if image.shape[:2] != (th, tw):
            try:
                image = _resize_area(image, th, tw)
            except cv2.error as exc:  # INTER_AREA has no int8 / int32 kernels
                raise ImageDtypeError(f"{path}: image dtype {image.dtype} is not supported; use "
                                      "uint8, uint16 or float in [0, 1]") from exc
    try:
        image = as_image(image)
    except ImageError as exc:
        raise type(exc)(f"{path}: {exc}") from exc
    return image, ImageInfo(original_shape=(int(stored[0]), int(stored[1])),
                            shape=(int(image.shape[0]), int(image.shape[1])), decode_reduction=reduction)


def read_image(path: str | os.PathLike, *, max_side: int | None = DEFAULT_MAX_SIDE) -> np.ndarray:
    """Read an image file as a ``uint8`` grey or RGB array.

    Parameters
    ----------
    path : path-like
        Any format OpenCV decodes (PNG, JPEG, PPM, TIFF, ...).
    max_side : int or None, default DEFAULT_MAX_SIDE
        Longest side of the returned image, in pixels: a larger image is shrunk (aspect
        ratio kept, see the module notes); 0 or None = the stored size.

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
    ValueError
        ``max_side`` is negative or not an integer.
    """
    return read_image_info(path, max_side=max_side)[0]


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


def as_rgb(image) -> np.ndarray:
    """An image as ``uint8`` RGB; a grey image becomes the neutral image R = G = B = grey.

    This is how a colour descriptor sees a monochrome camera's frame: exactly the colour
    image whose three channels are equal (saturation 0, no hue), so a grey frame stored
    with one channel and the same frame stored as three equal channels give the same
    descriptor.

    Parameters
    ----------
    image : array-like
        Anything :func:`as_image` accepts.

    Returns
    -------
    ndarray of uint8, shape (H, W, 3)
    """
    img = as_image(image)
    if img.ndim == 3:
        return img
    return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2))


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


#: A 360-degree panorama is at least this many times as wide as it is tall.
PANORAMA_MIN_ASPECT = 2.0
#: ... and its first and last columns differ at most this many times as much as two
#: neighbouring columns do (median over images): the seam of a panorama is one more pair of
#: neighbours, the borders of an ordinary frame are unrelated (ratio 4-7 on lip6-outdoor,
#: corridor and nordland).
PANORAMA_MAX_WRAP_RATIO = 2.0


def wrap_ratio(image) -> float:
    """How much a frame's first and last columns differ, against two neighbouring columns.

    Parameters
    ----------
    image : ndarray
        Grey or RGB image (see :func:`as_image`).

    Returns
    -------
    float
        mean |column 0 - column W-1| over the median of mean |column c - column c+1|; about 1
        for a 360-degree panorama (its seam is one more pair of neighbours), several times
        that for an ordinary frame. ``inf`` for a frame narrower than 3 columns or whose
        columns are all equal (nothing to compare).
    """
    g = to_grey(image).astype(np.float64)
    if g.shape[1] < 3:
        return float("inf")
    neighbours = float(np.median(np.abs(np.diff(g, axis=1)).mean(axis=0)))
    if neighbours <= 0.0:
        return float("inf")
    return float(np.abs(g[:, 0] - g[:, -1]).mean() / neighbours)


def looks_panoramic(images, *, n_sample: int = 16) -> tuple[bool, float]:
    """Whether a set of frames are 360-degree panoramas (their columns wrap around).

    Parameters
    ----------
    images : sequence of paths or arrays
        Frames of one camera (e.g. a map's images); up to ``n_sample`` of them, evenly spaced,
        are read.
    n_sample : int, default 16

    Returns
    -------
    panoramic : bool
        Every sampled frame is at least :data:`PANORAMA_MIN_ASPECT` times as wide as tall and
        the median :func:`wrap_ratio` is at most :data:`PANORAMA_MAX_WRAP_RATIO`.
    median_wrap_ratio : float
        ``nan`` when no frame could be read.
    """
    n = len(images)
    if n == 0:
        return False, float("nan")
    ratios, wide = [], True
    for i in np.unique(np.linspace(0, n - 1, min(int(n_sample), n)).astype(int)):
        item = images[int(i)]
        try:
            img = read_image(item) if isinstance(item, (str, os.PathLike)) else as_image(item)
        except (OSError, ValueError):  # an unreadable frame says nothing either way
            continue
        wide = wide and img.shape[1] >= PANORAMA_MIN_ASPECT * img.shape[0]
        ratios.append(wrap_ratio(img))
    if not ratios:
        return False, float("nan")
    med = float(np.median(ratios))
    return bool(wide and med <= PANORAMA_MAX_WRAP_RATIO), med
