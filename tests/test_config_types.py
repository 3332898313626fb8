"""The typed configuration: every key parsed by its declared type and range (issue: wrong
answers from ``--set``), and the ``--set`` parser fuzzed: a clear ConfigError or a valid
configuration, never another exception."""
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fabplace.config import (
    BOOLEAN_WORDS, DEFAULT_CONFIG, SCHEMA, ConfigError, Option, describe_config, resolve_config,
    validate_config,
)


def _options():
    for section, keys in SCHEMA.items():
        if isinstance(keys, Option):
            yield section, keys
        else:
            for key, opt in keys.items():
                yield f"{section}.{key}", opt


BOOL_KEYS = [k for k, o in _options() if o.kind == "bool"]


@pytest.mark.parametrize("word", sorted(BOOLEAN_WORDS))
@pytest.mark.parametrize("key", BOOL_KEYS)
def test_boolean_words_parse_to_booleans(key, word):
    section, name = key.split(".")
    for spelling in (word, word.upper()):
        value = resolve_config([f"{key}={spelling}"])[section][name]
        assert value is BOOLEAN_WORDS[word]


def test_off_switches_motion_model_and_verification_off():
    # the string 'off' counted as true before: the motion model switched on
    cfg = resolve_config(["loop_closure.motion_model=off", "loop_closure.geometric_verification=off"])
    assert cfg["loop_closure"]["motion_model"] is False
    assert cfg["loop_closure"]["geometric_verification"] is False
    cfg = resolve_config(["loop_closure.motion_model=no", "loop_closure.motion_model=on"])
    assert cfg["loop_closure"]["motion_model"] is True


@pytest.mark.parametrize("word", ["maybe", "2", "-1", "tru", "", "none", "0.5"])
def test_other_boolean_spellings_refused(word):
    with pytest.raises(ConfigError, match="loop_closure.motion_model must be a boolean"):
        resolve_config([f"loop_closure.motion_model={word}"])


def test_non_integer_window_refused_not_truncated():
    with pytest.raises(ConfigError, match=r"loop_closure.window must be an integer >= 0, got '3.7'"):
        resolve_config(["loop_closure.window=3.7"])
    assert resolve_config(["loop_closure.window=3"])["loop_closure"]["window"] == 3
    assert resolve_config(["loop_closure.window=3.0"])["loop_closure"]["window"] == 3
    with pytest.raises(ConfigError):
        resolve_config(["loop_closure.window=-1"])


def test_inverted_detector_refused():
    with pytest.raises(ConfigError, match="inverted"):
        resolve_config(["fabmap.p_obs_given_exists=0.001"])
    with pytest.raises(ConfigError, match="inverted"):
        resolve_config(["fabmap.p_obs_given_absent=0.39"])  # equal: no evidence at all
    cfg = resolve_config(["fabmap.p_obs_given_exists=0.5", "fabmap.p_obs_given_absent=0.1"])
    assert (cfg["fabmap"]["p_obs_given_exists"], cfg["fabmap"]["p_obs_given_absent"]) == (0.5, 0.1)


@pytest.mark.parametrize("text, match", [
    ("fabmap=1", "is a section, not a value"),
    ("fabmap.variant.x=1", "is a value, not a section"),
    ("loop_closure.windw=3", "unknown configuration key 'loop_closure.windw'"),
    ("nosuch.key=3", "unknown configuration key"),
    ("fabmap.variant=fabmap3", "must be one of fabmap1, fabmap2, lut, fbo"),
    ("loop_closure.threshold=nan", "must be a number > 0 and <= 1"),
    ("loop_closure.threshold=0", "must be a number > 0"),
    ("fabmap.smoothing=1.5", r"must be a number >= 0 and <= 1"),
    ("evaluation.recall_at=1,0", "each >= 1"),
    ("evaluation.match_tolerance_frames=-3", ">= 0"),
    ("sequence.length=2.5", "must be an integer"),
    ("random_state=-1", "random_state must be an integer >= 0"),
    ("no_equals_sign", "section.key=value"),
])
def test_bad_overrides_give_one_line_errors(text, match):
    with pytest.raises(ConfigError, match=match) as info:
        resolve_config([text])
    assert "\n" not in str(info.value)


def test_nullable_and_list_values():
    cfg = resolve_config(["descriptor.weight=none", "descriptor.name=none", "evaluation.recall_at=1,5,20",
                          "sequence.contrast_window=null", "evaluation.match_tolerance_frames=2"])
    assert cfg["descriptor"]["weight"] is None and cfg["descriptor"]["name"] is None
    assert cfg["evaluation"]["recall_at"] == [1, 5, 20]
    assert cfg["evaluation"]["match_tolerance_frames"] == 2
    assert resolve_config(["evaluation.recall_at=[2, 3]"])["evaluation"]["recall_at"] == [2, 3]
    with pytest.raises(ConfigError):
        resolve_config(["loop_closure.window=none"])  # not nullable


def test_library_dicts_are_validated_too():
    with pytest.raises(ConfigError, match="motion_model must be a boolean"):
        validate_config({"loop_closure": {"motion_model": "off-ish"}})
    cfg = validate_config({"loop_closure": {"motion_model": "off"}})
    assert cfg["loop_closure"]["motion_model"] is False
    with pytest.raises(ConfigError, match="window must be an integer"):
        validate_config({"loop_closure": {"window": 3.7}})
    with pytest.raises(ConfigError, match="must be a boolean"):
        validate_config({"loop_closure": {"motion_model": 2}})


def test_defaults_are_valid_and_described():
    assert validate_config(DEFAULT_CONFIG) == DEFAULT_CONFIG
    rows = describe_config()
    assert {r["key"] for r in rows} == {k for k, _ in _options()}
    assert all(r["help"] and r["accepts"] for r in rows)


# ------------------------------------------------------------------------------- fuzzing
KEYS = [k for k, _ in _options()]
_text = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12)
_values = st.one_of(
    _text,
    st.sampled_from(sorted(BOOLEAN_WORDS) + ["none", "null", "nan", "inf", "-inf", "1e308", "[1,2]", "[]",
                                            "{}", "3.7", "-0", "1,2,3", "fabmap2", "sad", " 1 "]),
    st.integers(-10**20, 10**20).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)
_keys = st.one_of(st.sampled_from(KEYS), _text, st.sampled_from(KEYS).map(lambda k: k + ".x"),
                  st.sampled_from([k.split(".")[0] for k in KEYS]))


@settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(_keys, _values), min_size=1, max_size=3))
def test_fuzz_set_parser(pairs):
    overrides = [f"{k}={v}" for k, v in pairs]
    try:
        cfg = resolve_config(overrides)
    except ConfigError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    # a valid result: every value of its declared type and range
    for key, opt in _options():
        node = cfg
        for part in key.split("."):
            node = node[part]
        if node is None:
            assert opt.nullable
        elif opt.kind == "bool":
            assert isinstance(node, bool)
        elif opt.kind == "int":
            assert isinstance(node, int) and not isinstance(node, bool)
        elif opt.kind == "float":
            assert isinstance(node, float) and math.isfinite(node)
        elif opt.kind == "int_list":
            assert node and all(isinstance(v, int) for v in node)
        if opt.kind in ("int", "float") and node is not None and opt.low is not None:
            assert node >= opt.low
    assert cfg["fabmap"]["p_obs_given_exists"] > cfg["fabmap"]["p_obs_given_absent"]


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=40))
def test_fuzz_raw_override_text(text):
    try:
        resolve_config([text])
    except ConfigError as exc:
        assert "\n" not in str(exc)


def test_image_max_side_default_matches_the_reader():
    from fabplace.images import DEFAULT_MAX_SIDE

    assert DEFAULT_CONFIG["image"]["max_side"] == DEFAULT_MAX_SIDE
    assert resolve_config(["image.max_side=0"])["image"]["max_side"] == 0
    with pytest.raises(ConfigError, match="image.max_side must be an integer >= 0"):
        resolve_config(["image.max_side=-5"])


def test_evaluate_dataset_checks_a_library_config_before_work(tmp_path, monkeypatch):
    from importlib import resources
    from pathlib import Path

    from fabplace.datasets import load_dataset
    from fabplace.encoder import ObservationEncoder
    from fabplace.evaluation.run import evaluate_dataset
    from fabplace.training import load_models

    def boom(*a, **k):
        raise AssertionError("encoding started with an invalid configuration")

    monkeypatch.setattr(ObservationEncoder, "encode_batch", boom)
    demo = load_dataset(Path(str(resources.files("fabplace") / "data" / "demo")))
    bad = {**DEFAULT_CONFIG, "loop_closure": {**DEFAULT_CONFIG["loop_closure"], "motion_model": "maybe"}}
    with pytest.raises(ConfigError, match="loop_closure.motion_model must be a boolean"):
        evaluate_dataset(demo, load_models(), bad, tmp_path / "o")
