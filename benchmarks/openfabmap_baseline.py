"""openFABMAP's FAB-MAP 2.0 online loop, built from a checkout the user provides, timed on the
same inputs as fabplace in the same run (``bench_fabmap2_online.py --openfabmap-src DIR``).

Needs g++ and OpenCV's core headers (Debian: ``apt-get install g++ libopencv-core-dev``) and
a checkout of https://github.com/arrenglover/openfabmap (its ``src/fabmap.cpp`` and
``src/inference.cpp`` are compiled with ``-O3`` beside ``openfabmap/harness.cpp``). Nothing is
downloaded: without a checkout the benchmark keeps its stored figure.
"""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np

from fabplace.openfabmap_io import write_bow_descriptors, write_chow_liu_tree

HARNESS = Path(__file__).resolve().parent / "openfabmap" / "harness.cpp"


def build(src: Path, workdir: Path) -> Path:
    """Compile the harness against openFABMAP's sources in ``src``; returns the binary."""
    src = Path(src)
    need = [src / "src" / "fabmap.cpp", src / "src" / "inference.cpp", src / "include" / "fabmap.hpp"]
    missing = [str(p) for p in need if not p.is_file()]
    if missing:
        raise SystemExit(f"--openfabmap-src {src}: not an openFABMAP checkout (missing {', '.join(missing)})")
    gxx = shutil.which("g++")
    if gxx is None:
        raise SystemExit("--openfabmap-src needs g++ (Debian: apt-get install g++ libopencv-core-dev)")
    cflags = ["-I/usr/include/opencv4"]
    if shutil.which("pkg-config"):
        r = subprocess.run(["pkg-config", "--cflags", "opencv4"], capture_output=True, text=True)
        if r.returncode == 0 and r.stdout.strip():
            cflags = r.stdout.split()
    out = Path(workdir) / "openfabmap_harness"
    cmd = [gxx, "-O3", "-std=c++14", "-w", f"-I{src / 'include'}", *cflags, str(HARNESS),
           str(need[0]), str(need[1]), "-o", str(out), "-lopencv_core"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["?"])[-1]
        raise SystemExit(f"building the openFABMAP harness failed (OpenCV core headers installed? "
                         f"Debian: apt-get install libopencv-core-dev): {last}")
    return out


def write_inputs(workdir: Path, tree, Z, X) -> tuple[Path, Path, Path]:
    workdir = Path(workdir)
    return (write_chow_liu_tree(workdir / "tree.yml", tree), write_bow_descriptors(workdir / "train.yml", X),
            write_bow_descriptors(workdir / "test.yml", Z))


def run(binary: Path, inputs, *, p_obs_given_exists: float, p_obs_given_absent: float, repeats: int,
        sampled: bool = True, dump: Path | None = None) -> list[float]:
    """Per-frame mean ms of each of ``repeats`` fresh runs over all frames."""
    cmd = [str(binary), *map(str, inputs), repr(p_obs_given_exists), repr(p_obs_given_absent),
           str(int(repeats)), "1" if sampled else "0"] + ([str(dump)] if dump else [])
    r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return [float(v) for v in json.loads(r.stdout)["per_frame_ms"]]


def agreement(dump: Path, log_likelihood: np.ndarray, smoothing: float) -> dict:
    """openFABMAP's per-frame best image and posteriors against fabplace's rows.

    ``log_likelihood`` is ``compare_sequence``'s (n_frames, 1 + n_frames) matrix (row i: the
    new place, then frames 0..i-1).
    """
    from fabplace.posterior import posterior

    d = np.loadtxt(dump, ndmin=2)
    same, p_err, new_err = 0, 0.0, 0.0
    n = min(len(d), log_likelihood.shape[0])
    for i in range(1, n):
        p = posterior(log_likelihood[i, : i + 1], smoothing=smoothing)
        best = int(np.argmax(p[1:]))
        same += best == int(d[i, 0])
        p_err = max(p_err, abs(float(p[1 + best]) - float(d[i, 1])))
        new_err = max(new_err, abs(float(p[0]) - float(d[i, 2])))
    return {"best_place_agreement": same / max(n - 1, 1), "max_abs_posterior_difference": p_err,
            "max_abs_new_place_difference": new_err}
