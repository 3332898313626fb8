"""Homomorphic filter, the illumination pre-treatment of paper A (ALGORITHMS.md section 1).

An image is modelled as illumination x reflectance, ``f = i * r``. In the log domain the
product becomes a sum, illumination (slowly varying) sits in the low frequencies and
reflectance (edges, texture) in the high ones, so a high-emphasis filter ``H`` with gain
``gamma_low`` at DC and ``gamma_high`` far from it compresses the illumination and boosts
the detail (Gonzalez & Woods):

    z = ln(1 + f);  Z = FFT2(z) (centred);  g = exp(Re IFFT2(H * Z)) - 1

The module also holds :func:`prepare_grey` (grey conversion plus optional filtering),
which every descriptor with a ``homomorphic`` option uses (through
:mod:`~fabplace.descriptors.base`).
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.fft

from ..exceptions import ImageError
from ..images import to_grey
from ..validation import check_bool, check_choice, check_float, check_int

logger = logging.getLogger(__name__)

__all__ = ["homomorphic_filter", "homomorphic_transfer", "prepare_grey"]

_KINDS = ("gaussian", "butterworth")


def _as_grey_float(image, what: str = "image") -> np.ndarray:
    """A 2-D float64 grey image from a uint8 image (grey/RGB) or a 2-D float array >= 0.

    uint8/uint16/RGB inputs go through :func:`fabplace.images.to_grey` (values 0..255);
    a 2-D float array is taken as intensities as they are (so filtered float images can
    be chained without rounding to uint8).
    """
    arr = np.asarray(image)
    if arr.ndim == 2 and arr.dtype.kind == "f":
        if arr.size == 0:
            raise ImageError(f"{what} is empty (shape {arr.shape})")
        if not np.all(np.isfinite(arr)):
            raise ImageError(f"{what} contains NaN or infinite values")
        if float(arr.min()) < 0.0:
            raise ImageError(
                f"{what} must be non-negative (intensities, e.g. 0..255); "
                f"got minimum {float(arr.min()):g}"
            )
        return np.ascontiguousarray(arr, dtype=np.float64)
    if arr.ndim == 2 and arr.dtype.kind in "iu" and arr.dtype not in (np.uint8, np.uint16):
        # plain integer intensities (e.g. int64 0..255 from arithmetic): accept if in range
        if arr.size and (int(arr.min()) < 0 or int(arr.max()) > 255):
            raise ImageError(
                f"integer {what} must lie in 0..255; got values in "
                f"[{int(arr.min())}, {int(arr.max())}] (convert to uint8 first)"
            )
        arr = arr.astype(np.uint8)
    return to_grey(arr).astype(np.float64)


def prepare_grey(image, homomorphic: bool) -> np.ndarray:
    """Grey float64 image, homomorphically filtered when asked.

    Parameters
    ----------
    image : array-like, shape (H, W) or (H, W, 3)
        uint8/uint16 grey or RGB image, or a 2-D float array of intensities >= 0.
    homomorphic : bool
        Apply :func:`homomorphic_filter` (default settings) to the grey image.

    Returns
    -------
    ndarray of float64, shape (H, W)
        Intensities on the 0..255 scale.
    """
    grey = _as_grey_float(image)
    if homomorphic:
        grey = homomorphic_filter(grey)
    return grey


# --------------------------------------------------------------------------- filter
def homomorphic_transfer(
    shape,
    *,
    gamma_low: float = 0.5,
    gamma_high: float = 2.0,
    c: float = 1.0,
    d0: float | None = None,
    kind: str = "gaussian",
    order: int = 2,
    image_shape=None,
    rfft: bool = False,
) -> np.ndarray:
    """The transfer function ``H(u, v)`` on an unshifted FFT grid.

    Parameters
    ----------
    shape : (P, Q)
        Size of the (possibly padded) array that is transformed.
    gamma_low, gamma_high, c, d0, kind, order
        As in :func:`homomorphic_filter` (``d0`` must be given here, in cycles per image).
    image_shape : (H, W), optional
        Size of the image before padding; frequencies are expressed in cycles per
        *this* image so that padding does not change the filter. Default ``shape``.
    rfft : bool, default False
        Return only the non-negative column frequencies, laid out like ``rfft2``.

    Returns
    -------
    ndarray of float64, shape (P, Q) or (P, Q // 2 + 1) with ``rfft=True``
        ``H`` laid out like ``numpy.fft.fft2``'s output (DC at ``[0, 0]``). It equals
        ``ifftshift`` of the centred filter, i.e. ``D`` is the distance from the centre
        of the ``fftshift``-ed spectrum.
    """
    p, q = int(shape[0]), int(shape[1])
    h, w = (p, q) if image_shape is None else (int(image_shape[0]), int(image_shape[1]))
    # cycles per (unpadded) image along each axis: index k of a length-P FFT is k/P cycles
    # per pixel, i.e. k*H/P cycles per image height
    fu = np.fft.fftfreq(p) * h
    fv = (np.fft.rfftfreq(q) if rfft else np.fft.fftfreq(q)) * w
    d2 = fu[:, None] ** 2 + fv[None, :] ** 2
    if kind == "gaussian":
        shape_fn = 1.0 - np.exp(-c * d2 / (d0 * d0))
    else:
        # (gH-gL)/(1+(D0/D)^{2n}) written without dividing by D (D = 0 at DC)
        dn = d2**order
        shape_fn = dn / (dn + d0 ** (2 * order))
    return (gamma_high - gamma_low) * shape_fn + gamma_low


def homomorphic_filter(
    grey,
    *,
    gamma_low: float = 0.5,
    gamma_high: float = 2.0,
    c: float = 1.0,
    d0: float | None = None,
    kind: str = "gaussian",
    order: int = 2,
    pad_rows: bool = True,
    rescale: bool = True,
) -> np.ndarray:
    """Apply the homomorphic filter to a grey image.

    Parameters
    ----------
    grey : array-like, shape (H, W)
        Grey intensities >= 0: a ``uint8`` image, or a 2-D float array (taken as is,
        typically 0..255). RGB ``(H, W, 3)`` uint8 images are converted to grey first.
    gamma_low : float, default 0.5
        Gain ``gamma_L`` at DC (illumination); < 1 compresses it.
    gamma_high : float, default 2.0
        Gain ``gamma_H`` at high frequencies (reflectance); > 1 boosts detail.
    c : float, default 1.0
        Sharpness of the Gaussian transition (unused by the Butterworth filter).
    d0 : float, optional
        Cut-off distance in cycles per image. Default: 10% of the shorter side
        (``0.1 * min(H, W)``).
    kind : {"gaussian", "butterworth"}, default "gaussian"
        Gaussian: ``H = (gH - gL) (1 - exp(-c D^2 / D0^2)) + gL``.
        Butterworth: ``H = (gH - gL) / (1 + (D0 / D)^(2 n)) + gL``.
    order : int, default 2
        Butterworth order ``n``.
    pad_rows : bool, default True
        Pad the rows symmetrically (mirror, ``H`` rows in total) before the FFT so the
        top and bottom edges do not wrap into each other. Columns are never padded:
        a panorama is circular in azimuth, which keeps the filter exactly equivariant
        to column rolls (``filter(roll(I, q, 1)) == roll(filter(I), q, 1)``).
    rescale : bool, default True
        Linearly map the output onto ``[0, 255]`` (min to 0, max to 255). A constant
        output (range below 1e-9 relative) is returned as that constant, clipped to
        ``[0, 255]``. With ``rescale=False`` the raw ``exp(.) - 1`` is returned.

    Returns
    -------
    ndarray of float64, shape (H, W)

    Raises
    ------
    ImageError
        Empty image, NaN/inf or negative values, unsupported dtype/shape.
    ValueError, TypeError
        Invalid parameters.

    Notes
    -----
    With ``gamma_low == gamma_high == 1`` the filter is the identity (to rounding): the
    raw output equals the input, and so does the rescaled one when the input already
    spans 0..255.
    """
    f = _as_grey_float(grey, "grey image")
    gamma_low = check_float("gamma_low", gamma_low, 0.0, strict_low=True)
    gamma_high = check_float("gamma_high", gamma_high, 0.0, strict_low=True)
    c = check_float("c", c, 0.0, strict_low=True)
    check_choice("kind", kind, _KINDS)
    order = check_int("order", order, 1)
    pad_rows = check_bool("pad_rows", pad_rows)
    rescale = check_bool("rescale", rescale)
    h, w = f.shape
    d0 = 0.1 * min(h, w) if d0 is None else check_float("d0", d0, 0.0, strict_low=True)

    z = np.log1p(f)
    if pad_rows and h > 1:
        top = h // 2
        # mirror padding with H rows in total makes the vertical period 2H continuous
        z = np.pad(z, ((top, h - top), (0, 0)), mode="symmetric")
    else:
        top = 0
    transfer = homomorphic_transfer(
        z.shape, gamma_low=gamma_low, gamma_high=gamma_high, c=c, d0=d0, kind=kind,
        order=order, image_shape=(h, w), rfft=True,
    )
    # H depends on D^2 only, so H(-u, -v) = H(u, v) and the full complex IFFT's real part
    # equals the real-input transform pair below (about twice as fast)
    zf = scipy.fft.irfft2(scipy.fft.rfft2(z) * transfer, s=z.shape)[top : top + h]
    g = np.expm1(zf)
    if not rescale:
        return np.ascontiguousarray(g)
    lo, hi = float(g.min()), float(g.max())
    if hi - lo <= 1e-9 * max(1.0, abs(hi), abs(lo)):
        # (numerically) constant: min-max scaling would only amplify rounding noise
        return np.full((h, w), min(max(float(g.mean()), 0.0), 255.0))
    return (g - lo) * (255.0 / (hi - lo))
