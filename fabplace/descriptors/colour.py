"""Colour histogram over RGB and HSL (paper B; ALGORITHMS.md section 5).

For every channel ``c`` in ``R, G, B, H, S, L`` the pixel values are put into ``b``
uniform bins over the channel's range and counted, ``h_c[j] = count_j / #pixels``; the
channel histograms are concatenated (default ``b = 4``, 24 values). HSL comes from
OpenCV's ``COLOR_RGB2HLS`` on float32 RGB in ``[0, 1]``, which gives ``H`` in degrees
``[0, 360)`` and ``L, S`` in ``[0, 1]``. Hue is circular and undefined for grey pixels
(OpenCV sets ``H = 0`` there, which would pile them all into bin 0), so by default
pixels with ``S < saturation_threshold`` are left out of the hue histogram.

A histogram ignores where a pixel is, so the descriptor is exactly invariant to any
permutation of the pixels, in particular to a circular column shift (a robot rotation
on a panorama).
"""
from __future__ import annotations

import logging

import cv2
import numpy as np

from ..exceptions import ImageError
from ..images import as_image
from ..validation import check_bool, check_float, check_int
from .base import DescriptorBase, image_hw

logger = logging.getLogger(__name__)

__all__ = ["ColourHistogram", "colour_histogram"]


# ------------------------------------------------------------------ colour histogram
_CHANNELS = "rgbhsl"
# hue is circular over [0, 360) degrees; every other channel is linear over its range
_RANGES = {"r": 256.0, "g": 256.0, "b": 256.0, "h": 360.0, "s": 1.0, "l": 1.0}


def _check_channels(channels) -> str:
    if not isinstance(channels, str) or not channels:
        raise TypeError(
            f"channels must be a non-empty string of letters from {_CHANNELS!r}; "
            f"got {channels!r}"
        )
    ch = channels.lower()
    bad = sorted(set(ch) - set(_CHANNELS))
    if bad:
        raise ValueError(
            f"channels {channels!r} contains {bad}; use letters from {_CHANNELS!r}"
        )
    if len(set(ch)) != len(ch):
        raise ValueError(f"channels {channels!r} repeats a channel")
    return ch


def _bin_index(values: np.ndarray, n_bins: int, span: float, *, circular: bool) -> np.ndarray:
    idx = np.floor(values.astype(np.float64) * (n_bins / span)).astype(np.int64)
    if circular:
        return np.mod(idx, n_bins)
    # the top of the range (S = 1, L = 1) belongs to the last bin
    return np.clip(idx, 0, n_bins - 1)


class ColourHistogram(DescriptorBase):
    """Per-channel colour histogram over R, G, B, H, S, L (paper B).

    Parameters
    ----------
    bins : int, default 4
        Uniform bins ``b`` per channel. R, G, B bins cover ``0..255`` (value ``v`` goes
        to bin ``floor(v b / 256)``), H covers ``[0, 360)`` degrees circularly (bin 0
        starts at 0 degrees, red), S and L cover ``[0, 1]`` (1 goes to the top bin).
    channels : str, default "rgbhsl"
        Which channels, in output order (any non-repeating subset of ``"rgbhsl"``).
    exclude_grey_hue : bool, default True
        Leave pixels with ``S < saturation_threshold`` out of the hue histogram, whose
        hue is meaningless, and normalise the hue histogram by the pixels kept.
    saturation_threshold : float, default 0.1
        HLS saturation (in ``[0, 1]``) below which a pixel counts as grey.

    Attributes
    ----------
    name : str
        ``"colour"``.
    needs_colour : bool
        True: :meth:`compute` refuses grey images; the observation encoder gives it a grey
        frame as the neutral image R = G = B (:func:`fabplace.images.as_rgb`), whose
        histogram has R, G, B and L equal to the grey histogram, all of S in bin 0 and an
        all-zero hue histogram.

    Notes
    -----
    Every channel's histogram sums to 1, except the hue histogram of an image whose
    pixels are all grey (with ``exclude_grey_hue=True``): it is all zeros, which says
    "no hue" rather than inventing one. HSL saturation is HLS saturation, so a very
    dark or very light pixel that is faintly tinted can still be saturated.
    """

    name = "colour"
    needs_colour = True

    def __init__(
        self,
        *,
        bins: int = 4,
        channels: str = "rgbhsl",
        exclude_grey_hue: bool = True,
        saturation_threshold: float = 0.1,
    ):
        self.bins = bins
        self.channels = channels
        self.exclude_grey_hue = exclude_grey_hue
        self.saturation_threshold = saturation_threshold

    def _validated(self) -> tuple[int, str, bool, float]:
        return (
            check_int("bins", self.bins, 1),
            _check_channels(self.channels),
            check_bool("exclude_grey_hue", self.exclude_grey_hue),
            check_float("saturation_threshold", self.saturation_threshold, 0.0),
        )

    def compute(self, image) -> np.ndarray:
        """Colour histogram of one RGB image.

        Parameters
        ----------
        image : array-like, shape (H, W, 3)
            RGB image (anything :func:`fabplace.images.as_image` accepts that is colour).

        Returns
        -------
        ndarray of float64, shape (len(channels) * bins,)
            The channel histograms in ``channels`` order, each of ``bins`` values.

        Raises
        ------
        ImageError
            A grey image, or an invalid one (see :func:`fabplace.images.as_image`).
        """
        bins, channels, exclude_grey, s_thr = self._validated()
        shape = np.shape(image)
        img = as_image(image)
        if img.ndim != 3:
            raise ImageError(
                f"colour histogram needs an RGB image (H, W, 3), got {tuple(shape)} (for a grey "
                "image use fabplace.images.as_rgb, as the observation encoder does)"
            )
        n_pix = img.shape[0] * img.shape[1]
        planes: dict[str, np.ndarray] = {"r": img[..., 0], "g": img[..., 1], "b": img[..., 2]}
        if set(channels) & set("hsl"):
            hls = cv2.cvtColor(img.astype(np.float32) * np.float32(1.0 / 255.0), cv2.COLOR_RGB2HLS)
            planes.update(h=hls[..., 0], l=hls[..., 1], s=hls[..., 2])

        out = np.zeros((len(channels), bins), dtype=np.float64)
        for i, c in enumerate(channels):
            values = planes[c].ravel()
            if c == "h" and exclude_grey:
                values = values[planes["s"].ravel() >= s_thr]
                if values.size == 0:
                    continue  # all grey: no hue at all, histogram left at zeros
            idx = _bin_index(values, bins, _RANGES[c], circular=(c == "h"))
            denom = values.size if c == "h" else n_pix
            out[i] = np.bincount(idx, minlength=bins) / denom
        return out.ravel()

    def output_length(self, image_shape) -> int:
        """Descriptor length ``len(channels) * bins`` (any image size).

        Raises
        ------
        ValueError
            ``image_shape`` is not that of an RGB image ``(H, W, 3)``.
        """
        bins, channels, _, _ = self._validated()
        image_hw(image_shape)
        if len(tuple(image_shape)) != 3 or int(tuple(image_shape)[2]) not in (3, 4):
            raise ValueError(
                f"colour histogram needs an RGB image (H, W, 3), got {tuple(image_shape)}"
            )
        return len(channels) * bins


def colour_histogram(
    image,
    *,
    bins: int = 4,
    channels: str = "rgbhsl",
    exclude_grey_hue: bool = True,
    saturation_threshold: float = 0.1,
) -> np.ndarray:
    """Functional twin of :class:`ColourHistogram`.

    Parameters
    ----------
    image : array-like, shape (H, W, 3)
    bins, channels, exclude_grey_hue, saturation_threshold
        See :class:`ColourHistogram`.

    Returns
    -------
    ndarray of float64, shape (len(channels) * bins,)
    """
    return ColourHistogram(
        bins=bins,
        channels=channels,
        exclude_grey_hue=exclude_grey_hue,
        saturation_threshold=saturation_threshold,
    ).compute(image)
