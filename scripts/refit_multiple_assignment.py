"""Refit the shipped bundle's Chow-Liu tree on multiple-assigned training frames.

The shipped tree (vocab/default.*) was learnt from hard-assigned observations: under
``words.assignment=multiple`` every image sets more words, so the tree's word statistics no
longer describe the observations it scores. This script keeps the shipped extractor,
vocabulary and binariser recipe, switches the vocabulary to multiple assignment, and refits
the binarisers and the tree on the same frames the shipped bundle used (lip6-outdoor map
frames 0:460, as scripts/train_default_vocab.py does), then writes a bundle to evaluate with
``--models OUT --models-name NAME``.

    python scripts/refit_multiple_assignment.py --k 2 [--ratio 1.2] --out /tmp/models --name multi_k2
"""
import argparse
import json
import time
from pathlib import Path

from fabplace.datasets import load_dataset
from fabplace.training import extend_models, load_models, save_models

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--models", default=None, help="bundle folder (default: the shipped vocab/)")
    ap.add_argument("--models-name", default="default")
    ap.add_argument("--frames", default="0:460")
    ap.add_argument("--k", type=int, default=2, help="words per descriptor")
    ap.add_argument("--ratio", type=float, default=None, help="keep the j-th word only if d_j <= ratio d_1")
    ap.add_argument("--out", required=True)
    ap.add_argument("--name", required=True)
    args = ap.parse_args()
    t0 = time.perf_counter()
    models = load_models(args.models, args.models_name)
    if not models.encoder.uses_words:
        raise SystemExit(f"fabplace: {models.source} has no visual words to reassign")
    try:
        models.encoder.vocabulary.set_params(assignment="multiple", assignment_k=args.k,
                                             assignment_ratio=args.ratio)
        models.encoder.vocabulary.assignment_rule  # validate before reading any image
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"fabplace: {exc}") from None
    ds = load_dataset(Path(args.data) / "lip6-outdoor")
    a, b = (int(x) for x in args.frames.split(":"))
    images = ds.map_images[a:b]
    refit = extend_models(models, images, observations=models.encoder.preset)
    seconds = time.perf_counter() - t0
    params = {"dataset": "lip6-outdoor", "frames": args.frames, "base_models": models.source,
              "assignment": refit.encoder.vocabulary.assignment_rule.to_dict(),
              "n_images": len(images)}
    for p in save_models(refit, args.out, args.name, params=params):
        print(f"wrote {p}")
    X = refit.training_observations[:, :refit.encoder.n_words]
    print(json.dumps({**params, "seconds": round(seconds, 1),
                      "mean_words_per_image": float(X.sum(1).mean())}))


if __name__ == "__main__":
    main()
