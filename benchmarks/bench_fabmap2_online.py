"""Per-frame cost of the online loop (compare one observation, then add it), 1 thread.

The setting of issue 12, item 1: V = 1000 words with Zipf-like frequencies (as
``bench_fabmap2.py``: a place observes ~3% of the words), a run of ``--frames`` frames (default
2000, so up to 2000 places): the first half new places, the second half revisits (each word of
an earlier frame kept with probability 0.6, plus 0.3% false positives). ``p_obs_given_absent=0``
and the sampled new place (``--training`` training observations), as the issue's run against
openFABMAP. Every path gives the same numbers; what is timed per frame:

- ``public``: ``compare(z)`` + ``posterior(row)`` (the compare step of ``compare_sequence``),
  then ``add(z)``, through the validating public methods;
- ``sequence``: :func:`fabplace.batch.compare_sequence` (its own per-frame compare / add times);
- ``localize``: ``localize(z, add=True)`` (posterior and add in one call);
- ``map_calls``: the map calls the detector makes per frame: ``match_trusted(z)`` (FabMap2's
  fused compare + posterior step) + ``add_trusted(z)``; ``compare_trusted(z)`` +
  ``add_trusted(z)`` where a map has no fused step (``compare`` + ``add`` without a trusted
  path);
- ``detector``: ``LoopClosureDetector(window=0).process(z)`` end to end; its per-frame overhead
  around the map (``detector_overhead``) is its time minus ``map_calls`` (posterior, decision,
  queue); ``detector_minus_sequence`` is its time minus the ``sequence`` path's;
- ``kernel``: the numba kernels alone on the same inputs and the same map states
  (FabMap2: the query terms and posting accumulation over the places' index and, for the
  sampled new place, the training index; FabMap: the likelihood kernel over places and
  samples). ``overhead = per-frame time - kernel``. This is the fixed yardstick of the
  figures before and after the fused step (issue 12: the per-frame time over it);
- ``step_kernel`` (FabMap2): the fused step's scoring kernel alone (``_online_scores``: one
  call for the places and the training samples, its arguments built outside the timing),
  the compute part of ``match_trusted``; ``step_overhead = sequence - step_kernel`` is what
  the step adds around it (numpy's exp / log for the normaliser and the posterior, the add,
  Python).

``sequence`` and ``map_calls`` run FabMap2's fused step ``match_trusted`` (with
``add=True`` in ``compare_sequence``: the frame is added in the same kernel call, so
``sequence_add`` is ~0 and ``sequence_compare`` holds both); ``localize`` runs it too.

Figures are per-frame means over the run (what ``timings.csv`` gives), median over
``--repeats`` interleaved runs (``*_min_ms``: the fastest run); ``*_cpu_ms_per_frame`` are the
process CPU time of whole runs per frame (map building and the compare_sequence matrices
included). The machine's speed moves with other work on its host: ``sequence_over_kernel``
(per-frame time over the kernels' time in the same round) is the figure that moves least.
The load average goes into ``meta``. ``--before FILE`` stores the figures under ``"before"`` of a JSON file,
``--json FILE`` under ``"after"`` (keeping the other key), with the ratio of FabMap2's
``sequence`` time to openFABMAP's 0.135 ms (issue 12; measured on this machine earlier):

    FABPLACE_NUM_THREADS=1 python benchmarks/bench_fabmap2_online.py [--json OUT] [--quick]
        [--openfabmap-src DIR]

With ``--openfabmap-src DIR`` (a checkout of openFABMAP; g++ and libopencv-core-dev), openFABMAP's
FAB-MAP 2.0 is built (``-O3``) and timed on the same tree, training and frames before and after
fabplace's FabMap2 rounds (``openfabmap_baseline.py``); its per-frame best place and posteriors
are checked against fabplace's, and ``*_vs_openfabmap_same_run`` are the ratios to it. Without
it, the ratios use the stored 0.135 ms measured in an earlier session.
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

import numba  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fabmap2 import places, popularity, synthetic_tree  # noqa: E402

from fabplace.batch import compare_sequence  # noqa: E402
from fabplace.fabmap import FabMap  # noqa: E402
from fabplace.fabmap2 import FabMap2  # noqa: E402
from fabplace.loop_closure import LoopClosureDetector  # noqa: E402
from fabplace.posterior import posterior  # noqa: E402

#: openFABMAP's FabMap2 per frame (compare + add) on the issue's run, ms (issue 12)
OPENFABMAP_MS = 0.135
V = 1000


def make_data(n_frames, n_train, seed=0):
    """(tree, frames (n_frames, V) uint8, training rows (n_train, V) uint8)."""
    rng = np.random.default_rng(seed)
    p = popularity(V)
    tree = synthetic_tree(V, p, rng)
    n_new = (n_frames + 1) // 2
    Z = np.zeros((n_frames, V), dtype=np.uint8)
    Z[:n_new] = places(n_new, p, rng)
    src = rng.integers(0, n_new, n_frames - n_new)
    keep = rng.random((n_frames - n_new, V)) < 0.6
    Z[n_new:] = (Z[src] & keep) | (rng.random(keep.shape) < 0.003)
    return tree, Z, places(n_train, p, rng)


def new_map(cls, tree, X, new_place):
    fm = cls(tree, p_obs_given_absent=0.0, new_place=new_place, n_samples=len(X), random_state=0)
    if new_place == "sampled":
        fm.add_training(X)
    return fm


def run_public(fm, Z):
    n = Z.shape[0]
    tc, ta = np.empty(n), np.empty(n)
    for i in range(n):
        z = Z[i:i + 1]
        t0 = time.perf_counter()
        row = fm.compare(z)[0]
        posterior(row, smoothing=fm.smoothing)
        t1 = time.perf_counter()
        fm.add(z, frame_ids=[i])
        tc[i], ta[i] = t1 - t0, time.perf_counter() - t1
    return tc, ta


def run_localize(fm, Z):
    n = Z.shape[0]
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fm.localize(Z[i], add=True, frame_id=i)
        t[i] = time.perf_counter() - t0
    return t


def run_map(fm, Z):
    """The map calls the detector makes per frame (window 0): compare, then add."""
    n = Z.shape[0]
    t = np.empty(n)
    trusted = hasattr(fm, "compare_trusted")
    fused = getattr(fm, "match_trusted", None)
    for i in range(n):
        z = Z[i]
        t0 = time.perf_counter()
        if fused is not None:
            fused(z)
            fm.add_trusted(z, frame_id=i)
        elif trusted:
            fm.compare_trusted(z)
            fm.add_trusted(z, frame_id=i)
        else:
            fm.compare(z[None, :])
            fm.add(z[None, :], frame_ids=[i])
        t[i] = time.perf_counter() - t0
    return t


def run_detector(fm, Z):
    det = LoopClosureDetector(fm, window=0)
    n = Z.shape[0]
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        det.process(Z[i])
        t[i] = time.perf_counter() - t0
    return t


def _fabmap2_query_kernel(ix, z, qs, ws):
    # the index kernels of one query; the scratch marks are reset outside the timing
    from fabplace._kernels.inverted import _accumulate_jit, _query_terms_jit

    words = np.flatnonzero(z)
    t0 = time.perf_counter()
    m = _query_terms_jit(words, z, ix.kparent, ix.child_indptr, ix.child_indices,
                         ix.d2, ix.d3, ix.d4, qs, ws)
    n_t, _ = _accumulate_jit(qs, ws, m, ix.start, ix.count, ix.pool, ix.acc, ix.mark, ix.touched)
    dt = time.perf_counter() - t0
    ix.mark[ix.touched[:n_t]] = 0
    return dt


def run_kernel(fm, Z):
    """Kernel time per frame on the map states of the online loop (map grown untimed)."""
    n = Z.shape[0]
    t = np.empty(n)
    if isinstance(fm, FabMap2):
        qs = np.empty(2 * V + 1, dtype=np.int64)
        ws = np.empty(2 * V + 1, dtype=np.float64)
        for i in range(n):
            z = np.ascontiguousarray(Z[i])
            dt = _fabmap2_query_kernel(fm._index, z, qs, ws)
            if fm._train_index is not None and fm.new_place == "sampled":
                dt += _fabmap2_query_kernel(fm._train_index, z, qs, ws)
            t[i] = dt
            fm.add(Z[i:i + 1], frame_ids=[i])
    else:
        from fabplace._kernels.likelihood import _log_likelihood_serial

        par, tables = fm._kernel_parent, fm._tables
        for i in range(n):
            z = Z[i:i + 1]
            t0 = time.perf_counter()
            if fm.n_places:
                _log_likelihood_serial(z, par, tables, fm._buf[: fm.n_places])
            if fm.new_place == "sampled":
                _log_likelihood_serial(z, par, tables, fm._sample_models)
            t[i] = time.perf_counter() - t0
            fm.add(z, frame_ids=[i])
    return t


def run_step_kernel(fm, Z):
    """FabMap2: the fused step's scoring kernel per frame (map grown untimed)."""
    import fabplace.fabmap2 as fm2
    from fabplace._kernels.inverted import _online_scores_jit

    n = Z.shape[0]
    t = np.empty(n)
    ix, tix = fm._index, fm._train_index
    sampled = fm.new_place == "sampled"
    for i in range(n):
        z = np.ascontiguousarray(Z[i])
        row = np.empty(ix.n + 1)
        if sampled and fm._tbuf.shape[0] < 2 * tix.n:
            fm._tbuf, fm._ubuf = np.empty(2 * tix.n), np.empty(tix.n)
        src = tix if sampled else ix
        args = (z, ix._words, ix.kparent, ix.child_indptr, ix.child_indices, ix.d2, ix.d3,
                ix.d4, ix._qs, ix._ws, ix.start, ix.count, ix.pool, ix.defaults, ix.acc, ix.n,
                fm2._DENSE_MIN_PLACES, fm._Lmf_rel, 2 if sampled else 1, row, src.start,
                src.count, src.pool, src.defaults, src.acc, src.mark, src.touched,
                tix.n if sampled else 0, fm._tbuf, fm._ubuf)
        t0 = time.perf_counter()
        _online_scores_jit(*args)
        t[i] = time.perf_counter() - t0
        fm.add_trusted(Z[i], frame_id=i)
    return t


def measure(cls, tree, Z, X, new_place, repeats):
    """Per-frame mean ms of every path, median over repeats.

    The repeats are interleaved (each round runs every path once), so a burst of load on the
    shared machine hits all paths alike and their ratios stay meaningful.
    """
    n = Z.shape[0]

    def fresh():
        return new_map(cls, tree, X, new_place)

    def seq_run():
        r = compare_sequence(fresh(), Z)
        if first_ll[0] is None:
            first_ll[0] = r.log_likelihood
        return {"sequence_compare": r.compare_seconds, "sequence_add": r.add_seconds,
                "sequence": r.compare_seconds + r.add_seconds}

    def pub_run():
        c, a = run_public(fresh(), Z)
        return {"public_compare": c, "public_add": a, "public": c + a}

    first_ll = [None]
    paths = {
        "public": pub_run, "sequence": seq_run,
        "localize": lambda: {"localize": run_localize(fresh(), Z)},
        "detector": lambda: {"detector": run_detector(fresh(), Z)},
        "map_calls": lambda: {"map_calls": run_map(fresh(), Z)},
        "kernel": lambda: {"kernel": run_kernel(fresh(), Z)},
    }
    if cls is FabMap2:
        paths["step_kernel"] = lambda: {"step_kernel": run_step_kernel(fresh(), Z)}
    wall: dict = {}
    cpu: dict = {}
    for _ in range(repeats):
        for name, fn in paths.items():
            c0 = time.process_time()
            out = fn()
            # CPU seconds of the whole run per frame (map building included)
            cpu.setdefault(name, []).append((time.process_time() - c0) / n)
            for key, t in out.items():
                wall.setdefault(key, []).append(float(t.mean()))
    res = {f"{k}_ms": 1e3 * statistics.median(v) for k, v in wall.items()}
    # the fastest repeat: the figure least disturbed by other processes
    res.update({f"{k}_min_ms": 1e3 * min(v) for k, v in wall.items()})
    # the detector's own work per frame: posterior, decision, queue, bookkeeping
    res["detector_overhead_ms"] = res["detector_ms"] - res["map_calls_ms"]
    res["detector_minus_sequence_ms"] = res["detector_ms"] - res["sequence_ms"]
    res["sequence_overhead_ms"] = res["sequence_ms"] - res["kernel_ms"]
    res["public_overhead_ms"] = res["public_ms"] - res["kernel_ms"]
    res["sequence_over_kernel"] = res["sequence_ms"] / res["kernel_ms"]
    res["detector_over_kernel"] = res["detector_ms"] / res["kernel_ms"]
    if "step_kernel_ms" in res:
        res["step_overhead_ms"] = res["sequence_ms"] - res["step_kernel_ms"]
        res["detector_minus_step_kernel_ms"] = res["detector_ms"] - res["step_kernel_ms"]
    res["map_calls_over_kernel"] = res["map_calls_ms"] / res["kernel_ms"]
    # wall figures move with the machine's load (2 cores shared by several agents); the
    # process CPU time of whole runs moves less
    for k in ("sequence", "map_calls", "detector"):
        res[f"{k}_cpu_ms_per_frame"] = 1e3 * statistics.median(cpu[k])
    # the answers of the paths agree (a benchmark of a wrong fast path would be meaningless)
    a = first_ll[0]
    fm = fresh()
    for i in range(min(50, n)):
        row = fm.compare(Z[i:i + 1])[0]
        fm.add(Z[i:i + 1])
        if not np.array_equal(row, a[i, : row.size]):
            raise AssertionError(f"compare_sequence differs from compare at frame {i}")
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--training", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="write the figures under 'after'")
    ap.add_argument("--before", help="write the figures under 'before'")
    ap.add_argument("--quick", action="store_true", help="500 frames, 1 repeat, no FabMap 1.0")
    ap.add_argument("--openfabmap-src", metavar="DIR",
                    help="a checkout of openFABMAP (github.com/arrenglover/openfabmap): build its FAB-MAP "
                         "2.0 with g++ -O3 and time it on the same inputs in this run "
                         "(needs libopencv-core-dev); default: the stored figure, %s ms" % OPENFABMAP_MS)
    args = ap.parse_args()
    numba.set_num_threads(1)
    if args.quick:
        args.frames, args.repeats = 500, 1
    tree, Z, X = make_data(args.frames, args.training)
    # warm-up: compile / load every kernel on a small run
    for cls in (FabMap2, FabMap):
        for npl in ("sampled", "mean_field"):
            compare_sequence(new_map(cls, tree, X[:20], npl), Z[:20])
            run_kernel(new_map(cls, tree, X[:20], npl), Z[:20])
            run_detector(new_map(cls, tree, X[:20], npl), Z[:20])
            run_localize(new_map(cls, tree, X[:20], npl), Z[:20])
            run_map(new_map(cls, tree, X[:20], npl), Z[:20])
            if cls is FabMap2:
                run_step_kernel(new_map(cls, tree, X[:20], npl), Z[:20])
    ofm = None
    if args.openfabmap_src:
        import tempfile

        import openfabmap_baseline as ob

        workdir = Path(tempfile.mkdtemp(prefix="fabplace_ofm_"))
        ofm = {"binary": ob.build(Path(args.openfabmap_src), workdir), "dir": workdir,
               "inputs": ob.write_inputs(workdir, tree, Z, X), "module": ob}
    rows = []
    cases = [(FabMap2, "sampled"), (FabMap2, "mean_field")]
    if not args.quick:
        cases.append((FabMap, "sampled"))
    for cls, npl in cases:
        reps = 1 if cls is FabMap else args.repeats
        ofm_ms = []
        # openFABMAP before and after ours, same inputs (its FabMap2 takes the sampled new place only)
        if ofm is not None and cls is FabMap2 and npl == "sampled":
            dump = ofm["dir"] / f"dump_{npl}.txt"
            kw = dict(p_obs_given_exists=new_map(cls, tree, X, npl).p_obs_given_exists,
                      p_obs_given_absent=0.0, repeats=reps, sampled=npl == "sampled")
            ofm_ms += ofm["module"].run(ofm["binary"], ofm["inputs"], dump=dump, **kw)
        r = {"map": cls.__name__, "new_place": npl, **measure(cls, tree, Z, X, npl, reps)}
        r["sequence_vs_openfabmap"] = r["sequence_ms"] / OPENFABMAP_MS
        if ofm_ms:
            ofm_ms += ofm["module"].run(ofm["binary"], ofm["inputs"], **kw)
            same = ofm["module"].agreement(dump, compare_sequence(new_map(cls, tree, X, npl), Z).log_likelihood,
                                           smoothing=new_map(cls, tree, X, npl).smoothing)
            r["openfabmap_same_run_ms"] = statistics.median(ofm_ms)
            r["openfabmap_same_run_all_ms"] = ofm_ms
            r["sequence_vs_openfabmap_same_run"] = r["sequence_ms"] / r["openfabmap_same_run_ms"]
            r["detector_vs_openfabmap_same_run"] = r["detector_ms"] / r["openfabmap_same_run_ms"]
            r.update({f"openfabmap_{k}": v for k, v in same.items()})
            print(f"openFABMAP {npl}: {r['openfabmap_same_run_ms']:.4f} ms per frame in this run "
                  f"(runs {', '.join(f'{v:.4f}' for v in ofm_ms)}); best place agrees on "
                  f"{100 * same['best_place_agreement']:.1f} % of frames, posteriors to "
                  f"{same['max_abs_posterior_difference']:.1e}", flush=True)
        rows.append(r)
        print(f"{cls.__name__:7s} {npl:10s} per frame: sequence {r['sequence_ms']:.4f} ms "
              f"(compare {r['sequence_compare_ms']:.4f} + add {r['sequence_add_ms']:.4f}; kernel "
              f"{r['kernel_ms']:.4f}, overhead {r['sequence_overhead_ms']:.4f}), public "
              f"{r['public_ms']:.4f}, localize {r['localize_ms']:.4f}, detector "
              f"{r['detector_ms']:.4f} (map calls {r['map_calls_ms']:.4f}, overhead "
              f"{r['detector_overhead_ms']:.4f}); step kernel "
              f"{r.get('step_kernel_ms', float('nan')):.4f}; sequence / kernel "
              f"{r['sequence_over_kernel']:.2f}, detector / kernel "
              f"{r['detector_over_kernel']:.2f}; fastest repeat: sequence "
              f"{r['sequence_min_ms']:.4f}, kernel {r['kernel_min_ms']:.4f}; "
              f"/ openFABMAP {r['sequence_vs_openfabmap']:.2f}", flush=True)
    meta = {"python": platform.python_version(), "machine": platform.machine(),
            "numba_threads": 1, "frames": args.frames, "training": args.training,
            "repeats": args.repeats, "n_words": V, "openfabmap_ms": OPENFABMAP_MS,
            "openfabmap_same_run": bool(ofm), "openfabmap_build": "g++ -O3 -std=c++14" if ofm else None,
            "p_obs_given_absent": 0.0, "time": time.strftime("%Y-%m-%d %H:%M:%S"),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    for key, dest in (("before", args.before), ("after", args.json)):
        if not dest:
            continue
        path = Path(dest)
        doc = json.loads(path.read_text()) if path.is_file() else {}
        doc[key] = {"meta": meta, "rows": rows}
        path.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
