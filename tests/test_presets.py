"""Observation presets: BoW followed by binarised global-descriptor groups."""
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.cli import main
from fabplace.encoder import ObservationEncoder
from fabplace.presets import OBSERVATION_PRESETS, make_groups, parse_observations
from fabplace.training import extend_models, load_models, save_models, train_models

DEMO = Path(str(resources.files("fabplace") / "data" / "demo"))
IMAGES = sorted((DEMO / "images").iterdir())


def test_every_named_preset_parses():
    for name in OBSERVATION_PRESETS:
        use_words, groups = parse_observations(name)
        assert use_words == ("bow" in name.split("+"))
        assert len(groups) == len(name.split("+")) - use_words


@pytest.mark.parametrize("bad", ["", "bow+bow", "bow+colours", "sift"])
def test_bad_presets(bad):
    with pytest.raises(ValueError):
        parse_observations(bad)


def test_bad_binarization():
    with pytest.raises(ValueError, match="binarization"):
        make_groups(["colour"], binarization="thermometer")


def test_global_only_pipeline_saves_loads_and_encodes_identically(tmp_path):
    models = train_models(IMAGES[:24], observations="colour+edge")
    enc = models.encoder
    assert not enc.uses_words and [g.name for g in enc.groups] == ["colour", "edge"]
    layout = enc.group_slices()
    assert list(layout) == ["colour", "edge"] and layout["edge"].stop == enc.n_bits
    obs = enc.encode(IMAGES[30])
    # quantile one-hot: exactly one bit per kept dimension of each group
    for g in enc.groups:
        part = obs.bits[layout[g.name]]
        assert part.sum() == len(g.binarizer.kept_dims_)
    save_models(models, tmp_path, "glob")
    again = load_models(tmp_path, "glob")
    assert again.encoder.get_config() == enc.get_config()
    for img in IMAGES[24:30]:
        assert np.array_equal(again.encoder.encode(img).bits, enc.encode(img).bits)


def test_extend_shipped_words_with_colour():
    shipped = load_models(name="bow")
    models = extend_models(shipped, IMAGES[:24], observations="bow+colour")
    enc = models.encoder
    assert enc.n_words == shipped.encoder.n_words
    assert enc.n_bits == models.tree.n_words_ == models.training_observations.shape[1]
    a = enc.encode(IMAGES[40])
    b = shipped.encoder.encode(IMAGES[40])
    # the word bits come first and are the shipped encoder's bits
    assert np.array_equal(a.bits[: enc.n_words], b.bits)
    assert a.bits[enc.n_words:].sum() == len(enc.groups[0].binarizer.kept_dims_)
    assert a.features is not None and a.features.n == b.features.n


def test_encoder_without_groups_or_words_is_refused():
    with pytest.raises(ValueError):
        ObservationEncoder().n_bits


def test_cli_evaluate_with_observations(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["evaluate", str(DEMO), "--out", str(out), "--observations", "bow+colour",
               "--train-groups", str(DEMO / "images"), "--train-frames", "0:24",
               "--window", "10", "--no-plots", "-q"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert "bow+colour" in m["models"]


def test_cli_observations_without_training_images_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="--train-groups"):
        main(["evaluate", str(DEMO), "--out", str(tmp_path / "x"), "--observations", "bow+colour", "-q"])
