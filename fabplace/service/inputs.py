"""Frames posted as JSON: a frame's precomputed local features, or its observation vector.

Besides an image file, ``POST /maps/{name}/frames`` and ``/query`` take a body with
``Content-Type: application/json`` in one of two shapes, told apart by their fields.

**Features** (keypoints and descriptors the client extracted itself)::

    {"keypoints": [[x, y, size, angle], ...],
     "descriptors": [[d0, d1, ...], ...],
     "dtype": "float32"}

- ``keypoints``: N rows of 4 numbers (pixels, pixels, pixels, degrees: OpenCV's
  ``KeyPoint.pt``, ``.size`` and ``.angle``), finite, ``size >= 0``; or a base64 string of
  the float32 little-endian bytes of the (N, 4) array in row-major order.
- ``descriptors``: N rows of D numbers, D and the dtype being the map's extractor's (SIFT:
  128 float32; ORB: 32 uint8 bytes, integers 0-255); or a base64 string of the (N, D)
  array's little-endian bytes in row-major order. Float values must be finite in float32.
- ``dtype`` (optional): ``"float32"`` or ``"uint8"``; when given it must be the map's.

N may be 0 (a frame without keypoints), and at most :data:`MAX_KEYPOINTS`. The frame is then
quantised to visual words by the map's encoder, as the features of a posted image would be,
and verified geometrically with these keypoints.

**Observation vector** (the frame's binary observation, computed by the client)::

    {"observation": [0, 1, 0, ...]}

exactly ``n_bits`` integers, each 0 or 1. It goes straight to the map: no geometric
verification (there are no keypoints).

What a map can take depends on its models and settings (:class:`FrameInputs`): features
need visual words, and no bits computed from the image (global-descriptor groups such as
colour or edge, or a fused whole-image descriptor); an observation vector needs a map that
does not verify geometrically and fuses no whole-image descriptor. A body the map cannot
use is refused (409) with the reason; a malformed one gets 400. JSON's non-standard
``NaN`` / ``Infinity`` literals are refused.

The journal keeps such a frame as a record of its own (:func:`pack_record`): the observation
bits and, for features, the keypoints and descriptors, so a replay feeds the detector exactly
what it was fed (a ``.npz`` in memory, read back with ``allow_pickle=False``).
"""
from __future__ import annotations

import base64
import binascii
import io
import json
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..exceptions import FormatError
from ..features import Features
from .errors import BadRequest, Conflict

__all__ = ["JSON_TYPE", "FEATURES_RECORD", "OBSERVATION_RECORD", "RECORD_TYPES", "MAX_KEYPOINTS",
           "FrameInputs", "PostedFrame", "parse_json_frame", "pack_record", "unpack_record"]

#: The media type of a frame posted as JSON (features or observation).
JSON_TYPE = "application/json"
#: Journal record types of JSON frames (not media types a client sends).
FEATURES_RECORD = "application/vnd.fabplace.features+npz"
OBSERVATION_RECORD = "application/vnd.fabplace.observation+npz"
RECORD_TYPES = (FEATURES_RECORD, OBSERVATION_RECORD)
#: Most keypoints one posted frame may carry (the body bound, ``--max-body-mb``, applies too).
MAX_KEYPOINTS = 100_000

_FEATURE_FIELDS = ("keypoints", "descriptors", "dtype")
_OBSERVATION_FIELDS = ("observation",)
_DTYPES = {"float32": np.dtype("<f4"), "uint8": np.dtype("u1")}


@dataclass(frozen=True)
class FrameInputs:
    """What a map's models and settings let a client post instead of an image.

    Attributes
    ----------
    n_bits : int
        Length of the map's observation vectors.
    extractor : str or None
        Name of the local-feature extractor (``"sift"``, ``"orb"``); None without visual words.
    descriptor_size : int
        D: floats (or bytes, for binary descriptors) per local descriptor; 0 without words.
    binary : bool
        True for packed binary descriptors (uint8), False for float32 ones.
    image_groups : tuple of str
        Names of the encoder's global-descriptor groups (bits computed from the image).
    fused_descriptor : str or None
        Name of the whole-image descriptor fused with FAB-MAP, None when its weight is 0.
    verification : bool
        True when the map verifies loop closures geometrically (needs keypoints).
    """

    n_bits: int
    extractor: str | None
    descriptor_size: int
    binary: bool
    image_groups: tuple[str, ...]
    fused_descriptor: str | None
    verification: bool

    @classmethod
    def from_encoder(cls, encoder, *, verification: bool, fused_descriptor: str | None) -> "FrameInputs":
        """The inputs a map built on ``encoder`` takes.

        Parameters
        ----------
        encoder : ObservationEncoder
            The map's fitted encoder.
        verification : bool
            The map's ``loop_closure.geometric_verification``.
        fused_descriptor : str or None
            Name of the fused whole-image descriptor (None: not fused).
        """
        words = bool(encoder.uses_words)
        return cls(n_bits=int(encoder.n_bits), extractor=encoder.extractor.name if words else None,
                   descriptor_size=int(encoder.extractor.descriptor_size) if words else 0,
                   binary=bool(encoder.extractor.binary) if words else False,
                   image_groups=tuple(g.name for g in encoder.groups), fused_descriptor=fused_descriptor,
                   verification=bool(verification))

    @property
    def dtype(self) -> str:
        """The descriptor dtype the map takes: ``"uint8"`` (binary) or ``"float32"``."""
        return "uint8" if self.binary else "float32"

    def refusal(self, kind: str) -> str | None:
        """Why this map cannot take a ``kind`` frame (``"features"`` / ``"observation"``), or None."""
        fused = (f"it fuses the whole-image {self.fused_descriptor!r} descriptor (descriptor.weight > 0), "
                 "which needs the image: post the image")
        if kind == "features":
            if self.extractor is None:
                return "its models have no visual words, so local features give no bits: post the image " \
                       "or its observation vector"
            if self.image_groups:
                return (f"its models' observation has {', '.join(self.image_groups)} bits, computed from the "
                        "image, which features cannot give: post the image or its observation vector, or use "
                        "a map whose models have visual words only (PUT with {\"models_name\": \"bow\"})")
            return None if self.fused_descriptor is None else fused
        if kind == "observation":
            if self.verification:
                return ("it verifies loop closures geometrically and an observation vector has no keypoints: "
                        "post the image or its features, or use a map made with "
                        "{\"set\": [\"loop_closure.geometric_verification=false\"]}")
            return None if self.fused_descriptor is None else fused
        raise ValueError(f"kind must be 'features' or 'observation', got {kind!r}")

    def describe(self) -> dict[str, Any]:
        """JSON for ``GET /maps/{name}``: what each kind of frame must look like, or why it is refused."""
        features: dict[str, Any] = {"accepted": self.refusal("features") is None}
        if features["accepted"]:
            features.update(extractor=self.extractor, descriptor_size=self.descriptor_size, dtype=self.dtype,
                            max_keypoints=MAX_KEYPOINTS)
        else:
            features["reason"] = self.refusal("features")
        observation: dict[str, Any] = {"accepted": self.refusal("observation") is None, "n_bits": self.n_bits}
        if not observation["accepted"]:
            observation["reason"] = self.refusal("observation")
        return {"image": ["image/jpeg", "image/png"], "features": features, "observation": observation}


@dataclass(frozen=True, eq=False)
class PostedFrame:
    """A JSON frame, checked against the map's :class:`FrameInputs`.

    Attributes
    ----------
    kind : {"features", "observation"}
    features : Features or None
        The posted keypoints (N, 4) and descriptors (N, D), for ``"features"``.
    observation : ndarray of uint8, shape (n_bits,), or None
        The posted bits, for ``"observation"``.
    """

    kind: str
    features: Features | None = None
    observation: np.ndarray | None = None


def _reject_constant(name: str):
    raise BadRequest(f"{name} is not allowed in the body (JSON has no NaN or Infinity; send finite numbers)")


def load_json(data: bytes) -> Any:
    """The JSON value of a body; :class:`BadRequest` for invalid JSON, ``NaN`` or ``Infinity``."""
    try:
        return json.loads(data, parse_constant=_reject_constant)
    except BadRequest:
        raise
    except RecursionError:
        raise BadRequest("the body is not valid JSON (nested too deeply)") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadRequest(f"the body is not valid JSON ({exc})") from None


def _from_base64(text: str, what: str, dtype: np.dtype, cols: int) -> np.ndarray:
    """An (N, cols) array from the base64 of its little-endian row-major bytes."""
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise BadRequest(f"'{what}' is a string but not valid base64 ({exc})") from None
    row = cols * dtype.itemsize
    if len(raw) % row:
        raise BadRequest(f"'{what}' decodes to {len(raw)} bytes, not a whole number of rows of {cols} "
                         f"{dtype.name} ({row} bytes each)")
    # a copy: frombuffer's array is read-only and would stay so inside Features
    return np.frombuffer(raw, dtype=dtype).reshape(-1, cols).copy()


def _from_lists(value: list, what: str, cols: int) -> np.ndarray:
    """An (N, cols) numeric array from N lists of ``cols`` numbers (dtype as given)."""
    if not value:
        return np.zeros((0, cols), np.int64)  # integer: valid for every dtype below
    try:
        arr = np.array(value)
    except (ValueError, TypeError, OverflowError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != cols:
        shape = "ragged" if arr is None else f"shape {arr.shape}"
        raise BadRequest(f"'{what}' must be a list of rows of {cols} numbers (got {shape})")
    if arr.dtype.kind not in "iuf":
        got = "true/false" if arr.dtype.kind == "b" else "non-numbers"
        raise BadRequest(f"'{what}' must hold numbers only (got {got})")
    return arr


def _rows(value: Any, what: str, dtype: np.dtype, cols: int) -> np.ndarray:
    """``value`` (nested lists or base64) as a finite (N, cols) array of ``dtype``."""
    if isinstance(value, str):
        arr = _from_base64(value, what, dtype, cols)
    elif isinstance(value, list):
        arr = _from_lists(value, what, cols)
    else:
        raise BadRequest(f"'{what}' must be a list of rows or a base64 string, got {type(value).__name__}")
    if len(arr) > MAX_KEYPOINTS:
        raise BadRequest(f"'{what}' has {len(arr)} rows; at most {MAX_KEYPOINTS} keypoints per frame")
    if dtype.kind == "u":
        if arr.dtype.kind == "f":
            raise BadRequest(f"'{what}' must hold integers 0-255 ({dtype.name}), got floating-point numbers")
        if arr.size and (arr.min() < 0 or arr.max() > 255):
            raise BadRequest(f"'{what}' must hold integers 0-255 ({dtype.name}), got values in "
                             f"[{arr.min()}, {arr.max()}]")
        return np.ascontiguousarray(arr, dtype=np.uint8)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.isfinite(out).all():
        raise BadRequest(f"'{what}' must hold finite float32 numbers (got NaN, infinity or a value too large)")
    return out


def _fields(body: dict, known: tuple, required: tuple) -> None:
    unknown = sorted(set(body) - set(known))
    if unknown:
        raise BadRequest(f"unknown field(s) {unknown} in the frame; known: {', '.join(known)}")
    missing = [f for f in required if f not in body]
    if missing:
        raise BadRequest(f"the frame lacks the field(s) {missing} (a features frame needs keypoints and "
                         "descriptors)")


def _parse_features(body: dict, inputs: FrameInputs) -> Features:
    _fields(body, _FEATURE_FIELDS, ("keypoints", "descriptors"))
    want = inputs.dtype
    if "dtype" in body:
        given = body["dtype"]
        if not isinstance(given, str) or given not in _DTYPES:
            raise BadRequest(f"'dtype' must be \"float32\" or \"uint8\", got {json.dumps(given)[:40]}")
        if given != want:
            raise BadRequest(f"this map's {inputs.extractor} features take {want} descriptors of length "
                             f"{inputs.descriptor_size}, got dtype {given!r}")
    kp = _rows(body["keypoints"], "keypoints", _DTYPES["float32"], 4)
    if (kp[:, 2] < 0).any():
        raise BadRequest("'keypoints' columns are x, y, size, angle: a size is negative")
    desc = _rows(body["descriptors"], "descriptors", _DTYPES[want], inputs.descriptor_size)
    if len(desc) != len(kp):
        raise BadRequest(f"{len(kp)} keypoints but {len(desc)} descriptors; give one descriptor per keypoint")
    return Features(kp, desc, inputs.binary)


def _parse_observation(body: dict, inputs: FrameInputs) -> np.ndarray:
    _fields(body, _OBSERVATION_FIELDS, _OBSERVATION_FIELDS)
    value = body["observation"]
    if not isinstance(value, list):
        raise BadRequest(f"'observation' must be a list of {inputs.n_bits} integers 0 or 1, got "
                         f"{type(value).__name__}")
    if len(value) != inputs.n_bits:
        raise BadRequest(f"'observation' has {len(value)} values; this map's observations have {inputs.n_bits} bits")
    # exact type test: JSON true/false and 1.0 are not bits (bool is a subclass of int)
    if not all(type(x) is int and (x == 0 or x == 1) for x in value):
        bad = next(x for x in value if not (type(x) is int and (x == 0 or x == 1)))
        raise BadRequest(f"'observation' must hold only the integers 0 and 1, got {json.dumps(bad)[:40]}")
    return np.array(value, dtype=np.uint8)


def parse_json_frame(data: bytes, inputs: FrameInputs) -> PostedFrame:
    """Parse and check a JSON frame body against the map's inputs.

    Parameters
    ----------
    data : bytes
        The request body (UTF-8 JSON).
    inputs : FrameInputs
        What the map takes.

    Returns
    -------
    PostedFrame

    Raises
    ------
    BadRequest
        Invalid JSON, a body that is neither shape, missing or unknown fields, wrong lengths,
        dtypes or values (the message is one line naming the field).
    Conflict
        A well-formed frame of a kind this map cannot use (:meth:`FrameInputs.refusal`);
        checked before the fields' details, so the client learns first that it must send
        something else.
    """
    body = load_json(data)
    if not isinstance(body, dict):
        raise BadRequest("a JSON frame must be an object: {\"keypoints\": ..., \"descriptors\": ...} or "
                         "{\"observation\": [...]}")
    if "observation" in body and set(body) & set(_FEATURE_FIELDS):
        raise BadRequest("send either features (keypoints, descriptors) or an observation, not both")
    if "observation" in body:
        kind = "observation"
    elif set(body) & set(_FEATURE_FIELDS):
        kind = "features"
    else:
        raise BadRequest("a JSON frame needs {\"keypoints\": ..., \"descriptors\": ...} or {\"observation\": [...]}; "
                     f"got the field(s) {sorted(body)[:8]}")
    # whether the map can use this kind at all comes before the fields' details
    reason = inputs.refusal(kind)
    if reason is not None:
        raise Conflict(f"this map cannot take {kind} frames: {reason}")
    if kind == "observation":
        return PostedFrame(kind, observation=_parse_observation(body, inputs))
    return PostedFrame(kind, features=_parse_features(body, inputs))


# ---------------------------------------------------------------------- journal records
def pack_record(bits: np.ndarray, features: Features | None) -> tuple[str, bytes]:
    """A JSON frame as a journal record: ``(record type, bytes)``.

    Parameters
    ----------
    bits : ndarray of uint8, shape (n_bits,)
        The observation the detector was given.
    features : Features or None
        The posted features (None for an observation frame).

    Returns
    -------
    record_type : str
        :data:`FEATURES_RECORD` or :data:`OBSERVATION_RECORD`.
    data : bytes
        An uncompressed ``.npz`` (numeric arrays only).
    """
    arrays = {"bits": np.ascontiguousarray(bits, dtype=np.uint8)}
    if features is not None:
        arrays.update(keypoints=features.keypoints, descriptors=features.descriptors,
                      binary=np.array(features.binary, dtype=np.uint8))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return (OBSERVATION_RECORD if features is None else FEATURES_RECORD), buf.getvalue()


def unpack_record(record_type: str, data: bytes) -> tuple[np.ndarray, Features | None]:
    """The ``(bits, features)`` of a record written by :func:`pack_record`.

    Raises
    ------
    FormatError
        An unknown record type, or bytes that are not such a record.
    """
    if record_type not in RECORD_TYPES:
        raise FormatError(f"unknown journal record type {record_type!r}")
    want = {"bits"} | ({"keypoints", "descriptors", "binary"} if record_type == FEATURES_RECORD else set())
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise FormatError(f"unreadable {record_type} record ({exc})") from exc
    if set(arrays) != want:
        raise FormatError(f"a {record_type} record holds {sorted(arrays)}, expected {sorted(want)}")
    bits = arrays["bits"]
    if bits.dtype != np.uint8 or bits.ndim != 1:
        raise FormatError(f"record bits must be a uint8 vector, got {bits.dtype} of shape {bits.shape}")
    if record_type == OBSERVATION_RECORD:
        return bits, None
    try:
        features = Features(arrays["keypoints"], arrays["descriptors"], bool(arrays["binary"]))
    except (TypeError, ValueError) as exc:
        raise FormatError(f"record features are inconsistent ({exc})") from exc
    return bits, features
