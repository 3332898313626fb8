"""The configuration of ``fabplace evaluate`` / ``run`` / ``demo``: a typed schema, its
defaults, and ``section.key=value`` overrides (merged, never mutated).

Every key has a declared type and range (:data:`SCHEMA`). Values coming from the command
line are text and are parsed *by the key's type*, so ``loop_closure.motion_model=off`` is
the boolean ``False`` (a string ``'off'`` would count as true), ``loop_closure.window=3.7``
is refused rather than truncated, and a detector with ``p_obs_given_exists`` below
``p_obs_given_absent`` (inverted: a word would be *more* likely seen where it is absent) is
refused. Every failure is a :class:`ConfigError` with a one-line message naming the key.
"""
from __future__ import annotations

import copy
import difflib
import json
import math
from dataclasses import dataclass
from typing import Any, Mapping

from .choices import CONTRAST_MODES, NEW_PLACE_MODELS, VARIANTS
from .exceptions import FabplaceError
from .validation import is_jsonable

__all__ = [
    "ConfigError", "Option", "SCHEMA", "DEFAULT_CONFIG", "BOOLEAN_WORDS",
    "merge_config", "parse_override", "resolve_config", "validate_config", "describe_config",
]


class ConfigError(FabplaceError, ValueError):
    """A configuration key is unknown, or its value has the wrong type or range."""


#: The only spellings of a boolean on the command line (case-insensitive).
BOOLEAN_WORDS = {"true": True, "on": True, "yes": True, "1": True,
                 "false": False, "off": False, "no": False, "0": False}
_NONE_WORDS = ("none", "null")


@dataclass(frozen=True)
class Option:
    """One configuration key: its type, range and default.

    Attributes
    ----------
    kind : {"bool", "int", "float", "str", "int_list"}
    default : object
    low, high : float, optional
        Bounds; ``low_open`` / ``high_open`` make them strict.
    choices : tuple of str, optional
        Allowed values of a ``"str"`` key.
    nullable : bool
        ``None`` (``none`` / ``null`` on the command line) is allowed.
    help : str
        What the key does (shown by ``fabplace config``).
    """

    kind: str
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[str, ...] | None = None
    nullable: bool = False

    def describe(self) -> str:
        """The accepted values in words, e.g. ``an integer >= 0``."""
        if self.kind == "bool":
            text = "a boolean (true/false, on/off, yes/no, 1/0)"
        elif self.kind == "str":
            text = "one of " + ", ".join(self.choices or ()) if self.choices else "a string"
        else:
            text = {"int": "an integer", "float": "a number", "int_list": "a list of integers"}[self.kind]
            bounds = []
            if self.low is not None:
                bounds.append(f"{'>' if self.low_open else '>='} {_fmt(self.low)}")
            if self.high is not None:
                bounds.append(f"{'<' if self.high_open else '<='} {_fmt(self.high)}")
            if bounds:
                text += (", each " if self.kind == "int_list" else " ") + " and ".join(bounds)
        return text + (", or none" if self.nullable else "")


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


def _prob(default, help, *, low_open=False, high_open=False) -> Option:
    return Option("float", default, help, low=0.0, high=1.0, low_open=low_open, high_open=high_open)


#: Every configuration key, by section. ``random_state`` is a top-level key.
SCHEMA: dict[str, Any] = {
    "fabmap": {
        "variant": Option("str", "fabmap1", "inference: fabmap1 (exact FAB-MAP 1.0), fabmap2 (inverted "
                          "index), lut / fbo (openFABMAP's look-up-table and fast bail-out)",
                          choices=VARIANTS),
        "model": Option("str", "chow_liu", "appearance model of the words",
                        choices=("chow_liu", "naive_bayes")),
        "new_place": Option("str", "mean_field", "new-place model (sampled needs training observations)",
                            choices=NEW_PLACE_MODELS),
        "p_obs_given_exists": _prob(0.39, "detector p(z=1 | e=1): a present word is seen", low_open=True),
        "p_obs_given_absent": _prob(0.005, "detector p(z=1 | e=0): an absent word is seen (false positive)",
                                    high_open=True),
        "smoothing": _prob(0.99, "posterior smoothing (FAB-MAP practice: 0.99)"),
        "n_samples": Option("int", 3000, "training samples for the sampled new place", low=1),
    },
    "loop_closure": {
        "window": Option("int", 40, "most recent frames kept out of the hypotheses", low=0),
        "threshold": _prob(0.98, "accept a loop closure at this posterior", low_open=True),
        "geometric_verification": Option("bool", True, "RANSAC epipolar check of the best candidates"),
        "min_inliers": Option("int", 20, "inliers needed to pass geometric verification", low=0),
        # a-contrario (ORSA) bound: the inliers needed grow with the matches and the image,
        # instead of one count chosen for one camera (fabplace.geometry.log10_false_alarms)
        "max_false_alarms": Option("float", None, "verification also needs the geometry's number of "
                                   "false alarms <= this (1 is customary; none = inlier count only)",
                                   low=0, low_open=True, nullable=True),
        # FAB-MAP's posterior saturates near 1 for many frames; ranking them by appearance
        # alone put weakly verified false closures above strongly verified true ones
        "geometric_evidence": Option("bool", True, "rank verified detections by appearance log-odds "
                                     "+ the geometry's -ln(number of false alarms)"),
        # FabMap2 at scale: exact top-k and decision by dynamic pruning, the normaliser bounded
        # (online runs only: evaluation needs every place's posterior)
        "pruned_search": Option("bool", False, "fabmap2: candidates by the pruned exact top-k search "
                                "(sublinear; probabilities at the normaliser's bound; fabplace run only)"),
        "ratio": _prob(0.8, "Lowe ratio of the feature matches", low_open=True),
        "verify_top_k": Option("int", 5, "candidates verified per frame", low=1),
        # True: RANSAC only for candidates already above the threshold (same accepted
        # loop closures, much faster online; sub-threshold scores become -inf)
        "lazy_verification": Option("bool", False, "verify only candidates above the threshold"),
        "consistency": Option("int", 1, "consecutive frames that must agree (1 = off)", low=1),
        "consistency_tolerance": Option("int", 3, "places apart that still agree", low=0),
        "motion_model": Option("bool", False, "openFABMAP's motion prior over neighbouring places"),
        "p_new_place": _prob(0.9, "motion model: prior of the new place", low_open=True, high_open=True),
        "motion_bias": _prob(0.5, "motion model: forward share of the flowing mass"),
    },
    "descriptor": {
        # whole-image descriptor fused with FAB-MAP's log-likelihoods (fabplace.fusion)
        "name": Option("str", "thumbnail", "whole-image descriptor fused with FAB-MAP (a name of "
                       "fabplace.descriptors.DESCRIPTORS, or none)", nullable=True),
        # w: a place moves by w x FAB-MAP's spread over places per standard deviation of
        # descriptor similarity (0 = FAB-MAP alone). None = by protocol: 2 when localising
        # against a reference map (traverses), 0 for loop closure within one run
        # (evaluation.protocol.AUTO_DESCRIPTOR_WEIGHT; measured on every shared dataset)
        "weight": Option("float", None, "fusion weight (none = by protocol: 2 traverses, 0 loop closure)",
                         low=0.0, nullable=True),
        "similarity": Option("str", "sad", "descriptor similarity", choices=("sad", "correlation")),
        # a change of heading rolls a 360-degree panorama's columns: compared at the best
        # circular shift, its thumbnail keeps matching (fabplace.fusion "sad_circular")
        "panorama": Option("str", "auto", "360-degree panoramas: thumbnails compared at their best "
                           "circular column shift (auto: when the map's frames wrap around; traverses)",
                           choices=("auto", "yes", "no")),
    },
    "sequence": {
        "length": Option("int", 0, "L, frames per sequence (0 = single-image matching); route data only",
                         low=0),
        "reverse": Option("bool", False, "also follow the map backwards (reversed traverses)"),
        # the K summed frames are not independent: their log-likelihood is divided by this
        "temperature": Option("float", 1.0, "divides the summed sequence log-likelihood", low=0.0,
                              low_open=True),
        # R = 10 is SeqSLAM's published window (fabplace.sequence.DEFAULT_CONTRAST_WINDOW)
        "contrast_window": Option("int", 10, "R of the local contrast normalisation, in places "
                                  "(none = whole-row z-score only)", low=1, nullable=True),
        "contrast": Option("str", "blend", "how the window is used: blend = whole-row plus local "
                           "z-score, local = SeqSLAM's local z-score alone", choices=CONTRAST_MODES),
    },
    "evaluation": {
        # None: use the dataset's match_tolerance_frames (traverses: 0, matches.csv is final)
        "match_tolerance_frames": Option("int", None, "match tolerance in frames (none = the dataset's)",
                                         low=0, nullable=True),
        "recall_at": Option("int_list", [1, 5, 10], "K of the Recall@K figures", low=1),
    },
    "adaptation": {
        # online runs (fabplace run IMAGES, sequence datasets): refit the binarizers and the
        # tree on the first N frames, then go on with them (fabplace.evaluation.online_adapt)
        "after": Option("int", 0, "online runs: refit the binarizers and Chow-Liu tree on the first N "
                        "frames, then use them (0 = off)", low=0),
    },
    "image": {
        # 1600: an 8000x6000 JPEG then needs ~0.6 GB instead of 11 GB; every shared dataset's
        # images are far smaller, so their results do not change (fabplace.images)
        "max_side": Option("int", 1600, "working resolution: images whose longer side exceeds this are "
                           "shrunk to it before extraction (0 = no limit)", low=0),
        # fabplace run: decoding the next frame overlaps encoding this one (OpenCV's decoders
        # release the GIL); 1 frame ahead hides the decode, more only holds more frames
        "prefetch": Option("int", 1, "fabplace run: frames read (decoded) ahead in a background thread, "
                           "overlapping decoding with encoding (0 = off)", low=0, high=64),
    },
    "words": {
        # none = the encoder's own setting (hard unless it was saved with multiple assignment);
        # the choices are fabplace.assignment.ASSIGNMENTS (tests/test_soft_assignment.py)
        "assignment": Option("str", None, "descriptor -> words: hard (nearest word) or multiple "
                             "(k nearest; none = the encoder's own)", choices=("hard", "multiple"),
                             nullable=True),
        "k": Option("int", None, "multiple assignment: words per descriptor (none = the encoder's own)",
                    low=1, high=16, nullable=True),
        "ratio": Option("float", None, "multiple assignment: keep the j-th word only if d_j <= ratio d_1 "
                        "(none = the encoder's own)", low=1.0, nullable=True),
    },
    "random_state": Option("int", 0, "seed of every random step", low=0),
}


def _defaults(schema: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _defaults(v) if isinstance(v, Mapping) else copy.deepcopy(v.default) for k, v in schema.items()}


#: Default configuration (derived from :data:`SCHEMA`).
DEFAULT_CONFIG: dict[str, Any] = _defaults(SCHEMA)


# ------------------------------------------------------------------------------ values
def _bad(key: str, option: Option, value: Any) -> ConfigError:
    shown = value if isinstance(value, str) else json.dumps(value) if is_jsonable(value) else repr(value)
    if isinstance(shown, str) and len(shown) > 60:
        shown = shown[:57] + "..."
    return ConfigError(f"configuration key {key} must be {option.describe()}, got {shown!r}")


def _parse_number(text: str, kind: str):
    try:
        return int(text) if kind == "int" else float(text)
    except ValueError:
        if kind == "int":
            # "3.0" is the integer 3; "3.7" is refused by the caller, not truncated
            return float(text)
        raise


def coerce_value(key: str, option: Option, value: Any) -> Any:
    """``value`` (a Python value or command-line text) as ``option``'s type, range-checked.

    Raises
    ------
    ConfigError
        Wrong type or out of range; the message names ``key`` and the accepted values.
    """
    if value is None or (isinstance(value, str) and value.strip().lower() in _NONE_WORDS):
        if option.nullable:
            return None
        raise _bad(key, option, value)
    if option.kind == "bool":
        if isinstance(value, bool):
            return value
        if isinstance(value, int) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in BOOLEAN_WORDS:
            return BOOLEAN_WORDS[value.strip().lower()]
        raise _bad(key, option, value)
    if option.kind == "str":
        if not isinstance(value, str) or (option.choices and value not in option.choices):
            raise _bad(key, option, value)
        return value
    if option.kind == "int_list":
        items = value
        if isinstance(value, str):
            text = value.strip()
            try:
                items = json.loads(text) if text.startswith("[") else [s for s in text.split(",") if s.strip()]
            except json.JSONDecodeError:
                raise _bad(key, option, value) from None
        if not isinstance(items, (list, tuple)) or not items:
            raise _bad(key, option, value)
        scalar = Option("int", None, option.help, low=option.low, high=option.high)
        try:
            return [coerce_value(key, scalar, v) for v in items]
        except ConfigError:
            raise _bad(key, option, value) from None
    # int / float
    number = value
    if isinstance(value, str):
        try:
            number = _parse_number(value.strip(), option.kind)
        except ValueError:
            raise _bad(key, option, value) from None
    if isinstance(number, bool) or not isinstance(number, (int, float)):
        raise _bad(key, option, value)
    if isinstance(number, float) and not math.isfinite(number):
        raise _bad(key, option, value)
    if option.kind == "int":
        if isinstance(number, float):
            if not number.is_integer():
                raise _bad(key, option, value)
            number = int(number)
    else:
        number = float(number)
    if option.low is not None and (number < option.low or (option.low_open and number == option.low)):
        raise _bad(key, option, value)
    if option.high is not None and (number > option.high or (option.high_open and number == option.high)):
        raise _bad(key, option, value)
    return number


# ------------------------------------------------------------------------------ merging
def _unknown(dotted: str, known: list[str]) -> ConfigError:
    close = difflib.get_close_matches(dotted, known, n=1)
    hint = f"; did you mean {close[0]}?" if close else ""
    return ConfigError(f"unknown configuration key {dotted!r}{hint} (`fabplace config` lists them all)")


def _all_keys(schema: Mapping[str, Any] = SCHEMA, prefix: str = "") -> list[str]:
    out = []
    for k, v in schema.items():
        out.extend(_all_keys(v, f"{prefix}{k}.") if isinstance(v, Mapping) else [f"{prefix}{k}"])
    return out


def merge_config(base: Mapping[str, Any], overrides: Mapping[str, Any], *,
                 _schema: Mapping[str, Any] = SCHEMA, _prefix: str = "") -> dict[str, Any]:
    """Deep-merge ``overrides`` into a copy of ``base``, each value checked against :data:`SCHEMA`.

    Raises
    ------
    ConfigError
        An unknown key, a value given for a whole section, or a value of the wrong type
        or range.
    """
    out = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        dotted = f"{_prefix}{key}"
        if not isinstance(key, str) or key not in _schema:
            raise _unknown(dotted, _all_keys())
        spec = _schema[key]
        if isinstance(spec, Mapping):
            if not isinstance(value, Mapping):
                raise ConfigError(f"configuration key {dotted!r} is a section, not a value; set one of its "
                                  f"keys, e.g. {dotted}.{next(iter(spec))}=...")
            out[key] = merge_config(out.get(key, {}), value, _schema=spec, _prefix=f"{dotted}.")
        elif isinstance(value, Mapping):
            raise ConfigError(f"configuration key {dotted!r} is a value, not a section; use {dotted}=VALUE")
        else:
            out[key] = coerce_value(dotted, spec, value)
    return out


def parse_override(text: str) -> dict[str, Any]:
    """Parse ``section.key=value`` into a nested one-key dict; the value stays text.

    The text is converted by the key's declared type when merged (:func:`merge_config`).
    """
    if not isinstance(text, str) or "=" not in text:
        raise ConfigError(f"override {text!r} is not of the form section.key=value")
    dotted, raw = text.split("=", 1)
    parts = [p.strip() for p in dotted.strip().split(".")]
    if not all(parts):
        raise ConfigError(f"override {text!r} has an empty key; use section.key=value")
    node: dict[str, Any] = {}
    cur = node
    for part in parts[:-1]:
        cur[part] = {}
        cur = cur[part]
    cur[parts[-1]] = raw.strip()
    return node


def validate_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """Check a whole configuration: every key, every value, and the rules across keys.

    Returns
    -------
    dict
        A checked copy (values converted to their declared types).

    Raises
    ------
    ConfigError
    """
    cfg = merge_config(DEFAULT_CONFIG, config)
    f = cfg["fabmap"]
    if f["p_obs_given_exists"] <= f["p_obs_given_absent"]:
        raise ConfigError(
            f"fabmap.p_obs_given_exists ({f['p_obs_given_exists']}) must exceed fabmap.p_obs_given_absent "
            f"({f['p_obs_given_absent']}): a detector that sees absent words more often than present ones "
            "is inverted"
        )
    return cfg


def resolve_config(overrides: list[str] | None = None, base: Mapping[str, Any] | None = None) -> dict:
    """Defaults (or ``base``), then each ``section.key=value`` override in order, validated."""
    cfg = copy.deepcopy(dict(DEFAULT_CONFIG if base is None else base))
    for text in overrides or []:
        cfg = merge_config(cfg, parse_override(text))
    return validate_config(cfg)


def describe_config(schema: Mapping[str, Any] = SCHEMA, prefix: str = "") -> list[dict[str, Any]]:
    """Every key as ``{"key", "default", "accepts", "help"}`` rows (for ``fabplace config``)."""
    rows = []
    for k, v in schema.items():
        if isinstance(v, Mapping):
            rows.extend(describe_config(v, f"{prefix}{k}."))
        else:
            rows.append({"key": f"{prefix}{k}", "default": v.default, "accepts": v.describe(), "help": v.help})
    return rows
