"""How sequence matching's contrast normalisation changes accuracy on every shared dataset.

For L = 20 and the default configuration otherwise (geometric verification on for the
sequence dataset, off for traverses, as in ``generalisation_ablation.py``), one row per
contrast setting:

* whole-row z-score only (``sequence.contrast_window=null``; the default before the blend);
* SeqSLAM's local z-score alone over +-10 places (``sequence.contrast=local``);
* the blend of both (the default: ``sequence.contrast=blend``, ``contrast_window=10``), and
  the blend over +-5 places.

Each dataset is encoded once with the shipped models.

    python scripts/sequence_contrast_ablation.py --out scripts/results/sequence_contrast   # ~15 min

Writes ``ablation.md`` / ``.csv`` / ``.json`` in --out.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset
from fabplace.evaluation.report import markdown_table, write_csv, write_json
from fabplace.evaluation.run import evaluate_dataset
from fabplace.training import load_models

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATASETS = ("lip6-outdoor", "corridor", "nordland-64x32")
ROWS = [
    ("whole row", ["sequence.contrast_window=null"]),
    ("local, R = 10", ["sequence.contrast=local", "sequence.contrast_window=10"]),
    ("blend, R = 10 (default)", ["sequence.contrast=blend", "sequence.contrast_window=10"]),
    ("blend, R = 5", ["sequence.contrast=blend", "sequence.contrast_window=5"]),
]
COLUMNS = ["dataset", "contrast", "accuracy", "recall_at_5", "recall_at_100_precision", "average_precision",
           "precision_at_threshold", "recall_at_threshold"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS))
    ap.add_argument("--length", type=int, default=20, help="L, frames per sequence (default 20)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    models = load_models()
    rows = []
    for name in args.datasets:
        ds = load_dataset(Path(args.data) / name)
        enc = models.encoder
        if ds.kind == "sequence":
            cached = enc.encode_many(ds.map_images, progress=True)
        else:
            cached = (*enc.encode_many(ds.map_images, progress=True), *enc.encode_many(ds.query_images, progress=True))
        for label, sets in ROWS:
            cfg = resolve_config([f"sequence.length={args.length}", *sets,
                                  f"loop_closure.geometric_verification={ds.kind == 'sequence'}"])
            m = evaluate_dataset(ds, models, cfg, out / name / label.split(",")[0].replace(" ", "_") /
                                 sets[-1].split("=")[-1], plots=False, observations=tuple(cached))
            rec = m.get("recall_at", {})
            rows.append({"dataset": name, "contrast": label, "accuracy": m["accuracy"],
                         "recall_at_5": rec.get("5"), **{k: m.get(k) for k in COLUMNS[4:]}})
            logging.info("%s / %s: top-1 %.3f", name, label, m["accuracy"])
        (out / "ablation.md").write_text(markdown_table(rows, columns=COLUMNS) + "\n")  # partial table survives
    write_csv(out / "ablation.csv", rows)
    write_json(out / "ablation.json", {"length": args.length, "rows": rows})
    print((out / "ablation.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
