"""``fabplace encode``: an image collection -> an observation matrix, resumable, in this process or on Dask."""
from __future__ import annotations

import json
import logging
from pathlib import Path

from ..inputs import list_images
from ..options import add_common, add_image_options, add_models, config_from_args, image_config, models_from_args
from ..scale import add_dask_options, client_from_args

logger = logging.getLogger("fabplace.cli")

NAME = "encode"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", False), ("cache", "--cache", True)]


def add_parser(sub) -> None:
    p = sub.add_parser(
        "encode", help="encode an image folder into an observation matrix (resumable; Dask optional)",
        description="Encode every image (sorted-name order, as `fabplace run` reads a folder) with the "
                    "models into one binary observation matrix, written as a fabplace observations .npz "
                    "that `fabplace run --observations` and `fabplace tree` read. Each image's row is "
                    "cached in --cache (default OUT without .npz, plus .cache/) under a hash of the "
                    "image's path, size and modification time and of the models, so a run that was "
                    "killed continues where it stopped: only images without a cached row are encoded. "
                    "Without --workers / --scheduler the images are encoded here one by one.",
        epilog="Example: fabplace encode ../shared/data/lip6-outdoor/images --out lip6.npz --workers 2")
    p.add_argument("images", nargs="+", help="image files or folders (or dataset folders)")
    p.add_argument("--out", required=True, metavar="OBS.npz", help="observation matrix to write (.npz)")
    p.add_argument("--cache", metavar="DIR", help="per-image cache folder (default: OUT.cache/ beside --out)")
    p.add_argument("--json", action="store_true",
                   help="print the outcome as one JSON object (counts and paths) instead of a sentence")
    add_dask_options(p, what="encode")
    add_image_options(p, on_bad_image="error")
    add_models(p, train=False)
    add_common(p)
    p.set_defaults(func=run)


def default_cache(out) -> Path:
    """``OUT.cache`` beside ``--out`` (``obs.npz`` -> ``obs.cache``)."""
    out = Path(out)
    stem = out.name[:-4] if out.name.lower().endswith(".npz") else out.name
    return out.with_name(stem + ".cache")


def run(args) -> int:
    from ...batch_encoding import encode_collection
    from ...evaluation.run import image_max_side
    from ...io import save_observations

    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise SystemExit(f"fabplace encode: --out {out}: the observation matrix is written as .npz; "
                         "give a name ending in .npz")
    models = models_from_args(args)
    # the working resolution exactly as `fabplace run` resolves it, so the rows are its bits
    models.encoder.max_side = image_max_side(image_config(args, config_from_args(args)),
                                             models.encoder.max_side)
    images = list_images(args.images)
    cache = Path(args.cache) if args.cache else default_cache(out)
    with client_from_args(args, "encode") as client:
        result = encode_collection(models.encoder, images, cache_dir=cache, client=client,
                                   on_bad_image=args.on_bad_image, progress=not args.quiet)
    save_observations(out, result.observations, params={
        "images": [p.name for p in images], "encoder": result.fingerprint, "models": str(models.source),
        "max_side": int(models.encoder.max_side),
        "skipped": {str(k): v for k, v in result.skipped.items()}})
    outcome = {"n_images": len(images), "n_bits": int(result.observations.shape[1]),
               "n_encoded": result.n_encoded, "n_cached": result.n_cached, "n_skipped": len(result.skipped),
               "out": str(out), "cache": str(cache)}
    if args.json:
        print(json.dumps(outcome, indent=2))
        return 0
    print(f"{len(images)} images x {outcome['n_bits']} bits: {result.n_encoded} encoded, {result.n_cached} "
          f"from the cache" + (f", {len(result.skipped)} skipped (zero rows)" if result.skipped else ""))
    print(f"wrote {out} (cache: {cache}/)")
    return 0
