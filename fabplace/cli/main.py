"""The ``fabplace`` entry point: the parser of every command, and error handling.

Each command is a module of :mod:`fabplace.cli.commands` with ``add_parser(sub)``,
``run(args) -> int`` and the output paths it writes (``OUTPUTS``, checked before any work).
"""
from __future__ import annotations

import argparse
import logging
import os
import sys

from .. import __version__
from .commands import COMMANDS
from .inputs import output_dir, output_file

__all__ = ["build_parser", "main", "check_outputs"]


def build_parser() -> argparse.ArgumentParser:
    """The ``fabplace`` parser, one subcommand per module of :data:`COMMANDS` (in help order)."""
    parser = argparse.ArgumentParser(
        prog="fabplace",
        description="Probabilistic visual place recognition and loop closure (FAB-MAP). "
                    "Images -> local features -> bag of words -> Chow-Liu tree -> FAB-MAP posterior.",
        epilog="Start with `fabplace demo`; evaluate a dataset with `fabplace evaluate DIR --out OUT`. "
               "Exit status: 0 done; 1 the command refused its arguments or inputs (one line on stderr "
               "says why); 2 bad usage (argparse), or a bad file, image or value met during the work (one "
               "line on stderr, -vv for the traceback); 130 interrupted (Ctrl-C).",
    )
    parser.add_argument("--version", action="version", version=f"fabplace {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS.values():
        command.add_parser(sub)
    return parser


def check_outputs(args) -> None:
    """Create (or check) every output path of the command now, before any work."""
    for attr, flag, is_folder in COMMANDS[args.command].OUTPUTS:
        value = getattr(args, attr, None)
        if value:
            (output_dir if is_folder else output_file)(value, flag)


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
    from ..exceptions import FabplaceError

    try:
        # output paths are checked (and folders created) before any work: a bad --out must not
        # be found only after an hour of encoding
        check_outputs(args)
        from ..threads import limit_threads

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
