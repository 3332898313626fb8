"""Local features (keypoints + descriptors) from OpenCV's SIFT and ORB.

Extractors follow the scikit-learn convention: ``__init__`` only stores parameters,
which are validated when :meth:`extract` runs.

Keypoints come from the detector (``keypoints="detect"``), from a regular dense grid
(``"grid"``: small images such as 64 x 32 frames give the detector almost nothing, a grid
still gives every image words) or from the detector with a fallback to the grid when it
finds fewer than ``min_keypoints`` (``"auto"``). Grid keypoints are described with the
same SIFT / ORB descriptor (OpenCV ``compute``), upright (angle 0). The OpenCV detector is created per call
(it costs well under a microsecond), so extractors hold no OpenCV object, pickle
cleanly (Dask, multiprocessing) and are safe to share between threads.
"""
from __future__ import annotations

import logging
import operator
import threading
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .exceptions import FabplaceError
from .images import to_grey
from .params import ParamsMixin
from .validation import check_choice, check_float, check_int

logger = logging.getLogger(__name__)

# OpenCV detectors already built, per thread (an OpenCV Feature2D is not documented as safe to
# share between threads), keyed by extractor class and parameters: building one per image
# cost 0.3-0.5 ms of a 7 ms ORB extraction (tests/test_features.py checks the answers agree)
_DETECTORS = threading.local()
_MAX_DETECTORS_PER_THREAD = 8
_SIZE = operator.attrgetter("size")
_ANGLE = operator.attrgetter("angle")

#: Where keypoints come from: the detector, a dense grid, or the grid when detection fails.
KEYPOINT_MODES = ("detect", "grid", "auto")
#: ``"auto"`` falls back to the grid below this many detected keypoints.
DEFAULT_MIN_KEYPOINTS = 50

__all__ = [
    "Features",
    "OpenCVExtractor",
    "SiftExtractor",
    "OrbExtractor",
    "EXTRACTORS",
    "KEYPOINT_MODES",
    "DEFAULT_MIN_KEYPOINTS",
    "grid_step",
    "grid_keypoints",
    "make_extractor",
    "extractor_from_params",
]


@dataclass(frozen=True, eq=False)
class Features:
    """Keypoints and descriptors of one image.

    Parameters
    ----------
    keypoints : ndarray of float32, shape (N, 4)
        Columns ``x, y, size, angle`` (pixels, pixels, pixels, degrees; OpenCV's
        ``KeyPoint.pt``, ``.size`` and ``.angle``).
    descriptors : ndarray, shape (N, D)
        ``float32`` for real-valued descriptors (SIFT, D = 128) or ``uint8`` packed bits
        for binary ones (ORB, D = 32 bytes = 256 bits).
    binary : bool
        True for packed binary descriptors (compared with the Hamming distance).
    grid : bool, default False
        True when the keypoints are the dense grid (:func:`grid_keypoints`) rather than
        detected ones; reported by the evaluation (how many images fell back to the grid).
        Provenance only: equality compares keypoints and descriptors, not this flag.

    Notes
    -----
    Inputs are converted to C-contiguous float32 keypoints and float32 / uint8
    descriptors; shapes are checked. ``N`` may be 0.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    binary: bool = False
    grid: bool = False

    def __post_init__(self) -> None:
        kp = np.ascontiguousarray(self.keypoints, dtype=np.float32)
        if kp.ndim != 2 or kp.shape[1] != 4:
            raise ValueError(
                f"keypoints must have shape (N, 4) (x, y, size, angle); got {kp.shape}"
            )
        desc = np.asarray(self.descriptors)
        if desc.ndim != 2:
            raise ValueError(f"descriptors must have shape (N, D); got {desc.shape}")
        if desc.shape[0] != kp.shape[0]:
            raise ValueError(
                f"{kp.shape[0]} keypoints but {desc.shape[0]} descriptors; they must match"
            )
        binary = bool(self.binary)
        if binary:
            if desc.dtype != np.uint8:
                raise TypeError(
                    f"binary descriptors must be uint8 packed bits; got dtype {desc.dtype}"
                )
            desc = np.ascontiguousarray(desc)
        else:
            if desc.dtype.kind not in "fiu" or desc.dtype == np.bool_:
                raise TypeError(
                    "real-valued descriptors must be numeric (stored as float32); "
                    f"got dtype {desc.dtype}"
                )
            desc = np.ascontiguousarray(desc, dtype=np.float32)
        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "descriptors", desc)
        object.__setattr__(self, "binary", binary)
        object.__setattr__(self, "grid", bool(self.grid))

    @property
    def n(self) -> int:
        """Number of keypoints ``N``."""
        return int(self.keypoints.shape[0])

    @property
    def descriptor_size(self) -> int:
        """Descriptor length ``D`` (bytes for binary descriptors)."""
        return int(self.descriptors.shape[1])

    @classmethod
    def empty(cls, descriptor_size: int, binary: bool) -> "Features":
        """Features of an image without keypoints.

        Parameters
        ----------
        descriptor_size : int
            ``D``; the descriptor array has shape ``(0, D)``.
        binary : bool
            ``uint8`` descriptors if True, else ``float32``.

        Returns
        -------
        Features
            With ``n == 0``.
        """
        dtype = np.uint8 if binary else np.float32
        return cls(
            np.zeros((0, 4), np.float32), np.zeros((0, int(descriptor_size)), dtype), bool(binary)
        )

    def __eq__(self, other) -> bool:
        # Content equality (the generated __eq__ would compare arrays element-wise).
        if not isinstance(other, Features):
            return NotImplemented
        return (
            self.binary == other.binary
            and self.descriptors.dtype == other.descriptors.dtype
            and np.array_equal(self.keypoints, other.keypoints)
            and np.array_equal(self.descriptors, other.descriptors)
        )

    __hash__ = None  # mutable array contents: not hashable

    def __repr__(self) -> str:
        kind = "binary" if self.binary else "float"
        grid = ", grid" if self.grid else ""
        return f"Features(n={self.n}, descriptor_size={self.descriptor_size}, {kind}{grid})"


def grid_step(shape) -> int:
    """Spacing (pixels) of the dense grid of an image: ``max(4, shorter side // 8)``.

    Eight rows across the shorter side keep a 64 x 32 frame at 16 x 8 = 128 keypoints and
    a 640 x 480 one at 13 x 10; below 4 pixels neighbouring patches would share almost
    all their pixels.

    Parameters
    ----------
    shape : tuple
        ``(H, W, ...)`` of the image.

    Returns
    -------
    int
    """
    h, w = int(shape[0]), int(shape[1])
    if h < 1 or w < 1:
        raise ValueError(f"image must have at least one pixel; got shape {tuple(shape)}")
    return max(4, min(h, w) // 8)


def grid_keypoints(shape) -> np.ndarray:
    """The dense grid of an image: keypoints at the centres of ``step x step`` cells.

    With ``s = grid_step(shape)``, ``n = W // s`` columns and ``m = H // s`` rows, centres
    are ``x = (W - n s) / 2 + s/2 + i s`` (``i = 0 .. n - 1``) and likewise for ``y``, row
    by row: the cells are centred, so the pixels left over are split between both edges
    and every pixel is within ``s`` of a centre. Each keypoint has size ``2 s`` (its patch
    reaches the neighbouring centres) and angle 0 (upright descriptors: a grid has no
    orientation). A side shorter than one cell gets one centre at its middle.

    Parameters
    ----------
    shape : tuple
        ``(H, W, ...)`` of the image.

    Returns
    -------
    ndarray of float32, shape (N, 4)
        Columns ``x, y, size, angle`` as in :class:`Features`, ``N = (H // s) (W // s)``
        (at least 1).
    """
    h, w = int(shape[0]), int(shape[1])
    step = grid_step((h, w))
    xs = _centres(w, step)
    ys = _centres(h, step)
    gx, gy = np.meshgrid(xs, ys)
    out = np.zeros((gx.size, 4), np.float32)
    out[:, 0] = gx.ravel()
    out[:, 1] = gy.ravel()
    out[:, 2] = 2 * step
    return out


def _centres(length: int, step: int) -> np.ndarray:
    n = length // step
    if n == 0:
        return np.array([length / 2])
    return (length - n * step) / 2 + step / 2 + step * np.arange(n)


def _keypoints_to_array(keypoints) -> np.ndarray:
    n = len(keypoints)
    out = np.empty((n, 4), dtype=np.float32)
    if n == 0:
        return out
    # OpenCV converts the positions in C++ (a 1000-keypoint frame: 0.2 ms instead of 0.7 ms
    # for a tuple per keypoint); size and angle are read one attribute at a time, through
    # C-level getters (map + attrgetter: 0.15 ms against 0.18 for generator expressions)
    out[:, :2] = np.asarray(cv2.KeyPoint_convert(keypoints), dtype=np.float32).reshape(n, 2)
    out[:, 2] = np.fromiter(map(_SIZE, keypoints), dtype=np.float32, count=n)
    out[:, 3] = np.fromiter(map(_ANGLE, keypoints), dtype=np.float32, count=n)
    return out


class OpenCVExtractor(ParamsMixin):
    """Common machinery of the OpenCV keypoint extractors.

    Subclasses set the class attributes below and ``_create()`` (the OpenCV detector,
    built from validated parameters). Parameters (``get_params`` / ``set_params``,
    ``repr``, equality) come from :class:`fabplace.params.ParamsMixin`.

    Attributes
    ----------
    name : str
        Registry name (a key of :data:`EXTRACTORS`).
    binary : bool
        True for packed binary descriptors (compared with the Hamming distance).
    descriptor_size : int
        ``D``: floats per descriptor, or bytes for binary ones.
    descriptor_dtype : type
        ``numpy.float32`` or ``numpy.uint8``.
    grid_on_upsample : bool
        Whether grid keypoints are described on the ``min_side`` upsample (ORB: its
        31-pixel patch needs the room) or at the original resolution (SIFT: its window
        grows with the keypoint size, and an upsample adds no information to describe).
    """

    name: str = ""
    binary: bool = False
    descriptor_size: int = 0
    descriptor_dtype: type = np.float32
    grid_on_upsample: bool = True

    def upsample_factor(self, shape) -> int:
        """Integer factor applied before detection: ceil(min_side / shorter side), or 1."""
        min_side = check_int("min_side", self.min_side, 0)
        short = min(int(shape[0]), int(shape[1]))
        if min_side == 0 or short >= min_side:
            return 1
        return int(np.ceil(min_side / short))

    def _create(self):  # pragma: no cover - overridden
        raise NotImplementedError

    def _detector(self):
        """This thread's OpenCV detector for the current parameters (built, and so
        validated, by :meth:`_create` the first time)."""
        # the raw values (get_params would convert each to JSON on every image)
        key = (type(self), repr([getattr(self, p) for p in self._param_names()]))
        cache = getattr(_DETECTORS, "by_key", None)
        if cache is None:
            cache = _DETECTORS.by_key = {}
        detector = cache.get(key)
        if detector is None:
            detector = self._create()
            if len(cache) >= _MAX_DETECTORS_PER_THREAD:
                cache.clear()
            cache[key] = detector
        return detector

    def keypoint_mode(self) -> str:
        """The validated ``keypoints`` parameter (one of :data:`KEYPOINT_MODES`)."""
        return check_choice("keypoints", self.keypoints, KEYPOINT_MODES)

    def _min_keypoints(self) -> int:
        return check_int("min_keypoints", self.min_keypoints, 0)

    def extract(self, image) -> Features:
        """Find keypoints (detected, grid or auto) and compute their descriptors.

        Parameters
        ----------
        image : array-like, shape (H, W) or (H, W, 3)
            Any image :func:`fabplace.images.as_image` accepts; colour (RGB) is
            converted to grey first, so colour and grey inputs give the same result.

        Returns
        -------
        Features
            ``keypoints`` (N, 4) float32 and ``descriptors`` (N, descriptor_size) of
            ``descriptor_dtype``; ``grid`` says whether they are the dense grid. A
            textureless image gives ``N == 0`` in ``"detect"`` mode (never an error).

        Notes
        -----
        ``"auto"`` uses the detected keypoints when there are at least ``min_keypoints``
        of them, else the grid (detection is then wasted work, about one extraction).
        ORB drops grid keypoints whose patch crosses the image border, so ORB grids are
        smaller than :func:`grid_keypoints` near the edges.
        """
        mode = self.keypoint_mode()
        threshold = self._min_keypoints()
        original = to_grey(image)
        detector = self._detector()
        shape = original.shape
        up = self.upsample_factor(shape)
        # small images give too few keypoints (corridor 160x120: ~80 SIFT); detect on an
        # integer upsample and report keypoints in original pixels
        grey = original
        if up > 1 and (mode != "grid" or self.grid_on_upsample):
            grey = cv2.resize(original, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
        keypoints = descriptors = None
        if mode != "grid":
            keypoints, descriptors = detector.detectAndCompute(grey, None)
            n_found = 0 if descriptors is None else len(keypoints)
            if mode == "auto" and n_found < threshold:
                logger.debug("%s: %d keypoints < %d, using the grid", self.name, n_found, threshold)
                keypoints = descriptors = None
        grid = keypoints is None
        factor = up
        if grid:
            if not self.grid_on_upsample:
                grey, factor = original, 1
            keypoints, descriptors = self._compute_grid(detector, grey, shape, factor)
        if descriptors is None or len(keypoints) == 0:
            logger.debug(
                "%s: no keypoints in a %dx%d image", self.name, shape[1], shape[0]
            )
            return Features(np.zeros((0, 4), np.float32),
                            np.zeros((0, self.descriptor_size), self.descriptor_dtype),
                            self.binary, grid)
        kp = _keypoints_to_array(keypoints)
        if factor > 1:
            kp[:, :3] /= factor  # x, y, size back in original pixels
        desc = np.ascontiguousarray(descriptors, dtype=self.descriptor_dtype)
        return Features(kp, desc, self.binary, grid)

    def _compute_grid(self, detector, grey, shape, factor):
        """OpenCV keypoints and descriptors of the grid of ``shape``, on the (upsampled) ``grey``."""
        grid = grid_keypoints(shape)
        grid[:, :3] *= factor  # the grid is laid out in original pixels
        # octave 0: describe on the base level of the pyramid (the grid sizes are its scale)
        keypoints = [cv2.KeyPoint(float(x), float(y), float(s), float(a), 0.0, 0)
                     for x, y, s, a in grid]
        return detector.compute(grey, keypoints)


class SiftExtractor(OpenCVExtractor):
    """SIFT keypoints with 128-D float32 descriptors (OpenCV ``cv2.SIFT``).

    Parameters
    ----------
    n_features : int, default 0
        Keep the best ``n_features`` keypoints by response; 0 keeps all.
    n_octave_layers : int, default 3
        Layers per octave of the difference-of-Gaussians pyramid.
    contrast_threshold : float, default 0.04
        Rejects weak extrema; larger gives fewer keypoints.
    edge_threshold : float, default 10.0
        Rejects edge-like extrema; larger gives more keypoints.
    sigma : float, default 1.6
        Gaussian blur of the base image.
    min_side : int, default 160
        Images whose shorter side is below this are upsampled (cubic, by the integer
        factor ceil(min_side / shorter side)) before detection; keypoints are reported in
        original pixels. 0 turns it off.
    keypoints : {"detect", "grid", "auto"}, default "detect"
        Where keypoints come from: the detector, the dense grid of :func:`grid_keypoints`
        (same descriptor, upright), or the detector with the grid as fallback when it
        finds fewer than ``min_keypoints``. Encoders saved before this parameter existed
        load as ``"detect"``.
    min_keypoints : int, default 50
        ``"auto"`` threshold (ignored by the other modes).

    Notes
    -----
    Class attributes (see :class:`OpenCVExtractor`): ``name = "sift"``, ``binary = False``,
    ``descriptor_size = 128``, ``descriptor_dtype = numpy.float32``.
    """

    name = "sift"
    binary = False
    descriptor_size = 128
    descriptor_dtype = np.float32
    # measured on 64 x 32 frames: 0.49 s per image on the 5x upsample, where every
    # descriptor window spans the whole image at pyramid level 0, against ~0.1 s here
    grid_on_upsample = False

    def __init__(
        self,
        n_features: int = 0,
        *,
        n_octave_layers: int = 3,
        contrast_threshold: float = 0.04,
        edge_threshold: float = 10.0,
        sigma: float = 1.6,
        min_side: int = 160,
        keypoints: str = "detect",
        min_keypoints: int = DEFAULT_MIN_KEYPOINTS,
    ):
        self.min_side = min_side
        self.keypoints = keypoints
        self.min_keypoints = min_keypoints
        self.n_features = n_features
        self.n_octave_layers = n_octave_layers
        self.contrast_threshold = contrast_threshold
        self.edge_threshold = edge_threshold
        self.sigma = sigma

    def _create(self):
        if not hasattr(cv2, "SIFT_create"):
            raise FabplaceError(
                f"this OpenCV ({cv2.__version__}) has no cv2.SIFT_create; SIFT needs "
                "opencv-python(-headless) >= 4.4 (pip install -U opencv-python-headless)"
            )
        return cv2.SIFT_create(
            nfeatures=check_int("n_features", self.n_features, 0),
            nOctaveLayers=check_int("n_octave_layers", self.n_octave_layers, 1),
            contrastThreshold=check_float("contrast_threshold", self.contrast_threshold, 0.0),
            edgeThreshold=check_float("edge_threshold", self.edge_threshold, 0.0, strict_low=True),
            sigma=check_float("sigma", self.sigma, 0.0, strict_low=True),
        )


class OrbExtractor(OpenCVExtractor):
    """ORB keypoints with 256-bit binary descriptors (32 uint8 bytes; OpenCV ``cv2.ORB``).

    Parameters
    ----------
    n_features : int, default 500
        Maximum number of keypoints kept (best Harris score).
    scale_factor : float, default 1.2
        Pyramid decimation ratio, > 1.
    n_levels : int, default 8
        Number of pyramid levels.
    edge_threshold : int, default 31
        Border (pixels) where no keypoints are detected; should be >= ``patch_size``.
    fast_threshold : int, default 20
        FAST corner threshold.
    patch_size : int, default 31
        Size of the patch the descriptor is computed on.
    min_side : int, default 160
        Images whose shorter side is below this are upsampled (cubic, by the integer
        factor ceil(min_side / shorter side)) before detection; keypoints are reported in
        original pixels. 0 turns it off.
    keypoints : {"detect", "grid", "auto"}, default "detect"
        Where keypoints come from: the detector, the dense grid of :func:`grid_keypoints`
        (same descriptor, upright), or the detector with the grid as fallback when it
        finds fewer than ``min_keypoints``. Encoders saved before this parameter existed
        load as ``"detect"``.
    min_keypoints : int, default 50
        ``"auto"`` threshold (ignored by the other modes).

    Notes
    -----
    Class attributes (see :class:`OpenCVExtractor`): ``name = "orb"``, ``binary = True``
    (compare with the Hamming distance), ``descriptor_size = 32`` (bytes),
    ``descriptor_dtype = numpy.uint8``.
    """

    name = "orb"
    binary = True
    descriptor_size = 32
    descriptor_dtype = np.uint8

    def __init__(
        self,
        n_features: int = 500,
        *,
        scale_factor: float = 1.2,
        n_levels: int = 8,
        edge_threshold: int = 31,
        fast_threshold: int = 20,
        patch_size: int = 31,
        min_side: int = 160,
        keypoints: str = "detect",
        min_keypoints: int = DEFAULT_MIN_KEYPOINTS,
    ):
        self.min_side = min_side
        self.keypoints = keypoints
        self.min_keypoints = min_keypoints
        self.n_features = n_features
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self.edge_threshold = edge_threshold
        self.fast_threshold = fast_threshold
        self.patch_size = patch_size

    def _create(self):
        scale = check_float("scale_factor", self.scale_factor, 1.0, strict_low=True)
        return cv2.ORB_create(
            nfeatures=check_int("n_features", self.n_features, 1),
            scaleFactor=scale,
            nlevels=check_int("n_levels", self.n_levels, 1),
            edgeThreshold=check_int("edge_threshold", self.edge_threshold, 0),
            firstLevel=0,
            WTA_K=2,  # 2 keeps descriptors as plain bit strings (Hamming distance)
            scoreType=cv2.ORB_HARRIS_SCORE,
            patchSize=check_int("patch_size", self.patch_size, 2),
            fastThreshold=check_int("fast_threshold", self.fast_threshold, 0),
        )


EXTRACTORS: dict[str, type[OpenCVExtractor]] = {"sift": SiftExtractor, "orb": OrbExtractor}

# Old private name of the base class (kept for callers that patch it, e.g. the tests).
_OpenCVExtractor = OpenCVExtractor


def make_extractor(name: str, **params) -> OpenCVExtractor:
    """Build an extractor by name.

    Parameters
    ----------
    name : {"sift", "orb"}
        Case-insensitive.
    **params
        Constructor parameters of that extractor (see :class:`SiftExtractor`,
        :class:`OrbExtractor`).

    Returns
    -------
    SiftExtractor or OrbExtractor

    Raises
    ------
    ValueError
        Unknown name (the message lists the choices) or unknown parameter.
    """
    key = str(name).strip().lower()
    if key not in EXTRACTORS:
        raise ValueError(f"unknown extractor {name!r}; choose one of {sorted(EXTRACTORS)}")
    cls = EXTRACTORS[key]
    valid = cls._param_names()
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for {key!r}; valid: {valid}")
    return cls(**params)


def extractor_from_params(name: str, params: dict[str, Any] | None = None) -> OpenCVExtractor:
    """Rebuild an extractor from its name and :meth:`get_params` dict (e.g. from a file header)."""
    return make_extractor(name, **dict(params or {}))
