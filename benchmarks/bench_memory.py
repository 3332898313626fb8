"""Memory (peak RSS) of a long online run with geometric verification on, up to 100k frames.

Each configuration runs in its own subprocess (so ``ru_maxrss`` is its own) and feeds a
:class:`~fabplace.loop_closure.LoopClosureDetector` synthetic frames of realistic sizes:

* 500 SIFT keypoints per frame, 128-D descriptors with OpenCV's integer values in [0, 255];
* a FAB-MAP observation of the default bundle's size (1916 bits, 430 of them set: the mean
  of the bundle's training observations), added to a real ``FabMap2`` built on the shipped
  tree, so the map's memory is real;
* geometric verification on, lazily (only a candidate at or above the acceptance threshold
  is verified: the accepted loops are the same as eager verification, and an eager run
  would spend ~5 RANSAC runs per frame on 500 x 500 matches: hours at 100k frames).

The map's ``compare`` is replaced by a synthetic O(n_places) row (new place 0, places -20),
with a revisit spike every 50th frame on the place that holds the same features, so the
detector's per-frame work over all places (posterior, top-k, log-odds) and the store's read
path (verification) are real, but FAB-MAP's likelihood kernel is not: a real FAB-MAP compare
against 100k places would take hours over 100k frames on this machine. Memory is what is
measured; nothing here times FAB-MAP.

Configurations ("store"):

* ``file``: the places' features in a file-backed ``VerificationStore`` (what ``fabplace run``
  uses); run to ``--frames`` (default 100000) with RSS sampled on the way;
* ``ram``: the in-RAM store (lossless uint8 descriptors), a shorter run, projected linearly;
* ``features``: the old representation (one ``Features`` object per place, float32
  descriptors, as the detector kept before), a shorter run, projected linearly.

Growth per frame is the slope of RSS between the first and the last sample (after warm-up),
the median over ``--repeats`` runs for the short configurations. Prints a table and writes
JSON::

    python benchmarks/bench_memory.py [--frames 100000] [--short-frames 3000] [--repeats 3]
                                      [--json benchmarks/results/memory.json] [--quick]

``--quick``: 10k frames for ``file`` and 1000 for the others (a minute).
"""
import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

N_KEYPOINTS = 500
N_BITS_SET = 430
SPIKE_EVERY = 50
POOL = 64  # distinct synthetic images, cycled (each frame still gets its own arrays)
SEED_CHUNK = 200  # frames per add_places call while seeding


def rss_mb() -> float:
    """Current resident set size (MB), from /proc/self/statm."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


class SyntheticCompareMap:
    """A real FabMap2 for the memory of the places, with a cheap synthetic ``compare``."""

    def __init__(self, fabmap2, pool_of_place):
        self.inner = fabmap2
        self.smoothing = fabmap2.smoothing
        self.model, self.new_place = fabmap2.model, fabmap2.new_place
        self.pool_of_place = pool_of_place  # callable: place index -> pool index
        self.spike = None  # (place) to favour in the next compare

    @property
    def n_places(self):
        return self.inner.n_places

    @property
    def n_words(self):
        return self.inner.n_words

    def add(self, Z, *, frame_ids=None):
        return self.inner.add(Z, frame_ids=frame_ids)

    def compare(self, Z):
        n = self.inner.n_places
        out = np.full((1, 1 + n), -20.0)
        out[0, 0] = 0.0
        if self.spike is not None and self.spike < n:
            out[0, 1 + self.spike] = 30.0
        return out


class FeaturesList:
    """The old representation: every place's Features object kept as it is."""

    def __init__(self):
        self.items = []

    @property
    def n_places(self):
        return len(self.items)

    def add(self, features):
        self.items.append(features)

    def get(self, i):
        return self.items[i]


def _frame(rng, k, V, pool_kp, pool_desc):
    """One synthetic frame: observation bits and its own copy of a pool image's features."""
    from fabplace.features import Features

    bits = np.zeros(V, dtype=np.uint8)
    bits[rng.choice(V, N_BITS_SET, replace=False)] = 1
    return bits, Features(pool_kp[k] + np.float32(0.5 * rng.random()), pool_desc[k].copy())


def child(store_kind: str, n_frames: int, n_samples: int, workdir: str, tail: int) -> dict:
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import build_detector
    from fabplace.fabmap2 import FabMap2
    from fabplace.training import load_models
    from fabplace.verification_store import VerificationStore

    rng = np.random.default_rng(0)
    tree = load_models().tree
    V = tree.n_words_
    pool_kp = [np.column_stack([rng.uniform(0, 640, N_KEYPOINTS), rng.uniform(0, 480, N_KEYPOINTS),
                                rng.uniform(1, 40, N_KEYPOINTS), rng.uniform(0, 360, N_KEYPOINTS)]
                               ).astype(np.float32) for _ in range(POOL)]
    pool_desc = [rng.integers(0, 256, (N_KEYPOINTS, 128)).astype(np.float32) for _ in range(POOL)]
    cfg = resolve_config(["loop_closure.lazy_verification=true", "fabmap.variant=fabmap2"])
    fabmap = SyntheticCompareMap(FabMap2(tree), lambda p: p % POOL)
    if store_kind == "file":
        store = VerificationStore(Path(workdir) / "bench.store")
    elif store_kind == "ram":
        store = VerificationStore()
    else:
        store = None
    det = build_detector(fabmap, cfg, verification_store=store)
    if store_kind == "features":
        det.verification_store = FeaturesList()  # duck-typed: add / get / n_places
    window = det.excluded_frames
    tail = min(tail, n_frames)
    n_seed = n_frames - tail
    samples, n_verified, n_accepted = [], 0, 0
    t0 = time.perf_counter()
    # 1. the first n_seed frames join the map in chunks (add_places: the same map, store and
    #    bookkeeping as frame-by-frame processing, without its O(n) per-frame posterior work)
    #    (small chunks: a chunk's Features exist in RAM until the store has them)
    sample_at = set(np.linspace(n_seed / n_samples, n_seed, n_samples).astype(int).tolist()) if n_seed else set()
    done = 0
    while done < n_seed:
        m = min(SEED_CHUNK, n_seed - done)
        nxt = min((a for a in sample_at if a > done), default=n_seed)
        m = min(m, nxt - done)
        rows, feats = zip(*(_frame(rng, (done + j) % POOL, V, pool_kp, pool_desc) for j in range(m)))
        det.add_places(np.stack(rows), features=list(feats), frame_ids=list(range(done, done + m)))
        del rows, feats
        done += m
        if done in sample_at:
            samples.append({"frames": done, "rss_mb": rss_mb(), "seconds": time.perf_counter() - t0})
    t_seed = time.perf_counter() - t0
    # 2. the last frames through process(): posterior over all places, lazy verification,
    #    window queue, insertion (real per-frame work at the final map size)
    t1 = time.perf_counter()
    for i in range(n_seed, n_frames):
        k = i % POOL
        bits, feats = _frame(rng, k, V, pool_kp, pool_desc)
        n_places = fabmap.n_places
        spike = None
        if i % SPIKE_EVERY == 0 and n_places > POOL:  # revisit a place holding the same image
            spike = int(rng.integers(0, n_places // POOL)) * POOL + k
            spike = spike if spike < n_places else None
        fabmap.spike = spike
        r = det.process(bits, features=feats, frame_id=i)
        if r.geometric is not None:
            n_verified += 1
            n_accepted += int(r.geometric.accepted)
        del r, feats
    t_tail = time.perf_counter() - t1
    samples.append({"frames": n_frames, "rss_mb": rss_mb(), "seconds": time.perf_counter() - t0})
    in_store = det.verification_store.n_places
    assert in_store == n_frames - (window + 1 if tail else 0)  # the last frames are still queued
    out = {
        "store": store_kind, "frames": n_frames, "seeded_frames": n_seed, "processed_frames": tail,
        "places_in_store": in_store, "peak_rss_mb": peak_rss_mb(), "samples": samples,
        "n_verified": n_verified, "n_verified_accepted": n_accepted, "seed_seconds": t_seed,
        "ms_per_processed_frame": 1e3 * t_tail / max(tail, 1),
        "map_postings_mb": fabmap.inner.postings_nbytes / 2**20,
    }
    if store_kind in ("file", "ram"):
        out["store_nbytes_mb"] = store.nbytes / 2**20
        out["store_ram_mb"] = store.ram_nbytes / 2**20
    return out


def run_child(store_kind, n_frames, n_samples, tail):
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as tmp:
        cmd = [sys.executable, __file__, "--child", store_kind, "--frames", str(n_frames),
               "--samples", str(n_samples), "--workdir", tmp, "--tail", str(tail)]
        res = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def growth_kb_per_frame(row) -> float:
    a, b = row["samples"][0], row["samples"][-1]
    return (b["rss_mb"] - a["rss_mb"]) * 1024 / (b["frames"] - a["frames"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--short-frames", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--json")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--child", choices=["file", "ram", "features"])
    ap.add_argument("--workdir")
    ap.add_argument("--tail", type=int, default=2000,
                    help="frames processed one by one at the end (the rest seed the map in chunks)")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.frames, args.samples, args.workdir, args.tail)))
        return
    if args.quick:
        args.frames, args.short_frames, args.repeats, args.tail = 10_000, 1000, 1, 500
    rows = []
    long = run_child("file", args.frames, args.samples, args.tail)
    long["growth_kb_per_frame"] = growth_kb_per_frame(long)
    long["rss_mb_at_frames"] = long["samples"][-1]["rss_mb"]
    long["measured"] = True
    rows.append(long)
    for kind in ("ram", "features"):
        reps = [run_child(kind, args.short_frames, 4, min(args.tail, args.short_frames // 4))
                for _ in range(args.repeats)]
        g = statistics.median(growth_kb_per_frame(r) for r in reps)
        base = statistics.median(r["samples"][-1]["rss_mb"] for r in reps)
        row = dict(reps[0], growth_kb_per_frame=g, repeats=len(reps), measured=False,
                   peak_rss_mb=statistics.median(r["peak_rss_mb"] for r in reps))
        # linear projection from the short run's last sample to the long run's length
        row["rss_mb_at_frames"] = base + g * (args.frames - args.short_frames) / 1024
        row["projected_to_frames"] = args.frames
        rows.append(row)
    by = {r["store"]: r for r in rows}
    out = {
        "meta": {
            "python": platform.python_version(), "machine": platform.machine(),
            "frames": args.frames, "short_frames": args.short_frames, "repeats": args.repeats,
            "keypoints_per_frame": N_KEYPOINTS, "descriptor": "SIFT 128-D, integer values (OpenCV)",
            "observation_bits": 1916, "bits_set": N_BITS_SET, "map": "FabMap2 (real add, synthetic compare)",
            "verification": "on, lazy (candidates >= threshold); a revisit spike every 50 frames",
            "note": "compare is a synthetic O(n) row: a real FAB-MAP compare against 100k places is "
                    "too slow for 100k frames here; memory of map, detector and store is real",
        },
        "rows": rows,
        "old_over_new_growth": by["features"]["growth_kb_per_frame"] / by["file"]["growth_kb_per_frame"],
        "target_rss_mb": 1536,
        "meets_target": by["file"]["rss_mb_at_frames"] <= 1536 and by["file"]["peak_rss_mb"] <= 1536,
    }
    print(f"{'store':10s} {'frames':>8s} {'RSS MB at frames':>17s} {'peak MB':>9s} {'KB/frame':>9s}  measured")
    for r in rows:
        print(f"{r['store']:10s} {args.frames:8d} {r['rss_mb_at_frames']:17.0f} {r['peak_rss_mb']:9.0f} "
              f"{r['growth_kb_per_frame']:9.2f}  {'yes' if r['measured'] else 'projected from ' + str(r['frames'])}")
    print(f"old / new growth per frame: {out['old_over_new_growth']:.0f}x; meets 1.5 GB: {out['meets_target']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
