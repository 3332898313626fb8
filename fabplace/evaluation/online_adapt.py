"""Online adaptation: an online run whose models are refitted on its own first N frames.

``fabplace run IMAGES --adapt-after N`` (configuration key ``adaptation.after``): frames
``0 .. N-1`` are processed with the given (e.g. shipped) models, exactly as without the
option. Before frame N is processed, the global-descriptor binarizers and the Chow-Liu tree
are refitted on the frames already seen -- the encoded frames among ``0 .. N-1``, never a
later one -- and the vocabulary is kept (:func:`fabplace.training.fit_models_to_frames`).
The stored observations of those frames are re-binarised from the raw global-descriptor
values kept for them, and the detector is rebuilt on the adapted tree: it becomes exactly
the detector that would have run frames ``0 .. N-1`` with the adapted models (same places,
same window queue, and the short-term state -- sequence rows, motion prior, consistency
history -- recomputed by replaying those frames, whose results are discarded). Frames from
N on are encoded and scored with the adapted models.

What is kept per frame, for the first N frames only: the ids of its visual words and its
raw global descriptors (``n_words_seen`` int64 and ``sum(D)`` float64; 3-4 KB a frame
on lip6-outdoor with the shipped ``bow+colour+edge`` bundle: ~350 words, 24 + 80 values).
Nothing is kept for later frames. The replay needs the features of the N frames once (read
back from the verification store).

The run's outputs say what was used: :meth:`OnlineAdaptation.report` (``summary.json`` /
``metrics.json["adaptation"]``) gives ``after``, ``applied``, ``fitted_on_frames``
``[0, N)``, ``n_frames_fitted`` and ``adapted_from_frame``.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from ..exceptions import FormatError
from ..features import Features
from ..loop_closure import LoopClosureDetector, LoopClosureResult
from ..training import fit_models_to_frames, observation_bits
from .protocol import build_detector, build_fabmap, encode_frames

logger = logging.getLogger(__name__)

__all__ = ["FrameParts", "OnlineAdaptation", "min_adapt_frames", "check_adapt_after", "encode_frame_parts",
           "compose_bits", "load_adapted_checkpoint", "evaluate_sequence_adapted"]

#: A Chow-Liu tree needs at least this many observations.
MIN_TREE_FRAMES = 2


@dataclass(frozen=True)
class FrameParts:
    """What an encoder makes of one frame before its global descriptors are binarised.

    Attributes
    ----------
    words : ndarray of int64, shape (n_seen,)
        Sorted ids of the visual words seen (empty without words).
    raw : tuple of ndarray of float64
        The raw descriptor of each global-descriptor group, in the encoder's group order
        (group k has shape (D_k,)).
    """

    words: np.ndarray
    raw: tuple


def min_adapt_frames(encoder) -> int:
    """The fewest frames :class:`OnlineAdaptation` can refit ``encoder``'s models on.

    A Chow-Liu tree needs 2 observations; a ``quantile_onehot`` binarizer with K bins caps
    K at floor(sqrt(n)) (:class:`fabplace.binarize.DescriptorBinarizer`), so it needs K^2
    frames to keep its K bins (16 for the shipped 4 bins).

    Parameters
    ----------
    encoder : ObservationEncoder

    Returns
    -------
    int
    """
    need = MIN_TREE_FRAMES
    for g in encoder.groups:
        p = g.binarizer.get_params()
        if p.get("mode") == "quantile_onehot":
            need = max(need, int(p.get("n_bins", 2)) ** 2)
    return need


def check_adapt_after(after, models, config: dict) -> int:
    """Validate N of ``--adapt-after N`` (0 = off) against the models and configuration.

    Returns
    -------
    int
        N.

    Raises
    ------
    ValueError
        N is not an integer >= 0, is below :func:`min_adapt_frames`, or the new place is
        sampled from the training observations (the adapted models' would be the map's).
    """
    if isinstance(after, bool) or not isinstance(after, (int, np.integer)) or after < 0:
        raise ValueError(f"adapt_after must be an integer >= 0 frames (0 = off), got {after!r}")
    after = int(after)
    if after == 0:
        return 0
    need = min_adapt_frames(models.encoder)
    if after < need:
        raise ValueError(f"adapt_after = {after} frames is too few to refit the models: at least {need} "
                         f"(a Chow-Liu tree needs {MIN_TREE_FRAMES}; a binarizer with K bins needs K^2)")
    if config["fabmap"]["new_place"] == "sampled":
        raise ValueError("adapt_after with the sampled new place would sample it from the run's own "
                         "frames; use the mean-field new place")
    return after


def compose_bits(encoder, parts: FrameParts) -> np.ndarray:
    """The observation ``encoder`` gives a frame, from its :class:`FrameParts`.

    Equal to ``encoder.encode(image).bits`` for the image the parts came from
    (:func:`fabplace.training.observation_bits`).

    Returns
    -------
    ndarray of uint8, shape (encoder.n_bits,)
    """
    return observation_bits(encoder, parts.words, parts.raw)


def encode_frame_parts(encoder, images: Iterable, *, descriptor=None, features: bool = True, start: int = 0,
                       on_bad_image: str = "error", skipped: dict | None = None,
                       downscaled: list | None = None, prefetch: int = 0) -> Iterable[tuple]:
    """:func:`fabplace.evaluation.protocol.encode_frames`, yielding :class:`FrameParts` for the bits.

    Each image is read once: local features, visual words, raw global descriptors and the
    fused whole-image descriptor. Feed the tuples to :func:`~fabplace.evaluation.protocol.run_frames`
    with an :class:`OnlineAdaptation` as the detector.

    Yields
    ------
    tuple
        ``(parts, features, descriptor)``: FrameParts (None for a skipped image), Features
        or None, float (D,) or None.
    """
    return encode_frames(encoder, images, descriptor=descriptor, features=features, start=start,
                         on_bad_image=on_bad_image, skipped=skipped, downscaled=downscaled,
                         encode_one=_frame_parts_of, prefetch=prefetch)


def _frame_parts_of(encoder, source):
    """One image's :class:`FrameParts` (words and raw global descriptors) and local features."""
    img, info = encoder.load_image(source)
    feats = encoder.extractor.extract(img) if encoder.uses_words else None
    words = (encoder.vocabulary.transform_words(feats.descriptors) if feats is not None
             else np.zeros(0, dtype=np.int64))
    raw = tuple(encoder.compute_descriptors(img))
    return FrameParts(np.asarray(words, dtype=np.int64), raw), feats, img, info


class OnlineAdaptation:
    """An online loop-closure run whose binarizers and tree are refitted after its first N frames.

    Use it where a :class:`~fabplace.loop_closure.LoopClosureDetector` goes in
    :func:`~fabplace.evaluation.protocol.run_frames` (``process``, ``get_state``,
    ``n_frames``, ``flush``), fed by :func:`encode_frame_parts`.

    Parameters
    ----------
    models : Models
        The models of the first N frames (e.g. the shipped ones); never changed.
    config : dict
        Resolved configuration (``fabmap``, ``loop_closure``, ``descriptor``, ``sequence``).
    after : int
        N >= :func:`min_adapt_frames` (see :func:`check_adapt_after`).
    verification_store : VerificationStore, optional
        As :func:`~fabplace.evaluation.protocol.build_detector` (e.g. file-backed); it is
        kept across the adaptation (the features do not depend on the binarizers).
    verification_store_path : path-like, optional
        Where that file-backed store lives (passed to ``from_state`` when rebuilding).

    Attributes
    ----------
    models : Models
        The models in use now (adapted ones once :attr:`adapted_from_frame` is set).
    fabmap : PlaceMap
        The map in use now.
    detector : LoopClosureDetector
        The detector in use now.
    adapted_from_frame : int or None
        First frame scored with the adapted models (None: not adapted yet).
    """

    def __init__(self, models, config: dict, after: int, *, verification_store=None,
                 verification_store_path: str | os.PathLike | None = None, _detector=None, _fabmap=None):
        self.base_models = models
        self.config = config
        self.after = check_adapt_after(after, models, config)
        if self.after == 0:
            raise ValueError("OnlineAdaptation needs adapt_after >= 1; run the detector alone for 0")
        self.models = models
        self.verification_store_path = verification_store_path
        if _detector is None:
            self.fabmap = build_fabmap(models.tree, config, models.training_observations)
            self.detector = build_detector(self.fabmap, config, verification_store=verification_store)
        else:
            self.fabmap, self.detector = _fabmap, _detector
        self.adapted_from_frame: int | None = None
        # kept for the frames before N only: frame id -> FrameParts (bounded by N)
        self._kept: dict[int, FrameParts] = {}

    # -- the detector interface run_frames uses -------------------------------------------
    @property
    def n_frames(self) -> int:
        """Frames processed so far."""
        return self.detector.n_frames

    @property
    def verification_store(self):
        """The detector's verification store (None without geometric verification)."""
        return self.detector.verification_store

    def flush(self, keep: int | None = None) -> None:
        """:meth:`LoopClosureDetector.flush` of the current detector."""
        self.detector.flush(keep)

    def process(self, observation: FrameParts, *, features=None, descriptor=None,
                frame_id: int | None = None) -> LoopClosureResult:
        """Process the next frame, adapting the models first when it is frame N or later.

        Parameters
        ----------
        observation : FrameParts
            The frame's words and raw global descriptors (:func:`encode_frame_parts`).
        features, descriptor, frame_id
            As :meth:`LoopClosureDetector.process`.

        Returns
        -------
        LoopClosureResult
        """
        if not isinstance(observation, FrameParts):
            raise TypeError(f"OnlineAdaptation.process takes FrameParts (encode_frame_parts), got "
                            f"{type(observation).__name__}")
        frame_id = self.detector.n_frames if frame_id is None else int(frame_id)
        if self.adapted_from_frame is None and frame_id >= self.after:
            self._adapt(frame_id)
        bits = compose_bits(self.models.encoder, observation)
        result = self.detector.process(bits, features=features, descriptor=descriptor, frame_id=frame_id)
        if frame_id < self.after:
            self._kept[frame_id] = FrameParts(np.asarray(observation.words, dtype=np.int64).copy(),
                                              tuple(np.array(d, dtype=np.float64) for d in observation.raw))
        return result

    # -- the adaptation ---------------------------------------------------------------------
    def fitted_frames(self) -> list[int]:
        """Ids of the frames the adapted models are (or will be) fitted on, in order."""
        return sorted(f for f in self._kept if f < self.after)

    def _adapted_models(self):
        return _fit_on_kept(self.base_models, self._kept, self.after)

    def _adapt(self, frame_id: int) -> None:
        frames = self.fitted_frames()
        need = min_adapt_frames(self.base_models.encoder)
        if len(frames) < need:
            logger.warning("adaptation after frame %d not done: only %d of those frames could be encoded, "
                           "%d needed; the run keeps its models", self.after, len(frames), need)
            self.adapted_from_frame = -1
            return
        models = self._adapted_models()
        logger.info("adapting the models on frames 0..%d (%d frames): %s", self.after - 1, len(frames),
                    models.source)
        self._rebuild(models, frames)
        self.adapted_from_frame = int(frame_id)

    def _rebuild(self, models, frames: Sequence[int]) -> None:
        """Replace the detector by the one that would have run ``frames`` with ``models``."""
        old = self.detector
        arrays, params = old.get_state()
        if params["seed_batches"]:
            raise ValueError("online adaptation cannot rebuild a map seeded with add_places")
        place_frames = [int(f) for f in arrays["place_frames"]]
        pending_frames = [int(f) for f in arrays["pending_frames"]]
        if place_frames + pending_frames != list(frames):
            raise RuntimeError("online adaptation: the detector's frames differ from the kept ones")
        feats = self._features(old, arrays, params, len(place_frames))
        descs = None
        if "descriptor_matrix" in arrays:
            descs = np.vstack([arrays["descriptor_matrix"].reshape(len(place_frames), -1),
                               arrays["pending_descriptor"].reshape(len(pending_frames), -1)]) \
                if frames else None
        # the replay: a detector on the adapted tree (its own in-RAM store) sees the N frames
        shadow = build_detector(build_fabmap(models.tree, self.config, models.training_observations), self.config)
        for i, f in enumerate(frames):
            shadow.process(compose_bits(models.encoder, self._kept[f]),
                           features=None if feats is None else feats[i],
                           descriptor=None if descs is None else descs[i], frame_id=f)
        s_arrays, s_params = shadow.get_state()
        # the places' features stay where they are (same features, same order)
        s_arrays = {k: v for k, v in s_arrays.items() if not k.startswith("store_")}
        s_params["store"] = None
        if old.verification_store is not None:
            st_arrays, st_params = old.verification_store.get_state()
            s_arrays.update({f"store_{k}": v for k, v in st_arrays.items()})
            s_params["store"] = st_params
            old.verification_store.close()
        fabmap = build_fabmap(models.tree, self.config, models.training_observations)
        self.detector = LoopClosureDetector.from_state(s_arrays, s_params, fabmap,
                                                       verification_store_path=self.verification_store_path)
        self.fabmap, self.models = fabmap, models

    @staticmethod
    def _features(det, arrays, params, n_places) -> list | None:
        """Local features of every place and queued frame (None without verification)."""
        if not det.geometric_verification:
            return None
        out = [det.verification_store.get(j) for j in range(n_places)]
        has = np.asarray(arrays["pending_has_features"], dtype=bool)
        if has.size and not has.all():
            raise RuntimeError("online adaptation: queued frames without features under verification")
        if has.size:
            ptr = arrays["pending_kp_indptr"]
            for j in range(has.size):
                a, b = int(ptr[j]), int(ptr[j + 1])
                out.append(Features(arrays["pending_keypoints"][a:b], arrays["pending_descriptors"][a:b],
                                    bool(params["pending_features_binary"])))
        return out

    def finish(self) -> None:
        """Call at the end of the run: warns when the run ended before frame N."""
        if self.adapted_from_frame is None:
            logger.warning("--adapt-after %d: the run ended after %d frames, before frame %d; it kept its "
                           "models", self.after, self.detector.n_frames, self.after)

    def report(self) -> dict[str, Any]:
        """What was used, for ``summary.json`` / ``metrics.json["adaptation"]``."""
        applied = self.adapted_from_frame is not None and self.adapted_from_frame >= 0
        out = {"after": self.after, "applied": bool(applied), "fitted_on_frames": [0, self.after],
               "n_frames_fitted": len(self.fitted_frames()) if applied else 0,
               "adapted_from_frame": self.adapted_from_frame if applied else None,
               "base_models": self.base_models.source,
               "models": self.models.source}
        if applied:
            out.update({k: v for k, v in (self.models.adaptation or {}).items() if k in ("kept", "refitted")})
        else:
            out["reason"] = ("the run ended before frame N" if self.adapted_from_frame is None else
                             "too few of the first N frames could be encoded")
        return out

    # -- checkpoints ----------------------------------------------------------------------
    def get_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The detector's state plus the kept frames (:meth:`LoopClosureDetector.get_state`)."""
        arrays, params = self.detector.get_state()
        frames = sorted(self._kept)
        arrays["adapt_frames"] = np.array(frames, dtype=np.int64)
        words = [self._kept[f].words for f in frames]
        arrays["adapt_words_indptr"] = np.concatenate([[0], np.cumsum([w.size for w in words])]).astype(np.int64)
        arrays["adapt_words"] = np.concatenate(words).astype(np.int64) if words else np.zeros(0, np.int64)
        for k in range(len(self.base_models.encoder.groups)):
            rows = [self._kept[f].raw[k] for f in frames]
            arrays[f"adapt_raw{k}"] = np.vstack(rows) if rows else np.zeros((0, 0))
        params = dict(params)
        params["online_adaptation"] = {"after": self.after, "adapted_from_frame": self.adapted_from_frame}
        return arrays, params


def _fit_on_kept(models, kept: dict, after: int):
    """The models refitted on the kept frames before ``after`` (in frame order)."""
    frames = sorted(f for f in kept if f < after)
    return fit_models_to_frames(models, [kept[f].words for f in frames], [kept[f].raw for f in frames],
                                what=f"first {after} frames of the run")


def _kept_from_state(arrays: dict, n_groups: int) -> dict[int, FrameParts]:
    frames = np.asarray(arrays["adapt_frames"], dtype=np.int64)
    ptr = np.asarray(arrays["adapt_words_indptr"], dtype=np.int64)
    words = np.asarray(arrays["adapt_words"], dtype=np.int64)
    raws = [np.asarray(arrays[f"adapt_raw{k}"], dtype=np.float64) for k in range(n_groups)]
    n = frames.size
    if ptr.shape != (n + 1,) or ptr[0] != 0 or ptr[-1] != words.size or any(r.shape[0] != n for r in raws):
        raise FormatError("online adaptation state: the kept frames are inconsistent")
    return {int(f): FrameParts(words[ptr[i]: ptr[i + 1]].copy(), tuple(r[i].copy() for r in raws))
            for i, f in enumerate(frames)}


def load_adapted_checkpoint(path, models, config: dict, after: int, fingerprint: dict, *,
                            verification_store_path=None, extra: dict | None = None
                            ) -> tuple[OnlineAdaptation, list[LoopClosureResult]]:
    """Resume an adapted online run from :func:`~fabplace.evaluation.protocol.save_run_checkpoint`.

    A checkpoint taken after the adaptation point refits the adapted models from the kept
    frames (the fit is deterministic), so the map is rebuilt on the same tree.

    Returns
    -------
    adaptation : OnlineAdaptation
    results : list of LoopClosureResult

    Raises
    ------
    FormatError
        Not a checkpoint of an adapted run with this N, or inconsistent.
    """
    from ..io import load_npz
    from .protocol import RUN_CHECKPOINT_KIND, RUN_CHECKPOINT_VERSION, load_run_checkpoint

    arrays, header = load_npz(path, RUN_CHECKPOINT_KIND, max_version=RUN_CHECKPOINT_VERSION)
    state = (header.get("params") or {}).get("detector", {}).get("online_adaptation")
    if state is None or int(state.get("after", -1)) != int(after):
        raise FormatError(f"{path} is not a checkpoint of a run with --adapt-after {after}; resume with the "
                          "same options, or delete it to start again")
    d_arrays = {k[len("detector_"):]: v for k, v in arrays.items() if k.startswith("detector_")}
    kept = _kept_from_state(d_arrays, len(models.encoder.groups))
    adapted_from = state.get("adapted_from_frame")
    current = models
    if adapted_from is not None and int(adapted_from) >= 0:
        current = _fit_on_kept(models, kept, int(after))
    fabmap = build_fabmap(current.tree, config, current.training_observations)
    detector, results = load_run_checkpoint(path, fabmap, fingerprint, verification_store_path=verification_store_path,
                                            extra=extra)
    run = OnlineAdaptation(models, config, after, verification_store_path=verification_store_path,
                           _detector=detector, _fabmap=fabmap)
    run.models, run._kept = current, kept
    run.adapted_from_frame = None if adapted_from is None else int(adapted_from)
    return run, results


def evaluate_sequence_adapted(dataset, models, settings, observations: tuple | None = None):
    """:func:`fabplace.evaluation.runners.evaluate_sequence` with ``adaptation.after = N``.

    The frames are run online through an :class:`OnlineAdaptation`; frames ``0 .. N-1`` are
    scored with ``models``, the rest with the models refitted on those frames. Scored as the
    plain runner scores (tolerant and strict); ``metrics["adaptation"]`` and
    ``metrics["models"]`` say what was used.

    Parameters
    ----------
    dataset : Dataset
        Of kind ``"sequence"``.
    models : Models
    settings : EvaluationSettings
    observations : tuple, optional
        Not supported (precomputed observations have no raw descriptors to refit on).

    Returns
    -------
    Evaluation
    """
    import time

    from .protocol import run_frames
    from .runners import align_places_to_frames, score_sequence_run

    if observations is not None:
        raise ValueError("adaptation.after needs the images (raw descriptors), not precomputed observations")
    config, lc = settings.config, settings.config["loop_closure"]
    after = int(config["adaptation"]["after"])
    images = dataset.map_images
    base = models if settings.encoder is models.encoder else _with_encoder(models, settings.encoder)
    run = OnlineAdaptation(base, config, after)
    skipped: dict[int, str] = {}
    t0 = time.perf_counter()
    frames = list(encode_frame_parts(base.encoder, images, descriptor=settings.descriptor,
                                     features=True, on_bad_image=settings.on_bad_image, skipped=skipped))
    enc_ms = (time.perf_counter() - t0) * 1e3 / max(len(images), 1)
    feats = [f for _, f, _ in frames]
    gv = lc["geometric_verification"]
    results = run_frames(run, ((p, f if gv else None, d) for p, f, d in frames), total=len(frames),
                         keep_log_posterior=True, progress=settings.progress)
    run.finish()
    if skipped:
        results = align_places_to_frames(results, run.fabmap.place_frames_)
    return score_sequence_run(dataset, settings, results, features=feats, encode_ms=enc_ms, skipped=skipped,
                              extra_metrics={"models": run.models.source, "adaptation": run.report()},
                              encoder=base.encoder)


def _with_encoder(models, encoder):
    """``models`` with another encoder object (e.g. at another working resolution)."""
    import dataclasses

    return dataclasses.replace(models, encoder=encoder)
