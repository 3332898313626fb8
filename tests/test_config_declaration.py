"""The configuration schema is the one declaration of the defaults: constructors agree with it."""
from __future__ import annotations

import inspect

import pytest

from fabplace.config import SCHEMA

# Where a library constructor deliberately differs from the command line's default, and why.
DELIBERATE = {
    # the library detector needs no local features unless asked; the CLI and evaluate extract
    # them anyway, so verification is on there
    ("loop_closure", "geometric_verification"): (True, False),
}


def _ctor_defaults(cls) -> dict:
    return {k: p.default for k, p in inspect.signature(cls.__init__).parameters.items()
            if p.default is not inspect.Parameter.empty}


def _targets():
    from fabplace.fabmap import FabMap
    from fabplace.fabmap2 import FabMap2
    from fabplace.fabmap_fast import FabMapFBO, FabMapLUT
    from fabplace.loop_closure import LoopClosureDetector

    return [("fabmap", cls) for cls in (FabMap, FabMap2, FabMapLUT, FabMapFBO)] + [("loop_closure",
                                                                                   LoopClosureDetector)]


@pytest.mark.parametrize("section, cls", _targets(), ids=lambda x: getattr(x, "__name__", x))
def test_constructor_defaults_equal_the_schema(section, cls):
    ctor = _ctor_defaults(cls)
    shared = [k for k in SCHEMA[section] if k in ctor]
    assert len(shared) >= 5, "the constructor no longer takes the section's keys"
    for key in shared:
        expected = SCHEMA[section][key].default
        if (section, key) in DELIBERATE:
            assert (expected, ctor[key]) == DELIBERATE[(section, key)], key
        else:
            assert ctor[key] == expected, f"{cls.__name__}({key}={ctor[key]!r}) but {section}.{key} = {expected!r}"


def test_every_loop_closure_key_reaches_the_detector():
    from fabplace.loop_closure import LoopClosureDetector

    params = set(inspect.signature(LoopClosureDetector.__init__).parameters)
    assert set(SCHEMA["loop_closure"]) <= params


def test_builders_pass_every_key(monkeypatch):
    """A non-default value of every fabmap / loop_closure key arrives in the built objects."""
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import build_detector, build_fabmap
    from tests.helpers import random_tree

    tree = random_tree(12, seed=3)
    cfg = resolve_config(["fabmap.p_obs_given_exists=0.41", "fabmap.p_obs_given_absent=0.01",
                          "fabmap.smoothing=0.95", "fabmap.n_samples=7", "fabmap.model=naive_bayes",
                          "loop_closure.window=3", "loop_closure.threshold=0.9", "loop_closure.min_inliers=9",
                          "loop_closure.ratio=0.7", "loop_closure.verify_top_k=2",
                          "loop_closure.lazy_verification=on", "loop_closure.consistency=2",
                          "loop_closure.consistency_tolerance=1", "loop_closure.motion_model=on",
                          "loop_closure.p_new_place=0.8", "loop_closure.motion_bias=0.3",
                          "loop_closure.geometric_verification=off"])
    fm = build_fabmap(tree, cfg)
    for key in ("p_obs_given_exists", "p_obs_given_absent", "smoothing", "n_samples", "model"):
        assert getattr(fm, key) == cfg["fabmap"][key], key
    det = build_detector(fm, cfg)
    for key, value in cfg["loop_closure"].items():
        assert getattr(det, key) == value, key
