"""Per-frame cost of descriptor fusion and sequence matching, against FAB-MAP itself.

For each map size, one online step is timed on the same query: the exact FAB-MAP 1.0
``compare`` (the baseline of the ratios, V = 1000 synthetic words, bench_fabmap2's
generator), the thumbnail similarity to every place through ``DescriptorMap`` (the online path:
normalised SAD and correlation over 2048 values), the fusion, and ``SequenceMatcher.push`` for L = 10 and 20 (7 velocities).
Medians of the repeats, on 1 numba thread (the online setting)::

    python benchmarks/bench_sequence.py [--places 1000 10000] [--repeats 30] [--json out.json]
"""
import argparse
import json
import platform
import sys
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fabmap2 import places, popularity, synthetic_tree  # noqa: E402
from bench_stages import timeit as _median_seconds  # noqa: E402  (median of repeats after a warm-up)

from fabplace.fabmap import FabMap  # noqa: E402
from fabplace.fusion import DescriptorMap, fuse_descriptor_similarity  # noqa: E402
from fabplace.sequence import SequenceMatcher  # noqa: E402

V = 1000
D = 64 * 32


def bench(n_places, repeats, rng):
    p = popularity(V)
    tree = synthetic_tree(V, p, rng)
    P = places(n_places, p, rng)
    fm = FabMap(tree)
    fm.add(P)
    z = P[0]
    desc = rng.normal(size=(n_places, D))
    q = desc[0] + 0.5 * rng.normal(size=D)
    ll = fm.compare(z)[0]
    sad_map, corr_map = DescriptorMap(similarity="sad"), DescriptorMap(similarity="correlation")
    sad_map.add(desc)
    corr_map.add(desc)
    sim = sad_map.similarity(q)
    row = {"places": n_places}
    row["fabmap_compare_ms"] = 1e3 * _median_seconds(lambda: fm.compare(z), repeats)
    row["sad_similarity_ms"] = 1e3 * _median_seconds(lambda: sad_map.similarity(q), repeats)
    row["correlation_similarity_ms"] = 1e3 * _median_seconds(lambda: corr_map.similarity(q), repeats)
    row["fusion_ms"] = 1e3 * _median_seconds(lambda: fuse_descriptor_similarity(ll, sim, 1.0), repeats)
    for L in (10, 20):
        sm = SequenceMatcher(L)
        for _ in range(L):
            sm.push(ll)
        row[f"sequence_{L}_push_ms"] = 1e3 * _median_seconds(lambda: sm.push(ll), repeats)
    base = row["fabmap_compare_ms"]
    row["ratios_to_fabmap"] = {k: v / base for k, v in row.items() if k.endswith("_ms") and k != "fabmap_compare_ms"}
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--places", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    numba.set_num_threads(1)
    rng = np.random.default_rng(0)
    rows = [bench(n, args.repeats, rng) for n in args.places]
    for r in rows:
        print(f"{r['places']:>6} places: FAB-MAP {r['fabmap_compare_ms']:.2f} ms | SAD {r['sad_similarity_ms']:.2f} "
              f"| corr {r['correlation_similarity_ms']:.2f} | fusion {r['fusion_ms']:.2f} | seq10 "
              f"{r['sequence_10_push_ms']:.2f} | seq20 {r['sequence_20_push_ms']:.2f} ms per frame")
    if args.json:
        Path(args.json).write_text(json.dumps({"platform": platform.platform(), "threads": 1,
                                               "repeats": args.repeats, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
