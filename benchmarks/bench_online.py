"""End-to-end frames per second of online loop closure on lip6-outdoor images, 1 core.

Per frame: local features (ORB or SIFT) -> nearest words -> FAB-MAP posterior over the map
(FAB-MAP 1.0 exact kernel, or FAB-MAP 2.0 top-k + normaliser) -> geometric verification of the
best candidates (the detector's default: top 5, RANSAC fundamental matrix; "lazy": only a
candidate already above the acceptance threshold, same accepted loops; "off": none) -> add
the frame.

Maps of 1k and 10k places: lip6 has 1063 frames, so the map is first filled with places made
from real encoded lip6 observations (each a random frame's words, every word kept with
probability 0.8), their features kept for verification; then the first ``--frames`` real frames
are processed by a :class:`~fabplace.loop_closure.LoopClosureDetector` and timed. Image decoding
is excluded (frames are read once beforehand). Prints a table and optionally writes JSON:

    python benchmarks/bench_online.py [--json out.json] [--frames 100] [--quick]

``--quick`` runs 1k places only. The ORB vocabulary (1000 words, k-majority) and its tree are
trained here on frames 0-299 (a few seconds); SIFT uses the shipped words-only bundle.
"""
import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import cv2
import numba
import numpy as np

from fabplace.chow_liu import ChowLiuTree
from fabplace.encoder import ObservationEncoder
from fabplace.evaluation.protocol import build_detector, build_fabmap
from fabplace.config import resolve_config
from fabplace.features import OrbExtractor
from fabplace.images import read_image
from fabplace.training import load_models
from fabplace.vocabulary import Vocabulary

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "lip6-outdoor" / "images"


def orb_encoder(images):
    ext = OrbExtractor()
    desc = np.concatenate([ext.extract(im).descriptors for im in images[:300:3]])
    vocab = Vocabulary(n_words=1000, random_state=0).fit(desc)
    enc = ObservationEncoder(ext, vocab)
    X = np.stack([enc.encode(im).bits for im in images[:300]])
    return enc, ChowLiuTree().fit(X)


def run(encoder, tree, images, variant, n_places, n_frames, rng, gv="on"):
    cfg = resolve_config([f"fabmap.variant={variant}",
                          f"loop_closure.geometric_verification={gv != 'off'}",
                          f"loop_closure.lazy_verification={gv == 'lazy'}"])
    fabmap = build_fabmap(tree, cfg)
    det = build_detector(fabmap, cfg)
    # filler places from real observations (features of the source frame kept for GV)
    pool = [encoder.encode(im) for im in images[n_frames: n_frames + 300]]
    bits = np.stack([o.bits for o in pool])
    src = rng.integers(0, len(pool), n_places)
    filler = bits[src] & (rng.random((n_places, bits.shape[1])) < 0.8).astype(np.uint8)
    det.add_places(filler, features=[pool[i].features for i in src] if gv != "off" else None,
                   frame_ids=list(range(-n_places, 0)))
    t_enc, t_inf, t_all = [], [], []
    for i in range(n_frames):
        t0 = time.perf_counter()
        obs = encoder.encode(images[i])
        t1 = time.perf_counter()
        res = det.process(obs.bits, features=obs.features if gv != "off" else None, frame_id=i)
        t2 = time.perf_counter()
        t_enc.append(t1 - t0)
        t_inf.append(res.inference_ms / 1e3)
        t_all.append(t2 - t0)
    warm = slice(5, None)  # the first frames pay numba compilation
    med = statistics.median(t_all[warm])
    return {
        "variant": variant, "n_places": n_places, "frames": n_frames, "geometric_verification": gv,
        "encode_ms": 1e3 * statistics.median(t_enc[warm]),
        "fabmap_ms": 1e3 * statistics.median(t_inf[warm]),
        "frame_ms": 1e3 * med, "fps": 1.0 / med,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--quick", action="store_true", help="1k places only")
    args = ap.parse_args()
    if not DATA.exists():
        raise SystemExit(f"needs the lip6-outdoor images at {DATA}")
    numba.set_num_threads(1)
    cv2.setNumThreads(1)
    images = [read_image(p) for p in sorted(DATA.iterdir())[:args.frames + 300]]
    bow = load_models(name="bow")
    setups = {"orb": orb_encoder(images), "sift": (bow.encoder, bow.tree)}
    rows = []
    for feat, (enc, tree) in setups.items():
        for n in ([1000] if args.quick else [1000, 10000]):
            for variant, gv in (("fabmap1", "on"), ("fabmap2", "on"), ("fabmap2", "lazy"), ("fabmap2", "off")):
                row = run(enc, tree, images, variant, n, args.frames, np.random.default_rng(n), gv)
                row["features"] = feat
                row["n_words"] = int(tree.n_words_)
                rows.append(row)
                print(f"{feat:4s} {variant:8s} GV {gv:4s} {n:6d} places: {row['fps']:6.1f} frames/s "
                      f"({row['frame_ms']:.1f} ms/frame: encode {row['encode_ms']:.1f} ms, FAB-MAP "
                      f"{row['fabmap_ms']:.2f} ms, the rest geometric verification + bookkeeping)",
                      flush=True)
    if args.json:
        meta = {"python": platform.python_version(), "machine": platform.machine(), "threads": 1,
                "frames": args.frames, "images": "lip6-outdoor 240x192"}
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
