"""Shared machinery of the compact-map experiments (fabplace issue 5, paper A).

Used by ``scripts/compact_exp*.py``; not part of the library. Provides:

- the dataset protocols (:func:`load_protocol`): which frames form the map, which are the
  queries, the place-match ground truth (main tolerance and an alternative one), and the frame
  index used as a 1-D position proxy (none of our datasets has metric positions);
- global descriptors fs / hog / gist for every frame a protocol needs, computed once (2 worker
  processes by default) and cached as ``.npz`` under ``<out>/cache/`` (never in the data
  folder), with the per-image computing time;
- cached clusterings (labels of build_compact_map), timing helpers, Markdown + CSV writers,
  the common command line.

Threads: BLAS / OpenMP / numba are pinned to one thread per process *before* numpy is
imported. On this 2-core machine, shared with other jobs, multi-threaded BLAS made one spectral
clustering of 460 points 10-40x slower (oversubscription); see the experiment headers.
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Sequence  # noqa: E402

import numpy as np  # noqa: E402

from fabplace.datasets import load_dataset  # noqa: E402
from fabplace.evaluation.report import markdown_table, write_csv  # noqa: E402
from fabplace.exceptions import FormatError  # noqa: E402
from fabplace.io import load_npz, save_npz  # noqa: E402
from fabplace.presets import PRESET_DESCRIPTOR_PARAMS  # noqa: E402
from fabplace.progress import progress_bar  # noqa: E402

logger = logging.getLogger("compact")

#: Default data folder: <repo>/../shared/data (the tests' convention).
DATA_ROOT = Path(__file__).resolve().parents[2] / "shared" / "data"
DATASETS = ("lip6-outdoor", "corridor", "nordland-64x32")
SHORT = {"lip6-outdoor": "lip6", "corridor": "corridor", "nordland-64x32": "nordland"}
#: The three descriptors of paper A, with the project's preset sizes (FS 16 rows x 8
#: coefficients = 128, HOG 8 bands x 8 bins = 64, gist 32 Gabor filters x 2x2 blocks = 128).
DESCRIPTOR_NAMES = ("fs", "hog", "gist")
DESCRIPTOR_PARAMS = {
    "fs": dict(PRESET_DESCRIPTOR_PARAMS.get("fs", {"k1": 8, "n_rows": 16})),
    "hog": {},
    "gist": dict(PRESET_DESCRIPTOR_PARAMS.get("gist", {"n_blocks": 2})),
}
METRICS = ("euclidean", "cosine", "correlation")
NC_GRID = tuple(range(10, 101, 10))
SEED = 0
LIP6_MAP_END = 460  # frames 0..459: the first traverse, before the first revisit
NORDLAND_STEP = 4
#: Experiment 4: every image resized (grey, INTER_AREA) to nordland's native 64x32 (w x h)
COMMON_SIZE = (64, 32)

POSITIONS_CAVEAT = (
    "**Positions caveat.** None of the datasets has metric positions. Localisation is scored "
    "with the place-match ground truth (a query is correct when the chosen map frame is a true "
    "match, within the stated tolerance), never in metres. Wherever paper A uses capture "
    "positions (inertia / silhouette *of points*, localisation *error*), the **frame index "
    "along the traverse** is used as a 1-D position proxy: the index in the dataset's image "
    "list (lip6-outdoor 0..1062, corridor 0..110, nordland 0..3575 in its every-10th-frame "
    "list). Frame distances are not metres; they are only comparable within a dataset, and "
    "a route that revisits a street (lip6) makes the proxy call two views of one place far apart."
)
SEED_NOTE = (
    f"Seeds: random_state={SEED} for every random step (spectral clustering's k-means, the "
    "SOM sample order, FAB-MAP's constructor); everything else is deterministic."
)


# ----------------------------------------------------------------------------- protocols
@dataclass
class Protocol:
    """One dataset's localisation protocol.

    Attributes
    ----------
    name : str
    map_paths, query_paths : list of Path
        Map frames (capture order) and query frames.
    map_frames, query_frames : ndarray of int64
        Frame index of each map / query image in the dataset's own list (position proxy).
    gt : ndarray of bool, shape (n_query, n_map)
        Main ground truth (with the main tolerance already applied).
    gt_alt : ndarray of bool, shape (n_query, n_map)
        Alternative ground truth (strict for lip6 and corridor, looser for nordland).
    true_frames : list of ndarray
        Per query, the frame indices of its listed (strict) matches in the map; used for the
        error in frames.
    gt_label, gt_alt_label, description : str
    """

    name: str
    map_paths: list
    query_paths: list
    map_frames: np.ndarray
    query_frames: np.ndarray
    gt: np.ndarray
    gt_alt: np.ndarray
    true_frames: list
    gt_label: str
    gt_alt_label: str
    description: str
    extra: dict = field(default_factory=dict)

    @property
    def n_map(self) -> int:
        return len(self.map_paths)

    @property
    def n_query(self) -> int:
        return len(self.query_paths)

    @property
    def short(self) -> str:
        return SHORT.get(self.name, self.name)


def _dilate_by_frames(listed: np.ndarray, map_frames: np.ndarray, tol: int) -> np.ndarray:
    """out[i, j] = some listed match m of query i has |frame(m) - frame(j)| <= tol.

    Works on frame indices, not column indices, so gaps in the map (dropped dark frames,
    subsampling) do not stretch the tolerance.
    """
    out = np.zeros_like(listed)
    for i in range(listed.shape[0]):
        m = map_frames[listed[i]]
        if m.size:
            d = np.abs(map_frames[:, None] - m[None, :]).min(axis=1)
            out[i] = d <= tol
    return out


def load_protocol(name: str, data_root: Path = DATA_ROOT) -> Protocol:
    """The protocol of one dataset (see the module docstring and each description)."""
    root = Path(data_root) / name
    if not root.exists():
        raise SystemExit(f"dataset folder {root} not found; pass --data <folder holding {name}/>")
    ds = load_dataset(root)
    if name == "lip6-outdoor":
        tol = int(ds.match_tolerance_frames or 10)
        n = LIP6_MAP_END
        listed_all = ds.ground_truth[n:, :n]
        q_keep = np.flatnonzero(listed_all.any(axis=1))
        listed = listed_all[q_keep]
        map_frames = np.arange(n, dtype=np.int64)
        query_frames = (n + q_keep).astype(np.int64)
        gt = _dilate_by_frames(listed, map_frames, tol)
        desc = (f"lip6-outdoor (sequence): map = frames 0..{n - 1} (first traverse), queries = "
                f"the {q_keep.size} frames >= {n} with a listed match in the map (of "
                f"{ds.n_query - n}; {int((ds.ground_truth[n:].any(1) & ~ds.ground_truth[n:, :n].any(1)).sum())} "
                f"others match only frames >= {n}). Main: correct if the chosen map frame is within "
                f"+-{tol} frames of a listed match (dataset.json match_tolerance_frames); alt = strict (+-0).")
        return Protocol(name, [ds.map_images[i] for i in range(n)],
                        [ds.query_images[i] for i in query_frames], map_frames, query_frames,
                        gt, listed.copy(), [map_frames[r] for r in listed],
                        f"+-{tol} frames", "strict +-0", desc, {"tolerance": tol})
    if name == "corridor":
        listed = ds.ground_truth.copy()
        n_m, n_q = ds.n_map, ds.n_query
        strict = np.zeros_like(listed)
        k = np.arange(min(n_m, n_q))
        strict[k, k] = True
        strict &= listed
        desc = (f"corridor (traverses): map = the {n_m} reference frames, queries = the {n_q} "
                "query frames. Main: matches.csv (query k matches reference k-2..k+2, the "
                "VPR-Bench tolerance, already expanded); alt = strict k <-> k.")
        mf = np.arange(n_m, dtype=np.int64)
        return Protocol(name, list(ds.map_images), list(ds.query_images), mf,
                        np.arange(n_q, dtype=np.int64), listed, strict,
                        [mf[r] for r in strict], "matches.csv (+-2)", "strict k<->k", desc)
    if name == "nordland-64x32":
        dark_file = root / "dark_frames.txt"
        dark = set(dark_file.read_text().split()) if dark_file.exists() else set()
        names_m = [p.name for p in ds.map_images]
        names_q = [p.name for p in ds.query_images]
        sub = np.arange(0, ds.n_map, NORDLAND_STEP)
        n_sub = sub.size
        keep_m = np.array([i for i in sub if names_m[i] not in dark], dtype=np.int64)
        subq = np.arange(0, ds.n_query, NORDLAND_STEP)
        keep_q = np.array([i for i in subq if names_q[i] not in dark], dtype=np.int64)
        listed = ds.ground_truth[np.ix_(keep_q, keep_m)]
        has = listed.any(axis=1)
        keep_q, listed = keep_q[has], listed[has]
        alt = _dilate_by_frames(listed, keep_m, NORDLAND_STEP)
        desc = (f"nordland-64x32 (traverses, reference = summer, query = winter): every "
                f"{NORDLAND_STEP}th frame of both traverses ({n_sub} each, to keep runtimes low), "
                f"minus the frames of dark_frames.txt (tunnels / night, mean intensity < 15 in "
                f"either season; dropped from map and queries because near-black images give "
                f"near-constant descriptors that every metric confuses, as papers usually do): "
                f"map = {keep_m.size} frames, queries = {keep_q.size}. Main: matches.csv "
                f"restricted to the kept frames (same file name = same place, strict); alt = "
                f"+-{NORDLAND_STEP} frames of the 10th-frame list = +-1 subsampled frame.")
        return Protocol(name, [ds.map_images[i] for i in keep_m],
                        [ds.query_images[i] for i in keep_q], keep_m, keep_q, listed.copy(), alt,
                        [keep_m[r] for r in listed], "strict (matches.csv)",
                        f"+-{NORDLAND_STEP} frames (+-1 subsampled)", desc,
                        {"n_dark_dropped_map": int(n_sub - keep_m.size)})
    raise ValueError(f"unknown dataset {name!r}; choose from {DATASETS}")


# ----------------------------------------------------------------------------- descriptors
def _resize(img: np.ndarray, size) -> np.ndarray:
    import cv2

    from fabplace.images import to_grey

    g = to_grey(img)
    if size is None or (g.shape[1], g.shape[0]) == tuple(size):
        return g
    return cv2.resize(g, tuple(int(s) for s in size), interpolation=cv2.INTER_AREA)


def _describe_chunk(args):
    """Worker: (paths, size, names) -> (arrays (n, D) per descriptor, ms per image per descriptor)."""
    paths, size, names = args
    from fabplace.descriptors import make_descriptor
    from fabplace.images import read_image

    descs = {n: make_descriptor(n, **DESCRIPTOR_PARAMS[n]) for n in names}
    out = {n: [] for n in names}
    ms = {n: [] for n in names}
    for p in paths:
        img = read_image(p)
        if size is not None:
            img = _resize(img, size)
        for n, d in descs.items():
            t0 = time.perf_counter()
            out[n].append(d.compute(img))
            ms[n].append((time.perf_counter() - t0) * 1e3)
    return {n: np.vstack(v) for n, v in out.items()}, {n: np.asarray(v) for n, v in ms.items()}


def _key(*parts) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _run_parallel(fn, items, jobs, desc):
    """[fn(item) for item in items], in ``jobs`` worker processes when jobs > 1."""
    if jobs > 1 and len(items) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            return list(progress_bar(ex.map(fn, items), desc=desc, total=len(items)))
    return [fn(it) for it in progress_bar(items, desc=desc, total=len(items))]


_DESC_KIND = "compact_exp_descriptors"


def image_descriptors(paths: Sequence[Path], cache_dir: Path, *, tag: str, size=None,
                      jobs: int = 2, names=DESCRIPTOR_NAMES):
    """Descriptors of a list of images, cached.

    Parameters
    ----------
    paths : sequence of Path
    cache_dir : Path
        ``<out>/cache``.
    tag : str
        Human-readable part of the cache file name (e.g. "lip6-outdoor_map").
    size : (width, height) or None
        Resize every image (grey, INTER_AREA) to this size first; None = native size.
    jobs : int
        Worker processes.

    Returns
    -------
    X : dict name -> ndarray (n, D)
    ms : dict name -> ndarray (n,)
        Computing time per image (ms), measured in the worker that computed it (including
        any contention with other jobs at the time).
    """
    names = tuple(names)
    cache_dir.mkdir(parents=True, exist_ok=True)
    _gitignore(cache_dir)
    key = _key([str(p) for p in paths], size, {n: DESCRIPTOR_PARAMS[n] for n in names})
    f = cache_dir / f"desc_{tag}_{'native' if size is None else 'x'.join(map(str, size))}_{key}.npz"
    if f.exists():
        try:
            arrays, header = load_npz(f, _DESC_KIND, max_version=1)
            if header["params"].get("n") == len(paths) and all(f"X_{n}" in arrays for n in names):
                return ({n: arrays[f"X_{n}"] for n in names}, {n: arrays[f"ms_{n}"] for n in names})
        except (FormatError, KeyError):
            logger.warning("cache %s unreadable; recomputing", f)
    t0 = time.perf_counter()
    items = [(list(paths[i:i + 16]), size, names) for i in range(0, len(paths), 16)]
    res = _run_parallel(_describe_chunk, items, jobs, f"descriptors {tag}")
    X = {n: np.vstack([r[0][n] for r in res]) for n in names}
    ms = {n: np.concatenate([r[1][n] for r in res]) for n in names}
    arrays = {**{f"X_{n}": X[n] for n in names}, **{f"ms_{n}": ms[n] for n in names}}
    save_npz(f, _DESC_KIND, arrays, format_version=1,
             params={"n": len(paths), "size": size, "descriptor_params":
                     {n: DESCRIPTOR_PARAMS[n] for n in names}, "first": str(paths[0]),
                     "wall_s": time.perf_counter() - t0})
    print(f"  {tag}: {len(paths)} images, descriptors in {time.perf_counter() - t0:.1f} s "
          f"({', '.join(f'{n} {ms[n].mean():.1f} ms' for n in names)} per image)", flush=True)
    return X, ms


def protocol_descriptors(proto: Protocol, cache_dir: Path, *, size=None, jobs: int = 2):
    """(map, query) descriptors of a protocol: dict name -> (X_map (N, D), X_query (n_q, D)),
    and the mean ms per image per descriptor (map + query)."""
    Xm, msm = image_descriptors(proto.map_paths, cache_dir, tag=f"{proto.short}_map", size=size, jobs=jobs)
    Xq, msq = image_descriptors(proto.query_paths, cache_dir, tag=f"{proto.short}_query", size=size, jobs=jobs)
    return ({n: (Xm[n], Xq[n]) for n in Xm},
            {n: float(np.concatenate([msm[n], msq[n]]).mean()) for n in Xm})


def _encode_chunk(args):
    paths, bundle = args
    from fabplace.training import load_models

    enc = load_models(name=bundle).encoder
    rows, _ = enc.encode_many(list(paths))
    return rows


def bow_observations(paths: Sequence[Path], cache_dir: Path, *, tag: str, bundle: str = "bow",
                     jobs: int = 2) -> np.ndarray:
    """Binary observations of the shipped bundle (SIFT words), cached. Shape (n, V), uint8."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    _gitignore(cache_dir)
    key = _key([str(p) for p in paths], bundle)
    f = cache_dir / f"obs_{bundle}_{tag}_{key}.npz"
    if f.exists():
        try:
            arrays, header = load_npz(f, "compact_exp_observations", max_version=1, required=("Z",))
            if arrays["Z"].shape[0] == len(paths):
                return arrays["Z"]
        except FormatError:
            logger.warning("cache %s unreadable; recomputing", f)
    t0 = time.perf_counter()
    items = [(list(paths[i:i + 16]), bundle) for i in range(0, len(paths), 16)]
    res = _run_parallel(_encode_chunk, items, jobs, f"encoding {tag}")
    Z = np.vstack(res).astype(np.uint8)
    save_npz(f, "compact_exp_observations", {"Z": Z}, format_version=1,
             params={"n": len(paths), "bundle": bundle, "wall_s": time.perf_counter() - t0})
    print(f"  {tag}: encoded {len(paths)} images with '{bundle}' in {time.perf_counter() - t0:.1f} s",
          flush=True)
    return Z


def _gitignore(cache_dir: Path) -> None:
    g = cache_dir / ".gitignore"
    if not g.exists():
        g.write_text("# regenerated by scripts/compact_*.py\n*\n")


# ----------------------------------------------------------------------------- clustering
def cached_compact_map(X, n_clusters, *, method, metric, cache_dir: Path, tag: str,
                       positions=None, **params):
    """build_compact_map with its labels cached (and the clustering time).

    Returns
    -------
    CompactMap, seconds (the time of the clustering when it was computed)
    """
    from fabplace.compact import CompactMap, build_compact_map

    cache_dir = Path(cache_dir) / "labels"
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = _key(tag, method, metric, int(n_clusters), SEED, params,
               hashlib.sha1(np.ascontiguousarray(X).tobytes()).hexdigest())
    f = cache_dir / f"{tag}_{method}_{metric}_{n_clusters}_{key}.npz"
    if f.exists():
        try:
            arrays, header = load_npz(f, "compact_exp_labels", max_version=1, required=("labels",))
            cm = CompactMap(X, arrays["labels"], positions=positions, metric=metric, method=method)
            return cm, float(header["params"]["seconds"])
        except (FormatError, KeyError, ValueError):
            logger.warning("cache %s unreadable; recomputing", f)
    t0 = time.perf_counter()
    cm = build_compact_map(X, int(n_clusters), method=method, metric=metric, positions=positions,
                           random_state=SEED, **params)
    sec = time.perf_counter() - t0
    # labels of a "downsample" map are -1 for non-kept images: store them as they are
    lab = np.where(cm.labels >= 0, cm.label_values[np.clip(cm.labels, 0, None)], -1)
    save_npz(f, "compact_exp_labels", {"labels": lab.astype(np.int64)}, format_version=1,
             params={"seconds": sec, "method": method, "metric": metric, "n_clusters": int(n_clusters)})
    return cm, sec


# ----------------------------------------------------------------------------- evaluation
def accuracy(chosen, gt) -> float:
    """Fraction of queries (all have a true match here) whose chosen map index is true."""
    chosen = np.asarray(chosen)
    ok = gt[np.arange(gt.shape[0]), chosen]
    has = gt.any(axis=1)
    return float(ok[has].mean()) if has.any() else float("nan")


def cluster_hit(result, cm, gt) -> float:
    """Fraction of queries whose searched cluster(s) contain a true match (main gt)."""
    if result.clusters.shape[1] == 0:
        return float("nan")
    lab = cm.labels
    hit = np.zeros(gt.shape[0], dtype=bool)
    for i in range(gt.shape[0]):
        t = lab[gt[i]]
        hit[i] = np.isin(result.clusters[i], t[t >= 0]).any()
    return float(hit.mean())


def frame_error(chosen_frames, proto: Protocol) -> np.ndarray:
    """|estimated frame - nearest listed true match frame| per query (frames, position proxy)."""
    est = np.asarray(chosen_frames, dtype=float)
    return np.array([np.min(np.abs(t - e)) if t.size else np.nan
                     for e, t in zip(est, proto.true_frames)])


def latency_us(fn: Callable, Q: np.ndarray, n_max: int = 150, repeats: int = 1) -> float:
    """Median wall time (microseconds) of ``fn(Q[i:i+1])`` over up to n_max queries."""
    idx = np.linspace(0, Q.shape[0] - 1, min(n_max, Q.shape[0])).astype(int)
    fn(Q[idx[:1]])  # warm-up
    times = []
    for i in idx:
        q = Q[i:i + 1]
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(q)
            best = min(best, time.perf_counter() - t0)
        times.append(best)
    return float(np.median(times) * 1e6)


# ----------------------------------------------------------------------------- output
def common_args(description: str, argv=None, extra: Callable | None = None):
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default="scripts/results/compact", help="output folder")
    ap.add_argument("--quick", action="store_true", help="small grid, for a smoke test")
    ap.add_argument("--data", default=str(DATA_ROOT), help="folder holding the datasets")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes for descriptors")
    if extra is not None:
        extra(ap)
    args = ap.parse_args(argv)
    args.out = Path(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    args.cache = args.out / "cache"
    args.data = Path(args.data)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return args


def header(title: str, protocols: Sequence[Protocol], notes: Sequence[str] = (), *, quick=False) -> str:
    lines = [f"# {title}", ""]
    if quick:
        lines += ["**QUICK RUN (--quick): reduced grid, not the reported results.**", ""]
    lines += ["Generated by `python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]) + "`"
              f" on {time.strftime('%Y-%m-%d %H:%M')}.", ""]
    lines += ["## Protocol", ""]
    for p in protocols:
        lines.append(f"- {p.description}")
    lines += ["", "Descriptors: " + "; ".join(
        f"`make_descriptor({n!r}{''.join(f', {k}={v!r}' for k, v in DESCRIPTOR_PARAMS[n].items())})`"
        for n in DESCRIPTOR_NAMES)
        + " (HOG applies the homomorphic filter, its default; FS and gist do not). Images are the "
        "datasets' own (not panoramas): the panoramic HOG/FS treat the columns as circular, "
        "which is only an approximation here.", ""]
    lines += [f"- {n}" for n in notes]
    lines += ["", SEED_NOTE, "", POSITIONS_CAVEAT, ""]
    return "\n".join(lines)


def write_outputs(out: Path, name: str, rows: list[dict], md_text: str, columns=None) -> None:
    write_csv(out / f"{name}.csv", rows, columns)
    (out / f"{name}.md").write_text(md_text)
    print(f"wrote {out / (name + '.md')}, {name}.csv", flush=True)


def table(rows, columns, floatfmt=".3f") -> str:
    return markdown_table([{c: r.get(c) for c in columns} for r in rows], columns, floatfmt=floatfmt)


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as _plt

    return _plt


class Stopwatch:
    """Total wall time of a script, printed at the end."""

    def __init__(self, name):
        self.name, self.t0 = name, time.perf_counter()

    def done(self):
        s = time.perf_counter() - self.t0
        print(f"{self.name}: total {s:.1f} s", flush=True)
        return s


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
