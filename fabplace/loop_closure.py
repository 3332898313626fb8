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

Long runs: the places' local features (for geometric verification) live in a compact
:class:`~fabplace.verification_store.VerificationStore` (lossless uint8 SIFT descriptors, in
RAM or in an append-only file), not as ``Features`` objects. The whole detector state can be
exported and imported (:meth:`LoopClosureDetector.save_state` /
:meth:`LoopClosureDetector.load_state`): a run resumed from a saved state gives the same
answers, bit for bit, as one that never stopped.
"""
from __future__ import annotations

import logging
import math
import numbers
import os
import time
from array import array
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .exceptions import FormatError
from .features import Features
from .geometry import GeometricCheck, verify_candidates
from .io import load_npz, save_npz
from .place_map import PlaceMap, place_match
from .posterior import logsumexp_except, top_k
from .verification_store import VerificationStore

logger = logging.getLogger(__name__)


STATE_KIND = "loop_closure_state"
STATE_VERSION = 1

# constructor parameters saved with the state (the sequence velocities go in an array)
_STATE_PARAMS = (
    "window", "threshold", "geometric_verification", "min_inliers", "ratio", "verify_top_k",
    "lazy_verification", "consistency", "consistency_tolerance", "motion_model", "p_new_place",
    "motion_bias", "random_state", "descriptor_weight", "similarity", "sequence_length",
    "sequence_temperature", "sequence_contrast_window", "sequence_contrast", "max_false_alarms",
    "geometric_evidence", "pruned_search",
)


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
        The ranking score: ``log_odds`` after the gates (``-inf`` when a gate rejected the
        candidate), plus, with ``geometric_evidence``, the verified geometry's evidence
        ``-ln NFA`` (natural log of its a-contrario number of false alarms).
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
    fabmap : PlaceMap
        The inference engine (any variant: FabMap, FabMap2, FabMapLUT, FabMapFBO); its map is
        filled by the detector (places = frames older
        than the window). Pass an empty map (training data may already be added).
    window : int, default 40
        The most recent ``window`` frames are not hypotheses yet.
    threshold : float, default 0.98
        Smoothed posterior needed to accept a loop closure.
    geometric_verification : bool, default False
        Verify the best candidate with RANSAC on local features (needs features).
    min_inliers : int, default 20
        RANSAC inliers needed to pass geometric verification.
    max_false_alarms : float, optional
        Geometric verification also needs the a-contrario number of false alarms of the
        fitted geometry to be at most this (:func:`fabplace.geometry.log10_false_alarms`);
        None (default here): the inlier count alone decides.
    geometric_evidence : bool, default True
        The ranking score of a verified candidate is its appearance log-odds plus the
        evidence of its geometry, ``-ln NFA`` (:func:`fabplace.geometry.log10_false_alarms`:
        the a-contrario bound on how often unrelated images would give that many inliers,
        i.e. a likelihood ratio of "same place" against "chance" for the geometry). The
        posterior, the acceptance and ``log_odds`` are unchanged; only the order of the
        detections (precision-recall curves, recall at 100 % precision) uses it. Why:
        FAB-MAP's posterior saturates near 1 for hundreds of frames, and among those a false
        closure with a weak geometry outranked true ones with strong geometry. False: the
        appearance log-odds alone (fabplace before 2026-12-21).
    pruned_search : bool, default False
        FabMap2 only: find the candidates by :meth:`FabMap2.search_pruned
        <fabplace.fabmap2.FabMap2.search_pruned>` (exact top-k by dynamic pruning, the
        normaliser bounded) instead of scoring every place: sublinear in the map's size
        (1M places: ~2.6 ms instead of ~18 ms). The candidates, their order and the
        acceptance are exactly those of the exhaustive search; ``probability``,
        ``new_place_probability`` and ``log_odds`` are computed at the upper bound of the
        normaliser (so ``probability`` is a lower bound, exact when the bounds had to be
        closed), and ``log_posterior`` is None. Not with a descriptor, a sequence or the
        motion prior (they need every place's score). Pays from ~100k places; below that
        the exhaustive fused step is as fast.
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
    sequence_contrast_window : int or None, default 10
        R of the contrast window in places (None = whole-row z-score only;
        :func:`fabplace.sequence.contrast_normalize`).
    sequence_contrast : {"blend", "local"}, default "blend"
        How the window is used (:func:`fabplace.sequence.contrast_normalize`).
    verification_store : VerificationStore, optional
        Where the places' local features are kept for geometric verification; it must be
        empty. Default: a new in-RAM store when ``geometric_verification`` is on (none when
        it is off: features are then not kept at all). Pass a file-backed store
        (``VerificationStore(path)``) to keep RAM flat over long runs.

    Notes
    -----
    Memory per place: the map's own model, the place's observation (its set bits, 2 bytes
    each, kept so that :meth:`get_state` can rebuild the map), and, with verification, the
    store's record (16 bytes per keypoint + 1 byte per SIFT descriptor component in RAM; 13
    bytes in RAM with a file-backed store).
    """

    def __init__(
        self,
        fabmap: PlaceMap,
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
        sequence_contrast_window: int | None = 10,  # fabplace.sequence.DEFAULT_CONTRAST_WINDOW
        sequence_contrast: str = "blend",
        max_false_alarms: float | None = None,
        geometric_evidence: bool = True,
        pruned_search: bool = False,
        verification_store: VerificationStore | None = None,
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
        self.max_false_alarms = None if max_false_alarms is None else float(max_false_alarms)
        if self.max_false_alarms is not None and not (0.0 < self.max_false_alarms < float("inf")):
            raise ValueError(f"max_false_alarms must be a finite number > 0 or None; got {max_false_alarms}")
        self.geometric_evidence = bool(geometric_evidence)
        self.pruned_search = bool(pruned_search)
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
        self.similarity = similarity
        self.sequence_temperature = float(sequence_temperature)
        self.sequence_contrast_window = sequence_contrast_window
        self.sequence_contrast = sequence_contrast
        if not (np.isfinite(float(descriptor_weight)) and float(descriptor_weight) >= 0):
            raise ValueError(f"descriptor_weight must be >= 0, got {descriptor_weight}")
        self.descriptor_weight = float(descriptor_weight)
        self._descriptors = DescriptorMap(similarity=similarity) if self.descriptor_weight > 0 else None
        if isinstance(sequence_length, bool) or int(sequence_length) != sequence_length or sequence_length < 0:
            raise ValueError(f"sequence_length must be an integer >= 0, got {sequence_length!r}")
        self.sequence_length = int(sequence_length)
        self._sequence = (
            SequenceMatcher(self.sequence_length, velocities=sequence_velocities,
                            temperature=sequence_temperature, contrast_window=sequence_contrast_window,
                            contrast=sequence_contrast)
            if self.sequence_length > 0 else None
        )
        if self.pruned_search:
            if not hasattr(fabmap, "search_pruned"):
                raise ValueError(f"pruned_search works with a FabMap2 map only (--variant fabmap2); "
                                 f"this one is {type(fabmap).__name__}")
            why = ("descriptor_weight > 0" if self._descriptors is not None
                   else "sequence_length > 0" if self._sequence is not None
                   else "motion_model" if self.motion_model else None)
            if why:
                raise ValueError(f"pruned_search cannot be combined with {why}, which needs every "
                                 f"place's score; turn one of them off")
        if verification_store is not None:
            if not isinstance(verification_store, VerificationStore):
                raise TypeError(f"verification_store must be a VerificationStore, got "
                                f"{type(verification_store).__name__}")
            if verification_store.n_places:
                raise ValueError(f"verification_store must be empty (it holds "
                                 f"{verification_store.n_places} places)")
        elif self.geometric_verification:
            verification_store = VerificationStore()
        self.verification_store = verification_store
        # (frame_id, observation, features, descriptor) not yet in the map
        self._pending: deque = deque()
        self._place_first_frame: list[int] = []
        # the set bits of each place's observation (CSR), so get_state can rebuild the map
        self._bits_dtype = np.uint16 if fabmap.n_words <= np.iinfo(np.uint16).max + 1 else np.int32
        self._place_bits = array("H" if self._bits_dtype is np.uint16 else "i")
        self._place_bits_indptr = array("q", [0])
        self._seed_batches: list[int] = []  # sizes of the add_places batches (replayed as such)
        self._recent: deque = deque(maxlen=max(self.consistency - 1, 1))
        self._prev_log_post: np.ndarray | None = None
        # the rows pushed into the sequence matcher (its state is a function of the last L)
        self._sequence_inputs: deque = deque(maxlen=max(self.sequence_length, 1))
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
            self._add_place(frame_id, obs, feats, desc)

    def add_places(self, observations, *, features=None, descriptors=None, frame_ids=None) -> None:
        """Seed the map with known places (e.g. a prior traverse) before the first frame.

        The places go into the map in one batch, each with its features (for geometric
        verification) and descriptor (for fusion), as if they had been processed and had
        left the window.

        Parameters
        ----------
        observations : ndarray of uint8, shape (n, n_bits)
        features : sequence of Features, length n, optional
            Required when ``geometric_verification`` is on.
        descriptors : ndarray of float, shape (n, D), optional
            Required when ``descriptor_weight > 0``.
        frame_ids : sequence of int, length n, optional
            Frame id of each place (default: ``-n .. -1``, before the run's frames).

        Raises
        ------
        ValueError
            Frames were processed already, or a required part is missing or of the wrong length.
        """
        if self._n_frames or self._pending:
            raise ValueError("add_places seeds the map before the first frame; frames were processed already")
        Z = np.asarray(observations)
        if Z.ndim != 2:
            raise ValueError(f"observations must have shape (n, n_bits), got {Z.shape}")
        n = Z.shape[0]
        ids = list(range(-n, 0)) if frame_ids is None else [int(f) for f in frame_ids]
        if len(ids) != n:
            raise ValueError(f"frame_ids has {len(ids)} entries for {n} observations")
        store = self.verification_store if self.geometric_verification else None
        if store is not None and (features is None or len(features) != n):
            raise ValueError("geometric_verification=True needs one Features per seeded place")
        if self._descriptors is not None:
            if descriptors is None or np.asarray(descriptors).shape[0] != n:
                raise ValueError("descriptor_weight > 0 needs one descriptor per seeded place")
        if n == 0:
            return
        self.fabmap.add(Z, frame_ids=ids)
        self._seed_batches.append(n)
        if self._descriptors is not None:
            self._descriptors.add(np.asarray(descriptors, dtype=np.float64))
        for i in range(n):
            if store is not None:
                store.add(features[i])
            self._place_bits.frombytes(np.flatnonzero(Z[i]).astype(self._bits_dtype).tobytes())
            self._place_bits_indptr.append(len(self._place_bits))
        self._place_first_frame.extend(ids)

    def _add_place(self, frame_id: int, obs: np.ndarray, feats, desc) -> None:
        # obs was checked by the map when the frame was processed (a uint8 copy of it)
        self.fabmap.add_trusted(obs, frame_id=frame_id)
        if self._descriptors is not None:
            self._descriptors.add(desc)
        if self.verification_store is not None and self.geometric_verification:
            self.verification_store.add(feats)
        bits = obs.nonzero()[0]  # obs is 1-D: np.flatnonzero without its ravel per frame
        self._place_bits.frombytes(bits.astype(self._bits_dtype).tobytes())
        self._place_bits_indptr.append(len(self._place_bits))
        self._place_first_frame.append(int(frame_id))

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
        # checked once here; the map's per-frame calls below then skip their own checks
        obs = self.fabmap.check_observation(obs, name="observation")[0]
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
        fused = getattr(self.fabmap, "match_trusted", None)
        pruned = None
        if self.pruned_search and n_places > 0:
            pruned = self._pruned_candidates(obs, n_places)
            log_post = probs = None
        elif fused is not None and self._descriptors is None and self._sequence is None \
                and not (self.motion_model and n_places > 0):
            # the map scores and normalises in one step (FabMap2), with place_match's bits
            loglik, log_post, probs = fused(obs)
        else:
            loglik = self.fabmap.compare_trusted(obs)
            if self._descriptors is not None and n_places > 0:
                from .fusion import fuse_descriptor_similarity

                loglik = fuse_descriptor_similarity(loglik, self._descriptors.similarity(desc), self.descriptor_weight)
            if self._sequence is not None:
                self._sequence_inputs.append(loglik)
                loglik = self._sequence.push(loglik)
            if self.motion_model and n_places > 0:
                log_prior = self._motion_log_prior(n_places)
            else:
                log_prior = None
            # the posterior step of PlaceMap.localize, on the fused / sequence scores
            match = place_match(loglik, log_prior, smoothing=self.fabmap.smoothing)
            log_post, probs = match.log_posterior, match.posterior
        self._prev_log_post = log_post
        if pruned is not None:
            best = int(pruned.places[0])
        elif n_places > 0:
            best = int(log_post[1:].argmax())  # the method: no np.argmax wrapper per frame
        else:
            best = -1
        inference_ms = (time.perf_counter() - t0) * 1e3

        geometric = None
        verified = True
        if best >= 0 and self.geometric_verification:
            # try the most probable places in turn; the first that passes is the candidate
            if pruned is not None:
                order = pruned.places[: self.verify_top_k]
                if self.lazy_verification:  # only the top place can reach the threshold
                    order = order[:1] if pruned.accepted else order[:0]
            else:
                order = top_k(log_post[1:], self.verify_top_k)
                if self.lazy_verification:
                    # only a candidate at or above the threshold can be accepted
                    order = order[probs[1 + order] >= self.threshold]
            place, geometric = verify_candidates(
                features, order, self.verification_store.get, ratio=self.ratio,
                min_inliers=self.min_inliers, random_state=self.random_state,
                max_false_alarms=self.max_false_alarms,
            )
            verified = place >= 0
            if verified:
                best = place
            elif geometric is not None:  # none passed: report the most probable one's check
                best = int(order[0])
        if best >= 0 and pruned is not None:
            prob, log_odds = self._pruned_probability(pruned, best, n_places)
            best_frame = self._place_first_frame[best]
        elif best >= 0:
            # against every hypothesis but the best (logsumexp_rows of them, the same bits)
            log_odds = float(log_post[1 + best] - logsumexp_except(log_post, 1 + best)) \
                if log_post.size > 1 else np.inf
            best_frame = self._place_first_frame[best]
            prob = float(probs[1 + best])
        else:
            best_frame, prob, log_odds = -1, 0.0, -np.inf
        score = log_odds if verified else -np.inf
        if verified and geometric is not None and self.geometric_evidence:
            score = score + geometric.evidence  # ln(1 / NFA), in nats like log_odds
        if pruned is not None:  # the exact decision (the reported probability is a bound)
            detection = bool(best == int(pruned.places[0]) and pruned.accepted and score > -np.inf)
        else:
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
        # features are kept only when they will be verified against
        kept = features if self.geometric_verification else None
        # a copy: the checked row may be the caller's own (uint8, contiguous) array
        self._pending.append((int(frame_id), obs.copy(), kept, desc))
        self._n_frames += 1
        return LoopClosureResult(
            frame=int(frame_id), best_place=best, best_frame=int(best_frame), probability=prob,
            new_place_probability=float(probs[0]) if pruned is None else self._pruned_new_place(pruned, n_places),
            log_odds=float(log_odds), score=float(score),
            accepted=accepted, n_places=n_places, geometric=geometric, consistent=consistent,
            inference_ms=inference_ms, log_posterior=log_post,
        )

    # ----------------------------------------------------------------------------------
    # pruned search (FabMap2 at scale)
    def _smoothed_at_bound(self, pruned, score, n_places) -> float:
        """Smoothed posterior of a hypothesis of ``score`` at the normaliser's upper bound."""
        s = float(self.fabmap.smoothing)
        p = math.exp(min(float(score) - float(pruned.log_normaliser[1]), 0.0))
        return p * s + (1.0 - s) / (n_places + 1)

    def _pruned_candidates(self, obs, n_places):
        """:meth:`FabMap2.search_pruned` for the verification candidates, deciding the
        smoothed-posterior threshold exactly: smoothed = p s + (1 - s) / n_hyp >= t is
        p >= (t - (1 - s) / n_hyp) / s."""
        s = float(self.fabmap.smoothing)
        k = self.verify_top_k if self.geometric_verification else 1
        t = (self.threshold - (1.0 - s) / (n_places + 1)) / s if s > 0 else self.threshold
        return self.fabmap.search_pruned(obs, k, threshold=min(max(t, 1e-300), 1.0))

    def _pruned_probability(self, pruned, place, n_places):
        """(smoothed probability, log-odds) of a candidate at the normaliser's upper bound."""
        where = np.flatnonzero(pruned.places == place)
        score = float(pruned.scores[where[0]])
        gap = float(pruned.log_normaliser[1]) - score  # log(normaliser / this place's mass) >= 0
        log_odds = -math.log(math.expm1(gap)) if gap > 0 else np.inf
        return self._smoothed_at_bound(pruned, score, n_places), float(log_odds)

    def _pruned_new_place(self, pruned, n_places):
        return float(self._smoothed_at_bound(pruned, pruned.new_place_score, n_places))

    # ----------------------------------------------------------------------------------
    # state export / import (checkpoints of long runs)
    def _map_identity(self) -> dict[str, Any]:
        fm = self.fabmap
        return {"class": type(fm).__name__, "n_words": int(fm.n_words),
                "smoothing": float(fm.smoothing), "model": getattr(fm, "model", None),
                "new_place": getattr(fm, "new_place", None)}

    def get_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Everything needed to continue this run elsewhere, as arrays and JSON parameters.

        The map is not saved itself: the places' observations are, and :meth:`from_state`
        adds them again, in the same order, to a freshly built map, which makes it equal to
        this one. A file-backed verification store is synced and referenced (see
        :meth:`VerificationStore.get_state`); an in-RAM one is included.

        Returns
        -------
        arrays : dict of str to ndarray
            Numeric arrays only (``save_npz`` can write them without pickle).
        params : dict
            JSON-serialisable: constructor parameters, frame counter, map identity, store.

        Raises
        ------
        ValueError
            ``random_state`` is not an integer (a generator cannot be saved).
        """
        rs = self.random_state
        if isinstance(rs, bool) or not isinstance(rs, numbers.Integral):
            raise ValueError(f"random_state must be an integer to save the detector state, got {rs!r}")
        config = {k: getattr(self, k) for k in _STATE_PARAMS}
        config["random_state"] = int(rs)
        n_places = len(self._place_first_frame)
        arrays: dict[str, np.ndarray] = {
            "place_frames": np.array(self._place_first_frame, dtype=np.int64),
            "place_bits_indptr": np.frombuffer(self._place_bits_indptr, dtype=np.int64).copy(),
            "place_bits": np.frombuffer(self._place_bits, dtype=self._bits_dtype).copy()
            if len(self._place_bits) else np.zeros(0, self._bits_dtype),
        }
        # the window queue
        V = int(self.fabmap.n_words)
        pend = list(self._pending)
        arrays["pending_frames"] = np.array([p[0] for p in pend], dtype=np.int64)
        arrays["pending_obs"] = (np.vstack([p[1] for p in pend]) if pend else np.zeros((0, V), np.uint8))
        feats = [p[2] for p in pend]
        has = np.array([f is not None for f in feats], dtype=bool)
        arrays["pending_has_features"] = has
        kept = [f for f in feats if f is not None]
        if kept:
            arrays["pending_kp_indptr"] = np.concatenate([[0], np.cumsum([f.n for f in kept])]).astype(np.int64)
            arrays["pending_keypoints"] = np.vstack([f.keypoints for f in kept])
            arrays["pending_descriptors"] = np.vstack([f.descriptors for f in kept])
        if self._descriptors is not None:
            arrays["pending_descriptor"] = (np.vstack([p[3] for p in pend]) if pend else np.zeros((0, 0)))
            arrays["descriptor_matrix"] = np.array(self._descriptors.matrix, dtype=np.float64)
        # consistency, motion prior, sequence matcher
        rec = list(self._recent)
        arrays["recent_best"] = np.array([r[0] for r in rec], dtype=np.int64)
        arrays["recent_score"] = np.array([r[1] for r in rec], dtype=np.float64)
        arrays["recent_detection"] = np.array([r[2] for r in rec], dtype=bool)
        if self._prev_log_post is not None:
            arrays["prev_log_posterior"] = np.asarray(self._prev_log_post, dtype=np.float64)
        if self._sequence is not None:
            arrays["sequence_velocities"] = np.asarray(self._sequence.velocities, dtype=np.float64)
            rows = list(self._sequence_inputs)
            arrays["sequence_rows_indptr"] = np.concatenate([[0], np.cumsum([r.size for r in rows])]).astype(np.int64)
            arrays["sequence_rows"] = (np.concatenate(rows).astype(np.float64) if rows else np.zeros(0))
        params: dict[str, Any] = {
            "version": STATE_VERSION, "config": config, "n_frames": int(self._n_frames),
            "n_places": n_places, "map": self._map_identity(),
            "pending_features_binary": bool(kept[0].binary) if kept else None,
            "seed_batches": [int(b) for b in self._seed_batches],
            "store": None,
        }
        if self.verification_store is not None:
            s_arrays, s_params = self.verification_store.get_state()
            arrays.update({f"store_{k}": v for k, v in s_arrays.items()})
            params["store"] = s_params
        return arrays, params

    @classmethod
    def from_state(cls, arrays: dict, params: dict, fabmap: PlaceMap, *,
                   verification_store_path: str | os.PathLike | None = None) -> "LoopClosureDetector":
        """Rebuild a detector from :meth:`get_state`.

        Parameters
        ----------
        arrays, params
            As returned by :meth:`get_state` (or read back by :meth:`load_state`).
        fabmap : FabMap, FabMap2, FabMapLUT or FabMapFBO
            A freshly built, empty map of the same class and parameters (and training
            samples) as the one the state was taken from; the state's places are added to it.
        verification_store_path : path-like, optional
            Where a file-backed verification store now lives, if it moved.

        Returns
        -------
        LoopClosureDetector

        Raises
        ------
        FormatError
            Inconsistent or incomplete state, or a newer state version.
        ValueError
            ``fabmap`` is not empty or not of the state's kind.
        """
        if not isinstance(params, dict) or int(params.get("version", 0)) < 1:
            raise FormatError("not a loop-closure detector state")
        if int(params["version"]) > STATE_VERSION:
            raise FormatError(f"loop-closure state version {params['version']} is newer than this "
                              f"fabplace understands ({STATE_VERSION}); upgrade fabplace")
        if fabmap.n_places:
            raise ValueError(f"from_state needs an empty map; this one has {fabmap.n_places} places")
        try:
            config = dict(params["config"])
            # states written before the blend existed used the window as SeqSLAM's local z-score
            config.setdefault("sequence_contrast", "local")
            # and ranked by appearance alone before the geometry's evidence existed
            config.setdefault("geometric_evidence", False)
            ident = params["map"]
            vel = arrays.get("sequence_velocities")
            det = cls(fabmap, **config, sequence_velocities=vel)
            mine = det._map_identity()
            if mine != ident:
                diff = sorted(k for k in ident if ident.get(k) != mine.get(k))
                what = ", ".join(f"{k}: {ident.get(k)!r} then, {mine.get(k)!r} now" for k in diff)
                raise ValueError(f"the state was taken with another map ({what})")
            frames = np.asarray(arrays["place_frames"], dtype=np.int64)
            indptr = np.asarray(arrays["place_bits_indptr"], dtype=np.int64)
            bits = np.asarray(arrays["place_bits"]).astype(np.int64)
            n = int(params["n_places"])
            V = int(fabmap.n_words)
            if frames.shape != (n,) or indptr.shape != (n + 1,) or indptr[0] != 0 \
                    or np.any(np.diff(indptr) < 0) or indptr[-1] != bits.size \
                    or (bits.size and (bits.min() < 0 or bits.max() >= V)):
                raise FormatError("loop-closure state: the places' observations are inconsistent")
            store = None
            if params.get("store") is not None:
                s_arrays = {k[len("store_"):]: v for k, v in arrays.items() if k.startswith("store_")}
                store = VerificationStore.from_state(s_arrays, params["store"], path=verification_store_path)
                if store.n_places != n:
                    raise FormatError(f"loop-closure state: the verification store holds {store.n_places} "
                                      f"places, the map {n}")
            if det.geometric_verification and store is None:
                raise FormatError("loop-closure state: verification is on but the state has no verification store")
            det.verification_store = store
            desc_matrix = arrays.get("descriptor_matrix")
            if det._descriptors is not None:
                if desc_matrix is None or desc_matrix.ndim != 2 or desc_matrix.shape[0] != n:
                    raise FormatError("loop-closure state: descriptor fusion is on but the places' "
                                      "descriptors are missing or of the wrong size")
            # add the places again in the batches the run added them (seeded places as their
            # add_places batches, then one per frame), so that the map's internal bookkeeping
            # (e.g. FabMap2's running normaliser) is the same too
            seeds = [int(b) for b in params.get("seed_batches", [])]
            if any(b < 1 for b in seeds) or sum(seeds) > n:
                raise FormatError("loop-closure state: invalid seed batches")
            batches = seeds + [1] * (n - sum(seeds))
            start = 0
            for size in batches:
                rows = np.zeros((size, V), dtype=np.uint8)
                for r in range(size):
                    rows[r, bits[indptr[start + r]: indptr[start + r + 1]]] = 1
                fabmap.add(rows, frame_ids=frames[start: start + size].tolist())
                start += size
            det._seed_batches = seeds
            det._place_first_frame = frames.tolist()
            det._place_bits.frombytes(bits.astype(det._bits_dtype).tobytes())
            det._place_bits_indptr = array("q", indptr.tolist())
            if det._descriptors is not None and n:
                det._descriptors.add(desc_matrix)
            # the window queue
            p_frames = np.asarray(arrays["pending_frames"], dtype=np.int64)
            p_obs = np.asarray(arrays["pending_obs"], dtype=np.uint8)
            has = np.asarray(arrays["pending_has_features"], dtype=bool)
            k = p_frames.size
            if p_obs.shape != (k, V) or has.shape != (k,):
                raise FormatError("loop-closure state: the window queue is inconsistent")
            if p_obs.size and p_obs.max() > 1:  # they join the map unchecked (add_trusted)
                raise FormatError("loop-closure state: the window queue holds non-binary observations")
            feats: list = [None] * k
            if has.any():
                kp_ptr = np.asarray(arrays["pending_kp_indptr"], dtype=np.int64)
                kp = arrays["pending_keypoints"]
                dsc = arrays["pending_descriptors"]
                binary = bool(params["pending_features_binary"])
                if kp_ptr.shape != (int(has.sum()) + 1,) or kp_ptr[-1] != kp.shape[0] or kp.shape[0] != dsc.shape[0]:
                    raise FormatError("loop-closure state: the window queue's features are inconsistent")
                for j, slot in enumerate(np.flatnonzero(has)):
                    a, b = int(kp_ptr[j]), int(kp_ptr[j + 1])
                    feats[slot] = Features(kp[a:b], dsc[a:b], binary)
            p_desc = arrays.get("pending_descriptor") if det._descriptors is not None else None
            if det._descriptors is not None and (p_desc is None or p_desc.shape[0] != k):
                raise FormatError("loop-closure state: the window queue's descriptors are missing")
            for j in range(k):
                det._pending.append((int(p_frames[j]), p_obs[j].copy(), feats[j],
                                     None if p_desc is None else np.array(p_desc[j], dtype=np.float64)))
            # consistency, motion prior, sequence matcher
            for b, sc, d in zip(arrays["recent_best"], arrays["recent_score"], arrays["recent_detection"]):
                det._recent.append((int(b), float(sc), bool(d)))
            if "prev_log_posterior" in arrays:
                det._prev_log_post = np.array(arrays["prev_log_posterior"], dtype=np.float64)
            if det._sequence is not None:
                r_ptr = np.asarray(arrays["sequence_rows_indptr"], dtype=np.int64)
                r_val = np.asarray(arrays["sequence_rows"], dtype=np.float64)
                if r_ptr.ndim != 1 or r_ptr[0] != 0 or r_ptr[-1] != r_val.size:
                    raise FormatError("loop-closure state: the sequence rows are inconsistent")
                for a, b in zip(r_ptr[:-1], r_ptr[1:]):
                    row_in = r_val[int(a): int(b)].copy()
                    det._sequence_inputs.append(row_in)
                    det._sequence.push(row_in)  # its state is a function of these rows
            det._n_frames = int(params["n_frames"])
        except FormatError:
            raise
        except KeyError as exc:
            raise FormatError(f"loop-closure state lacks {exc}") from exc
        except TypeError as exc:
            raise FormatError(f"invalid loop-closure state ({exc})") from exc
        return det

    def save_state(self, path: str | os.PathLike) -> Path:
        """Write :meth:`get_state` to an ``.npz`` atomically (kind ``loop_closure_state``).

        A file-backed verification store is synced first and stays where it is (the state
        names it); keep the two together.

        Parameters
        ----------
        path : path-like
            Destination; ``.npz`` is appended if missing.

        Returns
        -------
        Path
            The path written.
        """
        arrays, params = self.get_state()
        return save_npz(path, STATE_KIND, arrays, format_version=STATE_VERSION, params=params)

    @classmethod
    def load_state(cls, path: str | os.PathLike, fabmap: PlaceMap, *,
                   verification_store_path: str | os.PathLike | None = None) -> "LoopClosureDetector":
        """Read a state written by :meth:`save_state`; see :meth:`from_state`.

        Raises
        ------
        FormatError
            Missing, corrupt, foreign or newer file, or an inconsistent state.
        ValueError
            ``fabmap`` is not empty or not of the kind the state was taken with.
        """
        arrays, header = load_npz(path, STATE_KIND, max_version=STATE_VERSION,
                                  required=("place_frames", "place_bits_indptr", "place_bits"))
        params = dict(header["params"])
        params.setdefault("version", header["format_version"])
        try:
            return cls.from_state(arrays, params, fabmap, verification_store_path=verification_store_path)
        except FormatError as exc:
            raise FormatError(f"{path}: {exc}") from exc
