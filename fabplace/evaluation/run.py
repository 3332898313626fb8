"""``evaluate_dataset``: a dataset in layout v1 in, metrics, tables and plots out."""
from __future__ import annotations

import logging
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..datasets import Dataset
from ..geometry import verify_pair
from .metrics import dilate_ground_truth, recall_at_k
from .protocol import (
    build_descriptor,
    descriptor_weight,
    build_detector,
    build_fabmap,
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


def _encode(models, images, progress, desc):
    t0 = time.perf_counter()
    obs, feats = models.encoder.encode_many(images, progress=progress, desc=desc)
    ms = (time.perf_counter() - t0) * 1e3 / max(len(images), 1)
    return obs, feats, ms


def compute_descriptors(descriptor, images, *, progress: bool = False, desc: str = "descriptors") -> np.ndarray:
    """Whole-image descriptors of image files (or arrays), shape (n_images, D)."""
    from ..images import read_image
    from ..progress import progress_bar

    rows = [descriptor.compute(read_image(p) if not isinstance(p, np.ndarray) else p)
            for p in progress_bar(images, enabled=progress, desc=desc)]
    return np.vstack(rows) if rows else np.zeros((0, 0))


def extraction_report(models, images, features) -> dict | None:
    """How local features were extracted for these images (the size-based choice, reported).

    Returns None for observations without visual words.
    """
    ext = getattr(models.encoder, "extractor", None)
    if ext is None or not images:
        return None
    from ..images import read_image

    shape = read_image(images[0]).shape
    counts = [f.n for f in features if f is not None]
    return {
        "extractor": ext.name, "image_shape": list(shape[:2]),
        "upsample_factor": int(ext.upsample_factor(shape)),
        "median_keypoints_per_image": float(np.median(counts)) if counts else 0.0,
        "images_without_keypoints": int(sum(c == 0 for c in counts)),
    }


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

    Returns
    -------
    dict
        The content of ``metrics.json``.
    """
    from .report import markdown_table, write_csv, write_json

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
    }
    if dataset.kind == "sequence":
        if observations is None:
            obs, feats, enc_ms = _encode(models, dataset.map_images, progress, "encoding frames")
        else:
            obs, feats = observations[0], observations[1]
            enc_ms = float("nan")
        descs = (None if descriptor is None else
                 compute_descriptors(descriptor, dataset.map_images, progress=progress, desc="descriptors"))
        fabmap = build_fabmap(models.tree, config, models.training_observations)
        detector = build_detector(fabmap, config)
        results = run_sequence(detector, obs, feats if lc["geometric_verification"] else None,
                               descriptors=descs, progress=progress)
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
        metrics["extraction"] = extraction_report(models, dataset.map_images, feats)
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
             "n_inliers": r.geometric.n_inliers if r.geometric is not None else ""}
            for r, c in zip(results, main["_correct"])
        ]
        write_csv(out / "detections.csv", detections)
        curves = {f"tolerance {tolerance}": main["_curve"], "strict": strict["_curve"]}
        if plots:
            n = len(results)
            post = np.zeros((n, n))
            for r in results:
                if r.log_posterior is not None and r.n_places:
                    post[r.frame, : r.n_places] = np.exp(r.log_posterior[1:])
            det = np.array([r.best_frame if r.accepted else -1 for r in results])
            _plots(out, curves, post, dataset.ground_truth, det, main["_correct"], dataset.name)
    elif dataset.kind == "traverses":
        if observations is None:
            mobs, mfeats, enc_ms = _encode(models, dataset.map_images, progress, "encoding reference")
            qobs, qfeats, _ = _encode(models, dataset.query_images, progress, "encoding queries")
        else:
            mobs, mfeats, qobs, qfeats = observations
            enc_ms = float("nan")
        fabmap = build_fabmap(models.tree, config, models.training_observations)
        loglik, ms = localize_traverse(fabmap, mobs, qobs, progress=progress)
        mdesc = qdesc = None
        if descriptor is not None:
            mdesc = compute_descriptors(descriptor, dataset.map_images, progress=progress, desc="descriptors (map)")
            qdesc = compute_descriptors(descriptor, dataset.query_images, progress=progress,
                                        desc="descriptors (queries)")
        loglik = rescore_traverse(loglik, config, map_descriptors=mdesc, query_descriptors=qdesc)
        gt = dilate_ground_truth(dataset.ground_truth, tolerance) if tolerance else dataset.ground_truth
        candidates = None
        if lc["geometric_verification"]:
            candidates = _verify_candidates(loglik, qfeats, mfeats, lc, config.get("random_state", 0))
        m = traverse_metrics(loglik, gt, smoothing=config["fabmap"]["smoothing"],
                             threshold=lc["threshold"], candidates=candidates)
        recall = recall_at_k(loglik[:, 1:], gt, ks)
        metrics.update({k: v for k, v in m.items() if not k.startswith("_")})
        metrics["match_tolerance_frames"] = tolerance
        metrics["recall_at"] = {str(k): v for k, v in recall.items()}
        metrics["median_ms_per_query"] = float(np.median(ms)) if ms.size else float("nan")
        metrics["median_ms_encode_per_image"] = enc_ms
        metrics["extraction"] = extraction_report(models, dataset.map_images, mfeats)
        rows.append({"dataset": dataset.name, "method": method, "tolerance": tolerance,
                     **{k: v for k, v in m.items() if not k.startswith("_")}, **_recall_columns(recall),
                     "median_ms_per_query": metrics["median_ms_per_query"]})
        detections = [
            {"query": i, "image": dataset.query_images[i].name, "best_reference": int(m["_best"][i]),
             "best_image": dataset.map_images[int(m["_best"][i])].name,
             "posterior": float(m["_posterior"][i, m["_best"][i]]), "correct": bool(m["_correct"][i]),
             "detection": int(m["_detections"][i])}
            for i in range(len(qobs))
        ]
        write_csv(out / "detections.csv", detections)
        if plots:
            _plots(out, {"queries": m["_curve"]}, m["_posterior"], gt, m["_detections"],
                   m["_correct"], dataset.name)
    else:  # the loader refuses other kinds already
        raise ValueError(f"unknown dataset kind {dataset.kind!r}")
    if baseline is not None:
        b = _run_baseline(baseline, dataset, tolerance, lc["window"], ks, progress)
        metrics["baseline"] = b
        rows.append({"dataset": dataset.name, "method": "baseline: " + baseline, "tolerance": tolerance,
                     "accuracy": b["accuracy"], **{f"recall_at_{k}": v for k, v in b["recall_at"].items()
                                                   if k != "1"},
                     "n_queries": b["n_queries"], "n_positives": b["n_positives"]})
    if int(config["sequence"]["length"]) > 0:
        metrics["route_continuity"] = _check_route(dataset, progress)
    metrics["seconds_total"] = time.perf_counter() - t_start
    write_json(out / "metrics.json", metrics)
    write_csv(out / "metrics.csv", rows)
    (out / "metrics.md").write_text(markdown_table(rows, columns=TABLE_COLUMNS) + "\n")
    return metrics


def _check_route(dataset, progress) -> dict:
    """Do the frames form a route? Sequence matching assumes so; warn when they do not."""
    from ..descriptors import Thumbnail
    from ..sequence import ROUTE_CONTINUITY_MIN, route_continuity

    out = {}
    runs = [("map", dataset.map_images)] + ([("query", dataset.query_images)] if dataset.kind == "traverses" else [])
    for what, images in runs:
        value = route_continuity(compute_descriptors(Thumbnail(), images, progress=progress,
                                                     desc=f"route check ({what})"))
        out[what] = value
        if not value >= ROUTE_CONTINUITY_MIN:
            logger.warning("sequence matching assumes a route, but the %s frames of %s do not look like one "
                           "(route continuity %.2f < %.2f): consider --sequence 0", what, dataset.name, value,
                           ROUTE_CONTINUITY_MIN)
    return out


def _run_baseline(name, dataset, tolerance, window, ks, progress) -> dict:
    from .baseline import BASELINES, baseline_metrics, thumbnail_descriptor

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {BASELINES}")
    d = thumbnail_descriptor()
    mdesc = compute_descriptors(d, dataset.map_images, progress=progress, desc="baseline (map)")
    qdesc = (compute_descriptors(d, dataset.query_images, progress=progress, desc="baseline (queries)")
             if dataset.kind == "traverses" else None)
    return baseline_metrics(dataset.kind, mdesc, qdesc, dataset.ground_truth, tolerance=tolerance,
                            window=window, recall_at=ks)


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
