"""Compact maps on a dataset: build one from the map images, localise the queries hierarchically.

The localisation protocol (one map traverse, queries with place-match ground truth):

* ``traverses`` datasets: map = the reference traverse, queries = the query traverse;
* ``sequence`` datasets: map = the frames before the first revisit (the first frame that has
  a listed loop closure), queries = the later frames that have a listed match in the map.

:func:`localization_split` also takes the options of a dataset-specific protocol (a fixed
map end, subsampling, excluded frames, a strict ground truth of the same frame only, an
alternative ground truth); :data:`SPLIT_PRESETS` names those of the shared datasets, and
:func:`load_split` applies them.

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

from ..compact import CompactMap, as_descriptors, build_compact_map
from ..encoder import descriptor_input
from ..hierarchical import HierarchicalLocalizer, brute_force_localize, default_n_clusters
from ..images import DEFAULT_MAX_SIDE, read_image
from ..presets import PRESET_DESCRIPTOR_PARAMS
from ..progress import progress_bar
from .metrics import cluster_hit_rate, dilate_by_frames, top1_accuracy

logger = logging.getLogger(__name__)

__all__ = ["LocalizationSplit", "localization_split", "load_split", "SPLIT_PRESETS", "prepare_image",
           "compute_descriptors", "cluster_summary", "evaluate_compact", "plot_clusters"]

#: Descriptor parameters used for compact maps: those of the observation presets.
DESCRIPTOR_PARAMS = PRESET_DESCRIPTOR_PARAMS


@dataclass
class LocalizationSplit:
    """Map and query frames of a dataset for localisation.

    Attributes
    ----------
    map_images, query_images : list of Path
    ground_truth : ndarray of bool, shape (n_query, n_map)
        Listed true pairs, dilated by ``tolerance`` frames (the main ground truth).
    strict_ground_truth : ndarray of bool, shape (n_query, n_map)
        The listed pairs without tolerance (only the same frame with ``strict="same_frame"``).
    tolerance : int
    protocol : str
        One sentence saying how the split was made.
    map_frames, query_frames : ndarray of int64, shape (n_map,) and (n_query,)
        Index of each map / query image in the dataset's own image lists: the position
        proxy of datasets without metric positions. Default ``arange``.
    alt_ground_truth : ndarray of bool, shape (n_query, n_map)
        An alternative ground truth (``alt_tolerance`` of :func:`localization_split`);
        default ``strict_ground_truth``.
    name : str
        The dataset's name.
    """

    map_images: list
    query_images: list
    ground_truth: np.ndarray
    strict_ground_truth: np.ndarray
    tolerance: int
    protocol: str
    map_frames: np.ndarray | None = None
    query_frames: np.ndarray | None = None
    alt_ground_truth: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        if self.map_frames is None:
            self.map_frames = np.arange(len(self.map_images), dtype=np.int64)
        if self.query_frames is None:
            self.query_frames = np.arange(len(self.query_images), dtype=np.int64)
        if self.alt_ground_truth is None:
            self.alt_ground_truth = self.strict_ground_truth

    @property
    def n_map(self) -> int:
        """Number of map images."""
        return len(self.map_images)

    @property
    def n_query(self) -> int:
        """Number of queries."""
        return len(self.query_images)


#: Named split options of the shared datasets (``../shared/data``): the protocols of the
#: compact-map experiments (``scripts/compact_exp*.py``), for :func:`load_split`.
#:
#: - lip6-outdoor: map = the first traverse (frames 0-459, before the first revisit),
#:   main = listed pairs +- the dataset's tolerance, alt = strict;
#: - corridor: main = matches.csv (k-2..k+2, already expanded), strict = alt = k <-> k;
#: - nordland-64x32: every 4th frame of both traverses minus the dark frames (tunnels,
#:   night), queries without a match dropped, main = strict, alt = +-4 frames (+-1 kept frame).
SPLIT_PRESETS = {
    "lip6-outdoor": {"map_end": 460},
    "corridor": {"tolerance": 0, "strict": "same_frame"},
    "nordland-64x32": {"tolerance": 0, "step": 4, "exclude_list": "dark_frames.txt",
                       "drop_unmatched": True, "alt_tolerance": 4},
}


def _check_frames_option(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def localization_split(dataset, *, tolerance: int | None = None, map_end: int | None = None,
                       step: int = 1, exclude=(), drop_unmatched: bool = False,
                       strict: str = "listed", alt_tolerance: int | None = None) -> LocalizationSplit:
    """Split a :class:`~fabplace.datasets.Dataset` into map and queries (see the module doc).

    Parameters
    ----------
    dataset : Dataset
    tolerance : int, optional
        Frame tolerance of the main ground truth; default: the dataset's
        ``match_tolerance_frames``.
    map_end : int, optional
        ``sequence`` datasets only: the map is frames ``0 .. map_end - 1`` and the queries are
        the later frames with a listed match in it. Default: the first revisit.
    step : int, default=1
        Keep every ``step``-th frame of the map and of the query lists (frames 0, step, ...).
    exclude : collection of str
        Image file names to leave out of the map and the queries (e.g. dark frames).
    drop_unmatched : bool, default=False
        ``traverses`` datasets: drop the queries without a listed match in the map (a
        ``sequence`` split always does).
    strict : {"listed", "same_frame"}, default="listed"
        The strict ground truth: the listed pairs, or only those of the same frame index
        (for a dataset whose list already holds a tolerance, such as VPR-Bench's k-2..k+2).
    alt_tolerance : int, optional
        The alternative ground truth: the listed pairs dilated by this many frames; default:
        the strict ground truth.

    Returns
    -------
    LocalizationSplit
        Tolerances are measured on the frame indices (:func:`dilate_by_frames`), so frames
        left out of the map never stretch them.
    """
    tol = dataset.match_tolerance_frames if tolerance is None else int(tolerance)
    if tol < 0:
        raise ValueError(f"tolerance must be >= 0, got {tol}")
    step = _check_frames_option("step", step, 1)
    if strict not in ("listed", "same_frame"):
        raise ValueError(f"strict must be 'listed' or 'same_frame', got {strict!r}")
    if alt_tolerance is not None:
        alt_tolerance = _check_frames_option("alt_tolerance", alt_tolerance, 0)
    excluded = {str(n) for n in exclude}
    gt = np.asarray(dataset.ground_truth, dtype=bool)

    def kept(images, frames):
        return np.array([i for i in frames if Path(images[i]).name not in excluded], dtype=np.int64)

    def notes(candidates, mf):
        n_out = len(candidates) - mf.size
        return "".join([f", one frame in {step}" if step > 1 else "",
                        f", {n_out} excluded frames left out" if excluded else ""])

    if dataset.kind == "traverses":
        if map_end is not None:
            raise ValueError("map_end applies to 'sequence' datasets; a 'traverses' map is the reference run")
        cand = range(0, len(dataset.map_images), step)
        mf = kept(dataset.map_images, cand)
        qf = kept(dataset.query_images, range(0, len(dataset.query_images), step))
        listed = gt[np.ix_(qf, mf)]
        if drop_unmatched:
            has = listed.any(axis=1)
            qf, listed = qf[has], listed[has]
        protocol = (f"{dataset.name}: map = reference traverse ({mf.size} frames{notes(cand, mf)}), queries = query "
                    f"traverse ({qf.size} frames" + (", those with a listed match" if drop_unmatched else "")
                    + ")")
    else:
        rows = np.flatnonzero(gt.any(axis=1))
        if rows.size == 0:
            raise ValueError(f"{dataset.name}: no listed loop closure, so no localisation queries")
        n = len(dataset.map_images)
        first = int(rows[0]) if map_end is None else _check_frames_option("map_end", map_end, 1)
        if first >= n:
            raise ValueError(f"map_end must be < {n} (the number of frames), got {first}")
        cand = range(0, first, step)
        mf = kept(dataset.map_images, cand)
        qf = kept(dataset.query_images, range(first, n, step))
        listed = gt[np.ix_(qf, mf)]
        has = listed.any(axis=1)
        qf, listed = qf[has], listed[has]
        where = "before the first revisit" if map_end is None else "the first traverse"
        protocol = (f"{dataset.name}: map = frames 0-{first - 1} ({where}{notes(cand, mf)}), queries = "
                    f"the {qf.size} later frames with a listed match in the map")
    strict_gt = listed & (qf[:, None] == mf[None, :]) if strict == "same_frame" else listed.copy()
    main = dilate_by_frames(listed, mf, tol) if tol else listed.copy()
    alt = strict_gt if alt_tolerance is None else (
        dilate_by_frames(listed, mf, alt_tolerance) if alt_tolerance else listed.copy())
    return LocalizationSplit([dataset.map_images[i] for i in mf], [dataset.query_images[i] for i in qf],
                             main, strict_gt, tol, protocol, mf, qf, alt, dataset.name)


def load_split(dataset, preset: str | None = None, **options) -> LocalizationSplit:
    """Split a dataset with the named options of :data:`SPLIT_PRESETS`.

    Parameters
    ----------
    dataset : Dataset or path-like
        A loaded dataset, or its folder (:func:`fabplace.datasets.load_dataset`).
    preset : str, optional
        A :data:`SPLIT_PRESETS` name; default: the options alone.
    **options
        :func:`localization_split` options, overriding the preset's; ``exclude_list`` names a
        file in the dataset folder listing image names to exclude (whitespace-separated).

    Returns
    -------
    LocalizationSplit
    """
    from ..datasets import load_dataset

    if preset is not None and preset not in SPLIT_PRESETS:
        raise ValueError(f"unknown split preset {preset!r}; choose from {', '.join(SPLIT_PRESETS)}")
    if not hasattr(dataset, "ground_truth"):
        dataset = load_dataset(dataset)
    root = Path(dataset.root)
    opts = {**SPLIT_PRESETS.get(preset, {}), **options}
    exclude = set(opts.pop("exclude", ()))
    listing = opts.pop("exclude_list", None)
    if listing is not None:
        f = root / listing
        if f.exists():
            exclude |= set(f.read_text().split())
        else:
            logger.warning("%s not found: no frames excluded", f)
    return localization_split(dataset, exclude=sorted(exclude), **opts)


def prepare_image(image, *, size=None, grey: bool = False, max_side: int | None = DEFAULT_MAX_SIDE) -> np.ndarray:
    """Read (if a path) and optionally convert and resize one image for a global descriptor.

    Parameters
    ----------
    image : path-like or ndarray of uint8, shape (H, W) or (H, W, 3)
    size : (width, height), optional
        Resize to this size (``cv2.INTER_AREA``) unless the image already has it.
    grey : bool, default=False
        Convert to grey first (before resizing, so the resize averages grey levels).
    max_side : int or None, default DEFAULT_MAX_SIDE
        Working resolution of image files (:func:`fabplace.images.read_image`).

    Returns
    -------
    ndarray of uint8, shape (H, W) or (H, W, 3)
    """
    img = image if isinstance(image, np.ndarray) else read_image(image, max_side=max_side)
    if grey:
        from ..images import to_grey

        img = to_grey(img)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(int(s) for s in size):
        import cv2

        img = cv2.resize(img, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)
    return img


def compute_descriptors(images, name, *, size=None, grey: bool = False, progress: bool = False,
                        max_side: int | None = DEFAULT_MAX_SIDE, skipped=(), desc: str | None = None,
                        dtype=np.float64, **params) -> np.ndarray:
    """Global descriptor of each image, flattened.

    The one loop that turns images into whole-image descriptors:
    :func:`fabplace.evaluation.runners.compute_descriptors` and the cached stage
    (:mod:`fabplace.evaluation.cached_stages`) call it.

    Parameters
    ----------
    images : sequence of path-like or ndarray
    name : str or descriptor object
        A :data:`fabplace.descriptors.DESCRIPTORS` name (e.g. ``"gist"``, ``"hog"``, ``"fs"``),
        or an object with ``compute(image)`` (then no ``params``).
    size : (width, height), optional
        Resize every image first (so that images of different datasets are comparable).
    grey : bool, default=False
        Convert every image to grey before resizing (see :func:`prepare_image`).
    progress : bool, default=False
    max_side : int or None, default DEFAULT_MAX_SIDE
        Working resolution of image files.
    skipped : collection of int
        Images not to read (e.g. frames an encoder skipped); their rows are zero.
    desc : str, optional
        Label of the progress bar.
    dtype : dtype or None, default float64
        Of the result; None = the descriptor's own.
    **params
        Descriptor parameters (default: :data:`DESCRIPTOR_PARAMS`).

    Returns
    -------
    ndarray, shape (n_images, D)
        ``(n_images, 0)`` when no image was described.
    """
    if isinstance(name, str):
        from ..descriptors import make_descriptor

        descriptor = make_descriptor(name, **{**DESCRIPTOR_PARAMS.get(name, {}), **params})
        label = name
    else:
        if params:
            raise TypeError(f"descriptor parameters {sorted(params)} given with a descriptor object")
        descriptor, label = name, getattr(name, "name", type(name).__name__)
    skip = {int(i) for i in skipped}
    rows: list = []
    for i, im in enumerate(progress_bar(images, enabled=progress, desc=desc or f"{label} descriptors")):
        if i in skip:
            rows.append(None)
            continue
        img = prepare_image(im, size=size, grey=grey, max_side=max_side)
        # a grey camera's frame reaches a colour descriptor as neutral RGB, as in the encoder
        rows.append(np.asarray(descriptor.compute(descriptor_input(descriptor, img))).ravel())
    good = [r for r in rows if r is not None]
    if not good:
        return np.zeros((len(rows), 0), dtype=dtype or np.float64)
    blank = np.zeros_like(good[0])
    out = np.vstack([blank if r is None else r for r in rows])
    return out if dtype is None else out.astype(dtype, copy=False)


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


def _interleaved_median(fns, repeats):
    """Run each function ``repeats`` times, interleaved; first outputs and median seconds."""
    outs, times = [None] * len(fns), [[] for _ in fns]
    for r in range(repeats):
        for i, fn in enumerate(fns):
            out, t = _timed(fn)
            times[i].append(t)
            if r == 0:
                outs[i] = out
    return outs, [float(np.median(t)) for t in times]


def evaluate_compact(split: LocalizationSplit, map_descriptors, query_descriptors, *, n_clusters=None,
                     method: str = "spectral", metric: str = "euclidean", top_k=1,
                     miss_rate: float = 0.1, random_state=0, repeats: int = 5) -> tuple[CompactMap, dict]:
    """Hierarchical vs flat localisation of the queries of a split.

    Parameters
    ----------
    split : LocalizationSplit
    map_descriptors : ndarray of shape (n_map, D)
    query_descriptors : ndarray of shape (n_query, D)
    n_clusters : int, optional
        Default :func:`fabplace.hierarchical.default_n_clusters` (round(sqrt(n_map))).
    method : {"spectral", "som", "downsample"}
    metric : {"euclidean", "cosine", "correlation"}
    top_k : int or "auto"
        Clusters searched in the fine step ("auto": the calibrated gap rule of
        :class:`~fabplace.hierarchical.HierarchicalLocalizer`).
    miss_rate : float in (0, 1), default=0.1
        With ``top_k="auto"``: target fraction of the map's own images whose nearest other
        image is in an unsearched cluster.
    random_state : int
    repeats : int >= 1, default=5
        Timing: the flat and the hierarchical localisation of all queries (one batch each)
        are run ``repeats`` times, interleaved; the median is reported.

    Returns
    -------
    compact_map : CompactMap
    metrics : dict
        Accuracy (tolerance and strict), cluster hit rate, distance evaluations and time per
        query, for the hierarchical and the flat (brute-force) localisation, their ratios,
        plus :func:`cluster_summary`. Building the map and calibrating "auto" count in
        ``build_seconds``, not in the query time.
    """
    if isinstance(repeats, bool) or not isinstance(repeats, (int, np.integer)) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1; got {repeats!r}")
    n_map = len(split.map_images)
    if n_clusters is None:
        n_clusters = default_n_clusters(max(n_map, 1))

    def build():
        cm = build_compact_map(map_descriptors, n_clusters, method=method, metric=metric,
                               random_state=random_state)
        return cm, HierarchicalLocalizer(cm, top_k=top_k, miss_rate=miss_rate, random_state=random_state)

    (cm, loc), build_s = _timed(build)
    Q = as_descriptors(query_descriptors, "query descriptors", n_features=cm.n_features, allow_empty=True)
    (hier, flat), (t_h, t_f) = _interleaved_median(
        [lambda: loc.localize(Q), lambda: brute_force_localize(Q, map_descriptors, metric)], int(repeats))
    gt, strict = split.ground_truth, split.strict_ground_truth
    nq = max(len(split.query_images), 1)
    # a query has several true images: a cluster hit = any of them lies in a searched cluster
    hit_rate = cluster_hit_rate(hier.clusters, cm.labels, gt) if gt.shape[0] else float("nan")
    searched = (hier.clusters >= 0).sum(axis=1)
    acc, flat_acc = top1_accuracy(hier.map_index, gt), top1_accuracy(flat.map_index, gt)
    m = {
        "protocol": split.protocol, "tolerance": split.tolerance,
        "n_map": n_map, "n_query": len(split.query_images), "top_k": top_k if top_k == "auto" else int(top_k),
        "miss_rate": float(miss_rate) if top_k == "auto" else None, "gap_ratio": loc.gap_ratio,
        # the per-query ratios: bin edges of the nearest-representative distance, ratio per bin
        "gap_rule": None if loc.gap_rule is None else {
            "edges": [float(e) for e in loc.gap_rule.edges], "ratios": [float(r) for r in loc.gap_rule.ratios]},
        "clusters_searched_mean": float(searched.mean()) if len(hier) else 0.0,
        "clusters_searched_max": int(searched.max()) if len(hier) else 0,
        "accuracy": acc,
        "accuracy_strict": top1_accuracy(hier.map_index, strict),
        "flat_accuracy": flat_acc,
        "flat_accuracy_strict": top1_accuracy(flat.map_index, strict),
        "accuracy_ratio": acc / flat_acc if flat_acc > 0 else float("nan"),
        "nearest_neighbour_recall": float(np.mean(hier.map_index == flat.map_index)) if len(hier) else float("nan"),
        "cluster_hit_rate": hit_rate,
        "distance_evaluations_per_query": float(hier.n_distance_evaluations.mean()) if len(hier) else 0.0,
        "flat_distance_evaluations_per_query": float(n_map),
        "ms_per_query": 1e3 * t_h / nq, "flat_ms_per_query": 1e3 * t_f / nq,
        "time_ratio": t_h / t_f if t_f > 0 else float("nan"),
        "timing": f"one batch of all queries, median of {int(repeats)} interleaved repeats",
        "build_seconds": build_s,
        **{f"map_{k}": v for k, v in cluster_summary(cm).items()},
    }
    return cm, m
