"""Read and write openFABMAP's OpenCV FileStorage files (``.yml``, ``.yaml``, ``.xml``, ``.json``).

openFABMAP (``samples/openFABMAPcli.cpp``) stores each of its artefacts as one matrix node of an
OpenCV FileStorage file (``%YAML:1.0`` + ``!!opencv-matrix``):

========================  =================  ==========================================
node                      dtype              shape / meaning
========================  =================  ==========================================
``Vocabulary``            float32 (``f``)    (K, D) word centres (D = 128 for SIFT)
``ChowLiuTree``           float64 (``d``)    (4, V) parent (root = itself), p(z=1),
                                             p(z=1 | parent=1), p(z=1 | parent=0)
``BOWImageDescs``         float32 (``f``)    (n, V) BoW histograms, value > 0 = observed
========================  =================  ==========================================

Results: openFABMAP's command-line sample writes its confusion matrix as *plain text*, not as a
FileStorage node, so there is no openFABMAP node name to follow. :func:`write_results` /
:func:`read_results` therefore store fabplace's (n, n + 1) posterior matrix (column 0 = new
place, column j + 1 = place j) as a float64 FileStorage matrix under the node ``"Results"``
(:data:`RESULTS_NODE`), which OpenCV / openFABMAP code reads with ``fs["Results"] >> mat``.

All parsing is done by OpenCV's ``cv2.FileStorage``. Writes are atomic (temporary file with the
same suffix in the same folder, then ``os.replace``). Round trips are bit-exact (OpenCV prints
float64 with 17 and float32 with 9 significant digits) except that OpenCV writes -0.0 as 0.0. Every problem with a file raises
:class:`~fabplace.exceptions.FormatError` naming the file.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .chow_liu import ChowLiuTree
from .exceptions import FormatError
from .io import atomic_temp_file
from .vocabulary import Vocabulary

logger = logging.getLogger(__name__)

VOCABULARY_NODE = "Vocabulary"
TREE_NODE = "ChowLiuTree"
BOW_NODE = "BOWImageDescs"
RESULTS_NODE = "Results"

# File name endings cv2.FileStorage recognises (it picks the format from the name when writing).
_FORMATS = (".yml", ".yaml", ".xml", ".json")

__all__ = [
    "VOCABULARY_NODE", "TREE_NODE", "BOW_NODE", "RESULTS_NODE",
    "read_vocabulary", "write_vocabulary",
    "read_chow_liu_tree", "write_chow_liu_tree",
    "read_bow_descriptors", "write_bow_descriptors",
    "read_results", "write_results",
    "read_text_results", "write_text_results",
]


def _cv2():
    import cv2  # imported lazily: only this module needs OpenCV's persistence

    return cv2


def _storage_suffix(path: Path) -> str:
    """The name ending cv2 needs to see on the temporary file (e.g. ``.yml`` or ``.yml.gz``)."""
    name = path.name.lower()
    for ext in _FORMATS:
        for end in (ext, ext + ".gz"):
            if name.endswith(end):
                return path.name[len(path.name) - len(end):]
    raise ValueError(f"{path}: unsupported file name ending; use one of "
                     f"{', '.join(_FORMATS)} (optionally + '.gz'), e.g. 'tree.yml'")


def _write_matrix(path, node: str, mat: np.ndarray) -> Path:
    """Write one matrix node atomically: temp file beside ``path``, then ``os.replace``."""
    cv2 = _cv2()
    path = Path(path)
    suffix = _storage_suffix(path)
    # the temporary file of fabplace.io.atomic_write (writer pid inside), so a writer killed
    # mid-save leaves a file the next save recognises as stale and removes
    with atomic_temp_file(path, suffix=suffix) as (fd, tmp):
        os.close(fd)  # OpenCV opens the file by name
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        if not fs.isOpened():
            raise OSError(f"{path}: OpenCV could not open a temporary file {tmp} for writing")
        try:
            fs.write(node, np.ascontiguousarray(mat))
        finally:
            fs.release()
        with open(tmp, "rb+") as fh:  # flush to disk before the rename makes it visible
            os.fsync(fh.fileno())
    logger.debug("wrote node %r %s %s to %s", node, mat.shape, mat.dtype, path)
    return path


# single-channel FileStorage element codes and their numpy types
_DT_CODES = {"u": np.uint8, "c": np.int8, "w": np.uint16, "s": np.int16, "i": np.int32,
             "f": np.float32, "d": np.float64, "h": np.float16}


def _cv_message(exc) -> str:
    """The useful last line of a cv2 error (cv2 sometimes wraps it in SystemError)."""
    cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ else exc
    text = str(cause).strip()
    return " ".join(text.splitlines()[-1].split())[:200] if text else type(cause).__name__


def _read_matrix(path, node: str) -> np.ndarray:
    """Read matrix node ``node`` of a FileStorage file; FormatError naming the file on failure.

    ``rows``, ``cols``, ``dt`` and the number of ``data`` values are checked before OpenCV
    builds the matrix, so a header that disagrees with its data, an unknown element type or
    absurd sizes give a clear message (and no huge allocation) instead of a cv2 assertion.
    """
    cv2 = _cv2()
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file (expected an openFABMAP FileStorage file "
                          f"with node {node!r})")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError, UnicodeDecodeError) as exc:
        # cv2 reports parse errors as cv2.error, sometimes wrapped in SystemError
        raise FormatError(f"{path}: not a readable OpenCV FileStorage file "
                          f"({_cv_message(exc)})") from exc
    try:
        if not fs.isOpened():
            raise FormatError(f"{path}: OpenCV could not open the file as FileStorage")
        n = fs.getNode(node)
        if n.empty() or n.isNone():
            top = fs.root().keys() if fs.root().isMap() else []
            raise FormatError(f"{path} has no node {node!r} (nodes present: "
                              f"{', '.join(map(repr, top[:10])) or 'none'})")
        if not n.isMap():
            raise FormatError(f"{path}: node {node!r} is not an !!opencv-matrix")
        rows, cols, dt, data = (n.getNode(k) for k in ("rows", "cols", "dt", "data"))
        if not (rows.isInt() and cols.isInt()):
            raise FormatError(f"{path}: node {node!r} is not a 2-D !!opencv-matrix (integer "
                              "'rows' and 'cols' are required)")
        r, c = int(rows.real()), int(cols.real())
        if r < 0 or c < 0:
            raise FormatError(f"{path}: node {node!r} has negative size rows={r}, cols={c}")
        code = dt.string() if dt.isString() else None
        if code not in _DT_CODES:
            raise FormatError(f"{path}: node {node!r} has element type dt={code!r}; expected a "
                              f"single-channel type, one of {', '.join(_DT_CODES)}")
        if data.isSeq() and data.size() != r * c:
            raise FormatError(f"{path}: node {node!r} declares rows={r} x cols={c} = {r * c} "
                              f"values but its data holds {data.size()}")
        if r == 0:  # cv2 returns None for a 0-row matrix; keep its column count
            return np.zeros((0, c), dtype=_DT_CODES[code])
        mat = n.mat()
        if mat is None:
            raise FormatError(f"{path}: node {node!r} is not a readable !!opencv-matrix")
    except (cv2.error, SystemError, UnicodeDecodeError) as exc:
        # UnicodeDecodeError: the bindings decode node names and strings as UTF-8
        raise FormatError(f"{path}: node {node!r} is not a readable !!opencv-matrix "
                          f"({_cv_message(exc)})") from exc
    finally:
        fs.release()
    mat = np.asarray(mat)
    if mat.ndim == 1:  # a single-column cv::Mat comes back as (rows,) in some builds
        mat = mat[:, None]
    if mat.ndim != 2 or mat.shape != (r, c):
        raise FormatError(f"{path}: node {node!r} has shape {mat.shape}; expected a "
                          f"single-channel ({r}, {c}) matrix")
    return mat


def _require_float(path, node, mat, allowed):
    if mat.dtype not in allowed:
        names = " or ".join(np.dtype(d).name for d in allowed)
        raise FormatError(f"{path}: node {node!r} has dtype {mat.dtype}; expected {names}")


def _require_finite(path, node, mat):
    if mat.dtype.kind == "f" and not np.isfinite(mat).all():
        raise FormatError(f"{path}: node {node!r} contains NaN or inf")


# ------------------------------------------------------------------------------- vocabulary
def read_vocabulary(path: str | os.PathLike) -> Vocabulary:
    """Read openFABMAP's vocabulary (node ``"Vocabulary"``).

    Parameters
    ----------
    path : path-like
        FileStorage file holding a float32 matrix of shape (K, D) (D = 128 for SIFT).

    Returns
    -------
    Vocabulary
        Fitted, euclidean, ``words_`` of shape (K, D) float32, bit-identical to the file.

    Raises
    ------
    FormatError
        Missing or unparsable file, no ``Vocabulary`` node, not float32, no rows, NaN/inf.
    """
    mat = _read_matrix(path, VOCABULARY_NODE)
    _require_float(path, VOCABULARY_NODE, mat, (np.float32,))
    if mat.shape[0] < 1 or mat.shape[1] < 1:
        raise FormatError(f"{path}: node 'Vocabulary' has shape {mat.shape}; expected (K, D) "
                          "with K >= 1 words")
    _require_finite(path, VOCABULARY_NODE, mat)
    return Vocabulary.from_words(mat, metric="euclidean")


def write_vocabulary(path: str | os.PathLike, vocabulary: Vocabulary) -> Path:
    """Write a euclidean vocabulary as openFABMAP's ``Vocabulary`` node (float32 (K, D)).

    Parameters
    ----------
    path : path-like
        Destination ending in ``.yml``/``.yaml``/``.xml``/``.json`` (optionally ``.gz``).
    vocabulary : Vocabulary
        Fitted, ``metric_ == "euclidean"`` (openFABMAP has no binary vocabularies).

    Returns
    -------
    Path
    """
    if not isinstance(vocabulary, Vocabulary):
        raise TypeError(f"vocabulary must be a fabplace Vocabulary, got {type(vocabulary).__name__}")
    vocabulary._check_fitted()
    if vocabulary.metric_ != "euclidean":
        raise ValueError(f"openFABMAP vocabularies are float32 euclidean centres; this one is "
                         f"{vocabulary.metric_!r}")
    return _write_matrix(path, VOCABULARY_NODE, np.asarray(vocabulary.words_, dtype=np.float32))


# -------------------------------------------------------------------------------- tree
def read_chow_liu_tree(path: str | os.PathLike) -> ChowLiuTree:
    """Read openFABMAP's Chow-Liu tree (node ``"ChowLiuTree"``).

    Parameters
    ----------
    path : path-like
        FileStorage file holding a float64 (or float32) matrix of shape (4, V): row 0 = parent
        word index (a root is its own parent), rows 1-3 = p(z=1), p(z=1 | z_parent=1),
        p(z=1 | z_parent=0).

    Returns
    -------
    ChowLiuTree
        Same as ``ChowLiuTree.from_openfabmap(matrix)``.

    Raises
    ------
    FormatError
        Missing or unparsable file, no node, not 4 rows, not float, NaN/inf, or invalid tree
        (bad parent indices, probabilities outside [0, 1], or degenerate probabilities that
        FAB-MAP cannot use: see :meth:`ChowLiuTree.degenerate_words`).
    """
    mat = _read_matrix(path, TREE_NODE)
    _require_float(path, TREE_NODE, mat, (np.float64, np.float32))
    if mat.shape[0] != 4 or mat.shape[1] < 1:
        raise FormatError(f"{path}: node 'ChowLiuTree' has shape {mat.shape}; openFABMAP trees "
                          "have 4 rows (parent, p, p|parent=1, p|parent=0) and V >= 1 columns")
    _require_finite(path, TREE_NODE, mat)
    try:
        tree = ChowLiuTree.from_openfabmap(mat.astype(np.float64))
    except (ValueError, TypeError) as exc:
        raise FormatError(f"{path}: node 'ChowLiuTree' is not a valid tree: {exc}") from exc
    # openFABMAP smooths every probability into (0, 1); exact 0s and 1s that make FAB-MAP's
    # terms 0/0 mean a damaged or hand-made file, and would otherwise only fail later,
    # inside FAB-MAP, with a message that no longer names this file
    bad = tree.degenerate_words()
    if bad.size:
        q = int(bad[0])
        raise FormatError(
            f"{path}: node 'ChowLiuTree' is degenerate: {bad.size} word(s) (first: word {q}, "
            f"p = {tree.p_[q]:g}, p|parent=1 = {tree.p_given_parent_present_[q]:g}, "
            f"p|parent=0 = {tree.p_given_parent_absent_[q]:g}) have probabilities of exactly 0 "
            "or 1 that make FAB-MAP's observation model 0/0 (openFABMAP trees are smoothed)")
    return tree


def write_chow_liu_tree(path: str | os.PathLike, tree: ChowLiuTree) -> Path:
    """Write a fitted tree as openFABMAP's ``ChowLiuTree`` node (float64 (4, V)).

    Parameters
    ----------
    path : path-like
        Destination ending in ``.yml``/``.yaml``/``.xml``/``.json`` (optionally ``.gz``).
    tree : ChowLiuTree
        Fitted. Only what openFABMAP stores is kept (parents and the three probability rows;
        not ``edge_mi_`` or ``n_samples_``).

    Returns
    -------
    Path
    """
    if not isinstance(tree, ChowLiuTree):
        raise TypeError(f"tree must be a fabplace ChowLiuTree, got {type(tree).__name__}")
    return _write_matrix(path, TREE_NODE, tree.to_openfabmap().astype(np.float64, copy=False))


# ------------------------------------------------------------------------- observations
def read_bow_descriptors(path: str | os.PathLike, node: str = BOW_NODE) -> np.ndarray:
    """Read openFABMAP's BoW image descriptors as binary observations.

    Parameters
    ----------
    path : path-like
        FileStorage file holding a float32 (or float64) matrix of shape (n, V) (one BoW
        histogram per image, in capture order).
    node : str, default="BOWImageDescs"

    Returns
    -------
    ndarray of uint8, shape (n, V)
        1 where the histogram value is > 0 (word observed), else 0. A 0-row node gives (0, V).

    Raises
    ------
    FormatError
        Missing or unparsable file, node absent, not float, NaN/inf, negative values.
    """
    mat = _read_matrix(path, node)
    _require_float(path, node, mat, (np.float32, np.float64))
    _require_finite(path, node, mat)
    if mat.size and mat.min() < 0:
        raise FormatError(f"{path}: node {node!r} has negative values; BoW histograms are >= 0")
    return (mat > 0).astype(np.uint8)


def write_bow_descriptors(path: str | os.PathLike, observations,
                          node: str = BOW_NODE) -> Path:
    """Write observations as openFABMAP BoW descriptors (float32 (n, V), 1.0 = observed).

    Parameters
    ----------
    path : path-like
        Destination ending in ``.yml``/``.yaml``/``.xml``/``.json`` (optionally ``.gz``).
    observations : array-like of {0, 1} or bool, or non-negative counts, shape (n, V)
        Any value > 0 is written as 1.0 (openFABMAP only tests > 0). ``scipy.sparse`` accepted.
    node : str, default="BOWImageDescs"

    Returns
    -------
    Path
    """
    if hasattr(observations, "toarray"):
        observations = observations.toarray()
    X = np.asarray(observations)
    if X.dtype == object or X.dtype.kind not in "biuf":
        raise TypeError(f"observations have dtype {X.dtype}; expected bool, integers or floats")
    if X.ndim != 2:
        raise ValueError(f"observations must be 2-D (n_images, n_words), got shape {X.shape}")
    if X.shape[1] < 1:
        raise ValueError(f"observations need at least one word column, got shape {X.shape}")
    if X.dtype.kind == "f" and not np.isfinite(X).all():
        raise ValueError("observations contain NaN or inf")
    if X.size and X.dtype.kind in "if" and X.min() < 0:
        raise ValueError("observations must be >= 0 (value > 0 = observed)")
    return _write_matrix(path, node, (X > 0).astype(np.float32))


# ----------------------------------------------------------------------------- results
def read_results(path: str | os.PathLike) -> np.ndarray:
    """Read a posterior matrix written by :func:`write_results` (node ``"Results"``).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    ndarray of float64, shape (n, n + 1)
        Column 0 = new place, column j + 1 = place j.

    Raises
    ------
    FormatError
        Missing or unparsable file, no ``Results`` node, not float64, shape not (n, n + 1),
        NaN/inf.
    """
    mat = _read_matrix(path, RESULTS_NODE)
    _require_float(path, RESULTS_NODE, mat, (np.float64,))
    n = mat.shape[0]
    if mat.shape[1] != n + 1:
        raise FormatError(f"{path}: node 'Results' has shape {mat.shape}; expected (n, n + 1) "
                          "(column 0 = new place)")
    _require_finite(path, RESULTS_NODE, mat)
    return mat


def _posterior_matrix(posteriors) -> np.ndarray:
    """Validated float64 (n, n + 1) posterior matrix (both results writers)."""
    P = np.asarray(posteriors)
    if P.dtype == object or P.dtype.kind not in "biuf":
        raise TypeError(f"posteriors have dtype {P.dtype}; expected floats")
    P = P.astype(np.float64, copy=False)
    if P.ndim != 2 or P.shape[1] != P.shape[0] + 1:
        raise ValueError(f"posteriors must have shape (n, n + 1) (column 0 = new place), "
                         f"got {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("posteriors contain NaN or inf; write 0 for non-existent hypotheses")
    return P


def write_results(path: str | os.PathLike, posteriors) -> Path:
    """Write an (n, n + 1) posterior matrix as float64 node ``"Results"``.

    openFABMAP's own sample writes its confusion matrix as plain text, so this node name is
    fabplace's choice (see the module docstring).

    Parameters
    ----------
    path : path-like
        Destination ending in ``.yml``/``.yaml``/``.xml``/``.json`` (optionally ``.gz``).
    posteriors : array-like of float, shape (n, n + 1)
        Column 0 = new place, column j + 1 = place j; finite (use 0 for hypotheses that did
        not exist yet, not NaN).

    Returns
    -------
    Path
    """
    return _write_matrix(path, RESULTS_NODE, _posterior_matrix(posteriors))


# ------------------------------------------------------------------ plain-text results
def read_text_results(path: str | os.PathLike) -> np.ndarray:
    """Read the plain-text confusion matrix written by openFABMAP's command-line sample.

    ``openFABMAPcli`` (``RunOpenFABMAP``, "all" mode) writes an n x n matrix, one row per
    query, values separated by spaces: entry (i, i) is p(new place | Z_i) and entry (i, j),
    j < i, is p(place j | Z_i) (place j = test image j); the rest are 0. This converts it to
    fabplace's layout.

    Parameters
    ----------
    path : path-like
        Text file of n lines with n numbers each.

    Returns
    -------
    ndarray of float64, shape (n, n + 1)
        Column 0 = new place (the diagonal), column j + 1 = place j (the lower triangle);
        entries for places that did not exist yet (j >= i) are 0.

    Raises
    ------
    FormatError
        Missing file, a non-numeric token, ragged or non-square matrix, NaN/inf, negative
        values or rows that are not probabilities (sum far from 1).
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file (expected openFABMAP's text results)")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: cannot read as text ({exc})") from exc
    rows = [line.split() for line in text.splitlines() if line.strip()]
    n = len(rows)
    # check the shape before allocating n x n (a long file of short lines would ask for GBs)
    for i, toks in enumerate(rows):
        if len(toks) != n:
            raise FormatError(f"{path}: line {i + 1} has {len(toks)} values; openFABMAP's "
                              f"results are a square matrix ({n} lines, so {n} values each)")
    M = np.zeros((n, n), dtype=np.float64)
    for i, toks in enumerate(rows):
        try:
            M[i] = [float(t) for t in toks]
        except ValueError as exc:
            raise FormatError(f"{path}: line {i + 1}: {str(exc)[:120]}") from None
    if not np.isfinite(M).all():
        raise FormatError(f"{path}: contains NaN or inf")
    if n and M.min() < 0:
        raise FormatError(f"{path}: contains negative values; expected probabilities")
    if n and np.triu(M, 1).any():
        i, j = np.argwhere(np.triu(M, 1))[0]
        raise FormatError(f"{path}: entry ({i}, {j}) above the diagonal is non-zero; "
                          "openFABMAP's 'all' mode only fills places j < i")
    P = np.zeros((n, n + 1), dtype=np.float64)
    P[:, 0] = np.diag(M)
    P[:, 1:] = np.tril(M, -1)
    sums = P.sum(axis=1)
    # openFABMAP prints 6 significant digits, so rows sum to 1 only up to ~n * 5e-6
    bad = np.abs(sums - 1.0) > 1e-4 * max(n, 1)
    if n and bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise FormatError(f"{path}: row {i} sums to {sums[i]:.6g}, not 1; not a posterior matrix")
    return P


def write_text_results(path: str | os.PathLike, posteriors) -> Path:
    """Write an (n, n + 1) posterior matrix as openFABMAP's plain-text n x n confusion matrix.

    The inverse of :func:`read_text_results` for sequence ("all" mode) results: the new-place
    column goes on the diagonal, place j < i at (i, j). Values are printed with 17
    significant digits (openFABMAP itself prints 6). The write is atomic.

    Parameters
    ----------
    path : path-like
    posteriors : array-like of float, shape (n, n + 1)
        Column 0 = new place, column j + 1 = place j; entries with j >= i must be 0.

    Returns
    -------
    Path
    """
    from .io import atomic_write

    P = _posterior_matrix(posteriors)
    n = P.shape[0]
    places = P[:, 1:]
    if np.triu(places).any():
        i, j = np.argwhere(np.triu(places))[0]
        raise ValueError(f"posterior of place {j} for query {i} is non-zero, but the text format "
                         "only holds places j < i (sequence 'all' mode)")
    M = np.tril(places, -1)
    M[np.arange(n), np.arange(n)] = P[:, 0]
    text = "".join(" ".join(f"{v:.17g}" for v in row) + " \n" for row in M)
    path = Path(path)
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return path
