"""Loading and writing place-recognition datasets in layout v1.

Layout v1 (see ``shared/data/README.md``)::

    <dataset>/
      dataset.json    {"name", "kind": "sequence" | "traverses", "description", "source",
                       "license", "ground_truth", "positions": bool, "layout_version": 1,
                       optional "match_tolerance_frames": N}
      # kind "sequence": one traverse with loop closures inside it
      images/         frames; capture order = file names sorted as strings
      loops.csv       header "query,match"; one row per true pair, query captured after match
      # kind "traverses": a reference run and a query run of the same route
      reference/      frames of the reference traverse (sorted names = capture order)
      query/          frames of the query traverse
      matches.csv     header "query,reference"; one row per acceptable reference of a query
      positions.csv   optional, header "traverse,image,x,y" (metres)

Ground truth is always returned as a boolean matrix of shape ``(n_query, n_map)``, one row
per query, the orientation used by every fabplace metric. For a sequence the map and the
queries are the same frames, so the matrix is square and (by the layout's rule) strictly
lower-triangular.
"""
from __future__ import annotations

import csv
import datetime as _dt
import json
import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .exceptions import DatasetError

logger = logging.getLogger(__name__)

__all__ = [
    "LAYOUT_VERSION",
    "IMAGE_EXTENSIONS",
    "Dataset",
    "load_dataset",
    "write_dataset",
    "subset_sequence",
    "list_images",
]

LAYOUT_VERSION = 1
KINDS = ("sequence", "traverses")
IMAGE_EXTENSIONS = frozenset({".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff"})

# Per kind: image folders and the ground-truth CSV with its exact header. The CSV columns
# name, in order, the folder the query name and the match name live in.
_LAYOUT = {
    "sequence": {
        "folders": ("images",),
        "csv": "loops.csv",
        "header": ("query", "match"),
        "csv_folders": ("images", "images"),
    },
    "traverses": {
        "folders": ("reference", "query"),
        "csv": "matches.csv",
        "header": ("query", "reference"),
        "csv_folders": ("query", "reference"),
    },
}
_POSITIONS_HEADER = ("traverse", "image", "x", "y")
_MAX_NAMES_IN_ERROR = 5


@dataclass
class Dataset:
    """A place-recognition dataset read from a layout-v1 folder.

    Attributes
    ----------
    name : str
        ``dataset.json["name"]`` (the folder name if absent).
    kind : {"sequence", "traverses"}
        ``"sequence"``: one traverse, loop closures inside it. ``"traverses"``: a reference
        run (the map) and a query run.
    root : Path
        The dataset folder.
    meta : dict
        The parsed ``dataset.json``.
    map_images : list of Path, length n_map
        Map frames in capture order (file names sorted as strings). For a sequence, the
        frames of ``images/``; for traverses, those of ``reference/``.
    query_images : list of Path, length n_query
        Query frames in capture order. For a sequence this is the very same list object
        as ``map_images``; for traverses, the frames of ``query/``.
    ground_truth : ndarray of bool, shape (n_query, n_map)
        ``ground_truth[i, j]`` is True when (query i, map frame j) is a listed true pair:
        a row ``query=i, match=j`` of ``loops.csv`` (sequence; then ``j < i``) or
        ``query=i, reference=j`` of ``matches.csv`` (traverses).
    match_tolerance_frames : int
        ``dataset.json["match_tolerance_frames"]`` (0 if absent): a detection (i, j)
        counts as true when some listed match of i lies within this many frames of j
        (see :func:`fabplace.evaluation.metrics.dilate_ground_truth`).
    positions : dict of str to ndarray of shape (n, 2), or None
        From ``positions.csv`` when it exists: traverse name (``"images"``, ``"reference"``
        or ``"query"``) to x, y in metres, one row per frame of that traverse in capture
        order; frames without a row hold NaN.
    """

    name: str
    kind: str
    root: Path
    meta: dict
    map_images: list
    query_images: list
    ground_truth: np.ndarray
    match_tolerance_frames: int = 0
    positions: dict | None = field(default=None)

    @property
    def n_query(self) -> int:
        """Number of query frames (rows of :attr:`ground_truth`)."""
        return len(self.query_images)

    @property
    def n_map(self) -> int:
        """Number of map frames (columns of :attr:`ground_truth`)."""
        return len(self.map_images)

    @property
    def n_pairs(self) -> int:
        """Number of listed true pairs (True entries of :attr:`ground_truth`)."""
        return int(np.count_nonzero(self.ground_truth))

    def __repr__(self) -> str:  # the default repr would print every path
        return (
            f"Dataset(name={self.name!r}, kind={self.kind!r}, root={str(self.root)!r}, "
            f"n_query={self.n_query}, n_map={self.n_map}, n_pairs={self.n_pairs}, "
            f"match_tolerance_frames={self.match_tolerance_frames})"
        )


# ----------------------------------------------------------------------------- reading


def list_images(folder: str | os.PathLike) -> list[Path]:
    """Image files of ``folder`` in capture order (names sorted as strings).

    Parameters
    ----------
    folder : path-like
        Folder to list; sub-folders and hidden files are ignored. Extensions
        (case-insensitive): .png .jpg .jpeg .ppm .pgm .bmp .tif .tiff.

    Returns
    -------
    list of Path
        Empty if the folder holds no image.
    """
    folder = Path(folder)
    files = [
        p
        for p in folder.iterdir()
        if not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
    ]
    return sorted(files, key=lambda p: p.name)


def _read_meta(root: Path) -> dict:
    meta_path = root / "dataset.json"
    if not meta_path.is_file():
        raise DatasetError(
            f"{meta_path}: dataset.json is missing; a layout-v1 dataset folder must contain it "
            "(see shared/data/README.md)"
        )
    try:
        # utf-8-sig: a BOM written by a Windows editor should not make the file unreadable
        meta = json.loads(meta_path.read_text(encoding="utf-8-sig"))
    except OSError as exc:
        raise DatasetError(f"{meta_path}: cannot read dataset.json ({exc})") from exc
    except (ValueError, RecursionError) as exc:
        # ValueError: bad JSON or UTF-8, and integers beyond Python's 4300-digit limit;
        # RecursionError: absurdly deep nesting
        raise DatasetError(f"{meta_path}: dataset.json is not valid JSON "
                           f"({' '.join(str(exc).split())[:200]})") from exc
    if not isinstance(meta, dict):
        raise DatasetError(f"{meta_path}: dataset.json must hold a JSON object, got {type(meta).__name__}")

    version = meta.get("layout_version")
    if version is None:
        raise DatasetError(f"{meta_path}: 'layout_version' is missing (expected {LAYOUT_VERSION})")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise DatasetError(
            f"{meta_path}: 'layout_version' must be a positive integer, got {version!r}"
        )
    if version > LAYOUT_VERSION:
        raise DatasetError(
            f"{meta_path}: layout_version {version} is newer than the layout this fabplace "
            f"reads (version {LAYOUT_VERSION}); upgrade fabplace"
        )

    kind = meta.get("kind")
    if kind not in KINDS:
        raise DatasetError(
            f"{meta_path}: unknown dataset kind {kind!r}; expected one of {', '.join(map(repr, KINDS))}"
        )

    tol = meta.get("match_tolerance_frames", 0)
    if tol is None:
        tol = 0
    if isinstance(tol, bool) or not isinstance(tol, int) or tol < 0:
        raise DatasetError(
            f"{meta_path}: 'match_tolerance_frames' must be a non-negative integer, got {tol!r}"
        )
    return meta


def _read_csv(path: Path, header: Sequence[str]) -> list[tuple[int, list[str]]]:
    """Rows of a CSV whose header must be exactly ``header``; returns (line number, cells)."""
    if not path.is_file():
        raise DatasetError(f"{path}: file is missing (header {','.join(header)!r} expected)")
    try:
        # utf-8-sig: a BOM written by a spreadsheet should not break the header check
        with path.open(newline="", encoding="utf-8-sig") as fh:
            lines = list(csv.reader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise DatasetError(f"{path}: cannot parse CSV ({exc})") from exc
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read CSV ({exc})") from exc
    if not lines:
        raise DatasetError(f"{path}: file is empty; the header {','.join(header)!r} is required")
    got = tuple(cell.strip() for cell in lines[0])
    if got != tuple(header):
        raise DatasetError(
            f"{path}: wrong CSV header {','.join(lines[0])!r}; expected exactly {','.join(header)!r}"
        )
    rows = []
    for lineno, cells in enumerate(lines[1:], start=2):
        if not cells or all(not c.strip() for c in cells):
            continue  # blank line
        if len(cells) != len(header):
            raise DatasetError(
                f"{path}: line {lineno} has {len(cells)} fields, expected {len(header)} "
                f"({','.join(header)})"
            )
        rows.append((lineno, [c.strip() for c in cells]))
    return rows


def _unknown_names_error(csv_path: Path, folder: str, unknown: list[str]) -> DatasetError:
    shown = ", ".join(repr(n) for n in unknown[:_MAX_NAMES_IN_ERROR])
    more = f" and {len(unknown) - _MAX_NAMES_IN_ERROR} more" if len(unknown) > _MAX_NAMES_IN_ERROR else ""
    return DatasetError(
        f"{csv_path}: {len(unknown)} file name(s) not found in {folder}/: {shown}{more}"
    )


def _folder_images(root: Path, folder: str, allow_missing: bool) -> list[Path]:
    path = root / folder
    if not path.is_dir():
        if allow_missing:
            logger.warning("%s: image folder is missing; frames are taken from the CSV names", path)
            return []
        raise DatasetError(f"{path}: image folder {folder}/ is missing")
    try:
        images = list_images(path)
    except OSError as exc:
        raise DatasetError(f"{path}: cannot list image folder {folder}/ ({exc})") from exc
    if not images and not allow_missing:
        raise DatasetError(
            f"{path}: image folder {folder}/ holds no image "
            f"(extensions {', '.join(sorted(IMAGE_EXTENSIONS))})"
        )
    return images


def _read_positions(root: Path, frames: dict[str, list[Path]]) -> dict[str, np.ndarray]:
    path = root / "positions.csv"
    rows = _read_csv(path, _POSITIONS_HEADER)
    index = {t: {p.name: k for k, p in enumerate(imgs)} for t, imgs in frames.items()}
    out = {t: np.full((len(imgs), 2), np.nan) for t, imgs in frames.items()}
    seen: set[tuple[str, str]] = set()
    unknown: list[str] = []
    for lineno, (traverse, image, x, y) in rows:
        if traverse not in index:
            raise DatasetError(
                f"{path}: line {lineno}: unknown traverse {traverse!r}; expected one of "
                f"{', '.join(map(repr, index))}"
            )
        k = index[traverse].get(image)
        if k is None:
            unknown.append(f"{traverse}/{image}")
            continue
        if (traverse, image) in seen:
            raise DatasetError(f"{path}: line {lineno}: duplicate position for {traverse}/{image}")
        seen.add((traverse, image))
        try:
            xy = (float(x), float(y))
        except ValueError:
            raise DatasetError(f"{path}: line {lineno}: x, y must be numbers, got {x!r}, {y!r}") from None
        if not np.all(np.isfinite(xy)):
            raise DatasetError(f"{path}: line {lineno}: x, y must be finite, got {x!r}, {y!r}")
        out[traverse][k] = xy
    if unknown:
        raise _unknown_names_error(path, "the image folders", unknown)
    used = {t for t, _ in seen}
    return {t: a for t, a in out.items() if t in used}


def load_dataset(path: str | os.PathLike, *, allow_missing_images: bool = False) -> Dataset:
    """Read and validate a layout-v1 dataset folder.

    Parameters
    ----------
    path : path-like
        The dataset folder (or its ``dataset.json``).
    allow_missing_images : bool, default False
        If True, an image folder may be missing or empty, and file names listed in the CSV
        but absent from the folder are accepted: the frame list is then the union of the
        image files present and the names in the CSV, sorted (a warning is logged). Use it
        to evaluate saved results without the images; the frame indices then only match
        the complete dataset if every frame appears in the folder or the CSV.

    Returns
    -------
    Dataset

    Raises
    ------
    DatasetError
        The folder does not follow layout v1. The message names the file and the problem:
        missing or unparseable ``dataset.json``, a newer ``layout_version``, an unknown
        ``kind``, a missing or empty image folder, a wrong CSV header, file names in the CSV
        that are not in their folder, or (sequence) a loop whose query is not captured after
        its match.
    """
    root = Path(path)
    if root.is_file() and root.name == "dataset.json":
        root = root.parent
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset folder does not exist")
    root = root.resolve()
    meta = _read_meta(root)
    kind = meta["kind"]
    spec = _LAYOUT[kind]

    frames = {f: _folder_images(root, f, allow_missing_images) for f in spec["folders"]}
    csv_path = root / spec["csv"]
    rows = _read_csv(csv_path, spec["header"])

    if allow_missing_images:
        # add the CSV names that have no file, so their rows still land somewhere
        for col, folder in enumerate(spec["csv_folders"]):
            have = {p.name for p in frames[folder]}
            extra = {cells[col] for _, cells in rows} - have
            if extra:
                logger.warning(
                    "%s: %d name(s) in %s have no file in %s/; kept as frames without image",
                    root, len(extra), spec["csv"], folder,
                )
                frames[folder] = sorted(
                    frames[folder] + [root / folder / n for n in extra], key=lambda p: p.name
                )
        for folder, imgs in frames.items():
            if not imgs:
                raise DatasetError(
                    f"{root / folder}: no image in {folder}/ and none named in {spec['csv']}"
                )

    index = {f: {p.name: k for k, p in enumerate(imgs)} for f, imgs in frames.items()}
    q_folder, m_folder = spec["csv_folders"]
    q_index, m_index = index[q_folder], index[m_folder]

    q_idx = np.empty(len(rows), dtype=np.intp)
    m_idx = np.empty(len(rows), dtype=np.intp)
    unknown: dict[str, list[str]] = {q_folder: [], m_folder: []}
    for r, (_, (qname, mname)) in enumerate(rows):
        qi = q_index.get(qname)
        mi = m_index.get(mname)
        if qi is None:
            unknown[q_folder].append(qname)
        if mi is None:
            unknown[m_folder].append(mname)
        q_idx[r] = -1 if qi is None else qi
        m_idx[r] = -1 if mi is None else mi
    for folder, names in unknown.items():
        if names:
            raise _unknown_names_error(csv_path, folder, list(dict.fromkeys(names)))

    if kind == "sequence":
        bad = np.flatnonzero(q_idx <= m_idx)
        if bad.size:
            r = int(bad[0])
            lineno, (qname, mname) = rows[r]
            raise DatasetError(
                f"{csv_path}: line {lineno}: query {qname!r} is not captured after its match "
                f"{mname!r} ({bad.size} such row(s)); loops.csv rows must have the later frame "
                "as query (capture order = sorted file names)"
            )
        map_images = frames["images"]
        query_images = map_images
    else:
        map_images = frames["reference"]
        query_images = frames["query"]

    gt = np.zeros((len(query_images), len(map_images)), dtype=bool)
    gt[q_idx, m_idx] = True
    if gt.sum() != len(rows):
        logger.info("%s: %d duplicate row(s) ignored", csv_path, len(rows) - int(gt.sum()))

    positions = None
    if (root / "positions.csv").is_file():
        positions = _read_positions(root, frames)
    elif meta.get("positions") is True:
        raise DatasetError(
            f"{root / 'dataset.json'}: 'positions' is true but positions.csv is missing"
        )

    ds = Dataset(
        name=str(meta.get("name") or root.name),
        kind=kind,
        root=root,
        meta=meta,
        map_images=map_images,
        query_images=query_images,
        ground_truth=gt,
        match_tolerance_frames=int(meta.get("match_tolerance_frames") or 0),
        positions=positions,
    )
    logger.info("loaded %r", ds)
    return ds


def subset_sequence(dataset: Dataset, indices: Iterable[int]) -> Dataset:
    """Keep only some frames of a sequence dataset (e.g. to drop dark frames or subsample).

    Parameters
    ----------
    dataset : Dataset
        A ``kind == "sequence"`` dataset.
    indices : iterable of int
        Frame indices to keep; they are sorted and de-duplicated so capture order holds.

    Returns
    -------
    Dataset
        Same root and metadata; ``ground_truth`` restricted to the kept rows and columns
        and ``positions`` to the kept frames. ``match_tolerance_frames`` is kept unchanged
        although it now counts frames of the subset.
    """
    if dataset.kind != "sequence":
        raise ValueError(f"subset_sequence needs a 'sequence' dataset, got kind {dataset.kind!r}")
    idx = np.unique(np.asarray(list(indices), dtype=np.intp))
    n = dataset.n_map
    if idx.size and (idx[0] < 0 or idx[-1] >= n):
        raise ValueError(f"indices must lie in [0, {n}), got range [{idx[0]}, {idx[-1]}]")
    images = [dataset.map_images[k] for k in idx]
    positions = None
    if dataset.positions is not None:
        positions = {t: a[idx] if len(a) == n else a for t, a in dataset.positions.items()}
    return Dataset(
        name=dataset.name,
        kind=dataset.kind,
        root=dataset.root,
        meta=dict(dataset.meta),
        map_images=images,
        query_images=images,
        ground_truth=dataset.ground_truth[np.ix_(idx, idx)].copy(),
        match_tolerance_frames=dataset.match_tolerance_frames,
        positions=positions,
    )


# ----------------------------------------------------------------------------- writing


def _dest_names(sources: Sequence[Path], rename: bool, what: str) -> list[str]:
    for p in sources:
        if not p.is_file():
            raise FileNotFoundError(f"{what}: source image {p} does not exist")
        if p.suffix.lower() not in IMAGE_EXTENSIONS:
            raise ValueError(f"{what}: {p} does not have an image extension ({sorted(IMAGE_EXTENSIONS)})")
    if rename:
        width = max(6, len(str(len(sources))))
        return [f"{k:0{width}d}{p.suffix.lower()}" for k, p in enumerate(sources)]
    names = [p.name for p in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"{what}: source file names are not unique; pass rename=True")
    if names != sorted(names):
        raise ValueError(
            f"{what}: sorting the file names would change the given capture order; "
            "pass rename=True to name the copies by index"
        )
    return names


def _pair_index(item, names: list[str], lookup: dict[str, int], what: str) -> int:
    if isinstance(item, (int, np.integer)) and not isinstance(item, bool):
        k = int(item)
        if not 0 <= k < len(names):
            raise ValueError(f"pairs: {what} index {k} out of range [0, {len(names)})")
        return k
    name = Path(str(item)).name
    if name not in lookup:
        raise ValueError(f"pairs: {what} {item!r} is not one of the written file names")
    return lookup[name]


def write_dataset(
    path: str | os.PathLike,
    *,
    name: str,
    kind: str,
    images: Sequence[str | os.PathLike] | None = None,
    reference: Sequence[str | os.PathLike] | None = None,
    query: Sequence[str | os.PathLike] | None = None,
    pairs: Iterable[tuple],
    description: str = "",
    source: str = "",
    license: str = "",
    ground_truth: str = "",
    match_tolerance_frames: int | None = None,
    rename: bool = False,
) -> Path:
    """Write a layout-v1 dataset folder (used to build small samples such as the demo).

    Parameters
    ----------
    path : path-like
        Destination folder; must not exist or be empty.
    name, description, source, license, ground_truth : str
        Stored in ``dataset.json`` (``ground_truth`` says how the pairs were defined).
    kind : {"sequence", "traverses"}
    images : sequence of path-like
        Sequence kind: source frames in capture order, copied into ``images/``.
    reference, query : sequence of path-like
        Traverses kind: source frames of each run in capture order.
    pairs : iterable of (query, match)
        True pairs, each item an index into the frame list (``images``; for traverses
        ``query`` then ``reference``) or a destination file name. Sequence pairs must have
        the query after the match.
    match_tolerance_frames : int, optional
        Stored in ``dataset.json`` when given.
    rename : bool, default False
        Name the copies ``000000.ext``, ``000001.ext``... by position. Otherwise the source
        file names are kept, which must be unique and already sort in capture order.

    Returns
    -------
    Path
        The dataset folder; read it back with :func:`load_dataset`.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind == "sequence":
        if images is None or reference is not None or query is not None:
            raise ValueError("kind 'sequence' takes images=..., not reference/query")
        folders = {"images": [Path(p) for p in images]}
        order = ("images", "images")
    else:
        if reference is None or query is None or images is not None:
            raise ValueError("kind 'traverses' takes reference=... and query=..., not images")
        folders = {"reference": [Path(p) for p in reference], "query": [Path(p) for p in query]}
        order = ("query", "reference")
    for folder, srcs in folders.items():
        if not srcs:
            raise ValueError(f"{folder}: at least one image is required")
    if match_tolerance_frames is not None and (
        isinstance(match_tolerance_frames, bool)
        or not isinstance(match_tolerance_frames, (int, np.integer))
        or match_tolerance_frames < 0
    ):
        raise ValueError(f"match_tolerance_frames must be a non-negative int, got {match_tolerance_frames!r}")

    dest_names = {f: _dest_names(s, rename, f) for f, s in folders.items()}
    lookups = {f: {n: k for k, n in enumerate(ns)} for f, ns in dest_names.items()}
    rows = []
    for item in pairs:
        if len(item) != 2:
            raise ValueError(f"pairs: each item must be (query, match), got {item!r}")
        qi = _pair_index(item[0], dest_names[order[0]], lookups[order[0]], "query")
        mi = _pair_index(item[1], dest_names[order[1]], lookups[order[1]], "match")
        if kind == "sequence" and qi <= mi:
            raise ValueError(f"pairs: query {qi} must be captured after its match {mi}")
        rows.append((dest_names[order[0]][qi], dest_names[order[1]][mi]))

    root = Path(path)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise FileExistsError(f"{root}: destination exists and is not an empty folder")
    root.mkdir(parents=True, exist_ok=True)
    for folder, srcs in folders.items():
        (root / folder).mkdir()
        for src, dst in zip(srcs, dest_names[folder]):
            shutil.copy2(src, root / folder / dst)

    header = _LAYOUT[kind]["header"]
    with (root / _LAYOUT[kind]["csv"]).open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(sorted(set(rows)))

    meta = {
        "name": name,
        "kind": kind,
        "description": description,
        "source": source,
        "license": license,
        "ground_truth": ground_truth,
        "positions": False,
        "layout_version": LAYOUT_VERSION,
    }
    if match_tolerance_frames is not None:
        meta["match_tolerance_frames"] = int(match_tolerance_frames)
    (root / "dataset.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")

    counts = ", ".join(f"{len(s)} {f}" for f, s in folders.items())
    parents = sorted({str(p.resolve().parent) for s in folders.values() for p in s})
    today = _dt.date.today().isoformat()
    (root / "PROVENANCE.md").write_text(
        f"# {name}\n\n- {today}: written by fabplace.datasets.write_dataset: {counts} image(s) "
        f"copied{' and renamed by index' if rename else ''} from {', '.join(parents)}; "
        f"{len(set(rows))} pair(s). Source: {source or 'not stated'}. "
        f"License: {license or 'not stated'}.\n",
        encoding="utf-8",
    )
    logger.info("wrote dataset %r to %s (%s, %d pairs)", name, root, counts, len(set(rows)))
    return root
