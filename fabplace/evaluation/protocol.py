"""The evaluation protocols: online loop closure over a sequence, localisation of a query
traverse against a reference traverse. Both write the same family of outputs."""
from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from ..fabmap import FabMap
from ..io import save_npz
from ..maps import VARIANTS, make_map  # VARIANTS: the registry's names, re-exported here
from ..loop_closure import LoopClosureDetector, LoopClosureResult
from ..progress import progress_bar
# the scorers lived here: kept importable from their old home (scripts, notebooks)
from .scores import (  # noqa: F401
    SequenceScores,
    TraverseScores,
    sequence_metrics,
    traverse_metrics,
)

logger = logging.getLogger(__name__)


def build_fabmap(tree, config: dict, training_observations: np.ndarray | None = None):
    """Make an empty place map from the ``fabmap`` section of a configuration.

    A thin wrapper of :func:`fabplace.maps.make_map` (the variant registry, :data:`VARIANTS`).

    Parameters
    ----------
    tree : ChowLiuTree
    config : dict
        Full configuration (see :data:`fabplace.config.DEFAULT_CONFIG`).
    training_observations : ndarray of shape (n_train, n_bits), optional
        Needed by the sampled new-place model; must not contain the map's frames.

    Returns
    -------
    FabMap, FabMap2, FabMapLUT or FabMapFBO
        As ``fabmap.variant`` names it.
    """
    f = config["fabmap"]
    variant = f.get("variant", "fabmap1")
    if variant not in VARIANTS:
        raise ValueError(f"fabmap.variant must be one of {VARIANTS}, got {variant!r}")
    fm = make_map(
        variant,
        tree,
        p_obs_given_exists=f["p_obs_given_exists"],
        p_obs_given_absent=f["p_obs_given_absent"],
        model=f["model"],
        new_place=f["new_place"],
        n_samples=f["n_samples"],
        smoothing=f["smoothing"],
        random_state=config.get("random_state", 0),
    )
    if f["new_place"] == "sampled":
        if training_observations is None:
            raise ValueError("new_place='sampled' needs training observations disjoint from the map")
        fm.add_training(training_observations)
    return fm


#: Descriptor weight when ``descriptor.weight`` is None, per protocol. Against a reference
#: map: w = 2, the weight with the largest worst-case gain over the thumbnail baseline on the
#: shared traverse sets (top-1 / baseline: corridor 2.10 and nordland 2.67 at w = 2, 2.20 and
#: 1.81 at w = 1, 2.10 and 0.81 at w = 0.5). Loop closure within one run: FAB-MAP alone, since
#: the fused descriptor lowered lip6-outdoor's recall at 100 % precision from 0.922 to 0.892
#: (w = 0.5) and 0.758 (w = 1). See docs/generalisation.md.
AUTO_DESCRIPTOR_WEIGHT = {"traverses": 2.0, "sequence": 0.0}


def descriptor_weight(config: dict, kind: str) -> float:
    """The fusion weight of the ``descriptor`` section for a protocol (``"traverses"``, ``"sequence"``)."""
    d = config["descriptor"]
    if d["name"] in (None, "none"):
        return 0.0
    if d["weight"] is None:
        return AUTO_DESCRIPTOR_WEIGHT[kind]
    w = float(d["weight"])
    if not (np.isfinite(w) and w >= 0):
        raise ValueError(f"descriptor.weight must be >= 0 (or none = by protocol), got {d['weight']!r}")
    return w


def build_descriptor(config: dict, kind: str):
    """The whole-image descriptor fused with FAB-MAP for a protocol, or None when its weight is 0."""
    d = config["descriptor"]
    if descriptor_weight(config, kind) == 0:
        return None
    from ..descriptors import make_descriptor

    return make_descriptor(d["name"], **d.get("params", {}))


def sequence_velocities(config: dict) -> np.ndarray:
    """Velocities of the ``sequence`` section (forward only unless ``reverse``)."""
    from ..sequence import default_velocities

    return default_velocities(reverse=bool(config["sequence"]["reverse"]))


def build_detector(fabmap: FabMap, config: dict, *, verification_store=None) -> LoopClosureDetector:
    """A :class:`LoopClosureDetector` from the ``loop_closure``, ``descriptor`` and
    ``sequence`` sections of a configuration.

    ``verification_store`` (a :class:`~fabplace.verification_store.VerificationStore`, e.g.
    file-backed for long runs) is passed on; default: the detector's in-RAM store."""
    lc = config["loop_closure"]
    d = config["descriptor"]
    seq = config["sequence"]
    return LoopClosureDetector(
        fabmap,
        window=lc["window"],
        threshold=lc["threshold"],
        geometric_verification=lc["geometric_verification"],
        min_inliers=lc["min_inliers"],
        max_false_alarms=lc.get("max_false_alarms"),
        geometric_evidence=lc.get("geometric_evidence", True),
        pruned_search=lc.get("pruned_search", False),
        ratio=lc["ratio"],
        verify_top_k=lc["verify_top_k"],
        lazy_verification=lc.get("lazy_verification", False),
        consistency=lc["consistency"],
        consistency_tolerance=lc["consistency_tolerance"],
        motion_model=lc["motion_model"],
        p_new_place=lc["p_new_place"],
        motion_bias=lc["motion_bias"],
        random_state=config.get("random_state", 0),
        descriptor_weight=descriptor_weight(config, "sequence"),
        similarity=d["similarity"],
        sequence_length=int(seq["length"]),
        sequence_velocities=sequence_velocities(config),
        sequence_temperature=float(seq["temperature"]),
        sequence_contrast_window=seq["contrast_window"],
        sequence_contrast=seq["contrast"],
        verification_store=verification_store,
    )


def skipped_result(frame: int) -> LoopClosureResult:
    """The result recorded for a frame that was skipped (unreadable or unusable image).

    The frame keeps its id; it was not compared with the map and never joins it. Marked by
    ``n_places == -1`` (:func:`is_skipped`), with NaN probabilities, no best place and a
    ``-inf`` score, so every metric counts it as a miss.
    """
    return LoopClosureResult(frame=int(frame), best_place=-1, best_frame=-1, probability=float("nan"),
                             new_place_probability=float("nan"), log_odds=-np.inf, score=-np.inf,
                             accepted=False, n_places=-1)


def is_skipped(result: LoopClosureResult) -> bool:
    """True for the placeholder of a skipped frame (:func:`skipped_result`)."""
    return result.n_places < 0


def run_sequence(
    detector: LoopClosureDetector,
    observations: np.ndarray,
    features: Sequence | None = None,
    *,
    descriptors: np.ndarray | None = None,
    progress: bool = False,
    skipped=None,
) -> list[LoopClosureResult]:
    """Feed a sequence of observations (capture order) through ``detector``.

    Parameters
    ----------
    observations : ndarray of uint8, shape (n_frames, n_bits)
    features : sequence of Features, optional
        Needed for geometric verification.
    descriptors : ndarray of shape (n_frames, D), optional
        Whole-image descriptors, needed when the detector fuses them.
    skipped : collection of int, optional
        Frames to leave out (images that could not be encoded): each gets
        :func:`skipped_result`, keeps its frame id and is never added to the map. Places
        are then not frame indices: map a result's ``log_posterior`` column ``j + 1`` to
        ``fabmap.place_frames_[j][0]``.

    Returns
    -------
    list of LoopClosureResult, one per frame

    See Also
    --------
    run_frames : the same one frame at a time from an iterator, with checkpoints (long runs).
    """
    skip = set() if skipped is None else {int(i) for i in skipped}
    frames = ((None, None, None) if i in skip else
              (observations[i], None if features is None else features[i],
               None if descriptors is None else descriptors[i]) for i in range(len(observations)))
    return run_frames(detector, frames, total=len(observations), progress=progress,
                      keep_log_posterior=True)


def _observation_of(encoder, source):
    """``encode_frames``'s default per-image step: the observation bits and local features."""
    obs, img, info = encoder.encode_image(source)
    return obs.bits, obs.features, img, info


def _prefetched(encoder, items: Iterable, depth: int) -> Iterator[tuple]:
    """``(item, future)`` pairs, each future reading the item's pixels in a background thread.

    The reads run ``depth`` items ahead of the consumer, in order, on one worker thread, so
    decoding the next frame (PNG, JPEG, a bag message) overlaps the extraction and FAB-MAP
    of this one: OpenCV's decoders release the GIL. The source itself is advanced here, in
    the consumer's thread (a video is decoded by its iterator, as without prefetching). At
    most ``depth + 1`` decoded frames are held; closing the generator cancels the reads not
    yet started and waits for the one running.
    """
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    from ..frame_sources import Frame

    def read(p):
        return encoder.load_image(p.load() if isinstance(p, Frame) else p)

    it = iter(items)
    pending: deque = deque()
    with ThreadPoolExecutor(1, thread_name_prefix="fabplace-decode") as pool:
        try:
            while True:
                while len(pending) <= depth:
                    try:
                        p = next(it)
                    except StopIteration:
                        break
                    pending.append((p, pool.submit(read, p)))
                if not pending:
                    return
                yield pending.popleft()
        finally:
            for _, future in pending:
                future.cancel()


def encode_frames(encoder, images: Sequence, *, descriptor=None, features: bool = True,
                  start: int = 0, on_bad_image: str = "error", skipped: dict | None = None,
                  downscaled: list | None = None, encode_one=None, prefetch: int = 0) -> Iterable[tuple]:
    """Encode images one at a time, for :func:`run_frames` (nothing is kept afterwards).

    Each image is read once; its observation, local features and whole-image descriptor are
    the same as :meth:`ObservationEncoder.encode_many` and ``compute_descriptors`` give.

    Parameters
    ----------
    encoder : ObservationEncoder
    images : sequence of paths or arrays, or iterable of :class:`~fabplace.frame_sources.Frame`
        Frames (of a folder, video or bag) are decoded one at a time by ``Frame.load``;
        an iterator is consumed lazily.
    descriptor : object with ``compute(image)``, optional
        The whole-image descriptor fused by the detector.
    features : bool, default True
        Yield the local features (False: None, when nothing verifies against them).
    start : int, default 0
        First image to encode (a resumed run).
    on_bad_image : {"error", "skip"}, default "error"
        ``"error"``: an image that cannot be read or encoded raises
        :class:`~fabplace.exceptions.ImageError` naming it. ``"skip"``: log a warning
        naming it and yield ``(None, None, None)``, which :func:`run_frames` records as a
        skipped frame.
    skipped : dict, optional
        Receives ``{image index: reason}`` for every image skipped.
    downscaled : list, optional
        Receives the index of every image shrunk to the working resolution.
    encode_one : callable, optional
        ``encode_one(encoder, source) -> (payload, features, image, info)``: what is made of
        one image (default: its observation bits and local features). The bad-image policy,
        the descriptor and the bookkeeping above are the same whatever it yields.
    prefetch : int, default 0
        Read (decode) this many images ahead in a background thread, so reading overlaps
        encoding; 0 reads each image when it is encoded. The yields, the skipped images and
        their reasons are the same either way (tests/test_prefetch.py).

    Yields
    ------
    tuple
        ``(bits, features, descriptor)``: uint8 (n_bits,) (or ``encode_one``'s payload),
        Features or None, float (D,) or None.
        Images are read at the encoder's working resolution (``encoder.max_side``).
    """
    import itertools

    import cv2

    from ..encoder import BAD_IMAGE_POLICIES, bad_image_reason, descriptor_input
    from ..exceptions import FabplaceError, ImageError
    from ..frame_sources import Frame

    if on_bad_image not in BAD_IMAGE_POLICIES:
        raise ValueError(f"on_bad_image must be one of {BAD_IMAGE_POLICIES}, got {on_bad_image!r}")
    prefetch = int(prefetch)
    if prefetch < 0:
        raise ValueError(f"prefetch must be >= 0 images, got {prefetch}")
    items = itertools.islice(images, start, None)
    sources = _prefetched(encoder, items, prefetch) if prefetch else ((p, None) for p in items)
    try:
        for k, (p, read) in enumerate(sources):
            frame = p if isinstance(p, Frame) else None
            try:
                # a frame's pixels are decoded here (or their read's error raised here, when it
                # was read ahead), so a bad one meets the bad-image policy too
                if read is None:
                    payload, feats, img, info = (encode_one or _observation_of)(
                        encoder, p if frame is None else frame.load())
                else:
                    img, info = read.result()  # the stored and working sizes of the file
                    payload, feats, img, _ = (encode_one or _observation_of)(encoder, img)
                desc = None if descriptor is None else descriptor.compute(descriptor_input(descriptor, img))
            except (FabplaceError, ValueError, cv2.error) as exc:
                reason = bad_image_reason(p if frame is None else frame.label, start + k, exc)
                if on_bad_image == "error":
                    raise ImageError(reason) from exc
                logger.warning("skipping a bad image: %s", reason)
                if skipped is not None:
                    skipped[start + k] = reason
                yield None, None, None
                continue
            if downscaled is not None and info.downscaled:
                downscaled.append(start + k)
            yield payload, (feats if features else None), desc
    finally:
        # an error or an early close ends the read-ahead thread now, not when the
        # generator is collected (a traceback kept by the caller would keep it alive)
        if prefetch:
            sources.close()


def run_frames(
    detector: LoopClosureDetector,
    frames: Iterable[tuple],
    *,
    start: int = 0,
    total: int | None = None,
    results: list[LoopClosureResult] | None = None,
    keep_log_posterior: bool = False,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[LoopClosureDetector, list], None] | None = None,
    progress: bool = False,
) -> list[LoopClosureResult]:
    """Feed frames from an iterator through ``detector``, one at a time, with checkpoints.

    Parameters
    ----------
    detector : LoopClosureDetector
    frames : iterable of (bits, features, descriptor)
        E.g. :func:`encode_frames`; consumed lazily, so nothing but the detector's state
        grows with the run. ``bits`` None marks a skipped frame: it gets
        :func:`skipped_result` and the detector never sees it.
    start : int, default 0
        Frame id of the first frame (a resumed run continues the numbering).
    total : int, optional
        Number of frames in the whole run (progress bar only).
    results : list of LoopClosureResult, optional
        Results of the frames before ``start`` (a resumed run); appended to and returned.
    keep_log_posterior : bool, default False
        Keep each result's ``log_posterior`` (shape (1 + n_places,)). That is O(n_frames^2)
        memory in all, so only for evaluation-sized runs; otherwise it is dropped.
    checkpoint_every : int, default 0
        Call ``on_checkpoint(detector, results)`` after every this many frames (0 = never).
    on_checkpoint : callable, optional
        Saves a checkpoint (e.g. :func:`save_run_checkpoint`).
    progress : bool

    Returns
    -------
    list of LoopClosureResult, one per frame of the whole run
    """
    import dataclasses

    every = int(checkpoint_every)
    if every < 0:
        raise ValueError(f"checkpoint_every must be >= 0 frames, got {checkpoint_every}")
    out = [] if results is None else results
    i = int(start)
    remaining = None if total is None else max(int(total) - int(start), 0)
    for bits, feats, desc in progress_bar(frames, enabled=progress, desc="loop closure", total=remaining):
        if bits is None:
            r = skipped_result(i)
        else:
            r = detector.process(bits, features=feats, descriptor=desc, frame_id=i)
        if not keep_log_posterior:
            r = dataclasses.replace(r, log_posterior=None)
        out.append(r)
        i += 1
        if every and on_checkpoint is not None and (i - start) % every == 0:
            on_checkpoint(detector, out)
    return out


RUN_CHECKPOINT_KIND = "run_checkpoint"
RUN_CHECKPOINT_VERSION = 1

# LoopClosureResult fields saved as columns (log_posterior is not: O(n^2))
_RESULT_COLUMNS = {
    "frame": np.int64, "best_place": np.int64, "best_frame": np.int64, "probability": np.float64,
    "new_place_probability": np.float64, "log_odds": np.float64, "score": np.float64,
    "accepted": bool, "n_places": np.int64, "inference_ms": np.float64,
}


#: Version of :func:`run_fingerprint`'s digests (2: the encoder part includes the binarisers).
FINGERPRINT_SCHEME = 2


#: (section, key) of configuration settings that do not change a run's results, only its
#: speed: :func:`run_fingerprint` leaves them out (tests/test_prefetch.py).
SPEED_ONLY_SETTINGS = frozenset({("image", "prefetch")})


def run_fingerprint(images: Sequence, models, config: dict) -> dict[str, Any]:
    """What a checkpoint of an online run belongs to: the images, the models, the configuration.

    Parameters
    ----------
    images : sequence of paths
        In processing order; compared by file name (the folder may move).
    models : Models
        Encoder, tree and training observations.
    config : dict
        The resolved configuration the run uses.

    Returns
    -------
    dict
        JSON-serialisable: ``scheme`` (:data:`FINGERPRINT_SCHEME`), ``n_images``,
        ``first_image``, ``last_image`` and SHA-256 digests ``images``, ``models`` and ``config``
        (without :data:`SPEED_ONLY_SETTINGS`).
    """
    names = [Path(p).name for p in images]
    h = hashlib.sha256()
    # the encoder's own fingerprint covers its binarisers' fitted states too (scheme 2):
    # two bundles that differ only in their binarisers give different bits
    h.update(models.encoder.fingerprint().encode())
    tree = models.tree
    for a in (tree.parent_, tree.p_, tree.p_given_parent_present_, tree.p_given_parent_absent_):
        h.update(np.ascontiguousarray(a).tobytes())
    X = models.training_observations
    if X is not None:
        h.update(np.asarray(X.shape, dtype=np.int64).tobytes())
        h.update(np.ascontiguousarray(X, dtype=np.uint8).tobytes())

    def digest(text: str) -> str:
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    # settings that change how fast a run goes, never what it finds, are left out: a run may
    # resume with another value (and checkpoints made before such a key existed still match)
    decisive = {section: {k: v for k, v in values.items() if (section, k) not in SPEED_ONLY_SETTINGS}
                if isinstance(values, dict) else values for section, values in config.items()}
    return {
        "scheme": FINGERPRINT_SCHEME,
        "n_images": len(names), "first_image": names[0] if names else None,
        "last_image": names[-1] if names else None,
        "images": digest("\n".join(names)), "models": h.hexdigest(),
        "config": digest(json.dumps(decisive, sort_keys=True, default=str)),
    }


def save_run_checkpoint(path: str | os.PathLike, detector: LoopClosureDetector,
                        results: Sequence[LoopClosureResult], fingerprint: dict, *,
                        extra: dict | None = None) -> Path:
    """Save an online run so far atomically: detector state, results, what it belongs to.

    Parameters
    ----------
    path : path-like
        ``.npz`` destination (written to a temporary file, then renamed).
    detector : LoopClosureDetector
        Its verification store, if file-backed, is synced first and referenced.
    results : sequence of LoopClosureResult
        One per frame processed (``log_posterior`` is not saved).
    fingerprint : dict
        :func:`run_fingerprint` of the run.
    extra : dict, optional
        JSON-serialisable notes of the caller (e.g. why frames were skipped), given back by
        :func:`load_run_checkpoint`.

    Returns
    -------
    Path
    """
    d_arrays, d_params = detector.get_state()
    arrays = {f"detector_{k}": v for k, v in d_arrays.items()}
    for name, dtype in _RESULT_COLUMNS.items():
        arrays[f"result_{name}"] = np.array([getattr(r, name) for r in results], dtype=dtype)
    arrays["result_consistent"] = np.array([-1 if r.consistent is None else int(r.consistent)
                                            for r in results], dtype=np.int8)
    geo = [r.geometric for r in results]
    arrays["result_geometric"] = np.array(
        [[-1, 0, 0] if g is None else [int(g.accepted), g.n_matches, g.n_inliers] for g in geo],
        dtype=np.int64).reshape(-1, 3)
    arrays["result_inlier_ratio"] = np.array([np.nan if g is None else g.inlier_ratio for g in geo])
    params = {"detector": d_params, "fingerprint": dict(fingerprint), "n_frames_done": len(results),
              "extra": dict(extra or {})}
    return save_npz(path, RUN_CHECKPOINT_KIND, arrays, format_version=RUN_CHECKPOINT_VERSION, params=params)


def load_run_checkpoint(path: str | os.PathLike, fabmap, fingerprint: dict, *,
                        verification_store_path: str | os.PathLike | None = None,
                        extra: dict | None = None,
                        ) -> tuple[LoopClosureDetector, list[LoopClosureResult]]:
    """Read a checkpoint of :func:`save_run_checkpoint` for this run and rebuild the detector.

    Parameters
    ----------
    path : path-like
    fabmap : FabMap or variant
        A freshly built, empty map (as the run built it).
    fingerprint : dict
        :func:`run_fingerprint` of the run to resume; must equal the checkpoint's.
    verification_store_path : path-like, optional
        Where the file-backed verification store now is.
    extra : dict, optional
        Receives the ``extra`` notes saved with the checkpoint.

    Returns
    -------
    detector : LoopClosureDetector
    results : list of LoopClosureResult
        Of the frames processed before the checkpoint (``log_posterior`` None).

    Raises
    ------
    FormatError
        Missing, corrupt or inconsistent checkpoint, or one of another run (the message says
        whether the images, the models or the configuration differ).
    """
    from ..exceptions import FormatError
    from ..geometry import GeometricCheck
    from ..io import load_npz

    arrays, header = load_npz(path, RUN_CHECKPOINT_KIND, max_version=RUN_CHECKPOINT_VERSION,
                              required=tuple(f"result_{k}" for k in _RESULT_COLUMNS))
    params = header["params"]
    saved = params.get("fingerprint", {})
    if saved.get("scheme", 1) != fingerprint["scheme"]:
        raise FormatError(f"{path} was written by another fabplace version (fingerprint scheme "
                          f"{saved.get('scheme', 1)}, now {fingerprint['scheme']}), so it cannot be checked "
                          "against this run; delete it to start again")
    if saved.get("images") != fingerprint["images"]:
        raise FormatError(f"{path} belongs to another image list ({saved.get('n_images')} images "
                          f"{saved.get('first_image')}..{saved.get('last_image')}; now "
                          f"{fingerprint['n_images']} images {fingerprint['first_image']}.."
                          f"{fingerprint['last_image']}); resume with the same images, or delete it to start again")
    for what in ("models", "config"):
        if saved.get(what) != fingerprint[what]:
            raise FormatError(f"{path} was made with other {'models' if what == 'models' else 'settings'} "
                              f"(the {what} differ); resume with the same ones, or delete it to start again")
    d_arrays = {k[len("detector_"):]: v for k, v in arrays.items() if k.startswith("detector_")}
    try:
        detector = LoopClosureDetector.from_state(d_arrays, params["detector"], fabmap,
                                                  verification_store_path=verification_store_path)
    except FormatError as exc:
        raise FormatError(f"{path}: {exc}") from exc
    except ValueError as exc:
        raise FormatError(f"{path}: cannot rebuild the detector ({exc})") from exc
    cols = {k: arrays[f"result_{k}"] for k in _RESULT_COLUMNS}
    n = int(params.get("n_frames_done", -1))
    geo, ratio, cons = arrays.get("result_geometric"), arrays.get("result_inlier_ratio"), arrays.get("result_consistent")
    if any(c.shape != (n,) for c in cols.values()) or geo is None or geo.shape != (n, 3) \
            or ratio is None or ratio.shape != (n,) or cons is None or cons.shape != (n,) \
            or n - int(np.count_nonzero(cols["n_places"] < 0)) != detector.n_frames:  # skipped frames
        raise FormatError(f"{path}: the saved results do not match the detector state")
    results = []
    for i in range(n):
        g = None if geo[i, 0] < 0 else GeometricCheck(int(geo[i, 1]), int(geo[i, 2]), bool(geo[i, 0]),
                                                       float(ratio[i]))
        kw = {k: (bool(v[i]) if dt is bool else int(v[i]) if dt is np.int64 else float(v[i]))
              for (k, dt), v in zip(_RESULT_COLUMNS.items(), cols.values())}
        results.append(LoopClosureResult(**kw, geometric=g,
                                         consistent=None if cons[i] < 0 else bool(cons[i])))
    if extra is not None:
        extra.update(params.get("extra", {}))
    return detector, results


def rescore_traverse(
    log_likelihood: np.ndarray,
    config: dict,
    *,
    map_descriptors: np.ndarray | None = None,
    query_descriptors: np.ndarray | None = None,
    circular_width: int | None = None,
) -> np.ndarray:
    """Add descriptor evidence and sequence matching to a traverse's FAB-MAP log-likelihoods.

    The queries are taken in capture order and each row only uses rows before it, exactly
    as an online run with the same map would (the sequence step is
    :class:`fabplace.sequence.SequenceMatcher`, pushed row by row).

    Parameters
    ----------
    log_likelihood : ndarray of shape (n_query, 1 + n_map)
        Column 0 = new place.
    config : dict
        Uses the ``descriptor`` and ``sequence`` sections.
    map_descriptors, query_descriptors : ndarray of shape (n, D), optional
        Needed when the descriptor is fused.
    circular_width : int, optional
        The descriptors are images of this many columns (thumbnails of 360-degree
        panoramas): with the "sad" similarity, compare them at their best circular column
        shift (:func:`fabplace.fusion.similarity_matrix`'s ``"sad_circular"``).

    Returns
    -------
    ndarray of shape (n_query, 1 + n_map)
    """
    from ..fusion import fuse_descriptor_similarity, similarity_matrix
    from ..sequence import SequenceMatcher

    ll = np.asarray(log_likelihood, dtype=np.float64)
    d = config["descriptor"]
    w = descriptor_weight(config, "traverses")
    if w > 0:
        if map_descriptors is None or query_descriptors is None:
            raise ValueError("descriptor fusion needs the map's and the queries' descriptors")
        circular = circular_width is not None and d["similarity"] == "sad"
        sim = similarity_matrix(query_descriptors, map_descriptors,
                                similarity="sad_circular" if circular else d["similarity"],
                                width=circular_width if circular else None)
        ll = fuse_descriptor_similarity(ll, sim, w)
    seq = config["sequence"]
    if int(seq["length"]) > 0:
        matcher = SequenceMatcher(int(seq["length"]), velocities=sequence_velocities(config),
                                  temperature=float(seq["temperature"]),
                                  contrast_window=seq["contrast_window"], contrast=seq["contrast"])
        ll = np.vstack([matcher.push(row) for row in ll]) if len(ll) else ll
    return ll


def localize_traverse(
    fabmap: FabMap,
    map_observations: np.ndarray,
    query_observations: np.ndarray,
    *,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Build a map from the reference run and compare every query with it (no insertion).

    :func:`fabplace.batch.compare_to_map` once the reference run is in the empty map.

    Returns
    -------
    log_likelihood : ndarray of shape (n_query, 1 + n_map)
        Column 0 = new place, column j + 1 = reference image j.
    ms_per_query : ndarray of shape (n_query,)
        Wall time of each query's comparison and posterior.
    """
    from ..batch import compare_to_map

    if fabmap.n_places:
        raise ValueError("localize_traverse needs an empty map")
    fabmap.add(map_observations, frame_ids=list(range(len(map_observations))))
    if len(query_observations) == 0:
        return np.zeros((0, 1 + fabmap.n_places)), np.zeros(0)
    result = compare_to_map(fabmap, query_observations, progress=progress)
    return result.log_likelihood, result.compare_seconds * 1e3
