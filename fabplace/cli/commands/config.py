"""``fabplace config``: every configuration key, its type, range and default."""
from __future__ import annotations

import json
import logging

from ..options import add_common

logger = logging.getLogger("fabplace.cli")

NAME = "config"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = []


def add_parser(sub) -> None:
    p = sub.add_parser("config", help="list every configuration key (--set SECTION.KEY=VALUE), its type and default",
                       description="List the configuration keys that --set SECTION.KEY=VALUE accepts, with "
                                   "their types, ranges and defaults. Booleans accept true/false, on/off, "
                                   "yes/no, 1/0. With --set, print the resolved configuration instead.",
                       epilog="e.g. fabplace config --set loop_closure.motion_model=on --set sequence.length=20")
    p.add_argument("--json", action="store_true", help="print the keys as JSON")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="resolve these overrides and print the whole configuration as JSON")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...config import describe_config, resolve_config

    if args.set:
        cfg = resolve_config(list(args.set))
        print(json.dumps(cfg, indent=2))
        return 0
    rows = describe_config()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["key"]) for r in rows)
    for r in rows:
        print(f"{r['key']:<{width}}  default {json.dumps(r['default'])}; {r['accepts']}\n{'':<{width}}  {r['help']}")
    return 0
