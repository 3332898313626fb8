"""Named configurations and ``key=value`` overrides (merged, never mutated)."""
from __future__ import annotations

import copy
import json
from typing import Any, Mapping

#: Default configuration of ``fabplace evaluate`` / ``run`` / ``demo``.
DEFAULT_CONFIG: dict[str, Any] = {
    "fabmap": {
        # "fabmap1": exact FAB-MAP 1.0 kernel; "fabmap2": inverted index (same posteriors
        # for one-image places, binary location models); "lut" / "fbo": openFABMAP's
        # look-up-table and fast bail-out approximations (fabplace.fabmap_fast)
        "variant": "fabmap1",
        "model": "chow_liu",
        "new_place": "mean_field",
        "p_obs_given_exists": 0.39,
        "p_obs_given_absent": 0.005,
        "smoothing": 0.99,
        "n_samples": 3000,
    },
    "loop_closure": {
        "window": 40,
        "threshold": 0.98,
        "geometric_verification": True,
        "min_inliers": 20,
        "ratio": 0.8,
        "verify_top_k": 5,
        # True: RANSAC only for candidates already above the threshold (same accepted
        # loop closures, much faster online; sub-threshold scores become -inf)
        "lazy_verification": False,
        "consistency": 1,
        "consistency_tolerance": 3,
        "motion_model": False,
        "p_new_place": 0.9,
        "motion_bias": 0.5,
    },
    "descriptor": {
        # whole-image descriptor fused with FAB-MAP's log-likelihoods (fabplace.fusion):
        # "thumbnail" (SeqSLAM's patch-normalised 64x32 thumbnail) or "none"
        "name": "thumbnail",
        # w: a place moves by w x FAB-MAP's spread over places per standard deviation of
        # descriptor similarity (0 = FAB-MAP alone). None = by protocol: 2 when localising
        # against a reference map (traverses), 0 for loop closure within one run
        # (evaluation.protocol.AUTO_DESCRIPTOR_WEIGHT; measured on every shared dataset)
        "weight": None,
        # "sad" (SeqSLAM's sum of absolute differences, normalised) or "correlation"
        "similarity": "sad",
    },
    "sequence": {
        # L, frames per sequence (0 = single-image matching); route data only
        "length": 0,
        # also follow the map backwards (reversed traverses)
        "reverse": False,
        # the K summed frames are not independent: their log-likelihood is divided by this
        "temperature": 1.0,
        # local contrast normalisation over +-R places (None = the whole row)
        "contrast_window": None,
    },
    "evaluation": {
        # None: use the dataset's match_tolerance_frames (traverses: 0, matches.csv is final)
        "match_tolerance_frames": None,
        "recall_at": [1, 5, 10],
    },
    "random_state": 0,
}


def merge_config(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge ``overrides`` into a copy of ``base``; unknown keys are refused."""
    out = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        if key not in out:
            raise KeyError(f"unknown configuration key {key!r}; known: {sorted(out)}")
        if isinstance(out[key], dict):
            if not isinstance(value, Mapping):
                raise TypeError(f"configuration key {key!r} is a section, not a value")
            out[key] = merge_config(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_override(text: str) -> dict[str, Any]:
    """Parse ``section.key=value`` (value as JSON if possible, else a string)."""
    if "=" not in text:
        raise ValueError(f"override {text!r} is not of the form section.key=value")
    dotted, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = {"none": None, "true": True, "false": False}.get(raw.lower(), raw)
    node: dict[str, Any] = {}
    cur = node
    parts = dotted.strip().split(".")
    for part in parts[:-1]:
        cur[part] = {}
        cur = cur[part]
    cur[parts[-1]] = value
    return node


def resolve_config(overrides: list[str] | None = None, base: Mapping[str, Any] | None = None) -> dict:
    """Defaults, then each ``section.key=value`` override in order."""
    cfg = copy.deepcopy(dict(base or DEFAULT_CONFIG))
    for text in overrides or []:
        cfg = merge_config(cfg, parse_override(text))
    return cfg
