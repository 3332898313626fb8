"""Every registry holds exactly the names fabplace.choices declares, and the CLI offers them."""
from __future__ import annotations

import argparse

import pytest

from fabplace import choices


def _registries():
    from fabplace import binarize, compact, config, encoder, features, maps, vocabulary
    from fabplace.descriptors import DESCRIPTORS
    from fabplace.descriptors.distances import METRICS
    from fabplace.evaluation.baseline import BASELINES

    return {
        "VARIANTS": tuple(maps.VARIANTS),
        "NEW_PLACE_MODELS": tuple(config.SCHEMA["fabmap"]["new_place"].choices),
        "EXTRACTORS": tuple(features.EXTRACTORS),
        "KEYPOINT_MODES": tuple(features.KEYPOINT_MODES),
        "DESCRIPTORS": tuple(DESCRIPTORS),
        "BINARIZATION_MODES": tuple(binarize.MODES),
        "VOCABULARY_ALGORITHMS": tuple(vocabulary.ALGORITHMS),
        "CLUSTER_METHODS": tuple(compact.METHODS),
        "METRICS": tuple(METRICS),
        "BASELINES": tuple(BASELINES),
        "BAD_IMAGE_POLICIES": tuple(encoder.BAD_IMAGE_POLICIES),
        "CONTRAST_MODES": tuple(config.SCHEMA["sequence"]["contrast"].choices),
    }


@pytest.mark.parametrize("name", choices.__all__)
def test_registry_holds_exactly_the_declared_names(name):
    assert set(_registries()[name]) == set(getattr(choices, name))


def _option_choices(parser: argparse.ArgumentParser) -> dict[tuple[str, str], tuple]:
    out = {}
    for action in parser._actions:  # argparse has no public walk of its actions
        if isinstance(action, argparse._SubParsersAction):
            for cmd, sub in action.choices.items():
                for a in sub._actions:
                    if a.choices is not None and a.option_strings:
                        out[(cmd, a.option_strings[-1])] = tuple(a.choices)
    return out


def test_cli_offers_the_declared_names():
    from fabplace.cli import build_parser

    offered = _option_choices(build_parser())
    expected = {"--variant": choices.VARIANTS, "--new-place": choices.NEW_PLACE_MODELS,
                "--extractor": choices.EXTRACTORS, "--keypoints": choices.KEYPOINT_MODES, "--descriptor": choices.DESCRIPTORS,
                "--binarization": choices.BINARIZATION_MODES, "--algorithm": choices.VOCABULARY_ALGORITHMS,
                "--method": choices.CLUSTER_METHODS, "--metric": choices.METRICS,
                "--baseline": choices.BASELINES, "--on-bad-image": choices.BAD_IMAGE_POLICIES}
    seen = set()
    for (cmd, flag), values in offered.items():
        assert flag in expected, f"{cmd} {flag}: choices not declared in fabplace.choices"
        assert values == tuple(expected[flag]), (cmd, flag)
        seen.add(flag)
    assert seen == set(expected)
