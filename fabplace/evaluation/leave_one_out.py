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

__all__ = ["map_side_images", "leave_one_out"]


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


def _summary(metrics: Mapping[str, Any]) -> dict[str, Any]:
    out = {k: metrics.get(k) for k in ("accuracy", "recall_at_100_precision", "average_precision")}
    out["baseline_accuracy"] = metrics.get("baseline", {}).get("accuracy")
    return out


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
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Evaluate, on each dataset, models trained on the map sides of the others.

    Parameters
    ----------
    datasets : sequence of Dataset
        At least two.
    config : dict
        Resolved configuration for every evaluation.
    out_dir : path-like
        Receives ``<dataset>/loo/`` and ``<dataset>/shipped/`` (each a full
        ``fabplace evaluate`` output, thumbnail baseline included).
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
    progress : bool

    Returns
    -------
    list of dict
        One row per dataset: the trained-without figures (``loo_*``), the shipped models'
        (``shipped_*``), the baseline's top-1 accuracy, and what the models were trained on.
    """
    from ..training import train_models
    from .run import evaluate_dataset

    if len(datasets) < 2:
        raise ValueError("leave-one-out needs at least two datasets")
    out = Path(out_dir)
    rows = []
    for held in datasets:
        cfg = config
        if held.kind == "traverses" and not verify_traverses:
            cfg = {**config, "loop_closure": {**config["loop_closure"], "geometric_verification": False}}
        train_images: list[Path] = []
        sources = []
        for other in datasets:
            if other is held:
                continue
            imgs = map_side_images(other, max_images=max_train_per_dataset)
            train_images.extend(imgs)
            sources.append(f"{other.name} ({len(imgs)})")
        logger.info("%s: training %s on %s", held.name, observations, ", ".join(sources))
        models = train_models(train_images, observations=observations, n_words=n_words,
                              random_state=random_state, progress=progress)
        models.source = f"trained without {held.name} on {', '.join(sources)}"
        loo = evaluate_dataset(held, models, cfg, out / held.name / "loo", progress=progress,
                               plots=False, baseline="thumbnail")
        row = {"dataset": held.name, "trained_on": ", ".join(sources),
               **{f"loo_{k}": v for k, v in _summary(loo).items() if k != "baseline_accuracy"},
               "baseline_accuracy": loo["baseline"]["accuracy"]}
        if shipped_models is not None:
            shipped = evaluate_dataset(held, shipped_models, cfg, out / held.name / "shipped",
                                       progress=progress, plots=False)
            row.update({f"shipped_{k}": v for k, v in _summary(shipped).items() if k != "baseline_accuracy"})
        rows.append(row)
    return rows
