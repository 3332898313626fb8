"""Leave-one-dataset-out: models trained without a dataset, evaluated on it.

A claim that fabplace works "where it has never been" needs models that have never seen the
environment they are scored on. For every dataset X of a collection, this trains a full
model bundle (vocabulary, binarisers, Chow-Liu tree) on the *map side* of every other
dataset (a sequence's frames before its first revisit, a traverse's reference run; never a
query), evaluates it on X, and puts it beside the thumbnail baseline and the shipped models
on X, all in the same run.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..datasets import Dataset

logger = logging.getLogger(__name__)

__all__ = ["SOURCES", "map_side_images", "pooled_map_side_images", "leave_one_out"]


def map_side_images(dataset: Dataset, *, max_images: int | None = None) -> list[Path]:
    """The images of a dataset that a map is built from (never its queries).

    Parameters
    ----------
    dataset : Dataset
    max_images : int, optional
        Take at most this many, evenly spaced (so that one large dataset does not outweigh
        the others in a training set).

    Returns
    -------
    list of Path
        Traverses: the reference run. Sequences: the frames before the first listed
        revisit (all frames when none is listed).
    """
    if max_images is not None and (isinstance(max_images, bool) or int(max_images) != max_images
                                   or max_images < 1):
        raise ValueError(f"max_images must be a positive integer or None, got {max_images!r}")
    if dataset.kind == "traverses":
        images = list(dataset.map_images)
    else:
        rows = np.flatnonzero(np.asarray(dataset.ground_truth, dtype=bool).any(axis=1))
        first = int(rows[0]) if rows.size else len(dataset.map_images)
        images = list(dataset.map_images[:first])
    if max_images is not None and len(images) > max_images:
        idx = np.unique(np.linspace(0, len(images) - 1, int(max_images)).round().astype(int))
        images = [images[i] for i in idx]
    return images


def pooled_map_side_images(
    datasets: Sequence[Dataset], *, max_per_dataset: int | None = None,
) -> tuple[list[Path], list[dict[str, Any]]]:
    """The map sides of several datasets, one after the other (a multi-environment training set).

    Parameters
    ----------
    datasets : sequence of Dataset
        At least one; names must be distinct.
    max_per_dataset : int, optional
        At most this many images from each, evenly spaced (:func:`map_side_images`), so that
        one large dataset does not outweigh the others.

    Returns
    -------
    images : list of Path
        The datasets' map-side images in the order given (never a query).
    sources : list of dict
        Per dataset: ``dataset`` (name), ``n_images``, ``first_image`` and ``last_image``
        (file names), the recipe to record with a bundle.
    """
    datasets = list(datasets)
    if not datasets:
        raise ValueError("pooled_map_side_images needs at least one dataset")
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        raise ValueError(f"datasets are named more than once: {names}")
    images: list[Path] = []
    sources: list[dict[str, Any]] = []
    for ds in datasets:
        imgs = map_side_images(ds, max_images=max_per_dataset)
        if not imgs:
            raise ValueError(f"dataset {ds.name!r} has no map-side images")
        images.extend(imgs)
        sources.append({"dataset": ds.name, "n_images": len(imgs),
                        "first_image": Path(imgs[0]).name, "last_image": Path(imgs[-1]).name})
    return images, sources


def _summary(metrics: Mapping[str, Any]) -> dict[str, Any]:
    out = {k: metrics.get(k) for k in ("accuracy", "recall_at_100_precision", "average_precision")}
    out["baseline_accuracy"] = metrics.get("baseline", {}).get("accuracy")
    return out


#: Training sets of :func:`leave_one_out`: all the other datasets together, each other one
#: alone, or both (all first).
SOURCES = ("all", "each", "both")


def _training_sets(held: Dataset, datasets: Sequence[Dataset], sources: str) -> list[list[Dataset]]:
    others = [d for d in datasets if d is not held]
    sets = [others] if sources in ("all", "both") else []
    if sources == "each" or (sources == "both" and len(others) > 1):
        sets += [[d] for d in others]
    return sets


def leave_one_out(
    datasets: Sequence[Dataset],
    config: dict,
    out_dir,
    *,
    observations: str = "bow+colour+edge",
    n_words: int = 1500,
    max_train_per_dataset: int = 460,
    shipped_models=None,
    random_state: int = 0,
    verify_traverses: bool = False,
    held_out: Sequence[str] | None = None,
    sources: str = "all",
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Evaluate, on each dataset, models trained on the map sides of the others.

    Parameters
    ----------
    datasets : sequence of Dataset
        At least two, with distinct names.
    config : dict
        Resolved configuration for every evaluation.
    out_dir : path-like
        Receives ``<dataset>/loo/`` (``<dataset>/loo-<other>/`` for a single-source bundle)
        and ``<dataset>/shipped/`` (each a full ``fabplace evaluate`` output, thumbnail
        baseline included).
    observations : str
        Observation preset of the trained bundles (the shipped default's by default).
    n_words : int
        Vocabulary size.
    max_train_per_dataset : int
        Training images taken from each other dataset's map side, at most.
    shipped_models : Models, optional
        Also evaluated on every dataset, for comparison.
    random_state : int
    verify_traverses : bool
        Keep geometric verification on for traverse datasets (their top-1 and Recall@K are
        taken before it; off by default because RANSAC on thousands of queries dominates
        the run time). Sequences keep the configuration's setting.
    held_out : sequence of str, optional
        Names of the datasets to hold out and evaluate on (default: every one). The others
        of ``datasets`` still provide training images.
    sources : {"all", "each", "both"}
        What the bundles of a held-out dataset are trained on: all the other datasets
        together (one bundle), each other one alone (one bundle each), or both, so that the
        rows of a held-out dataset compare models from several environments with models
        from one (``n_sources``).
    progress : bool

    Returns
    -------
    list of dict
        One row per held-out dataset and training set (all others first): the
        trained-without figures (``loo_*``), the shipped models' (``shipped_*``, the same on
        every row of a dataset), the baseline's top-1 accuracy, what the models were trained
        on (``trained_on``) and from how many datasets (``n_sources``).
    """
    from ..training import train_models
    from .run import evaluate_dataset

    datasets = list(datasets)
    if len(datasets) < 2:
        raise ValueError("leave-one-out needs at least two datasets")
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        raise ValueError(f"datasets are named more than once: {names}")
    if sources not in SOURCES:
        raise ValueError(f"sources must be one of {SOURCES}, got {sources!r}")
    if held_out is not None:
        unknown = sorted(set(held_out) - set(names))
        if unknown:
            raise ValueError(f"held_out names {unknown} are not among the datasets {names}")
    out = Path(out_dir)
    rows = []
    for held in datasets:
        if held_out is not None and held.name not in held_out:
            continue
        cfg = config
        if held.kind == "traverses" and not verify_traverses:
            cfg = {**config, "loop_closure": {**config["loop_closure"], "geometric_verification": False}}
        shipped_summary = None
        for train_set in _training_sets(held, datasets, sources):
            train_images, taken = pooled_map_side_images(train_set, max_per_dataset=max_train_per_dataset)
            trained_on = ", ".join(f"{t['dataset']} ({t['n_images']})" for t in taken)
            logger.info("%s: training %s on %s", held.name, observations, trained_on)
            models = train_models(train_images, observations=observations, n_words=n_words,
                                  random_state=random_state, progress=progress)
            models.source = f"trained without {held.name} on {trained_on}"
            sub = "loo" if len(train_set) == len(datasets) - 1 else f"loo-{train_set[0].name}"
            loo = evaluate_dataset(held, models, cfg, out / held.name / sub, progress=progress,
                                   plots=False, baseline="thumbnail")
            row = {"dataset": held.name, "trained_on": trained_on, "n_sources": len(train_set),
                   **{f"loo_{k}": v for k, v in _summary(loo).items() if k != "baseline_accuracy"},
                   "baseline_accuracy": loo["baseline"]["accuracy"]}
            if shipped_models is not None:
                if shipped_summary is None:
                    shipped = evaluate_dataset(held, shipped_models, cfg, out / held.name / "shipped",
                                               progress=progress, plots=False)
                    shipped_summary = {f"shipped_{k}": v for k, v in _summary(shipped).items()
                                       if k != "baseline_accuracy"}
                row.update(shipped_summary)
            rows.append(row)
    return rows
