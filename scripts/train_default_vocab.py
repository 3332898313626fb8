"""Recipe of the shipped models in vocab/: ``bow.*`` (visual words only) and ``default.*``
(the same words followed by colour- and edge-histogram bits, preset bow+colour+edge).

SIFT (OpenCV defaults, no cap on the number of keypoints), 1500 words by MiniBatchKMeans
(seed 0, at most 200k descriptors); colour (RGB+HSL, 4 bins) and MPEG-7 edge histograms
binarised by training quantiles (one-hot, K=4); a Chow-Liu tree over each bundle's bits
(openFABMAP smoothing 0.98 n/t + 0.01). Everything is trained on lip6-outdoor frames
0-459: the part of the traverse before the first revisit (frame 460), the protocol the
peers of the core issue used.

    python scripts/train_default_vocab.py [--data ../shared/data] [--out vocab]

``--orb`` writes the ORB bundle ``orb.*`` instead (``--models-name orb``): ORB detected on a 2x
upsample of lip6's 240x192 frames (``min_side=384``), at most 1000 keypoints, 1500 words by
k-majority (seed 0, at most 200k descriptors), visual words only. Use it with
``--set loop_closure.min_inliers=40`` (see vocab/README.md for why and what it measures).

    python scripts/train_default_vocab.py --orb

``--datasets A B ...`` trains the same two bundles on several environments instead (issue 9,
item 4): the map side of each dataset (a sequence's frames before its first revisit, a
traverse's reference run; never a query), at most ``--max-per-dataset`` images of each,
evenly spaced. The recipe (datasets, images taken from each) is recorded in the bundle's
params. Write such a candidate outside vocab/ until it is chosen:

    python scripts/train_default_vocab.py --datasets lip6-outdoor corridor nordland-64x32 \
        --max-per-dataset 460 --out /tmp/multi
"""
import argparse
import json
import time
from pathlib import Path

from fabplace.datasets import load_dataset
from fabplace.evaluation.leave_one_out import pooled_map_side_images
from fabplace.training import extend_models, save_models, train_models

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "vocab"))
    ap.add_argument("--observations", default="bow+colour+edge", help="preset of the default bundle")
    ap.add_argument("--n-words", type=int, default=1500)
    ap.add_argument("--frames", default="0:460", help="lip6-outdoor frames A:B (not used with --datasets)")
    ap.add_argument("--extractor", default="sift")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--orb", action="store_true", help="write the ORB bundle vocab/orb.* (words only) instead")
    ap.add_argument("--datasets", nargs="+", metavar="NAME",
                    help="train on the map sides of these dataset folders (in --data) instead of lip6 --frames")
    ap.add_argument("--max-per-dataset", type=int, default=None, metavar="N",
                    help="with --datasets: at most N map-side images of each, evenly spaced (default: all)")
    args = ap.parse_args(argv)
    if args.max_per_dataset is not None and not args.datasets:
        ap.error("--max-per-dataset needs --datasets")
    if args.datasets and args.orb:
        ap.error("--datasets trains the SIFT bundles; it does not combine with --orb")
    if args.datasets:
        if args.max_per_dataset is not None and args.max_per_dataset < 1:
            ap.error(f"--max-per-dataset must be at least 1, got {args.max_per_dataset}")
        datasets = [load_dataset(Path(args.data) / name) for name in args.datasets]
        images, sources = pooled_map_side_images(datasets, max_per_dataset=args.max_per_dataset)
        recipe = {"datasets": sources, "map_side": "sequence: frames before the first revisit; "
                  "traverses: the reference run", "max_per_dataset": args.max_per_dataset}
    else:
        ds = load_dataset(Path(args.data) / "lip6-outdoor")
        a, b = (int(x) for x in args.frames.split(":"))
        images = ds.map_images[a:b]
        recipe = {"dataset": "lip6-outdoor", "frames": args.frames}
    if args.orb:
        return train_orb(images, args)
    t0 = time.perf_counter()
    models = train_models(images, extractor=args.extractor, n_words=args.n_words, random_state=args.seed, progress=True)
    seconds = time.perf_counter() - t0
    params = {**recipe, "extractor": args.extractor,
              "n_words": args.n_words, "seed": args.seed, "first_image": Path(images[0]).name,
              "last_image": Path(images[-1]).name, "n_images": len(images)}
    for p in save_models(models, args.out, "bow", params=params):
        print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
    combined = extend_models(models, images, observations=args.observations)
    for p in save_models(combined, args.out, "default", params={**params, "observations": args.observations}):
        print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
    seconds = time.perf_counter() - t0
    X = models.training_observations
    print(json.dumps({**params, "seconds": round(seconds, 1), "mean_words_per_image": float(X.sum(1).mean())}))


#: The ORB bundle's extractor: lip6's 240x192 frames leave ORB's 31-pixel patches and border
#: little room, so it detects on a 2x upsample (min_side 384) and keeps up to 1000 keypoints.
ORB_PARAMS = {"n_features": 1000, "min_side": 384}


def train_orb(images, args):
    """Train and write ``orb.encoder.npz``, ``orb.tree.npz`` and ``orb.train.npz``."""
    t0 = time.perf_counter()
    models = train_models(images, extractor="orb", extractor_params=ORB_PARAMS, n_words=args.n_words,
                          random_state=args.seed, progress=True)
    params = {"dataset": "lip6-outdoor", "frames": args.frames, "extractor": "orb", "extractor_params": ORB_PARAMS,
              "n_words": args.n_words, "seed": args.seed, "first_image": images[0].name,
              "last_image": images[-1].name, "n_images": len(images)}
    for p in save_models(models, args.out, "orb", params=params):
        print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
    X = models.training_observations
    print(json.dumps({**params, "seconds": round(time.perf_counter() - t0, 1),
                      "mean_words_per_image": float(X.sum(1).mean())}))


if __name__ == "__main__":
    main()
