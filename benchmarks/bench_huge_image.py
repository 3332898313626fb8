"""Time and peak memory of one huge JPEG through the default encoder, with and without the bound.

    python benchmarks/bench_huge_image.py [--json benchmarks/results/huge_image.json]
                                          [--size 8000x6000] [--sides 0,1600] [--timeout 300]

A synthetic photograph-like JPEG (the shipped lip6 demo frames, tiled at their own size
and one enlarged over the whole picture, so SIFT finds keypoints at every octave) is
written to a temporary folder. Each working-resolution bound (``--sides``; 0 =
no bound, today's "before") is measured in a fresh subprocess, so that its peak resident
memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) is its own: the shipped default
models (bow+colour+edge) encode the file from its path (decode + resize + SIFT + words +
colour and edge histograms). The process's peak before encoding (imports, models) is
reported beside it. A bound whose expected peak (about 240 bytes per working pixel, plus
the baseline) does not fit in the available memory is not run and is recorded as skipped;
every child is killed after ``--timeout`` seconds.
"""
import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# measured: OpenCV SIFT on an unbounded 48 MP image peaks near 240 bytes per input pixel
BYTES_PER_PIXEL = 240


def _rss_mb() -> float:
    # ru_maxrss is in kilobytes on Linux (bytes on macOS)
    scale = 1.0 if sys.platform != "darwin" else 1.0 / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 1024


def child(path: str, max_side: int) -> dict:
    """Encode ``path`` once with the default models at ``max_side`` (runs in the subprocess)."""
    from fabplace.training import load_models

    models = load_models()
    enc = models.encoder
    enc.max_side = max_side
    baseline = _rss_mb()
    t0 = time.perf_counter()
    obs, img, info = enc.encode_image(path)
    seconds = time.perf_counter() - t0
    return {
        "max_side": max_side, "seconds": seconds, "peak_rss_mb": _rss_mb(), "baseline_rss_mb": baseline,
        "stored_shape": list(info.original_shape), "working_shape": list(info.shape),
        "jpeg_decode_reduction": info.decode_reduction, "n_keypoints": int(obs.features.n),
        "n_words_seen": int(obs.words.size), "preset": enc.preset,
    }


def _available_mb() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("inf")


def make_jpeg(path: Path, h: int, w: int) -> Path:
    """Write a photograph-like JPEG (quality 90) from the shipped lip6 demo frames.

    Half a frame enlarged to the whole picture (coarse structure), half the frames tiled at
    their own size (fine structure), so real image statistics occur at every scale.
    """
    import cv2

    frames = [cv2.imread(str(p)) for p in sorted((ROOT / "fabplace" / "data" / "demo" / "images").iterdir())]
    fh, fw = frames[0].shape[:2]
    rows = []
    k = 0
    for _ in range(-(-h // fh)):
        row = []
        for _ in range(-(-w // fw)):
            row.append(frames[k % len(frames)])
            k += 1
        rows.append(np.hstack(row))
    tiled = np.vstack(rows)[:h, :w]
    coarse = cv2.resize(frames[0], (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.addWeighted(coarse, 0.5, tiled, 0.5, 0.0)
    del tiled, coarse
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 90]):
        raise RuntimeError(f"could not write {path}")
    return path


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here (e.g. benchmarks/results/huge_image.json)")
    ap.add_argument("--size", default="8000x6000", help="W x H of the synthetic JPEG (default 8000x6000)")
    ap.add_argument("--sides", default="0,1600",
                    help="comma-separated max_side values to measure (0 = no bound; default 0,1600)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per measurement (default 300)")
    ap.add_argument("--child", nargs=2, metavar=("PATH", "MAX_SIDE"), help=argparse.SUPPRESS)
    ap.add_argument("--make", nargs=3, metavar=("PATH", "W", "H"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]))))
        return
    if args.make:
        make_jpeg(Path(args.make[0]), int(args.make[2]), int(args.make[1]))
        return
    w, h = (int(v) for v in args.size.lower().split("x"))
    sides = [int(s) for s in args.sides.split(",")]
    rows = []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "huge.jpg"
        t0 = time.perf_counter()
        # in a subprocess too: a child's ru_maxrss starts from its parent's peak at the fork,
        # so this process must never hold a big image itself
        subprocess.run([sys.executable, str(Path(__file__).resolve()), "--make", str(path), str(w), str(h)],
                       env=env, check=True, timeout=args.timeout)
        print(f"synthetic {w}x{h} JPEG, {path.stat().st_size / 1e6:.1f} MB, written in "
              f"{time.perf_counter() - t0:.1f} s")
        for side in sides:
            px = (w * h) if side == 0 or max(w, h) <= side else side * side * min(w, h) / max(w, h)
            need = px * BYTES_PER_PIXEL / 2**20 + 500
            avail = _available_mb()
            if need > 0.8 * avail:
                row = {"max_side": side, "skipped": f"needs about {need:.0f} MB, {avail:.0f} MB available"}
                print(f"max_side {side}: skipped ({row['skipped']})")
                rows.append(row)
                continue
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(path), str(side)]
            try:
                res = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=env,
                                     check=False)
            except subprocess.TimeoutExpired:
                rows.append({"max_side": side, "skipped": f"timed out after {args.timeout:.0f} s"})
                print(f"max_side {side}: timed out")
                continue
            if res.returncode != 0:
                raise RuntimeError(f"max_side {side} failed:\n{res.stderr[-2000:]}")
            row = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"max_side {side or 'off':>5}: {row['seconds']:6.2f} s, peak RSS {row['peak_rss_mb']:7.0f} MB "
                  f"(models loaded: {row['baseline_rss_mb']:.0f} MB), working {row['working_shape']}, "
                  f"1/{row['jpeg_decode_reduction']} JPEG decode, {row['n_keypoints']} keypoints")
    result = {
        "benchmark": "one synthetic JPEG through the default encoder (fabplace.training.load_models())",
        "image": f"{w}x{h}", "machine": platform.machine(), "python": platform.python_version(),
        "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
        "parent_peak_rss_mb": _rss_mb(), "rows": rows,
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
