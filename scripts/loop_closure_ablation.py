"""What each loop-closure option does to precision and recall (one table per dataset).

Encodes the dataset once with the shipped (or --models) vocabulary, then evaluates the
default configuration and its variants: without geometric verification, with temporal
consistency, with the motion prior, with the sampled new place, naive Bayes.

    python scripts/loop_closure_ablation.py ../shared/data/lip6-outdoor --out results/ablation-lip6

Writes ablation.md, ablation.csv, ablation.json in --out.
"""
import argparse
import json
import time
from pathlib import Path

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset
from fabplace.evaluation.report import markdown_table, write_csv, write_json
from fabplace.evaluation.run import evaluate_dataset
from fabplace.training import load_models

VARIANTS = {
    "default": [],
    "no geometric verification": ["loop_closure.geometric_verification=false"],
    "GV best only": ["loop_closure.verify_top_k=1"],
    "GV best only, motion prior": ["loop_closure.verify_top_k=1", "loop_closure.motion_model=true"],
    "min inliers 12": ["loop_closure.min_inliers=12"],
    "min inliers 30": ["loop_closure.min_inliers=30"],
    "consistency 3": ["loop_closure.consistency=3"],
    "no GV, consistency 3": ["loop_closure.geometric_verification=false", "loop_closure.consistency=3"],
    "motion prior": ["loop_closure.motion_model=true"],
    "no GV, motion prior": ["loop_closure.geometric_verification=false", "loop_closure.motion_model=true"],
    "sampled new place": ["fabmap.new_place=sampled"],
    "naive Bayes": ["fabmap.model=naive_bayes"],
    "PzGNe 0 (openFABMAP sample)": ["fabmap.p_obs_given_absent=0"],
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True)
    ap.add_argument("--models")
    ap.add_argument("--models-name", default="default", help="bundle name in --models (e.g. bow)")
    ap.add_argument("--only", nargs="*", help="variant names to run")
    ap.add_argument("--set", action="append", default=[], help="extra override for every variant")
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    models = load_models(args.models, args.models_name)
    t0 = time.perf_counter()
    mobs, mfeats = models.encoder.encode_many(ds.map_images, progress=True)
    if ds.kind == "traverses":
        qobs, qfeats = models.encoder.encode_many(ds.query_images, progress=True)
        cache = (mobs, mfeats, qobs, qfeats)
    else:
        cache = (mobs, mfeats)
    print(f"encoded in {time.perf_counter() - t0:.1f} s")
    out = Path(args.out)
    rows = []
    for name, overrides in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        cfg = resolve_config(args.set + overrides)
        m = evaluate_dataset(ds, models, cfg, out / name.replace(" ", "_").replace(",", ""), observations=cache, plots=False)
        row = {"variant": name, "recall_at_100_precision": m["recall_at_100_precision"],
               "average_precision": m["average_precision"],
               "precision_at_0.98": m["precision_at_threshold"], "recall_at_0.98": m["recall_at_threshold"]}
        if ds.kind == "sequence":
            row["strict_recall_at_100_precision"] = m["strict"]["recall_at_100_precision"]
            row["strict_average_precision"] = m["strict"]["average_precision"]
        else:
            row["accuracy"] = m["accuracy"]
            row["median_confidence"] = m["median_confidence"]
        row["median_ms_per_query"] = m["median_ms_per_query"]
        rows.append(row)
        print(json.dumps(row))
    write_csv(out / "ablation.csv", rows)
    write_json(out / "ablation.json", {"dataset": ds.name, "models": models.source, "rows": rows})
    (out / "ablation.md").write_text(f"# {ds.name}: loop-closure options\n\nmodels: {models.source}\n\n"
                                     + markdown_table(rows) + "\n")
    print(markdown_table(rows))


if __name__ == "__main__":
    main()
