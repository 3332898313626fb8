"""``fabplace demo``: the end-to-end loop closure on the shipped lip6-outdoor sample."""
from __future__ import annotations

import logging
import time
from pathlib import Path

from ..options import add_common

logger = logging.getLogger("fabplace.cli")

NAME = "demo"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", True)]


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="end-to-end loop closure on the embedded lip6-outdoor sample (< 2 min)",
                       description="Run loop-closure evaluation on the small real sample shipped inside "
                                   "fabplace, with the shipped vocabulary, and print the table.")
    p.add_argument("--out", default="fabplace-demo", help="output folder (default: ./fabplace-demo)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="configuration override")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from importlib import resources

    from ...datasets import load_dataset
    from ...evaluation.run import evaluate_dataset
    from ...training import load_models

    from ...config import resolve_config

    demo_dir = Path(str(resources.files("fabplace") / "data" / "demo"))
    dataset = load_dataset(demo_dir)
    cfg = resolve_config(list(args.set or []))
    cfg["loop_closure"]["window"] = int(dataset.meta.get("demo_window", 10))
    t0 = time.perf_counter()
    models = load_models()
    evaluate_dataset(dataset, models, cfg, args.out, progress=not args.quiet)
    print(f"fabplace demo: {dataset.n_map} frames of {dataset.meta.get('description', dataset.name)}")
    print(f"models: {models.source}; window {cfg['loop_closure']['window']} frames\n")
    print((Path(args.out) / "metrics.md").read_text())
    print(f"finished in {time.perf_counter() - t0:.1f} s; plots: {Path(args.out) / 'pr_curve.png'}, "
          f"{Path(args.out) / 'posterior_matrix.png'}; detections: {Path(args.out) / 'detections.csv'}")
    return 0


# ---------------------------------------------------------------------------- parser
