"""Geometric verification of a loop-closure candidate.

Two images of the same place share many local features whose positions are related by
the epipolar geometry of the two views. :func:`verify_pair` matches descriptors (Lowe's
ratio test), fits a fundamental matrix with RANSAC and accepts the pair when enough
matches are inliers. It never raises on degenerate input (too few features or
matches): such pairs are simply not accepted.
"""
from __future__ import annotations

import logging
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

from .features import Features
from .validation import check_int

logger = logging.getLogger(__name__)

__all__ = ["GeometricCheck", "verify_pair", "verify_candidates"]

_MIN_MATCHES = 8  # the 8-point minimum; RANSAC on fewer matches says nothing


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
    """

    n_matches: int
    n_inliers: int
    accepted: bool
    inlier_ratio: float


def _rejected(n_matches: int) -> GeometricCheck:
    return GeometricCheck(int(n_matches), 0, False, 0.0)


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

    Returns
    -------
    GeometricCheck
        Fewer than 2 features on either side, or fewer than 8 ratio-test matches,
        give ``accepted=False`` with ``n_inliers == 0`` (no exception).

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

    norm = cv2.NORM_HAMMING if a.binary else cv2.NORM_L2
    matcher = cv2.BFMatcher(norm, crossCheck=False)
    knn = matcher.knnMatch(a.descriptors, b.descriptors, k=2)
    q_idx, t_idx = [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        m, n = pair
        if m.distance < ratio * n.distance:
            q_idx.append(m.queryIdx)
            t_idx.append(m.trainIdx)
    n_matches = len(q_idx)
    if n_matches < _MIN_MATCHES:
        return _rejected(n_matches)

    pts_a = np.ascontiguousarray(a.keypoints[np.asarray(q_idx), :2], dtype=np.float32)
    pts_b = np.ascontiguousarray(b.keypoints[np.asarray(t_idx), :2], dtype=np.float32)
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
    return GeometricCheck(
        n_matches=n_matches,
        n_inliers=n_inliers,
        accepted=bool(n_inliers >= min_inliers),
        inlier_ratio=float(n_inliers) / n_matches,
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
