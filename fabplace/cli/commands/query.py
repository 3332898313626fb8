"""``fabplace query``: one image against a saved map."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..options import POS_INT, add_common, add_models, models_from_args

logger = logging.getLogger("fabplace.cli")

NAME = "query"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = []


def add_parser(sub) -> None:
    p = sub.add_parser("query", help="one image against a saved map",
                       description="Localise one image against a map written by `fabplace run`.")
    p.add_argument("image")
    p.add_argument("--map", required=True, help="map.npz from `fabplace run`")
    p.add_argument("--top", type=POS_INT, default=5, help="places to list (>= 1)")
    p.add_argument("--json", action="store_true",
                   help="the answer is JSON on stdout either way (this flag is accepted for symmetry with run)")
    add_models(p, train=False)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...maps import load_map

    beside = Path(args.map).parent / "models"
    if not args.models and (beside / "default.encoder.npz").exists():
        args.models = str(beside)  # the models `fabplace run` saved with the map
    from ...images import read_image

    models = models_from_args(args)
    # the image before the map (a bad image needs no map loaded), at the encoder's resolution
    image = read_image(args.image, max_side=models.encoder.max_side)
    fabmap = load_map(args.map)
    obs = models.encoder.encode(image)
    match = fabmap.localize(obs.bits)
    order = np.argsort(-match.posterior[1:])[: args.top]
    result = {
        "image": str(args.image), "n_words_observed": int(obs.words.size),
        "new_place_probability": float(match.new_place_probability),
        "best": [{"place": int(i), "frames": fabmap.place_frames_[i], "probability": float(match.posterior[1 + i])}
                 for i in order],
    }
    print(json.dumps(result, indent=2))
    return 0
