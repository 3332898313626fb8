"""The ``fabplace`` command: one thin module per subcommand (:mod:`fabplace.cli.commands`).

Commands parse, call the library and print; what they share is in :mod:`.inputs` (paths,
image lists, frame ranges) and :mod:`.options` (option groups, configuration and models from
the options). :func:`main` takes ``argv`` so tests call it in-process.
"""
from .main import build_parser, main

__all__ = ["build_parser", "main"]
