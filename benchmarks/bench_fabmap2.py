"""FAB-MAP 2.0 (inverted index) query time and memory against exact FAB-MAP 1.0.

Synthetic places with realistic word statistics: word popularity follows a Zipf-like law
(p_q proportional to 1 / (rank + 10)), scaled so a place observes ~3% of the V words; queries
are revisits (a place's words, each kept with prob. 0.6, plus 0.3% false positives).
Prints a table (median over queries) and optionally writes JSON:

    python benchmarks/bench_fabmap2.py [--json out.json] [--queries 50] [--million] [--quick]
    python benchmarks/bench_fabmap2.py --places 10000 1000000 --json OUT   # V = 1000 only

Timed per query (one thread for FabMap, which would otherwise use prange):
- ``fabmap2_topk``: ``FabMap2.search_pruned(z, 10)``: the exact top 10 with MaxScore pruning
  over windows of place ids, membership bitmaps of the common lists, and normaliser bounds
  (ALGORITHMS.md section 19),
- ``fabmap2_exhaustive``: ``FabMap2.search(z, 10)``: top 10 + exact normaliser from every
  posting of the query's words (the baseline). Every size has a map of its own (fed the same
  batches), and the two are timed interleaved at the end (``--repeats`` rounds; in each
  round size after size, query by query, both functions in turn), so that a loaded machine
  slows all alike; ``topk_over_exhaustive`` is the ratio of their medians,
  ``topk_scaling_rounds`` the ratio across sizes round by round (median, min, max), of wall
  time and of the thread's CPU time (``time.thread_time``: wall time minus what the
  scheduler gives other processes, which hits a query of several ms, spanning time
  slices, far more than a short one). The load average is recorded.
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


def interleaved_rounds(cases, repeats):
    """Per-round median wall and CPU ms per query of each (size, function), timed interleaved:
    in each round, size after size, query by query, every function in turn, so that a loaded
    machine weighs on all of them alike (and a ratio across sizes is taken within a round).

    ``cases`` is a list of (functions, queries); returns ``out[case][fn]["wall"|"cpu"]``, a
    list of one median per round. CPU time is the thread's (``time.thread_time``): unlike wall
    time it excludes the time the scheduler gives to other processes, which on a loaded
    machine hits a query of several ms (it spans time slices) far more than a short one.
    """
    for fns, Q in cases:
        for fn in fns:
            fn(Q[0])  # warm-up (JIT)
    out = [[{"wall": [], "cpu": []} for _ in fns] for fns, _ in cases]
    for _ in range(repeats):
        for c, (fns, Q) in enumerate(cases):
            times = [([], []) for _ in fns]
            for z in Q:
                for f, fn in enumerate(fns):
                    c0 = time.thread_time()
                    t0 = time.perf_counter()
                    fn(z)
                    times[f][0].append(time.perf_counter() - t0)
                    times[f][1].append(time.thread_time() - c0)
            for f in range(len(fns)):
                out[c][f]["wall"].append(1e3 * statistics.median(times[f][0]))
                out[c][f]["cpu"].append(1e3 * statistics.median(times[f][1]))
    return out


def spread(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values),
            "per_round": list(values)}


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
    scaling, scaling_rounds = {}, {}
    for V in ((1000,) if args.places else (1000, 10000)):
        rng = np.random.default_rng(V)
        p = popularity(V)
        tree = synthetic_tree(V, p, rng)
        f2 = FabMap2(tree, p_obs_given_absent=0.005, new_place="mean_field")
        f1 = FabMap(tree, p_obs_given_absent=0.005, new_place="mean_field")
        # a map of its own for every size but the largest, fed the same batches, so that the
        # sizes can be timed interleaved at the end (same places and queries as growing one)
        own = {n: FabMap2(tree, p_obs_given_absent=0.005, new_place="mean_field")
               for n in sizes[:-1]}
        cases, size_rows = [], []
        for n in sizes:
            build = 0.0
            while f2.n_places < n:
                P = places(min(5000, n - f2.n_places), p, rng)
                t0 = time.perf_counter()
                f2.add(P)
                build += time.perf_counter() - t0
                for s_, fm in own.items():
                    if fm.n_places < s_:
                        fm.add(P)
                if n <= 10000 and not args.places:
                    f1.add(P)
            src = [int(i) for i in rng.integers(0, n, args.queries)]
            Q = np.zeros((args.queries, V), dtype=np.uint8)
            for k, i in enumerate(src):
                Q[k, f2.place_words(i)] = rng.random(f2.place_words(i).size) < 0.6
            Q |= (rng.random(Q.shape) < 0.003).astype(np.uint8)
            visited = [f2.query_stats(z)["postings_visited"] for z in Q]
            hits = sum(int(f2.top_k(z, 1)[0][0] == i) for z, i in zip(Q, src))
            pruned = [f2.search_pruned(z, 10) for z in Q]
            same = all(np.array_equal(r.places, f2.search(z, 10)[0])
                       and np.array_equal(r.scores, f2.search(z, 10)[1])
                       for r, z in zip(pruned, Q))
            # the accept decision at 0.98: how often the first normaliser bounds straddle it
            # (then a tighter bound is computed) and how often the exhaustive search decides
            decided = [f2.search_pruned(z, 10, threshold=0.98) for z in Q]
            fm_n = own.get(n, f2)
            cases.append(([functools.partial(fm_n.search_pruned, k=10),
                           functools.partial(fm_n.search, k=10)], Q))
            row = {
                "V": V, "n_places": n, "build_s": build,
                "positive_words_per_query": float(Q.sum(1).mean()),
                "postings_visited_per_query": float(np.mean(visited)),
                "postings_bytes_per_place": f2.postings_nbytes / n,
                "postings_used_bytes_per_place": 4 * f2.postings_nnz / n,
                "pruning_bytes_per_place": f2.pruning_nbytes / n,
                "top1_is_source_place": hits / len(src),
                "pruned_equals_exhaustive": bool(same),
                "pruned_places_scored": float(np.median([r.stats["places_scored"]
                                                         for r in pruned])),
                "pruned_postings_visited": float(np.median([r.stats["postings_visited"]
                                                            for r in pruned])),
                "pruned_bits_probed": float(np.median([r.stats["bits_probed"] for r in pruned])),
                "pruned_windows": float(np.median([r.stats["windows"] for r in pruned])),
                "pruned_log_normaliser_width": float(np.median(
                    [r.log_normaliser[1] - r.log_normaliser[0] for r in pruned])),
                "pruned_refined_rate_at_0.98": float(np.mean([r.stats["refined"]
                                                              for r in decided])),
                "pruned_fallback_rate_at_0.98": float(np.mean([r.fell_back for r in decided])),
                "pruned_decision_equals_exhaustive_at_0.98": bool(all(
                    r.accepted == bool(np.exp(f2.search(z, 10)[1][0] - f2.search(z, 10)[2])
                                       >= 0.98) for r, z in zip(decided, Q))),
                "fabmap2_dense_ms": median_ms(f2.compare, Q),
                "fabmap1_ms": median_ms(f1.compare, Q) if f1.n_places == n else None,
                "fabmap1_bytes_per_place": 8 * V if f1.n_places == n else None,
            }
            size_rows.append(row)
            print(f"V={V:6d} n={n:8d} built", flush=True)
        timed = interleaved_rounds(cases, args.repeats)
        for row, (topk, exhaustive) in zip(size_rows, timed):
            row.update({
                "fabmap2_topk_ms": statistics.median(topk["wall"]),
                "fabmap2_exhaustive_ms": statistics.median(exhaustive["wall"]),
                "fabmap2_topk_cpu_ms": statistics.median(topk["cpu"]),
                "fabmap2_exhaustive_cpu_ms": statistics.median(exhaustive["cpu"]),
                "fabmap2_topk_ms_rounds": topk["wall"],
                "fabmap2_topk_cpu_ms_rounds": topk["cpu"],
            })
            row["topk_over_exhaustive"] = row["fabmap2_topk_ms"] / row["fabmap2_exhaustive_ms"]
            rows.append(row)
            f1r = f"{row['fabmap1_ms']:9.3f}" if row["fabmap1_ms"] is not None else "        -"
            print(f"V={V:6d} n={row['n_places']:8d}  fabmap2 pruned top-k "
                  f"{row['fabmap2_topk_ms']:8.3f} ms (cpu {row['fabmap2_topk_cpu_ms']:8.3f})  "
                  f"exhaustive {row['fabmap2_exhaustive_ms']:8.3f} ms  "
                  f"dense {row['fabmap2_dense_ms']:8.3f} ms  fabmap1 {f1r} ms  "
                  f"visited {row['postings_visited_per_query']:10.0f}  "
                  f"postings {row['postings_bytes_per_place']:6.1f} B/place  "
                  f"top1 {row['top1_is_source_place']:.2f}", flush=True)
        if V == 1000:  # ratios across sizes, round by round (each round interleaved)
            for a_, (ta, _) in zip(sizes, timed):
                for b_, (tb, _) in zip(sizes, timed):
                    if b_ > a_:
                        key = f"{b_}_over_{a_}"
                        scaling[key] = statistics.median(tb["wall"]) / statistics.median(ta["wall"])
                        scaling_rounds[key] = {
                            kind: spread([y / x for x, y in zip(ta[kind], tb[kind])])
                            for kind in ("wall", "cpu")}
        del f1, f2, own, cases
    if scaling:
        print("pruned top-k time ratios (V=1000), median [min, max] over the rounds: "
              + ", ".join(f"{k} = wall {v['wall']['median']:.1f} [{v['wall']['min']:.1f}, "
                          f"{v['wall']['max']:.1f}], cpu {v['cpu']['median']:.1f} "
                          f"[{v['cpu']['min']:.1f}, {v['cpu']['max']:.1f}]"
                          for k, v in scaling_rounds.items()))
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
                                                 "topk_scaling_rounds": scaling_rounds,
                                                 "real_word_statistics": real}, indent=1))


if __name__ == "__main__":
    main()
