"""Histograms of oriented gradients (paper A; Payá et al. 2014; ALGORITHMS.md section 3).

:class:`PanoramicHOG` is the panoramic variant of paper A: the rows are split into
``k2`` full-width horizontal bands and each band gets one orientation histogram, so a
circular column shift (a robot rotation) leaves it unchanged. :class:`PerspectiveHOG`
is plain Dalal-Triggs HOG for perspective images, computed by OpenCV's
``cv2.HOGDescriptor`` on the image resized to a fixed window.
"""
from __future__ import annotations

import logging
from typing import Sequence

import cv2
import numpy as np

from ..exceptions import FabplaceError
from ..validation import check_bool, check_int
from .base import DescriptorBase, image_hw, prepare_grey

logger = logging.getLogger(__name__)

__all__ = ["PanoramicHOG", "PerspectiveHOG", "panoramic_hog", "perspective_hog"]

_NORMS = (False, True, "l1", "l2")


def _band_edges(n_rows: int, n_cells: int) -> np.ndarray:
    """Row boundaries of ``n_cells`` bands as equal as possible (sizes differ by <= 1)."""
    return (np.arange(n_cells + 1) * n_rows) // n_cells


def _gradients(grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centred [-1, 0, 1] differences: wrap along columns, reflect along rows."""
    gx = np.roll(grey, -1, axis=1) - np.roll(grey, 1, axis=1)
    if grey.shape[0] > 1:
        # numpy "reflect" (= OpenCV BORDER_REFLECT_101): row -1 is row 1
        padded = np.pad(grey, ((1, 1), (0, 0)), mode="reflect")
        gy = padded[2:] - padded[:-2]
    else:
        gy = np.zeros_like(grey)
    return gx, gy


class PanoramicHOG(DescriptorBase):
    """HOG over full-width horizontal bands of a panorama (rotation invariant).

    Parameters
    ----------
    n_cells : int, default 8
        ``k2``, the number of horizontal bands; the ``N_x`` rows are split into bands
        whose heights differ by at most one row. Needs ``N_x >= n_cells``.
    n_bins : int, default 8
        ``b2``, orientation bins per band.
    signed : bool, default False
        Orientation in ``[0, 2 pi)`` if True, else unsigned in ``[0, pi)``.
    normalize : {True, False, "l2", "l1"}, default True
        Per-band normalisation: ``True``/``"l2"`` gives each band unit L2 norm (paper A,
        ALGORITHMS.md section 3), ``"l1"`` makes each band sum to 1, ``False`` keeps the
        raw magnitude sums. A band without any gradient stays all zeros.
    interpolate : bool, default False
        Split each pixel's vote linearly between the two nearest bin centres
        (circularly) instead of giving it all to the nearest bin.
    homomorphic : bool, default True
        Apply :func:`~fabplace.descriptors.homomorphic.homomorphic_filter` (default
        settings) to the grey image first, as paper A does for HOG.

    Attributes
    ----------
    name : str
        ``"hog"``.

    Notes
    -----
    Gradients are the centred differences ``[-1, 0, 1]`` with wrap-around along the
    columns (the panorama is circular in azimuth) and reflection at the top and bottom
    rows; magnitude ``m = hypot(gx, gy)``, orientation ``theta = atan2(gy, gx)`` (image
    rows grow downwards). Bin ``j`` is *centred* on ``j * range / n_bins`` (``range`` is
    ``pi`` or ``2 pi``), so a gradient along ``+x`` or ``-x`` (vertical edges) falls in
    bin 0 for unsigned orientations. Each band's histogram is the sum of ``m`` over its
    pixels; the descriptor is the bands' histograms concatenated top to bottom,
    ``(n_cells * n_bins,)``. Because the gradients wrap, a circular column shift only
    reorders the pixels of each band, so the descriptor is invariant to it up to the
    order of floating-point summation (~1e-16 relative).
    """

    name = "hog"

    def __init__(
        self,
        *,
        n_cells: int = 8,
        n_bins: int = 8,
        signed: bool = False,
        normalize: bool | str = True,
        interpolate: bool = False,
        homomorphic: bool = True,
    ):
        self.n_cells = n_cells
        self.n_bins = n_bins
        self.signed = signed
        self.normalize = normalize
        self.interpolate = interpolate
        self.homomorphic = homomorphic

    def _validate(self) -> dict:
        if isinstance(self.normalize, (bool, np.bool_)):
            norm = "l2" if self.normalize else None
        elif self.normalize in ("l1", "l2"):
            norm = self.normalize
        else:
            raise ValueError(f"normalize must be one of {_NORMS}; got {self.normalize!r}")
        return {
            "n_cells": check_int("n_cells", self.n_cells, 1),
            "n_bins": check_int("n_bins", self.n_bins, 1),
            "signed": check_bool("signed", self.signed),
            "norm": norm,
            "interpolate": check_bool("interpolate", self.interpolate),
            "homomorphic": check_bool("homomorphic", self.homomorphic),
        }

    @staticmethod
    def _check_rows(n_rows: int, n_cells: int) -> None:
        if n_rows < n_cells:
            raise ValueError(
                f"image has {n_rows} rows but n_cells={n_cells} horizontal bands need at "
                f"least {n_cells} rows; use a taller image or fewer cells"
            )

    def output_length(self, image_shape) -> int:
        """Descriptor length ``n_cells * n_bins``.

        Raises
        ------
        ValueError
            The image has fewer rows than ``n_cells``.
        """
        h, _ = image_hw(image_shape)
        p = self._validate()
        self._check_rows(h, p["n_cells"])
        return p["n_cells"] * p["n_bins"]

    def compute(self, image) -> np.ndarray:
        """Panoramic HOG of one image.

        Parameters
        ----------
        image : array-like, shape (N_x, N_y) or (N_x, N_y, 3)
            uint8 grey or RGB image (converted to grey), or a 2-D float grey image >= 0.

        Returns
        -------
        ndarray of float64, shape (n_cells * n_bins,)
            Band ``i``'s histogram is ``out[i * n_bins:(i + 1) * n_bins]``.

        Raises
        ------
        ValueError
            Fewer rows than ``n_cells``; invalid parameters or image (ImageError).
        """
        p = self._validate()
        shape = np.shape(image)
        if len(shape) >= 2:
            self._check_rows(int(shape[0]), p["n_cells"])  # before the filter's work
        grey = prepare_grey(image, p["homomorphic"])
        n_rows, n_cols = grey.shape
        self._check_rows(n_rows, p["n_cells"])
        k2, b2 = p["n_cells"], p["n_bins"]

        gx, gy = _gradients(grey)
        mag = np.hypot(gx, gy)
        period = 2.0 * np.pi if p["signed"] else np.pi
        theta = np.mod(np.arctan2(gy, gx), period)
        # position in bin units, bin j centred on j
        pos = theta * (b2 / period)
        band = np.repeat(np.arange(k2), np.diff(_band_edges(n_rows, k2)))[:, None]
        base = band * b2
        if p["interpolate"]:
            lo = np.floor(pos)
            frac = pos - lo
            j0 = lo.astype(np.intp) % b2
            j1 = (j0 + 1) % b2
            hist = np.bincount(
                (base + j0).ravel(), weights=(mag * (1.0 - frac)).ravel(), minlength=k2 * b2
            )
            hist += np.bincount(
                (base + j1).ravel(), weights=(mag * frac).ravel(), minlength=k2 * b2
            )
        else:
            j = np.floor(pos + 0.5).astype(np.intp) % b2
            hist = np.bincount((base + j).ravel(), weights=mag.ravel(), minlength=k2 * b2)
        hist = hist.reshape(k2, b2)
        if p["norm"] is not None:
            scale = (
                np.sqrt(np.einsum("ij,ij->i", hist, hist))
                if p["norm"] == "l2"
                else hist.sum(axis=1)
            )
            nz = scale > 0
            hist[nz] /= scale[nz, None]
        return np.ascontiguousarray(hist.ravel())


def panoramic_hog(
    image,
    *,
    n_cells: int = 8,
    n_bins: int = 8,
    signed: bool = False,
    normalize: bool | str = True,
    interpolate: bool = False,
    homomorphic: bool = True,
) -> np.ndarray:
    """Functional twin of :class:`PanoramicHOG`.

    Returns
    -------
    ndarray of float64, shape (n_cells * n_bins,)
    """
    return PanoramicHOG(
        n_cells=n_cells, n_bins=n_bins, signed=signed, normalize=normalize,
        interpolate=interpolate, homomorphic=homomorphic,
    ).compute(image)


def _check_pair(name: str, value) -> tuple[int, int]:
    try:
        pair = tuple(value)
    except TypeError:
        raise TypeError(f"{name} must be a pair (width, height); got {value!r}") from None
    if len(pair) != 2:
        raise ValueError(f"{name} must be a pair (width, height); got {value!r}")
    return check_int(f"{name}[0]", pair[0], 1), check_int(f"{name}[1]", pair[1], 1)


class PerspectiveHOG(DescriptorBase):
    """Plain (Dalal-Triggs) HOG of a perspective image, via ``cv2.HOGDescriptor``.

    The grey image is resized (``cv2.INTER_AREA``) to ``win_size`` and described as a
    single detection window, so the length does not depend on the image size. Not
    rotation invariant: use :class:`PanoramicHOG` for panoramas.

    Parameters
    ----------
    win_size : (int, int), default (64, 64)
        Resize target and HOG window, OpenCV order ``(width, height)``.
    block : (int, int), default (16, 16)
        Block size ``(width, height)`` in pixels (blocks are L2-Hys normalised).
    stride : (int, int), default (8, 8)
        Block stride; ``win_size - block`` must be a multiple of it.
    cell : (int, int), default (8, 8)
        Cell size; ``block`` must be a multiple of it.
    n_bins : int, default 9
        Unsigned orientation bins per cell.
    homomorphic : bool, default True
        Apply :func:`~fabplace.descriptors.homomorphic.homomorphic_filter` to the grey
        image (before resizing); the result is rounded to uint8 for OpenCV.

    Attributes
    ----------
    name : str
        ``"hog_perspective"``.

    Notes
    -----
    Length: ``n_blocks_x * n_blocks_y * (block_w / cell_w) * (block_h / cell_h) * n_bins``
    with ``n_blocks = (win - block) / stride + 1``; 1764 with the defaults. The other
    ``cv2.HOGDescriptor`` settings are OpenCV's defaults (aperture 1, automatic Gaussian
    window, L2-Hys threshold 0.2, no gamma correction, unsigned gradients).
    """

    name = "hog_perspective"

    def __init__(
        self,
        *,
        win_size: Sequence[int] = (64, 64),
        block: Sequence[int] = (16, 16),
        stride: Sequence[int] = (8, 8),
        cell: Sequence[int] = (8, 8),
        n_bins: int = 9,
        homomorphic: bool = True,
    ):
        self.win_size = win_size
        self.block = block
        self.stride = stride
        self.cell = cell
        self.n_bins = n_bins
        self.homomorphic = homomorphic

    def _validate(self) -> dict:
        win = _check_pair("win_size", self.win_size)
        block = _check_pair("block", self.block)
        stride = _check_pair("stride", self.stride)
        cell = _check_pair("cell", self.cell)
        for axis, label in ((0, "width"), (1, "height")):
            if block[axis] > win[axis]:
                raise ValueError(
                    f"block {label} {block[axis]} exceeds the window {label} {win[axis]} "
                    f"(block={block}, win_size={win})"
                )
            if (win[axis] - block[axis]) % stride[axis]:
                raise ValueError(
                    f"win_size - block must be a multiple of stride along the {label}; got "
                    f"win_size={win}, block={block}, stride={stride}"
                )
            if block[axis] % cell[axis]:
                raise ValueError(
                    f"block must be a multiple of cell along the {label}; got block={block}, "
                    f"cell={cell}"
                )
        return {
            "win": win, "block": block, "stride": stride, "cell": cell,
            "n_bins": check_int("n_bins", self.n_bins, 1),
            "homomorphic": check_bool("homomorphic", self.homomorphic),
        }

    @staticmethod
    def _length(p: dict) -> int:
        (ww, wh), (bw, bh), (sw, sh), (cw, ch) = p["win"], p["block"], p["stride"], p["cell"]
        n_blocks = ((ww - bw) // sw + 1) * ((wh - bh) // sh + 1)
        return n_blocks * (bw // cw) * (bh // ch) * p["n_bins"]

    def _hog(self, p: dict):
        if not hasattr(cv2, "HOGDescriptor"):
            raise FabplaceError(
                f"this OpenCV build ({cv2.__version__}) has no cv2.HOGDescriptor, which "
                "PerspectiveHOG needs; install opencv-python-headless>=4.8,<5"
            )
        return cv2.HOGDescriptor(p["win"], p["block"], p["stride"], p["cell"], p["n_bins"])

    def output_length(self, image_shape) -> int:
        """Descriptor length (independent of the image size, which is resized).

        Parameters
        ----------
        image_shape : tuple
            ``(H, W)`` or ``(H, W, C)``; only checked for validity.

        Returns
        -------
        int
        """
        image_hw(image_shape)
        return self._length(self._validate())

    def compute(self, image) -> np.ndarray:
        """HOG of one image resized to ``win_size``.

        Parameters
        ----------
        image : array-like, shape (H, W) or (H, W, 3)
            uint8 grey or RGB image, or a 2-D float grey image with values in 0..255.

        Returns
        -------
        ndarray of float64, shape (output_length,)

        Raises
        ------
        FabplaceError
            OpenCV lacks ``HOGDescriptor``.
        ValueError
            Invalid parameters or image (ImageError).
        """
        p = self._validate()
        hog = self._hog(p)
        grey = prepare_grey(image, p["homomorphic"])
        grey8 = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
        resized = cv2.resize(grey8, p["win"], interpolation=cv2.INTER_AREA)
        out = hog.compute(resized)
        out = np.asarray(out, dtype=np.float64).ravel()
        if out.size != self._length(p):  # pragma: no cover - would be an OpenCV change
            raise FabplaceError(
                f"cv2.HOGDescriptor returned {out.size} values, expected {self._length(p)}"
            )
        return out


def perspective_hog(
    image,
    *,
    win_size: Sequence[int] = (64, 64),
    block: Sequence[int] = (16, 16),
    stride: Sequence[int] = (8, 8),
    cell: Sequence[int] = (8, 8),
    n_bins: int = 9,
    homomorphic: bool = True,
) -> np.ndarray:
    """Functional twin of :class:`PerspectiveHOG`.

    Returns
    -------
    ndarray of float64, shape (output_length,)
    """
    return PerspectiveHOG(
        win_size=win_size, block=block, stride=stride, cell=cell, n_bins=n_bins,
        homomorphic=homomorphic,
    ).compute(image)
