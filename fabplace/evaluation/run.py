"""``evaluate_dataset``: a dataset in layout v1 in, metrics, tables and plots out.

The pipeline: resolve the settings once (:class:`~fabplace.evaluation.runners.EvaluationSettings`),
run the dataset kind's runner (:data:`~fabplace.evaluation.runners.RUNNERS`), add what both
kinds share (baseline, route check, skipped images, timing), write
(:func:`~fabplace.evaluation.outputs.write_evaluation`).
"""
from __future__ import annotations

import copy
import logging
import platform
import time
from pathlib import Path
from typing import Any

from ..config import validate_config
from ..datasets import Dataset
from ..encoder import BAD_IMAGE_POLICIES
from ..assignment import rule_from_config
from ..images import DEFAULT_MAX_SIDE, check_max_side
from ..threads import limit_threads
from .outputs import TABLE_COLUMNS, write_evaluation  # noqa: F401 - TABLE_COLUMNS: its old home
from .protocol import build_descriptor, descriptor_weight
from .runners import RUNNERS, EvaluationSettings, compute_descriptors, extraction_report  # noqa: F401

logger = logging.getLogger(__name__)

__all__ = ["evaluate_dataset", "prepare_settings", "image_max_side", "with_assignment", "compute_descriptors"]


def image_max_side(config: dict, default: int = DEFAULT_MAX_SIDE) -> int:
    """The working-resolution bound of a configuration (``image.max_side``; 0 = none).

    Falls back to ``default`` while the configuration has no ``image`` section.
    """
    section = config.get("image") or {}
    return check_max_side(section.get("max_side", default))


def with_assignment(encoder, config: dict):
    """``encoder``, or a copy whose vocabulary follows the configuration's ``words`` section.

    The caller's encoder (and its vocabulary) are never changed.
    """
    if not encoder.uses_words:
        return encoder
    voc = encoder.vocabulary
    rule = rule_from_config(config, voc.assignment_rule)
    if rule == voc.assignment_rule:
        return encoder
    voc = copy.copy(voc)
    voc.set_params(assignment=rule.assignment, assignment_k=rule.k, assignment_ratio=rule.ratio)
    encoder = copy.copy(encoder)
    encoder.vocabulary = voc
    logger.info("word assignment: %s", rule.describe())
    return encoder


def _method_label(config: dict, kind: str) -> str:
    d, seq = config["descriptor"], config["sequence"]
    parts = [config["fabmap"].get("variant", "fabmap1")]
    w = descriptor_weight(config, kind)
    if w > 0:
        parts.append(f"{d['name']} x{w:g}")
    if int(seq["length"]) > 0:
        parts.append(f"sequence {int(seq['length'])}")
    if int((config.get("adaptation") or {}).get("after", 0)) > 0:
        parts.append(f"adapted after {int(config['adaptation']['after'])}")
    return " + ".join(parts)


def prepare_settings(dataset: Dataset, models, config: dict, *, progress: bool = False,
                     on_bad_image: str = "error", posterior_matrix: bool = True) -> EvaluationSettings:
    """Check a configuration against a dataset and models, and resolve what the runners need.

    Parameters
    ----------
    dataset : Dataset
    models : Models
    config : dict
        Library callers pass plain dicts: they get the same typed checks as ``--set``.
    progress : bool
    on_bad_image : {"error", "skip"}
    posterior_matrix : bool
        Keep the posterior matrix (for the plot).

    Returns
    -------
    EvaluationSettings
        Geometric verification is turned off (with a warning) when the observations have no
        local features; the encoder is a copy when ``image.max_side`` differs from its own.
    """
    if on_bad_image not in BAD_IMAGE_POLICIES:
        raise ValueError(f"on_bad_image must be one of {BAD_IMAGE_POLICIES}, got {on_bad_image!r}")
    config = validate_config(config)  # a string 'off' is not a true boolean here either
    max_side = image_max_side(config, models.encoder.max_side)
    encoder = models.encoder
    if check_max_side(encoder.max_side) != max_side:
        encoder = copy.copy(encoder)  # the caller's models keep their own bound
        encoder.max_side = max_side
    encoder = with_assignment(encoder, config)
    if config["loop_closure"]["geometric_verification"] and not models.encoder.uses_words:
        logger.warning("observations without local features: geometric verification turned off")
        config = {**config, "loop_closure": {**config["loop_closure"], "geometric_verification": False}}
    tol_cfg = config["evaluation"]["match_tolerance_frames"]
    tolerance = int(dataset.match_tolerance_frames if tol_cfg is None else tol_cfg)
    if tolerance < 0:
        raise ValueError(f"match tolerance must be >= 0 frames, got {tolerance}")
    return EvaluationSettings(
        config=config, encoder=encoder, descriptor=build_descriptor(config, dataset.kind),
        method=_method_label(config, dataset.kind), tolerance=tolerance,
        recall_at=tuple(int(k) for k in config["evaluation"].get("recall_at", [1, 5, 10])),
        max_side=max_side, on_bad_image=on_bad_image, progress=progress, posterior_matrix=posterior_matrix,
    )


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
    report: bool = False,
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
    report : bool, default False
        Also write ``report.html`` and its ``report_files/``
        (:func:`fabplace.evaluation.html_report.write_html_report`); keeps the posterior
        matrix even without ``plots``.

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
    if dataset.kind not in RUNNERS:  # the loader refuses other kinds already
        raise ValueError(f"unknown dataset kind {dataset.kind!r}")
    settings = prepare_settings(dataset, models, config, progress=progress, on_bad_image=on_bad_image,
                                posterior_matrix=plots or report)
    config, descriptor = settings.config, settings.descriptor
    Path(out_dir).mkdir(parents=True, exist_ok=True)  # fail before the work, not after
    t_start = time.perf_counter()
    adapt_after = int(config["adaptation"]["after"])
    if adapt_after and dataset.kind != "sequence":
        raise ValueError(f"adaptation.after refits the models on an online run's first frames; {dataset.name} "
                         "is a traverses dataset: fit them on its reference run with --adapt instead")
    if adapt_after:  # online: refit on the first N frames, go on with the adapted models
        from .online_adapt import check_adapt_after, evaluate_sequence_adapted

        check_adapt_after(adapt_after, models, config)
        evaluation = evaluate_sequence_adapted(dataset, models, settings, observations)
    else:
        evaluation = RUNNERS[dataset.kind](dataset, models, settings, observations)
    metrics: dict[str, Any] = {
        "dataset": dataset.name,
        "kind": dataset.kind,
        "dataset_path": str(dataset.root),
        "method": settings.method,
        "models": models.source,
        "adaptation": getattr(models, "adaptation", None),
        "sequence_length": int(config["sequence"]["length"]),
        "descriptor": (None if descriptor is None else
                       {"name": config["descriptor"]["name"], "weight": descriptor_weight(config, dataset.kind),
                        "similarity": config["descriptor"]["similarity"], "params": descriptor.get_params()}),
        "config": config,
        "platform": {"python": platform.python_version(), "machine": platform.machine()},
        "on_bad_image": on_bad_image,
        **evaluation.metrics,
    }
    skipped_images = evaluation.skipped_images
    metrics["n_skipped_images"] = len(skipped_images)
    metrics["skipped_images"] = skipped_images
    if baseline is not None and skipped_images:
        # the baseline matches every frame's thumbnail and cannot leave frames out
        logger.warning("--baseline %s not run: %d images were skipped", baseline, len(skipped_images))
        metrics["baseline"] = {"method": baseline, "not_run": f"{len(skipped_images)} images were skipped"}
    elif baseline is not None:
        lc = config["loop_closure"]
        b = _run_baseline(baseline, dataset, settings.tolerance, lc["window"], list(settings.recall_at),
                          progress, settings.max_side)
        metrics["baseline"] = b
        evaluation.rows.append({
            "dataset": dataset.name, "method": "baseline: " + baseline, "tolerance": settings.tolerance,
            "accuracy": b["accuracy"], **{f"recall_at_{k}": v for k, v in b["recall_at"].items() if k != "1"},
            "n_queries": b["n_queries"], "n_positives": b["n_positives"]})
    if int(config["sequence"]["length"]) > 0:
        metrics["route_continuity"] = _check_route(dataset, progress, settings.max_side, skipped_images)
    metrics["seconds_total"] = time.perf_counter() - t_start
    write_evaluation(evaluation, metrics, out_dir, title=dataset.name, plots=plots)
    if report:
        from .html_report import write_html_report  # matplotlib and OpenCV only when asked

        page = write_html_report(evaluation, metrics, dataset, out_dir)
        logger.info("report written to %s", page)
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
