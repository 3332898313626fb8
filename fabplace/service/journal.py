"""The write-ahead journal of one map: every acknowledged frame, durable, in SQLite.

One SQLite file per map (``DATA/<name>/journal.sqlite``) in WAL mode with
``synchronous=FULL``: a frame's row is on disk (fsynced) when :meth:`Journal.append`
returns, so the service acknowledges a frame only after it is durable. The journal holds
each frame's record (exact: replaying the records through a fresh detector gives the same
state as the uninterrupted run) and the answer given for it (to serve it again, and to check
the replay). A record is the image file's bytes as received, or, for a frame posted as JSON,
its observation bits and posted keypoints and descriptors
(:func:`fabplace.service.inputs.pack_record`). SQLite is in the standard library and recovers its own WAL after
a crash, so no home-made log format is needed.
"""
from __future__ import annotations

import json
import logging
import os
import sqlite3
import time
from pathlib import Path
from typing import Any, Iterator

from ..exceptions import FormatError

logger = logging.getLogger(__name__)

__all__ = ["Journal", "JOURNAL_VERSION"]

#: Bumped when the tables or the record types change; a newer journal is refused, not misread.
#: 1: image records only; 2: also the records of JSON frames (features, observations).
JOURNAL_VERSION = 2
#: The record types a version-1 journal may hold; appending any other marks the file version 2,
#: so that an older fabplace refuses it instead of failing on the record.
_V1_RECORD_TYPES = frozenset({"image/png", "image/jpeg"})

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS frames (
    frame INTEGER PRIMARY KEY,
    content_type TEXT NOT NULL,
    data BLOB NOT NULL,
    result TEXT NOT NULL,
    received REAL NOT NULL
);
"""


class Journal:
    """Append-only record of a map's frames.

    Parameters
    ----------
    path : path-like
        The SQLite file (created with its tables when absent).

    Notes
    -----
    Not thread-safe by itself: the map that owns it serialises every call (one writer per
    map). The connection is opened with ``check_same_thread=False`` because the service's
    worker threads take turns with it under that lock.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            # WAL: readers never block the writer, and a crash mid-write leaves the last
            # committed state; FULL: the WAL is fsynced at every commit (durable on ack)
            mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise FormatError(f"{self.path}: SQLite refused WAL mode (got {mode!r})")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise FormatError(f"{self.path}: not a readable journal ({exc})") from exc
        version = self.get_meta("journal_version")
        if version is None:
            self.set_meta("journal_version", JOURNAL_VERSION)
            version = JOURNAL_VERSION
        elif int(version) > JOURNAL_VERSION:
            raise FormatError(f"{self.path}: journal version {version} is newer than this fabplace "
                              f"reads ({JOURNAL_VERSION}); upgrade fabplace")
        self.version = int(version)

    # ------------------------------------------------------------------------------ meta
    def get_meta(self, key: str) -> Any:
        """The JSON value stored under ``key``, or None."""
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON-serialisable value under ``key`` (durably)."""
        self._db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                         (key, json.dumps(value, sort_keys=True)))

    # ---------------------------------------------------------------------------- frames
    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM frames").fetchone()[0])

    def append(self, frame: int, content_type: str, data: bytes, result: dict) -> None:
        """Record frame ``frame`` (must be the next one) durably.

        Parameters
        ----------
        frame : int
            Its index in the map: ``len(self)``.
        content_type : str
            The record type: ``image/png`` or ``image/jpeg``, or a JSON frame's record type.
        data : bytes
            The image file as received, or the JSON frame's packed record.
        result : dict
            The JSON answer given for it.

        Raises
        ------
        sqlite3.Error
            The write failed (disk full, I/O error); nothing was recorded.
        """
        if content_type not in _V1_RECORD_TYPES and self.version < 2:
            # before the row: a crash in between leaves a version-2 mark and no such row (harmless)
            self.set_meta("journal_version", 2)
            self.version = 2
        # autocommit mode: one INSERT is one transaction, fsynced (synchronous=FULL) on return
        self._db.execute("INSERT INTO frames (frame, content_type, data, result, received) VALUES (?, ?, ?, ?, ?)",
                         (int(frame), content_type, sqlite3.Binary(data), json.dumps(result, sort_keys=True),
                          time.time()))

    def result(self, frame: int) -> dict | None:
        """The answer recorded for ``frame``, or None if it is not in the journal."""
        row = self._db.execute("SELECT result FROM frames WHERE frame = ?", (int(frame),)).fetchone()
        return None if row is None else json.loads(row[0])

    def frames(self) -> Iterator[tuple[int, str, bytes, dict]]:
        """Every frame in order: ``(frame, content_type, data, result)``.

        Raises
        ------
        FormatError
            The frame numbers have a gap (the journal was edited by hand).
        """
        cur = self._db.execute("SELECT frame, content_type, data, result FROM frames ORDER BY frame")
        expected = 0
        for frame, content_type, data, result in cur:
            if frame != expected:
                raise FormatError(f"{self.path}: frame {expected} is missing from the journal (next is {frame})")
            expected += 1
            yield int(frame), str(content_type), bytes(data), json.loads(result)

    def close(self) -> None:
        """Close the connection (checkpoints the WAL into the main file)."""
        if self._db is not None:
            self._db.close()
            self._db = None
