"""Cached, parallel stages of experiments over many images: descriptors, observations, clusterings.

An experiment that sweeps a grid (descriptors x distances x numbers of clusters) needs the
same per-image results many times. Each stage here computes them once, in worker processes
when ``jobs > 1``, and keeps them as ``.npz`` files (:func:`fabplace.io.save_npz`: atomic,
JSON header, no pickle) in a cache folder of the caller's choice, never in the data folder.

- :func:`image_descriptors` / :func:`split_descriptors`: global descriptors of images, with
  each image's computing time;
- :func:`bow_observations`: binary observations of a shipped model bundle;
- :func:`cached_compact_map`: the labels of :func:`fabplace.compact.build_compact_map`.

A cache file's name holds a digest of everything that determines its content (image paths,
image size, descriptor parameters; for clusterings the descriptors themselves), so a change
of inputs never reads a stale file. An unreadable file is recomputed, with a warning.
"""
from __future__ import annotations

import hashlib
import json
import logging
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from ..exceptions import FormatError
from ..io import load_npz, save_npz
from ..progress import progress_bar

logger = logging.getLogger(__name__)

__all__ = ["image_descriptors", "split_descriptors", "bow_observations", "cached_compact_map",
           "run_parallel", "CHUNK"]

#: Images per task of the worker processes (large enough to amortise the start of a task).
CHUNK = 16
_DESC_KIND = "compact_exp_descriptors"
_OBS_KIND = "compact_exp_observations"
_LABELS_KIND = "compact_exp_labels"


def _key(*parts) -> str:
    """Short digest of JSON-able parts (the cache key)."""
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _prepare(cache_dir: Path) -> Path:
    """Create the cache folder, with a .gitignore so its files are never committed."""
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    ignore = cache_dir / ".gitignore"
    if not ignore.exists():
        ignore.write_text("# cache of fabplace.evaluation.cached_stages: safe to delete\n*\n")
    return cache_dir


def run_parallel(fn: Callable, items: Sequence, jobs: int, desc: str) -> list:
    """``[fn(item) for item in items]``, in ``jobs`` worker processes when ``jobs > 1``.

    Parameters
    ----------
    fn : callable
        A module-level function (it is sent to the workers by reference).
    items : sequence
    jobs : int
        Worker processes; 1 = in this process.
    desc : str
        Label of the progress bar.

    Returns
    -------
    list
        The results, in the order of ``items``.
    """
    if jobs > 1 and len(items) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            return list(progress_bar(ex.map(fn, items), desc=desc, total=len(items)))
    return [fn(it) for it in progress_bar(items, desc=desc, total=len(items))]


def _describe_chunk(args):
    """Worker: (paths, size, {name: params}) -> ({name: (n, D)}, {name: ms per image (n,)}).

    Each image is read (and resized) once; each descriptor is timed on its own.
    """
    paths, size, params = args
    from ..descriptors import make_descriptor
    from .compact_eval import compute_descriptors, prepare_image

    descs = {n: make_descriptor(n, **p) for n, p in params.items()}
    out = {n: [] for n in params}
    ms = {n: [] for n in params}
    for p in paths:
        # the experiments' common size compares grey images: convert before resizing
        img = prepare_image(p, size=size, grey=size is not None)
        for n, d in descs.items():
            t0 = time.perf_counter()
            out[n].append(compute_descriptors([img], d, dtype=None))
            ms[n].append((time.perf_counter() - t0) * 1e3)
    return {n: np.vstack(v) for n, v in out.items()}, {n: np.asarray(v) for n, v in ms.items()}


def image_descriptors(paths: Sequence[Path], cache_dir: Path, *, descriptors: Mapping[str, Mapping],
                      tag: str, size=None, jobs: int = 2):
    """Global descriptors of a list of images, cached.

    Parameters
    ----------
    paths : sequence of Path
    cache_dir : Path
        Folder of the cache files (created).
    descriptors : mapping of str to mapping
        Descriptor name -> parameters of :func:`fabplace.descriptors.make_descriptor`.
    tag : str
        Human-readable part of the cache file name (e.g. ``"lip6_map"``).
    size : (width, height) or None
        Convert every image to grey and resize it (``INTER_AREA``) to this size first;
        None = the image as read.
    jobs : int, default=2
        Worker processes.

    Returns
    -------
    X : dict of str to ndarray, shape (n_images, D)
    ms : dict of str to ndarray, shape (n_images,)
        Computing time per image (ms), measured in the worker that computed it (including
        any contention with other jobs at the time); read back from the cache when cached.
    """
    names = tuple(descriptors)
    params = {n: dict(descriptors[n]) for n in names}
    if not paths:
        raise ValueError(f"{tag}: no images to describe")
    cache_dir = _prepare(cache_dir)
    key = _key([str(p) for p in paths], size, params)
    f = cache_dir / f"desc_{tag}_{'native' if size is None else 'x'.join(map(str, size))}_{key}.npz"
    if f.exists():
        try:
            arrays, header = load_npz(f, _DESC_KIND, max_version=1)
            if header["params"].get("n") == len(paths) and all(f"X_{n}" in arrays for n in names):
                return ({n: arrays[f"X_{n}"] for n in names}, {n: arrays[f"ms_{n}"] for n in names})
        except (FormatError, KeyError):
            logger.warning("cache %s unreadable; recomputing", f)
    t0 = time.perf_counter()
    items = [(list(paths[i:i + CHUNK]), size, params) for i in range(0, len(paths), CHUNK)]
    res = run_parallel(_describe_chunk, items, jobs, f"descriptors {tag}")
    X = {n: np.vstack([r[0][n] for r in res]) for n in names}
    ms = {n: np.concatenate([r[1][n] for r in res]) for n in names}
    arrays = {**{f"X_{n}": X[n] for n in names}, **{f"ms_{n}": ms[n] for n in names}}
    wall = time.perf_counter() - t0
    save_npz(f, _DESC_KIND, arrays, format_version=1,
             params={"n": len(paths), "size": size, "descriptor_params": params, "first": str(paths[0]),
                     "wall_s": wall})
    logger.info("%s: %d images, descriptors in %.1f s (%s per image)", tag, len(paths), wall,
                ", ".join(f"{n} {ms[n].mean():.1f} ms" for n in names))
    return X, ms


def split_descriptors(split, cache_dir: Path, *, descriptors: Mapping[str, Mapping], tag: str,
                      size=None, jobs: int = 2):
    """Map and query descriptors of a localisation split, cached.

    Parameters
    ----------
    split : LocalizationSplit
        Has ``map_images`` and ``query_images``.
    cache_dir, descriptors, size, jobs
        As :func:`image_descriptors`.
    tag : str
        Cache-name part of the split (``"<tag>_map"``, ``"<tag>_query"``).

    Returns
    -------
    D : dict of str to (ndarray (n_map, D), ndarray (n_query, D))
    ms : dict of str to float
        Mean computing time per image (ms) over the map and query images.
    """
    Xm, msm = image_descriptors(split.map_images, cache_dir, descriptors=descriptors, tag=f"{tag}_map",
                                size=size, jobs=jobs)
    Xq, msq = image_descriptors(split.query_images, cache_dir, descriptors=descriptors, tag=f"{tag}_query",
                                size=size, jobs=jobs)
    return ({n: (Xm[n], Xq[n]) for n in Xm},
            {n: float(np.concatenate([msm[n], msq[n]]).mean()) for n in Xm})


def _encode_chunk(args):
    """Worker: (paths, bundle name) -> observations (n, V) of the bundle's encoder."""
    paths, bundle = args
    from ..training import load_models

    rows, _ = load_models(name=bundle).encoder.encode_many(list(paths))
    return rows


def bow_observations(paths: Sequence[Path], cache_dir: Path, *, tag: str, bundle: str = "bow",
                     jobs: int = 2) -> np.ndarray:
    """Binary observations of a shipped model bundle, cached.

    Parameters
    ----------
    paths : sequence of Path
    cache_dir : Path
    tag : str
        Human-readable part of the cache file name.
    bundle : str, default="bow"
        Name for :func:`fabplace.training.load_models`.
    jobs : int, default=2

    Returns
    -------
    ndarray of uint8, shape (n_images, V)
    """
    if not paths:
        raise ValueError(f"{tag}: no images to encode")
    cache_dir = _prepare(cache_dir)
    key = _key([str(p) for p in paths], bundle)
    f = cache_dir / f"obs_{bundle}_{tag}_{key}.npz"
    if f.exists():
        try:
            arrays, _ = load_npz(f, _OBS_KIND, max_version=1, required=("Z",))
            if arrays["Z"].shape[0] == len(paths):
                return arrays["Z"]
        except FormatError:
            logger.warning("cache %s unreadable; recomputing", f)
    t0 = time.perf_counter()
    items = [(list(paths[i:i + CHUNK]), bundle) for i in range(0, len(paths), CHUNK)]
    Z = np.vstack(run_parallel(_encode_chunk, items, jobs, f"encoding {tag}")).astype(np.uint8)
    wall = time.perf_counter() - t0
    save_npz(f, _OBS_KIND, {"Z": Z}, format_version=1,
             params={"n": len(paths), "bundle": bundle, "wall_s": wall})
    logger.info("%s: encoded %d images with %r in %.1f s", tag, len(paths), bundle, wall)
    return Z


def cached_compact_map(X, n_clusters: int, *, method: str, metric: str, cache_dir: Path, tag: str,
                       random_state: int = 0, positions=None, **params):
    """:func:`~fabplace.compact.build_compact_map` with its labels cached (and its time).

    Parameters
    ----------
    X : ndarray, shape (n_images, D)
        Descriptors (part of the cache key, by digest).
    n_clusters : int
    method, metric : str
        As :func:`~fabplace.compact.build_compact_map`.
    cache_dir : Path
        The labels go to ``<cache_dir>/labels/``.
    tag : str
        Human-readable part of the cache file name.
    random_state : int, default=0
        Seed of the clustering (an int, so that it can key the cache).
    positions : ndarray, shape (n_images, P), optional
        Capture positions of the map (not part of the key: they do not change the labels).
    **params
        Further :func:`~fabplace.compact.build_compact_map` parameters.

    Returns
    -------
    compact_map : CompactMap
    seconds : float
        Wall time of the clustering when it was computed.
    """
    from ..compact import CompactMap, build_compact_map

    if isinstance(random_state, bool) or not isinstance(random_state, (int, np.integer)):
        raise TypeError(f"random_state must be an int to key the cache, got {type(random_state).__name__}")
    cache_dir = _prepare(Path(cache_dir) / "labels")
    key = _key(tag, method, metric, int(n_clusters), int(random_state), params,
               hashlib.sha1(np.ascontiguousarray(X).tobytes()).hexdigest())
    f = cache_dir / f"{tag}_{method}_{metric}_{n_clusters}_{key}.npz"
    if f.exists():
        try:
            arrays, header = load_npz(f, _LABELS_KIND, max_version=1, required=("labels",))
            cm = CompactMap(X, arrays["labels"], positions=positions, metric=metric, method=method)
            return cm, float(header["params"]["seconds"])
        except (FormatError, KeyError, ValueError):
            logger.warning("cache %s unreadable; recomputing", f)
    t0 = time.perf_counter()
    cm = build_compact_map(X, int(n_clusters), method=method, metric=metric, positions=positions,
                           random_state=int(random_state), **params)
    sec = time.perf_counter() - t0
    # a "downsample" map labels its non-kept images -1: store them as they are
    lab = np.where(cm.labels >= 0, cm.label_values[np.clip(cm.labels, 0, None)], -1)
    save_npz(f, _LABELS_KIND, {"labels": lab.astype(np.int64)}, format_version=1,
             params={"seconds": sec, "method": method, "metric": metric, "n_clusters": int(n_clusters)})
    return cm, sec
