"""Scale-out figures: sharded FAB-MAP 2.0 query time against S, and encoding throughput against Dask workers.

1. **Query time vs shards.** A FAB-MAP 2.0 map of ``--places`` places over V = 1000 words with
   Zipf-like frequencies (``bench_fabmap2.py``'s synthetic setting), queried with ``search(z, k=10)``
   (top-k + log-normaliser) and ``compare_trusted(z)`` (the dense row the online loop uses). The
   baseline is one :class:`FabMap2` in the same run; :class:`ShardedFabMap2` with S = 1, 2, 4, 8
   shards in this process (shards called one after the other: this measures the merge's
   overhead, not a speed-up), and with ``--dask N`` also S = N shards on a local cluster of N
   worker processes (the round trip to the workers included).
2. **Encoding throughput vs workers.** ``--images`` lip6-outdoor images encoded with the shipped
   models, serially in this process and on a local Dask cluster of 2 worker processes (cluster
   start-up and the workers' first image excluded: they are paid once per run), no cache.

Each figure is the median of ``--repeats`` runs; ratios are against the baseline of the same
run. The machine's load average goes into ``meta`` (2 shared cores here: the workers compete
with other jobs, so the speed-up is bounded by the cores actually free).

    python benchmarks/bench_sharded.py [--json OUT] [--places 20000] [--images 20] [--dask 2] [--quick]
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

from fabplace.fabmap2 import FabMap2  # noqa: E402
from fabplace.sharded import ShardedFabMap2  # noqa: E402

V = 1000
K = 10
LIP6 = Path(__file__).resolve().parents[2] / "shared" / "data" / "lip6-outdoor" / "images"


def per_query_ms(fn, Q, repeats):
    """Median over repeats of the mean time per query, ms."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for z in Q:
            fn(z)
        runs.append(1e3 * (time.perf_counter() - t0) / len(Q))
    return statistics.median(runs)


def query_figures(n_places, n_queries, repeats, dask_workers, rng):
    p = popularity(V)
    tree = synthetic_tree(V, p, rng)
    M, Q = places(n_places, p, rng), places(n_queries, p, rng)
    single = FabMap2(tree)
    single.add(M)
    maps = {"fabmap2": single}
    for S in (1, 2, 4, 8):
        sh = ShardedFabMap2(tree, n_shards=S)
        sh.add(M)
        maps[f"sharded_S{S}"] = sh
    client_ctx = None
    if dask_workers:
        from fabplace.cluster import dask_client

        client_ctx = dask_client(workers=dask_workers)
        client = client_ctx.__enter__()
        sh = ShardedFabMap2(tree, n_shards=dask_workers, client=client)
        sh.add(M)
        maps[f"dask_S{dask_workers}_W{dask_workers}"] = sh
    try:
        for fm in maps.values():  # warm-up: numba compilation, first-call costs
            fm.search(Q[0], K)
            fm.compare_trusted(Q[0])
        # the answers agree (the tests prove it; this guards the timed setting)
        ref = single.search(Q[1], K)
        for name, fm in maps.items():
            got = fm.search(Q[1], K)
            assert np.array_equal(got[0], ref[0]) and abs(got[2] - ref[2]) < 1e-9, name
        out = {}
        for name, fm in maps.items():
            out[name] = {"search_ms": per_query_ms(lambda z: fm.search(z, K), Q, repeats),
                         "compare_ms": per_query_ms(fm.compare_trusted, Q, repeats)}
        base = out["fabmap2"]
        for name, fig in out.items():
            fig["search_ratio"] = fig["search_ms"] / base["search_ms"]
            fig["compare_ratio"] = fig["compare_ms"] / base["compare_ms"]
        return {"n_places": n_places, "n_words": V, "n_queries": n_queries, "k": K, "maps": out}
    finally:
        if client_ctx is not None:
            client_ctx.__exit__(None, None, None)


def encode_figures(n_images, repeats, workers):
    from fabplace.batch_encoding import encode_collection
    from fabplace.cluster import dask_client
    from fabplace.training import load_models

    if not LIP6.is_dir():
        return {"skipped": f"no images at {LIP6}"}
    images = sorted(LIP6.iterdir())[: n_images + workers]
    warm, timed = images[:workers], images[workers:]
    encoder = load_models().encoder
    encode_collection(encoder, warm)  # warm-up in this process
    serial = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ref = encode_collection(encoder, timed).observations
        serial.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    with dask_client(workers=workers) as client:
        client.wait_for_workers(workers)
        startup = time.perf_counter() - t0
        encode_collection(encoder, warm, client=client)  # each worker loads the encoder once
        on_dask = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            got = encode_collection(encoder, timed, client=client).observations
            on_dask.append(time.perf_counter() - t0)
            assert np.array_equal(got, ref)
    s, d = statistics.median(serial), statistics.median(on_dask)
    return {"n_images": len(timed), "workers": workers,
            "serial_images_per_s": len(timed) / s, "dask_images_per_s": len(timed) / d,
            "speedup": s / d, "cluster_startup_s": startup}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--places", type=int, default=20000)
    ap.add_argument("--queries", type=int, default=50)
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dask", type=int, default=2, metavar="N",
                    help="also time S = N shards on N local Dask workers (0 = skip)")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    args = ap.parse_args()
    if args.quick:
        args.places, args.queries, args.images, args.repeats = 2000, 10, 6, 1
    rng = np.random.default_rng(0)
    doc = {
        "meta": {"python": platform.python_version(), "machine": platform.machine(),
                 "cpus": os.cpu_count(), "load_average": list(os.getloadavg()),
                 "command": " ".join(sys.argv)},
        "query": query_figures(args.places, args.queries, args.repeats, args.dask, rng),
        "encode": encode_figures(args.images, args.repeats, 2),
    }
    text = json.dumps(doc, indent=1)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
