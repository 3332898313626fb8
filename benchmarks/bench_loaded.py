"""Main stages on a loaded machine: fabplace's thread policy against single-threaded runs.

    python benchmarks/bench_loaded.py [--json benchmarks/results/loaded.json] [--rounds 2]
                                      [--repeats 2] [--load N] [--modes loaded,idle] [--cli]

About 6 minutes on 2 cores with nothing else running (12 worker processes of ~30 s); longer
when other users load the machine.

Each measurement runs in a fresh subprocess (thread pools are sized when the libraries
load, so the environment must be set before Python starts) with one of three
environments:

- ``default``: nothing set, i.e. ``FABPLACE_NUM_THREADS=auto`` (fabplace.threads: the
  pools get as many threads as there are idle CPUs when a stage starts);
- ``single``: ``OMP_NUM_THREADS=OPENBLAS_NUM_THREADS=MKL_NUM_THREADS=NUMBA_NUM_THREADS=1``;
- ``before``: ``FABPLACE_NUM_THREADS=off``, the libraries' own defaults (one thread per
  core in every pool), which is what fabplace did before fabplace.threads.

Stages (real data from ../shared/data, prepared once, untimed, into --cache):

- ``vocab``: ``Vocabulary(100).fit`` on the SIFT descriptors of lip6-outdoor frames 0:15
  (MiniBatchKMeans: k-means++ seeding = BLAS, mini-batch steps = OpenMP);
- ``encode``: ``encode_many`` of 10 corridor frames with the shipped models (OpenCV SIFT,
  exact quantisation = BLAS, colour and edge descriptors);
- ``tree``: ``ChowLiuTree().fit`` on the shipped training observations (460 x 1916 bits);
- ``compare``: ``evaluate_dataset`` on corridor (all 111 map frames, the first 20 queries)
  with precomputed observations (FAB-MAP likelihoods, thumbnail rescoring, geometric
  verification, metrics): ``fabplace evaluate`` minus encoding.

Mode ``loaded`` runs ``--load`` busy-loop processes (default: one per CPU) for the whole
mode; they stop by themselves at a deadline and are killed in ``finally``. Mode ``idle``
adds no load (other users of the machine may still load it: the idle CPUs measured before
each mode are recorded). A worker times every stage: one warm-up (JIT compilation, caches),
then the median of ``--repeats``; the table shows the median over ``--rounds`` workers per
environment, the order of environments alternating between rounds. Ratios are taken within
one mode (same load). Targets: loaded ``default / single <= 1.2``; idle ``default / before``
about 1.

``--cli`` also times the two commands of the original report under load, ``--rounds`` times per
environment in alternating order (median; ``--cli-only`` skips the library stages):
``fabplace vocab lip6-outdoor --frames 0:60 --n-words 500`` and ``fabplace evaluate corridor``.
"""
import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
LIP6 = DATA / "lip6-outdoor"
CORRIDOR = DATA / "corridor"
STAGES = ("vocab", "encode", "tree", "compare")
N_LIP6, N_WORDS, N_ENCODE, N_QUERIES = 15, 100, 10, 20
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "MKL_NUM_THREADS",
               "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMBA_NUM_THREADS",
               "FABPLACE_NUM_THREADS", "OMP_WAIT_POLICY")
ENVS = {
    "default": {},
    "single": {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "NUMBA_NUM_THREADS": "1"},
    "before": {"FABPLACE_NUM_THREADS": "off"},
}
# a busy loop that also stops when its parent (this script) is gone
BUSY = ("import os, time\nparent = os.getppid()\nend = time.time() + {seconds}\n"
        "while time.time() < end and os.getppid() == parent:\n    for _ in range(200000):\n        pass\n")


def env_for(name):
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    env.update(ENVS[name])
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# ----------------------------------------------------------------------------- data
def prepare(cache: Path) -> None:
    """Descriptors, corridor observations and features (untimed, reused when present)."""
    if (cache / "ready").exists():
        return
    from fabplace.datasets import load_dataset
    from fabplace.features import SiftExtractor
    from fabplace.images import read_image
    from fabplace.training import load_models

    cache.mkdir(parents=True, exist_ok=True)
    lip6 = sorted((LIP6 / "images").iterdir())[:N_LIP6]
    ext = SiftExtractor()
    np.save(cache / "lip6_sift.npy", np.concatenate([ext.extract(read_image(p)).descriptors for p in lip6]))
    ds = load_dataset(CORRIDOR)
    models = load_models()
    arrays = {}
    for side, images in (("map", ds.map_images), ("query", ds.query_images)):
        obs, feats = models.encoder.encode_many(images)
        arrays[f"{side}_obs"] = obs
        arrays[f"{side}_offsets"] = np.cumsum([0] + [f.n for f in feats]).astype(np.int64)
        arrays[f"{side}_kp"] = np.concatenate([f.keypoints for f in feats])
        arrays[f"{side}_desc"] = np.concatenate([f.descriptors for f in feats])
    np.savez(cache / "corridor.npz", **arrays)
    (cache / "ready").write_text("ok\n")


def _features(z, side):
    from fabplace.features import Features

    off, kp, desc = z[f"{side}_offsets"], z[f"{side}_kp"], z[f"{side}_desc"]  # each read once
    return [Features(kp[a:b], desc[a:b]) for a, b in zip(off[:-1], off[1:])]


# ----------------------------------------------------------------------------- worker
def worker(cache: Path, repeats: int) -> dict:
    """Time every stage in this process (environment set by the parent)."""
    import dataclasses

    from fabplace import threads
    from fabplace.chow_liu import ChowLiuTree
    from fabplace.config import resolve_config
    from fabplace.datasets import load_dataset
    from fabplace.evaluation.run import evaluate_dataset
    from fabplace.training import load_models
    from fabplace.vocabulary import Vocabulary

    desc = np.load(cache / "lip6_sift.npy")
    models = load_models()
    ds = load_dataset(CORRIDOR)
    frames = ds.map_images[:N_ENCODE]
    q = N_QUERIES
    ds = dataclasses.replace(ds, query_images=ds.query_images[:q], ground_truth=ds.ground_truth[:q])
    with np.load(cache / "corridor.npz", allow_pickle=False) as z:
        observed = (z["map_obs"], _features(z, "map"), z["query_obs"][:q], _features(z, "query")[:q])
    cfg = resolve_config()
    out = Path(tempfile.mkdtemp(prefix="bench_loaded_"))
    stages = {
        "vocab": lambda: Vocabulary(N_WORDS, random_state=0).fit(desc),
        "encode": lambda: models.encoder.encode_many(frames),
        "tree": lambda: ChowLiuTree().fit(models.training_observations),
        "compare": lambda: evaluate_dataset(ds, models, cfg, out, plots=False, observations=observed),
    }
    res = {"setting": str(threads.thread_setting()), "stages": {}}
    try:
        for name, fn in stages.items():
            fn()  # warm-up
            wall, cpu = [], []
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            res["stages"][name] = {"s": statistics.median(wall), "cpu_s": statistics.median(cpu),
                                   "auto_threads": threads.auto_threads()}
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return res


def run_worker(env_name, cache, repeats, timeout):
    cmd = [sys.executable, __file__, "--worker", str(cache), "--repeats", str(repeats)]
    p = subprocess.run(cmd, env=env_for(env_name), capture_output=True, text=True, timeout=timeout)
    if p.returncode:
        raise RuntimeError(f"worker {env_name} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def run_cli(env_name, timeout):
    """The two commands of the original report, wall time each (including start-up)."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_loaded_cli_") as tmp:
        cmds = {
            "cli vocab": ["vocab", str(LIP6), "--frames", "0:60", "--out", f"{tmp}/v.encoder.npz",
                          "--n-words", "500", "-q"],
            "cli evaluate": ["evaluate", str(CORRIDOR), "--out", f"{tmp}/c", "--no-plots", "-q"],
        }
        for name, args in cmds.items():
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "fabplace", *args], env=env_for(env_name), check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=timeout)
            out[name] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------- parent
def start_load(n, seconds):
    return [subprocess.Popen([sys.executable, "-c", BUSY.format(seconds=seconds)]) for _ in range(n)]


def stop_load(procs):
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def summarise(per_env):
    """{env: [worker results]} -> {stage: {env: median s, ratios}}."""
    table = {}
    for stage in STAGES:
        row = {}
        for env, runs in per_env.items():
            row[env] = statistics.median(r["stages"][stage]["s"] for r in runs)
            row[env + "_cpu"] = statistics.median(r["stages"][stage]["cpu_s"] for r in runs)
        if "single" in row:
            row["default_over_single"] = row["default"] / row["single"]
            if "before" in row:
                row["before_over_single"] = row["before"] / row["single"]
        if "before" in row:
            row["default_over_before"] = row["default"] / row["before"]
        row["auto_threads"] = sorted({r["stages"][stage]["auto_threads"] for r in per_env.get("default", [])
                                      if r["stages"][stage]["auto_threads"] is not None})
        table[stage] = row
    return table


def summarise_cli(cli_runs):
    """{env: [{command: s}]} -> {env: {command: median s}, "runs": ..., "default_over_single": ...}."""
    out = {env: {cmd: statistics.median(r[cmd] for r in runs) for cmd in runs[0]}
           for env, runs in cli_runs.items() if runs}
    if "default" in out and "single" in out:
        out["default_over_single"] = {cmd: out["default"][cmd] / out["single"][cmd] for cmd in out["default"]}
    out["runs"] = cli_runs
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--load", type=int, default=None, help="busy processes in mode loaded (default: CPUs)")
    ap.add_argument("--modes", default="loaded,idle")
    ap.add_argument("--cli", action="store_true", help="also time the two CLI commands under load "
                    "(--rounds times each, median)")
    ap.add_argument("--cli-only", action="store_true", help="with --cli: skip the library stages")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "fabplace_bench_loaded"))
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per worker")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(Path(args.worker), args.repeats)))
        return
    from fabplace.threads import available_cpus, idle_cpus

    cache = Path(args.cache)
    prepare(cache)
    n_cpu = available_cpus()
    n_load = n_cpu if args.load is None else args.load
    result = {"meta": {"python": platform.python_version(), "machine": platform.machine(), "cpus": n_cpu,
                       "busy_processes": n_load, "rounds": args.rounds, "repeats": args.repeats,
                       "envs": ENVS}, "modes": {}}
    t_start = time.perf_counter()
    for mode in args.modes.split(","):
        envs = ["default", "single", "before"]
        per_env = {e: [] for e in envs}
        procs = start_load(n_load, seconds=args.timeout * args.rounds * len(envs)) if mode == "loaded" else []
        try:
            time.sleep(0.5 if procs else 0.0)
            idle = idle_cpus(0.5)
            for r in range(0 if args.cli_only else args.rounds):
                for env in (envs if r % 2 == 0 else envs[::-1]):
                    per_env[env].append(run_worker(env, cache, args.repeats, args.timeout))
                    print(f"{mode} round {r} {env}: " + ", ".join(
                        f"{s} {v['s']:.2f}s" for s, v in per_env[env][-1]["stages"].items()), flush=True)
            cli = {}
            if args.cli and mode == "loaded":
                cli_runs = {e: [] for e in envs}
                for r in range(args.rounds):  # alternating order, as the stages
                    for env in (envs if r % 2 == 0 else envs[::-1]):
                        cli_runs[env].append(run_cli(env, args.timeout))
                        print(f"{mode} cli round {r} {env}: {cli_runs[env][-1]}", flush=True)
                cli = summarise_cli(cli_runs)
        finally:
            stop_load(procs)
        result["modes"][mode] = {"idle_cpus_at_start": idle,
                                 "stages": summarise(per_env) if not args.cli_only else {}, "cli": cli,
                                 "runs": per_env}
    result["meta"]["seconds"] = time.perf_counter() - t_start
    print(f"\n{'mode':7s} {'stage':8s} {'default':>8s} {'single':>8s} {'before':>8s}  default/single  "
          "before/single  default/before")
    for mode, m in result["modes"].items():
        for stage, row in m["stages"].items():
            print(f"{mode:7s} {stage:8s} {row['default']:8.3f} {row['single']:8.3f} {row['before']:8.3f}  "
                  f"{row['default_over_single']:14.2f}  {row['before_over_single']:13.2f}  "
                  f"{row['default_over_before']:14.2f}")
        for env, c in m["cli"].items():
            if env != "runs":
                print(f"{mode:7s} {env:8s} " + ", ".join(f"{k} {v:.2f}" for k, v in c.items()))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1)


if __name__ == "__main__":
    main()
