"""Training at scale: Chow-Liu tree time + peak memory, vocabulary fit time, quantisation rate.

Every configuration runs in its own subprocess so that its peak RSS is its own (VmHWM is
reset after the synthetic data is built, where the kernel allows it, so "peak MB" is the fit
itself plus the data already in memory; "data MB" is the RSS just before the timed call).

    python benchmarks/bench_training.py [--json out.json] [--quick] [--repeats 3] [--timeout 900]

Synthetic data only:
- Chow-Liu: 3000 training images, word popularity Zipf-like (p ~ 1 / rank^0.8) scaled to ~3%
  density, half the words copying a random other word with prob. 0.6 (correlated pairs).
  Median of ``--repeats`` fits after a warm-up (numba compilation) on a small matrix.
- Vocabulary: SIFT-like 128-D float32 descriptors, 20k non-negative Gaussian blob centres
  (gamma-distributed coordinates, Zipf blob sizes) + isotropic noise. One run per case
  (a fit at 1M descriptors takes minutes). ``minibatch`` is the default Vocabulary (which
  subsamples to max_descriptors=200000); ``hierarchical`` uses all descriptors.
- Quantisation: exact nearest word among 10k words, descriptors per second (median of
  ``--repeats``), against the previous float64 search as the baseline.
"""
import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

import numpy as np


# ----------------------------------------------------------------------------- data
def bow_matrix(n_images, n_words, seed=0, density=0.03):
    rng = np.random.default_rng(seed)
    p = 1.0 / (rng.permutation(n_words) + 1.0) ** 0.8
    p = np.clip(p * density * n_words / p.sum(), 0, 0.6).astype(np.float32)
    X = rng.random((n_images, n_words), dtype=np.float32) < p
    child = rng.choice(n_words, n_words // 2, replace=False)
    parent = rng.integers(0, n_words, child.size)
    X[:, child] |= X[:, parent] & (rng.random((n_images, child.size), dtype=np.float32) < 0.6)
    return X.view(np.uint8)


def sift_like(n, seed=0, n_centres=20000, d=128, noise=0.35):
    rng = np.random.default_rng(seed)
    centres = rng.gamma(0.6, 25.0, (n_centres, d)).astype(np.float32)
    sizes = rng.zipf(1.5, n_centres).astype(np.float64)
    pick = rng.choice(n_centres, n, p=sizes / sizes.sum())
    x = centres[pick]
    for s in range(0, n, 100000):
        m = min(100000, n - s)
        x[s:s + m] += rng.normal(0, noise * 25.0, (m, d)).astype(np.float32)
    np.maximum(x, 0, out=x)
    return x


# ----------------------------------------------------------------------------- memory
def _status_mb(field):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def reset_peak():
    """Reset VmHWM to the current RSS (Linux >= 4.0); False if not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_mb():
    hwm = _status_mb("VmHWM")
    if hwm is not None:
        return hwm
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- workers
def work_chow_liu(cfg):
    from fabplace.chow_liu import ChowLiuTree

    X = bow_matrix(cfg["n_images"], cfg["n_words"], seed=cfg["n_words"])
    ChowLiuTree().fit(X[:100, :50])  # numba compilation outside the timing
    density = float(X.mean())
    data_mb = _status_mb("VmRSS")
    reset = reset_peak()
    times = []
    for _ in range(cfg["repeats"]):
        t0 = time.perf_counter()
        tree = ChowLiuTree().fit(X)
        times.append(time.perf_counter() - t0)
    return {"seconds": statistics.median(times), "all_seconds": times, "peak_mb": peak_mb(),
            "data_mb": data_mb, "peak_reset": reset, "density": density,
            "n_edges": tree.n_edges_}


def work_vocab_fit(cfg):
    from fabplace.vocabulary import Vocabulary

    x = sift_like(cfg["n_descriptors"])
    data_mb = _status_mb("VmRSS")
    reset = reset_peak()
    voc = Vocabulary(cfg["n_words"], random_state=0, **cfg["params"])
    t0 = time.perf_counter()
    voc.fit(x)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "peak_mb": peak_mb(), "data_mb": data_mb, "peak_reset": reset,
            "n_training": voc.n_training_descriptors_, "n_iter": voc.n_iter_,
            "inertia_per_descriptor": voc.inertia_ / voc.n_training_descriptors_}


def work_quantize(cfg):
    from fabplace.vocabulary import _euclidean_nearest, _euclidean_nearest_f64

    x = sift_like(cfg["n_descriptors"] + cfg["n_words"], seed=1)
    words, q = x[:cfg["n_words"]].copy(), x[cfg["n_words"]:]
    fn = _euclidean_nearest if cfg["method"] == "float32" else _euclidean_nearest_f64
    fn(q[:500], words)  # warm-up
    times = []
    for _ in range(cfg["repeats"]):
        t0 = time.perf_counter()
        fn(q, words)
        times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    return {"seconds": sec, "per_second": q.shape[0] / sec, "peak_mb": peak_mb()}


WORKERS = {"chow_liu": work_chow_liu, "vocab_fit": work_vocab_fit, "quantize": work_quantize}


# ----------------------------------------------------------------------------- driver
def run_case(cfg, timeout):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(cfg)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {**cfg, "status": f"timeout after {timeout:.0f} s"}
    if proc.returncode != 0:
        return {**cfg, "status": "error", "stderr": proc.stderr[-2000:]}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return {**cfg, **out, "status": "ok", "wall_seconds": time.perf_counter() - t0}


def cases(quick, repeats):
    if quick:
        cl = [(1000, 1000), (2000, 1000)]
        fits = [(20000, 500, {}), (20000, 500, {"algorithm": "hierarchical"})]
        q_words, q_n = 1000, 20000
    else:
        cl = [(1000, 3000), (5000, 3000), (10000, 3000)]
        fits = [(100000, 10000, {}),
                (100000, 10000, {"algorithm": "hierarchical"}),
                (1000000, 10000, {"algorithm": "hierarchical", "max_descriptors": 1000000}),
                (1000000, 10000, {})]
        q_words, q_n = 10000, 50000
    out = [{"kind": "chow_liu", "n_words": V, "n_images": n, "repeats": repeats} for V, n in cl]
    out += [{"kind": "quantize", "n_words": q_words, "n_descriptors": q_n, "method": m,
             "repeats": repeats} for m in ("float32", "float64")]
    out += [{"kind": "vocab_fit", "n_descriptors": n, "n_words": k, "params": p}
            for n, k, p in fits]
    return out


def describe(r):
    k = r["kind"]
    if k == "chow_liu":
        return ("Chow-Liu fit", f"V={r['n_words']}, {r['n_images']} images",
                f"median of {r['repeats']}, density {r.get('density', float('nan')):.3f}")
    if k == "quantize":
        note = "exact, float32 BLAS + bound" if r["method"] == "float32" else \
            "exact, float64 BLAS (previous)"
        rate = r.get("per_second")
        return ("quantize", f"{r['n_descriptors']} desc, {r['n_words']} words",
                note + (f": {rate:,.0f} desc/s" if rate else ""))
    algo = r["params"].get("algorithm", "minibatch")
    extra = "" if "max_descriptors" not in r["params"] else \
        f" max_descriptors={r['params']['max_descriptors']}"
    note = f"{algo}{extra}"
    if "n_training" in r:
        note += (f", fit on {r['n_training']}, inertia/desc "
                 f"{r['inertia_per_descriptor']:.0f}, single run")
    return ("Vocabulary fit", f"{r['n_descriptors']} desc -> {r['n_words']} words", note)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--quick", action="store_true", help="small sizes (about a minute)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=900.0,
                    help="seconds per configuration before it is stopped (default 900)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        cfg = json.loads(args.worker)
        print(json.dumps(WORKERS[cfg["kind"]](cfg)))
        return

    rows = []
    load0 = os.getloadavg()
    print(f"{'stage':<15} {'size':<32} {'time s':>9} {'peak MB':>8} {'data MB':>8}  note")
    for cfg in cases(args.quick, args.repeats):
        r = run_case(cfg, args.timeout)
        rows.append(r)
        stage, size, note = describe(r)
        if r["status"] != "ok":
            print(f"{stage:<15} {size:<32} {'-':>9} {'-':>8} {'-':>8}  {r['status']}", flush=True)
            continue
        data = r.get("data_mb")
        data_s = f"{data:8.0f}" if data is not None else f"{'-':>8}"
        print(f"{stage:<15} {size:<32} {r['seconds']:9.2f} {r['peak_mb']:8.0f} {data_s}  {note}",
              flush=True)
    info = {"machine": platform.machine(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "loadavg_start": load0, "loadavg_end": os.getloadavg(),
            "quick": args.quick, "repeats": args.repeats, "rows": rows}
    print(f"load average at start {load0[0]:.2f}, at end {os.getloadavg()[0]:.2f} "
          f"({os.cpu_count()} CPUs; other processes share them)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(info, f, indent=2)


if __name__ == "__main__":
    main()
