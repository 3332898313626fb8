"""Sequence matching: score a query by the best-aligned run of its last L frames.

Route data comes in order, so a place is better recognised by the run of frames that led
to it than by one frame (SeqSLAM: Milford & Wyeth, ICRA 2012; ALGORITHMS.md section 18).
Any per-frame scorer works: FAB-MAP log-likelihoods, a descriptor similarity, or both
fused (:func:`fabplace.fusion.fuse_descriptor_similarity`).

The computation, for query i and map place j:

1. *Contrast normalisation* (:func:`contrast_normalize`): every row of the per-frame score
   matrix is z-scored over the places it was compared with, so that frames which look like
   everything (a tunnel, a blank wall) stop dominating, and every frame has the same say.
   By default this whole-row z-score is blended with SeqSLAM's local one (over +-10
   places), which also removes slow drifts of similarity along the map (README:
   nordland summer -> winter 0.612 -> 0.814 at L = 20, corridor 0.865 -> 0.910).
2. *Causal alignment* (:func:`sequence_scores`): ``Seq(i, j) = max_v (1/K) sum_k Z(i - k,
   round(j - v k))`` for k = 0..K-1, K = min(L, i + 1), over the velocities v (map frames per
   query frame). Only rows <= i are read, so the offline figures are what an online run
   would see. Terms off the map, or places that did not exist yet when frame i - k was
   seen, count 0 (the row mean) instead of being dropped: dropping them would let a place
   near the start of the map win on a shorter, noisier path.
3. *Posterior* (:func:`sequence_log_likelihood`, :class:`SequenceMatcher`): the same sums,
   taken back to log-likelihood units with the rows' spread, against a new-place term
   built the same way (the new place's own normalised score summed over the same K
   frames), then divided by a temperature (consecutive frames are not independent, so the
   sum over K frames would be too confident). The 0.98 acceptance rule and the ranking by
   log-odds keep their meaning.

Relation to FAB-MAP's motion model: the motion prior is a one-step Markov transition of
the posterior (mass moves to the neighbouring place); the alignment is a fixed-length
path of evidence. The prior still applies on top (:class:`fabplace.loop_closure.
LoopClosureDetector` multiplies it in), but with a sequence on, the alignment already
carries the motion assumption, and the two together measured no better (README).
"""
from __future__ import annotations

from collections import deque

import numpy as np

from . import choices
from ._kernels.sequence import _align_all, _align_row

__all__ = [
    "default_velocities", "contrast_normalize", "sequence_scores", "sequence_log_likelihood",
    "SequenceMatcher", "route_continuity", "ROUTE_CONTINUITY_MIN", "CONTRAST_MODES", "DEFAULT_CONTRAST_WINDOW",
]

#: Below this :func:`route_continuity` a run is not treated as a route (evaluate warns when
#: sequence matching is asked for). Measured on the thumbnails of the shared data: lip6 0.65,
#: corridor 0.98, nordland (every 10th frame) 0.43; the same frames shuffled 0.01-0.06.
ROUTE_CONTINUITY_MIN = 0.2

#: How the contrast window is used (:func:`contrast_normalize`).
CONTRAST_MODES = choices.CONTRAST_MODES

#: R of the contrast window, in places: SeqSLAM's published value (Milford & Wyeth 2012).
DEFAULT_CONTRAST_WINDOW = 10

#: Relative speeds tried by default: map frames per query frame, 0.8 to 1.25 in 7 steps.
DEFAULT_VELOCITIES = (0.8, 0.875, 0.95, 1.0, 1.075, 1.15, 1.25)


def default_velocities(*, reverse: bool = False) -> np.ndarray:
    """The default velocity set; ``reverse=True`` adds the negated speeds (reversed traverses)."""
    v = np.asarray(DEFAULT_VELOCITIES, dtype=np.float64)
    return np.concatenate([v, -v]) if reverse else v


def _check_length(length) -> int:
    if isinstance(length, (bool, np.bool_)) or not isinstance(length, (int, np.integer)):
        raise TypeError(f"sequence length must be an integer; got {length!r}")
    if length < 1:
        raise ValueError(f"sequence length must be >= 1; got {length}")
    return int(length)


def _check_velocities(velocities) -> np.ndarray:
    v = np.ascontiguousarray(velocities if velocities is not None else DEFAULT_VELOCITIES, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"velocities must be a non-empty 1-D list of speeds; got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("velocities must be finite")
    return v


def contrast_normalize(scores, *, window: int | None = None, mode: str = "local") -> np.ndarray:
    """Z-score each row of a score matrix over its finite entries.

    Parameters
    ----------
    scores : array-like of float, shape (n_query, n_map)
        Higher = more similar. ``-inf`` or NaN marks a place the query was not compared
        with; it becomes 0 (the row mean) in the output.
    window : int, optional
        R, in places. None: the whole row only.
    mode : {"local", "blend"}, default "local"
        How the window is used. ``"local"``: SeqSLAM's local contrast normalisation, each
        entry z-scored over the places within R of it. ``"blend"``: the sum of the
        whole-row and the local z-scores, z-scored over the row again. Local
        normalisation alone removes a slow drift of similarity along the map (a stretch
        of snowy forest that resembles every winter query) but also flattens a true peak
        among look-alike neighbours (a corridor); the blend keeps both cues, and its unit
        spread keeps the sequence posterior's scale (the new-place term is a row z-score).

    Returns
    -------
    ndarray of float64, shape (n_query, n_map)
        Rows with fewer than two finite entries, or no spread, are all 0.
    """
    if mode not in CONTRAST_MODES:
        raise ValueError(f"mode must be one of {CONTRAST_MODES}; got {mode!r}")
    if mode == "blend" and window is not None:
        return _blend(scores, window)[0]
    return _zscore(scores, window)


def _blend(scores, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The blended z-score and the affine map it applied to (row z + local z).

    Returns
    -------
    Z : ndarray of shape (n_query, n_map)
    mean, sd : ndarray of shape (n_query,)
        Per row, the blend is ``(row z + local z - mean) / sd`` (sd 0: an all-zero row).
    """
    S = np.asarray(scores, dtype=np.float64)
    ok = np.isfinite(S)
    both = np.where(ok, _zscore(S, None) + _zscore(S, window), np.nan)
    Z = _zscore(both, None)
    n = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.nansum(both, axis=1) / np.maximum(n, 1), 0.0)
        sd = np.sqrt(np.where(n > 0, np.nansum((both - mean[:, None]) ** 2, axis=1) / np.maximum(n, 1), 0.0))
    sd = np.where(np.any(Z != 0.0, axis=1), sd, 0.0)
    return Z, mean, sd


def _zscore(scores, window: int | None) -> np.ndarray:
    """Whole-row (``window=None``) or local z-score; see :func:`contrast_normalize`."""
    S = np.asarray(scores, dtype=np.float64)
    if S.ndim != 2:
        raise ValueError(f"scores must be 2-D (n_query, n_map), got shape {S.shape}")
    if np.any(S == np.inf):
        raise ValueError("scores contain +inf")
    ok = np.isfinite(S)
    X = np.where(ok, S, 0.0)
    n = ok.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = X.sum(axis=1, keepdims=True) / n
    if window is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            var = (np.where(ok, (X - mu) ** 2, 0.0)).sum(axis=1, keepdims=True) / n
        level = mu
    else:
        if isinstance(window, bool) or int(window) != window or window < 1:
            raise ValueError(f"window must be a positive integer; got {window!r}")
        from scipy.ndimage import uniform_filter1d

        size = 2 * int(window) + 1
        # centre on the row mean first: the windowed variance E[x^2] - E[x]^2 cancels badly
        # when the scores sit far from 0 (log-likelihoods are ~ -1e3)
        X = np.where(ok, X - np.where(n > 0, mu, 0.0), 0.0)
        # uniform_filter1d returns window *means* (sum / size): cnt is the fraction of
        # finite entries, so the count of entries is cnt * size
        cnt = uniform_filter1d(ok.astype(np.float64), size, axis=1, mode="constant")
        s1 = uniform_filter1d(X, size, axis=1, mode="constant")
        s2 = uniform_filter1d(X * X, size, axis=1, mode="constant")
        n = np.rint(cnt * size)
        with np.errstate(invalid="ignore", divide="ignore"):
            level = mu + s1 / cnt  # the local mean in the input's units (flatness test)
            mu = s1 / cnt          # the local mean of the centred X
            var = s2 / cnt - mu * mu
    sd = np.sqrt(np.maximum(var, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        Z = (X - mu) / sd
    good = ok & (n >= 2) & (sd > 1e-12 * (1.0 + np.abs(level)))
    return np.where(good, Z, 0.0)


def sequence_scores(normalized, length: int, velocities=None) -> tuple[np.ndarray, np.ndarray]:
    """Causal sequence score of every (query, place) pair.

    Parameters
    ----------
    normalized : array-like of float, shape (n_query, n_map)
        Contrast-normalised per-frame scores (:func:`contrast_normalize`), rows in
        capture order; 0 = no evidence.
    length : int
        L, the number of frames in a sequence (1 = single-frame scores back).
    velocities : array-like of float, optional
        Map frames per query frame (default :data:`DEFAULT_VELOCITIES`); negative values
        follow the map backwards. ``round`` is round-half-up.

    Returns
    -------
    score : ndarray of float64, shape (n_query, n_map)
        ``Seq(i, j)``; row i depends on rows ``i - L + 1 .. i`` only.
    velocity : ndarray of float64, shape (n_query, n_map)
        The velocity of the best path (the first in ``velocities`` order on ties).
    """
    Z = np.ascontiguousarray(normalized, dtype=np.float64)
    if Z.ndim != 2:
        raise ValueError(f"normalized must be 2-D (n_query, n_map), got shape {Z.shape}")
    if not np.all(np.isfinite(Z)):
        raise ValueError("normalized scores must be finite (use contrast_normalize)")
    L = _check_length(length)
    v = _check_velocities(velocities)
    score = np.empty_like(Z)
    vel = np.empty_like(Z)
    if Z.size:
        _align_all(Z, L, v, score, vel)
    return score, vel


def sequence_log_likelihood(seq_score, new_place_terms, scale, *, temperature: float = 1.0) -> np.ndarray:
    """Sequence scores as log-likelihoods over [new place, places] (column 0 = new place).

    Parameters
    ----------
    seq_score : ndarray of shape (n_map,) or (n_query, n_map)
        ``Seq(i, j)`` in z units (mean over the K frames of the path).
    new_place_terms : float or ndarray of shape (n_query,)
        Mean over the same K frames of the new place's normalised score.
    scale : float or ndarray of shape (n_query,)
        Spread of the per-frame log-likelihoods (z units -> log-likelihood units), times
        K (the frames summed).
    temperature : float, default 1.0
        Divides the result (1 = the K frames taken as independent).

    Returns
    -------
    ndarray, shape (n_map + 1,) or (n_query, n_map + 1)
    """
    s = np.asarray(seq_score, dtype=np.float64)
    one = s.ndim == 1
    s2 = s[None, :] if one else s
    if temperature <= 0 or not np.isfinite(temperature):
        raise ValueError(f"temperature must be > 0; got {temperature}")
    new = np.broadcast_to(np.asarray(new_place_terms, dtype=np.float64), (s2.shape[0],))
    sc = np.broadcast_to(np.asarray(scale, dtype=np.float64), (s2.shape[0],))
    out = np.empty((s2.shape[0], s2.shape[1] + 1))
    out[:, 0] = new * sc / temperature
    out[:, 1:] = s2 * sc[:, None] / temperature
    return out[0] if one else out


class SequenceMatcher:
    """Online, causal sequence matching over per-frame log-likelihood rows.

    Feed one row per frame, in capture order: the frame's log-likelihoods over
    [new place, place 0, ..., place m-1] against the places that existed when it was
    seen (the map may grow between frames; places added later count as no evidence for
    the earlier frames). :meth:`push` answers the sequence log-likelihood row of the same
    layout, ready for :func:`fabplace.posterior.log_posterior`.

    Parameters
    ----------
    length : int
        L, frames per sequence; 1 = the frame's own contrast-normalised scores.
    velocities : array-like of float, optional
        Default :data:`DEFAULT_VELOCITIES`.
    temperature : float, default 1.0
        See :func:`sequence_log_likelihood`.
    contrast_window : int or None, default :data:`DEFAULT_CONTRAST_WINDOW`
        R of the contrast window (None = whole-row normalisation only).
    contrast : {"blend", "local"}, default "blend"
        How the window is used (:func:`contrast_normalize`).

    Notes
    -----
    Memory is O(L * n_map): only the last L rows are kept.
    """

    def __init__(self, length: int, *, velocities=None, temperature: float = 1.0,
                 contrast_window: int | None = DEFAULT_CONTRAST_WINDOW, contrast: str = "blend"):
        self.length = _check_length(length)
        self.velocities = _check_velocities(velocities)
        if not (isinstance(temperature, (int, float, np.floating)) and np.isfinite(temperature)
                and temperature > 0):
            raise ValueError(f"temperature must be > 0; got {temperature!r}")
        self.temperature = float(temperature)
        if contrast_window is not None and (isinstance(contrast_window, bool) or int(contrast_window) != contrast_window
                                            or contrast_window < 1):
            raise ValueError(f"contrast_window must be a positive integer or None; got {contrast_window!r}")
        if contrast not in CONTRAST_MODES:
            raise ValueError(f"contrast must be one of {CONTRAST_MODES}; got {contrast!r}")
        self.contrast_window = contrast_window
        self.contrast = contrast
        self._rows: deque = deque(maxlen=self.length)  # (z over places, z of new place, spread)
        self.last_score_: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the frames seen so far (e.g. after a jump in the route)."""
        self._rows.clear()
        self.last_score_ = None

    def push(self, log_likelihood) -> np.ndarray:
        """Add the next frame's row; return its sequence log-likelihood row.

        Parameters
        ----------
        log_likelihood : array-like of float, shape (1 + n_map,)
            Column 0 = new place. ``-inf`` marks a place not compared with.

        Returns
        -------
        ndarray of float64, shape (1 + n_map,)
            Column 0 = new place; a place that is ``-inf`` in the input stays ``-inf``. With no
            place yet, the row is just ``[0.0]``.
        """
        ll = np.asarray(log_likelihood, dtype=np.float64)
        if ll.ndim != 1 or ll.size < 1:
            raise ValueError(f"log_likelihood must be a row (1 + n_map,), got shape {ll.shape}")
        if np.isnan(ll).any() or np.any(ll == np.inf):
            raise ValueError("log_likelihood contains NaN or +inf")
        places = ll[1:]
        ok = np.isfinite(places)
        z_new, spread = 0.0, 0.0
        if ok.sum() >= 2:
            mu = places[ok].mean()
            sd = places[ok].std()
            if sd > 1e-12 * (1.0 + abs(mu)):
                z_new = (ll[0] - mu) / sd if np.isfinite(ll[0]) else 0.0
                spread = sd
        if self.contrast == "blend" and self.contrast_window is not None:
            zb, b_mean, b_sd = _blend(places[None, :], self.contrast_window)
            z = zb[0]
            # the new place goes through the same affine map as the places' row z-scores;
            # it has no neighbours along the route, so its local term is 0
            z_new = (z_new - b_mean[0]) / b_sd[0] if b_sd[0] > 0 else 0.0
        else:
            z = contrast_normalize(places[None, :], window=self.contrast_window, mode=self.contrast)[0]
        self._rows.append((z, z_new, spread))
        n_map = places.size
        if n_map == 0:
            self.last_score_ = np.zeros(0)
            return np.zeros(1)
        K = len(self._rows)
        buf = np.zeros((K, n_map))
        for r, (zr, _, _) in enumerate(self._rows):
            m = min(zr.size, n_map)
            buf[r, :m] = zr[:m]
        score = np.empty(n_map)
        vel = np.empty(n_map)
        _align_row(buf, K - 1, self.length, self.velocities, score, vel)
        self.last_score_ = score
        new_term = float(np.mean([zn for _, zn, _ in self._rows]))
        spreads = [sp for _, _, sp in self._rows if sp > 0]
        scale = K * (float(np.median(spreads)) if spreads else 1.0)
        out = sequence_log_likelihood(score, new_term, scale, temperature=self.temperature)
        out[1:][~ok] = -np.inf  # a place this frame was not compared with stays impossible
        return out


def route_continuity(descriptors, *, top: int = 5) -> float:
    """How much a run of frames looks like a route: consecutive frames look alike.

    Parameters
    ----------
    descriptors : array-like of float, shape (n_frames, D)
        Whole-image descriptors in capture order (e.g. thumbnails).
    top : int, default 5
        A frame's successor counts as "alike" when it is among the ``top`` frames most
        similar to it (correlation, the frame itself left out).

    Returns
    -------
    float
        The fraction of frames whose successor is among their ``top`` nearest frames: near 1
        for a route (sequence matching applies), near ``top / n_frames`` for an unordered
        collection (it does not). NaN for fewer than ``top + 2`` frames.
    """
    X = np.asarray(descriptors, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"descriptors must be 2-D (n_frames, D), got shape {X.shape}")
    n = X.shape[0]
    if n < top + 2:
        return float("nan")
    Xc = X - X.mean(axis=1, keepdims=True)
    norms = np.linalg.norm(Xc, axis=1, keepdims=True)
    Xc = Xc / np.where(norms > 0, norms, 1.0)
    S = Xc @ Xc.T
    np.fill_diagonal(S, -np.inf)
    succ = S[np.arange(n - 1), np.arange(1, n)]
    # rank of the successor = frames strictly more similar than it
    rank = (S[: n - 1] > succ[:, None]).sum(axis=1)
    return float(np.mean(rank < top))
