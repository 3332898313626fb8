"""``fabplace serve``: the loop-closure service over HTTP/JSON (needs the ``[serve]`` extra)."""
from __future__ import annotations

import logging
import os
import sys

from ..options import NONNEG_INT, add_common, int_at_least

logger = logging.getLogger("fabplace.cli")

NAME = "serve"
#: Output paths checked before the work starts: (attribute, flag, is_folder).
OUTPUTS = [("data", "--data", True)]

#: Environment variable read for the bearer token when --token is absent.
TOKEN_ENV = "FABPLACE_TOKEN"


def _positive_float(text: str) -> float:
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def add_parser(sub) -> None:
    p = sub.add_parser(
        "serve", help="loop-closure service: post frames over HTTP, get decisions (needs fabplace[serve])",
        description="Serve named maps over HTTP/JSON: PUT /maps/NAME creates or opens a map, POST "
                    "/maps/NAME/frames (body: a PNG or JPEG file, or JSON with the frame's keypoints and "
                    "descriptors or its observation vector) inserts a frame and answers its "
                    "loop-closure decision, POST /maps/NAME/query answers without inserting, GET "
                    "/maps/NAME gives n_frames. Frames are processed as `fabplace run` processes a "
                    "folder. Every acknowledged frame is durable (an SQLite journal per map in DATA, "
                    "replayed on start). Needs: pip install 'fabplace[serve]'.",
        epilog="Example: fabplace serve --port 8765 --data maps/ ; then "
               "curl -X PUT localhost:8765/maps/lab ; "
               "curl --data-binary @frame.png -H 'Content-Type: image/png' localhost:8765/maps/lab/frames")
    p.add_argument("--port", type=int_at_least(1), default=8765, help="TCP port (default 8765)")
    p.add_argument("--data", required=True, metavar="DIR", help="folder of the maps and their journals")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1: this machine only; 0.0.0.0 exposes it)")
    p.add_argument("--token", help=f"bearer token every request must send (default: ${TOKEN_ENV}, else none)")
    p.add_argument("--max-body-mb", type=_positive_float, default=32.0, metavar="MB",
                   help="largest request body accepted, in MiB (default 32; larger: 413)")
    p.add_argument("--snapshot-every", type=NONNEG_INT, default=100, metavar="N",
                   help="save each map's detector state every N frames (atomically), so a restart replays "
                        "only the later frames of the journal (default 100; 0 = replay the whole journal)")
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ...service.app import missing_extra

    hint = missing_extra()
    if hint is not None:
        print(f"fabplace serve: the service needs FastAPI and uvicorn: {hint}", file=sys.stderr)
        return 2
    from ...service.app import serve

    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
    if args.host not in ("127.0.0.1", "localhost", "::1") and not token:
        logger.warning("serving on %s without a token: anyone who can reach it can read and change the maps",
                       args.host)
    serve(args.data, host=args.host, port=args.port, token=token, max_body_mb=args.max_body_mb,
          snapshot_every=args.snapshot_every,
          log_level="info" if args.verbose else "warning")
    return 0
