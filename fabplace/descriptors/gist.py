"""Gist descriptor (Oliva & Torralba 2001; LMgist; paper A; ALGORITHMS.md section 4).

Two variants:

``variant="lmgist"`` (frequency domain, after Torralba's ``LMgist.m``)
    1. grey, rows resampled to ``image_size`` (see *Rescaling* below), values mapped
       linearly onto ``[0, 255]``;
    2. prefilter: ``l = ln(I + 1)``, whitening ``w = l - lowpass(l)`` with the Gaussian
       transfer ``exp(-(fx^2 + fy^2) / s1^2)``, ``s1 = fc / sqrt(ln 2)`` (``fc`` in
       cycles per image height), then local contrast normalisation
       ``w / (0.2 + sqrt(lowpass(w^2)))``;
    3. for every scale ``s`` and orientation ``j < O_s`` the Gabor transfer function

           G = exp(-10 * 0.35 * (f_r / f_s - 1)^2 - 2 * (16 O_s^2 / 32^2) * pi * dtheta^2)

       with ``f_s = 0.3 / 1.85^s``, ``f_r`` the radial frequency in cycles per pixel and
       ``dtheta = wrap(theta_f + pi j / O_s)`` into ``[-pi, pi]``;
    4. ``r = |IFFT2(FFT2(w) G)|`` averaged over a ``n_blocks x n_blocks`` grid
       (``layout="grid"``) or over ``n_bands`` full-width horizontal bands
       (``layout="bands"``, paper A's panoramic change).

``variant="paya"`` (spatial domain, after Payá et al.)
    ``paya_orientations`` Gabor filters (:func:`cv2.getGaborKernel`, an even/odd pair
    whose magnitude is taken) at two resolution levels, the image and a 2x downsample,
    averaged over the same bands or grid: ``2 * m3 * n_bands`` values.

Frequencies per axis
    LMgist divides the radial frequency by the column count, which is only right for a
    square image. Here ``f_r = sqrt((k_x / Q)^2 + (k_y / P)^2)`` for a ``P x Q`` FFT,
    so non-square images (4:1 panoramas) get isotropic filters.

Rescaling and exact rotation invariance
    A robot rotation is a circular column shift, ``np.roll(I, q, axis=1)``. Resizing the
    columns to a new width would turn a shift by ``q`` into one by a fraction of a pixel
    and break exact invariance, so the image is **resampled along the rows only**
    (``H -> image_size`` rows, each column independently, with an antialiased linear
    kernel) and keeps its native width. The columns then stand for
    ``s = image_size / H`` isotropic pixels each, and every horizontal frequency is
    divided by ``s``: the filters are exactly those of an isotropic resize to
    ``image_size`` rows, without resampling the columns. In the ``"bands"`` layout the
    columns are never padded (all FFTs are circular along them), so every step is
    equivariant to column rolls and the band means are invariant (to floating-point
    rounding, about 1e-13). ``"paya"`` convolves with OpenCV's kernels through FFTs that
    are circular along the columns (the same as a wrap-around border; rows are mirrored)
    and keeps the 2x level at full column resolution (rows decimated, kernel columns
    dilated by 2, which is the downsampled response evaluated at both column phases),
    so it is invariant to every shift, odd ones included. The ``"grid"`` layout pads
    symmetrically on all sides, like LMgist, and is not rotation invariant.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft as sfft

from ..images import to_grey
from ..validation import check_bool, check_choice, check_float, check_int
from .base import DescriptorBase, image_hw

logger = logging.getLogger(__name__)

__all__ = ["Gist", "PanoramicGist", "PayaGist", "gist"]

_LAYOUTS = ("grid", "bands")
_VARIANTS = ("lmgist", "paya")
_PREFILTER_PAD = 5  # LMgist prefilt.m pads 5 px before whitening
_CACHE_SIZE = 4  # filter banks kept per instance (one per image shape, usually one)
# Payá-style Gabor: envelope sigma per wavelength (about one octave of bandwidth) and
# a round envelope [not in paper text: configurable default]
_PAYA_SIGMA_PER_WAVELENGTH = 0.56
_PAYA_GAMMA = 1.0


@dataclass(frozen=True)
class _Params:
    orientations: tuple[int, ...]
    n_blocks: int
    image_size: int | None
    fc: float
    boundary: int
    layout: str
    n_bands: int
    variant: str
    paya_orientations: int
    paya_wavelength: float
    homomorphic: bool


# --------------------------------------------------------------------------- helpers
def _resample_rows_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) matrix resampling a column of ``n_in`` samples to ``n_out``.

    Linear (triangle) interpolation with pixel centres at ``i + 0.5``; when shrinking the
    triangle is widened by ``n_in / n_out`` (antialiasing, as MATLAB's ``imresize``);
    edges replicate. Applied as ``M @ image`` it treats every column alike.
    """
    scale = n_out / n_in
    widen = min(scale, 1.0)  # kernel(x) = max(0, 1 - |x| * widen), support 1 / widen
    centre = (np.arange(n_out) + 0.5) / scale - 0.5
    support = 1.0 / widen
    offsets = np.arange(-math.ceil(support) - 1, math.ceil(support) + 2)
    j = np.floor(centre)[:, None] + offsets[None, :]
    w = np.maximum(0.0, 1.0 - np.abs(centre[:, None] - j) * widen)
    m = np.zeros((n_out, n_in))
    rows = np.broadcast_to(np.arange(n_out)[:, None], j.shape)
    np.add.at(m, (rows, np.clip(j, 0, n_in - 1).astype(np.int64)), w)
    return m / m.sum(axis=1, keepdims=True)


def _edges(n: int, k: int) -> np.ndarray:
    """Block boundaries ``fix(linspace(0, n, k + 1))`` (LMgist's downN)."""
    return np.linspace(0, n, k + 1).astype(np.int64)


def _pool(resp: np.ndarray, layout: str, n_blocks: int, n_bands: int) -> np.ndarray:
    """Average (n_f, R, C) responses over bands -> (n_f, k) or a grid -> (n_f, nb * nb).

    Grid order follows LMgist (``reshape`` in MATLAB's column-major order): for each
    filter the blocks go down the first block column, then the second, and so on.
    """
    n_f, n_r, n_c = resp.shape
    if layout == "bands":
        e = _edges(n_r, n_bands)
        sums = np.add.reduceat(resp.sum(axis=2), e[:-1], axis=1)
        return sums / (np.diff(e) * n_c)[None, :]
    er, ec = _edges(n_r, n_blocks), _edges(n_c, n_blocks)
    sums = np.add.reduceat(np.add.reduceat(resp, er[:-1], axis=1), ec[:-1], axis=2)
    means = sums / (np.diff(er)[:, None] * np.diff(ec)[None, :])[None]
    return means.transpose(0, 2, 1).reshape(n_f, -1)


def _prefilter(img: np.ndarray, fc: float, col_scale: float, circular: bool) -> np.ndarray:
    """LMgist ``prefilt``: log, whitening, local contrast normalisation.

    ``fc`` is in cycles per (padded) image height; horizontal frequencies are divided by
    ``col_scale`` (isotropic pixels per column). ``circular``: no column padding.
    """
    p = _PREFILTER_PAD
    pad = ((p, p), (0, 0) if circular else (p, p))
    x = np.pad(np.log(img + 1.0), pad, mode="symmetric")
    n_r, n_c = x.shape
    # in cycles per n_r rows: index k of an n-point FFT is k / n cycles per pixel
    fy = np.fft.fftfreq(n_r) * n_r
    fx = np.fft.rfftfreq(n_c) / col_scale * n_r
    s1 = fc / math.sqrt(math.log(2.0))
    gf = np.exp(-(fy[:, None] ** 2 + fx[None, :] ** 2) / (s1 * s1))
    # gf is even in both frequencies, so the real FFT gives the same result as fft2
    out = x - sfft.irfft2(sfft.rfft2(x) * gf, s=x.shape)
    local = np.sqrt(np.abs(sfft.irfft2(sfft.rfft2(out * out) * gf, s=x.shape)))
    out = out / (0.2 + local)
    return out[p : p + img.shape[0], pad[1][0] : pad[1][0] + img.shape[1]]


def _gabor_bank(shape: tuple[int, int], col_scale: float, orientations) -> np.ndarray:
    """LMgist ``createGabor`` on a ``P x Q`` unshifted FFT grid, frequencies per axis.

    Returns (n_filters, P, Q) float64; filter ``j`` of a scale peaks for wave vectors at
    angle ``-pi j / O`` in (column, row) coordinates (rows pointing down), i.e.
    ``pi j / O`` anticlockwise on screen: ``j = 0`` answers to vertical stripes.
    """
    n_r, n_c = shape
    fy = np.fft.fftfreq(n_r)[:, None]
    fx = (np.fft.fftfreq(n_c) / col_scale)[None, :]
    fr = np.sqrt(fx * fx + fy * fy)
    theta = np.arctan2(np.broadcast_to(fy, fr.shape), np.broadcast_to(fx, fr.shape))
    bank = np.empty((sum(orientations), n_r, n_c))
    k = 0
    for s, n_or in enumerate(orientations):
        f0 = 0.3 / 1.85**s
        ang = 16.0 * n_or * n_or / 32.0**2
        radial = -10.0 * 0.35 * (fr / f0 - 1.0) ** 2
        for j in range(n_or):
            tr = theta + math.pi * j / n_or
            tr = tr + 2 * math.pi * (tr < -math.pi) - 2 * math.pi * (tr > math.pi)
            bank[k] = np.exp(radial - 2.0 * ang * math.pi * tr * tr)
            k += 1
    return bank


def _paya_kernels(wavelength: float, theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Even and odd Gabor kernels from OpenCV; the even one is made zero-mean (Morlet
    correction) and both are scaled so that the Gaussian envelope sums to 1."""
    sigma = _PAYA_SIGMA_PER_WAVELENGTH * wavelength
    half = int(math.ceil(3.0 * sigma / min(_PAYA_GAMMA, 1.0)))
    ksize = (2 * half + 1, 2 * half + 1)
    even, odd = (
        cv2.getGaborKernel(ksize, sigma, theta, wavelength, _PAYA_GAMMA, psi, ktype=cv2.CV_64F)
        for psi in (0.0, math.pi / 2)
    )
    envelope = np.hypot(even, odd)  # cos^2 + sin^2 = 1: the Gaussian envelope itself
    even = even - envelope * (even.sum() / envelope.sum())  # no response to flat areas
    norm = envelope.sum()
    return even / norm, odd / norm


def _kernel_spectrum(kernel: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """FFT of a centred kernel laid out circularly on a ``P x Q`` grid.

    Taps that fall beyond the grid wrap around and add up, which is exactly circular
    (wrap-around) convolution along an axis that is not padded.
    """
    a, b = kernel.shape[0] // 2, kernel.shape[1] // 2
    rows = np.arange(-a, a + 1) % shape[0]
    cols = np.arange(-b, b + 1) % shape[1]
    grid = np.zeros(shape, dtype=kernel.dtype)
    np.add.at(grid, (rows[:, None], cols[None, :]), kernel)
    return sfft.fft2(grid)


def _binomial_blur(img: np.ndarray, circular: bool) -> np.ndarray:
    """5-tap binomial (pyrDown) blur, rows mirrored, columns wrapped if circular."""
    taps = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
    x = np.pad(img, ((2, 2), (0, 0)), mode="reflect" if img.shape[0] > 2 else "symmetric")
    x = sum(t * x[i : i + img.shape[0]] for i, t in enumerate(taps))
    mode = "wrap" if circular else ("reflect" if img.shape[1] > 2 else "symmetric")
    x = np.pad(x, ((0, 0), (2, 2)), mode=mode)
    return sum(t * x[:, i : i + img.shape[1]] for i, t in enumerate(taps))


# --------------------------------------------------------------------------- class
class Gist(DescriptorBase):
    """Gist descriptor: LMgist (grid or panoramic bands) or the Payá-style variant.

    Parameters
    ----------
    orientations_per_scale : sequence of int, default (8, 8, 8, 8)
        LMgist: number of orientations ``O_s`` for each scale ``s`` (``S`` scales).
    n_blocks : int, default 4
        ``layout="grid"``: the responses are averaged over an ``n_blocks x n_blocks``
        grid.
    image_size : int or None, default 128
        Rows after resampling (LMgist's ``imageSize``); the width is kept (see the
        module notes). None keeps the native size. Unused by ``"paya"``.
    fc_prefilter : float, default 4
        Whitening cut-off ``fc`` in cycles per image height. Unused by ``"paya"``.
    boundary : int, default 32
        Symmetric padding (pixels) before the Gabor FFT: all sides for ``"grid"``,
        top and bottom only for ``"bands"``. Unused by ``"paya"``.
    layout : {"grid", "bands"}, default "grid"
        ``"bands"``: ``n_bands`` full-width horizontal bands, exactly invariant to
        circular column shifts (panoramas).
    n_bands : int, default 4
        ``k3``, the number of bands for ``layout="bands"``.
    variant : {"lmgist", "paya"}, default "lmgist"
        Frequency-domain LMgist or the spatial Payá-style filter bank.
    paya_orientations : int, default 8
        ``m3``, Gabor orientations per level for ``"paya"``; filter ``j`` answers to
        wave vectors at ``pi j / m3`` anticlockwise on screen, as in LMgist.
    paya_wavelength : float, default 8.0
        Gabor wavelength in pixels at the full-resolution level (twice that, in original
        pixels, at the 2x level) **[not in paper text: configurable default]**.
    homomorphic : bool, default False
        Apply :func:`fabplace.descriptors.homomorphic.homomorphic_filter` (default
        settings) to the grey image first. Paper A uses gist without it.

    Attributes
    ----------
    name : str
        ``"gist"``.

    Notes
    -----
    Lengths: LMgist ``sum(orientations_per_scale) * n_blocks**2`` (grid) or
    ``sum(orientations_per_scale) * n_bands`` (bands); Payá ``2 * m3 * n_blocks**2`` or
    ``2 * m3 * n_bands``. Order: filter by filter (scale-major for LMgist, level-major
    for Payá), and within a filter the bands top to bottom or the grid blocks down each
    block column in turn (LMgist's order).

    Colour images are converted to grey (:func:`fabplace.images.to_grey`). The Gabor
    transfer functions are cached per padded image shape in the instance (at most a few
    shapes); the cache is dropped when pickling and never enters :meth:`get_params`.
    """

    name = "gist"

    def __init__(
        self,
        *,
        orientations_per_scale=(8, 8, 8, 8),
        n_blocks: int = 4,
        image_size: int | None = 128,
        fc_prefilter: float = 4.0,
        boundary: int = 32,
        layout: str = "grid",
        n_bands: int = 4,
        variant: str = "lmgist",
        paya_orientations: int = 8,
        paya_wavelength: float = 8.0,
        homomorphic: bool = False,
    ):
        self.orientations_per_scale = orientations_per_scale
        self.n_blocks = n_blocks
        self.image_size = image_size
        self.fc_prefilter = fc_prefilter
        self.boundary = boundary
        self.layout = layout
        self.n_bands = n_bands
        self.variant = variant
        self.paya_orientations = paya_orientations
        self.paya_wavelength = paya_wavelength
        self.homomorphic = homomorphic

    # ------------------------------------------------------------------ params
    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_filter_cache", None)  # derived data, rebuilt on demand
        return state

    def _validated(self) -> _Params:
        ops = self.orientations_per_scale
        if isinstance(ops, (str, bytes)) or not hasattr(ops, "__len__") or len(ops) == 0:
            raise TypeError(
                "orientations_per_scale must be a non-empty sequence of ints, e.g. "
                f"(8, 8, 8, 8); got {ops!r}"
            )
        ops = tuple(check_int("orientations_per_scale[i]", o, 1) for o in ops)
        image_size = self.image_size
        if image_size is not None:
            image_size = check_int("image_size", image_size, 1)
        return _Params(
            orientations=ops,
            n_blocks=check_int("n_blocks", self.n_blocks, 1),
            image_size=image_size,
            fc=check_float("fc_prefilter", self.fc_prefilter, 0.0, strict_low=True),
            boundary=check_int("boundary", self.boundary, 0),
            layout=check_choice("layout", self.layout, _LAYOUTS),
            n_bands=check_int("n_bands", self.n_bands, 1),
            variant=check_choice("variant", self.variant, _VARIANTS),
            paya_orientations=check_int("paya_orientations", self.paya_orientations, 1),
            paya_wavelength=check_float("paya_wavelength", self.paya_wavelength, 2.0),
            homomorphic=check_bool("homomorphic", self.homomorphic),
        )

    def _check_size(self, p: _Params, h: int, w: int) -> None:
        grid_rows = p.n_blocks if p.layout == "grid" else p.n_bands
        grid_cols = p.n_blocks if p.layout == "grid" else 1
        what = (
            f"a {p.n_blocks} x {p.n_blocks} block grid" if p.layout == "grid"
            else f"{p.n_bands} bands"
        )
        if p.variant == "lmgist" and p.image_size is not None and p.image_size < grid_rows:
            raise ValueError(
                f"image_size={p.image_size} rows cannot hold {what}; use image_size >= "
                f"{grid_rows}"
            )
        # Paya's 2x level has ceil(H / 2) rows, each band / block row needs one
        need_h = 2 * grid_rows - 1 if p.variant == "paya" else grid_rows
        if h < need_h or w < grid_cols:
            raise ValueError(
                f"image of {h} x {w} pixels (rows x columns) is too small for gist "
                f"{p.variant} with {what}: it needs at least {need_h} rows and "
                f"{grid_cols} columns"
            )

    def output_length(self, image_shape) -> int:
        """Descriptor length for an image of shape ``(H, W[, C])``.

        Raises
        ------
        ValueError
            The image is smaller than the block grid / band count.
        """
        p = self._validated()
        h, w = image_hw(image_shape)
        self._check_size(p, h, w)
        n_filters = sum(p.orientations) if p.variant == "lmgist" else 2 * p.paya_orientations
        n_cells = p.n_blocks**2 if p.layout == "grid" else p.n_bands
        return n_filters * n_cells

    # ------------------------------------------------------------------ compute
    def _grey(self, image, p: _Params) -> np.ndarray:
        grey = to_grey(image).astype(np.float64)
        if p.homomorphic:
            from .homomorphic import homomorphic_filter  # lazy: optional pre-treatment

            grey = np.asarray(homomorphic_filter(grey), dtype=np.float64)
        return grey

    def compute(self, image) -> np.ndarray:
        """Gist of one image.

        Parameters
        ----------
        image : array-like, shape (H, W) or (H, W, 3)
            Grey or RGB image (anything :func:`fabplace.images.as_image` accepts).

        Returns
        -------
        ndarray of float64, shape (output_length(image.shape),)

        Raises
        ------
        ValueError
            Image smaller than the grid / bands (names the sizes); invalid image
            (:class:`~fabplace.exceptions.ImageError`).
        """
        p = self._validated()
        shape = np.shape(image)
        if len(shape) >= 2:
            self._check_size(p, int(shape[0]), int(shape[1]))  # fail before any work
        return self._from_grey(self._grey(image, p), p)

    def _from_grey(self, grey: np.ndarray, p: _Params | None = None) -> np.ndarray:
        p = self._validated() if p is None else p
        self._check_size(p, *grey.shape)
        if p.variant == "paya":
            out = self._paya(grey, p)
        else:
            out = self._lmgist(grey, p)
        return np.ascontiguousarray(out.ravel(), dtype=np.float64)

    def _cached(self, key, build):
        """Filter bank for ``key`` from the per-instance cache, built on a miss."""
        cache = self.__dict__.setdefault("_filter_cache", {})
        bank = cache.get(key)
        if bank is None:
            bank = build()
            if len(cache) >= _CACHE_SIZE:
                cache.clear()  # atomic, unlike popping while another thread iterates
            cache[key] = bank
        return bank

    def _lmgist(self, grey: np.ndarray, p: _Params) -> np.ndarray:
        h, w = grey.shape
        n_rows = h if p.image_size is None else p.image_size
        img = grey if n_rows == h else _resample_rows_matrix(h, n_rows) @ grey
        col_scale = n_rows / h  # isotropic pixels per column after row-only resampling
        img = img - img.min()
        top = img.max()
        if top > 0:
            img = img * (255.0 / top)
        circular = p.layout == "bands"
        img = _prefilter(img, p.fc, col_scale, circular)
        br, bc = p.boundary, (0 if circular else p.boundary)
        padded = np.pad(img, ((br, br), (bc, bc)), mode="symmetric")
        bank = self._cached(
            ("lmgist", padded.shape, float(col_scale), p.orientations),
            lambda: _gabor_bank(padded.shape, col_scale, p.orientations),
        )
        spectrum = sfft.fft2(padded)
        resp = np.empty((bank.shape[0], n_rows, w))
        step = 8  # filters per inverse FFT batch: bounds the temporary complex array
        for i in range(0, bank.shape[0], step):
            # inverse FFT along the rows first, then only over the rows that are kept
            r = sfft.ifft(spectrum[None] * bank[i : i + step], axis=-2)[:, br : br + n_rows]
            resp[i : i + step] = np.abs(sfft.ifft(r, axis=-1)[..., bc : bc + w])
        return _pool(resp, p.layout, p.n_blocks, p.n_bands)

    def _paya_bank(self, shape, level: int, p: _Params) -> np.ndarray:
        """Spectra of the complex (even + i odd) Gabor kernels of one level, cached."""

        def build():
            m3 = p.paya_orientations
            bank = np.empty((m3,) + tuple(shape), dtype=np.complex128)
            for j in range(m3):
                # cv2's theta is the wave-vector angle with rows pointing down
                even, odd = _paya_kernels(p.paya_wavelength, -math.pi * j / m3)
                kernel = even + 1j * odd
                if level == 1:
                    kernel = _dilate_columns(kernel)
                bank[j] = _kernel_spectrum(kernel, tuple(shape))
            return bank

        key = ("paya", tuple(shape), level, p.paya_orientations, p.paya_wavelength)
        return self._cached(key, build)

    def _paya(self, grey: np.ndarray, p: _Params) -> np.ndarray:
        circular = p.layout == "bands"
        level0 = grey / 255.0
        # 2x level: pyrDown blur, rows decimated, columns kept (see the module notes)
        level1 = _binomial_blur(level0, circular)[::2]
        even, _ = _paya_kernels(p.paya_wavelength, 0.0)
        half_h, half_w = even.shape[0] // 2, even.shape[1] // 2
        out = []
        for level, img in enumerate((level0, level1)):
            # |even * I + i odd * I| by one complex FFT product per orientation; rows
            # are mirrored by the kernel half-height, so only the padding wraps; columns
            # wrap (bands: exactly circular) or are mirrored (grid).
            pc = 0 if circular else half_w * (1 + level)
            padded = np.pad(img, ((half_h, half_h), (pc, pc)), mode="symmetric")
            bank = self._paya_bank(padded.shape, level, p)
            spectrum = sfft.fft2(padded)
            n_r, n_c = img.shape
            resp = np.empty((bank.shape[0], n_r, n_c))
            for i in range(0, bank.shape[0], 8):
                r = sfft.ifft(spectrum[None] * bank[i : i + 8], axis=-2)[:, half_h : half_h + n_r]
                resp[i : i + 8] = np.abs(sfft.ifft(r, axis=-1)[..., pc : pc + n_c])
            out.append(_pool(resp, p.layout, p.n_blocks, p.n_bands))
        return np.concatenate(out, axis=0)


def _dilate_columns(kernel: np.ndarray) -> np.ndarray:
    """Insert a zero column between kernel columns (filtering at half column pitch)."""
    out = np.zeros((kernel.shape[0], 2 * kernel.shape[1] - 1), dtype=kernel.dtype)
    out[:, ::2] = kernel
    return out


class PanoramicGist(Gist):
    """:class:`Gist` preset for panoramas: LMgist averaged over horizontal bands.

    Same parameters as :class:`Gist` with ``layout="bands"`` by default (paper A's
    rotation-invariant gist). ``name`` is ``"gist_panoramic"``.
    """

    name = "gist_panoramic"

    def __init__(
        self,
        *,
        orientations_per_scale=(8, 8, 8, 8),
        n_blocks: int = 4,
        image_size: int | None = 128,
        fc_prefilter: float = 4.0,
        boundary: int = 32,
        layout: str = "bands",
        n_bands: int = 4,
        variant: str = "lmgist",
        paya_orientations: int = 8,
        paya_wavelength: float = 8.0,
        homomorphic: bool = False,
    ):
        super().__init__(
            orientations_per_scale=orientations_per_scale, n_blocks=n_blocks,
            image_size=image_size, fc_prefilter=fc_prefilter, boundary=boundary,
            layout=layout, n_bands=n_bands, variant=variant,
            paya_orientations=paya_orientations, paya_wavelength=paya_wavelength,
            homomorphic=homomorphic,
        )


class PayaGist(Gist):
    """:class:`Gist` preset: the Payá-style spatial Gabor gist over horizontal bands.

    Same parameters as :class:`Gist` with ``variant="paya"`` and ``layout="bands"`` by
    default (``2 * m3 * k3`` values, rotation invariant). ``name`` is ``"gist_paya"``.
    """

    name = "gist_paya"

    def __init__(
        self,
        *,
        orientations_per_scale=(8, 8, 8, 8),
        n_blocks: int = 4,
        image_size: int | None = 128,
        fc_prefilter: float = 4.0,
        boundary: int = 32,
        layout: str = "bands",
        n_bands: int = 4,
        variant: str = "paya",
        paya_orientations: int = 8,
        paya_wavelength: float = 8.0,
        homomorphic: bool = False,
    ):
        super().__init__(
            orientations_per_scale=orientations_per_scale, n_blocks=n_blocks,
            image_size=image_size, fc_prefilter=fc_prefilter, boundary=boundary,
            layout=layout, n_bands=n_bands, variant=variant,
            paya_orientations=paya_orientations, paya_wavelength=paya_wavelength,
            homomorphic=homomorphic,
        )


def gist(
    image,
    *,
    orientations_per_scale=(8, 8, 8, 8),
    n_blocks: int = 4,
    image_size: int | None = 128,
    fc_prefilter: float = 4.0,
    boundary: int = 32,
    layout: str = "grid",
    n_bands: int = 4,
    variant: str = "lmgist",
    paya_orientations: int = 8,
    paya_wavelength: float = 8.0,
    homomorphic: bool = False,
) -> np.ndarray:
    """Functional twin of :class:`Gist`.

    Parameters
    ----------
    image : array-like, shape (H, W) or (H, W, 3)
    orientations_per_scale, n_blocks, image_size, fc_prefilter, boundary, layout,
    n_bands, variant, paya_orientations, paya_wavelength, homomorphic
        See :class:`Gist`.

    Returns
    -------
    ndarray of float64, shape (D,)
    """
    return Gist(
        orientations_per_scale=orientations_per_scale, n_blocks=n_blocks,
        image_size=image_size, fc_prefilter=fc_prefilter, boundary=boundary,
        layout=layout, n_bands=n_bands, variant=variant,
        paya_orientations=paya_orientations, paya_wavelength=paya_wavelength,
        homomorphic=homomorphic,
    ).compute(image)
