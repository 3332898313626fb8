"""MPEG-7 Edge Histogram Descriptor (paper B; Park, Jeon & Won 2000; ALGORITHMS.md section 6).

The grey image ``(R + G + B) / 3`` is tiled into square blocks of side
``b = 2 floor(sqrt(W H / 1100) / 2)`` (at least 2, about 1100 blocks per image). Each
block is cut into four sub-blocks with means ``a0`` (top-left), ``a1`` (top-right),
``a2`` (bottom-left), ``a3`` (bottom-right), and five edge strengths are measured::

    e_v   = |a0 - a1 + a2 - a3|            mask [ 1  -1 ;  1  -1 ]
    e_h   = |a0 + a1 - a2 - a3|            mask [ 1   1 ; -1  -1 ]
    e_45  = sqrt(2) |a0 - a3|              mask [ r2  0 ;  0 -r2 ]
    e_135 = sqrt(2) |a1 - a2|              mask [ 0  r2 ; -r2  0 ]
    e_nd  = 2 |a0 - a1 - a2 + a3|          mask [ 2  -2 ; -2   2 ]

The block's edge type is the strongest one, ties going to the earlier type in the order
v, h, 45, 135, nd (a later type wins only when strictly greater, as in the XM reference
software); a block whose strongest response is below ``T_e`` has no edge. Blocks are
counted per region and each count divided by the region's number of blocks.

* ``layout="local"`` (MPEG-7): 4 x 4 sub-images x 5 types = 80 values. A block belongs
  to the sub-image that contains its top-left pixel.
* ``layout="slices"`` (paper B's pan-invariant variant): ``S`` full-width horizontal
  slices x 5 types. A circular column shift by a multiple of ``b`` only permutes the
  blocks within each slice, so the histogram is unchanged, provided the blocks cover the
  whole width (``W`` a multiple of ``b``; otherwise the ``W mod b`` rightmost columns,
  which belong to no block, change with the shift). ``block_size`` can force a ``b``
  that divides the panorama width.

Images whose shorter side is under ``min_side`` pixels are first enlarged by the
smallest integer factor that brings it to ``min_side`` or more, by pixel replication
(exact, and a roll by ``q`` becomes a roll by ``factor * q``). ``W`` and ``H`` above
are the sizes after enlargement.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from ..images import as_image
from ..validation import check_bool, check_choice, check_float, check_int
from .base import DescriptorBase, image_hw

logger = logging.getLogger(__name__)

__all__ = ["EdgeHistogram", "EdgeSliceHistogram", "edge_histogram", "edge_block_size", "EDGE_TYPES"]

#: Bin order within each region.
EDGE_TYPES = ("vertical", "horizontal", "diag45", "diag135", "nondirectional")

_LAYOUTS = ("local", "slices")
_N_SUB = 4  # MPEG-7 local histogram: a 4 x 4 grid of sub-images
_SQRT2 = math.sqrt(2.0)


def edge_block_size(height: int, width: int, *, min_side: int = 70,
                    desired_blocks: int = 1100) -> tuple[int, int]:
    """Enlargement factor and block side that the EHD uses for an image.

    Parameters
    ----------
    height, width : int
        Image size in pixels.
    min_side : int, default 70
        Images whose shorter side is below this are enlarged by an integer factor.
    desired_blocks : int, default 1100
        Target number of blocks (MPEG-7 XM).

    Returns
    -------
    factor : int
        Integer enlargement factor ``k >= 1`` (pixel replication); the image the blocks
        tile is ``(k H, k W)``.
    block_side : int
        ``b = max(2, 2 floor(sqrt(kW kH / desired_blocks) / 2))`` pixels (even).
    """
    height = check_int("height", height, 1)
    width = check_int("width", width, 1)
    min_side = check_int("min_side", min_side, 1)
    short = min(height, width)
    factor = 1 if short >= min_side else -(-min_side // short)
    h, w = factor * height, factor * width
    b = 2 * int(math.floor(math.sqrt(w * h / desired_blocks) / 2.0))
    return factor, max(2, b)


class EdgeHistogram(DescriptorBase):
    """MPEG-7 Edge Histogram Descriptor, local (80 values) or in horizontal slices.

    Parameters
    ----------
    layout : {"local", "slices"}, default "local"
        ``"local"``: 4 x 4 sub-images x 5 edge types (80 values, MPEG-7).
        ``"slices"``: ``n_slices`` full-width horizontal slices x 5 types, invariant to
        circular column shifts by multiples of the block side (see the module notes).
    n_slices : int, default 4
        Number of slices for ``layout="slices"`` (1 = one histogram of the whole image,
        5 values). A block belongs to the slice containing its top row.
    threshold : float, default 11.0
        ``T_e``: a block whose strongest edge response is below it has no edge (grey
        levels 0..255).
    min_side : int, default 70
        Images with a shorter side below this are enlarged by pixel replication first.
    block_size : int, optional
        Force the block side (even, >= 2) instead of the MPEG-7 rule; useful to pick a
        divisor of a panorama's width for exact pan invariance.
    homomorphic : bool, default False
        Apply :func:`fabplace.descriptors.homomorphic.homomorphic_filter` (default
        settings) to the grey image before anything else.

    Attributes
    ----------
    name : str
        ``"edge"``.

    Notes
    -----
    Output order: region by region (sub-images in row-major order, or slices top to
    bottom), and within a region the types of :data:`EDGE_TYPES` (v, h, 45, 135, nd).
    Every value is in ``[0, 1]``; the values of a region sum to its fraction of blocks
    that have an edge. The means of the four sub-blocks are computed in float64 from
    ``(R + G + B) / 3`` without rounding to integers; XM's 3-bit quantisation is not
    applied.
    """

    name = "edge"

    def __init__(
        self,
        *,
        layout: str = "local",
        n_slices: int = 4,
        threshold: float = 11.0,
        min_side: int = 70,
        block_size: int | None = None,
        homomorphic: bool = False,
    ):
        self.layout = layout
        self.n_slices = n_slices
        self.threshold = threshold
        self.min_side = min_side
        self.block_size = block_size
        self.homomorphic = homomorphic

    # ------------------------------------------------------------------ layout
    def _validated(self):
        layout = check_choice("layout", self.layout, _LAYOUTS)
        n_slices = check_int("n_slices", self.n_slices, 1)
        threshold = check_float("threshold", self.threshold, 0.0)
        min_side = check_int("min_side", self.min_side, 1)
        block_size = self.block_size
        if block_size is not None:
            block_size = check_int("block_size", block_size, 2)
            if block_size % 2:
                raise ValueError(
                    f"block_size must be even (four equal sub-blocks); got {block_size}"
                )
        homomorphic = check_bool("homomorphic", self.homomorphic)
        return layout, n_slices, threshold, min_side, block_size, homomorphic

    def _layout(self, height: int, width: int):
        """Enlargement factor, block side and the region of every block row/column."""
        layout, n_slices, _, min_side, block_size, _ = self._validated()
        factor, b = edge_block_size(height, width, min_side=min_side)
        if block_size is not None:
            b = block_size
        h, w = factor * height, factor * width
        n_by, n_bx = h // b, w // b
        n_rows_regions = _N_SUB if layout == "local" else n_slices
        n_col_regions = _N_SUB if layout == "local" else 1
        what = "4 x 4 sub-images" if layout == "local" else f"{n_slices} slices"
        if n_by < n_rows_regions or n_bx < n_col_regions:
            raise ValueError(
                f"image of {height} x {width} pixels (enlarged x{factor} to {h} x {w}) "
                f"holds {n_by} x {n_bx} blocks of {b} px, too few for {what}; every "
                f"region needs at least one block (use a larger image"
                + (" or fewer slices)" if layout == "slices" else ")")
            )
        # region of a block = region containing its top-left pixel
        row_region = (np.arange(n_by) * b * n_rows_regions) // h
        col_region = (np.arange(n_bx) * b * n_col_regions) // w
        if (len(np.unique(row_region)) < n_rows_regions
                or len(np.unique(col_region)) < n_col_regions):
            raise ValueError(
                f"image of {height} x {width} pixels (enlarged x{factor} to {h} x {w}) with "
                f"blocks of {b} px leaves a region of the {what} without any block; use a "
                "larger image" + (" or fewer slices" if layout == "slices" else "")
            )
        return factor, b, row_region, col_region, n_rows_regions, n_col_regions

    # ------------------------------------------------------------------ compute
    def _grey(self, image) -> np.ndarray:
        img = as_image(image)
        if img.ndim == 3:
            grey = img.astype(np.float64).sum(axis=2) / 3.0
        else:
            grey = img.astype(np.float64)
        if check_bool("homomorphic", self.homomorphic):
            from .homomorphic import homomorphic_filter  # lazy: optional pre-treatment

            grey = np.asarray(homomorphic_filter(grey), dtype=np.float64)
        return grey

    def _from_grey(self, grey: np.ndarray) -> np.ndarray:
        _, _, threshold, _, _, _ = self._validated()
        factor, b, row_region, col_region, n_rr, n_cr = self._layout(*grey.shape)
        if factor > 1:
            grey = np.repeat(np.repeat(grey, factor, axis=0), factor, axis=1)
        n_by, n_bx = len(row_region), len(col_region)
        half = b // 2
        sub = (
            grey[: n_by * b, : n_bx * b]
            .reshape(n_by, 2, half, n_bx, 2, half)
            .mean(axis=(2, 5))
        )
        a0, a1 = sub[:, 0, :, 0], sub[:, 0, :, 1]
        a2, a3 = sub[:, 1, :, 0], sub[:, 1, :, 1]
        strength = np.stack(
            [
                np.abs(a0 - a1 + a2 - a3),
                np.abs(a0 + a1 - a2 - a3),
                _SQRT2 * np.abs(a0 - a3),
                _SQRT2 * np.abs(a1 - a2),
                2.0 * np.abs(a0 - a1 - a2 + a3),
            ],
            axis=-1,
        )
        # argmax returns the first maximum: exactly the v, h, 45, 135, nd tie order
        kind = np.argmax(strength, axis=-1)
        has_edge = strength.max(axis=-1) >= threshold

        region = row_region[:, None] * n_cr + col_region[None, :]  # (n_by, n_bx)
        n_regions = n_rr * n_cr
        counts = np.bincount(region.ravel(), minlength=n_regions).astype(np.float64)
        hist = np.bincount(
            (region * 5 + kind)[has_edge], minlength=n_regions * 5
        ).astype(np.float64).reshape(n_regions, 5)
        return (hist / counts[:, None]).ravel()

    def compute(self, image) -> np.ndarray:
        """Edge histogram of one image.

        Parameters
        ----------
        image : array-like, shape (H, W) or (H, W, 3)
            Grey or RGB image (anything :func:`fabplace.images.as_image` accepts).

        Returns
        -------
        ndarray of float64, shape (80,) or (5 * n_slices,)
            Values in ``[0, 1]``, ordered as described in the class notes.

        Raises
        ------
        ValueError
            The image is too small for the regions (names the sizes); invalid image
            (:class:`~fabplace.exceptions.ImageError`).
        """
        self._validated()
        return self._from_grey(self._grey(image))

    def output_length(self, image_shape) -> int:
        """80 (local) or ``5 * n_slices`` (slices).

        Raises
        ------
        ValueError
            An image of this shape is too small for the regions.
        """
        h, w = image_hw(image_shape)
        *_, n_row_regions, n_col_regions = self._layout(h, w)
        return 5 * n_row_regions * n_col_regions


class EdgeSliceHistogram(EdgeHistogram):
    """:class:`EdgeHistogram` preset with ``layout="slices"`` (pan invariant, paper B).

    Same parameters and behaviour as :class:`EdgeHistogram`; only the default layout
    differs. ``name`` is ``"edge_slices"``.
    """

    name = "edge_slices"

    def __init__(
        self,
        *,
        layout: str = "slices",
        n_slices: int = 4,
        threshold: float = 11.0,
        min_side: int = 70,
        block_size: int | None = None,
        homomorphic: bool = False,
    ):
        super().__init__(
            layout=layout, n_slices=n_slices, threshold=threshold, min_side=min_side,
            block_size=block_size, homomorphic=homomorphic,
        )


def edge_histogram(
    image,
    *,
    layout: str = "local",
    n_slices: int = 4,
    threshold: float = 11.0,
    min_side: int = 70,
    block_size: int | None = None,
    homomorphic: bool = False,
) -> np.ndarray:
    """Functional twin of :class:`EdgeHistogram`.

    Parameters
    ----------
    image : array-like, shape (H, W) or (H, W, 3)
    layout, n_slices, threshold, min_side, block_size, homomorphic
        See :class:`EdgeHistogram`.

    Returns
    -------
    ndarray of float64, shape (80,) or (5 * n_slices,)
    """
    return EdgeHistogram(
        layout=layout, n_slices=n_slices, threshold=threshold, min_side=min_side,
        block_size=block_size, homomorphic=homomorphic,
    ).compute(image)
