"""Thumbnails: the whole image shrunk to a few hundred grey values.

Two forms, one class:

* **Patch-normalised** (SeqSLAM, Milford & Wyeth 2012; the default): the grey image is
  resized (area averaging) to ``width x height`` and every ``patch x patch`` block is
  shifted to zero mean and scaled to unit standard deviation. Normalising each block on its
  own removes the slow changes of illumination between runs (time of day, season) that
  dominate a plain thumbnail, while keeping the coarse layout of the scene. Matching is by
  mean absolute difference or, equivalently enough for ranking, by correlation (every
  block has the same energy, so ``|a - b|^2 = const - 2 a.b``).
* **Whole-image normalised** (``patch=None``): zero mean and unit norm over the whole
  thumbnail. At 16 x 12 this is the trivial baseline every place-recognition table should
  show (``fabplace evaluate --baseline thumbnail``).

A flat block (or image) has no contrast to normalise; it is left at zero rather than
divided by ~0, so a uniformly dark frame gives a zero vector, not noise.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..images import to_grey
from ..validation import check_int
from .base import DescriptorBase, image_hw

__all__ = ["Thumbnail", "patch_normalize"]

#: Standard deviation below which a block counts as flat (grey levels 0..255).
_FLAT_STD = 1e-3


def patch_normalize(thumb: np.ndarray, patch: int | None) -> np.ndarray:
    """Zero-mean, unit-variance normalisation of each ``patch x patch`` block.

    Parameters
    ----------
    thumb : ndarray of float, shape (H, W)
    patch : int or None
        Block side in pixels (blocks at the right/bottom border may be smaller);
        None normalises the whole array to zero mean and unit norm instead.

    Returns
    -------
    ndarray of float64, shape (H, W)
    """
    t = np.asarray(thumb, dtype=np.float64)
    if t.ndim != 2:
        raise ValueError(f"thumbnail must be 2-D (H, W), got shape {t.shape}")
    if patch is None:
        c = t - t.mean()
        n = float(np.linalg.norm(c))
        return c / n if n > _FLAT_STD * np.sqrt(c.size) else np.zeros_like(c)
    out = np.zeros_like(t)
    h, w = t.shape
    for y in range(0, h, patch):
        for x in range(0, w, patch):
            block = t[y : y + patch, x : x + patch]
            sd = float(block.std())
            if sd > _FLAT_STD:
                out[y : y + patch, x : x + patch] = (block - block.mean()) / sd
    return out


class Thumbnail(DescriptorBase):
    """Grey thumbnail, patch-normalised (SeqSLAM) or whole-image normalised.

    Parameters
    ----------
    width, height : int, default 64, 32
        Thumbnail size in pixels (the image is resized to it whatever its aspect ratio;
        an image smaller than the thumbnail is enlarged).
    patch : int or None, default 8
        Side of the normalisation blocks; None = zero mean, unit norm over the whole
        thumbnail (the baseline form).

    Notes
    -----
    ``compute`` returns the thumbnail flattened row by row (length ``width * height``).
    """

    name = "thumbnail"

    def __init__(self, width: int = 64, height: int = 32, patch: int | None = 8):
        self.width = width
        self.height = height
        self.patch = patch

    def _validate(self) -> tuple[int, int, int | None]:
        w = check_int("width", self.width, 2)
        h = check_int("height", self.height, 2)
        p = None if self.patch is None else check_int("patch", self.patch, 2)
        if p is not None and p > min(w, h):
            raise ValueError(f"patch ({p}) must not exceed the thumbnail size ({w}x{h})")
        return w, h, p

    def output_length(self, image_shape) -> int:
        """``width * height`` (independent of the image size).

        Parameters
        ----------
        image_shape : tuple
            ``(H, W)`` or ``(H, W, C)``; only checked for validity.
        """
        image_hw(image_shape)
        w, h, _ = self._validate()
        return w * h

    def compute(self, image) -> np.ndarray:
        """Thumbnail of one image.

        Parameters
        ----------
        image : array-like, shape (H, W) or (H, W, 3)
            Grey or RGB image (anything :func:`fabplace.images.as_image` accepts).

        Returns
        -------
        ndarray of float64, shape (width * height,)
        """
        w, h, p = self._validate()
        grey = to_grey(image)
        interp = cv2.INTER_AREA if grey.shape[0] >= h and grey.shape[1] >= w else cv2.INTER_LINEAR
        # resize in floating point: a uint8 resize rounds the averaged grey levels, and the
        # patch normalisation then amplifies that quantisation in low-contrast blocks
        small = cv2.resize(grey.astype(np.float64), (w, h), interpolation=interp)
        return patch_normalize(small, p).ravel()
