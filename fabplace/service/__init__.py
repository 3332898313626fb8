"""``fabplace serve``: loop closure as a long-running HTTP/JSON service (the Face layer).

- :mod:`~fabplace.service.journal`: the durable, append-only record of a map's frames (SQLite).
- :mod:`~fabplace.service.inputs`: frames posted as JSON (precomputed features, or an
  observation vector), checked against a map's models, and their journal records.
- :mod:`~fabplace.service.registry`: the named maps, each a detector built as ``fabplace run``
  builds it, behind its journal and its lock (the durability and order policy are there).
- :mod:`~fabplace.service.app`: the HTTP endpoints (FastAPI + uvicorn, the ``[serve]`` extra).

Nothing in the library imports this package; it may import any layer but the command line.
"""
from __future__ import annotations

from .errors import ServiceError
from .journal import Journal
from .registry import MapRegistry, ServiceMap, result_to_json

__all__ = ["ServiceError", "Journal", "MapRegistry", "ServiceMap", "result_to_json"]
