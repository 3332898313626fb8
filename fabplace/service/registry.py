"""The service's maps: one :class:`ServiceMap` per name, each a detector behind its journal.

A map is processed exactly as ``fabplace run`` processes an image folder: the models
(shipped, or a folder the map was created with) at their working resolution
(``image.max_side``), the place map of :func:`~fabplace.evaluation.protocol.build_fabmap`
and the detector of :func:`~fabplace.evaluation.protocol.build_detector`, both from the
default configuration plus the map's ``--set``-style overrides, and each frame encoded by
:func:`~fabplace.evaluation.protocol.encode_frames`. So a map fed the frames of a folder
answers, frame by frame, what ``fabplace run`` writes to ``detections.csv``. A frame posted as
JSON (:mod:`~fabplace.service.inputs`) skips the image: its features are quantised by the same
encoder (``encode_features``) and verified with the posted keypoints, or its observation
vector goes to the detector as it is.

Policy
------
- **Durability.** A frame is acknowledged only after its journal row is committed
  (:class:`~fabplace.service.journal.Journal`: SQLite WAL, ``synchronous=FULL``). Opening a
  map replays its journal through a fresh detector, so after a crash (even ``kill -9``) the
  map holds every acknowledged frame and answers as an uninterrupted run would. Every
  ``snapshot_every`` frames the detector state is also saved atomically
  (:meth:`~fabplace.loop_closure.LoopClosureDetector.save_state`, ``snapshot.npz``); opening
  then loads the snapshot and replays only the journal's later frames. A snapshot that
  cannot be read is ignored (logged) and the whole journal is replayed: the journal is the
  record, the snapshot only a shortcut.
- **Order.** One writer per map: every request to a map (insert or query) takes the map's
  lock, so a map's frames are processed one at a time and numbered in the order the lock
  was taken. Requests to different maps run in parallel. A client that needs its frames in
  a given order sends the next only after the previous one was answered.
"""
from __future__ import annotations

import copy
import json
import logging
import math
import os
import re
import shutil
import sqlite3
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import FabplaceError, FormatError, ImageError
from .errors import BadRequest, Conflict, NotFound, ServiceError, Unavailable, UnsupportedMediaType
from .inputs import JSON_TYPE, RECORD_TYPES, FrameInputs, pack_record, parse_json_frame, unpack_record
from .journal import Journal

logger = logging.getLogger(__name__)

__all__ = ["ServiceMap", "MapRegistry", "MAP_NAME_PATTERN", "IMAGE_TYPES", "FRAME_TYPES", "result_to_json"]

#: Map names: letters, digits, ``.``, ``_``, ``-``; they are folder names under DATA.
MAP_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")

#: Accepted image content types -> (file suffix, leading magic bytes).
IMAGE_TYPES = {"image/png": (".png", b"\x89PNG\r\n\x1a\n"), "image/jpeg": (".jpg", b"\xff\xd8\xff")}
#: Every content type a frame may be posted with (JSON: features or an observation, see
#: :mod:`fabplace.service.inputs`).
FRAME_TYPES = (*IMAGE_TYPES, JSON_TYPE)

JOURNAL_NAME = "journal.sqlite"
SNAPSHOT_NAME = "snapshot.npz"
#: Default of ``snapshot_every``: frames between two snapshots of the detector state.
DEFAULT_SNAPSHOT_EVERY = 100

# the answer fields a replay must reproduce exactly (the decision and its probabilities)
_DECISION_FIELDS = ("frame", "accepted", "best_frame", "probability", "new_place_probability")


def _finite_or_none(x: float) -> float | None:
    """JSON has no inf / NaN: a non-finite value becomes null."""
    x = float(x)
    return x if math.isfinite(x) else None


def result_to_json(r) -> dict[str, Any]:
    """A :class:`~fabplace.loop_closure.LoopClosureResult` as the service's JSON answer.

    Returns
    -------
    dict
        ``frame``, ``accepted``, ``best_frame`` (-1 if none), ``best_place``,
        ``probability``, ``new_place_probability``, ``log_odds`` (null when infinite),
        ``n_places``, ``consistent``, and ``verified``, ``inliers``, ``matches`` (null when
        no geometric check ran).
    """
    g = r.geometric
    return {
        "frame": int(r.frame), "accepted": bool(r.accepted), "best_frame": int(r.best_frame),
        "best_place": int(r.best_place), "probability": _finite_or_none(r.probability),
        "new_place_probability": _finite_or_none(r.new_place_probability),
        "log_odds": _finite_or_none(r.log_odds), "n_places": int(r.n_places),
        "consistent": None if r.consistent is None else bool(r.consistent),
        "verified": None if g is None else bool(g.accepted),
        "inliers": None if g is None else int(g.n_inliers),
        "matches": None if g is None else int(g.n_matches),
    }


def check_map_name(name: str) -> str:
    """``name`` if it is a valid map name, else :class:`BadRequest`."""
    if not isinstance(name, str) or not MAP_NAME_PATTERN.match(name):
        raise BadRequest(f"bad map name {name!r}: use 1-64 letters, digits, '.', '_' or '-', "
                         "starting with a letter or digit")
    return name


def check_settings(body: Any) -> dict[str, Any]:
    """The settings of a ``PUT /maps/{name}`` body, normalised.

    Parameters
    ----------
    body : dict or None
        ``{"models": DIR, "models_name": NAME, "set": ["section.key=value", ...]}``, each
        optional; DIR is a folder on the server (default: the shipped models).

    Returns
    -------
    dict
        ``{"models": absolute path or None, "models_name": str, "set": list of str}``.
    """
    body = {} if body is None else body
    if not isinstance(body, dict):
        raise BadRequest("the body must be a JSON object like {\"models\": DIR, \"set\": [\"loop_closure.window=5\"]}")
    unknown = sorted(set(body) - {"models", "models_name", "set"})
    if unknown:
        raise BadRequest(f"unknown field(s) {unknown} in the body; known: models, models_name, set")
    models = body.get("models")
    if models is not None and (not isinstance(models, str) or not models):
        raise BadRequest("'models' must be a folder path (a string) on the server")
    name = body.get("models_name", "default")
    if not isinstance(name, str) or not name:
        raise BadRequest("'models_name' must be a non-empty string")
    overrides = body.get("set", [])
    if not isinstance(overrides, list) or not all(isinstance(s, str) for s in overrides):
        raise BadRequest("'set' must be a list of strings like \"loop_closure.window=5\"")
    return {"models": None if models is None else str(Path(models).resolve()), "models_name": name,
            "set": list(overrides)}


class _Pipeline:
    """What ``fabplace run`` builds from models and a configuration: encoder, map, detector."""

    def __init__(self, settings: dict[str, Any]):
        from ..config import resolve_config
        from ..evaluation.protocol import build_descriptor, build_detector, run_fingerprint
        from ..evaluation.run import image_max_side
        from ..training import load_models

        try:
            cfg = resolve_config(settings["set"])
        except (FabplaceError, ValueError, KeyError, TypeError) as exc:
            raise BadRequest(f"bad setting in 'set': {exc}") from exc
        try:
            models = load_models(settings["models"], settings["models_name"])
        except (FabplaceError, OSError) as exc:
            raise BadRequest(f"cannot load the models: {exc}") from exc
        if not models.encoder.uses_words:  # as `fabplace run`: nothing to verify against
            cfg["loop_closure"]["geometric_verification"] = False
        models.encoder.max_side = image_max_side(cfg, models.encoder.max_side)
        self.config = cfg
        self.models = models
        self.features = bool(cfg["loop_closure"]["geometric_verification"])
        self.descriptor = build_descriptor(cfg, "sequence")
        self.detector = build_detector(self.new_fabmap(), cfg)
        self.inputs = FrameInputs.from_encoder(
            models.encoder, verification=self.features,
            fused_descriptor=None if self.descriptor is None else str(cfg["descriptor"]["name"]))
        fp = run_fingerprint([], models, cfg)
        self.fingerprint = {"scheme": fp["scheme"], "models": fp["models"], "config": fp["config"]}

    def new_fabmap(self):
        """An empty place map as ``fabplace run`` builds it (training samples added)."""
        from ..evaluation.protocol import build_fabmap

        return build_fabmap(self.models.tree, self.config, self.models.training_observations)

    def encode(self, path: Path) -> tuple:
        """``(bits, features, descriptor)`` of one image file, as ``fabplace run`` encodes it."""
        from ..evaluation.protocol import encode_frames

        return next(iter(encode_frames(self.models.encoder, [path], descriptor=self.descriptor,
                                       features=self.features, on_bad_image="error")))


@dataclass(frozen=True, eq=False)
class _Frame:
    """One frame ready for the detector, and what the journal keeps of it.

    ``features`` is what the detector is given (None when the map does not verify);
    ``posted`` the features a client posted (journaled even when not verified against).
    ``record`` is the journal's ``(content type, bytes)`` when known already (an image as
    received, a replayed record); a JSON frame's is packed on demand.
    """

    kind: str
    bits: np.ndarray
    features: Any
    descriptor: np.ndarray | None
    record: tuple[str, bytes] | None = None
    posted: Any = None

    def journal_record(self) -> tuple[str, bytes]:
        return self.record if self.record is not None else pack_record(self.bits, self.posted)


class ServiceMap:
    """One named map: a loop-closure detector, its journal, and the lock its requests take.

    Parameters
    ----------
    name : str
    directory : path-like
        The map's folder (``DATA/<name>``); holds ``journal.sqlite``.
    settings : dict, optional
        :func:`check_settings` output. Required to create a map; when the map exists it
        must equal the stored settings (or be None: open as stored).
    snapshot_every : int, default 100
        Save the detector state every this many frames (0 = never; replay then re-encodes
        every journaled frame on open).

    Raises
    ------
    BadRequest
        Bad settings or models.
    Conflict
        Settings that differ from the existing map's, or models / defaults that changed
        since the map was created (its answers would no longer be the same).
    FormatError
        An unreadable journal.
    """

    def __init__(self, name: str, directory: str | os.PathLike, settings: dict[str, Any] | None = None, *,
                 snapshot_every: int = DEFAULT_SNAPSHOT_EVERY):
        self.name = check_map_name(name)
        if isinstance(snapshot_every, bool) or int(snapshot_every) != snapshot_every or snapshot_every < 0:
            raise ValueError(f"snapshot_every must be an integer >= 0, got {snapshot_every!r}")
        self.snapshot_every = int(snapshot_every)
        self.directory = Path(directory)
        self.lock = threading.Lock()
        self._broken: str | None = None
        path = self.directory / JOURNAL_NAME
        self.created = not path.exists()
        if self.created:
            if settings is None:
                raise NotFound(f"no map {name!r}")
            pipeline = _Pipeline(settings)  # bad models or settings: nothing is created
            self.directory.mkdir(parents=True, exist_ok=True)
            self.journal = Journal(path)
            self.journal.set_meta("settings", settings)
            self.journal.set_meta("fingerprint", pipeline.fingerprint)
            self.journal.set_meta("created", time.time())
        else:
            self.journal = Journal(path)
            stored = self.journal.get_meta("settings")
            if stored is None:
                raise FormatError(f"{path}: the journal has no settings")
            if settings is not None and settings != stored:
                self.journal.close()
                raise Conflict(f"map {name!r} exists with other settings ({json.dumps(stored)}); open it with an "
                               "empty body or the same settings")
            settings = stored
            pipeline = _Pipeline(settings)
            if pipeline.fingerprint != self.journal.get_meta("fingerprint"):
                self.journal.close()
                stored_fp = self.journal.get_meta("fingerprint") or {}
                if stored_fp.get("scheme", 1) != pipeline.fingerprint["scheme"]:
                    raise Conflict(f"map {name!r} was created by another fabplace version (fingerprint scheme "
                                   f"{stored_fp.get('scheme', 1)}, now {pipeline.fingerprint['scheme']}); "
                                   "create a new map")
                what = [k for k in ("models", "config") if pipeline.fingerprint[k] != stored_fp.get(k)]
                raise Conflict(f"map {name!r}: the {' and '.join(what)} changed since it was created "
                               "(its answers would differ); restore them or create a new map")
        self.settings = settings
        self._pipeline = pipeline
        self._replay()

    # --------------------------------------------------------------------------- helpers
    @property
    def n_frames(self) -> int:
        """Frames in the map (every one acknowledged and journaled)."""
        return self._pipeline.detector.n_frames

    def _load_snapshot(self) -> None:
        """Start from the snapshot when there is a usable one (else keep the fresh detector)."""
        from ..loop_closure import LoopClosureDetector

        path = self.directory / SNAPSHOT_NAME
        if not path.is_file():
            return
        try:
            det = LoopClosureDetector.load_state(path, self._pipeline.new_fabmap())
        except (FabplaceError, ValueError, OSError) as exc:
            logger.warning("map %s: ignoring the snapshot (%s); replaying the whole journal", self.name, exc)
            return
        if det.n_frames > len(self.journal):  # cannot happen (written after the journal): refuse it
            logger.warning("map %s: the snapshot holds %d frames, the journal %d; replaying the whole journal",
                           self.name, det.n_frames, len(self.journal))
            return
        self._pipeline.detector = det

    def _save_snapshot(self) -> None:
        """Save the detector state atomically; a failure is logged (the journal has the frames)."""
        try:
            self._pipeline.detector.save_state(self.directory / SNAPSHOT_NAME)
        except (FabplaceError, ValueError, OSError) as exc:
            logger.warning("map %s: snapshot not written (%s)", self.name, exc)

    def _replay(self) -> None:
        """Feed the journal's frames after the snapshot (if any) through the detector, checking the answers."""
        t0 = time.perf_counter()
        n = mismatched = 0
        if self.snapshot_every:
            self._load_snapshot()
        start = self.n_frames
        for frame, content_type, data, stored in self.journal.frames():
            if frame < start:
                continue
            try:
                prepared = self._prepare(content_type, data)
            except (ServiceError, FormatError) as exc:
                raise FormatError(f"{self.journal.path}: frame {frame} cannot be replayed ({exc})") from exc
            mine = result_to_json(self._process(prepared, frame))
            if any(mine[k] != stored.get(k) for k in _DECISION_FIELDS):
                mismatched += 1
                logger.warning("map %s: replayed frame %d answers %s, the journal says %s", self.name, frame,
                               {k: mine[k] for k in _DECISION_FIELDS}, {k: stored.get(k) for k in _DECISION_FIELDS})
            n += 1
        if n:
            logger.info("map %s: replayed %d frames from its journal (after %d from the snapshot) in %.1f s%s",
                        self.name, n, start, time.perf_counter() - t0,
                        f" ({mismatched} answered differently)" if mismatched else "")
        self.replay_mismatches = mismatched

    def _encode(self, content_type: str, data: bytes) -> tuple:
        suffix, magic = IMAGE_TYPES[content_type]
        # the bytes go through the very reader `fabplace run` uses on files (same decoding,
        # same JPEG reduction, same resizing), via a short-lived file in the map's folder
        fd, tmp = tempfile.mkstemp(suffix=suffix, prefix=".frame-", dir=self.directory)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            try:
                return self._pipeline.encode(Path(tmp))
            except ImageError as exc:
                raise BadRequest(" ".join(str(exc).replace(tmp, "the image").split())) from exc
        finally:
            Path(tmp).unlink(missing_ok=True)

    def _prepare(self, content_type: str, data: bytes) -> _Frame:
        """What the detector needs for a frame: from an image, a JSON body, or a journal record.

        Raises
        ------
        BadRequest
            An undecodable image or a malformed JSON frame.
        Conflict
            A JSON frame this map cannot use (:meth:`FrameInputs.refusal`).
        FormatError
            An unreadable journal record.
        """
        verify = self._pipeline.features
        if content_type in IMAGE_TYPES:
            bits, feats, desc = self._encode(content_type, data)
            return _Frame("image", bits, feats, desc, record=(content_type, data))
        if content_type in RECORD_TYPES:  # a JSON frame, replayed from the journal
            bits, posted = unpack_record(content_type, data)
            kind = "observation" if posted is None else "features"
            return _Frame(kind, bits, posted if verify else None, None, record=(content_type, data))
        posted = parse_json_frame(data, self._pipeline.inputs)
        if posted.kind == "features":
            # quantised by the map's encoder, as the features of a posted image are
            bits = self._pipeline.models.encoder.encode_features(posted.features).bits
        else:
            bits = posted.observation
        return _Frame(posted.kind, bits, posted.features if verify else None, None, posted=posted.features)

    def _process(self, prepared: _Frame, frame: int, *, detector=None):
        det = self._pipeline.detector if detector is None else detector
        return det.process(prepared.bits, features=prepared.features, descriptor=prepared.descriptor,
                           frame_id=frame)

    @staticmethod
    def check_frame(content_type: str | None, data: bytes) -> str:
        """The bare media type of a frame request, or the 4xx error it deserves."""
        media = (content_type or "").split(";")[0].strip().lower()
        if media not in FRAME_TYPES:
            raise UnsupportedMediaType(f"Content-Type must be one of {sorted(FRAME_TYPES)}, got {media or 'none'!r}")
        if not data:
            what = "the JSON frame" if media == JSON_TYPE else "the image file's bytes"
            raise BadRequest(f"empty body: send {what}")
        if media in IMAGE_TYPES and not data.startswith(IMAGE_TYPES[media][1]):
            raise BadRequest(f"the body is not a {media.split('/')[1].upper()} file (Content-Type {media})")
        return media

    def _check_usable(self) -> None:
        if self._broken is not None:
            raise Unavailable(f"map {self.name!r} is unavailable until the server restarts: {self._broken}")

    # ------------------------------------------------------------------------ requests
    def insert(self, content_type: str | None, data: bytes) -> dict[str, Any]:
        """Process a frame, journal it, and answer; the answer is durable when returned.

        Parameters
        ----------
        content_type : str
            ``image/png`` or ``image/jpeg`` (the image file), or ``application/json``
            (features or an observation vector, :mod:`fabplace.service.inputs`).
        data : bytes
            The body.

        Returns
        -------
        dict
            :func:`result_to_json` plus ``input`` (``"image"``, ``"features"`` or
            ``"observation"``), ``inserted: true`` and ``inference_ms``.
        """
        media = self.check_frame(content_type, data)
        with self.lock:
            self._check_usable()
            frame = self.n_frames
            prepared = self._prepare(media, data)
            r = self._process(prepared, frame)
            out = {**result_to_json(r), "input": prepared.kind}
            try:
                self.journal.append(frame, *prepared.journal_record(), out)
            except sqlite3.Error as exc:
                # the detector is now ahead of the journal: refuse everything until a restart
                # replays the journal (which holds every acknowledged frame, and not this one)
                self._broken = f"journal write failed ({exc})"
                logger.error("map %s: %s", self.name, self._broken)
                raise Unavailable(f"map {self.name!r}: the frame was not recorded: {exc}") from exc
            if self.snapshot_every and self.n_frames % self.snapshot_every == 0:
                self._save_snapshot()
        return {**out, "inserted": True, "inference_ms": float(r.inference_ms)}

    def query(self, content_type: str | None, data: bytes) -> dict[str, Any]:
        """What :meth:`insert` would answer for this frame now, without changing the map.

        The detector is copied (its place map and verification store are shared, not
        copied: the copy only reads them), so the cost grows with the saved bits of the
        places, not with the map's model.
        """
        media = self.check_frame(content_type, data)
        with self.lock:
            self._check_usable()
            prepared = self._prepare(media, data)
            det = self._pipeline.detector
            # frames leaving the window join the map now, as the next insert would do: the
            # copy then adds nothing to the shared map
            det.flush()
            memo = {id(det.fabmap): det.fabmap}
            if det.verification_store is not None:
                memo[id(det.verification_store)] = det.verification_store
            r = self._process(prepared, self.n_frames, detector=copy.deepcopy(det, memo))
        return {**result_to_json(r), "input": prepared.kind, "inserted": False, "inference_ms": float(r.inference_ms)}

    def frame_result(self, frame: int) -> dict[str, Any]:
        """The answer given when ``frame`` was inserted (from the journal)."""
        with self.lock:
            out = self.journal.result(frame)
        if out is None:
            raise NotFound(f"map {self.name!r} has no frame {frame} (it holds {self.n_frames})")
        return out

    def info(self) -> dict[str, Any]:
        """``name``, ``n_frames``, ``n_places``, ``settings``, ``variant``, ``window``, ``models``,
        and ``inputs`` (what a frame may be posted as: :meth:`FrameInputs.describe`)."""
        with self.lock:
            det = self._pipeline.detector
            cfg = self._pipeline.config
            return {"name": self.name, "n_frames": int(det.n_frames), "n_places": int(det.fabmap.n_places),
                    "variant": cfg["fabmap"].get("variant", "fabmap1"), "window": int(det.window),
                    "geometric_verification": bool(det.geometric_verification),
                    "threshold": float(det.threshold), "models": self._pipeline.models.source,
                    "settings": self.settings, "available": self._broken is None,
                    "inputs": self._pipeline.inputs.describe()}

    def close(self) -> None:
        with self.lock:
            self.journal.close()


class MapRegistry:
    """The maps under one data folder, by name.

    Parameters
    ----------
    data : path-like
        Folder of the maps (created if absent); each map is ``DATA/<name>/journal.sqlite``.
    open_existing : bool, default True
        Open (replay) every map found now, so the first request does not wait for it.
        A map that cannot be opened is logged and answers 503 with the reason.
    snapshot_every : int, default 100
        Passed to each :class:`ServiceMap`.
    """

    def __init__(self, data: str | os.PathLike, *, open_existing: bool = True,
                 snapshot_every: int = DEFAULT_SNAPSHOT_EVERY):
        self.data = Path(data)
        self.snapshot_every = int(snapshot_every)
        self.data.mkdir(parents=True, exist_ok=True)
        self._maps: dict[str, ServiceMap] = {}
        self._failed: dict[str, str] = {}
        self._lock = threading.Lock()
        if open_existing:
            for d in sorted(p for p in self.data.iterdir() if (p / JOURNAL_NAME).is_file()):
                if not MAP_NAME_PATTERN.match(d.name):
                    continue
                try:
                    self._maps[d.name] = ServiceMap(d.name, d, snapshot_every=self.snapshot_every)
                except (FabplaceError, OSError, sqlite3.Error) as exc:
                    self._failed[d.name] = str(exc)
                    logger.error("map %s cannot be opened: %s", d.name, exc)

    def names(self) -> list[str]:
        with self._lock:
            return sorted(set(self._maps) | set(self._failed))

    def put(self, name: str, body: Any = None) -> tuple[ServiceMap, bool]:
        """Create or open map ``name``.

        Returns
        -------
        map : ServiceMap
        created : bool
        """
        check_map_name(name)
        settings = None if body is None else check_settings(body)
        with self._lock:
            m = self._maps.get(name)
            if m is not None:
                if settings is not None and settings != m.settings:
                    raise Conflict(f"map {name!r} exists with other settings ({json.dumps(m.settings)}); open it with an "
                                   "empty body or the same settings")
                return m, False
            directory = self.data / name
            existed = (directory / JOURNAL_NAME).exists()
            try:
                m = ServiceMap(name, directory, settings if settings is not None or existed
                               else check_settings({}), snapshot_every=self.snapshot_every)
            except ServiceError:
                if not existed and directory.is_dir() and not any(directory.iterdir()):
                    shutil.rmtree(directory, ignore_errors=True)
                raise
            self._failed.pop(name, None)
            self._maps[name] = m
            return m, m.created

    def get(self, name: str) -> ServiceMap:
        """The open map ``name``; :class:`NotFound` or :class:`Unavailable` otherwise."""
        check_map_name(name)
        with self._lock:
            m = self._maps.get(name)
            if m is None and name in self._failed:
                raise Unavailable(f"map {name!r} could not be opened: {self._failed[name]}")
        if m is None:
            raise NotFound(f"no map {name!r}; create it with PUT /maps/{name}")
        return m

    def close(self) -> None:
        with self._lock:
            for m in self._maps.values():
                m.close()
            self._maps.clear()
