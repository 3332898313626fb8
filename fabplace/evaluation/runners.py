"""One runner per dataset kind: a dataset and its settings in, a typed :class:`Evaluation` out.

The runners compute; they write nothing (:func:`fabplace.evaluation.outputs.write_evaluation`
does). :func:`fabplace.evaluation.run.evaluate_dataset` chooses the runner by the dataset's
kind (:data:`RUNNERS`), adds what is common to both (baseline, route check) and writes.

- ``sequence``: every frame is localised online against the frames older than the window,
  then queued for insertion (:class:`~fabplace.loop_closure.LoopClosureDetector`).
- ``traverses``: the reference run is the map; each query is localised without being added,
  then rescored (descriptor fusion, causal sequence matching) and verified.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..config import ConfigError
from ..encoder import EncodedImages
from ..frame_datasets import frame_timestamps
from ..geometry import verify_candidates
from ..images import DEFAULT_MAX_SIDE, check_max_side, looks_panoramic, read_image_info
from ..posterior import top_k
from .metrics import PRCurve, dilate_ground_truth, recall_at_k
from .protocol import (
    build_detector,
    build_fabmap,
    is_skipped,
    localize_traverse,
    rescore_traverse,
    run_sequence,
)
from .scores import sequence_metrics, traverse_metrics

logger = logging.getLogger(__name__)

__all__ = ["EvaluationSettings", "Evaluation", "evaluate_sequence", "evaluate_traverses", "RUNNERS",
           "compute_descriptors", "verify_traverse"]


@dataclass(frozen=True)
class EvaluationSettings:
    """What a runner needs besides the dataset: resolved once by ``evaluate_dataset``.

    Attributes
    ----------
    config : dict
        Validated configuration (geometric verification already off without local features).
    encoder : ObservationEncoder
        At the working resolution ``max_side``.
    descriptor : object with ``compute(image)`` or None
        The whole-image descriptor fused with FAB-MAP (None: weight 0).
    method : str
        Label of the method in tables.
    tolerance : int
        Match tolerance in frames (>= 0).
    recall_at : tuple of int
        K of the reported Recall@K.
    max_side : int
        Working resolution of image files (0 = none).
    on_bad_image : {"error", "skip"}
    progress : bool
    posterior_matrix : bool
        Keep the (n_queries, n_places) posterior for the plot (O(n^2) memory).
    """

    config: dict
    encoder: Any
    descriptor: Any
    method: str
    tolerance: int
    recall_at: tuple[int, ...]
    max_side: int
    on_bad_image: str = "error"
    progress: bool = False
    posterior_matrix: bool = True


@dataclass
class Evaluation:
    """The outcome of one protocol run, ready to be written.

    Attributes
    ----------
    kind : {"sequence", "traverses"}
    metrics : dict
        Figures of the run (the protocol's part of ``metrics.json``).
    rows : list of dict
        Rows of the summary table (``metrics.csv`` / ``metrics.md``).
    detections : list of dict
        One row per query (``detections.csv``).
    skipped_images : list of dict
        Images left out (``run``, ``index``, ``image``, ``reason``).
    curves : dict of str to PRCurve
        Precision-recall curves to plot, by label.
    posterior : ndarray, shape (n_queries, n_places), or None
        Posterior of each place per query (None when not kept).
    ground_truth : bool ndarray, shape (n_queries, n_places)
        The ground truth the figures were scored against.
    plot_detections : int ndarray, shape (n_queries,)
        The place each query detected (-1: none), for the posterior plot.
    correct : bool ndarray, shape (n_queries,)
    """

    kind: str
    metrics: dict[str, Any]
    rows: list[dict]
    detections: list[dict]
    skipped_images: list[dict]
    curves: dict[str, PRCurve]
    posterior: np.ndarray | None
    ground_truth: np.ndarray
    plot_detections: np.ndarray
    correct: np.ndarray


def compute_descriptors(descriptor, images, *, progress: bool = False, desc: str = "descriptors",
                        max_side: int | None = DEFAULT_MAX_SIDE, skipped=()) -> np.ndarray:
    """Whole-image descriptors of image files (or arrays).

    Parameters
    ----------
    descriptor : object with ``compute(image)``
    images : sequence of paths or arrays
    max_side : int or None, default DEFAULT_MAX_SIDE
        Working resolution of image files (:func:`fabplace.images.read_image`).
    skipped : collection of int
        Images not to read (frames the encoder skipped); their rows are zero.

    Returns
    -------
    ndarray, shape (n_images, D)
        In the descriptor's own dtype.
    """
    # one descriptor loop for the package: compact_eval's (imported here, not at the top,
    # because it pulls in the compact-map layer that evaluate does not otherwise need)
    from . import compact_eval

    return compact_eval.compute_descriptors(images, descriptor, progress=progress, desc=desc,
                                            max_side=max_side, skipped=skipped, dtype=None)


def extraction_report(encoder, images, features, batch: EncodedImages | None = None) -> dict | None:
    """How local features were extracted for these images (the size-based choices, reported).

    Parameters
    ----------
    encoder : ObservationEncoder
    images : sequence of paths
    features : list of Features or None
    batch : EncodedImages, optional
        The encoding of ``images``: adds the working-resolution bound (``max_side``), how many
        images it shrank and the largest stored size.

    Returns
    -------
    dict or None
        None for observations without visual words.
    """
    ext = getattr(encoder, "extractor", None)
    if ext is None or not images:
        return None
    max_side = check_max_side(batch.max_side if batch is not None else encoder.max_side)
    first = 0
    if batch is not None:
        ok = np.flatnonzero(batch.ok)
        if ok.size == 0:
            return None
        first = int(ok[0])
    info = batch.infos[first] if batch is not None and batch.infos[first] is not None else None
    if info is None:
        info = read_image_info(images[first], max_side=max_side)[1]
    shape = tuple(info.shape)
    counts = [f.n for f in features if f is not None]
    out = {
        "extractor": ext.name, "image_shape": list(shape[:2]),
        "upsample_factor": int(ext.upsample_factor(shape)),
        "median_keypoints_per_image": float(np.median(counts)) if counts else 0.0,
        "images_without_keypoints": int(sum(c == 0 for c in counts)),
        "max_side": max_side,
        # hard, or multiple (k, ratio): fabplace.assignment
        "word_assignment": encoder.vocabulary.assignment_rule.describe(),
        # where the keypoints came from: detect / grid / auto (grid below min_keypoints)
        "keypoints": ext.keypoint_mode(),
        "min_keypoints": int(ext.min_keypoints) if ext.keypoint_mode() == "auto" else None,
        "images_on_grid": int(sum(bool(getattr(f, "grid", False)) for f in features if f is not None)),
    }
    if batch is not None:
        infos = [i for i in batch.infos if i is not None]
        out["n_downscaled"] = batch.n_downscaled
        out["largest_stored_side"] = int(max(max(i.original_shape) for i in infos))
    return out


def _evidence_column(check, enabled: bool):
    """detections.csv's ``geometric_evidence``: the nats ln(1 / NFA) the verified geometry
    added to the ranking score (``loop_closure.geometric_evidence``), empty when none did."""
    if not enabled or check is None or not check.accepted or not math.isfinite(check.log10_nfa):
        return ""
    return check.evidence


def panorama_report(setting: str, descriptor, map_images) -> dict:
    """Whether a traverse's thumbnails are compared as 360-degree panoramas, and why.

    Parameters
    ----------
    setting : {"auto", "yes", "no"}
        ``descriptor.panorama``: "auto" reads the map's frames
        (:func:`fabplace.images.looks_panoramic`).
    descriptor : object with ``get_params()`` and ``output_length(image_shape)``, or None
        The fused descriptor; only an image-shaped one (width x height values, the
        thumbnail) can be compared at a circular shift.
    map_images : sequence of paths or arrays

    Returns
    -------
    dict
        ``setting``, ``detected`` (None unless "auto" looked), ``median_wrap_ratio``,
        ``circular`` (the fused thumbnail is compared at its best circular column shift)
        and ``width`` (its columns, or None); it goes into ``metrics.json``.
    """
    params = descriptor.get_params() if descriptor is not None else {}
    width, height = params.get("width"), params.get("height")
    image_shaped = False
    if width and height and callable(getattr(descriptor, "output_length", None)):
        # a descriptor of width x height values whatever the image: a (patch-normalised) thumbnail
        image_shaped = descriptor.output_length((4 * int(height), 4 * int(width))) == width * height
    detected, ratio = None, None
    if setting == "auto" and image_shaped:
        detected, ratio = looks_panoramic(map_images)
        logger.info("map frames %s 360-degree panoramas (median wrap ratio %.2f)",
                    "look like" if detected else "are not", ratio)
    circular = image_shaped and (setting == "yes" or bool(detected))
    return {"setting": setting, "detected": detected,
            "median_wrap_ratio": None if ratio is None or not math.isfinite(ratio) else ratio,
            "circular": bool(circular), "width": int(width) if image_shaped else None}


def verify_traverse(log_likelihood: np.ndarray, query_features, map_features, loop_closure: dict,
                    random_state: int = 0, *, return_inliers: bool = False,
                    return_evidence: bool = False):
    """Each query's detection after geometric verification: the online detector's rule.

    Parameters
    ----------
    log_likelihood : ndarray, shape (n_query, 1 + n_map)
        Column 0 = new place.
    query_features, map_features : sequences of Features
    loop_closure : dict
        The ``loop_closure`` section (``verify_top_k``, ``ratio``, ``min_inliers``).
    random_state : int
    return_inliers : bool, default False
        Also return the inlier counts.
    return_evidence : bool, default False
        Also return the geometric evidence of each detection (the detector's
        ``geometric_evidence``): ``-ln NFA`` of the passing reference's geometry, 0 where
        no reference passed or the bound is not defined.

    Returns
    -------
    int ndarray, shape (n_query,)
        The first of each query's ``verify_top_k`` most likely references that passes
        (:func:`fabplace.geometry.verify_candidates`); -1 when none does.
    inliers : int ndarray, shape (n_query,)
        Only with ``return_inliers``: the inliers of the passing reference, or of the most
        likely one when none passed (the online detector's report); -1 without a candidate.
    evidence : float ndarray, shape (n_query,)
        Only with ``return_evidence`` (after ``inliers`` if both), in nats.
    """
    out = np.full(log_likelihood.shape[0], -1, dtype=np.int64)
    inliers = np.full(log_likelihood.shape[0], -1, dtype=np.int64)
    evidence = np.zeros(log_likelihood.shape[0])
    for i in range(log_likelihood.shape[0]):
        order = top_k(log_likelihood[i, 1:], loop_closure["verify_top_k"])
        out[i], check = verify_candidates(query_features[i], order, map_features.__getitem__,
                                          ratio=loop_closure["ratio"], min_inliers=loop_closure["min_inliers"],
                                          max_false_alarms=loop_closure.get("max_false_alarms"),
                                          random_state=random_state)
        if check is not None:
            inliers[i] = check.n_inliers
            if out[i] >= 0:
                evidence[i] = check.evidence
    extra = ((inliers,) if return_inliers else ()) + ((evidence,) if return_evidence else ())
    return (out, *extra) if extra else out


def _encode(encoder, images, settings: EvaluationSettings, desc: str) -> tuple[EncodedImages, float]:
    t0 = time.perf_counter()
    batch = encoder.encode_batch(images, on_bad_image=settings.on_bad_image, progress=settings.progress,
                                 desc=desc)
    ms = (time.perf_counter() - t0) * 1e3 / max(len(images), 1)
    return batch, ms


def _skipped_list(batch: EncodedImages | None, images, run: str) -> list[dict]:
    if batch is None:
        return []
    return [{"run": run, "index": int(i), "image": Path(images[i]).name, "reason": r}
            for i, r in sorted(batch.skipped.items())]


def _median_ms(ms: np.ndarray) -> float:
    return float(np.median(ms)) if ms.size else float("nan")


def align_places_to_frames(results, place_frames) -> list:
    """Re-index each result's log posterior from places to frames (column ``1 + frame``).

    With skipped frames, place ``j`` is no longer frame ``j``; the metrics and plots index
    hypotheses by frame. Frames that are not places get ``-inf``.
    """
    first = np.array([f[0] for f in place_frames], dtype=np.int64)
    out = []
    for r in results:
        lp = r.log_posterior
        if lp is not None and lp.size > 1:
            frames = first[: lp.size - 1]
            full = np.full(1 + int(frames[-1]) + 1, -np.inf)
            full[0] = lp[0]
            full[1 + frames] = lp[1:]
            r = dataclasses.replace(r, log_posterior=full)
        out.append(r)
    return out


def evaluate_sequence(dataset, models, settings: EvaluationSettings, observations: tuple | None = None
                      ) -> Evaluation:
    """Online loop closure over a sequence dataset.

    Parameters
    ----------
    dataset : Dataset
        Of kind ``"sequence"``.
    models : Models
        Tree and training observations (the encoder is ``settings.encoder``).
    settings : EvaluationSettings
    observations : tuple, optional
        Precomputed ``(obs, features, ...)`` of the frames (tests, sweeps).

    Returns
    -------
    Evaluation
        Scored with the tolerance (``tolerant``) and strictly (tolerance 0).
    """
    config, lc = settings.config, settings.config["loop_closure"]
    if lc.get("pruned_search"):
        raise ConfigError("loop_closure.pruned_search gives no full posterior, which evaluation "
                          "needs (top-1, confidence, the posterior matrix); use it with fabplace run")
    images = dataset.map_images
    batch = None
    if observations is None:
        batch, enc_ms = _encode(settings.encoder, images, settings, "encoding frames")
        obs, feats = batch.observations, batch.features
    else:
        obs, feats = observations[0], observations[1]
        enc_ms = float("nan")
    skipped = {} if batch is None else batch.skipped
    descs = (None if settings.descriptor is None else
             compute_descriptors(settings.descriptor, images, progress=settings.progress, desc="descriptors",
                                 max_side=settings.max_side, skipped=skipped))
    fabmap = build_fabmap(models.tree, config, models.training_observations)
    detector = build_detector(fabmap, config)
    results = run_sequence(detector, obs, feats if lc["geometric_verification"] else None,
                           descriptors=descs, progress=settings.progress, skipped=skipped)
    if skipped:
        results = align_places_to_frames(results, fabmap.place_frames_)
    return score_sequence_run(dataset, settings, results, features=feats, encode_ms=enc_ms,
                              skipped=skipped, batch=batch)


def score_sequence_run(dataset, settings: EvaluationSettings, results, *, features, encode_ms: float,
                       skipped: dict, batch: EncodedImages | None = None, extra_metrics: dict | None = None,
                       encoder=None) -> Evaluation:
    """Score an online run over a sequence dataset: metrics, detections, curves, posterior matrix.

    The one scoring of sequence runs, shared by :func:`evaluate_sequence` and the adapted
    online run (:func:`fabplace.evaluation.online_adapt.evaluate_sequence_adapted`).

    Parameters
    ----------
    dataset : Dataset
        Of kind ``"sequence"``.
    settings : EvaluationSettings
    results : list of LoopClosureResult
        One per frame, log posteriors indexed by frame (:func:`align_places_to_frames`).
    features : sequence of Features
        Of the frames (for the extraction report).
    encode_ms : float
        Median (or mean) encoding time per image.
    skipped : dict of int to str
        Frames skipped as bad images, with the reason.
    batch : EncodedImages, optional
        The encoding batch, when the frames were encoded in one.
    extra_metrics : dict, optional
        Added to ``metrics`` (e.g. ``models`` and ``adaptation``).
    encoder : ObservationEncoder, optional
        The encoder of the extraction report (default ``settings.encoder``).

    Returns
    -------
    Evaluation
        Scored with the tolerance (``tolerant``) and strictly (tolerance 0).
    """
    lc = settings.config["loop_closure"]
    images = dataset.map_images
    gt = dataset.ground_truth
    scored = {name: sequence_metrics(results, gt, tolerance=tol, threshold=lc["threshold"],
                                     recall_at=settings.recall_at)
              for name, tol in (("tolerant", settings.tolerance), ("strict", 0))}
    main = scored["tolerant"]
    ms = _median_ms(np.array([r.inference_ms for r in results]))
    rows = [{"dataset": dataset.name, "method": settings.method, "tolerance": s["match_tolerance_frames"],
             **s.figures, "median_ms_per_query": ms} for s in scored.values()]
    gv = [r.geometric for r in results if r.geometric is not None]
    metrics = {
        **main.figures,
        "strict": dict(scored["strict"].figures),
        "median_ms_per_query": ms,
        "median_ms_encode_per_image": encode_ms,
        "extraction": extraction_report(encoder if encoder is not None else settings.encoder,
                                        images, features, batch),
        "n_geometric_checks": len(gv),
        "n_geometric_passed": int(sum(g.accepted for g in gv)),
        **(extra_metrics or {}),
    }
    # a recording's frames carry their timestamps (as `fabplace run` writes them); image
    # folders have none, and their cells stay empty, as in `run`
    stamps = frame_timestamps(dataset) or {}
    detections = [
        {"frame": r.frame, "image": images[r.frame].name, "timestamp": stamps.get(images[r.frame].name),
         "best_frame": r.best_frame,
         "best_image": images[r.best_frame].name if r.best_frame >= 0 else "",
         "probability": r.probability, "new_place_probability": r.new_place_probability,
         "log_odds": r.log_odds, "score": r.score, "accepted": r.accepted,
         "correct": bool(c), "n_places": r.n_places,
         "n_inliers": r.geometric.n_inliers if r.geometric is not None else "",
         "geometric_evidence": _evidence_column(r.geometric, lc.get("geometric_evidence", True)),
         "status": "skipped" if is_skipped(r) else "ok", "reason": skipped.get(r.frame, "")}
        for r, c in zip(results, main.correct)
    ]
    post = None
    if settings.posterior_matrix:
        n = len(results)
        post = np.zeros((n, n))
        for r in results:
            if r.log_posterior is not None and r.log_posterior.size > 1:
                post[r.frame, : r.log_posterior.size - 1] = np.exp(r.log_posterior[1:])
    skipped_images = (_skipped_list(batch, images, "frames") if batch is not None else
                      [{"run": "frames", "index": int(i), "image": Path(images[i]).name, "reason": why}
                       for i, why in sorted(skipped.items())])
    return Evaluation(
        kind="sequence", metrics=metrics, rows=rows, detections=detections,
        skipped_images=skipped_images,
        curves={f"tolerance {settings.tolerance}": main.curve, "strict": scored["strict"].curve},
        posterior=post, ground_truth=np.asarray(gt, dtype=bool),
        plot_detections=np.array([r.best_frame if r.accepted else -1 for r in results]),
        correct=main.correct,
    )


def evaluate_traverses(dataset, models, settings: EvaluationSettings, observations: tuple | None = None
                       ) -> Evaluation:
    """Localisation of a query traverse against a reference traverse.

    Parameters
    ----------
    dataset : Dataset
        Of kind ``"traverses"``.
    models : Models
    settings : EvaluationSettings
    observations : tuple, optional
        Precomputed ``(map_obs, map_feats, query_obs, query_feats)`` (tests, sweeps).

    Returns
    -------
    Evaluation
        Skipped images keep their indices: a skipped reference matches no query, a skipped
        query is a miss in every metric.
    """
    config, lc = settings.config, settings.config["loop_closure"]
    mbatch = qbatch = None
    if observations is None:
        mbatch, enc_ms = _encode(settings.encoder, dataset.map_images, settings, "encoding reference")
        qbatch, _ = _encode(settings.encoder, dataset.query_images, settings, "encoding queries")
        mobs, mfeats, qobs, qfeats = mbatch.observations, mbatch.features, qbatch.observations, qbatch.features
    else:
        mobs, mfeats, qobs, qfeats = observations
        enc_ms = float("nan")
    skipped_images = (_skipped_list(mbatch, dataset.map_images, "reference")
                      + _skipped_list(qbatch, dataset.query_images, "query"))
    # skipped frames are left out of the map and of the queries (their indices kept)
    good_m = np.arange(len(mobs)) if mbatch is None else np.flatnonzero(mbatch.ok)
    good_q = np.arange(len(qobs)) if qbatch is None else np.flatnonzero(qbatch.ok)
    any_skipped = good_m.size < len(mobs) or good_q.size < len(qobs)
    if any_skipped:
        mobs, qobs = mobs[good_m], qobs[good_q]
        mfeats, qfeats = [mfeats[i] for i in good_m], [qfeats[i] for i in good_q]
    fabmap = build_fabmap(models.tree, config, models.training_observations)
    loglik, ms = localize_traverse(fabmap, mobs, qobs, progress=settings.progress)
    mdesc = qdesc = None
    if settings.descriptor is not None:
        mdesc = compute_descriptors(settings.descriptor, [dataset.map_images[i] for i in good_m],
                                    progress=settings.progress, desc="descriptors (map)",
                                    max_side=settings.max_side)
        qdesc = compute_descriptors(settings.descriptor, [dataset.query_images[i] for i in good_q],
                                    progress=settings.progress, desc="descriptors (queries)",
                                    max_side=settings.max_side)
    panorama = panorama_report(config["descriptor"].get("panorama", "auto"), settings.descriptor,
                               [dataset.map_images[i] for i in good_m])
    loglik = rescore_traverse(loglik, config, map_descriptors=mdesc, query_descriptors=qdesc,
                              circular_width=panorama["width"] if panorama["circular"] else None)
    tol = settings.tolerance
    gt = dilate_ground_truth(dataset.ground_truth, tol) if tol else np.asarray(dataset.ground_truth, dtype=bool)
    candidates = inliers = evidence = None
    if lc["geometric_verification"]:
        candidates, inliers, evidence = verify_traverse(
            loglik, qfeats, mfeats, lc, config.get("random_state", 0), return_inliers=True,
            return_evidence=True)
        if not lc.get("geometric_evidence", True):
            evidence = None
    if any_skipped:
        loglik, candidates = _expand_traverse(loglik, candidates, good_m, good_q,
                                              len(dataset.map_images), len(dataset.query_images))
        if inliers is not None:  # a skipped query was never verified
            full_inliers = np.full(len(dataset.query_images), -1, dtype=np.int64)
            full_inliers[good_q] = inliers
            inliers = full_inliers
        if evidence is not None:
            full_evidence = np.zeros(len(dataset.query_images))
            full_evidence[good_q] = evidence
            evidence = full_evidence
    s = traverse_metrics(loglik, gt, smoothing=config["fabmap"]["smoothing"],
                         threshold=lc["threshold"], candidates=candidates, score_evidence=evidence)
    recall = recall_at_k(loglik[:, 1:], gt, settings.recall_at)
    median_ms = _median_ms(ms)
    metrics = {
        **s.figures,
        "match_tolerance_frames": tol,
        "recall_at": {str(k): v for k, v in recall.items()},
        "median_ms_per_query": median_ms,
        "median_ms_encode_per_image": enc_ms,
        "extraction": extraction_report(settings.encoder, dataset.map_images, mfeats, mbatch),
        "panorama": panorama,
    }
    rows = [{"dataset": dataset.name, "method": settings.method, "tolerance": tol, **s.figures,
             **{f"recall_at_{k}": v for k, v in recall.items() if k != 1},
             "median_ms_per_query": median_ms}]
    q_skipped = {} if qbatch is None else qbatch.skipped
    maps, queries = dataset.map_images, dataset.query_images
    detections = [
        {"query": i, "image": queries[i].name, "best_reference": int(s.best[i]),
         "best_image": maps[int(s.best[i])].name if s.best[i] >= 0 else "",
         "posterior": float(s.posterior[i, s.best[i]]) if s.best[i] >= 0 else float("nan"),
         "correct": bool(s.correct[i]), "detection": int(s.detections[i]),
         "accepted": bool(s.accepted[i]),
         "n_inliers": int(inliers[i]) if inliers is not None and inliers[i] >= 0 else "",
         "geometric_evidence": float(evidence[i]) if evidence is not None and s.detections[i] >= 0 else "",
         "status": "skipped" if i in q_skipped else "ok", "reason": q_skipped.get(i, "")}
        for i in range(len(queries))
    ]
    return Evaluation(
        kind="traverses", metrics=metrics, rows=rows, detections=detections, skipped_images=skipped_images,
        curves={"queries": s.curve}, posterior=s.posterior if settings.posterior_matrix else None,
        ground_truth=gt, plot_detections=s.detections, correct=s.correct,
    )


def _expand_traverse(loglik, candidates, good_m, good_q, n_map, n_query):
    """Log-likelihoods (and verified candidates) of the encoded frames back at full size.

    Skipped references get ``-inf`` (no query can match them); a skipped query gets the
    new place only (log-likelihood 0, every place ``-inf``) and no candidate, so it is a
    miss in every metric.
    """
    full = np.full((n_query, 1 + n_map), -np.inf)
    full[:, 0] = 0.0
    full[np.ix_(good_q, np.concatenate([[0], 1 + good_m]))] = loglik
    cand = None
    if candidates is not None:
        cand = np.full(n_query, -1, dtype=np.int64)
        c = np.asarray(candidates, dtype=np.int64)
        cand[good_q] = np.where(c >= 0, good_m[np.maximum(c, 0)], -1)
    return full, cand


#: The runner of each dataset kind.
RUNNERS: dict[str, Callable[..., Evaluation]] = {"sequence": evaluate_sequence, "traverses": evaluate_traverses}
