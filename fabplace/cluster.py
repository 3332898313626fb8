"""Dask clusters for scale-out (the optional ``[dask]`` extra; Base layer).

The sharded FAB-MAP 2.0 map (:mod:`fabplace.sharded`) and batch encoding
(:mod:`fabplace.batch_encoding`) run on a ``dask.distributed`` client when they are given
one, and in this process otherwise. :func:`dask_client` opens one: a local cluster of worker
processes bound to 127.0.0.1, or a connection to a running scheduler. ``distributed`` is
imported only here and only when a client is asked for, so fabplace works without the extra.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import numbers

from .exceptions import FabplaceError

logger = logging.getLogger(__name__)

__all__ = ["INSTALL_HINT", "MissingExtraError", "require_distributed", "dask_client"]

#: What to install when ``dask.distributed`` is missing.
INSTALL_HINT = "pip install 'fabplace[dask]'"

# one thread per worker process, and the worker's own numeric libraries single-threaded:
# the parallelism is the number of worker processes, not threads inside each
_WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "NUMBA_NUM_THREADS": "1"}


class MissingExtraError(FabplaceError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require_distributed(what: str = "running on Dask"):
    """The ``distributed`` module, or a one-line error naming the extra.

    Parameters
    ----------
    what : str
        What needs it, for the message (e.g. ``"--workers"``).

    Returns
    -------
    module
        ``distributed``.

    Raises
    ------
    MissingExtraError
        ``dask.distributed`` cannot be imported.
    """
    try:
        return importlib.import_module("distributed")
    except ImportError as exc:
        raise MissingExtraError(f"fabplace: {what} needs the [dask] extra: {INSTALL_HINT}") from exc


@contextlib.contextmanager
def dask_client(*, workers: int | None = None, scheduler: str | None = None):
    """A ``distributed.Client`` for the duration of a ``with`` block (None for neither).

    Parameters
    ----------
    workers : int >= 1, optional
        Start a ``LocalCluster`` of this many worker processes (one thread each), every
        server bound to 127.0.0.1 (the scheduler's HTTP endpoint on a free port, not 8787,
        so several clusters can run at once); it is shut down on exit.
    scheduler : str, optional
        Address of a running scheduler (e.g. ``"tcp://10.0.0.5:8786"``); the connection is
        closed on exit, the cluster is left running.

    Yields
    ------
    distributed.Client or None
        None when neither is given (the caller then works in this process).

    Raises
    ------
    ValueError
        Both given, or a bad number of workers / an empty address.
    MissingExtraError
        The ``[dask]`` extra is not installed.
    """
    if workers is not None and scheduler is not None:
        raise ValueError("give workers (a local cluster) or scheduler (an address), not both")
    if workers is None and scheduler is None:
        yield None
        return
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, numbers.Integral)
                                or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ValueError(f"scheduler must be an address such as tcp://HOST:8786, got {scheduler!r}")
    distributed = require_distributed("--scheduler" if scheduler is not None else "--workers")
    # distributed logs every start, connection and failed task at INFO / WARNING on its own
    # loggers; the failures reach the caller as exceptions, so its chatter is shown only when
    # fabplace itself logs at DEBUG (-vv)
    chatty = logging.getLogger("fabplace").isEnabledFor(logging.DEBUG)
    quiet_level = logging.INFO if chatty else logging.CRITICAL
    logging.getLogger("distributed").setLevel(quiet_level)
    if scheduler is not None:
        logger.info("connecting to the Dask scheduler at %s", scheduler)
        with distributed.Client(scheduler) as client:
            yield client
        return
    logger.info("starting a local Dask cluster of %d worker processes on 127.0.0.1", workers)
    with distributed.LocalCluster(n_workers=int(workers), processes=True, threads_per_worker=1,
                                  host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                  env=dict(_WORKER_ENV), silence_logs=quiet_level) as cluster, \
            distributed.Client(cluster) as client:
        yield client
