"""Options of the Dask scale-out (``--workers``, ``--scheduler``, ``--shards``) and what they open.

Without the ``[dask]`` extra the commands still work in this process; asking for Dask then
stops with one line naming the extra.
"""
from __future__ import annotations

import contextlib

from .options import POS_INT

__all__ = ["add_dask_options", "add_shard_options", "client_from_args", "sharded_map"]


def add_dask_options(p, *, what: str) -> None:
    """``--workers N`` | ``--scheduler ADDRESS`` (mutually exclusive)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=POS_INT, metavar="N",
                   help=f"{what} on a local Dask cluster of N worker processes (127.0.0.1; needs "
                        "fabplace[dask])")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help=f"{what} on the workers of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 "
                        "(needs fabplace[dask]; the workers must see the same files)")


def add_shard_options(p) -> None:
    """``--shards S`` and the Dask options that place the shards."""
    p.add_argument("--shards", type=POS_INT, metavar="S",
                   help="--variant fabmap2 on observation matrices: spread the places over S shards "
                        "(round robin), merged exactly (same results as one map)")
    add_dask_options(p, what="with --shards: hold the shards")


@contextlib.contextmanager
def client_from_args(args, command: str):
    """The ``distributed.Client`` that ``--workers`` / ``--scheduler`` ask for (None for neither)."""
    from ..cluster import MissingExtraError, dask_client, require_distributed

    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    if workers is not None or scheduler is not None:
        try:
            require_distributed("--scheduler" if scheduler is not None else "--workers")
        except MissingExtraError as exc:
            raise SystemExit(f"fabplace {command}: {str(exc).removeprefix('fabplace: ')}") from None
    with dask_client(workers=workers, scheduler=scheduler) as client:
        yield client


@contextlib.contextmanager
def sharded_map(args, fabmap, training_observations, command: str = "run"):
    """``fabmap`` itself, or with ``--shards S`` an empty sharded copy (on Dask if asked).

    Parameters
    ----------
    args : argparse.Namespace
    fabmap : PlaceMap
        The empty map the command built from its configuration.
    training_observations : ndarray or None
        For the sampled new place of the sharded copy.
    command : str

    Yields
    ------
    PlaceMap
    """
    shards = getattr(args, "shards", None)
    if shards is None:
        if getattr(args, "workers", None) is not None or getattr(args, "scheduler", None) is not None:
            raise SystemExit(f"fabplace {command}: --workers and --scheduler hold the shards of --shards S; "
                             "add --shards")
        yield fabmap
        return
    if getattr(fabmap, "variant", None) != "fabmap2":
        raise SystemExit(f"fabplace {command}: --shards needs --variant fabmap2 (the sharded map is FAB-MAP "
                         f"2.0), got {getattr(fabmap, 'variant', '?')}")
    from ..sharded import shard_like

    with client_from_args(args, command) as client:
        with shard_like(fabmap, n_shards=shards, client=client,
                        training_observations=training_observations) as sharded:
            yield sharded
