"""What the commands read and write: image lists, frame ranges, output paths, tree files.

Problems with a path or a range stop the command with a one-line reason (``SystemExit``)
before any work starts.
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["IMAGE_SUFFIXES", "list_images", "frame_source", "recording_dataset", "frame_range", "training_images", "output_dir", "output_file",
           "probe_writable", "is_matrix_file", "load_tree", "save_tree"]

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff"}



def list_images(paths) -> list[Path]:
    """Files given directly, or the images in given folders (sorted names = capture order)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            if (p / "dataset.json").exists():
                from ..datasets import load_dataset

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


def frame_source(path, *, topic: str | None = None, every: int = 1):
    """The frames a command reads from ``path``: an image or dataset folder, a video or a bag.

    Parameters
    ----------
    path : path-like
        A folder of images (or a dataset folder, as :func:`list_images`), an image file, a
        video file, a ROS 1 ``.bag``, or a ROS 2 bag folder (``.db3`` or MCAP storage).
    topic : str, optional
        The image topic of a bag (``--topic``).
    every : int, default 1
        Keep every N-th frame (``--every``).

    Returns
    -------
    fabplace.frame_sources.FrameSource
    """
    from ..frame_sources import FolderFrames, is_container, open_container

    p = Path(path)
    if is_container(p) or (p.is_file() and p.suffix.lower() not in IMAGE_SUFFIXES):
        return open_container(p, topic=topic, every=every)  # anything else that is a file: tried as a video
    if topic is not None:
        raise SystemExit(f"fabplace: --topic {topic} is for ROS bags and MCAP recordings; {p} is an image "
                         "folder or file")
    return FolderFrames(list_images([p]), every=every)


def recording_dataset(dataset_dir, recording, out, *, topic: str | None = None, every: int = 1,
                      on_bad_image: str = "error"):
    """``evaluate DATASET --images RECORDING``: the dataset with its frames from a video or bag.

    The frames are written to ``OUT/frames/images/`` (PNG, lossless) beside the ground truth
    with matching names (:func:`fabplace.frame_datasets.write_recording_dataset`).

    Returns
    -------
    fabplace.datasets.Dataset
    """
    from ..datasets import load_dataset
    from ..frame_datasets import write_recording_dataset
    from ..frame_sources import is_container

    p = Path(recording)
    if p.is_dir() and not is_container(p):
        raise SystemExit(f"fabplace: --images {p}: give a video file or a ROS bag; an image folder goes in "
                         "the dataset's images/ folder")
    source = frame_source(p, topic=topic, every=every)
    return load_dataset(write_recording_dataset(dataset_dir, source, Path(out) / "frames", on_bad_image=on_bad_image))


def frame_range(text: str | None, n: int, flag: str) -> slice:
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


def training_images(paths, frames: str | None, flag: str = "--frames") -> list[Path]:
    images = list_images(paths)
    return images[frame_range(frames, len(images), flag)]


def output_dir(path, flag: str = "--out") -> Path:
    """Create the output folder ``path`` now, before any work, or stop with a one-line reason."""
    out = Path(path)
    where = f"fabplace: {flag} {out}"
    _writable_folder(out, not_folder=f"{where} exists and is not a folder",
                     cannot_create=f"{where}: cannot create the output folder",
                     not_writable=f"{where}: the output folder is not writable")
    return out


def _writable_folder(folder: Path, *, not_folder: str, cannot_create: str, not_writable: str) -> None:
    """Create ``folder`` (and its parents) and write a probe file in it, or stop with the message."""
    if folder.exists() and not folder.is_dir():
        raise SystemExit(not_folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(f"{cannot_create} ({exc.strerror or exc})") from None
    probe_writable(folder, not_writable)


def probe_writable(folder: Path, message: str) -> None:
    """Create and remove a file in ``folder``: os.access says yes to root even on /proc."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".fabplace-probe-"):
            pass
    except OSError as exc:
        raise SystemExit(f"{message} ({exc.strerror or exc})") from None


def output_file(path, flag: str = "--out") -> Path:
    """Check that the file ``path`` can be written (its folder is created now), before any work."""
    out = Path(path)
    if out.is_dir():
        raise SystemExit(f"fabplace: {flag} {out} is a folder; give a file name")
    parent, where = out.parent, f"fabplace: {flag} {out}"
    _writable_folder(parent, not_folder=f"{where}: {parent} is not a folder",
                     cannot_create=f"{where}: cannot create {parent}", not_writable=f"{where}: cannot write in {parent}")
    return out


#: File endings of observation-matrix files (``--observations FILE``).
MATRIX_SUFFIXES = (".npy", ".npz", ".yml", ".yaml", ".xml", ".json", ".gz")


def is_matrix_file(value) -> bool:
    """``--observations`` names a preset (bow+colour) or an observation-matrix file."""
    return bool(value) and (str(value).lower().endswith(MATRIX_SUFFIXES) or Path(value).is_file())


def load_tree(path):
    from ..chow_liu import ChowLiuTree

    name = str(path).lower().removesuffix(".gz")
    if name.endswith((".yml", ".yaml", ".xml", ".json")):
        from ..openfabmap_io import read_chow_liu_tree

        return read_chow_liu_tree(path)
    return ChowLiuTree.load(path)


def save_tree(tree, path) -> Path:
    name = str(path).lower().removesuffix(".gz")
    if name.endswith((".yml", ".yaml", ".xml", ".json")):
        from ..openfabmap_io import write_chow_liu_tree

        return write_chow_liu_tree(path, tree)
    return tree.save(path)


# ---------------------------------------------------------------------------- commands
