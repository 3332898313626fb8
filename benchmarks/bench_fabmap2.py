"""FAB-MAP 2.0 (inverted index) query time and memory against exact FAB-MAP 1.0.

Synthetic places with realistic word statistics: word popularity follows a Zipf-like law
(p_q proportional to 1 / (rank + 10)), scaled so a place observes ~3% of the V words; queries
are revisits (a place's words, each kept with prob. 0.6, plus 0.3% false positives).
Prints a table (median over queries) and optionally writes JSON:

    python benchmarks/bench_fabmap2.py [--json out.json] [--queries 50] [--million] [--quick]
    python benchmarks/bench_fabmap2.py --places 10000 1000000 --json OUT   # V = 1000 only

Timed per query (one thread for FabMap, which would otherwise use prange):
- ``fabmap2_topk``: ``FabMap2.search_pruned(z, 10)``: the exact top 10 with MaxScore pruning
  over windows of place ids, and normaliser bounds (ALGORITHMS.md section 19),
- ``fabmap2_exhaustive``: ``FabMap2.search(z, 10)``: top 10 + exact normaliser from every
  posting of the query's words (the baseline). The two are timed interleaved, query by
  query (``--repeats`` rounds), so that a loaded machine slows both alike;
  ``topk_over_exhaustive`` is the ratio of their medians. The load average is recorded.
- ``fabmap2_dense``: ``FabMap2.compare(z)`` (dense (1 + n_places) output, O(n_places)),
- ``fabmap1``: ``FabMap.compare(z)`` with the exact numba kernel (up to 10k places).
"""
import argparse
import functools
import json
import os
import platform
import statistics
import time

import numba
import numpy as np

from fabplace.chow_liu import ChowLiuTree
from fabplace.fabmap import FabMap
from fabplace.fabmap2 import FabMap2
from fabplace.io import atomic_write_text

DENSITY = 0.03


def popularity(V):
    w = 1.0 / (np.arange(V) + 10.0)
    return np.minimum(w * DENSITY * V / w.sum(), 0.9)


def synthetic_tree(V, p, rng):
    parent = np.full(V, -1, dtype=np.int64)
    parent[1:] = rng.integers(0, np.arange(1, V))  # random tree, parents before children
    c1 = np.clip(p + rng.uniform(0.0, 0.3, V), 0.01, 0.99)
    c0 = np.clip(p * rng.uniform(0.3, 1.0, V), 0.01, 0.99)
    c1[0] = c0[0] = p[0]
    return ChowLiuTree.from_arrays(parent, p, c1, c0)


def places(n, p, rng):
    return (rng.random((n, p.size)) < p).astype(np.uint8)


def real_word_statistics():
    """How many postings a FAB-MAP 2.0 query would visit with real BoW statistics.

    Uses the training observations shipped with the words-only bundle (lip6 frames, 1500
    SIFT words): the cost per query is sum over the query's words of their document frequency,
    times n_places. Also what a stop-word cut (drop words seen in more than max_df of the
    images) would leave.
    """
    from fabplace.training import load_models

    try:
        models = load_models(name="bow")
    except Exception:  # noqa: BLE001 - the figure is optional
        return None
    X = models.training_observations.astype(np.float64)
    df = X.mean(axis=0)
    cuts = []
    for cut in (0.2, 0.1, 0.05):
        keep = df <= cut
        cuts.append({"max_df": cut,
                     "postings_per_query_over_n": float(np.median(X[:, keep] @ df[keep])),
                     "words_kept_per_image": float(X[:, keep].sum(1).mean())})
    return {"n_words": int(X.shape[1]), "n_images": int(X.shape[0]),
            "words_per_image": float(X.sum(1).mean()),
            "postings_per_query_over_n": float(np.median(X @ df)), "cuts": cuts}


def median_ms(fn, Q):
    fn(Q[0])  # warm-up (JIT)
    out = []
    for z in Q:
        t0 = time.perf_counter()
        fn(z)
        out.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(out)


def paired_median_ms(fns, Q, repeats):
    """Median ms per query of each function, timed interleaved (query by query, round after
    round) so that the machine's load weighs on all of them alike."""
    for fn in fns:
        fn(Q[0])  # warm-up (JIT)
    out = [[] for _ in fns]
    for _ in range(repeats):
        for z in Q:
            for times, fn in zip(out, fns):
                t0 = time.perf_counter()
                fn(z)
                times.append(time.perf_counter() - t0)
    return [1e3 * statistics.median(t) for t in out]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--queries", type=int, default=50)
    ap.add_argument("--million", action="store_true", help="also 1M places (V=1000 and 10000)")
    ap.add_argument("--quick", action="store_true", help="1k and 10k places only")
    ap.add_argument("--places", type=int, nargs="+", metavar="N",
                    help="these map sizes, V = 1000 only (pruned against exhaustive top-k)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="rounds over the queries for the pruned and exhaustive timings")
    args = ap.parse_args()
    if args.repeats < 1 or args.queries < 1:
        raise SystemExit("fabplace: --repeats and --queries need values >= 1")
    load_before = os.getloadavg()
    numba.set_num_threads(1)
    sizes = [1000, 10000] if args.quick else [1000, 10000, 100000]
    if args.million:
        sizes.append(1000000)
    if args.places:
        if any(n < 1 for n in args.places):
            raise SystemExit("fabplace: --places needs sizes >= 1")
        sizes = sorted(set(args.places))
    rows = []
    for V in ((1000,) if args.places else (1000, 10000)):
        rng = np.random.default_rng(V)
        p = popularity(V)
        tree = synthetic_tree(V, p, rng)
        f2 = FabMap2(tree, p_obs_given_absent=0.005, new_place="mean_field")
        f1 = FabMap(tree, p_obs_given_absent=0.005, new_place="mean_field")
        for n in sizes:
            t0 = time.perf_counter()
            while f2.n_places < n:
                P = places(min(5000, n - f2.n_places), p, rng)
                f2.add(P)
                if n <= 10000 and not args.places:
                    f1.add(P)
            build = time.perf_counter() - t0
            src = [int(i) for i in rng.integers(0, n, args.queries)]
            Q = np.zeros((args.queries, V), dtype=np.uint8)
            for k, i in enumerate(src):
                Q[k, f2.place_words(i)] = rng.random(f2.place_words(i).size) < 0.6
            Q |= (rng.random(Q.shape) < 0.003).astype(np.uint8)
            visited = [f2.query_stats(z)["postings_visited"] for z in Q]
            hits = sum(int(f2.top_k(z, 1)[0][0] == i) for z, i in zip(Q, src))
            pruned = [f2.search_pruned(z, 10) for z in Q]
            same = all(np.array_equal(r.places, f2.search(z, 10)[0]) for r, z in zip(pruned, Q))
            topk_ms, exhaustive_ms = paired_median_ms(
                [functools.partial(f2.search_pruned, k=10), functools.partial(f2.search, k=10)],
                Q, args.repeats)
            row = {
                "V": V, "n_places": n, "build_s": build,
                "positive_words_per_query": float(Q.sum(1).mean()),
                "postings_visited_per_query": float(np.mean(visited)),
                "postings_bytes_per_place": f2.postings_nbytes / n,
                "postings_used_bytes_per_place": 4 * f2.postings_nnz / n,
                "top1_is_source_place": hits / len(src),
                "fabmap2_topk_ms": topk_ms,
                "fabmap2_exhaustive_ms": exhaustive_ms,
                "topk_over_exhaustive": topk_ms / exhaustive_ms,
                "pruned_equals_exhaustive": bool(same),
                "pruned_places_scored": float(np.median([r.stats["places_scored"] for r in pruned])),
                "pruned_postings_visited": float(np.median([r.stats["postings_visited"]
                                                            for r in pruned])),
                "pruned_windows": float(np.median([r.stats["windows"] for r in pruned])),
                "fabmap2_dense_ms": median_ms(f2.compare, Q),
                "fabmap1_ms": median_ms(f1.compare, Q) if f1.n_places == n else None,
                "fabmap1_bytes_per_place": 8 * V if f1.n_places == n else None,
            }
            rows.append(row)
            f1r = f"{row['fabmap1_ms']:9.3f}" if row["fabmap1_ms"] is not None else "        -"
            print(f"V={V:6d} n={n:8d}  fabmap2 pruned top-k {row['fabmap2_topk_ms']:8.3f} ms  "
                  f"exhaustive {row['fabmap2_exhaustive_ms']:8.3f} ms  "
                  f"dense {row['fabmap2_dense_ms']:8.3f} ms  fabmap1 {f1r} ms  "
                  f"visited {row['postings_visited_per_query']:10.0f}  "
                  f"postings {row['postings_bytes_per_place']:6.1f} B/place  "
                  f"top1 {row['top1_is_source_place']:.2f}", flush=True)
        del f1, f2
    by_n = {r["n_places"]: r["fabmap2_topk_ms"] for r in rows if r["V"] == 1000}
    scaling = {f"{b}_over_{a}": by_n[b] / by_n[a] for a in by_n for b in by_n if b > a}
    if scaling:
        print("pruned top-k time ratios (V=1000): "
              + ", ".join(f"{k} = {v:.1f}" for k, v in scaling.items()))
    real = real_word_statistics() if not args.places else None
    if real:
        print(f"real words (shipped bow bundle, {real['n_words']} words, {real['n_images']} images): "
              f"{real['words_per_image']:.0f} words/image, median postings visited per query = "
              f"{real['postings_per_query_over_n']:.1f} x n_places; with a document-frequency cut at "
              + ", ".join(f"{c['max_df']:.0%}: {c['postings_per_query_over_n']:.2f} x n "
                          f"({c['words_kept_per_image']:.0f} words/image kept)" for c in real["cuts"]))
    if args.json:
        meta = {"python": platform.python_version(), "machine": platform.machine(),
                "numba_threads": 1, "queries": args.queries, "repeats": args.repeats,
                "load_average_1_5_15min_before": list(load_before),
                "load_average_1_5_15min_after": list(os.getloadavg()),
                "cpus": os.cpu_count()}
        atomic_write_text(args.json, json.dumps({"meta": meta, "rows": rows,
                                                 "topk_scaling": scaling,
                                                 "real_word_statistics": real}, indent=1))


if __name__ == "__main__":
    main()
