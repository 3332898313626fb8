"""Geometric verification of a loop-closure candidate.

Two images of the same place share many local features whose positions are related by
the epipolar geometry of the two views. :func:`verify_pair` matches descriptors (Lowe's
ratio test), fits a fundamental matrix with RANSAC and accepts the pair when enough
matches are inliers. It never raises on degenerate input (too few features or
matches): such pairs are simply not accepted.
"""
from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

from .features import Features
from .validation import check_int

logger = logging.getLogger(__name__)

__all__ = ["GeometricCheck", "log10_false_alarms", "ratio_matches_hamming", "verify_pair", "verify_candidates"]

_MIN_MATCHES = 8  # the 8-point minimum; RANSAC on fewer matches says nothing


_LN10 = math.log(10.0)

@dataclass(frozen=True)
class GeometricCheck:
    """Outcome of :func:`verify_pair`.

    Attributes
    ----------
    n_matches : int
        Descriptor matches that passed the ratio test.
    n_inliers : int
        Matches consistent with the RANSAC fundamental matrix (0 if none was fitted).
    accepted : bool
        ``n_inliers >= min_inliers`` (and a fundamental matrix could be fitted).
    inlier_ratio : float
        ``n_inliers / n_matches`` (0.0 when there are no matches).
    log10_nfa : float
        log10 of the a-contrario number of false alarms of the fitted geometry
        (:func:`log10_false_alarms`): how many pairs of unrelated images would show this
        many inliers by chance. ``inf`` when no fundamental matrix was fitted.
    """

    n_matches: int
    n_inliers: int
    accepted: bool
    inlier_ratio: float
    log10_nfa: float = float("inf")

    @property
    def evidence(self) -> float:
        """What an accepted geometry says for "same place" against "chance", in nats:
        ``ln(1 / NFA)`` (``-log10_nfa * ln 10``); 0.0 when the check failed or the bound is
        not defined (too few inliers). The ranking score of ``loop_closure.geometric_evidence``."""
        if not self.accepted or not math.isfinite(self.log10_nfa):
            return 0.0
        return -self.log10_nfa * _LN10


def log10_false_alarms(n_matches: int, n_inliers: int, alpha: float) -> float:
    """log10 of the a-contrario number of false alarms of a fundamental matrix.

    The background model (Moisan & Stival 2004, "A probabilistic criterion to detect rigid
    point matches between two images", the ORSA criterion) is that the ``n`` matched points
    of the second image are independent and uniform over the image, whatever the first. A
    point then lies within the inlier distance of its epipolar line with probability at most
    ``alpha = 2 * threshold * diameter / area``. The expected number of 7-point fundamental
    matrices (up to 3 each) that explain ``k`` of ``n`` matches by chance is

        NFA = 3 (n - 7) C(n, k) C(k, 7) alpha^(k - 7)

    A geometry with NFA < 1 is one chance alone would produce less than once: the count of
    inliers needed grows with the number of matches and with ``alpha``, instead of being a
    fixed number chosen for one camera.

    Parameters
    ----------
    n_matches : int
        Ratio-test matches ``n`` (>= 7).
    n_inliers : int
        Inliers ``k`` of the fitted geometry (7 <= k <= n).
    alpha : float
        Probability that a random point is an inlier, in (0, 1].

    Returns
    -------
    float
        ``log10(NFA)``; ``inf`` when ``k < 8`` (the 7 sample points explain nothing) or ``n < 8``.
    """
    n, k = int(n_matches), int(n_inliers)
    if n < _MIN_MATCHES or k < _MIN_MATCHES or k > n:
        return float("inf")
    a = min(max(float(alpha), 1e-300), 1.0)
    ln_comb = (math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)
               + math.lgamma(k + 1) - math.lgamma(8) - math.lgamma(k - 6))
    ln_nfa = math.log(3.0 * (n - 7)) + ln_comb + (k - 7) * math.log(a)
    return ln_nfa / math.log(10.0)


def _inlier_probability(pts: np.ndarray, threshold: float) -> float:
    """``alpha`` of :func:`log10_false_alarms` for points spread like ``pts`` (N, 2).

    The image is taken as the bounding box of the points (the extent the features cover;
    the image size itself is not part of :class:`~fabplace.features.Features`).
    """
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    w, h = max(float(hi[0] - lo[0]), 1.0), max(float(hi[1] - lo[1]), 1.0)
    return min(1.0, 2.0 * threshold * math.hypot(w, h) / (w * h))


def _rejected(n_matches: int) -> GeometricCheck:
    return GeometricCheck(int(n_matches), 0, False, 0.0)


def _check_max_false_alarms(value):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"max_false_alarms must be a number or None; got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"max_false_alarms must be a finite number > 0 (or None: off); got {value!r}")
    return v


def _check_params(ratio, min_inliers, ransac_threshold, confidence, max_iters, random_state):
    def real(name, v):
        # unlike check_float, a NaN or infinite value is a TypeError here (kept for callers)
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not np.isfinite(v):
            raise TypeError(f"{name} must be a finite number; got {v!r}")
        return float(v)

    ratio = real("ratio", ratio)
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio must be in (0, 1]; got {ratio}")
    min_inliers = check_int("min_inliers", min_inliers)  # own range message below
    if min_inliers < 0:
        raise ValueError(f"min_inliers must be >= 0; got {min_inliers}")
    ransac_threshold = real("ransac_threshold", ransac_threshold)
    if ransac_threshold <= 0:
        raise ValueError(f"ransac_threshold must be > 0 (pixels); got {ransac_threshold}")
    confidence = real("confidence", confidence)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1); got {confidence}")
    max_iters = check_int("max_iters", max_iters)
    if max_iters < 1:
        raise ValueError(f"max_iters must be >= 1; got {max_iters}")
    random_state = check_int("random_state", random_state)
    return ratio, min_inliers, ransac_threshold, confidence, max_iters, random_state


def _ratio_matches_opencv(da: np.ndarray, db: np.ndarray, ratio: float, norm: int):
    """Lowe's ratio test on OpenCV's brute-force k=2 matches (``norm``: an OpenCV norm, e.g. NORM_L2).

    Returns (query indices, train indices), int64, in query order.
    """
    knn = cv2.BFMatcher(norm, crossCheck=False).knnMatch(da, db, k=2)
    q_idx, t_idx = [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < ratio * n.distance:
            q_idx.append(m.queryIdx)
            t_idx.append(m.trainIdx)
    return np.asarray(q_idx, dtype=np.int64), np.asarray(t_idx, dtype=np.int64)


def _as_uint64_words(d: np.ndarray) -> np.ndarray:
    """uint8 (n, B) packed bits as uint64 (n, ceil(B / 8)); zero padding keeps distances."""
    d = np.ascontiguousarray(d, dtype=np.uint8)
    n, n_bytes = d.shape
    if n_bytes % 8:
        padded = np.zeros((n, -(-n_bytes // 8) * 8), dtype=np.uint8)
        padded[:, :n_bytes] = d
        d = padded
    return d.view(np.uint64)


def ratio_matches_hamming(da: np.ndarray, db: np.ndarray, ratio: float = 0.8):
    """Lowe's ratio-test matches of binary descriptors, as OpenCV's Hamming k=2 matcher gives.

    Each row of ``da`` is matched to its nearest row of ``db``; the match is kept when its
    distance is below ``ratio`` times the second-smallest distance. It gives the same matches
    as ``cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)`` followed by the ratio test
    (tests/test_orb_speed.py checks this against OpenCV and a numpy reference): with
    ``ratio <= 1`` a kept match has a unique nearest row, so how ties are broken never
    matters. It is several times faster (one numba kernel, no Python ``DMatch`` objects;
    ``benchmarks/bench_orb_frame.py``).

    Parameters
    ----------
    da : ndarray of uint8, shape (n_a, B)
        Query descriptors (packed bits, e.g. ORB's 32 bytes).
    db : ndarray of uint8, shape (n_b, B)
        Train descriptors, same ``B``.
    ratio : float, default 0.8
        In (0, 1].

    Returns
    -------
    query_idx, train_idx : ndarray of int64, shape (n_matches,)
        Matched rows of ``da`` (increasing) and of ``db``. Empty when ``n_b < 2`` (no
        second neighbour to compare with, as OpenCV).

    Raises
    ------
    ValueError
        Not 2-D uint8 arrays with the same number of columns, or ``ratio`` outside (0, 1].
    """
    da, db = np.asarray(da), np.asarray(db)
    if da.ndim != 2 or db.ndim != 2 or da.dtype != np.uint8 or db.dtype != np.uint8:
        raise ValueError(f"binary descriptors must be 2-D uint8 arrays; got {da.dtype} {da.shape} "
                         f"and {db.dtype} {db.shape}")
    if da.shape[1] != db.shape[1]:
        raise ValueError(f"descriptor sizes differ: {da.shape[1]} and {db.shape[1]} bytes")
    if not 0.0 < float(ratio) <= 1.0:
        raise ValueError(f"ratio must be in (0, 1]; got {ratio}")
    empty = np.zeros(0, dtype=np.int64)
    if da.shape[0] == 0 or db.shape[0] < 2:
        return empty, empty.copy()
    from ._kernels import hamming as _hk  # numba only when binary descriptors are matched

    n = da.shape[0]
    best = np.empty(n, dtype=np.int64)
    d1 = np.empty(n, dtype=np.int64)
    d2 = np.empty(n, dtype=np.int64)
    _hk._hamming_two_nearest(_as_uint64_words(da), _as_uint64_words(db), best, d1, d2)
    # OpenCV compares float32 distances with a float64 product; integers below 2**24 are
    # exact in float32, so the same comparison in float64 keeps the same matches
    keep = d1 < float(ratio) * d2
    q_idx = np.flatnonzero(keep).astype(np.int64)
    return q_idx, best[keep]


def verify_pair(
    a: Features,
    b: Features,
    *,
    ratio: float = 0.8,
    min_inliers: int = 20,
    ransac_threshold: float = 3.0,
    confidence: float = 0.99,
    max_iters: int = 2000,
    random_state: int = 0,
    max_false_alarms: float | None = None,
) -> GeometricCheck:
    """Check whether two images' features are consistent with one epipolar geometry.

    Parameters
    ----------
    a, b : Features
        Features of the two images; both binary (Hamming) or both real-valued (L2),
        with the same descriptor size.
    ratio : float, default 0.8
        Lowe's ratio test: keep a match when its distance is below ``ratio`` times the
        distance of the second-best candidate in ``b``.
    min_inliers : int, default 20
        Inliers needed to accept.
    ransac_threshold : float, default 3.0
        Maximum distance (pixels) from a point to its epipolar line for an inlier.
    confidence : float, default 0.99
        RANSAC confidence.
    max_iters : int, default 2000
        RANSAC iteration cap.
    random_state : int, default 0
        Seed of OpenCV's RNG (``cv2.setRNGSeed``), set before RANSAC so the result is
        reproducible. This re-seeds OpenCV's (thread-local) global RNG.
    max_false_alarms : float, optional
        Also require the a-contrario number of false alarms of the fitted geometry
        (:func:`log10_false_alarms`) to be at most this (1 is the customary bound). ``None``
        (default): the inlier count alone decides.

    Returns
    -------
    GeometricCheck
        Fewer than 2 features on either side, or fewer ratio-test matches than 8 or than
        ``min_inliers``, give ``accepted=False`` with ``n_inliers == 0`` and no RANSAC run
        (no exception): the pair could not pass whatever geometry RANSAC found.

    Raises
    ------
    TypeError
        ``a`` or ``b`` is not a :class:`~fabplace.features.Features`, or bad parameter types.
    ValueError
        Binary vs real-valued descriptors, different descriptor sizes, or bad parameters.
    """
    if not isinstance(a, Features) or not isinstance(b, Features):
        raise TypeError(
            f"verify_pair needs two Features; got {type(a).__name__} and {type(b).__name__}"
        )
    ratio, min_inliers, ransac_threshold, confidence, max_iters, random_state = _check_params(
        ratio, min_inliers, ransac_threshold, confidence, max_iters, random_state
    )
    max_false_alarms = _check_max_false_alarms(max_false_alarms)
    if a.binary != b.binary:
        raise ValueError(
            "cannot match binary descriptors against real-valued ones "
            f"(a.binary={a.binary}, b.binary={b.binary}); extract both with the same extractor"
        )
    if a.n and b.n and a.descriptor_size != b.descriptor_size:
        raise ValueError(
            f"descriptor sizes differ: a has {a.descriptor_size} columns, b has {b.descriptor_size}"
        )
    if a.n < 2 or b.n < 2:
        return _rejected(0)

    if a.binary:
        q_idx, t_idx = ratio_matches_hamming(a.descriptors, b.descriptors, ratio)
    else:
        q_idx, t_idx = _ratio_matches_opencv(a.descriptors, b.descriptors, ratio, cv2.NORM_L2)
    n_matches = int(q_idx.size)
    if n_matches < max(_MIN_MATCHES, min_inliers):
        # RANSAC cannot find more inliers than there are matches, so such a pair fails
        # whatever it fits; skipping it is most of verification's time saved (lip6, ORB
        # bundle: these low-inlier-ratio pairs run to max_iters, 0.5 of 1.2 s of RANSAC)
        return _rejected(n_matches)

    pts_a = np.ascontiguousarray(a.keypoints[q_idx, :2], dtype=np.float32)
    pts_b = np.ascontiguousarray(b.keypoints[t_idx, :2], dtype=np.float32)
    cv2.setRNGSeed(random_state)
    try:
        F, mask = cv2.findFundamentalMat(
            pts_a, pts_b, cv2.FM_RANSAC, ransac_threshold, confidence, max_iters
        )
    except cv2.error as exc:  # degenerate configurations can make OpenCV give up
        logger.debug("findFundamentalMat failed on %d matches: %s", n_matches, exc)
        return _rejected(n_matches)
    if F is None or mask is None:
        return _rejected(n_matches)
    n_inliers = int(np.count_nonzero(mask))
    log10_nfa = log10_false_alarms(n_matches, n_inliers, _inlier_probability(b.keypoints[:, :2], ransac_threshold))
    accepted = n_inliers >= min_inliers
    if max_false_alarms is not None:
        accepted = accepted and log10_nfa <= math.log10(max_false_alarms)
    return GeometricCheck(
        n_matches=n_matches,
        n_inliers=n_inliers,
        accepted=bool(accepted),
        inlier_ratio=float(n_inliers) / n_matches,
        log10_nfa=float(log10_nfa),
    )


def verify_candidates(
    features: Features,
    candidates,
    reference_features,
    **verify_kwargs,
) -> tuple[int, GeometricCheck | None]:
    """Verify candidate places in turn; the first that passes is the loop closure.

    The one candidate-verification rule of fabplace, shared by the online detector
    (:class:`~fabplace.loop_closure.LoopClosureDetector`) and the offline traverse protocol
    (:mod:`fabplace.evaluation`), so offline figures predict online ones.

    Parameters
    ----------
    features : Features
        The query's local features.
    candidates : sequence of int
        Places to try, most probable first (e.g. the ``verify_top_k`` best).
    reference_features : callable
        ``reference_features(place) -> Features`` of a candidate place (e.g.
        ``VerificationStore.get`` or ``list.__getitem__``).
    **verify_kwargs
        Passed to :func:`verify_pair` (``ratio``, ``min_inliers``, ``random_state``, ...).

    Returns
    -------
    place : int
        The first candidate that passed, or -1 when none did (or there were none).
    check : GeometricCheck or None
        The passing candidate's check; when none passed, the check of the first (most
        probable) candidate, so a caller can still report its inliers; None without
        candidates.
    """
    first = None
    for cand in candidates:
        check = verify_pair(features, reference_features(int(cand)), **verify_kwargs)
        if check.accepted:
            return int(cand), check
        if first is None:
            first = check
    return -1, first
