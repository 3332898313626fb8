"""What each generalisation option brings on every shared dataset (issue 9).

One run per dataset encodes the frames once with the shipped models, then evaluates every
row of the table on the same observations, beside the 16x12 thumbnail baseline and the
patch-normalised 64x32 thumbnail alone (nearest reference by correlation):

* FAB-MAP alone (descriptor weight 0);
* the patch-normalised thumbnail fused with FAB-MAP at weight 0.5, 1, 2;
* sequence matching (L = 10, 20) on FAB-MAP alone and on the fused scores;
* the models adapted to the map (traverses: binarisers and tree refitted on the reference run).

Geometric verification stays on for the sequence dataset (its precision-recall needs it) and
is off for traverses (top-1 and Recall@K are taken before it anyway).

    python scripts/generalisation_ablation.py --out scripts/results/generalisation   # ~25 min

Writes ``ablation.md`` / ``.csv`` / ``.json`` in --out.
"""
from __future__ import annotations

import argparse
import copy
import logging
from pathlib import Path

import numpy as np

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset
from fabplace.descriptors import Thumbnail
from fabplace.evaluation.baseline import baseline_metrics
from fabplace.evaluation.leave_one_out import map_side_images
from fabplace.evaluation.report import markdown_table, write_csv, write_json
from fabplace.evaluation.run import compute_descriptors, evaluate_dataset
from fabplace.training import adapt_models, load_models

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATASETS = ("lip6-outdoor", "corridor", "nordland-64x32")
ROWS = [
    ("FAB-MAP alone", {"descriptor.weight": 0.0}),
    ("fused, w = 0.5", {"descriptor.weight": 0.5}),
    ("fused, w = 1", {"descriptor.weight": 1.0}),
    ("fused, w = 2", {"descriptor.weight": 2.0}),
    ("FAB-MAP alone, sequence 20", {"descriptor.weight": 0.0, "sequence.length": 20}),
    ("fused w = 1, sequence 10", {"descriptor.weight": 1.0, "sequence.length": 10}),
    ("fused w = 1, sequence 20", {"descriptor.weight": 1.0, "sequence.length": 20}),
]
COLUMNS = ["dataset", "method", "accuracy", "recall_at_5", "recall_at_10", "recall_at_100_precision",
           "average_precision", "precision_at_threshold", "recall_at_threshold"]


def _config(base, changes):
    cfg = copy.deepcopy(base)
    for dotted, value in changes.items():
        section, key = dotted.split(".")
        cfg[section][key] = value
    return cfg


def _row(name, method, m):
    rec = m.get("recall_at", {})
    return {"dataset": name, "method": method, "accuracy": m.get("accuracy"),
            "recall_at_5": m.get("recall_at_5", rec.get("5")), "recall_at_10": m.get("recall_at_10", rec.get("10")),
            **{k: m.get(k) for k in COLUMNS[5:]}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS))
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shipped = load_models()
    rows = []
    for name in args.datasets:
        ds = load_dataset(Path(args.data) / name)
        base = resolve_config()
        base["loop_closure"]["geometric_verification"] = ds.kind == "sequence"
        enc = shipped.encoder
        if ds.kind == "sequence":
            o, f = enc.encode_many(ds.map_images, progress=True)
            cached = (o, f)
        else:
            mo, mf = enc.encode_many(ds.map_images, progress=True)
            qo, qf = enc.encode_many(ds.query_images, progress=True)
            cached = (mo, mf, qo, qf)
        b = baseline_metrics(ds.kind, compute_descriptors(Thumbnail(16, 12, None), ds.map_images),
                             None if ds.kind == "sequence" else
                             compute_descriptors(Thumbnail(16, 12, None), ds.query_images),
                             ds.ground_truth, tolerance=ds.match_tolerance_frames, window=base["loop_closure"]["window"])
        rows.append(_row(name, "baseline: 16x12 thumbnail", b))
        p = baseline_metrics(ds.kind, compute_descriptors(Thumbnail(), ds.map_images),
                             None if ds.kind == "sequence" else compute_descriptors(Thumbnail(), ds.query_images),
                             ds.ground_truth, tolerance=ds.match_tolerance_frames, window=base["loop_closure"]["window"])
        rows.append(_row(name, "patch-normalised 64x32 thumbnail alone", p))
        for method, changes in ROWS:
            m = evaluate_dataset(ds, shipped, _config(base, changes), out / name / method.replace(" ", "_"),
                                 plots=False, observations=cached)
            rows.append(_row(name, method, m))
            logging.info("%s / %s: top-1 %.3f", name, method, m["accuracy"])
        if ds.kind == "traverses":
            adapted = adapt_models(shipped, map_side_images(ds), what="reference run")
            mo, mf = adapted.encoder.encode_many(ds.map_images, progress=True)
            qo, qf = adapted.encoder.encode_many(ds.query_images, progress=True)
            for method, changes in (("adapted, FAB-MAP alone", {"descriptor.weight": 0.0}),
                                    ("adapted, fused w = 1", {"descriptor.weight": 1.0})):
                m = evaluate_dataset(ds, adapted, _config(base, changes), out / name / method.replace(" ", "_"),
                                     plots=False, observations=(mo, mf, qo, qf))
                rows.append(_row(name, method, m))
        md = markdown_table(rows, columns=COLUMNS)
        (out / "ablation.md").write_text(md + "\n")  # after every dataset: a partial table survives
    write_csv(out / "ablation.csv", rows)
    write_json(out / "ablation.json", {"rows": rows})
    print((out / "ablation.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
