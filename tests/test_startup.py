"""Fast start: numba's disk cache for fabplace's kernels, and no heavy imports on start-up.

Every check runs in a fresh subprocess: the cache folder is chosen when the kernels are
defined (at import), and ``sys.modules`` must start empty. No wall-clock assertions: the
checks are on which files exist, which modules are loaded and numba's own cache counters.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO_IMAGES = ROOT / "fabplace" / "data" / "demo" / "images"

# Runs kernels of three modules (serial and parallel variants of one Python function, a kernel
# calling a numba intrinsic, a decorator-form kernel) and prints their results as raw bytes
# and numba's cache counters. The parallel variants run first: if both variants shared one
# cache entry, the serial one would load the parallel machine code (a cache hit in the
# first process).
KERNEL_SCRIPT = r"""
import json, logging, sys
import numpy as np
logging.basicConfig(level=logging.DEBUG, stream=sys.stderr, format="LOG %(name)s: %(message)s")
from fabplace._kernels import hamming, likelihood, sequence

rng = np.random.default_rng(0)
V, n_places = 40, 7
Z = (rng.random((3, V)) < 0.3).astype(np.uint8)
parent = np.concatenate([[0], rng.integers(0, np.arange(1, V))]).astype(np.int64)
tables = rng.uniform(0.01, 0.99, (V, 2, 2, 2))
models = rng.uniform(0.01, 0.99, (n_places, V))
X = rng.integers(0, np.iinfo(np.uint64).max, (30, 4), dtype=np.uint64, endpoint=True)
C = X[:6] ^ rng.integers(0, 1 << 20, (6, 4), dtype=np.uint64)
kernels = {
    "ll_parallel": likelihood._log_likelihood_parallel,
    "ll_serial": likelihood._log_likelihood_serial,
    "nearest_parallel": hamming._hamming_nearest_parallel,
    "nearest_serial": hamming._hamming_nearest,
    "abs_sums": sequence._abs_sums,
}
results = {}
results["ll_parallel"] = kernels["ll_parallel"](Z, parent, tables, models)
results["ll_serial"] = kernels["ll_serial"](Z, parent, tables, models)
for name in ("nearest_parallel", "nearest_serial"):
    labels, dists = np.empty(30, np.int64), np.empty(30, np.int64)
    kernels[name](X, C, labels, dists)
    results[name] = np.concatenate([labels, dists])
results["abs_sums"] = kernels["abs_sums"](rng.standard_normal((5, 6)))
stats = {n: {"path": k.stats.cache_path, "hits": sum(k.stats.cache_hits.values()),
             "misses": sum(k.stats.cache_misses.values())} for n, k in kernels.items()}
print(json.dumps({"results": {n: np.ascontiguousarray(v).tobytes().hex() for n, v in results.items()},
                  "stats": stats}))
"""

HEAVY = ("sklearn", "matplotlib", "cv2", "scipy", "numba", "networkx", "joblib")


def _env(**set_vars) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("FABPLACE_CACHE_DIR", "NUMBA_CACHE_DIR", "NUMBA_CACHE_LOCATOR_CLASSES",
                        "NUMBA_DISABLE_JIT", "MPLBACKEND")}
    env.update({k: str(v) for k, v in set_vars.items()})
    return env


def _python(code: str, env: dict, cwd=None) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _run_kernels(env: dict) -> tuple[dict, str]:
    done = _python(KERNEL_SCRIPT, env)
    return json.loads(done.stdout.strip().splitlines()[-1]), done.stderr


def _cache_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc"))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Kernel results compiled without any cache (the fallback), to compare against."""
    blocker = tmp_path_factory.mktemp("blocker") / "a_file"
    blocker.write_text("not a folder")
    out, log = _run_kernels(_env(FABPLACE_CACHE_DIR=blocker / "cache"))
    return out, log, blocker


def test_cache_dir_receives_cache_files_and_second_process_loads_them(tmp_path, reference):
    cache = tmp_path / "numba-cache"
    first, _ = _run_kernels(_env(FABPLACE_CACHE_DIR=cache))
    files = _cache_files(cache)
    assert any(p.suffix == ".nbi" for p in files) and any(p.suffix == ".nbc" for p in files), files
    for name, s in first["stats"].items():
        # every kernel is cached in FABPLACE_CACHE_DIR and was compiled (a miss) in process 1:
        # in particular the serial variants did not load the parallel variants' entries
        assert s["path"] is not None and Path(s["path"]).resolve().is_relative_to(cache.resolve()), (name, s)
        assert s["misses"] == 1 and s["hits"] == 0, (name, s)
    # one index per kernel variant: serial and parallel compiled from one function have their own
    indexes = [p.name.split("-")[0] for p in files if p.suffix == ".nbi"]
    for stem in ("likelihood._log_likelihood__", "hamming._hamming_nearest__"):
        variants = sorted(n[len(stem):].split("_")[0] for n in indexes if n.startswith(stem))
        assert variants == ["parallel", "serial"], (stem, indexes)

    # another thread count than the first process (cached parallel code must not depend on it)
    second, _ = _run_kernels(_env(FABPLACE_CACHE_DIR=cache, NUMBA_NUM_THREADS=3))
    for name, s in second["stats"].items():
        assert s["hits"] == 1 and s["misses"] == 0, (name, s)  # loaded, not recompiled
    assert second["results"] == first["results"]  # bit for bit
    assert first["results"] == reference[0]["results"]  # and the same as uncached kernels
    # sanity of the comparison itself: the two likelihood variants agree, the two inputs differ
    assert first["results"]["ll_serial"] == first["results"]["ll_parallel"]
    assert first["results"]["nearest_serial"] == first["results"]["nearest_parallel"]


def test_unwritable_cache_dir_falls_back_to_uncached_kernels(reference):
    out, log, blocker = reference
    for name, s in out["stats"].items():
        assert s["path"] is None and s["hits"] == 0 and s["misses"] == 1, (name, s)
    assert not (blocker.parent / "cache").exists() and blocker.is_file()
    fallback = [line for line in log.splitlines() if "without a cache" in line]
    assert len(fallback) == 1 and "FABPLACE_CACHE_DIR" in fallback[0] and "LOG fabplace._kernels" in fallback[0], log
    assert "Traceback" not in log and "Error" not in log


def test_cache_off_compiles_in_every_process(tmp_path, reference, monkeypatch):
    monkeypatch.chdir(tmp_path)  # "off" is a switch, not a folder name relative to the cwd
    out, log = _run_kernels(_env(FABPLACE_CACHE_DIR="off"))
    for name, s in out["stats"].items():
        assert s["path"] is None and s["misses"] == 1, (name, s)
    assert out["results"] == reference[0]["results"]
    assert sum("without a cache" in line and "FABPLACE_CACHE_DIR=off" in line for line in log.splitlines()) == 1, log
    assert not (tmp_path / "off").exists()


def test_no_usable_cache_locator_falls_back_to_uncached_kernels(reference):
    """numba raises RuntimeError at definition when none of its locators works (here: only the
    IPython locator is allowed, which refuses a plain file): kernels still run, uncached."""
    numba_config = _python("import numba, json; print(json.dumps(hasattr(numba.config, 'CACHE_LOCATOR_CLASSES')))",
                           _env())
    if not json.loads(numba_config.stdout):
        pytest.skip("this numba has no NUMBA_CACHE_LOCATOR_CLASSES")
    out, log = _run_kernels(_env(NUMBA_CACHE_LOCATOR_CLASSES="IPythonCacheLocator"))
    for name, s in out["stats"].items():
        assert s["path"] is None, (name, s)
    assert out["results"] == reference[0]["results"]
    assert sum("without a cache" in line and "no locator" in line for line in log.splitlines()) == 1, log


def test_cache_entry_is_not_reused_after_the_source_changes(tmp_path):
    """numba keys the cache on the source file's content hash: an edited kernel recompiles.

    A copy of the package is edited (a kernel returns 1 more) so the real sources stay untouched.
    """
    pkg = tmp_path / "src" / "fabplace"
    shutil.copytree(ROOT / "fabplace", pkg, ignore=shutil.ignore_patterns("__pycache__", "data"))
    cache = tmp_path / "cache"
    code = ("import json, numpy as np\n"
            "from fabplace._kernels import sequence\n"
            "assert sequence.__file__.startswith(%r), sequence.__file__\n"
            "k = sequence._abs_sums\n"
            "v = k(np.ones((2, 3)))\n"
            "print(json.dumps({'v': v.tolist(), 'hits': sum(k.stats.cache_hits.values())}))\n")
    code = code % str(pkg)  # the edited copy, not the installed package, must be imported
    env = _env(FABPLACE_CACHE_DIR=cache, PYTHONPATH=tmp_path / "src")

    def run():
        return json.loads(_python(code, env, cwd=tmp_path).stdout.strip().splitlines()[-1])

    assert run() == {"v": [3.0, 3.0], "hits": 0}
    assert run() == {"v": [3.0, 3.0], "hits": 1}
    src = pkg / "_kernels" / "sequence.py"
    text = src.read_text()
    assert "        out[i] = t\n" in text
    src.write_text(text.replace("        out[i] = t\n", "        out[i] = t + 1.0\n", 1))
    assert run() == {"v": [4.0, 4.0], "hits": 0}  # recompiled from the new source, not the old entry


def test_kernels_call_only_kernels_of_their_own_file():
    """numba's cache sees only the kernel's own source file: a kernel that called a kernel of
    another file would keep the old callee's machine code after that file changed. So each
    kernel module takes nothing from its siblings but ``jit``, and reads no environment."""
    import ast

    for src in sorted((ROOT / "fabplace" / "_kernels").glob("*.py")):
        if src.name == "__init__.py":
            continue
        tree = ast.parse(src.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                assert node.module is None and [a.name for a in node.names] == ["jit"], (src.name, ast.dump(node))
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("fabplace"):
                raise AssertionError(f"{src.name} imports {node.module}")
        assert "environ" not in src.read_text() and "getenv" not in src.read_text(), src.name


def _heavy_after(statement: str) -> list[str]:
    code = ("import contextlib, io, json, sys\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            f"        {statement}\n"
            "    except SystemExit:\n"
            "        pass\n"
            f"print(json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))\n")
    return json.loads(_python(code, _env()).stdout.strip().splitlines()[-1])


def test_import_fabplace_loads_no_heavy_library():
    assert _heavy_after("import fabplace") == []


def test_help_loads_no_heavy_library():
    assert _heavy_after("from fabplace.cli import main; main(['--help'])") == []
    assert _heavy_after("from fabplace.cli import main; main(['query', '--help'])") == []


def test_import_fabmap_loads_no_plotting_or_image_library():
    assert not {"matplotlib", "cv2", "networkx"} & set(_heavy_after("import fabplace.fabmap"))


def test_import_fabmap_loads_no_sklearn():
    # the estimators' base is fabplace.estimator, not sklearn.base (1-5 s to import here)
    loaded = _heavy_after("import fabplace.fabmap")
    assert "numba" in loaded  # the statement really imported the map module
    assert "sklearn" not in loaded


def test_loading_the_shipped_models_loads_no_sklearn():
    loaded = _heavy_after("from fabplace.training import load_models; "
                          "assert load_models().tree.n_words_ > 0")
    assert "numba" in loaded and "sklearn" not in loaded


@pytest.fixture(scope="module")
def demo_map(tmp_path_factory):
    """A map from 4 demo frames (``fabplace run`` with the shipped models)."""
    root = tmp_path_factory.mktemp("demo_map")
    images = root / "images"
    images.mkdir()
    for p in sorted(DEMO_IMAGES.glob("*.png"))[:4]:
        shutil.copy(p, images / p.name)
    done = subprocess.run([sys.executable, "-m", "fabplace", "run", str(images), "--out", str(root / "run"), "-q"],
                          env=_env(FABPLACE_CACHE_DIR=root / "cache_build"), capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return root / "run" / "map.npz", images / sorted(os.listdir(images))[1]


def test_second_query_reads_the_cache_and_answers_the_same(tmp_path, demo_map):
    map_path, image = demo_map
    cache = tmp_path / "cache"
    argv = [sys.executable, "-m", "fabplace", "query", "--map", str(map_path), str(image)]

    def query():
        done = subprocess.run(argv, env=_env(FABPLACE_CACHE_DIR=cache), capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        return done.stdout

    first = query()
    n_files = len(_cache_files(cache))
    assert n_files > 0
    second = query()
    assert second == first and json.loads(first)["best"]
    assert len(_cache_files(cache)) == n_files  # nothing recompiled, nothing new written


def test_query_loads_no_plotting_library(demo_map):
    map_path, image = demo_map
    loaded = _heavy_after(f"from fabplace.cli import main; main(['query', '--map', {str(map_path)!r}, "
                          f"{str(image)!r}])")
    assert "cv2" in loaded and "numba" in loaded  # the statement really ran the query
    assert "matplotlib" not in loaded and "networkx" not in loaded


def test_query_loads_no_sklearn_and_no_clustering(demo_map):
    """scikit-learn stays in the functions that fit (k-means, spectral clustering): a query
    loads neither it nor fabplace.clustering, whose classes still subclass BaseEstimator."""
    map_path, image = demo_map
    code = ("import contextlib, io, json, sys\n"
            "from fabplace.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
            f"    main(['query', '--map', {str(map_path)!r}, {str(image)!r}])\n"
            "mods = [m for m in sys.modules\n"
            "        if m.split('.')[0] == 'sklearn' or m.startswith('fabplace.clustering')]\n"
            "print(json.dumps({'best': json.loads(out.getvalue())['best'], 'modules': mods}))\n")
    done = json.loads(_python(code, _env()).stdout.strip().splitlines()[-1])
    assert done["best"]  # the query answered
    assert done["modules"] == []
