"""Leave-one-dataset-out table: models trained without X, evaluated on X (issue 9).

For every shared dataset X, a full bundle (1500 SIFT words + colour + edge bits, binarisers,
Chow-Liu tree) is trained on the map side of the *other* datasets only (at most 460 images
each, evenly spaced), evaluated on X with the default configuration, and shown beside the
thumbnail baseline and the shipped models on X, all in one run.

    python scripts/leave_one_out.py --out out/loo                 # about 45 min on 2 shared cores
    python scripts/leave_one_out.py --out out/loo --sequence 20   # the same with sequences
    python scripts/leave_one_out.py --out out/loo1 --held-out corridor nordland-64x32 --sources each

``--sources each`` trains a bundle on each other dataset alone instead (``both``: the two
kinds), so that a held-out dataset's models from one environment can be set beside those
from two (column ``n_sources``); ``--held-out`` evaluates on the named datasets only (the
others still provide training images).

Writes ``leave_one_out.md``, ``.csv`` and ``.json`` in --out (and one evaluation folder per
dataset and bundle).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset
from fabplace.evaluation.leave_one_out import SOURCES, leave_one_out
from fabplace.evaluation.report import markdown_table, write_csv, write_json
from fabplace.training import load_models

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATASETS = ("lip6-outdoor", "corridor", "nordland-64x32")
COLUMNS = ["dataset", "baseline_accuracy", "shipped_accuracy", "loo_accuracy",
           "shipped_recall_at_100_precision", "loo_recall_at_100_precision",
           "shipped_average_precision", "loo_average_precision", "trained_on", "n_sources"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--data", default=str(DATA), help=f"folder of the datasets (default {DATA})")
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS), help="dataset folder names")
    ap.add_argument("--sequence", type=int, default=0, help="sequence length L (0 = single images)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--max-train", type=int, default=460, help="training images per other dataset")
    ap.add_argument("--n-words", type=int, default=1500, help="vocabulary size of the trained bundles")
    ap.add_argument("--held-out", nargs="+", metavar="NAME", default=None,
                    help="evaluate on these datasets only (default: every one)")
    ap.add_argument("--sources", choices=SOURCES, default="all",
                    help="train on all other datasets together (default), each other one alone, or both")
    ap.add_argument("--no-shipped", action="store_true",
                    help="skip the shipped models' evaluations (their columns stay empty)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = resolve_config(args.set)
    cfg["sequence"]["length"] = args.sequence
    datasets = [load_dataset(Path(args.data) / name) for name in args.datasets]
    shipped = None if args.no_shipped else load_models()
    rows = leave_one_out(datasets, cfg, args.out, shipped_models=shipped, n_words=args.n_words,
                         max_train_per_dataset=args.max_train, held_out=args.held_out,
                         sources=args.sources, progress=True)
    out = Path(args.out)
    write_json(out / "leave_one_out.json", {"sequence_length": args.sequence, "n_words": args.n_words,
                                            "max_train": args.max_train,
                                            "sources": args.sources, "held_out": args.held_out,
                                            "rows": rows, "config": cfg})
    write_csv(out / "leave_one_out.csv", rows)
    md = markdown_table(rows, columns=COLUMNS)
    (out / "leave_one_out.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
