"""Start-up time of fabplace processes: imports, ``--help``, first and second ``fabplace query``.

    python benchmarks/bench_startup.py [--json benchmarks/results/startup.json] [--repeats 5]
                                       [--compare OLD.json]

About 2 minutes on 2 idle cores (one ``fabplace run`` over the 48 demo images to build the
map, then ~10 short processes per repeat). Every measurement is a fresh Python process, as a
user's command is; the table gives the median wall time (and the median CPU time, user + sys,
which a loaded machine distorts less) over ``--repeats``:

- ``python``: ``python -c pass``, the floor every command pays;
- ``import_fabplace``: ``import fabplace`` (lazy re-exports: loads no numpy, numba or OpenCV);
- ``import_fabmap``: ``import fabplace.fabmap``;
- ``help``: ``fabplace --help``;
- ``query_first``: ``fabplace query`` on the demo map with a new, empty numba cache folder
  (``FABPLACE_CACHE_DIR``), so its kernels compile: the first query after installing;
- ``query_second``: the same query again, same cache folder: kernels load from the cache.
  Target: <= 2 s wall on this machine;
- ``query_uncached``: the same query with ``FABPLACE_CACHE_DIR`` set to a folder that cannot
  exist (a path below a regular file), so caching falls back to compiling in every process:
  what every query cost before the cache.

The map is built once from ``fabplace/data/demo`` with the shipped models:
``fabplace run fabplace/data/demo/images --out OUT``; the query image is demo frame 3. The
output of every query must be byte-identical to the first one (cached kernels give the same
numbers); the script stops if not. ``heavy_modules`` lists which heavy libraries each command
imports (``sys.modules`` after running it in-process), with ``-X importtime``'s cumulative
import time of each, from one extra run. ``--compare OLD.json`` (an earlier ``--json`` output)
prints each median next to the earlier one and stores the earlier figures as ``previous``.
"""
from __future__ import annotations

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

ROOT = Path(__file__).resolve().parents[1]
DEMO_IMAGES = ROOT / "fabplace" / "data" / "demo" / "images"
QUERY_IMAGE = "outdoor_kennedylong_000003.png"
HEAVY = ("numpy", "numba", "cv2", "sklearn", "matplotlib", "networkx", "joblib", "scipy.sparse",
         "scipy.special", "scipy.stats", "scipy.optimize", "scipy.spatial", "scipy.fft",
         "scipy.linalg")


def timed(argv, env) -> tuple[float, float, bytes]:
    """Wall and CPU (user + sys) seconds of one child process, and its stdout."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, argv))} failed ({done.returncode}):\n"
                         f"{done.stderr.decode(errors='replace')[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, done.stdout


def environment(cache_dir) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("FABPLACE_CACHE_DIR", "NUMBA_CACHE_DIR")}
    env["FABPLACE_CACHE_DIR"] = str(cache_dir)
    return env


def heavy_modules(statement: str, env) -> dict:
    """``{module: cumulative import ms}`` of the heavy libraries that ``statement`` imports."""
    code = ("import contextlib, io, json, sys\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            f"        {statement}\n"
            "    except SystemExit:\n"
            "        pass\n"
            f"print(json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", code], env=env, capture_output=True,
                         text=True, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    cumulative = {}
    for line in out.stderr.splitlines():  # "import time: self | cumulative | name" (the first wins)
        parts = line.split("|")
        if line.startswith("import time:") and len(parts) == 3 and parts[2].strip() in loaded:
            name = parts[2].strip()
            if name not in cumulative and parts[1].strip().isdigit():
                cumulative[name] = round(int(parts[1]) / 1e3, 1)
    return {m: cumulative.get(m) for m in loaded}


def previous_medians(path) -> dict:
    """The medians (``wall_s``, ``cpu_s``: ``{command: s}``), heavy modules and load of an
    earlier ``--json`` output."""
    with open(path) as fh:
        old = json.load(fh)
    return {"wall_s": {r["command"]: r["wall_s"] for r in old["rows"]},
            "cpu_s": {r["command"]: r["cpu_s"] for r in old["rows"]},
            "heavy_modules": old.get("heavy_modules"), "loadavg_before": old["meta"].get("loadavg_before")}


def cli(argv) -> str:
    """The statement that runs ``fabplace ARGV`` in-process."""
    return f"__import__('fabplace.cli').cli.main({list(argv)!r})"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--compare", metavar="OLD_JSON", help="an earlier --json output to compare with")
    args = ap.parse_args()
    # read now: OLD_JSON may be the file --json is about to overwrite
    args.previous = previous_medians(args.compare) if args.compare else None
    with tempfile.TemporaryDirectory(prefix="fabplace_bench_startup_") as tmp:
        run(args, Path(tmp))


def run(args, work: Path) -> None:
    py = sys.executable
    blocker = work / "not_a_folder"
    blocker.write_text("a regular file: no cache folder can be made below it\n")
    build_cache = work / "cache_build"
    t0 = time.perf_counter()
    timed([py, "-m", "fabplace", "run", str(DEMO_IMAGES), "--out", str(work / "run"), "-q"],
          environment(build_cache))
    print(f"map built in {time.perf_counter() - t0:.1f} s ({work / 'run' / 'map.npz'})", flush=True)
    query = ["query", "--map", str(work / "run" / "map.npz"), str(DEMO_IMAGES / QUERY_IMAGE)]
    commands = {
        "python": ([py, "-c", "pass"], None),
        "import_fabplace": ([py, "-c", "import fabplace"], None),
        "import_fabmap": ([py, "-c", "import fabplace.fabmap"], None),
        "help": ([py, "-m", "fabplace", "--help"], None),
        "query_first": ([py, "-m", "fabplace", *query], "fresh"),
        "query_second": ([py, "-m", "fabplace", *query], "same"),
        "query_uncached": ([py, "-m", "fabplace", *query], blocker / "cache"),
    }
    times = {name: {"wall": [], "cpu": []} for name in commands}
    reference = None
    load_before = os.getloadavg()
    for r in range(args.repeats):
        fresh = work / f"cache_{r}"  # empty: query_first compiles, query_second reuses it
        for name, (argv, cache) in commands.items():
            cache_dir = fresh if cache in ("fresh", "same") else (cache or build_cache)
            wall, cpu, out = timed(argv, environment(cache_dir))
            times[name]["wall"].append(wall)
            times[name]["cpu"].append(cpu)
            if name.startswith("query"):
                if reference is None:
                    reference = out
                elif out != reference:
                    raise SystemExit(f"{name} (repeat {r}) printed a different answer than the first query")
        print(f"repeat {r}: " + ", ".join(f"{n} {t['wall'][-1]:.2f}s" for n, t in times.items()), flush=True)
    n_cache_files = sum(1 for p in (work / "cache_0").rglob("*") if p.suffix in (".nbi", ".nbc"))
    heavy = {
        "import_fabplace": heavy_modules("import fabplace", environment(build_cache)),
        "import_fabmap": heavy_modules("import fabplace.fabmap", environment(build_cache)),
        "help": heavy_modules(cli(["--help"]), environment(build_cache)),
        "query": heavy_modules(cli(query), environment(work / "cache_0")),
    }
    rows = []
    for name, t in times.items():
        rows.append({"command": name, "wall_s": statistics.median(t["wall"]), "cpu_s": statistics.median(t["cpu"]),
                     "wall_s_all": [round(x, 3) for x in t["wall"]]})
        line = f"{name:15s} wall {rows[-1]['wall_s']:6.2f} s   cpu {rows[-1]['cpu_s']:6.2f} s"
        if args.previous and name in args.previous["wall_s"]:
            line += (f"   (before: wall {args.previous['wall_s'][name]:6.2f} s, "
                     f"cpu {args.previous['cpu_s'][name]:6.2f} s)")
        print(line, flush=True)
    for name, mods in heavy.items():
        print(f"heavy modules, {name}: {mods}")
    second = next(r for r in rows if r["command"] == "query_second")["wall_s"]
    print(f"second query {second:.2f} s (target <= 2 s); {n_cache_files} numba cache files per cache folder")
    if args.json:
        import numba
        import numpy
        import sklearn

        from fabplace.threads import available_cpus

        meta = {"python": platform.python_version(), "machine": platform.machine(), "cpus": available_cpus(),
                "numba": numba.__version__, "numpy": numpy.__version__, "sklearn": sklearn.__version__,
                "repeats": args.repeats, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                "query_image": QUERY_IMAGE, "numba_cache_files": n_cache_files,
                "answers_identical": True}
        with open(args.json, "w") as fh:
            out = {"meta": meta, "rows": rows, "heavy_modules": heavy, "target_second_query_s": 2.0}
            if args.previous:
                out["previous"] = args.previous
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
