"""Online loop closure on a large FabMap2 map: the pruned exact top-k against exhaustive scoring.

``LoopClosureDetector(FabMap2(...), window=0, pruned_search=True|False)`` per frame, 1 thread,
V = 1000 Zipf words (the maps of ``bench_fabmap2.py``: a place observes ~3 % of the words,
mean-field new place), seeded with N places by ``add_places`` (the same observations in both
maps), then ``--queries`` frames are processed: half revisits (each word of a seeded place
kept with probability 0.6, plus 0.3 % false positives), half new places; each frame is added
to the map after it is scored, as online. The two detectors process the same frame one after
the other (interleaved), so load on the shared machine hits both; per size the medians,
their ratio, and whether every decision (best place, acceptance) agreed.

    FABPLACE_NUM_THREADS=1 python benchmarks/bench_detector_scale.py [--places 10000 100000 1000000]
        [--queries 40] [--json benchmarks/results/detector_scale.json]
"""
import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("FABPLACE_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fabmap2 import places, popularity, synthetic_tree  # noqa: E402

from fabplace import FabMap2, LoopClosureDetector  # noqa: E402
from fabplace.io import atomic_write_text  # noqa: E402

V = 1000


def detector(tree, pruned):
    return LoopClosureDetector(FabMap2(tree, p_obs_given_absent=0.005, new_place="mean_field"),
                               window=0, pruned_search=pruned)


def one_size(n, n_queries, rng, tree, p):
    Z = places(n, p, rng)
    t0 = time.perf_counter()
    dets = [detector(tree, False), detector(tree, True)]
    for d in dets:
        d.add_places(Z)
    build = (time.perf_counter() - t0) / 2
    src = rng.integers(0, n, n_queries // 2)
    revisits = (Z[src] & (rng.random((src.size, V)) < 0.6)) | (rng.random((src.size, V)) < 0.003)
    Q = np.vstack([revisits.astype(np.uint8), places(n_queries - src.size, p, rng)])
    Q = Q[rng.permutation(len(Q))]
    del Z
    for d in dets:  # warm-up (JIT, bitmaps of the common lists)
        d.process(Q[0])
    times = ([], [])
    agree = True
    n_accepted = 0
    for z in Q[1:]:
        out = []
        for k, d in enumerate(dets):
            t0 = time.perf_counter()
            out.append(d.process(z))
            times[k].append(time.perf_counter() - t0)
        a, b = out
        agree &= (a.best_place, a.accepted) == (b.best_place, b.accepted)
        n_accepted += a.accepted
    ex, pr = (1e3 * statistics.median(t) for t in times)
    return {"n_places": n, "build_s_per_map": build, "exhaustive_ms": ex, "pruned_ms": pr,
            "pruned_over_exhaustive": pr / ex, "decisions_agree": bool(agree),
            "accepted": int(n_accepted), "frames_timed": len(Q) - 1}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=str(Path(__file__).resolve().parent / "results" / "detector_scale.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    p = popularity(V)
    tree = synthetic_tree(V, p, rng)
    rows = []
    for n in args.places:
        rows.append(one_size(n, args.queries, rng, tree, p))
        print(json.dumps(rows[-1]))
    out = {"meta": {"python": platform.python_version(), "threads": os.environ.get("FABPLACE_NUM_THREADS"),
                    "load_average": list(os.getloadavg()), "V": V, "queries": args.queries,
                    "command": "python benchmarks/bench_detector_scale.py " + " ".join(sys.argv[1:])},
           "sizes": rows}
    if len(rows) > 1:
        out["pruned_largest_over_smallest"] = rows[-1]["pruned_ms"] / rows[0]["pruned_ms"]
        out["exhaustive_largest_over_smallest"] = rows[-1]["exhaustive_ms"] / rows[0]["exhaustive_ms"]
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.json, json.dumps(out, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
