"""Online loop-closure detection on top of FAB-MAP.

Frames arrive one at a time. Each frame is localised against the places built from frames
older than ``window``; then it joins a queue and becomes a place itself once it is older
than the window. The posterior is therefore normalised over *eligible* places plus the new
place: the recent frames, which look like the query because they were taken a moment ago,
never soak up the probability mass (openFABMAP adds every frame at once and suffers from it).

Optional gates on the best candidate:

* geometric verification (ratio-test matching + RANSAC fundamental matrix);
* temporal consistency: the last ``consistency`` frames must all point at nearby places
  (as DLoopDetector); the ranking score of a consistent detection is the smallest score
  in the run, so a threshold on it means "all k frames above the threshold".

A simple motion prior (openFABMAP's "motion model") is available: the previous posterior
flows to the neighbouring places, the new place keeps prior ``p_new_place``.

Two further sources of evidence can be added to FAB-MAP's likelihoods before the posterior:

* a whole-image descriptor per frame (``descriptor_weight > 0``; :mod:`fabplace.fusion`),
  compared with the places' descriptors and fused into the log-likelihoods;
* sequence matching (``sequence_length = L > 0``; :mod:`fabplace.sequence`): the frame is
  scored by the best-aligned run of its last L frames against the places, causally (only
  frames already seen), as a log-likelihood against a new place built the same way. The
  most recent ``max(window, L)`` frames are then kept out of the map, so that a sequence
  never matches itself.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp

from .fabmap import FabMap
from .geometry import GeometricCheck, verify_pair
from .posterior import log_posterior, posterior

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopClosureResult:
    """Answer for one frame.

    Attributes
    ----------
    frame : int
        Frame id of the query.
    best_place : int
        Index of the most probable eligible place, -1 when the map is still empty.
    best_frame : int
        First frame of that place (-1 if none).
    probability : float
        Smoothed posterior of ``best_place`` (FAB-MAP practice; capped near 0.99).
    new_place_probability : float
        Smoothed posterior of the new-place hypothesis.
    log_odds : float
        Unsmoothed log(p / (1 - p)) of the best place: the ranking score.
    score : float
        ``log_odds`` after the gates (``-inf`` when a gate rejected the candidate).
    accepted : bool
        Loop closure declared: probability >= threshold and every enabled gate passed.
    n_places : int
        Number of eligible places the frame was compared with.
    geometric : GeometricCheck or None
        Result of geometric verification when enabled and run.
    consistent : bool or None
        Result of the temporal-consistency gate when enabled.
    inference_ms : float
        Time spent on likelihood + posterior (no feature extraction).
    log_posterior : ndarray of shape (1 + n_places,)
        Unsmoothed log posterior, column 0 = new place, column j + 1 = place j.
    """

    frame: int
    best_place: int
    best_frame: int
    probability: float
    new_place_probability: float
    log_odds: float
    score: float
    accepted: bool
    n_places: int
    geometric: GeometricCheck | None = None
    consistent: bool | None = None
    inference_ms: float = 0.0
    log_posterior: np.ndarray | None = field(default=None, repr=False)


class LoopClosureDetector:
    """Feed frames in capture order; get a loop-closure decision for each.

    Parameters
    ----------
    fabmap : FabMap
        The inference engine; its map is filled by the detector (places = frames older
        than the window). Pass an empty map (training data may already be added).
    window : int, default 40
        The most recent ``window`` frames are not hypotheses yet.
    threshold : float, default 0.98
        Smoothed posterior needed to accept a loop closure.
    geometric_verification : bool, default False
        Verify the best candidate with RANSAC on local features (needs features).
    min_inliers : int, default 20
        RANSAC inliers needed to pass geometric verification.
    ratio : float, default 0.8
        Lowe ratio for descriptor matching.
    verify_top_k : int, default 5
        Geometric verification tries the ``verify_top_k`` most probable places in order
        and keeps the first that passes (its own posterior is then the score).
    lazy_verification : bool, default False
        Verify only candidates whose posterior already reaches ``threshold`` (at most one
        can). The accepted loop closures are exactly the same, and far fewer RANSAC runs
        are made (the online setting); but frames below the threshold then get score -inf,
        so precision-recall curves over all scores need the default (False).
    consistency : int, default 1
        Number of consecutive frames whose best places must agree (1 = off).
    consistency_tolerance : int, default 3
        Two consecutive detections agree when their place indices differ by at most this.
    motion_model : bool, default False
        Use the motion prior instead of the uniform prior.
    p_new_place : float, default 0.9
        Prior of the new place under the motion model (openFABMAP ``Pnew``).
    motion_bias : float, default 0.5
        Share of the moved mass that goes forward (place k -> k+1) vs backward.
    random_state : int, default 0
        Seed of RANSAC.
    descriptor_weight : float, default 0.0
        Weight of the whole-image descriptor in the fused log-likelihood (0 = FAB-MAP
        alone; then no descriptor is needed).
    similarity : {"sad", "correlation"}, default "sad"
        Descriptor similarity (:func:`fabplace.fusion.similarity_matrix`).
    sequence_length : int, default 0
        L > 0 turns on sequence matching over the last L frames.
    sequence_velocities : array-like of float, optional
        Map frames per query frame tried by the alignment (default
        :data:`fabplace.sequence.DEFAULT_VELOCITIES`).
    sequence_temperature : float, default 1.0
        Divides the sequence log-likelihood (:class:`fabplace.sequence.SequenceMatcher`).
    sequence_contrast_window : int, optional
        Local contrast normalisation window (None = over all places).
    """

    def __init__(
        self,
        fabmap: FabMap,
        *,
        window: int = 40,
        threshold: float = 0.98,
        geometric_verification: bool = False,
        min_inliers: int = 20,
        ratio: float = 0.8,
        verify_top_k: int = 5,
        lazy_verification: bool = False,
        consistency: int = 1,
        consistency_tolerance: int = 3,
        motion_model: bool = False,
        p_new_place: float = 0.9,
        motion_bias: float = 0.5,
        random_state: int = 0,
        descriptor_weight: float = 0.0,
        similarity: str = "sad",
        sequence_length: int = 0,
        sequence_velocities=None,
        sequence_temperature: float = 1.0,
        sequence_contrast_window: int | None = None,
    ):
        from .fusion import DescriptorMap
        from .sequence import SequenceMatcher

        if int(window) < 0:
            raise ValueError(f"window must be >= 0, got {window}")
        if not 0.0 < float(threshold) <= 1.0:
            raise ValueError(f"threshold must be in (0, 1], got {threshold}")
        if int(consistency) < 1:
            raise ValueError(f"consistency must be >= 1, got {consistency}")
        if not 0.0 < float(p_new_place) < 1.0:
            raise ValueError(f"p_new_place must be in (0, 1), got {p_new_place}")
        if not 0.0 <= float(motion_bias) <= 1.0:
            raise ValueError(f"motion_bias must be in [0, 1], got {motion_bias}")
        self.fabmap = fabmap
        self.window = int(window)
        self.threshold = float(threshold)
        self.geometric_verification = bool(geometric_verification)
        self.min_inliers = int(min_inliers)
        self.ratio = float(ratio)
        if int(verify_top_k) < 1:
            raise ValueError(f"verify_top_k must be >= 1, got {verify_top_k}")
        self.verify_top_k = int(verify_top_k)
        self.lazy_verification = bool(lazy_verification)
        self.consistency = int(consistency)
        self.consistency_tolerance = int(consistency_tolerance)
        self.motion_model = bool(motion_model)
        self.p_new_place = float(p_new_place)
        self.motion_bias = float(motion_bias)
        self.random_state = random_state
        if not (np.isfinite(float(descriptor_weight)) and float(descriptor_weight) >= 0):
            raise ValueError(f"descriptor_weight must be >= 0, got {descriptor_weight}")
        self.descriptor_weight = float(descriptor_weight)
        self._descriptors = DescriptorMap(similarity=similarity) if self.descriptor_weight > 0 else None
        if isinstance(sequence_length, bool) or int(sequence_length) != sequence_length or sequence_length < 0:
            raise ValueError(f"sequence_length must be an integer >= 0, got {sequence_length!r}")
        self.sequence_length = int(sequence_length)
        self._sequence = (
            SequenceMatcher(self.sequence_length, velocities=sequence_velocities,
                            temperature=sequence_temperature, contrast_window=sequence_contrast_window)
            if self.sequence_length > 0 else None
        )
        # (frame_id, observation, features, descriptor) not yet in the map
        self._pending: deque = deque()
        self._place_features: list = []  # features of each place's first frame (GV)
        self._place_first_frame: list[int] = []
        self._recent: deque = deque(maxlen=max(self.consistency - 1, 1))
        self._prev_log_post: np.ndarray | None = None
        self._n_frames = 0

    # ----------------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Frames processed so far."""
        return self._n_frames

    @property
    def excluded_frames(self) -> int:
        """Most recent frames kept out of the hypotheses: ``max(window, sequence_length)``."""
        return max(self.window, self.sequence_length)

    def flush(self, keep: int | None = None) -> None:
        """Move pending frames into the map, keeping the ``keep`` most recent out.

        Parameters
        ----------
        keep : int, optional
            Defaults to :attr:`excluded_frames` (what :meth:`process` does); 0 puts every
            frame seen into the map (e.g. before saving it).
        """
        keep = self.excluded_frames if keep is None else int(keep)
        if keep < 0:
            raise ValueError(f"keep must be >= 0, got {keep}")
        while len(self._pending) > keep:
            frame_id, obs, feats, desc = self._pending.popleft()
            self.fabmap.add(obs[None, :], frame_ids=[frame_id])
            if self._descriptors is not None:
                self._descriptors.add(desc)
            self._place_features.append(feats)
            self._place_first_frame.append(frame_id)

    def _motion_log_prior(self, n_places: int) -> np.ndarray:
        """Prior over [new, places]: the previous posterior moved one step (Markov transition).

        Mass on place k stays (1/3), moves forward to k+1 (2/3 * bias) or back to k-1
        (2/3 * (1 - bias)), as openFABMAP's motion model; mass that would leave the map
        stays at k. Mass that was on the new place spreads uniformly over the places.
        """
        places = np.full(n_places, 1.0 / n_places)
        prev = self._prev_log_post
        if prev is not None and prev.size > 1:
            p = np.exp(prev)
            p_places = p[1 : 1 + n_places]
            k = p_places.size
            idx = np.arange(k)
            moved = np.zeros(n_places)
            moved[:k] += p_places / 3.0
            fwd = (2.0 / 3.0) * self.motion_bias * p_places
            bwd = (2.0 / 3.0) * (1.0 - self.motion_bias) * p_places
            ok = idx + 1 < n_places
            moved[idx[ok] + 1] += fwd[ok]
            moved[idx[~ok]] += fwd[~ok]
            ok = idx - 1 >= 0
            moved[idx[ok] - 1] += bwd[ok]
            moved[idx[~ok]] += bwd[~ok]
            places = p[0] * places + moved
            places /= places.sum()
        prior = np.empty(n_places + 1)
        prior[0] = self.p_new_place
        prior[1:] = (1.0 - self.p_new_place) * places
        with np.errstate(divide="ignore"):
            return np.log(prior)

    def process(self, observation, *, features=None, descriptor=None,
                frame_id: int | None = None) -> LoopClosureResult:
        """Process the next frame.

        Parameters
        ----------
        observation : ndarray of uint8, shape (n_bits,)
            Binary observation of the frame.
        features : Features, optional
            Its local features; required when ``geometric_verification`` is on.
        descriptor : ndarray of float, shape (D,), optional
            Its whole-image descriptor; required when ``descriptor_weight > 0``.
        frame_id : int, optional
            Defaults to the running frame counter.

        Returns
        -------
        LoopClosureResult
        """
        if frame_id is None:
            frame_id = self._n_frames
        if self.geometric_verification and features is None:
            raise ValueError("geometric_verification=True needs the frame's features")
        obs = np.asarray(observation)
        if obs.ndim != 1:
            raise ValueError(f"observation must be one vector of shape (n_bits,), got {obs.shape}")
        desc = None
        if self._descriptors is not None:
            if descriptor is None:
                raise ValueError("descriptor_weight > 0 needs the frame's descriptor")
            desc = np.asarray(descriptor, dtype=np.float64)
            if desc.ndim != 1 or not np.all(np.isfinite(desc)):
                raise ValueError(f"descriptor must be one finite vector (D,), got shape {desc.shape}")
            n_dims = self._descriptors.n_dims
            if n_dims is None and self._pending:  # frames still queued fix the length too
                n_dims = self._pending[0][3].size
            if n_dims is not None and desc.size != n_dims:
                raise ValueError(f"descriptor has length {desc.size}, the map holds length {n_dims}")
        self.flush()
        n_places = self.fabmap.n_places
        t0 = time.perf_counter()
        loglik = self.fabmap.compare(obs[None, :])[0]
        if self._descriptors is not None and n_places > 0:
            from .fusion import fuse_descriptor_similarity

            loglik = fuse_descriptor_similarity(loglik, self._descriptors.similarity(desc), self.descriptor_weight)
        if self._sequence is not None:
            loglik = self._sequence.push(loglik)
        if self.motion_model and n_places > 0:
            log_prior = self._motion_log_prior(n_places)
        else:
            log_prior = None
        lp_in = None if log_prior is None else log_prior[None, :]
        log_post = log_posterior(loglik[None, :], lp_in)[0]
        probs = posterior(loglik[None, :], lp_in, smoothing=self.fabmap.smoothing)[0]
        self._prev_log_post = log_post
        if n_places > 0:
            best = int(np.argmax(log_post[1:]))
        else:
            best = -1
        inference_ms = (time.perf_counter() - t0) * 1e3

        geometric = None
        verified = True
        if best >= 0 and self.geometric_verification:
            # try the most probable places in turn; the first that passes is the candidate
            order = np.argsort(-log_post[1:], kind="stable")[: self.verify_top_k]
            if self.lazy_verification:
                # only a candidate at or above the threshold can be accepted
                order = order[probs[1 + order] >= self.threshold]
            verified = False
            for cand in order:
                check = verify_pair(
                    features, self._place_features[int(cand)], ratio=self.ratio,
                    min_inliers=self.min_inliers, random_state=self.random_state,
                )
                if geometric is None or check.accepted:
                    geometric, best = check, int(cand)
                if check.accepted:
                    verified = True
                    break
        if best >= 0:
            others = np.delete(log_post, 1 + best)
            log_odds = float(log_post[1 + best] - logsumexp(others)) if others.size else np.inf
            best_frame = self._place_first_frame[best]
            prob = float(probs[1 + best])
        else:
            best_frame, prob, log_odds = -1, 0.0, -np.inf
        score = log_odds if verified else -np.inf
        detection = bool(best >= 0 and prob >= self.threshold and score > -np.inf)
        consistent = None
        accepted = detection
        if self.consistency > 1:
            history = list(self._recent)  # (best, gated score, detection) of earlier frames
            run = history + [(best, score, detection)]
            consistent = bool(
                len(history) == self.consistency - 1
                and all(b >= 0 for b, _, _ in run)
                and all(abs(a[0] - b[0]) <= self.consistency_tolerance for a, b in zip(run, run[1:]))
            )
            self._recent.append((best, score, detection))
            # ranking score: the weakest link of the run, so "score >= t" means all k frames pass
            score = min(s for _, s, _ in run) if consistent else -np.inf
            accepted = consistent and all(d for _, _, d in run)
        self._pending.append((frame_id, obs.astype(np.uint8, copy=True), features, desc))
        self._n_frames += 1
        return LoopClosureResult(
            frame=int(frame_id), best_place=best, best_frame=int(best_frame), probability=prob,
            new_place_probability=float(probs[0]), log_odds=float(log_odds), score=float(score),
            accepted=accepted, n_places=n_places, geometric=geometric, consistent=consistent,
            inference_ms=inference_ms, log_posterior=log_post,
        )
