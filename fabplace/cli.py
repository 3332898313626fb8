"""The ``fabplace`` command: one subcommand per stage.

Every subcommand is a function ``cmd_<name>(args) -> int``; :func:`main` takes ``argv`` so
tests call it in-process.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .maps import VARIANTS  # the place-map registry (cheap: classes load on use)

logger = logging.getLogger("fabplace.cli")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff"}


def _list_images(paths) -> list[Path]:
    """Files given directly, or the images in given folders (sorted names = capture order)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            if (p / "dataset.json").exists():
                from .datasets import load_dataset

                ds = load_dataset(p)
                out.extend(ds.map_images)
                if ds.kind == "traverses":
                    out.extend(ds.query_images)
            else:
                found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
                if not found:
                    raise SystemExit(f"fabplace: no images in {p}")
                out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise SystemExit(f"fabplace: {p}: no such file or folder")
    return out


def _frame_range(text: str | None, n: int, flag: str) -> slice:
    """``A:B`` (either end optional, Python slice semantics) over ``n`` items; empty ranges refused."""
    if not text:
        return slice(None)
    a, sep, b = text.partition(":")
    try:
        start, stop = int(a) if a.strip() else None, int(b) if b.strip() else None
    except ValueError:
        raise SystemExit(f"fabplace: {flag} {text}: expected A:B with integers, e.g. 0:460") from None
    if not sep:
        raise SystemExit(f"fabplace: {flag} {text}: expected A:B (images A..B-1), e.g. 0:460")
    chosen = range(n)[slice(start, stop)]
    if len(chosen) == 0:
        raise SystemExit(f"fabplace: {flag} {text} selects no images out of {n} (A:B takes images A..B-1, "
                         "so A must be below B and below the number of images)")
    return slice(start, stop)


def _training_images(paths, frames: str | None, flag: str = "--frames") -> list[Path]:
    images = _list_images(paths)
    return images[_frame_range(frames, len(images), flag)]


def _output_dir(path, flag: str = "--out") -> Path:
    """Create the output folder ``path`` now, before any work, or stop with a one-line reason."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise SystemExit(f"fabplace: {flag} {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(f"fabplace: {flag} {out}: cannot create the output folder ({exc.strerror or exc})") from None
    _probe_writable(out, f"fabplace: {flag} {out}: the output folder is not writable")
    return out


def _probe_writable(folder: Path, message: str) -> None:
    """Create and remove a file in ``folder``: os.access says yes to root even on /proc."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".fabplace-probe-"):
            pass
    except OSError as exc:
        raise SystemExit(f"{message} ({exc.strerror or exc})") from None


def _output_file(path, flag: str = "--out") -> Path:
    """Check that the file ``path`` can be written (its folder is created now), before any work."""
    out = Path(path)
    if out.is_dir():
        raise SystemExit(f"fabplace: {flag} {out} is a folder; give a file name")
    parent = out.parent
    if parent.exists() and not parent.is_dir():
        raise SystemExit(f"fabplace: {flag} {out}: {parent} is not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(f"fabplace: {flag} {out}: cannot create {parent} ({exc.strerror or exc})") from None
    _probe_writable(parent, f"fabplace: {flag} {out}: cannot write in {parent}")
    return out


#: Output paths of each command, checked before the work starts: (attribute, flag, is_folder).
_OUTPUTS = {
    "demo": [("out", "--out", True)], "evaluate": [("out", "--out", True)], "run": [("out", "--out", True)],
    "train": [("out", "--out", True)], "compact": [("out", "--out", True)],
    "features": [("out", "--out", False)], "vocab": [("out", "--out", False)],
    "tree": [("out", "--out", False), ("observations_out", "--observations-out", False)],
}


def _check_outputs(args) -> None:
    for attr, flag, is_folder in _OUTPUTS.get(args.command, []):
        value = getattr(args, attr, None)
        if value:
            (_output_dir if is_folder else _output_file)(value, flag)


def _config(args) -> dict:
    from .config import resolve_config

    overrides = list(getattr(args, "set", None) or [])
    cfg = resolve_config(overrides)
    if getattr(args, "tolerance", None) is not None:
        cfg["evaluation"]["match_tolerance_frames"] = args.tolerance
    if getattr(args, "window", None) is not None:
        cfg["loop_closure"]["window"] = args.window
    if getattr(args, "no_geometric", False):
        cfg["loop_closure"]["geometric_verification"] = False
    if getattr(args, "new_place", None):
        cfg["fabmap"]["new_place"] = args.new_place
    if getattr(args, "variant", None):
        cfg["fabmap"]["variant"] = args.variant
    if getattr(args, "sequence", None) is not None:
        if args.sequence < 0:
            raise SystemExit(f"fabplace: --sequence must be >= 0 frames (0 = single images), got {args.sequence}")
        cfg["sequence"]["length"] = args.sequence
    return cfg


def _models(args):
    from .training import extend_models, load_models, train_models

    observations = getattr(args, "observations", None)
    binarization = getattr(args, "binarization", None) or "quantile_onehot"
    if getattr(args, "train", None):
        images = _training_images(args.train, getattr(args, "train_frames", None), "--train-frames")
        logger.info("training models (%s) on %d images", observations or "bow", len(images))
        return train_models(images, observations=observations or "bow", binarization=binarization,
                            extractor=args.extractor, n_words=args.n_words,
                            random_state=args.seed, progress=not args.quiet)
    models = load_models(getattr(args, "models", None) or None, getattr(args, "models_name", "default"))
    if getattr(args, "train_groups", None):
        images = _training_images(args.train_groups, getattr(args, "train_frames", None), "--train-frames")
        return extend_models(models, images, observations=observations or models.encoder.preset,
                             binarization=binarization, progress=not args.quiet)
    if observations and observations != models.encoder.preset:
        raise SystemExit(
            f"fabplace: the models in {models.source} encode {models.encoder.preset!r}, not "
            f"{observations!r}; --observations {observations} needs training images for its "
            "binarizers and Chow-Liu tree: add --train-groups DIR (keeps the vocabulary) or "
            "--train DIR, e.g. --train-groups ../shared/data/lip6-outdoor --train-frames 0:460"
        )
    return models


_MATRIX_SUFFIXES = (".npy", ".npz", ".yml", ".yaml", ".xml", ".json", ".gz")


def _is_matrix_file(value) -> bool:
    """``--observations`` names a preset (bow+colour) or an observation-matrix file."""
    return bool(value) and (str(value).lower().endswith(_MATRIX_SUFFIXES) or Path(value).is_file())


def _load_tree(path):
    from .chow_liu import ChowLiuTree

    name = str(path).lower().removesuffix(".gz")
    if name.endswith((".yml", ".yaml", ".xml", ".json")):
        from .openfabmap_io import read_chow_liu_tree

        return read_chow_liu_tree(path)
    return ChowLiuTree.load(path)


def _save_tree(tree, path) -> Path:
    name = str(path).lower().removesuffix(".gz")
    if name.endswith((".yml", ".yaml", ".xml", ".json")):
        from .openfabmap_io import write_chow_liu_tree

        return write_chow_liu_tree(path, tree)
    return tree.save(path)


# ---------------------------------------------------------------------------- commands
def cmd_features(args) -> int:
    from .features import make_extractor
    from .images import read_image
    from .io import save_npz
    from .progress import progress_bar

    ext = make_extractor(args.extractor)
    images = _list_images(args.images)
    counts, kps, descs = [], [], []
    for p in progress_bar(images, enabled=not args.quiet, desc="features"):
        f = ext.extract(read_image(p))
        counts.append(f.n)
        kps.append(f.keypoints)
        descs.append(f.descriptors)
    if args.out:
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        save_npz(args.out, "features", {
            "offsets": offsets,
            "keypoints": np.concatenate(kps) if kps else np.zeros((0, 4), np.float32),
            "descriptors": np.concatenate(descs) if descs else np.zeros((0, ext.descriptor_size), ext.descriptor_dtype),
        }, format_version=1, params={"extractor": ext.name, "extractor_params": ext.get_params(),
                                     "images": [str(p) for p in images]})
    print(f"{len(images)} images, {int(np.sum(counts))} {ext.name} features "
          f"(median {int(np.median(counts)) if counts else 0} per image)")
    if args.out:
        print(f"wrote {args.out}")
    return 0


def cmd_train(args) -> int:
    from .training import save_models, train_models

    images = _training_images(args.images, args.frames)
    t0 = time.perf_counter()
    models = train_models(images, observations=args.observations, binarization=args.binarization,
                          extractor=args.extractor, n_words=args.n_words,
                          random_state=args.seed, progress=not args.quiet)
    paths = save_models(models, args.out, args.name, params={"observations": args.observations,
        "images": [str(p) for p in images], "extractor": args.extractor, "n_words": args.n_words,
        "seed": args.seed})
    print(f"trained {args.n_words}-word {args.extractor} vocabulary and Chow-Liu tree on "
          f"{len(images)} images in {time.perf_counter() - t0:.1f} s")
    for p in paths:
        print(f"wrote {p}")
    return 0


def cmd_vocab(args) -> int:
    from .encoder import ObservationEncoder
    from .features import make_extractor
    from .images import read_image
    from .progress import progress_bar
    from .vocabulary import Vocabulary

    if args.algorithm == "hierarchical" and args.extractor == "orb":
        raise SystemExit("fabplace vocab: --algorithm hierarchical is for SIFT (float) descriptors; ORB "
                         "vocabularies use k-majority clustering in Hamming space")
    images = _training_images(args.images, args.frames)
    ext = make_extractor(args.extractor)
    descs = [ext.extract(read_image(p)).descriptors for p in progress_bar(images, enabled=not args.quiet, desc="features")]
    t0 = time.perf_counter()
    vocab = Vocabulary(args.n_words, algorithm=args.algorithm, random_state=args.seed).fit(
        [d for d in descs if len(d)])
    path = ObservationEncoder(ext, vocab).save(args.out)
    print(f"{args.n_words}-word {ext.name} vocabulary from {len(images)} images in "
          f"{time.perf_counter() - t0:.1f} s; wrote {path}")
    return 0


def cmd_tree(args) -> int:
    from .chow_liu import ChowLiuTree
    from .encoder import ObservationEncoder
    from .io import save_observations

    if args.observations:
        if args.images or args.encoder:
            raise SystemExit("fabplace tree: give either --observations FILE or images with --encoder")
        from .batch import load_observation_matrix

        X = load_observation_matrix(args.observations)
        images = []
        X = X[_frame_range(args.frames, X.shape[0], "--frames")]
    else:
        if not args.images or not args.encoder:
            raise SystemExit("fabplace tree: needs training images and --encoder, or --observations FILE")
        encoder = ObservationEncoder.load(args.encoder)
        images = _training_images(args.images, args.frames)
        X, _ = encoder.encode_many(images, progress=not args.quiet)
    if X.shape[0] < 2:
        raise SystemExit(f"fabplace tree: need at least 2 training observations, got {X.shape[0]}")
    t0 = time.perf_counter()
    tree = ChowLiuTree(info_threshold=args.min_mi or 0.0).fit(X)
    path = _save_tree(tree, args.out)
    print(f"Chow-Liu tree over {X.shape[1]} bits from {X.shape[0]} images in "
          f"{time.perf_counter() - t0:.1f} s; wrote {path}")
    if args.observations_out:
        print(f"wrote {save_observations(args.observations_out, X, params={'images': [str(p) for p in images]})}")
    return 0


def _cmd_run_matrices(args, cfg) -> int:
    """``fabplace run --observations TEST.npy ...``: openFABMAP-style batch comparison."""
    from .batch import compare_sequence, compare_to_map, load_observation_matrix
    from .evaluation.protocol import build_fabmap
    from .evaluation.report import write_csv, write_json
    from .io import atomic_write
    from .openfabmap_io import write_text_results

    if args.images:
        raise SystemExit("fabplace run: give an image folder or --observations FILE, not both")
    Z = load_observation_matrix(args.observations)
    train = load_observation_matrix(args.train_observations) if args.train_observations else None
    if getattr(args, "adapt", False):
        if not args.map_observations or args.tree:
            raise SystemExit("fabplace run: --adapt learns the tree from --map-observations (the map side); "
                             "give --map-observations and no --tree")
        from .chow_liu import ChowLiuTree

        tree = ChowLiuTree().fit(load_observation_matrix(args.map_observations))
        logger.info("--adapt: Chow-Liu tree learnt from the map observations")
    elif args.tree:
        tree = _load_tree(args.tree)
    elif train is not None:
        from .chow_liu import ChowLiuTree

        t0 = time.perf_counter()
        tree = ChowLiuTree().fit(train)
        logger.info("Chow-Liu tree from %d training rows in %.2f s", train.shape[0], time.perf_counter() - t0)
    else:
        raise SystemExit("fabplace run: --observations needs --tree FILE or --train-observations FILE "
                         "(to learn the Chow-Liu tree)")
    for what, X in (("--observations", Z), ("--train-observations", train)):
        if X is not None and X.shape[1] != tree.n_words_:
            raise SystemExit(f"fabplace run: {what} has {X.shape[1]} words per row but the tree has "
                             f"{tree.n_words_}; they must come from the same vocabulary")
    if cfg["fabmap"]["new_place"] == "sampled" and train is None:
        raise SystemExit("fabplace run: --new-place sampled needs --train-observations")
    fabmap = build_fabmap(tree, cfg, train)
    window = 0 if args.window is None else args.window
    seq_len = int(cfg["sequence"]["length"])
    if seq_len and not args.map_observations and window < seq_len:
        logger.warning("--sequence %d: the %d most recent rows are kept out of the map so that a "
                       "sequence never matches itself (--window %d)", seq_len, seq_len, window)
        window = seq_len
    if args.map_observations:
        M = load_observation_matrix(args.map_observations)
        if M.shape[1] != tree.n_words_:
            raise SystemExit(f"fabplace run: --map-observations has {M.shape[1]} words per row, the tree {tree.n_words_}")
        fabmap.add(M)
        result = compare_to_map(fabmap, Z, progress=not args.quiet)
    else:
        result = compare_sequence(fabmap, Z, window=window, progress=not args.quiet)
    if seq_len:
        from .evaluation.protocol import rescore_traverse
        from .posterior import posterior as _posterior

        ll = np.where(np.isnan(result.log_likelihood), -np.inf, result.log_likelihood)
        seq_ll = rescore_traverse(ll, {**cfg, "descriptor": {**cfg["descriptor"], "name": "none"}})
        # places that do not exist yet (-inf) get prior 0: they must not share the smoothing
        # mass, or the existing hypotheses no longer sum to 1 (as compare_sequence's rows do)
        with np.errstate(invalid="ignore"):
            post = _posterior(seq_ll, np.where(np.isfinite(ll), 0.0, -np.inf),
                              smoothing=cfg["fabmap"]["smoothing"])
        result.posterior[:] = np.where(np.isfinite(ll), post, result.posterior)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, arr in (("posteriors.npy", result.posterior), ("log_likelihoods.npy", result.log_likelihood)):
        with atomic_write(out / name) as fh:
            np.save(fh, arr, allow_pickle=False)
    written = ["posteriors.npy", "log_likelihoods.npy", "timings.csv", "summary.json"]
    if not args.map_observations:
        write_text_results(out / "results.txt", result.posterior)
        written.insert(2, "results.txt")
    write_csv(out / "timings.csv", [
        {"query": i, "n_places": int(result.n_places[i]), "compare_ms": 1e3 * result.compare_seconds[i],
         "add_ms": 1e3 * result.add_seconds[i]} for i in range(Z.shape[0])])
    cmp_ms = 1e3 * result.compare_seconds
    best = np.argmax(result.posterior, axis=1) if Z.shape[0] else np.zeros(0, int)
    summary = {
        "variant": cfg["fabmap"]["variant"], "model": cfg["fabmap"]["model"],
        "new_place": cfg["fabmap"]["new_place"], "n_queries": int(Z.shape[0]), "n_words": int(tree.n_words_),
        "mode": "map" if args.map_observations else "sequence", "window": window,
        "sequence_length": seq_len, "adapted": bool(getattr(args, "adapt", False)),
        "median_compare_ms": float(np.median(cmp_ms)) if cmp_ms.size else None,
        "total_seconds": float(result.compare_seconds.sum() + result.add_seconds.sum()),
        "n_best_new_place": int(np.sum(best == 0)),
    }
    write_json(out / "summary.json", summary)
    print(f"{Z.shape[0]} queries x {tree.n_words_} words, variant {summary['variant']}: median "
          f"{summary['median_compare_ms'] or 0:.3f} ms per query; best hypothesis is the new place for "
          f"{summary['n_best_new_place']}")
    print(f"wrote {', '.join(written)} to {out}/")
    return 0


def cmd_run(args) -> int:
    from .evaluation.protocol import (build_descriptor, build_detector, build_fabmap, encode_frames,
                                      load_run_checkpoint, run_fingerprint, run_frames, save_run_checkpoint)
    from .evaluation.report import write_csv
    from .verification_store import VerificationStore

    cfg = _config(args)
    if _is_matrix_file(getattr(args, "observations", None)):
        if getattr(args, "checkpoint_every", None) or getattr(args, "resume", False):
            raise SystemExit("fabplace run: --checkpoint-every and --resume are for image folders; a run over "
                             "observation matrices (--observations FILE) is one batch comparison")
        return _cmd_run_matrices(args, cfg)
    for flag in ("train_observations", "map_observations", "tree", "adapt"):
        if getattr(args, flag, None):
            raise SystemExit(f"fabplace run: --{flag.replace('_', '-')} goes with --observations FILE "
                             "(an observation matrix), not with images")
    if not args.images:
        raise SystemExit("fabplace run: give an image folder, or --observations FILE (an observation matrix)")
    models = _models(args)
    images = _list_images([args.images])
    if not models.encoder.uses_words:
        cfg["loop_closure"]["geometric_verification"] = False
    from .evaluation.protocol import is_skipped
    from .evaluation.run import image_max_side

    # working resolution (image.max_side); saved with the models, so `query` uses it too
    models.encoder.max_side = image_max_side(_image_config(args, cfg), models.encoder.max_side)
    gv = cfg["loop_closure"]["geometric_verification"]
    descriptor = build_descriptor(cfg, "sequence")
    fabmap = build_fabmap(models.tree, cfg, models.training_observations)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # frames are encoded and processed one at a time (nothing per frame is kept but the
    # detector's state); the places' features go to a file, so RAM stays flat on long runs
    ckpt, store_path = out / "checkpoint.npz", out / "checkpoint.store"
    every = int(getattr(args, "checkpoint_every", 0) or 0)
    if every < 0:
        raise SystemExit(f"fabplace run: --checkpoint-every must be >= 0 frames (0 = none), got {every}")
    fingerprint = run_fingerprint(images, models, cfg)
    if getattr(args, "resume", False):
        if not ckpt.is_file():
            raise SystemExit(f"fabplace run: --resume: no checkpoint in {out} ({ckpt.name}); run without --resume")
        notes: dict = {}
        detector, results = load_run_checkpoint(ckpt, fabmap, fingerprint, verification_store_path=store_path,
                                                extra=notes)
        logger.info("resuming at frame %d of %d from %s", len(results), len(images), ckpt)
    else:
        if ckpt.exists():
            raise SystemExit(f"fabplace run: {ckpt} holds an unfinished run; continue it with --resume, "
                             "or delete it to start again")
        detector = build_detector(fabmap, cfg, verification_store=VerificationStore(store_path) if gv else None)
        results = []
    skipped: dict[int, str] = {}  # frame -> why it was skipped (--on-bad-image skip)
    if getattr(args, "resume", False):  # the reasons of frames skipped before the checkpoint
        skipped.update({int(k): str(v) for k, v in notes.get("skipped", {}).items()})
    downscaled: list[int] = []  # frames shrunk to the working resolution (this session)
    frames = encode_frames(models.encoder, images, descriptor=descriptor, features=gv, start=len(results),
                           on_bad_image=args.on_bad_image, skipped=skipped, downscaled=downscaled)
    results = run_frames(detector, frames, start=len(results), total=len(images), results=results,
                         checkpoint_every=every, progress=not args.quiet,
                         on_checkpoint=lambda det, res: save_run_checkpoint(
                             ckpt, det, res, fingerprint, extra={"skipped": {str(k): v for k, v in skipped.items()}}))
    write_csv(out / "detections.csv", [
        {"frame": r.frame, "image": images[r.frame].name, "best_frame": r.best_frame,
         "best_image": images[r.best_frame].name if r.best_frame >= 0 else "",
         "probability": r.probability, "new_place_probability": r.new_place_probability,
         "log_odds": r.log_odds, "accepted": r.accepted,
         "status": "skipped" if is_skipped(r) else "ok", "reason": skipped.get(r.frame, "")} for r in results])
    # frames still inside the window join the map before it is saved
    detector.flush(keep=0)
    fabmap.save(out / "map.npz")
    # the encoder and tree beside the map: `fabplace query` encodes new images the same way
    from .training import save_models

    save_models(models, out / "models", params={"source": models.source})
    if detector.verification_store is not None:
        detector.verification_store.close()
    for done in (ckpt, store_path):  # the outputs are complete: nothing left to resume
        done.unlink(missing_ok=True)
    n_acc = sum(r.accepted for r in results)
    n_skip = sum(is_skipped(r) for r in results)
    print(f"{len(results)} frames, {n_acc} loop closures accepted (p >= {cfg['loop_closure']['threshold']})"
          + (f"; {n_skip} unreadable frames skipped (status 'skipped' in detections.csv)" if n_skip else ""))
    if downscaled:
        print(f"{len(downscaled)} frames larger than {models.encoder.max_side} px were shrunk to that longer "
              "side (--max-side / image.max_side; saved with the models)")
    print(f"wrote {out / 'detections.csv'}, {out / 'map.npz'} and {out / 'models'}/")
    return 0


def cmd_query(args) -> int:
    from .maps import load_map

    beside = Path(args.map).parent / "models"
    if not args.models and (beside / "default.encoder.npz").exists():
        args.models = str(beside)  # the models `fabplace run` saved with the map
    from .images import read_image

    models = _models(args)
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


def cmd_evaluate(args) -> int:
    from .datasets import load_dataset
    from .evaluation.run import evaluate_dataset

    if args.hierarchical:
        return _cmd_evaluate_hierarchical(args)
    cfg = _config(args)
    dataset = load_dataset(args.dataset)
    models = _models(args)
    if args.adapt:
        from .training import adapt_models

        if dataset.kind != "traverses":
            raise SystemExit("fabplace evaluate: --adapt needs a map side known before the queries (a "
                             f"traverses dataset's reference run); {dataset.name} is a single sequence")
        if cfg["fabmap"]["new_place"] == "sampled":
            raise SystemExit("fabplace evaluate: --adapt with --new-place sampled would sample the new place "
                             "from the map itself; use the mean-field new place")
        models = adapt_models(models, dataset.map_images, progress=not args.quiet, what="reference run")
    evaluate_dataset(dataset, models, _image_config(args, cfg), args.out, progress=not args.quiet,
                     plots=not args.no_plots, baseline=args.baseline, on_bad_image=args.on_bad_image)
    print((Path(args.out) / "metrics.md").read_text())
    print(f"models: {models.source}")
    print(f"outputs in {args.out}: metrics.json, metrics.md, metrics.csv, detections.csv"
          + ("" if args.no_plots else ", pr_curve.png, posterior_matrix.png"))
    return 0


def _compact_inputs(args):
    """Map (and query) images of ``args.dataset``: a dataset folder or a plain image folder."""
    from .datasets import load_dataset
    from .evaluation.compact_eval import localization_split

    root = Path(args.dataset)
    if (root / "dataset.json").exists():
        return localization_split(load_dataset(root), tolerance=getattr(args, "tolerance", None))
    return None


def _n_clusters(args, n_map: int) -> int:
    if args.n_clusters is not None:
        return args.n_clusters
    # paper A's compact maps keep 1-12 % of the images; 5 % (at least 2) is the middle
    return max(2, min(n_map, round(0.05 * n_map)))


def cmd_compact(args) -> int:
    from .compact import build_compact_map
    from .evaluation.compact_eval import cluster_summary, compute_descriptors, plot_clusters
    from .evaluation.report import write_csv, write_json

    split = _compact_inputs(args)
    images = split.map_images if split is not None else _list_images([args.dataset])
    t0 = time.perf_counter()
    X = compute_descriptors(images, args.descriptor, progress=not args.quiet)
    t_desc = time.perf_counter() - t0
    n_c = _n_clusters(args, len(images))
    t0 = time.perf_counter()
    cm = build_compact_map(X, n_c, method=args.method, metric=args.metric, random_state=args.seed)
    t_build = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cm.save(out / "compact_map.npz")
    write_csv(out / "clusters.csv", [{"frame": i, "image": Path(p).name, "cluster": int(cm.labels[i])}
                                     for i, p in enumerate(images)])
    summary = {"descriptor": args.descriptor, "descriptor_seconds": t_desc, "build_seconds": t_build,
               **cluster_summary(cm)}
    if split is not None:
        summary["protocol"] = split.protocol
    write_json(out / "summary.json", summary)
    plot_clusters(cm, out / "clusters.png", title=f"{args.descriptor} / {args.method}: {cm.n_clusters} clusters "
                                                   f"of {cm.n_images} map images")
    print(f"{cm.n_images} map images -> {cm.n_clusters} clusters ({args.method}, {args.descriptor}, {args.metric}); "
          f"silhouette of descriptors {summary['silhouette_descriptors']:.3f}, of frame positions "
          f"{summary['silhouette_points']:.3f}")
    print(f"wrote compact_map.npz, clusters.csv, clusters.png, summary.json to {out}/")
    return 0


def _cmd_evaluate_hierarchical(args) -> int:
    from .evaluation.compact_eval import compute_descriptors, evaluate_compact, plot_clusters
    from .evaluation.report import markdown_table, write_csv, write_json
    from .io import atomic_write

    split = _compact_inputs(args)
    if split is None:
        raise SystemExit(f"fabplace evaluate --hierarchical: {args.dataset} is not a dataset folder (dataset.json)")
    X = compute_descriptors(split.map_images, args.descriptor, progress=not args.quiet)
    Q = compute_descriptors(split.query_images, args.descriptor, progress=not args.quiet)
    cm, m = evaluate_compact(split, X, Q, n_clusters=_n_clusters(args, len(split.map_images)),
                             method=args.method, metric=args.metric, top_k=args.top_k_clusters,
                             random_state=args.seed)
    m["descriptor"] = args.descriptor
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cm.save(out / "compact_map.npz")
    write_json(out / "metrics.json", m)
    keys = ["accuracy", "accuracy_strict", "cluster_hit_rate", "distance_evaluations_per_query", "ms_per_query"]
    rows = [{"localisation": "hierarchical", **{k: m[k] for k in keys}},
            {"localisation": "flat", "accuracy": m["flat_accuracy"], "accuracy_strict": m["flat_accuracy_strict"],
             "cluster_hit_rate": None, "distance_evaluations_per_query": m["flat_distance_evaluations_per_query"],
             "ms_per_query": m["flat_ms_per_query"]}]
    write_csv(out / "metrics.csv", rows)
    md = (f"# Hierarchical localisation: {args.descriptor}, {args.method}, {cm.n_clusters} clusters, "
          f"{args.metric}, top {args.top_k_clusters}\n\n{m['protocol']}; tolerance ±{m['tolerance']} frames. "
          "No metric positions: accuracy is place-match accuracy under the dataset's ground truth.\n\n"
          + markdown_table(rows))
    with atomic_write(out / "metrics.md", "w") as fh:
        fh.write(md)
    plot_clusters(cm, out / "clusters.png")
    print(md, end="")
    print(f"outputs in {out}: metrics.json, metrics.md, metrics.csv, compact_map.npz, clusters.png")
    return 0


def cmd_config(args) -> int:
    from .config import describe_config, resolve_config

    if args.set:
        cfg = resolve_config(list(args.set))
        print(json.dumps(cfg, indent=2))
        return 0
    rows = describe_config()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["key"]) for r in rows)
    for r in rows:
        print(f"{r['key']:<{width}}  default {json.dumps(r['default'])}; {r['accepts']}\n{'':<{width}}  {r['help']}")
    return 0


def cmd_demo(args) -> int:
    from importlib import resources

    from .datasets import load_dataset
    from .evaluation.run import evaluate_dataset
    from .training import load_models

    from .config import resolve_config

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
def _int_at_least(low: int):
    """An argparse type: an integer >= ``low`` (argparse turns the error into a usage line)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


_NONNEG_INT = _int_at_least(0)
_POS_INT = _int_at_least(1)


def _add_common(p):
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars, warnings only")


def _add_models(p, *, train=True):
    p.add_argument("--models", metavar="DIR", help="folder with NAME.encoder.npz, NAME.tree.npz, NAME.train.npz "
                   "(default: the shipped vocab/)")
    p.add_argument("--models-name", default="default", metavar="NAME", help="file stem in --models (default: default)")
    if train:
        p.add_argument("--train", nargs="+", metavar="DIR", help="train vocabulary and tree on these image "
                       "folders / datasets first instead of using --models")
        p.add_argument("--train-frames", metavar="A:B", help="use only training images A..B-1 (sorted order)")
        p.add_argument("--extractor", choices=["sift", "orb"], default="sift", help="features for --train")
        p.add_argument("--n-words", type=_int_at_least(2), default=1500, help="vocabulary size for --train")
        p.add_argument("--seed", type=_NONNEG_INT, default=0, help="random seed for --train")
        p.add_argument("--observations", metavar="PRESET",
                       help="what an observation is made of: bow, colour, edge, gist, hog, fs or a "
                            "'+' combination such as bow+colour+edge (default: what --models encode)")
        p.add_argument("--binarization", choices=["quantile_onehot", "median", "nonzero"],
                       default="quantile_onehot", help="global descriptor -> bits (default: quantile_onehot)")
        p.add_argument("--train-groups", nargs="+", metavar="DIR",
                       help="keep the vocabulary of --models, fit the global-descriptor binarizers "
                            "and the Chow-Liu tree on these images")


def _add_config(p):
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a configuration value, e.g. --set loop_closure.threshold=0.99 "
                        "(repeatable; see fabplace/config.py)")
    p.add_argument("--window", type=_NONNEG_INT, help="frames excluded from the hypotheses (default 40)")
    p.add_argument("--new-place", choices=["mean_field", "sampled"], help="new-place model")
    p.add_argument("--no-geometric", action="store_true", help="turn off geometric verification")
    p.add_argument("--sequence", type=_NONNEG_INT, metavar="L",
                   help="sequence matching: score each frame by the best-aligned run of its last L "
                        "frames (causal, SeqSLAM-style; route data only). 0 = single images (default)")
    p.add_argument("--variant", choices=VARIANTS,
                   help="FAB-MAP inference: fabmap1 (exact, default), fabmap2 (inverted index, same "
                        "posteriors for one-image places), lut (openFABMAP's integer look-up table, "
                        "log-likelihoods within V*1e-6), fbo (fast bail-out: approximate, faster on "
                        "revisits)")


def _add_image_options(p, *, on_bad_image: str):
    """--on-bad-image and --max-side (run and evaluate)."""
    why = ("an online run keeps going past a bad frame" if on_bad_image == "skip" else
           "the ground truth indexes every frame, so skipping changes what is measured")
    p.add_argument("--on-bad-image", choices=["error", "skip"], default=on_bad_image,
                   help="an unreadable or unusable image: error = stop, naming the file (exit 2); skip = "
                        "warn, naming it, keep its frame number, leave it out of the map and mark it "
                        f"'skipped' in detections.csv (default: {on_bad_image}: {why})")
    p.add_argument("--max-side", type=_NONNEG_INT, metavar="PIXELS",
                   help="working resolution: shrink images whose longer side exceeds this (aspect kept, "
                        "area interpolation; huge JPEGs are decoded reduced) before any processing. "
                        "Default: the configuration's image.max_side (1600); 0 = never shrink")


def _image_config(args, cfg: dict) -> dict:
    """The configuration with ``--max-side`` applied (``image.max_side``)."""
    if getattr(args, "max_side", None) is None:
        return cfg
    return {**cfg, "image": {**(cfg.get("image") or {}), "max_side": args.max_side}}


def _add_compact_options(p, *, seed=True):
    p.add_argument("--descriptor", default="gist", choices=["gist", "hog", "fs", "gist_panoramic", "gist_paya",
                                                             "colour", "edge"],
                   help="global descriptor (default: gist)")
    p.add_argument("--method", default="spectral", choices=["spectral", "som", "downsample"],
                   help="clustering (default: spectral); downsample = keep every k-th image")
    p.add_argument("--n-clusters", type=_POS_INT, help="clusters n_c (default: 5%% of the map images)")
    p.add_argument("--metric", default="euclidean", choices=["euclidean", "cosine", "correlation"],
                   help="distance for clustering and localisation (default: euclidean)")
    if seed:  # `evaluate` already has --seed (for --train)
        p.add_argument("--seed", type=_NONNEG_INT, default=0, help="random seed (default: 0)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fabplace",
        description="Probabilistic visual place recognition and loop closure (FAB-MAP). "
                    "Images -> local features -> bag of words -> Chow-Liu tree -> FAB-MAP posterior.",
        epilog="Start with `fabplace demo`; evaluate a dataset with `fabplace evaluate DIR --out OUT`.",
    )
    parser.add_argument("--version", action="version", version=f"fabplace {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="end-to-end loop closure on the embedded lip6-outdoor sample (< 2 min)",
                       description="Run loop-closure evaluation on the small real sample shipped inside "
                                   "fabplace, with the shipped vocabulary, and print the table.")
    p.add_argument("--out", default="fabplace-demo", help="output folder (default: ./fabplace-demo)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="configuration override")
    _add_common(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("config", help="list every configuration key (--set SECTION.KEY=VALUE), its type and default",
                       description="List the configuration keys that --set SECTION.KEY=VALUE accepts, with "
                                   "their types, ranges and defaults. Booleans accept true/false, on/off, "
                                   "yes/no, 1/0. With --set, print the resolved configuration instead.",
                       epilog="e.g. fabplace config --set loop_closure.motion_model=on --set sequence.length=20")
    p.add_argument("--json", action="store_true", help="print the keys as JSON")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="resolve these overrides and print the whole configuration as JSON")
    _add_common(p)
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("evaluate", help="accuracy / precision-recall on a dataset in layout v1",
                       description="Evaluate on a dataset folder (layout v1: dataset.json + images + "
                                   "ground truth). Sequences: online loop closure with a window; traverses: "
                                   "queries localised against the reference run.")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--tolerance", type=_NONNEG_INT, help="match tolerance in frames (default: the dataset's)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--adapt", action="store_true",
                   help="fit the models to the map: keep the vocabulary, refit the global-descriptor "
                        "binarizers and the Chow-Liu tree on the reference run (never on the queries)")
    p.add_argument("--baseline", choices=["thumbnail"],
                   help="also run a baseline in the same run and show it beside the method: "
                        "thumbnail = 16x12 grey thumbnail, nearest reference by correlation")
    p.add_argument("--hierarchical", action="store_true",
                   help="localise the queries in a compact map of global descriptors (coarse: nearest "
                        "cluster representative, fine: nearest image inside) against flat nearest neighbour; "
                        "options below")
    p.add_argument("--top-k-clusters", type=_POS_INT, default=1, help="with --hierarchical: clusters searched (default 1)")
    _add_image_options(p, on_bad_image="error")
    _add_compact_options(p, seed=False)
    _add_models(p)
    _add_config(p)
    _add_common(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compact", help="cluster a map's global descriptors into a compact two-layer map",
                       description="Build a compact map (paper A): global descriptors of the map images, "
                                   "clustered by spectral clustering, a SOM or plain downsampling; writes "
                                   "compact_map.npz, clusters.csv, clusters.png and summary.json. For a dataset "
                                   "folder the map is its reference traverse (or, for a sequence, the frames "
                                   "before the first revisit); any other folder is used whole.")
    p.add_argument("dataset", help="dataset folder (layout v1) or image folder")
    p.add_argument("--out", required=True, help="output folder")
    _add_compact_options(p)
    _add_common(p)
    p.set_defaults(func=cmd_compact)

    p = sub.add_parser(
        "run", help="online loop closure over an image folder, or batch FAB-MAP on observation matrices",
        description="Images: process them in sorted-name order as one online sequence (detections.csv, "
                    "map.npz). Observation matrices (--observations TEST.npy|.npz|.yml): openFABMAP's "
                    "batch mode, each row compared with the new place and all earlier rows, then added "
                    "(or with --map-observations: against a fixed map); writes posteriors.npy "
                    "(n, n+1; column 0 = new place, column j+1 = place j), log_likelihoods.npy, "
                    "results.txt (openFABMAP's text layout), timings.csv and summary.json.",
        epilog="Example: fabplace run --observations test.npy --train-observations train.npy "
               "--variant fabmap2 --out out/")
    p.add_argument("images", nargs="?", help="image folder (or dataset folder)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--train-observations", metavar="FILE",
                   help="training observation matrix (.npy / .npz / openFABMAP BOWImageDescs .yml): "
                        "learns the tree when --tree is absent, and feeds --new-place sampled")
    p.add_argument("--map-observations", metavar="FILE",
                   help="fixed map observation matrix: score every --observations row against it")
    p.add_argument("--tree", metavar="FILE", help="Chow-Liu tree (.npz from `fabplace tree`, or "
                   "openFABMAP's ChowLiuTree .yml) for --observations")
    p.add_argument("--adapt", action="store_true",
                   help="with --map-observations: learn the Chow-Liu tree from the map rows (never the queries)")
    p.add_argument("--checkpoint-every", type=_NONNEG_INT, default=0, metavar="N",
                   help="images: save the run so far to OUT/checkpoint.npz every N frames (atomically), so "
                        "that --resume can continue it after a crash or kill (default 0: no checkpoints)")
    p.add_argument("--resume", action="store_true",
                   help="images: continue the run from OUT/checkpoint.npz; refused if the images, models or "
                        "settings differ. The result is the same as an uninterrupted run")
    _add_image_options(p, on_bad_image="skip")
    _add_models(p)
    _add_config(p)
    _add_common(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("query", help="one image against a saved map",
                       description="Localise one image against a map written by `fabplace run`.")
    p.add_argument("image")
    p.add_argument("--map", required=True, help="map.npz from `fabplace run`")
    p.add_argument("--top", type=_POS_INT, default=5, help="places to list (>= 1)")
    _add_models(p, train=False)
    _add_common(p)
    p.set_defaults(func=cmd_query)

    p = sub.add_parser("features", help="extract local features from images",
                       description="Extract SIFT or ORB features; optionally save them.")
    p.add_argument("images", nargs="+", help="image files or folders")
    p.add_argument("--extractor", choices=["sift", "orb"], default="sift")
    p.add_argument("--out", help="write features to this .npz")
    _add_common(p)
    p.set_defaults(func=cmd_features)

    p = sub.add_parser("vocab", help="train a visual vocabulary (encoder file)",
                       description="k-means (SIFT) or k-majority in Hamming space (ORB) over descriptors.")
    p.add_argument("images", nargs="+", help="image files, folders or datasets")
    p.add_argument("--out", required=True, help="NAME.encoder.npz")
    p.add_argument("--frames", metavar="A:B", help="only images A..B-1 (sorted order)")
    p.add_argument("--extractor", choices=["sift", "orb"], default="sift")
    p.add_argument("--n-words", type=_int_at_least(2), default=1500)
    p.add_argument("--algorithm", choices=["minibatch", "hierarchical"], default="minibatch",
                   help="SIFT vocabularies: MiniBatchKMeans (default) or a k-means tree, much faster for "
                        "thousands of words (1M descriptors -> 10k words in about 4 min)")
    p.add_argument("--seed", type=_NONNEG_INT, default=0)
    _add_common(p)
    p.set_defaults(func=cmd_vocab)

    p = sub.add_parser("tree", help="train a Chow-Liu tree from images (with an encoder) or an observation matrix",
                       description="Learn the Chow-Liu tree over the bits of encoded training images, or of "
                                   "a precomputed observation matrix (--observations).")
    p.add_argument("images", nargs="*", help="image files, folders or datasets")
    p.add_argument("--encoder", help="NAME.encoder.npz from `fabplace vocab` (with images)")
    p.add_argument("--observations", metavar="FILE",
                   help="training observation matrix instead of images: .npy (rows = images, columns = "
                        "words, > 0 = observed), fabplace .npz, or openFABMAP BOWImageDescs .yml")
    p.add_argument("--out", required=True, help="NAME.tree.npz, or .yml for openFABMAP's 4 x V ChowLiuTree")
    p.add_argument("--min-mi", type=float, help="drop tree edges with mutual information below this "
                   "(openFABMAP's lower bound, e.g. 0.0005; default: keep the full tree)")
    p.add_argument("--observations-out", help="also write the training observations (NAME.train.npz)")
    p.add_argument("--frames", metavar="A:B", help="only images A..B-1 (sorted order)")
    _add_common(p)
    p.set_defaults(func=cmd_tree)

    p = sub.add_parser("train", help="vocabulary + tree + training observations in one go",
                       description="Train the three model files `--models` expects.")
    p.add_argument("images", nargs="+", help="image files, folders or datasets")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--name", default="default", help="file stem (default: default)")
    p.add_argument("--observations", default="bow", metavar="PRESET",
                   help="observation preset, e.g. bow or bow+colour+edge (default: bow)")
    p.add_argument("--binarization", choices=["quantile_onehot", "median", "nonzero"],
                   default="quantile_onehot")
    p.add_argument("--frames", metavar="A:B", help="only images A..B-1 (sorted order)")
    p.add_argument("--extractor", choices=["sift", "orb"], default="sift")
    p.add_argument("--n-words", type=_int_at_least(2), default=1500)
    p.add_argument("--seed", type=_NONNEG_INT, default=0)
    _add_common(p)
    p.set_defaults(func=cmd_train)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``fabplace`` command; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    level = logging.WARNING if args.quiet else (logging.INFO if args.verbose == 1 else
                                                 logging.DEBUG if args.verbose > 1 else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    # headless figures (Agg) without importing matplotlib (0.2-0.5 s) in commands that draw none:
    # matplotlib reads MPLBACKEND when it is first imported
    if "matplotlib" in sys.modules:
        sys.modules["matplotlib"].use("Agg")
    else:
        os.environ["MPLBACKEND"] = "Agg"
    from .exceptions import FabplaceError

    try:
        # output paths are checked (and folders created) before any work: a bad --out must not
        # be found only after an hour of encoding
        _check_outputs(args)
        from .threads import limit_threads

        # thread pools sized to the CPUs free now (FABPLACE_NUM_THREADS; user-set OMP_NUM_THREADS
        # etc. are left alone); each hot stage re-decides when it starts
        with limit_threads():
            return int(args.func(args) or 0)
    except (FabplaceError, ValueError, OSError) as exc:
        # bad input (files, parameters) and failing disks are reported in one line; -vv shows
        # the traceback
        if args.verbose > 1:
            raise
        print(f"fabplace {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fabplace {args.command}: interrupted", file=sys.stderr)
        return 130
