"""Paper B Table 1: descriptor computation time per image, absolute and relative to BoW.

For each shared dataset (lip6-outdoor, corridor, nordland-64x32) times, on the same
images: BoW (SIFT extraction + quantisation with the shipped vocabulary), every global
descriptor of fabplace.descriptors, and the combinations of paper B (a combination costs
the sum of its parts, measured per image). Median over images, after one warm-up image.

    python scripts/table1_descriptor_times.py [--data ../shared/data] [--n-images 40] --out results/table1

Writes table1.md, table1.csv and table1.png in --out.
"""
import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from fabplace.datasets import load_dataset
from fabplace.descriptors import DESCRIPTORS, make_descriptor
from fabplace.evaluation.report import markdown_table, write_csv
from fabplace.images import read_image
from fabplace.training import load_models

ROOT = Path(__file__).resolve().parents[1]
COMBINATIONS = {
    "BoW+colour": ["bow", "colour"],
    "BoW+edge": ["bow", "edge"],
    "BoW+colour+edge (full)": ["bow", "colour", "edge"],
    "BoW+gist": ["bow", "gist"],
    "BoW+HOG": ["bow", "hog"],
}


def time_per_image(fn, images):
    fn(images[0])  # warm-up: JIT, caches, filter banks
    out = []
    for im in images:
        t0 = time.perf_counter()
        fn(im)
        out.append(time.perf_counter() - t0)
    return statistics.median(out) * 1e3


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--n-images", type=int, default=40)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    models = load_models()
    ext, vocab = models.encoder.extractor, models.encoder.vocabulary
    rows = []
    for name in ("lip6-outdoor", "corridor", "nordland-64x32"):
        ds = load_dataset(Path(args.data) / name)
        step = max(1, len(ds.map_images) // args.n_images)
        images = [read_image(p) for p in ds.map_images[::step][: args.n_images]]
        shape = images[0].shape
        ms = {"bow": time_per_image(lambda im: vocab.transform_words(ext.extract(im).descriptors), images)}
        for dname in DESCRIPTORS:
            d = make_descriptor(dname)
            try:
                ms[dname] = time_per_image(d.compute, images)
            except ValueError as exc:  # e.g. image smaller than a block grid
                ms[dname] = float("nan")
                print(f"{name}: {dname} not computable ({exc})")
        for label, parts in COMBINATIONS.items():
            ms[label] = sum(ms[p] for p in parts)
        for k, v in ms.items():
            rows.append({"dataset": name, "image_size": f"{shape[1]}x{shape[0]}", "descriptor": k,
                         "ms_per_image": v, "relative_to_bow": v / ms["bow"]})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "table1.csv", rows)
    (out / "table1.md").write_text("# Descriptor computation time per image (median, 2 cores)\n\n"
                                   + markdown_table(rows) + "\n")
    _plot(rows, out / "table1.png")
    print(markdown_table(rows))


def _plot(rows, path):
    from fabplace.evaluation.plots import new_figure, save_figure

    datasets = sorted({r["dataset"] for r in rows})
    names = list(dict.fromkeys(r["descriptor"] for r in rows))
    fig, ax = new_figure((10, 4.5))
    width = 0.8 / len(datasets)
    for i, ds in enumerate(datasets):
        vals = [next((r["ms_per_image"] for r in rows if r["dataset"] == ds and r["descriptor"] == n), np.nan) for n in names]
        ax.bar(np.arange(len(names)) + i * width, vals, width, label=ds)
    ax.set_xticks(np.arange(len(names)) + width * (len(datasets) - 1) / 2)
    ax.set_xticklabels(names, rotation=45, ha="right")
    ax.set_ylabel("ms per image (median)")
    ax.set_yscale("log")
    ax.legend()
    save_figure(fig, path)


if __name__ == "__main__":
    main()
