import pytest

from fabplace.config import ConfigError, DEFAULT_CONFIG, merge_config, parse_override, resolve_config


def test_override_parses_json_values():
    cfg = resolve_config(["loop_closure.threshold=0.9", "fabmap.new_place=sampled",
                          "evaluation.match_tolerance_frames=none", "loop_closure.geometric_verification=false"])
    assert cfg["loop_closure"]["threshold"] == 0.9
    assert cfg["fabmap"]["new_place"] == "sampled"
    assert cfg["evaluation"]["match_tolerance_frames"] is None
    assert cfg["loop_closure"]["geometric_verification"] is False


def test_defaults_not_mutated():
    before = DEFAULT_CONFIG["loop_closure"]["window"]
    cfg = resolve_config(["loop_closure.window=3"])
    assert cfg["loop_closure"]["window"] == 3
    assert DEFAULT_CONFIG["loop_closure"]["window"] == before


def test_unknown_key_refused():
    with pytest.raises(ConfigError, match="unknown configuration key.*did you mean loop_closure.window"):
        resolve_config(["loop_closure.windw=3"])
    with pytest.raises(ValueError, match="section.key=value"):
        parse_override("loop_closure.window")
    with pytest.raises(ConfigError, match="is a section, not a value"):
        merge_config(DEFAULT_CONFIG, {"fabmap": 3})


def test_package_exports_resolve():
    import fabplace

    for name in fabplace.__all__:
        assert getattr(fabplace, name) is not None
    with pytest.raises(AttributeError):
        fabplace.does_not_exist
