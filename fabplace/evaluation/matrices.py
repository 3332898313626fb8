"""openFABMAP's batch mode on observation matrices: compare, rescore, write its files.

``fabplace run --observations TEST.npy`` is this module behind a thin command: each row is
compared with the new place and every earlier row, then added (:func:`fabplace.batch.compare_sequence`),
or scored against a fixed map (:func:`fabplace.batch.compare_to_map`); with ``sequence.length
> 0`` the log-likelihoods are rescored by causal sequence matching. The outputs are
openFABMAP's: an (n, n + 1) posterior matrix (column 0 = new place), its text layout, and
timings.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..batch import BatchResult, compare_sequence, compare_to_map
from .protocol import build_fabmap, rescore_traverse

logger = logging.getLogger(__name__)

__all__ = ["MatrixRun", "compare_matrices", "write_matrix_outputs"]


@dataclass
class MatrixRun:
    """A batch comparison of observation rows.

    Attributes
    ----------
    result : BatchResult
        Log-likelihoods, posteriors, timings and map sizes per query.
    mode : {"sequence", "map"}
        Rows compared with the earlier rows, or with a fixed map.
    window : int
        Most recent rows kept out of the hypotheses (sequence mode).
    sequence_length : int
        L of the sequence rescoring (0 = none).
    n_words : int
    """

    result: BatchResult
    mode: str
    window: int
    sequence_length: int
    n_words: int


def compare_matrices(observations: np.ndarray, tree, config: dict, *, training_observations=None,
                     map_observations=None, window: int | None = None, progress: bool = False,
                     fabmap=None) -> MatrixRun:
    """Compare observation rows openFABMAP's way.

    Parameters
    ----------
    observations : ndarray of uint8, shape (n, V)
        Query rows in capture order.
    tree : ChowLiuTree
        Over the same V words.
    config : dict
        Resolved configuration (``fabmap`` and ``sequence`` sections).
    training_observations : ndarray, shape (n_train, V), optional
        For the sampled new place.
    map_observations : ndarray, shape (n_map, V), optional
        A fixed map: each row is scored against it (nothing is added).
    window : int, optional
        Sequence mode: rows i-window..i-1 are kept out of the hypotheses (default 0). With
        sequence matching it is raised to L, so that a sequence never matches itself.
    progress : bool
    fabmap : PlaceMap, optional
        An empty map to use instead of the one the configuration builds (e.g. a
        :class:`~fabplace.sharded.ShardedFabMap2` with the same settings).

    Returns
    -------
    MatrixRun
    """
    if fabmap is None:
        fabmap = build_fabmap(tree, config, training_observations)
    window = 0 if window is None else int(window)
    seq_len = int(config["sequence"]["length"])
    if seq_len and map_observations is None and window < seq_len:
        logger.warning("--sequence %d: the %d most recent rows are kept out of the map so that a "
                       "sequence never matches itself (--window %d)", seq_len, seq_len, window)
        window = seq_len
    if map_observations is not None:
        fabmap.add(map_observations)
        result = compare_to_map(fabmap, observations, progress=progress)
    else:
        result = compare_sequence(fabmap, observations, window=window, progress=progress)
    if seq_len:
        from ..posterior import posterior

        ll = np.where(np.isnan(result.log_likelihood), -np.inf, result.log_likelihood)
        seq_ll = rescore_traverse(ll, {**config, "descriptor": {**config["descriptor"], "name": "none"}})
        # places that do not exist yet (-inf) get prior 0: they must not share the smoothing
        # mass, or the existing hypotheses no longer sum to 1 (as compare_sequence's rows do)
        with np.errstate(invalid="ignore"):
            post = posterior(seq_ll, np.where(np.isfinite(ll), 0.0, -np.inf),
                             smoothing=config["fabmap"]["smoothing"])
        result.posterior[:] = np.where(np.isfinite(ll), post, result.posterior)
    return MatrixRun(result=result, mode="map" if map_observations is not None else "sequence",
                     window=window, sequence_length=seq_len, n_words=int(tree.n_words_))


def write_matrix_outputs(out_dir, run: MatrixRun, config: dict, *, adapted: bool = False) -> tuple[dict, list[str]]:
    """Write ``posteriors.npy``, ``log_likelihoods.npy``, ``results.txt`` (sequence mode),
    ``timings.csv`` and ``summary.json`` into ``out_dir`` (atomically, no pickle).

    Returns
    -------
    summary : dict
        The content of ``summary.json``.
    written : list of str
        The file names, in order.
    """
    from ..io import atomic_write
    from ..openfabmap_io import write_text_results
    from .report import write_csv, write_json

    result = run.result
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, arr in (("posteriors.npy", result.posterior), ("log_likelihoods.npy", result.log_likelihood)):
        with atomic_write(out / name) as fh:
            np.save(fh, arr, allow_pickle=False)
    written = ["posteriors.npy", "log_likelihoods.npy", "timings.csv", "summary.json"]
    if run.mode == "sequence":
        write_text_results(out / "results.txt", result.posterior)
        written.insert(2, "results.txt")
    n = result.posterior.shape[0]
    write_csv(out / "timings.csv", [
        {"query": i, "n_places": int(result.n_places[i]), "compare_ms": 1e3 * result.compare_seconds[i],
         "add_ms": 1e3 * result.add_seconds[i]} for i in range(n)])
    cmp_ms = 1e3 * result.compare_seconds
    best = np.argmax(result.posterior, axis=1) if n else np.zeros(0, int)
    f = config["fabmap"]
    summary = {
        "variant": f["variant"], "model": f["model"], "new_place": f["new_place"], "n_queries": int(n),
        "n_words": run.n_words, "mode": run.mode, "window": run.window, "sequence_length": run.sequence_length,
        "adapted": bool(adapted),
        "median_compare_ms": float(np.median(cmp_ms)) if cmp_ms.size else None,
        "total_seconds": float(result.compare_seconds.sum() + result.add_seconds.sum()),
        "n_best_new_place": int(np.sum(best == 0)),
    }
    write_json(out / "summary.json", summary)
    return summary, written
