"""A sequence dataset whose frames live in a video or a ROS bag, written out as a layout-v1 folder.

``fabplace evaluate DATASET --images RECORDING`` reads the ground truth of ``DATASET``
(``dataset.json`` and ``loops.csv``, no ``images/`` folder needed) and the frames of
``RECORDING`` (see :mod:`fabplace.frame_sources`). ``loops.csv`` names the frames as
``fabplace run`` does in ``detections.csv``: ``frame_000123`` (position in the recording,
before ``--every``; ``frame_000123.png`` is accepted too).

The frames are decoded one at a time and written losslessly (PNG) into
``DEST/images/``, next to a copy of the ground truth whose names carry the ``.png``; the
folder is then an ordinary layout-v1 dataset, so every part of the evaluation (encoding,
baselines, route check, plots, reports) reads it as it reads any other, memory stays flat
however long the recording, and the pixels are exactly those ``fabplace run`` encodes.

Each frame's timestamp (bag header stamp or video position, see
:class:`~fabplace.frame_sources.Frame`) goes into ``DEST/timestamps.csv`` (``image,
timestamp``), which ``dataset.json`` names under ``"frame_timestamps"``;
:func:`frame_timestamps` reads it back, so the evaluation's ``detections.csv`` carries
the same ``timestamp`` column as ``fabplace run``'s.
"""
from __future__ import annotations

import csv
import io
import json
import logging
from pathlib import Path

import numpy as np

from .exceptions import DatasetError, FabplaceError, ImageError
from .frame_sources import FrameSource

logger = logging.getLogger(__name__)

__all__ = ["FRAME_SUFFIX", "TIMESTAMPS_FILE", "write_recording_dataset", "frame_timestamps"]

#: Lossless, so the evaluation sees the decoded pixels unchanged.
FRAME_SUFFIX = ".png"
#: The per-frame timestamps beside the written frames (named in ``dataset.json``).
TIMESTAMPS_FILE = "timestamps.csv"
#: The ``dataset.json`` key naming :data:`TIMESTAMPS_FILE`.
_TIMESTAMPS_KEY = "frame_timestamps"


def write_recording_dataset(dataset_dir, source: FrameSource, dest, *, on_bad_image: str = "error") -> Path:
    """Write the ground truth of ``dataset_dir`` with the frames of ``source`` as a dataset folder.

    Parameters
    ----------
    dataset_dir : path-like
        A ``kind: "sequence"`` dataset folder: ``dataset.json`` and ``loops.csv`` naming the
        frames ``frame_000123`` (``positions.csv`` too, optionally, traverse ``images``).
        Its ``images/`` folder, if any, is not read.
    source : FrameSource
        The recording (:class:`~fabplace.frame_sources.VideoFrames` or
        :class:`~fabplace.frame_sources.BagFrames`).
    dest : path-like
        Folder to write (created; earlier frames written there are replaced).
    on_bad_image : {"error", "skip"}, default "error"
        A frame that cannot be decoded: stop with its reason, or log the reason and write an
        empty file in its place, which the evaluation then treats by its own bad-image
        policy (the frame keeps its index, so the ground truth still lines up).

    Returns
    -------
    Path
        ``dest``; read it with :func:`fabplace.datasets.load_dataset`.

    Raises
    ------
    DatasetError
        ``dataset_dir`` is not a sequence dataset, or the recording holds no frame.
    ImageError
        A frame cannot be decoded and ``on_bad_image`` is ``"error"``.
    """
    import cv2

    from .io import atomic_write, atomic_write_text

    root, dest = Path(dataset_dir), Path(dest)
    meta = _sequence_meta(root)
    images = dest / "images"
    images.mkdir(parents=True, exist_ok=True)
    for old in images.glob(f"frame_*{FRAME_SUFFIX}"):  # a shorter recording must not inherit frames
        old.unlink()
    written: set[str] = set()
    stamps: list[tuple[str, float | None]] = []  # (image name, seconds), in frame order
    n_bad = 0
    for frame in source.frames():
        target = images / (frame.name + FRAME_SUFFIX)
        try:
            pixels = frame.load()
            if isinstance(pixels, (str, Path)):
                raise DatasetError(f"{frame.label}: --images takes a video or a bag, not image files")
            ok, buf = cv2.imencode(FRAME_SUFFIX, pixels if pixels.ndim == 2 else
                                   np.ascontiguousarray(pixels[:, :, ::-1]))  # RGB -> OpenCV's BGR
            if not ok:
                raise ImageError(f"{frame.label}: OpenCV could not encode the frame as PNG")
        except DatasetError:
            raise
        except (FabplaceError, ValueError, cv2.error) as exc:
            if on_bad_image == "error":
                raise ImageError(f"{frame.label}: {' '.join(str(exc).split())}") from exc
            logger.warning("bad frame, kept as an empty file: %s", exc)
            buf, n_bad = np.zeros(0, np.uint8), n_bad + 1
        with atomic_write(target) as fh:
            fh.write(buf.tobytes())
        written.add(target.name)
        stamps.append((target.name, frame.timestamp))
    if not written:
        raise DatasetError(f"{source.describe()}: the recording holds no frame")
    logger.info("%s: %d frames written to %s (%d unreadable)", source.describe(), len(written), images, n_bad)

    renamed = _renamed_csv(root / "loops.csv", {0: None, 1: None}, written, source.every)
    atomic_write_text(dest / "loops.csv", renamed)
    if (root / "positions.csv").is_file():
        atomic_write_text(dest / "positions.csv",
                          _renamed_csv(root / "positions.csv", {1: 0}, written, source.every))
    buf = io.StringIO()
    # repr: the shortest text that reads back as the same float, as detections.csv writes it
    csv.writer(buf, lineterminator="\n").writerows(
        [("image", "timestamp")] + [(n, "" if t is None else repr(float(t))) for n, t in stamps])
    atomic_write_text(dest / TIMESTAMPS_FILE, buf.getvalue())
    meta = {**meta, "frames_from": source.describe(), _TIMESTAMPS_KEY: TIMESTAMPS_FILE}
    atomic_write_text(dest / "dataset.json", json.dumps(meta, indent=2) + "\n")
    return dest


def frame_timestamps(dataset) -> dict | None:
    """The recording timestamps of a dataset written by :func:`write_recording_dataset`.

    Parameters
    ----------
    dataset : fabplace.datasets.Dataset

    Returns
    -------
    dict of str to (float or None), or None
        Image file name -> timestamp in seconds (None where the recording had none).
        None for a dataset whose ``dataset.json`` names no timestamps file (an image
        folder: its frames carry no timestamps).

    Raises
    ------
    DatasetError
        The named file is missing or malformed.
    """
    name = dataset.meta.get(_TIMESTAMPS_KEY) if isinstance(dataset.meta, dict) else None
    if name is None:
        return None
    if not isinstance(name, str) or Path(name).name != name:
        # a bare file name only: dataset.json must not point outside its folder
        raise DatasetError(f"{dataset.root / 'dataset.json'}: {_TIMESTAMPS_KEY} must be a file name in the "
                           f"dataset folder, got {name!r}")
    path = Path(dataset.root) / name
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read the frame timestamps ({exc.strerror or exc})") from None
    if not rows or [c.strip() for c in rows[0]] != ["image", "timestamp"]:
        raise DatasetError(f"{path}: the first line must be 'image,timestamp'")
    out: dict = {}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != 2:
            raise DatasetError(f"{path}, line {line}: expected 2 cells (image, timestamp), got {len(row)}")
        text = row[1].strip()
        try:
            out[row[0].strip()] = float(text) if text else None
        except ValueError:
            raise DatasetError(f"{path}, line {line}: timestamp {text!r} is not a number") from None
    return out


def _sequence_meta(root: Path) -> dict:
    path = root / "dataset.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8-sig"))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read dataset.json ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise DatasetError(f"{path}: dataset.json is not valid JSON ({' '.join(str(exc).split())[:200]})") from None
    if not isinstance(meta, dict) or meta.get("kind") != "sequence":
        kind = meta.get("kind") if isinstance(meta, dict) else None
        raise DatasetError(f"{path}: --images gives the frames of a 'sequence' dataset (one recording); "
                           f"this one is {kind!r}")
    return meta


def _renamed_csv(path: Path, name_columns: dict, written: set[str], every: int) -> str:
    """The CSV with frame names given the file suffix; rows naming unwritten frames dropped if subsampled.

    ``name_columns`` maps a column holding a frame name to the column that must read
    ``images`` for the row to be about these frames (None: every row).
    """
    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    with path.open(newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))
    out, dropped = rows[:1], 0
    for row in rows[1:]:
        new = list(row)
        mine = True
        for col, guard in name_columns.items():
            if col >= len(row) or (guard is not None and row[guard].strip() != "images"):
                continue
            name = row[col].strip()
            name = name if name.lower().endswith(FRAME_SUFFIX) else name + FRAME_SUFFIX
            new[col] = name
            mine = mine and name in written
        if not mine and every > 1:  # --every kept other frames: this pair is not in the subset
            dropped += 1
            continue
        out.append(new)  # other unknown names are left for load_dataset to report
    if dropped:
        logger.info("%s: %d rows name frames --every %d left out; dropped", path.name, dropped, every)
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(out)
    return buf.getvalue()
