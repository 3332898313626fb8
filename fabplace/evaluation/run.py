"""``evaluate_dataset``: a dataset in layout v1 in, metrics, tables and plots out."""
from __future__ import annotations

import copy
import dataclasses
import logging
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import validate_config
from ..datasets import Dataset
from ..encoder import BAD_IMAGE_POLICIES, EncodedImages, descriptor_input
from ..geometry import verify_pair
from ..images import DEFAULT_MAX_SIDE, check_max_side
from ..threads import limit_threads
from .metrics import dilate_ground_truth, recall_at_k
from .protocol import (
    build_descriptor,
    descriptor_weight,
    build_detector,
    build_fabmap,
    is_skipped,
    localize_traverse,
    rescore_traverse,
    run_sequence,
    sequence_metrics,
    traverse_metrics,
)

logger = logging.getLogger(__name__)

#: Columns of the human-readable table, in order.
TABLE_COLUMNS = [
    "dataset", "method", "tolerance", "recall_at_100_precision", "average_precision",
    "precision_at_threshold", "recall_at_threshold", "accuracy", "recall_at_5", "recall_at_10",
    "median_confidence", "n_queries", "n_positives", "median_ms_per_query",
]


def image_max_side(config: dict, default: int = DEFAULT_MAX_SIDE) -> int:
    """The working-resolution bound of a configuration (``image.max_side``; 0 = none).

    Falls back to ``default`` while the configuration has no ``image`` section.
    """
    section = config.get("image") or {}
    return check_max_side(section.get("max_side", default))


def _encode(encoder, images, progress, desc, on_bad_image) -> tuple[EncodedImages, float]:
    t0 = time.perf_counter()
    batch = encoder.encode_batch(images, on_bad_image=on_bad_image, progress=progress, desc=desc)
    ms = (time.perf_counter() - t0) * 1e3 / max(len(images), 1)
    return batch, ms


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
    from ..images import read_image
    from ..progress import progress_bar

    skip = {int(i) for i in skipped}
    rows: list = []
    for i, p in enumerate(progress_bar(images, enabled=progress, desc=desc)):
        if i in skip:
            rows.append(None)
            continue
        img = p if isinstance(p, np.ndarray) else read_image(p, max_side=max_side)
        rows.append(np.asarray(descriptor.compute(descriptor_input(descriptor, img))))
    good = [r for r in rows if r is not None]
    if not good:
        return np.zeros((len(rows), 0))
    blank = np.zeros_like(good[0])
    return np.vstack([blank if r is None else r for r in rows])


def extraction_report(models, images, features, batch: EncodedImages | None = None) -> dict | None:
    """How local features were extracted for these images (the size-based choices, reported).

    Parameters
    ----------
    models : Models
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
    ext = getattr(models.encoder, "extractor", None)
    if ext is None or not images:
        return None
    from ..images import read_image_info

    max_side = check_max_side(batch.max_side if batch is not None else models.encoder.max_side)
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
    }
    if batch is not None:
        infos = [i for i in batch.infos if i is not None]
        out["n_downscaled"] = batch.n_downscaled
        out["largest_stored_side"] = int(max(max(i.original_shape) for i in infos))
    return out


def _skipped_list(batch: EncodedImages | None, images, run: str) -> list[dict]:
    if batch is None:
        return []
    return [{"run": run, "index": int(i), "image": Path(images[i]).name, "reason": r}
            for i, r in sorted(batch.skipped.items())]


def _align_places_to_frames(results, place_frames) -> list:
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


def _method_label(config: dict, kind: str) -> str:
    d, seq = config["descriptor"], config["sequence"]
    parts = [config["fabmap"].get("variant", "fabmap1")]
    w = descriptor_weight(config, kind)
    if w > 0:
        parts.append(f"{d['name']} x{w:g}")
    if int(seq["length"]) > 0:
        parts.append(f"sequence {int(seq['length'])}")
    return " + ".join(parts)


def _recall_columns(recall: dict) -> dict:
    return {f"recall_at_{k}": v for k, v in recall.items() if k != 1}


# BLAS / numba threads only on free CPUs for the whole protocol: see fabplace.threads
@limit_threads()
def evaluate_dataset(
    dataset: Dataset,
    models,
    config: dict,
    out_dir,
    *,
    progress: bool = False,
    plots: bool = True,
    observations: tuple | None = None,
    baseline: str | None = None,
    on_bad_image: str = "error",
) -> dict[str, Any]:
    """Run the protocol matching the dataset's kind and write the outputs.

    Sequence datasets: every frame is localised online against the frames older than the
    window (then queued for insertion); detections are scored with the dataset's match
    tolerance (or the configured one) and strictly (tolerance 0).
    Traverse datasets: the reference run is the map, each query is localised without
    being added; top-1 accuracy, confidence and precision-recall.

    Parameters
    ----------
    dataset : Dataset
    models : Models
        Encoder, tree and training observations.
    config : dict
        Resolved configuration.
    out_dir : path-like
        Receives ``metrics.json``, ``metrics.md``, ``metrics.csv``, ``detections.csv``,
        ``pr_curve.png`` and ``posterior_matrix.png``.
    progress : bool
    plots : bool
    observations : tuple, optional
        Precomputed ``(map_obs, map_feats, query_obs, query_feats)`` (tests, sweeps).
    baseline : {"thumbnail"}, optional
        Also run this baseline (:mod:`fabplace.evaluation.baseline`) in the same run; its
        figures go to ``metrics.json["baseline"]`` and a row of the table.
    on_bad_image : {"error", "skip"}, default "error"
        An image that cannot be read or encoded: ``"error"`` stops with an
        :class:`~fabplace.exceptions.ImageError` naming it (the default: the ground truth
        indexes every frame, so figures over fewer frames are not the dataset's figures).
        ``"skip"``: the frame is left out of the map and of the queries but keeps its index;
        it counts as a miss in every metric (a query with a true match that is never
        answered), is marked ``status = skipped`` in ``detections.csv`` and listed in
        ``metrics.json["skipped_images"]``.

    Returns
    -------
    dict
        The content of ``metrics.json``.

    Notes
    -----
    Images are read at the working resolution ``config["image"]["max_side"]`` (default
    :data:`fabplace.images.DEFAULT_MAX_SIDE`; 0 = none), reported in
    ``metrics.json["extraction"]``.
    """
    from .report import markdown_table, write_csv, write_json

    if on_bad_image not in BAD_IMAGE_POLICIES:
        raise ValueError(f"on_bad_image must be one of {BAD_IMAGE_POLICIES}, got {on_bad_image!r}")
    # library callers pass plain dicts: the same typed checks as --set (a string 'off' is
    # not a true boolean here either)
    config = validate_config(config)
    max_side = image_max_side(config, models.encoder.max_side)
    encoder = models.encoder
    if check_max_side(encoder.max_side) != max_side:
        encoder = copy.copy(encoder)  # the caller's models keep their own bound
        encoder.max_side = max_side
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config["loop_closure"]["geometric_verification"] and not models.encoder.uses_words:
        logger.warning("observations without local features: geometric verification turned off")
        config = {**config, "loop_closure": {**config["loop_closure"], "geometric_verification": False}}
    lc = config["loop_closure"]
    tol_cfg = config["evaluation"]["match_tolerance_frames"]
    tolerance = int(dataset.match_tolerance_frames if tol_cfg is None else tol_cfg)
    if tolerance < 0:
        raise ValueError(f"match tolerance must be >= 0 frames, got {tolerance}")
    ks = [int(k) for k in config["evaluation"].get("recall_at", [1, 5, 10])]
    descriptor = build_descriptor(config, dataset.kind)
    method = _method_label(config, dataset.kind)
    t_start = time.perf_counter()
    rows: list[dict] = []
    metrics: dict[str, Any] = {
        "dataset": dataset.name,
        "kind": dataset.kind,
        "dataset_path": str(dataset.root),
        "method": method,
        "models": models.source,
        "adaptation": getattr(models, "adaptation", None),
        "sequence_length": int(config["sequence"]["length"]),
        "descriptor": (None if descriptor is None else
                       {"name": config["descriptor"]["name"], "weight": descriptor_weight(config, dataset.kind),
                        "similarity": config["descriptor"]["similarity"], "params": descriptor.get_params()}),
        "config": config,
        "platform": {"python": platform.python_version(), "machine": platform.machine()},
        "on_bad_image": on_bad_image,
    }
    skipped_images: list[dict] = []
    if dataset.kind == "sequence":
        batch = None
        if observations is None:
            batch, enc_ms = _encode(encoder, dataset.map_images, progress, "encoding frames", on_bad_image)
            obs, feats = batch.observations, batch.features
        else:
            obs, feats = observations[0], observations[1]
            enc_ms = float("nan")
        skipped = {} if batch is None else batch.skipped
        skipped_images = _skipped_list(batch, dataset.map_images, "frames")
        descs = (None if descriptor is None else
                 compute_descriptors(descriptor, dataset.map_images, progress=progress, desc="descriptors",
                                     max_side=max_side, skipped=skipped))
        fabmap = build_fabmap(models.tree, config, models.training_observations)
        detector = build_detector(fabmap, config)
        results = run_sequence(detector, obs, feats if lc["geometric_verification"] else None,
                               descriptors=descs, progress=progress, skipped=skipped)
        if skipped:
            results = _align_places_to_frames(results, fabmap.place_frames_)
        main = sequence_metrics(results, dataset.ground_truth, tolerance=tolerance, threshold=lc["threshold"],
                                recall_at=ks)
        strict = sequence_metrics(results, dataset.ground_truth, tolerance=0, threshold=lc["threshold"],
                                  recall_at=ks)
        ms = np.array([r.inference_ms for r in results])
        for name, m in (("tolerant", main), ("strict", strict)):
            rows.append({"dataset": dataset.name, "method": method, "tolerance": m["match_tolerance_frames"],
                         **{k: v for k, v in m.items() if not k.startswith("_")},
                         "median_ms_per_query": float(np.median(ms)) if ms.size else float("nan")})
        metrics.update({k: v for k, v in main.items() if not k.startswith("_")})
        metrics["strict"] = {k: v for k, v in strict.items() if not k.startswith("_")}
        metrics["median_ms_per_query"] = float(np.median(ms)) if ms.size else float("nan")
        metrics["median_ms_encode_per_image"] = enc_ms
        metrics["extraction"] = extraction_report(models, dataset.map_images, feats, batch)
        gv = [r.geometric for r in results if r.geometric is not None]
        metrics["n_geometric_checks"] = len(gv)
        metrics["n_geometric_passed"] = int(sum(g.accepted for g in gv))
        detections = [
            {"frame": r.frame, "image": dataset.map_images[r.frame].name,
             "best_frame": r.best_frame,
             "best_image": dataset.map_images[r.best_frame].name if r.best_frame >= 0 else "",
             "probability": r.probability, "new_place_probability": r.new_place_probability,
             "log_odds": r.log_odds, "score": r.score, "accepted": r.accepted,
             "correct": bool(c), "n_places": r.n_places,
             "n_inliers": r.geometric.n_inliers if r.geometric is not None else "",
             "status": "skipped" if is_skipped(r) else "ok", "reason": skipped.get(r.frame, "")}
            for r, c in zip(results, main["_correct"])
        ]
        write_csv(out / "detections.csv", detections)
        curves = {f"tolerance {tolerance}": main["_curve"], "strict": strict["_curve"]}
        if plots:
            n = len(results)
            post = np.zeros((n, n))
            for r in results:
                if r.log_posterior is not None and r.log_posterior.size > 1:
                    post[r.frame, : r.log_posterior.size - 1] = np.exp(r.log_posterior[1:])
            det = np.array([r.best_frame if r.accepted else -1 for r in results])
            _plots(out, curves, post, dataset.ground_truth, det, main["_correct"], dataset.name)
    elif dataset.kind == "traverses":
        mbatch = qbatch = None
        if observations is None:
            mbatch, enc_ms = _encode(encoder, dataset.map_images, progress, "encoding reference", on_bad_image)
            qbatch, _ = _encode(encoder, dataset.query_images, progress, "encoding queries", on_bad_image)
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
        loglik, ms = localize_traverse(fabmap, mobs, qobs, progress=progress)
        mdesc = qdesc = None
        if descriptor is not None:
            mdesc = compute_descriptors(descriptor, [dataset.map_images[i] for i in good_m], progress=progress,
                                        desc="descriptors (map)", max_side=max_side)
            qdesc = compute_descriptors(descriptor, [dataset.query_images[i] for i in good_q], progress=progress,
                                        desc="descriptors (queries)", max_side=max_side)
        loglik = rescore_traverse(loglik, config, map_descriptors=mdesc, query_descriptors=qdesc)
        gt = dilate_ground_truth(dataset.ground_truth, tolerance) if tolerance else dataset.ground_truth
        candidates = None
        if lc["geometric_verification"]:
            candidates = _verify_candidates(loglik, qfeats, mfeats, lc, config.get("random_state", 0))
        if any_skipped:
            loglik, candidates = _expand_traverse(loglik, candidates, good_m, good_q,
                                                  len(dataset.map_images), len(dataset.query_images))
        m = traverse_metrics(loglik, gt, smoothing=config["fabmap"]["smoothing"],
                             threshold=lc["threshold"], candidates=candidates)
        recall = recall_at_k(loglik[:, 1:], gt, ks)
        metrics.update({k: v for k, v in m.items() if not k.startswith("_")})
        metrics["match_tolerance_frames"] = tolerance
        metrics["recall_at"] = {str(k): v for k, v in recall.items()}
        metrics["median_ms_per_query"] = float(np.median(ms)) if ms.size else float("nan")
        metrics["median_ms_encode_per_image"] = enc_ms
        metrics["extraction"] = extraction_report(models, dataset.map_images, mfeats, mbatch)
        rows.append({"dataset": dataset.name, "method": method, "tolerance": tolerance,
                     **{k: v for k, v in m.items() if not k.startswith("_")}, **_recall_columns(recall),
                     "median_ms_per_query": metrics["median_ms_per_query"]})
        q_skipped = {} if qbatch is None else qbatch.skipped
        detections = [
            {"query": i, "image": dataset.query_images[i].name, "best_reference": int(m["_best"][i]),
             "best_image": dataset.map_images[int(m["_best"][i])].name if m["_best"][i] >= 0 else "",
             "posterior": float(m["_posterior"][i, m["_best"][i]]) if m["_best"][i] >= 0 else float("nan"),
             "correct": bool(m["_correct"][i]), "detection": int(m["_detections"][i]),
             "status": "skipped" if i in q_skipped else "ok", "reason": q_skipped.get(i, "")}
            for i in range(len(dataset.query_images))
        ]
        write_csv(out / "detections.csv", detections)
        if plots:
            _plots(out, {"queries": m["_curve"]}, m["_posterior"], gt, m["_detections"],
                   m["_correct"], dataset.name)
    else:  # the loader refuses other kinds already
        raise ValueError(f"unknown dataset kind {dataset.kind!r}")
    metrics["n_skipped_images"] = len(skipped_images)
    metrics["skipped_images"] = skipped_images
    if baseline is not None and skipped_images:
        # the baseline matches every frame's thumbnail and cannot leave frames out
        logger.warning("--baseline %s not run: %d images were skipped", baseline, len(skipped_images))
        metrics["baseline"] = {"method": baseline, "not_run": f"{len(skipped_images)} images were skipped"}
    elif baseline is not None:
        b = _run_baseline(baseline, dataset, tolerance, lc["window"], ks, progress, max_side)
        metrics["baseline"] = b
        rows.append({"dataset": dataset.name, "method": "baseline: " + baseline, "tolerance": tolerance,
                     "accuracy": b["accuracy"], **{f"recall_at_{k}": v for k, v in b["recall_at"].items()
                                                   if k != "1"},
                     "n_queries": b["n_queries"], "n_positives": b["n_positives"]})
    if int(config["sequence"]["length"]) > 0:
        metrics["route_continuity"] = _check_route(dataset, progress, max_side, skipped_images)
    metrics["seconds_total"] = time.perf_counter() - t_start
    write_json(out / "metrics.json", metrics)
    write_csv(out / "metrics.csv", rows)
    (out / "metrics.md").write_text(markdown_table(rows, columns=TABLE_COLUMNS) + "\n")
    return metrics


def _check_route(dataset, progress, max_side=DEFAULT_MAX_SIDE, skipped_images=()) -> dict:
    """Do the frames form a route? Sequence matching assumes so; warn when they do not."""
    from ..descriptors import Thumbnail
    from ..sequence import ROUTE_CONTINUITY_MIN, route_continuity

    out = {}
    runs = [("map", dataset.map_images)] + ([("query", dataset.query_images)] if dataset.kind == "traverses" else [])
    for what, images in runs:
        runs_named = ("frames", "reference") if what == "map" else ("query",)
        skip = {s["index"] for s in skipped_images if s["run"] in runs_named}
        d = compute_descriptors(Thumbnail(), images, progress=progress, desc=f"route check ({what})",
                                max_side=max_side, skipped=skip)
        value = route_continuity(d[[i for i in range(len(images)) if i not in skip]])
        out[what] = value
        if not value >= ROUTE_CONTINUITY_MIN:
            logger.warning("sequence matching assumes a route, but the %s frames of %s do not look like one "
                           "(route continuity %.2f < %.2f): consider --sequence 0", what, dataset.name, value,
                           ROUTE_CONTINUITY_MIN)
    return out


def _run_baseline(name, dataset, tolerance, window, ks, progress, max_side=DEFAULT_MAX_SIDE) -> dict:
    from .baseline import BASELINES, baseline_metrics, thumbnail_descriptor

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")
    d = thumbnail_descriptor()
    mdesc = compute_descriptors(d, dataset.map_images, progress=progress, desc="baseline (map)", max_side=max_side)
    qdesc = (compute_descriptors(d, dataset.query_images, progress=progress, desc="baseline (queries)",
                                 max_side=max_side)
             if dataset.kind == "traverses" else None)
    return baseline_metrics(dataset.kind, mdesc, qdesc, dataset.ground_truth, tolerance=tolerance,
                            window=window, recall_at=ks)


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


def _verify_candidates(loglik, qfeats, mfeats, lc, seed) -> np.ndarray:
    """Per query, the first of its ``verify_top_k`` most likely places that passes RANSAC (-1: none)."""
    out = np.full(loglik.shape[0], -1, dtype=np.int64)
    for i in range(loglik.shape[0]):
        order = np.argsort(-loglik[i, 1:], kind="stable")[: lc["verify_top_k"]]
        for c in order:
            if verify_pair(qfeats[i], mfeats[int(c)], ratio=lc["ratio"], min_inliers=lc["min_inliers"],
                           random_state=seed).accepted:
                out[i] = int(c)
                break
    return out


def _plots(out: Path, curves, posterior, gt, detections, correct, title):
    from .plots import plot_posterior_matrix, plot_pr_curves, save_figure

    save_figure(plot_pr_curves(curves, title=f"{title}: precision-recall"), out / "pr_curve.png")
    save_figure(
        plot_posterior_matrix(posterior, gt, detections=detections, correct=correct,
                              title=f"{title}: posterior (rows = queries)"),
        out / "posterior_matrix.png",
    )
