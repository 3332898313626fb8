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
from fabplace.presets import parse_observations
from fabplace.training import load_models

ROOT = Path(__file__).resolve().parents[1]
BOW_ROWS = ["bow", "colour", "edge", "bow+colour", "bow+edge", "bow+colour+edge",
            "gist", "hog", "fs", "bow+gist", "bow+hog"]
GLOBAL_ROWS = ["colour", "edge", "gist", "hog", "fs", "colour+edge", "gist+hog"]
BINARIZATION_ROWS = [("bow+colour", "median"), ("bow+colour", "nonzero")]
#: rows repeated with a detector model per group, estimated from consecutive training frames
PER_GROUP_DETECTOR_ROWS = ["bow+colour", "bow+colour+edge", "bow+gist"]


def training_indices(ds):
    """Map-side training images (indices into ds.map_images) and their description."""
    n = len(ds.map_images)
    if ds.name == "lip6-outdoor":
        return np.arange(460), "lip6-outdoor frames 0-459"
    if ds.name.startswith("nordland"):
        return np.arange(0, n, 10), "every 10th nordland reference frame"
    return np.arange(n), f"{ds.name} reference run"


def encode_once(ds, shipped, descriptor_names):
    """Word bits and raw descriptors of every map and query image, computed once."""
    from fabplace.presets import PRESET_DESCRIPTOR_PARAMS
    from fabplace.descriptors import make_descriptor

    descs = {n: make_descriptor(n, **PRESET_DESCRIPTOR_PARAMS.get(n, {})) for n in descriptor_names}
    out = {}
    runs = {"map": ds.map_images}
    if ds.kind == "traverses":
        runs["query"] = ds.query_images
    for run, paths in runs.items():
        words, raw = [], {n: [] for n in descs}
        for p in paths:
            img = read_image(p)
            words.append(shipped.encoder.encode_features(shipped.encoder.extractor.extract(img)).bits)
            for n, d in descs.items():
                raw[n].append(d.compute(img))
        out[run] = (np.array(words), {n: np.array(v) for n, v in raw.items()})
    return out


def per_group_detector(models, train_idx):
    """Per-bit detector arrays: words keep 0.39 / 0.005, each group gets the estimate of
    :func:`fabplace.binarize.estimate_detector_model` from consecutive training frames."""
    from fabplace.binarize import estimate_detector_model

    X = models.training_observations
    consecutive = np.flatnonzero(np.diff(train_idx) == 1)
    a, b = X[consecutive], X[consecutive + 1]
    pe = np.full(X.shape[1], 0.39)
    pa = np.full(X.shape[1], 0.005)
    parts = []
    for name, sl in models.encoder.group_slices().items():
        if name == "bow":
            continue
        e, n = estimate_detector_model(a[:, sl], b[:, sl])
        pe[sl], pa[sl] = e, n
        parts.append(f"{name} {e:.2f} / {n:.3f}")
    return pe.tolist(), pa.tolist(), "per group: " + ", ".join(parts)


def assemble(shipped, cache, preset, mode, train_idx):
    """Models (encoder, tree, training observations) and observation matrices for a preset."""
    from fabplace.chow_liu import ChowLiuTree
    from fabplace.encoder import ObservationEncoder
    from fabplace.presets import make_groups
    from fabplace.training import Models

    use_words, names = parse_observations(preset)
    groups = make_groups(names, binarization=mode)
    map_words, map_raw = cache["map"]
    for g in groups:
        g.binarizer.fit(map_raw[g.name][train_idx])

    def bits(run):
        words, raw = cache[run]
        parts = ([words] if use_words else []) + [g.binarizer.transform(raw[g.name]) for g in groups]
        return np.ascontiguousarray(np.hstack(parts).astype(np.uint8))

    enc = ObservationEncoder(shipped.encoder.extractor if use_words else None,
                             shipped.encoder.vocabulary if use_words else None, groups)
    X_map = bits("map")
    train = X_map[train_idx]
    tree = ChowLiuTree().fit(train)
    models = Models(enc, tree, train, f"shipped words + {preset} ({mode})")
    no_feats = [None] * len(X_map)
    if "query" in cache:
        X_q = bits("query")
        return models, (X_map, no_feats, X_q, [None] * len(X_q))
    return models, (X_map, no_feats)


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
        train_idx, train_desc = training_indices(ds)
        presets = GLOBAL_ROWS if name.startswith("nordland") else BOW_ROWS
        jobs = [(p, "quantile_onehot", False) for p in presets]
        if not name.startswith("nordland"):
            jobs += [(p, m, False) for p, m in BINARIZATION_ROWS]
            jobs += [(p, "quantile_onehot", True) for p in PER_GROUP_DETECTOR_ROWS]
        needed = sorted({d for p, _, _ in jobs for d in parse_observations(p)[1]})
        t0 = time.perf_counter()
        cache = encode_once(ds, shipped, needed)
        print(f"{name}: encoded words + {needed} in {time.perf_counter() - t0:.0f} s", flush=True)
        for preset, mode, per_group in jobs:
            t0 = time.perf_counter()
            models, obs = assemble(shipped, cache, preset, mode, train_idx)
            run_cfg = cfg
            detector = "0.39 / 0.005 for every bit"
            if per_group:
                pe, pa, detector = per_group_detector(models, train_idx)
                run_cfg = {**cfg, "fabmap": {**cfg["fabmap"], "p_obs_given_exists": pe, "p_obs_given_absent": pa}}
            m = evaluate_dataset(ds, models, run_cfg,
                                 out / name / f"{preset}-{mode}{'-pergroup' if per_group else ''}",
                                 plots=False, observations=obs)
            row = {"dataset": name, "observations": preset, "binarization": mode, "detector": detector,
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
    cols = ["dataset", "observations", "binarization", "detector", "n_bits", "accuracy", "median_confidence",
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
        labels = [r["observations"] + ("" if r["binarization"] == "quantile_onehot" else f" ({r['binarization']})")
                  + (" (per-group detector)" if str(r.get("detector", "")).startswith("per group") else "")
                  for r in sub]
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
