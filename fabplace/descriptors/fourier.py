"""Fourier Signature of a panorama (paper A; Menegatti et al. 2004; ALGORITHMS.md section 2).

Each row ``n`` of the ``N_x x N_y`` grey panorama is Fourier transformed and its first
``k1`` coefficients are kept:

    F[n, k] = sum_m I[n, m] exp(-2 pi i k m / N_y),   k = 0 .. k1 - 1

A robot rotation is a circular column shift ``I' = roll(I, q, axis=1)``, which by the
shift theorem multiplies ``F[n, k]`` by ``exp(-2 pi i k q / N_y)``: the magnitudes
``|F|`` (the descriptor) are exactly invariant, and ``q`` can be recovered from the
phases (:func:`estimate_shift`).
"""
from __future__ import annotations

import logging

import numpy as np

from ..validation import check_bool, check_int
from .base import DescriptorBase, image_hw, prepare_grey

logger = logging.getLogger(__name__)

__all__ = ["FourierSignature", "fourier_signature", "estimate_shift"]


def _check_k1(k1, n_cols: int) -> int:
    k1 = check_int("k1", k1, 1)
    if 2 * k1 > n_cols:
        raise ValueError(
            f"k1={k1} Fourier coefficients need k1 <= N_y/2, i.e. an image at least "
            f"{2 * k1} columns wide; got {n_cols} columns (lower k1 to <= {n_cols // 2})"
        )
    return k1


def estimate_shift(phase_a, phase_b, n_cols: int) -> int:
    """Column shift between two panoramas from their Fourier Signature phases.

    Finds ``q`` such that image b ~= ``numpy.roll(image_a, q, axis=1)``. By the shift
    theorem ``phase_b - phase_a = -2 pi k q / N_y (mod 2 pi)``; the estimate maximises
    the phase-only circular correlation

        S(q) = sum_{n, k} cos(phase_b[n, k] - phase_a[n, k] + 2 pi k q / N_y)

    over the integers ``q = 0 .. N_y - 1`` (evaluated for all ``q`` at once with one
    inverse FFT). It uses every kept coefficient, so it is exact for an exact roll and
    degrades gracefully when the images differ otherwise.

    Parameters
    ----------
    phase_a, phase_b : array-like, shape (N_x, k1)
        Phases from :meth:`FourierSignature.transform` of the two images (same ``k1``,
        same number of rows).
    n_cols : int
        ``N_y``, the number of columns of the images.

    Returns
    -------
    int
        ``q`` in ``[0, N_y)``; ties go to the smallest ``q``. Multiply by
        ``360 / N_y`` for degrees.

    Raises
    ------
    ValueError
        Mismatched or non-2-D shapes, NaN/inf, ``k1 < 2`` (the DC term carries no
        orientation) or ``k1 > N_y / 2``.
    """
    pa = np.asarray(phase_a, dtype=np.float64)
    pb = np.asarray(phase_b, dtype=np.float64)
    if pa.ndim != 2 or pb.shape != pa.shape:
        raise ValueError(
            f"phase_a and phase_b must be 2-D arrays of the same shape (N_x, k1); "
            f"got {pa.shape} and {pb.shape}"
        )
    if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pb))):
        raise ValueError("phases contain NaN or infinite values")
    n_cols = check_int("n_cols", n_cols, 1)
    k1 = pa.shape[1]
    if k1 < 2:
        raise ValueError(
            f"estimating a shift needs at least k1=2 coefficients (k=0 has no phase "
            f"information); got phases of shape {pa.shape}"
        )
    _check_k1(k1, n_cols)
    # c_k = sum_n exp(i (phi_b - phi_a)); S(q) = Re sum_k c_k exp(+2 pi i k q / N)
    coef = np.exp(1j * (pb - pa)).sum(axis=0)
    score = np.fft.ifft(coef, n=n_cols).real
    return int(np.argmax(score))


class FourierSignature(DescriptorBase):
    """Fourier Signature: magnitudes of the first ``k1`` DFT coefficients of each row.

    Parameters
    ----------
    k1 : int, default 16
        Coefficients kept per row (low frequencies); must satisfy ``k1 <= N_y / 2``
        for an image with ``N_y`` columns.
    homomorphic : bool, default False
        Apply :func:`~fabplace.descriptors.homomorphic.homomorphic_filter` (default
        settings) to the grey image first. Paper A uses FS without the filter.
    n_rows : int or None, default None
        Average the image rows into ``n_rows`` horizontal bands first (area resampling
        along the rows only, so the descriptor stays invariant to column rolls) to keep
        the descriptor short: ``N_x`` becomes ``n_rows``. None keeps every row.

    Attributes
    ----------
    name : str
        ``"fs"``.

    Notes
    -----
    The descriptor is ``|F|`` with its *columns* stacked (paper A: "arranging the
    columns of the magnitudes matrix in one single column"), i.e.
    ``compute(I) == transform(I)[0].ravel(order="F")``: the first ``N_x`` entries are
    the rows' DC terms, then all ``k = 1`` terms, and so on. Colour images are converted
    to grey. The filter is itself equivariant to column rolls, so the descriptor stays
    rotation invariant with ``homomorphic=True`` too (to rounding).
    """

    name = "fs"

    def __init__(self, *, k1: int = 16, homomorphic: bool = False, n_rows: int | None = None):
        self.k1 = k1
        self.homomorphic = homomorphic
        self.n_rows = n_rows

    def _pool_rows(self, grey: np.ndarray) -> np.ndarray:
        if self.n_rows is None:
            return grey
        n = check_int("n_rows", self.n_rows, 1)
        if n > grey.shape[0]:
            raise ValueError(f"n_rows={n} exceeds the image's {grey.shape[0]} rows")
        # band means: the same weights for every column, so column rolls commute with it
        idx = np.minimum((np.arange(grey.shape[0]) + 0.5) // (grey.shape[0] / n), n - 1).astype(int)
        out = np.zeros((n, grey.shape[1]))
        np.add.at(out, idx, grey)
        return out / np.bincount(idx, minlength=n)[:, None]

    def _validate(self, n_cols: int) -> tuple[int, bool]:
        return _check_k1(self.k1, n_cols), check_bool("homomorphic", self.homomorphic)

    def transform(self, image) -> tuple[np.ndarray, np.ndarray]:
        """Magnitude and phase of the kept coefficients.

        Parameters
        ----------
        image : array-like, shape (N_x, N_y) or (N_x, N_y, 3)
            uint8 grey or RGB image (anything :func:`fabplace.images.as_image` accepts),
            or a 2-D float grey image with values >= 0.

        Returns
        -------
        magnitude : ndarray of float64, shape (N_x, k1)
            ``|F|``.
        phase : ndarray of float64, shape (N_x, k1)
            ``arg F`` in ``(-pi, pi]``; used only for orientation (:func:`estimate_shift`).

        Raises
        ------
        ValueError
            ``k1 > N_y / 2``; invalid image (ImageError).
        """
        grey_shape = np.shape(image)
        if len(grey_shape) >= 2:
            self._validate(int(grey_shape[1]))  # fail before any filtering work
        grey = prepare_grey(image, check_bool("homomorphic", self.homomorphic))
        k1, _ = self._validate(grey.shape[1])
        spec = np.fft.fft(self._pool_rows(np.asarray(grey, dtype=np.float64)), axis=1)[:, :k1]
        return np.abs(spec), np.angle(spec)

    def compute(self, image) -> np.ndarray:
        """Fourier Signature of one image.

        Parameters
        ----------
        image : array-like, shape (N_x, N_y) or (N_x, N_y, 3)
            See :meth:`transform`.

        Returns
        -------
        ndarray of float64, shape (N_x * k1,)
            ``|F|`` flattened column by column (see Notes of the class).
        """
        magnitude, _ = self.transform(image)
        return np.ascontiguousarray(magnitude.ravel(order="F"))

    def output_length(self, image_shape) -> int:
        """Descriptor length ``N_x * k1`` for an image of shape ``(N_x, N_y[, C])``.

        Raises
        ------
        ValueError
            ``k1 > N_y / 2``.
        """
        h, w = image_hw(image_shape)
        k1, _ = self._validate(w)
        return (h if self.n_rows is None else int(self.n_rows)) * k1

    estimate_shift = staticmethod(estimate_shift)


def fourier_signature(image, *, k1: int = 16, homomorphic: bool = False) -> np.ndarray:
    """Functional twin of :class:`FourierSignature`.

    Parameters
    ----------
    image : array-like, shape (N_x, N_y) or (N_x, N_y, 3)
    k1 : int, default 16
    homomorphic : bool, default False

    Returns
    -------
    ndarray of float64, shape (N_x * k1,)
    """
    return FourierSignature(k1=k1, homomorphic=homomorphic).compute(image)
