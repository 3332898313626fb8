"""Compact maps on a dataset: build one from the map images, localise the queries hierarchically.

The localisation protocol (one map traverse, queries with place-match ground truth):

* ``traverses`` datasets: map = the reference traverse, queries = the query traverse;
* ``sequence`` datasets: map = the frames before the first revisit (the first frame that has
  a listed loop closure), queries = the later frames that have a listed match in the map.

None of the shared datasets has metric positions, so accuracy is place-match accuracy under
the dataset's ground truth (with its frame tolerance), and the frame index along the map
traverse stands in for the position where one is needed (silhouette of points, the cluster
strip). Both are stated in the outputs.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..compact import CompactMap, build_compact_map
from ..encoder import descriptor_input
from ..hierarchical import HierarchicalLocalizer, brute_force_localize
from ..images import read_image
from ..progress import progress_bar
from .metrics import dilate_ground_truth, top1_accuracy

logger = logging.getLogger(__name__)

__all__ = ["LocalizationSplit", "localization_split", "compute_descriptors", "cluster_summary",
           "evaluate_compact", "plot_clusters"]

#: Descriptor parameters used for compact maps (as the observation presets).
DESCRIPTOR_PARAMS = {"gist": {"n_blocks": 2}, "fs": {"k1": 8, "n_rows": 16}}


@dataclass
class LocalizationSplit:
    """Map and query frames of a dataset for localisation.

    Attributes
    ----------
    map_images, query_images : list of Path
    ground_truth : ndarray of bool, shape (n_query, n_map)
        Listed true pairs, dilated by ``tolerance`` frames.
    strict_ground_truth : ndarray of bool, shape (n_query, n_map)
        The listed pairs without tolerance.
    tolerance : int
    protocol : str
        One sentence saying how the split was made.
    """

    map_images: list
    query_images: list
    ground_truth: np.ndarray
    strict_ground_truth: np.ndarray
    tolerance: int
    protocol: str


def localization_split(dataset, *, tolerance: int | None = None) -> LocalizationSplit:
    """Split a :class:`~fabplace.datasets.Dataset` into map and queries (see the module doc).

    Parameters
    ----------
    dataset : Dataset
    tolerance : int, optional
        Frame tolerance; default: the dataset's ``match_tolerance_frames``.

    Returns
    -------
    LocalizationSplit
    """
    tol = dataset.match_tolerance_frames if tolerance is None else int(tolerance)
    gt = np.asarray(dataset.ground_truth, dtype=bool)
    if dataset.kind == "traverses":
        strict = gt
        maps, queries = list(dataset.map_images), list(dataset.query_images)
        protocol = (f"{dataset.name}: map = reference traverse ({len(maps)} frames), queries = query "
                    f"traverse ({len(queries)} frames)")
    else:
        rows = np.flatnonzero(gt.any(axis=1))
        if rows.size == 0:
            raise ValueError(f"{dataset.name}: no listed loop closure, so no localisation queries")
        first = int(rows[0])
        q = rows[rows >= first]
        strict = gt[np.ix_(q, np.arange(first))]
        keep = strict.any(axis=1)
        q, strict = q[keep], strict[keep]
        maps = list(dataset.map_images[:first])
        queries = [dataset.query_images[i] for i in q]
        protocol = (f"{dataset.name}: map = frames 0-{first - 1} (before the first revisit), queries = "
                    f"the {q.size} later frames with a listed match in the map")
    return LocalizationSplit(maps, queries, dilate_ground_truth(strict, tol) if tol else strict.copy(),
                             strict.copy(), tol, protocol)


def compute_descriptors(images, name: str, *, size=None, progress: bool = False, **params) -> np.ndarray:
    """Global descriptor of each image, flattened.

    Parameters
    ----------
    images : sequence of path-like or ndarray
    name : str
        A :data:`fabplace.descriptors.DESCRIPTORS` name (e.g. ``"gist"``, ``"hog"``, ``"fs"``).
    size : (width, height), optional
        Resize every image first (so that images of different datasets are comparable).
    progress : bool, default=False
    **params
        Descriptor parameters (default: :data:`DESCRIPTOR_PARAMS`).

    Returns
    -------
    ndarray of float64, shape (n_images, D)
    """
    import cv2

    from ..descriptors import make_descriptor

    desc = make_descriptor(name, **{**DESCRIPTOR_PARAMS.get(name, {}), **params})
    rows = []
    for im in progress_bar(images, enabled=progress, desc=f"{name} descriptors"):
        img = read_image(im) if not isinstance(im, np.ndarray) else im
        if size is not None:
            img = cv2.resize(img, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
        # a grey camera's frame reaches a colour descriptor as neutral RGB, as in the encoder
        rows.append(np.asarray(desc.compute(descriptor_input(desc, img)), dtype=np.float64).ravel())
    if not rows:
        return np.zeros((0, 0))
    return np.stack(rows)


def cluster_summary(cm: CompactMap, positions=None) -> dict:
    """Quality of a compact map: cluster sizes, inertia and silhouettes.

    Parameters
    ----------
    cm : CompactMap
    positions : ndarray of shape (N, P), optional
        Where the images were captured; default: the map's positions, else the frame index
        (a 1-D proxy for the position along the route).

    Returns
    -------
    dict
    """
    from ..clustering import moment_of_inertia, silhouette

    if positions is None:
        positions = cm.positions
    proxy = positions is None
    if proxy:
        positions = np.arange(cm.n_images, dtype=np.float64)[:, None]
    keep = cm.labels >= 0
    lab = cm.labels[keep]
    X, P = cm.descriptors[keep], np.asarray(positions, dtype=np.float64)[keep]
    sizes = cm.cluster_sizes
    out = {
        "n_clusters": int(cm.n_clusters), "n_images": int(cm.n_images), "method": cm.method,
        "metric": cm.metric, "cluster_size_min": int(sizes.min()), "cluster_size_median": float(np.median(sizes)),
        "cluster_size_max": int(sizes.max()),
        "inertia_descriptors": float(moment_of_inertia(X, lab)),
        "inertia_points": float(moment_of_inertia(P, lab)),
        "silhouette_descriptors": float(silhouette(X, lab, metric=cm.metric)),
        "silhouette_points": float(silhouette(P, lab)),
        "positions": "frame index along the map traverse (no metric positions)" if proxy else "metric",
    }
    return out


def plot_clusters(cm: CompactMap, path, *, title: str = "") -> Path:
    """PNG of the clusters: positions coloured by cluster, or a cluster-vs-frame strip.

    Parameters
    ----------
    cm : CompactMap
    path : path-like
    title : str

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_write

    lab = cm.labels
    cmap = plt.get_cmap("tab20")
    colours = np.where(lab[:, None] >= 0, cmap(lab % 20)[:, :3], 0.85)
    if cm.positions is not None and cm.positions.shape[1] >= 2:
        fig, ax = plt.subplots(figsize=(6, 6))
        ax.scatter(cm.positions[:, 0], cm.positions[:, 1], c=colours, s=8)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    else:
        fig, ax = plt.subplots(figsize=(10, 2.2))
        ax.imshow(colours[None, :, :], aspect="auto", interpolation="nearest")
        ax.set_yticks([])
        ax.set_xlabel("map frame (capture order; colour = cluster, grey = not in a cluster)")
    ax.set_title(title or f"{cm.method}: {cm.n_clusters} clusters of {cm.n_images} images")
    fig.tight_layout()
    path = Path(path)
    with atomic_write(path) as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return path


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def evaluate_compact(split: LocalizationSplit, map_descriptors, query_descriptors, *, n_clusters: int,
                     method: str = "spectral", metric: str = "euclidean", top_k: int = 1,
                     random_state=0) -> tuple[CompactMap, dict]:
    """Hierarchical vs flat localisation of the queries of a split.

    Parameters
    ----------
    split : LocalizationSplit
    map_descriptors : ndarray of shape (n_map, D)
    query_descriptors : ndarray of shape (n_query, D)
    n_clusters : int
    method : {"spectral", "som", "downsample"}
    metric : {"euclidean", "cosine", "correlation"}
    top_k : int
        Clusters searched in the fine step.
    random_state : int

    Returns
    -------
    compact_map : CompactMap
    metrics : dict
        Accuracy (tolerance and strict), cluster hit rate, distance evaluations and time per
        query, for the hierarchical and the flat (brute-force) localisation, plus
        :func:`cluster_summary`.
    """
    cm, build_s = _timed(lambda: build_compact_map(map_descriptors, n_clusters, method=method, metric=metric,
                                                   random_state=random_state))
    hier, t_h = _timed(lambda: HierarchicalLocalizer(cm, top_k=top_k).localize(query_descriptors))
    flat, t_f = _timed(lambda: brute_force_localize(query_descriptors, map_descriptors, metric))
    gt, strict = split.ground_truth, split.strict_ground_truth
    nq = max(len(split.query_images), 1)
    # a query has several true images: a cluster hit = any of them lies in a searched cluster
    lab = cm.labels
    hit = np.array([np.isin(lab[gt[i]], hier.clusters[i]).any() for i in range(gt.shape[0])]) \
        if gt.shape[0] else np.zeros(0, bool)
    has = gt.any(axis=1)
    m = {
        "protocol": split.protocol, "tolerance": split.tolerance,
        "n_map": len(split.map_images), "n_query": len(split.query_images), "top_k": int(top_k),
        "accuracy": top1_accuracy(hier.map_index, gt),
        "accuracy_strict": top1_accuracy(hier.map_index, strict),
        "flat_accuracy": top1_accuracy(flat.map_index, gt),
        "flat_accuracy_strict": top1_accuracy(flat.map_index, strict),
        "cluster_hit_rate": float(hit[has].mean()) if has.any() else float("nan"),
        "distance_evaluations_per_query": float(hier.n_distance_evaluations.mean()) if len(hier) else 0.0,
        "flat_distance_evaluations_per_query": float(len(split.map_images)),
        "ms_per_query": 1e3 * t_h / nq, "flat_ms_per_query": 1e3 * t_f / nq,
        "build_seconds": build_s,
        **{f"map_{k}": v for k, v in cluster_summary(cm).items()},
    }
    return cm, m
