"""``fabplace run``: online loop closure over an image folder, a video or a ROS bag, or openFABMAP's
batch mode on matrices."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path


from ..inputs import frame_source, is_matrix_file, load_tree
from ..options import (
    NONNEG_INT,
    POS_INT,
    add_common,
    add_config,
    add_image_options,
    add_models,
    config_from_args,
    image_config,
    models_from_args,
)
from ..scale import add_shard_options, sharded_map

logger = logging.getLogger("fabplace.cli")

NAME = "run"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("out", "--out", True)]


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run", help="online loop closure over an image folder, a video or a ROS bag, or batch FAB-MAP "
                    "on observation matrices",
        description="Images: process them in sorted-name order as one online sequence (detections.csv, "
                    "map.npz, and summary.json: frames_per_second, ms_per_frame end to end, and "
                    "extract_ms_per_frame, OpenCV's extraction alone on up to 50 of the same frames, each timed right after it); a video file or a ROS 1 / ROS 2 / MCAP bag (--topic) is read frame by frame "
                    "the same way, its frames named frame_000123 and their timestamps in detections.csv. "
                    "Observation matrices (--observations TEST.npy|.npz|.yml): openFABMAP's "
                    "batch mode, each row compared with the new place and all earlier rows, then added "
                    "(or with --map-observations: against a fixed map); writes posteriors.npy "
                    "(n, n+1; column 0 = new place, column j+1 = place j), log_likelihoods.npy, "
                    "results.txt (openFABMAP's text layout), timings.csv and summary.json.",
        epilog="Example: fabplace run --observations test.npy --train-observations train.npy "
               "--variant fabmap2 --out out/")
    p.add_argument("images", nargs="?", help="image folder (or dataset folder), video file, ROS 1 .bag, "
                   "or ROS 2 bag folder (.db3 or MCAP storage)")
    p.add_argument("--topic", help="bags: the sensor_msgs/Image or CompressedImage topic to read (default: "
                   "the only image topic; an error lists them when there are several)")
    p.add_argument("--every", type=POS_INT, default=1, metavar="N",
                   help="keep every N-th frame of the folder, video or bag: frames 0, N, 2N, ... (default 1)")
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
    p.add_argument("--adapt-after", type=NONNEG_INT, metavar="N",
                   help="images: process the first N frames with the models as given, then refit the "
                        "global-descriptor binarizers and the Chow-Liu tree on those N frames only (the "
                        "vocabulary stays), rebuild the map from them and go on with the adapted models "
                        "(configuration key adaptation.after; default 0 = off)")
    p.add_argument("--checkpoint-every", type=NONNEG_INT, default=0, metavar="N",
                   help="images: save the run so far to OUT/checkpoint.npz every N frames (atomically), so "
                        "that --resume can continue it after a crash or kill (default 0: no checkpoints)")
    p.add_argument("--resume", action="store_true",
                   help="images: continue the run from OUT/checkpoint.npz; refused if the images, models or "
                        "settings differ. The result is the same as an uninterrupted run")
    p.add_argument("--json", action="store_true",
                   help="print the outcome as one JSON object on stdout instead of sentences (images: frame "
                        "counts, every accepted loop closure, summary.json's content and the output paths; matrices: summary.json's "
                        "content and the files written)")
    add_image_options(p, on_bad_image="skip")
    add_shard_options(p)
    add_models(p)
    add_config(p)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...evaluation.protocol import (build_descriptor, build_detector, build_fabmap, encode_frames,
                                      load_run_checkpoint, run_fingerprint, run_frames, save_run_checkpoint)
    from ...evaluation.report import write_csv
    from ...verification_store import VerificationStore

    cfg = config_from_args(args)
    if getattr(args, "adapt_after", None) is not None:
        cfg["adaptation"]["after"] = int(args.adapt_after)
    if is_matrix_file(getattr(args, "observations", None)):
        if int(cfg["adaptation"]["after"]):
            raise SystemExit("fabplace run: --adapt-after refits the models on the first frames of an image "
                             "run; with --observations FILE use --map-observations M --adapt")
        if getattr(args, "checkpoint_every", None) or getattr(args, "resume", False):
            raise SystemExit("fabplace run: --checkpoint-every and --resume are for image folders; a run over "
                             "observation matrices (--observations FILE) is one batch comparison")
        if getattr(args, "topic", None) or getattr(args, "every", 1) != 1:
            raise SystemExit("fabplace run: --topic and --every read frames of a video, bag or folder, not "
                             "observation matrices (--observations FILE)")
        return _cmd_run_matrices(args, cfg)
    for flag in ("train_observations", "map_observations", "tree", "adapt", "shards", "workers", "scheduler"):
        if getattr(args, flag, None):
            raise SystemExit(f"fabplace run: --{flag.replace('_', '-')} goes with --observations FILE "
                             "(an observation matrix), not with images")
    if not args.images:
        raise SystemExit("fabplace run: give an image folder, a video or a bag, or --observations FILE (an "
                         "observation matrix)")
    # opened (and its topic checked) before the models load: a wrong --topic is found at once
    source = frame_source(args.images, topic=getattr(args, "topic", None), every=getattr(args, "every", 1))
    models = models_from_args(args)
    if not models.encoder.uses_words:
        cfg["loop_closure"]["geometric_verification"] = False
    from ...evaluation.protocol import is_skipped
    from ...evaluation.run import image_max_side, with_assignment

    # working resolution (image.max_side); saved with the models, so `query` uses it too
    models.encoder.max_side = image_max_side(image_config(args, cfg), models.encoder.max_side)
    models.encoder = with_assignment(models.encoder, cfg)  # words.assignment / k / ratio
    gv = cfg["loop_closure"]["geometric_verification"]
    descriptor = build_descriptor(cfg, "sequence")
    adapt_after = int(cfg["adaptation"]["after"])
    if adapt_after:
        from ...evaluation.online_adapt import check_adapt_after

        try:
            check_adapt_after(adapt_after, models, cfg)
        except ValueError as exc:
            raise SystemExit(f"fabplace run: --adapt-after: {exc}") from exc
    fabmap = build_fabmap(models.tree, cfg, models.training_observations)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # frames are encoded and processed one at a time (nothing per frame is kept but the
    # detector's state); the places' features go to a file, so RAM stays flat on long runs
    ckpt, store_path = out / "checkpoint.npz", out / "checkpoint.store"
    every = int(getattr(args, "checkpoint_every", 0) or 0)
    if every < 0:
        raise SystemExit(f"fabplace run: --checkpoint-every must be >= 0 frames (0 = none), got {every}")
    from ...frame_sources import FolderFrames

    if isinstance(source, FolderFrames):  # as before: the file names (checkpoints stay valid)
        fingerprint = run_fingerprint(source.paths, models, cfg)
    else:  # the recording's name, size, topic and subsampling
        fingerprint = {**run_fingerprint([], models, cfg), **source.identity()}
    if getattr(args, "resume", False):
        if not ckpt.is_file():
            raise SystemExit(f"fabplace run: --resume: no checkpoint in {out} ({ckpt.name}); run without --resume")
        notes: dict = {}
        if adapt_after:
            from ...evaluation.online_adapt import load_adapted_checkpoint

            detector, results = load_adapted_checkpoint(ckpt, models, cfg, adapt_after, fingerprint,
                                                        verification_store_path=store_path, extra=notes)
        else:
            detector, results = load_run_checkpoint(ckpt, fabmap, fingerprint, verification_store_path=store_path,
                                                    extra=notes)
        logger.info("resuming at frame %d of %s from %s", len(results), source.expected_count() or "?", ckpt)
    else:
        if ckpt.exists():
            raise SystemExit(f"fabplace run: {ckpt} holds an unfinished run; continue it with --resume, "
                             "or delete it to start again")
        if adapt_after:
            from ...evaluation.online_adapt import OnlineAdaptation

            detector = OnlineAdaptation(models, cfg, adapt_after, verification_store_path=store_path,
                                        verification_store=VerificationStore(store_path) if gv else None)
        else:
            detector = build_detector(fabmap, cfg, verification_store=VerificationStore(store_path) if gv else None)
        results = []
    skipped: dict[int, str] = {}  # frame -> why it was skipped (--on-bad-image skip)
    if getattr(args, "resume", False):  # the reasons of frames skipped before the checkpoint
        skipped.update({int(k): str(v) for k, v in notes.get("skipped", {}).items()})
    downscaled: list[int] = []  # frames shrunk to the working resolution (this session)
    names: list[str] = []  # per frame: its name and timestamp, as the source hands it out
    stamps: list = []

    def tracked(frames):
        for frame in frames:
            names.append(frame.name)
            stamps.append(frame.timestamp)
            yield frame

    from ...evaluation.frame_timing import ExtractionTimer, FrameClock, timing_summary

    # each frame is timed end to end; on an evenly spaced sample of them OpenCV's
    # extraction-only time is measured too, each right after its frame (summary.json)
    start = len(results)
    expected = source.expected_count()
    extractor = models.encoder.extractor if models.encoder.uses_words else None
    clock = FrameClock(lambda frame: models.encoder.load_image(frame.load())[0],
                       total=None if expected is None else expected - start,
                       baseline=None if extractor is None else ExtractionTimer(extractor))
    # a resumed run re-reads the frames before the checkpoint for their names only (no decoding)
    encode = encode_frames
    if adapt_after:  # words and raw descriptors: the adaptation binarises them with its current models
        from ...evaluation.online_adapt import encode_frame_parts as encode
    frames = encode(models.encoder, clock.watch_source(tracked(source.frames(skip=start)), skip=start),
                    descriptor=descriptor, features=gv, start=start, on_bad_image=args.on_bad_image,
                    skipped=skipped, downscaled=downscaled, prefetch=cfg["image"]["prefetch"])
    results = run_frames(detector, clock.watch_results(frames), start=start, total=expected, results=results,
                         checkpoint_every=every, progress=not args.quiet,
                         on_checkpoint=clock.untimed(lambda det, res: save_run_checkpoint(
                             ckpt, det, res, fingerprint, extra={"skipped": {str(k): v for k, v in skipped.items()}})))
    if not results:
        raise SystemExit(f"fabplace run: {args.images}: no frame could be read ({source.describe()})")
    if len(names) != len(results):  # the recording ended before the frames the checkpoint holds
        raise SystemExit(f"fabplace run: {args.images} now holds {len(names)} frames, fewer than the "
                         f"{len(results)} of the checkpoint; resume with the same recording")
    write_csv(out / "detections.csv", [
        {"frame": r.frame, "image": names[r.frame], "timestamp": stamps[r.frame], "best_frame": r.best_frame,
         "best_image": names[r.best_frame] if r.best_frame >= 0 else "",
         "probability": r.probability, "new_place_probability": r.new_place_probability,
         "log_odds": r.log_odds, "accepted": r.accepted,
         "status": "skipped" if is_skipped(r) else "ok", "reason": skipped.get(r.frame, "")} for r in results])
    adaptation = None
    if adapt_after:  # the map and models in use at the end of the run are the ones saved
        detector.finish()
        adaptation = detector.report()
        fabmap, models = detector.fabmap, detector.models
    # frames still inside the window join the map before it is saved
    detector.flush(keep=0)
    fabmap.save(out / "map.npz")
    # the encoder and tree beside the map: `fabplace query` encodes new images the same way
    from ...training import save_models

    save_models(models, out / "models", params={"source": models.source})
    if detector.verification_store is not None:
        detector.verification_store.close()
    for done in (ckpt, store_path):  # the outputs are complete: nothing left to resume
        done.unlink(missing_ok=True)
    n_acc = sum(r.accepted for r in results)
    n_skip = sum(is_skipped(r) for r in results)
    from ...evaluation.report import write_json

    summary = {
        "n_frames": len(results), "n_accepted": int(n_acc), "n_skipped": int(n_skip),
        "extractor": None if extractor is None else extractor.name,
        "max_side": models.encoder.max_side, "variant": cfg["fabmap"]["variant"],
        "geometric_verification": bool(gv), "resumed_at_frame": start,
        "models": models.source, "adaptation": adaptation,
        **timing_summary(clock.seconds, list(clock.baseline_seconds.values())),
    }
    write_json(out / "summary.json", summary)
    if getattr(args, "json", False):
        print(json.dumps({
            "n_frames": len(results), "n_accepted": int(n_acc), "n_skipped": int(n_skip),
            "n_downscaled": len(downscaled), "threshold": cfg["loop_closure"]["threshold"],
            "loop_closures": [{"frame": r.frame, "best_frame": r.best_frame, "probability": r.probability}
                              for r in results if r.accepted],
            "summary": summary,
            "outputs": {"detections": str(out / "detections.csv"), "map": str(out / "map.npz"),
                        "models": str(out / "models"), "summary": str(out / "summary.json")},
        }, indent=2))
        return 0
    print(f"{len(results)} frames, {n_acc} loop closures accepted (p >= {cfg['loop_closure']['threshold']})"
          + (f"; {n_skip} unreadable frames skipped (status 'skipped' in detections.csv)" if n_skip else ""))
    if downscaled:
        print(f"{len(downscaled)} frames larger than {models.encoder.max_side} px were shrunk to that longer "
              "side (--max-side / image.max_side; saved with the models)")
    if summary["frames_per_second"] is not None:
        ex = summary["extract_ms_per_frame"]
        print(f"{summary['frames_per_second']:.1f} frames/s end to end (median {summary['ms_per_frame']['median']:.2f} "
              f"ms per frame)" + ("" if ex is None else f"; OpenCV {summary['extractor']} extraction alone: median "
                                  f"{ex:.2f} ms on {summary['extract_sample_frames']} of the frames"))
    print(f"wrote {out / 'detections.csv'}, {out / 'map.npz'}, {out / 'summary.json'} and {out / 'models'}/")
    return 0




def _cmd_run_matrices(args, cfg) -> int:
    """``fabplace run --observations TEST.npy ...``: openFABMAP-style batch comparison."""
    from ...batch import load_observation_matrix
    from ...evaluation.matrices import compare_matrices, write_matrix_outputs

    if args.images:
        raise SystemExit("fabplace run: give an image folder or --observations FILE, not both")
    Z = load_observation_matrix(args.observations)
    train = load_observation_matrix(args.train_observations) if args.train_observations else None
    if getattr(args, "adapt", False):
        if not args.map_observations or args.tree:
            raise SystemExit("fabplace run: --adapt learns the tree from --map-observations (the map side); "
                             "give --map-observations and no --tree")
        from ...chow_liu import ChowLiuTree

        tree = ChowLiuTree().fit(load_observation_matrix(args.map_observations))
        logger.info("--adapt: Chow-Liu tree learnt from the map observations")
    elif args.tree:
        tree = load_tree(args.tree)
    elif train is not None:
        from ...chow_liu import ChowLiuTree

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
    M = None
    if args.map_observations:
        M = load_observation_matrix(args.map_observations)
        if M.shape[1] != tree.n_words_:
            raise SystemExit(f"fabplace run: --map-observations has {M.shape[1]} words per row, the tree {tree.n_words_}")
    from ...evaluation.protocol import build_fabmap

    # --shards: the same map spread over shards (in this process, or on Dask with --workers/--scheduler)
    with sharded_map(args, build_fabmap(tree, cfg, train), train) as fabmap:
        matrices = compare_matrices(Z, tree, cfg, training_observations=train, map_observations=M,
                                    window=args.window, progress=not args.quiet, fabmap=fabmap)
    out = Path(args.out)
    summary, written = write_matrix_outputs(out, matrices, cfg, adapted=bool(getattr(args, "adapt", False)))
    if getattr(args, "json", False):
        print(json.dumps({**summary, "outputs": [str(out / name) for name in written]}, indent=2))
        return 0
    print(f"{Z.shape[0]} queries x {tree.n_words_} words, variant {summary['variant']}: median "
          f"{summary['median_compare_ms'] or 0:.3f} ms per query; best hypothesis is the new place for "
          f"{summary['n_best_new_place']}")
    print(f"wrote {', '.join(written)} to {out}/")
    return 0
