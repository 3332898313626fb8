"""One module per ``fabplace`` subcommand: parse its options, call the library, print."""
from __future__ import annotations

from . import compact, config, demo, encode, evaluate, features, query, run, serve, train, tree, vocab

#: Subcommand name -> its module, in the order ``fabplace --help`` lists them.
COMMANDS = {m.NAME: m for m in (demo, config, evaluate, compact, run, query, serve, encode, features, vocab, tree, train)}

__all__ = ["COMMANDS"]
