"""Paper B Table 2: recognition accuracy and confidence per observation preset.

Protocol (stated in the output):
* vocabulary: the shipped SIFT-1500 words (lip6-outdoor frames 0-459) for every row;
* binarizers and Chow-Liu tree: fitted per row on map-side images only, never on queries:
  lip6-outdoor frames 0-459 (before the first revisit); corridor: the reference run;
  nordland-64x32: every 10th reference (summer) frame;
* evaluation: ``fabplace evaluate``'s protocols (lip6 online with a 40-frame window and
  +-10 frames tolerance; traverses: each query against the reference run), geometric
  verification OFF so that every row measures the observation alone; accuracy = FAB-MAP
  top-1, confidence = median P(true)/P(best wrong) before smoothing, new place included.
* nordland gets only global-descriptor rows (64x32 thumbnails have almost no keypoints).

    python scripts/table2_combined_descriptors.py --out results/table2 [--datasets lip6-outdoor corridor]

Writes table2.md, table2.csv and table2.png in --out.
"""
import argparse
import json
import time
from pathlib import Path

import numpy as np

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset
from fabplace.evaluation.report import markdown_table, write_csv
from fabplace.evaluation.run import evaluate_dataset
from fabplace.images import read_image
from fabplace.training import extend_models, load_models

ROOT = Path(__file__).resolve().parents[1]
BOW_ROWS = ["bow", "colour", "edge", "bow+colour", "bow+edge", "bow+colour+edge",
            "gist", "hog", "fs", "bow+gist", "bow+hog"]
GLOBAL_ROWS = ["colour", "edge", "gist", "hog", "fs", "colour+edge", "gist+hog"]
BINARIZATION_ROWS = [("bow+colour", "median"), ("bow+colour", "nonzero")]


def training_images(ds):
    if ds.name == "lip6-outdoor":
        return ds.map_images[:460], "lip6-outdoor frames 0-459"
    if ds.name.startswith("nordland"):
        return ds.map_images[::10], "every 10th nordland reference frame"
    return ds.map_images, f"{ds.name} reference run"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--datasets", nargs="+", default=["lip6-outdoor", "corridor", "nordland-64x32"])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    shipped = load_models()
    out = Path(args.out)
    cfg = resolve_config(["loop_closure.geometric_verification=false"])
    rows = []
    for name in args.datasets:
        ds = load_dataset(Path(args.data) / name)
        train_paths, train_desc = training_images(ds)
        train = [read_image(p) for p in train_paths]
        presets = GLOBAL_ROWS if name.startswith("nordland") else BOW_ROWS
        jobs = [(p, "quantile_onehot") for p in presets]
        if not name.startswith("nordland"):
            jobs += BINARIZATION_ROWS
        for preset, mode in jobs:
            t0 = time.perf_counter()
            models = extend_models(shipped, train, observations=preset, binarization=mode)
            m = evaluate_dataset(ds, models, cfg, out / name / f"{preset}-{mode}", plots=False)
            row = {"dataset": name, "observations": preset, "binarization": mode,
                   "n_bits": models.encoder.n_bits, "accuracy": m["accuracy"],
                   "median_confidence": m["median_confidence"],
                   "median_log10_confidence": m["median_log10_confidence"],
                   "recall_at_100_precision": m["recall_at_100_precision"],
                   "average_precision": m["average_precision"],
                   "training": train_desc, "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(json.dumps(row), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "table2.csv", rows)
    cols = ["dataset", "observations", "binarization", "n_bits", "accuracy", "median_confidence",
            "median_log10_confidence", "recall_at_100_precision", "average_precision", "training"]
    (out / "table2.md").write_text("# Recognition accuracy and confidence per observation preset\n\n"
                                   + __doc__.split("Protocol (stated in the output):")[1].split("    python")[0]
                                   + "\n" + markdown_table(rows, columns=cols) + "\n")
    _plot(rows, out / "table2.png")
    print(markdown_table(rows, columns=cols))


def _plot(rows, path):
    from fabplace.evaluation.plots import new_figure, save_figure

    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    fig, axes_unused = new_figure((11, 3.8 * len(datasets)))
    fig.delaxes(axes_unused)
    for k, ds in enumerate(datasets):
        ax = fig.add_subplot(len(datasets), 1, k + 1)
        sub = [r for r in rows if r["dataset"] == ds]
        labels = [r["observations"] + ("" if r["binarization"] == "quantile_onehot" else f" ({r['binarization']})") for r in sub]
        x = np.arange(len(sub))
        ax.bar(x - 0.2, [r["accuracy"] for r in sub], 0.4, label="top-1 accuracy")
        ax.bar(x + 0.2, [r["average_precision"] for r in sub], 0.4, label="average precision")
        ax.set_xticks(x)
        ax.set_xticklabels(labels, rotation=30, ha="right")
        ax.set_ylim(0, 1)
        ax.set_title(ds)
        ax.legend(loc="upper right")
    save_figure(fig, path)


if __name__ == "__main__":
    main()
