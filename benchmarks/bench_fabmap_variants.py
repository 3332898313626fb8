"""openFABMAP's LUT and fast bail-out (FBO) variants against fabplace's exact FAB-MAP 1.0.

Synthetic places with realistic word statistics (the generator of bench_fabmap2.py: Zipf-like
word popularity, a random tree, ~3% of the V = 1000 words per place); queries are revisits
(a place's words, each kept with prob. 0.6, plus 0.3% false positives) and "novel" places
not in the map (nothing stands out: the bail-out's hard case). Every query is timed
with ``compare(z)`` of the three maps in turn (same places, same query), on 1 and 2 numba
threads; the table shows medians, the ratio to the exact kernel measured in the same run, and
the ratio to openFABMAP's published C++ figures (1 thread, 1000 words: FAB-MAP 1.0 26 µs per
place, LUT 1.5 ms and FBO 4.9 ms per query)::

    python benchmarks/bench_fabmap_variants.py [--quick] [--queries 30] [--rounds 1]
                                               [--json out.json]

Also reported: how often the variant's best place equals the exact one, the largest
|LUT - exact| (bounded by V * 1e-6) and the share of places the FBO bailed out.
"""
import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fabmap2 import places, popularity, synthetic_tree  # noqa: E402

from fabplace.fabmap import FabMap  # noqa: E402
from fabplace.fabmap_fast import FabMapFBO, FabMapLUT  # noqa: E402

V = 1000
# openFABMAP C++ (1 thread, 1000 words, 500 queries), from the fast-FAB-MAP issue
OPENFABMAP = {"exact_us_per_place": 26.0, "lut_ms_per_query": 1.5, "fbo_ms_per_query": 4.9}
KINDS = ("exact", "lut", "fbo")


def revisit_queries(P, n_queries, rng):
    src = rng.integers(0, P.shape[0], n_queries)
    Q = (P[src] & (rng.random((n_queries, P.shape[1])) < 0.6)).astype(np.uint8)
    Q |= (rng.random(Q.shape) < 0.003).astype(np.uint8)
    return Q, src


def time_all(maps, Q):
    """Median seconds per compare(z) of each map, timing the maps in turn on every query."""
    for fm in maps.values():
        fm.compare(Q[0])  # warm-up: JIT compilation, state-code caches
    times = {k: [] for k in maps}
    for z in Q:
        for k, fm in maps.items():
            t0 = time.perf_counter()
            fm.compare(z)
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def accuracy(maps, Q, src):
    ex = maps["exact"].compare(Q)[:, 1:]
    lut = maps["lut"].compare(Q)[:, 1:]
    fbo = maps["fbo"].compare(Q)[:, 1:]
    bailed = np.abs(fbo - ex) > 1e-6
    best = ex.argmax(1)
    return {
        "exact_top1_is_source": None if src is None else float(np.mean(best == src)),
        "lut_top1_equals_exact": float(np.mean(lut.argmax(1) == best)),
        "fbo_top1_equals_exact": float(np.mean(fbo.argmax(1) == best)),
        "lut_max_abs_diff": float(np.max(np.abs(lut - ex))),
        "fbo_bailed_fraction": float(bailed.mean()),
    }


def measure(maps, Q, n, threads, kind, acc, rounds=1):
    # on a shared machine another process can stall one of two threads for a scheduler
    # tick; the smallest of several medians estimates the uncontended time
    runs = [time_all(maps, Q) for _ in range(rounds)]
    med = {k: min(r[k] for r in runs) for k in KINDS}
    ms = {k: 1e3 * med[k] for k in KINDS}
    return {"n_places": n, "V": V, "threads": threads, "queries": len(Q), "query_kind": kind,
            **{f"{k}_ms_per_query": ms[k] for k in KINDS},
            **{f"{k}_us_per_place": 1e3 * ms[k] / n for k in KINDS},
            "lut_speedup_vs_exact": ms["exact"] / ms["lut"],
            "fbo_speedup_vs_exact": ms["exact"] / ms["fbo"],
            "exact_vs_openfabmap_per_place":
                OPENFABMAP["exact_us_per_place"] / (1e3 * ms["exact"] / n),
            "lut_vs_openfabmap_per_query": OPENFABMAP["lut_ms_per_query"] / ms["lut"],
            "fbo_vs_openfabmap_per_query": OPENFABMAP["fbo_ms_per_query"] / ms["fbo"],
            **acc}


def format_row(r):
    return (f"{r['n_places']:7d} {r['query_kind']:>7} {r['threads']:3d} | "
            f"{r['exact_ms_per_query']:9.3f} {r['exact_us_per_place']:6.2f} | "
            f"{r['lut_ms_per_query']:8.3f} {r['lut_us_per_place']:6.2f} "
            f"{r['lut_speedup_vs_exact']:7.2f} {r['lut_vs_openfabmap_per_query']:6.1f} | "
            f"{r['fbo_ms_per_query']:8.3f} {r['fbo_us_per_place']:6.2f} "
            f"{r['fbo_speedup_vs_exact']:7.2f} {r['fbo_vs_openfabmap_per_query']:6.1f} | "
            f"{r['lut_top1_equals_exact']:.2f}/{r['fbo_top1_equals_exact']:.2f}  "
            f"{r['fbo_bailed_fraction']:.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--queries", type=int, default=30)
    ap.add_argument("--quick", action="store_true", help="100 and 1000 places only")
    ap.add_argument("--rounds", type=int, default=1,
                    help="repeat each timing this many times and keep the smallest median")
    args = ap.parse_args()
    if args.queries < 1 or args.rounds < 1:
        ap.error("--queries and --rounds must be >= 1")
    sizes = [100, 1000] if args.quick else [100, 1000, 10000]
    threads = [t for t in (1, 2) if t <= numba.config.NUMBA_NUM_THREADS]
    rng = np.random.default_rng(V)
    p = popularity(V)
    tree = synthetic_tree(V, p, rng)
    kw = dict(p_obs_given_absent=0.005, new_place="mean_field")
    maps = {"exact": FabMap(tree, **kw), "lut": FabMapLUT(tree, **kw),
            "fbo": FabMapFBO(tree, **kw)}
    rows = []
    header = (f"{'places':>7} {'query':>7} {'thr':>3} | {'exact ms':>9} {'us/pl':>6} | "
              f"{'LUT ms':>8} {'us/pl':>6} {'x exact':>7} {'x oFM':>6} | {'FBO ms':>8} "
              f"{'us/pl':>6} {'x exact':>7} {'x oFM':>6} | top1 LUT/FBO  bailed")
    print(header)
    print("-" * len(header))
    for n in sizes:
        while maps["exact"].n_places < n:
            P_new = places(min(5000, n - maps["exact"].n_places), p, rng)
            for fm in maps.values():
                fm.add(P_new)
        P = (maps["exact"].location_models_ > p).astype(np.uint8)  # the places' words
        Q, src = revisit_queries(P, args.queries, rng)
        # places not in the map: no place stands out, the FBO's hard case
        novel = places(args.queries, p, rng)
        for kind, QQ, truth in (("revisit", Q, src), ("novel", novel, None)):
            acc = accuracy(maps, QQ, truth)
            for t in threads:
                numba.set_num_threads(t)
                row = measure(maps, QQ, n, t, kind, acc, args.rounds)
                rows.append(row)
                print(format_row(row), flush=True)
    load = os.getloadavg()
    print("x exact = exact time / variant time (same run); x oFM = openFABMAP's published "
          "time / ours (per query; openFABMAP exact: 26 us/place)")
    print(f"load average during the run (1/5/15 min): {load[0]:.1f} / {load[1]:.1f} / "
          f"{load[2]:.1f} on {os.cpu_count()} cores")
    if args.json:
        meta = {"python": platform.python_version(), "machine": platform.machine(),
                "numba": numba.__version__, "queries": args.queries, "V": V,
                "rounds": args.rounds,
                "openfabmap_reference": OPENFABMAP, "loadavg": load,
                "cpu_count": os.cpu_count()}
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
