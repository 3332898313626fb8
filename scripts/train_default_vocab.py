"""Recipe of the shipped models in vocab/: ``bow.*`` (visual words only) and ``default.*``
(the same words followed by colour- and edge-histogram bits, preset bow+colour+edge).

SIFT (OpenCV defaults, no cap on the number of keypoints), 1500 words by MiniBatchKMeans
(seed 0, at most 200k descriptors); colour (RGB+HSL, 4 bins) and MPEG-7 edge histograms
binarised by training quantiles (one-hot, K=4); a Chow-Liu tree over each bundle's bits
(openFABMAP smoothing 0.98 n/t + 0.01). Everything is trained on lip6-outdoor frames
0-459: the part of the traverse before the first revisit (frame 460), the protocol the
peers of the core issue used.

    python scripts/train_default_vocab.py [--data ../shared/data] [--out vocab]
"""
import argparse
import json
import time
from pathlib import Path

from fabplace.datasets import load_dataset
from fabplace.training import extend_models, save_models, train_models

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "vocab"))
    ap.add_argument("--observations", default="bow+colour+edge", help="preset of the default bundle")
    ap.add_argument("--n-words", type=int, default=1500)
    ap.add_argument("--frames", default="0:460")
    ap.add_argument("--extractor", default="sift")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ds = load_dataset(Path(args.data) / "lip6-outdoor")
    a, b = (int(x) for x in args.frames.split(":"))
    images = ds.map_images[a:b]
    t0 = time.perf_counter()
    models = train_models(images, extractor=args.extractor, n_words=args.n_words, random_state=args.seed, progress=True)
    seconds = time.perf_counter() - t0
    params = {"dataset": "lip6-outdoor", "frames": args.frames, "extractor": args.extractor,
              "n_words": args.n_words, "seed": args.seed, "first_image": images[0].name,
              "last_image": images[-1].name, "n_images": len(images)}
    for p in save_models(models, args.out, "bow", params=params):
        print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
    combined = extend_models(models, images, observations=args.observations)
    for p in save_models(combined, args.out, "default", params={**params, "observations": args.observations}):
        print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
    seconds = time.perf_counter() - t0
    X = models.training_observations
    print(json.dumps({**params, "seconds": round(seconds, 1), "mean_words_per_image": float(X.sum(1).mean())}))


if __name__ == "__main__":
    main()
