"""Time each stage of fabplace: features, quantisation, tree training, likelihood per query.

Prints a table (median of repeats) and optionally writes JSON:

    python benchmarks/bench_stages.py [--json out.json] [--repeats 5] [--quick]

Real lip6-outdoor images are used when ../shared/data is present, else synthetic ones.
The likelihood is timed against the number of places, with the numpy reference
evaluation of the same formula measured in the same run as the baseline.
"""
import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from fabplace.chow_liu import ChowLiuTree
from fabplace.fabmap import FabMap
from fabplace.features import OrbExtractor, SiftExtractor
from fabplace.images import read_image
from fabplace.vocabulary import Vocabulary

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "lip6-outdoor" / "images"


def timeit(fn, repeats):
    fn()  # warm-up (JIT compilation, caches)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def numpy_loglik(fm, z):
    """Plain numpy evaluation of the same FAB-MAP 1.0 formula (the baseline)."""
    t = fm._tables  # (V, 2, 2, 2): z_q, z_parent, e_q
    zp = z[fm._kernel_parent]  # roots are their own parent; the table ignores it
    tz = t[np.arange(z.size), z, zp]  # (V, 2)
    pi = fm.location_models_
    return np.log(tz[None, :, 0] * (1 - pi) + tz[None, :, 1] * pi).sum(axis=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="fewer sizes")
    args = ap.parse_args()
    rows = []
    rng = np.random.default_rng(0)
    if DATA.exists():
        imgs = [read_image(p) for p in sorted(DATA.iterdir())[:20]]
        src = "lip6-outdoor 240x192"
    else:
        imgs = [rng.integers(0, 255, (192, 240, 3), dtype=np.uint8) for _ in range(20)]
        src = "synthetic noise 240x192"
    for ext in (SiftExtractor(), OrbExtractor()):
        t = timeit(lambda: [ext.extract(im) for im in imgs], args.repeats) / len(imgs)
        n = np.mean([ext.extract(im).n for im in imgs])
        rows.append({"stage": f"features {ext.name}", "size": src, "ms": t * 1e3, "note": f"{n:.0f} keypoints/image"})
    desc = np.concatenate([SiftExtractor().extract(im).descriptors for im in imgs])
    for k in (1000, 1500) if args.quick else (1000, 1500, 5000):
        vocab = Vocabulary(k, random_state=0, max_descriptors=len(desc)).fit(
            np.concatenate([desc] * max(1, (k * 2) // len(desc) + 1)) + rng.normal(0, 1, (len(desc) * max(1, (k * 2) // len(desc) + 1), 128)).astype(np.float32))
        q = desc[:500]
        t = timeit(lambda: vocab.quantize(q), args.repeats)
        rows.append({"stage": "quantise 500 SIFT", "size": f"{k} words", "ms": t * 1e3, "note": "exact nearest word"})
    for V in (1000, 1500) if args.quick else (1000, 1500, 5000):
        X = (rng.random((500, V)) < 0.03).astype(np.uint8)
        t = timeit(lambda: ChowLiuTree().fit(X), max(1, args.repeats // 2))
        rows.append({"stage": "Chow-Liu fit", "size": f"{V} words, 500 images", "ms": t * 1e3, "note": ""})
    V = 1500
    X = (rng.random((300, V)) < 0.03).astype(np.uint8)
    tree = ChowLiuTree().fit(X)
    for n_places in (100, 1000) if args.quick else (100, 1000, 10000):
        fm = FabMap(tree)
        fm.add((rng.random((n_places, V)) < 0.03).astype(np.uint8))
        z = (rng.random(V) < 0.03).astype(np.uint8)
        t = timeit(lambda: fm.log_likelihood(z[None, :]), args.repeats)
        row = {"stage": "FAB-MAP 1.0 likelihood / query", "size": f"{n_places} places x {V} words",
               "ms": t * 1e3, "note": f"{t / n_places * 1e6:.2f} us/place"}
        if hasattr(fm, "_tables"):
            tb = timeit(lambda: numpy_loglik(fm, z), args.repeats)
            row["baseline_numpy_ms"] = tb * 1e3
            row["note"] += f"; numpy reference {tb * 1e3:.2f} ms ({tb / t:.1f}x slower)"
        rows.append(row)
    print(f"{'stage':34s} {'size':28s} {'median ms':>10s}  note")
    for r in rows:
        print(f"{r['stage']:34s} {r['size']:28s} {r['ms']:10.3f}  {r['note']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": platform.machine(), "python": platform.python_version(),
                                               "repeats": args.repeats, "rows": rows}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
