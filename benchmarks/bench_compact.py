"""Compact (hierarchical) maps against flat nearest neighbour on synthetic clustered descriptors.

For each map size N (default 1k, 10k, 100k): N map descriptors in D = 64 dimensions drawn
around N / 100 random centres (within-centre spread 0.35 per dimension), and ``--queries``
queries, each a random map image plus noise of 0.8 per dimension (flat nearest neighbour then
finds the source image for about 78 % of them at 10k); a query is correct when its answer is
the image it was drawn from. The compact map has n_c = round(sqrt(N)) clusters
(:func:`fabplace.hierarchical.default_n_clusters`) from MiniBatchKMeans (spectral clustering
needs an N x N neighbour search, too slow at 100k), built with ``CompactMap.from_labels``.

Measured in the same run, all queries as one batch, the methods interleaved and each time the
median of ``--repeats`` runs, one thread:

- ``flat``: :func:`~fabplace.hierarchical.brute_force_localize` (the baseline of every ratio);
- ``top1``, ``top3``: :class:`~fabplace.hierarchical.HierarchicalLocalizer` with a fixed number
  of clusters, its batched fine step (one distance call per searched cluster);
- ``top3_per_query``: the same clusters as ``top3``, fine step one call per query
  (:func:`~fabplace.hierarchical.fine_step_per_query`, coarse step included): what batching saves;
- ``auto``: the adaptive gap rule (``top_k="auto"``, ``--miss-rate``), its ratio per query
  from :func:`~fabplace.hierarchical.calibrate_gap_rule` (calibrated on the map's images as
  they are and displaced by noise, binned by the distance to the nearest representative).

For each: accuracy, accuracy / flat accuracy, recall of flat's answer, mean clusters searched,
ms per query and time / flat time. The machine's load average goes into ``meta``.

    python benchmarks/bench_compact.py [--sizes 1000 10000 100000] [--queries 200] [--repeats 3]
        [--miss-rate 0.1] [--json benchmarks/results/compact.json]
"""
import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("FABPLACE_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from fabplace.compact import CompactMap  # noqa: E402
from fabplace.descriptors.distances import pairwise_distances  # noqa: E402
from fabplace.hierarchical import (  # noqa: E402
    HierarchicalLocalizer,
    brute_force_localize,
    default_n_clusters,
    fine_step_per_query,
)

D = 64
SPREAD = 0.35
QUERY_NOISE = 0.8
PER_CENTRE = 100


def synthetic(n, n_queries, rng):
    """Map descriptors around n / PER_CENTRE centres; queries = noisy map images (and their source)."""
    centres = rng.normal(size=(max(2, n // PER_CENTRE), D))
    X = centres[rng.integers(0, len(centres), n)] + rng.normal(0.0, SPREAD, (n, D))
    src = rng.choice(n, size=n_queries, replace=False)
    Q = X[src] + rng.normal(0.0, QUERY_NOISE, (n_queries, D))
    return X, Q, src


def kmeans_map(X, seed):
    from sklearn.cluster import MiniBatchKMeans

    n_c = default_n_clusters(X.shape[0])
    km = MiniBatchKMeans(n_clusters=n_c, random_state=seed, n_init=1, batch_size=4096,
                         max_iter=50).fit(X)
    return CompactMap.from_labels(X, km.labels_)


def per_query_top(loc, Q, k):
    cm = loc.compact_map
    D_rep = pairwise_distances(Q, cm.representatives, cm.metric)
    order = np.argsort(D_rep, axis=1, kind="stable")[:, :k]
    return fine_step_per_query(cm, Q, list(order))


def one_size(n, n_queries, repeats, miss_rate, seed):
    rng = np.random.default_rng(seed)
    X, Q, src = synthetic(n, n_queries, rng)
    t0 = time.perf_counter()
    cm = kmeans_map(X, seed)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    auto = HierarchicalLocalizer(cm, top_k="auto", miss_rate=miss_rate, random_state=seed)
    calib_s = time.perf_counter() - t0
    top1, top3 = HierarchicalLocalizer(cm, top_k=1), HierarchicalLocalizer(cm, top_k=3)
    methods = {
        "flat": lambda: brute_force_localize(Q, X),
        "top1": lambda: top1.localize(Q),
        "top3": lambda: top3.localize(Q),
        "top3_per_query": lambda: per_query_top(top3, Q, 3),
        "auto": lambda: auto.localize(Q),
    }
    times = {k: [] for k in methods}
    results = {}
    for r in range(repeats):
        for name, fn in methods.items():
            t = time.perf_counter()
            out = fn()
            times[name].append(time.perf_counter() - t)
            if r == 0:
                results[name] = out
    flat = results["flat"]
    flat_acc = float(np.mean(flat.map_index == src))
    flat_s = statistics.median(times["flat"])
    row = {"n_map": n, "n_queries": n_queries, "n_clusters": cm.n_clusters, "dim": D,
           "kmeans_seconds": build_s, "auto_calibration_seconds": calib_s,
           "gap_ratio": auto.gap_ratio, "gap_rule_ratios": [float(r) for r in auto.gap_rule.ratios],
           "miss_rate": miss_rate, "flat_accuracy": flat_acc,
           "flat_ms_per_query": 1e3 * flat_s / n_queries, "methods": {}}
    for name in methods:
        res = results[name]
        s = statistics.median(times[name])
        acc = float(np.mean(res.map_index == src))
        row["methods"][name] = {
            "accuracy": acc,
            "accuracy_ratio": acc / flat_acc if flat_acc else float("nan"),
            "flat_answer_recall": float(np.mean(res.map_index == flat.map_index)),
            "clusters_searched_mean": float((res.clusters >= 0).sum(axis=1).mean()) if res.clusters.shape[1] else 0.0,
            "distance_evaluations_per_query": float(res.n_distance_evaluations.mean()),
            "ms_per_query": 1e3 * s / n_queries,
            "time_ratio": s / flat_s,
        }
    # the batched and the per-query fine step give the same answers
    row["top3_batched_equals_per_query"] = bool(
        np.array_equal(results["top3"].map_index, results["top3_per_query"].map_index))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--miss-rate", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "compact.json"))
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    for n in a.sizes:
        row = one_size(n, min(a.queries, n), a.repeats, a.miss_rate, a.seed)
        rows.append(row)
        print(f"N = {n}: n_c = {row['n_clusters']}, flat accuracy {row['flat_accuracy']:.3f}, "
              f"{row['flat_ms_per_query']:.3f} ms/query")
        for name, m in row["methods"].items():
            print(f"  {name:15s} accuracy {m['accuracy']:.3f} (x{m['accuracy_ratio']:.3f})  "
                  f"clusters {m['clusters_searched_mean']:6.2f}  {m['ms_per_query']:8.3f} ms/query "
                  f"(x{m['time_ratio']:.3f})")
    meta = {"load_average": os.getloadavg(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "threads": os.environ.get("FABPLACE_NUM_THREADS"), "repeats": a.repeats,
            "seconds": time.perf_counter() - t0,
            "timing": "all queries as one batch, methods interleaved, median of repeats",
            "command": "python benchmarks/bench_compact.py " + " ".join(argv or [])}
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"meta": meta, "sizes": rows}, indent=2))
    os.replace(tmp, out)
    print(f"wrote {out} ({meta['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
