"""Shared parts of the compact-map experiments (fabplace issue 5, paper A): the experiment side.

Used by ``scripts/compact_exp*.py``; not part of the library. The machinery is in the package:

- the dataset protocols are :func:`fabplace.evaluation.compact_eval.load_split` with the
  named options :data:`~fabplace.evaluation.compact_eval.SPLIT_PRESETS` (which frames form
  the map, which are the queries, the main and alternative ground truths, and the frame
  index used as a 1-D position proxy: none of our datasets has metric positions);
- the cached, parallel descriptor / observation / clustering stages are
  :mod:`fabplace.evaluation.cached_stages` (cache as ``.npz`` under ``<out>/cache/``, never in
  the data folder);
- the metrics are :mod:`fabplace.evaluation.metrics` (``top1_accuracy``,
  ``cluster_hit_rate``, ``frame_error``).

This module keeps what is the experiments' own: their choices (datasets, descriptors and
their parameters, grids, seed), the Markdown labels and descriptions of the protocols, the
common command line, a latency helper and the Markdown / CSV writers.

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
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Sequence  # noqa: E402

import numpy as np  # noqa: E402

from fabplace.datasets import load_dataset  # noqa: E402
from fabplace.evaluation import cached_stages  # noqa: E402
from fabplace.evaluation.compact_eval import SPLIT_PRESETS, LocalizationSplit, load_split  # noqa: E402
from fabplace.evaluation.report import markdown_table, write_csv  # noqa: E402
from fabplace.presets import PRESET_DESCRIPTOR_PARAMS  # noqa: E402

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
class Protocol(LocalizationSplit):
    """A dataset's split (``SPLIT_PRESETS``) with the experiments' Markdown labels.

    ``protocol`` holds the paragraph the experiment headers print; ``ground_truth`` is the
    main ground truth, ``alt_ground_truth`` the alternative one, ``strict_ground_truth`` the
    listed (exact) matches the error in frames is measured to.
    """

    gt_label: str = ""
    gt_alt_label: str = ""

    @property
    def short(self) -> str:
        return SHORT.get(self.name, self.name)


def _description(split: LocalizationSplit, ds) -> tuple[str, str, str]:
    """(paragraph, main label, alternative label) of a shared dataset's protocol."""
    if split.name == "lip6-outdoor":
        n, tol, gt = split.n_map, split.tolerance, ds.ground_truth
        later_only = int((gt[n:].any(1) & ~gt[n:, :n].any(1)).sum())
        return (f"lip6-outdoor (sequence): map = frames 0..{n - 1} (first traverse), queries = "
                f"the {split.n_query} frames >= {n} with a listed match in the map (of "
                f"{ds.n_query - n}; {later_only} "
                f"others match only frames >= {n}). Main: correct if the chosen map frame is within "
                f"+-{tol} frames of a listed match (dataset.json match_tolerance_frames); alt = strict (+-0).",
                f"+-{tol} frames", "strict +-0")
    if split.name == "corridor":
        return (f"corridor (traverses): map = the {split.n_map} reference frames, queries = the "
                f"{split.n_query} query frames. Main: matches.csv (query k matches reference k-2..k+2, the "
                "VPR-Bench tolerance, already expanded); alt = strict k <-> k.",
                "matches.csv (+-2)", "strict k<->k")
    step = SPLIT_PRESETS["nordland-64x32"]["step"]
    return (f"nordland-64x32 (traverses, reference = summer, query = winter): every "
            f"{step}th frame of both traverses ({len(range(0, ds.n_map, step))} each, to keep runtimes "
            f"low), minus the frames of dark_frames.txt (tunnels / night, mean intensity < 15 in "
            f"either season; dropped from map and queries because near-black images give "
            f"near-constant descriptors that every metric confuses, as papers usually do): "
            f"map = {split.n_map} frames, queries = {split.n_query}. Main: matches.csv "
            f"restricted to the kept frames (same file name = same place, strict); alt = "
            f"+-{step} frames of the 10th-frame list = +-1 subsampled frame.",
            "strict (matches.csv)", f"+-{step} frames (+-1 subsampled)")


def load_protocol(name: str, data_root: Path = DATA_ROOT) -> Protocol:
    """The protocol of one dataset: its ``SPLIT_PRESETS`` split, with the experiments' text."""
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; choose from {DATASETS}")
    root = Path(data_root) / name
    if not root.exists():
        raise SystemExit(f"dataset folder {root} not found; pass --data <folder holding {name}/>")
    ds = load_dataset(root)
    split = load_split(ds, name)
    text, label, alt_label = _description(split, ds)
    fields = {f: getattr(split, f) for f in LocalizationSplit.__dataclass_fields__}
    return Protocol(**{**fields, "protocol": text}, gt_label=label, gt_alt_label=alt_label)


# ----------------------------------------------------------------------------- cached stages
def protocol_descriptors(proto: Protocol, cache_dir: Path, *, size=None, jobs: int = 2):
    """(map, query) descriptors of a protocol: dict name -> (X_map (N, D), X_query (n_q, D)),
    and the mean ms per image per descriptor (map + query); see ``cached_stages``."""
    return cached_stages.split_descriptors(
        proto, cache_dir, descriptors={n: DESCRIPTOR_PARAMS[n] for n in DESCRIPTOR_NAMES},
        tag=proto.short, size=size, jobs=jobs)


#: Cached clusterings, seeded with the experiments' seed.
cached_compact_map = partial(cached_stages.cached_compact_map, random_state=SEED)


# ----------------------------------------------------------------------------- evaluation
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
    # the cached stages report what they computed (images, seconds) at INFO
    logging.getLogger(cached_stages.__name__).setLevel(logging.INFO)
    return args


def header(title: str, protocols: Sequence[Protocol], notes: Sequence[str] = (), *, quick=False) -> str:
    lines = [f"# {title}", ""]
    if quick:
        lines += ["**QUICK RUN (--quick): reduced grid, not the reported results.**", ""]
    lines += ["Generated by `python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]) + "`"
              f" on {time.strftime('%Y-%m-%d %H:%M')}.", ""]
    lines += ["## Protocol", ""]
    for p in protocols:
        lines.append(f"- {p.protocol}")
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


def save_plot(fig, path: Path) -> None:
    """Lay out, write (PNG, 110 dpi) and close one experiment figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt().close(fig)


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
