"""Encoder (image -> observation) and model bundles (encoder + tree + training observations)."""
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from fabplace.chow_liu import ChowLiuTree
from fabplace.encoder import ObservationEncoder
from fabplace.exceptions import FormatError, ImageError, NotFittedError
from fabplace.features import OrbExtractor, SiftExtractor
from fabplace.fabmap import FabMap
from fabplace.training import Models, load_models, save_models, train_models
from fabplace.vocabulary import Vocabulary

DEMO = Path(str(resources.files("fabplace") / "data" / "demo" / "images"))


@pytest.fixture(scope="module")
def shipped():
    return load_models()


def test_shipped_models_are_consistent(shipped):
    assert shipped.encoder.n_bits == shipped.tree.n_words_ == shipped.training_observations.shape[1]
    assert shipped.encoder.extractor.name == "sift"
    assert 1000 <= shipped.encoder.n_words <= 2000
    assert shipped.encoder.preset == "bow+colour+edge"
    # the words-only bundle shares the same vocabulary
    bow = load_models(name="bow")
    assert bow.encoder.preset == "bow"
    assert np.array_equal(bow.encoder.vocabulary.words_, shipped.encoder.vocabulary.words_)
    assert np.array_equal(bow.training_observations, shipped.training_observations[:, : bow.encoder.n_bits])


def test_encode_path_and_array_agree(shipped):
    from fabplace.images import read_image

    path = sorted(DEMO.iterdir())[0]
    a = shipped.encoder.encode(path)
    b = shipped.encoder.encode(read_image(path))
    assert np.array_equal(a.bits, b.bits)
    assert a.bits.dtype == np.uint8 and a.bits.shape == (shipped.encoder.n_bits,)
    assert np.array_equal(np.flatnonzero(a.bits[: shipped.encoder.n_words]), a.words)
    assert a.words.size > 50


def test_blank_image_gives_empty_observation(shipped):
    obs = shipped.encoder.encode(np.full((120, 160, 3), 128, np.uint8))
    assert obs.features.n == 0 and obs.words.size == 0
    assert not obs.bits[: shipped.encoder.n_words].any()
    # the global descriptors still describe a blank image: one bit per kept dimension
    n_dims = sum(len(g.binarizer.kept_dims_) for g in shipped.encoder.groups)
    assert obs.bits[shipped.encoder.n_words:].sum() == n_dims


def test_unreadable_image_is_a_clear_error(shipped, tmp_path):
    bad = tmp_path / "x.png"
    bad.write_text("not an image")
    with pytest.raises(ImageError, match="x.png"):
        shipped.encoder.encode(bad)
    with pytest.raises(ImageError):
        shipped.encoder.encode(np.zeros((0, 10), np.uint8))


def test_extractor_vocabulary_mismatch(shipped):
    enc = ObservationEncoder(OrbExtractor(), shipped.encoder.vocabulary)
    with pytest.raises(ValueError, match="dimensions"):
        enc.encode(np.zeros((50, 50), np.uint8))
    with pytest.raises(NotFittedError):
        ObservationEncoder(SiftExtractor(), Vocabulary(10)).encode(np.zeros((50, 50), np.uint8))


def test_encoder_save_load_encodes_identically(shipped, tmp_path):
    path = shipped.encoder.save(tmp_path / "e.encoder.npz")
    enc = ObservationEncoder.load(path)
    img = sorted(DEMO.iterdir())[5]
    assert np.array_equal(enc.encode(img).bits, shipped.encoder.encode(img).bits)
    assert enc.get_config() == shipped.encoder.get_config()


def test_encoder_load_refuses_other_kinds(tmp_path, shipped):
    path = shipped.tree.save(tmp_path / "t.npz")
    with pytest.raises(FormatError, match="chow_liu_tree"):
        ObservationEncoder.load(path)


def test_train_save_load_round_trip(tmp_path):
    images = sorted(DEMO.iterdir())[:12]
    models = train_models(images, extractor="orb", n_words=64, random_state=0)
    assert models.encoder.vocabulary.metric_ == "hamming"
    assert models.training_observations.shape == (12, 64)
    save_models(models, tmp_path, "m", params={"recipe": "test"})
    again = load_models(tmp_path, "m")
    assert np.array_equal(again.training_observations, models.training_observations)
    # the library versions a training depends on are recorded beside the caller's params
    from importlib import metadata

    from fabplace.io import peek_params

    saved = peek_params(tmp_path / "m.train.npz")
    assert saved["recipe"] == "test"
    assert saved["trained_with"]["numpy"] == np.__version__
    assert saved["trained_with"]["scikit-learn"] == metadata.version("scikit-learn")
    assert np.array_equal(again.tree.parent_, models.tree.parent_)
    img = images[3]
    assert np.array_equal(again.encoder.encode(img).bits, models.encoder.encode(img).bits)
    # same data and seed: same models
    twice = train_models(images, extractor="orb", n_words=64, random_state=0)
    assert np.array_equal(twice.encoder.vocabulary.words_, models.encoder.vocabulary.words_)


def test_mismatched_bundle_is_refused(tmp_path, shipped):
    rng = np.random.default_rng(0)
    small_tree = ChowLiuTree().fit((rng.random((30, 20)) < 0.3).astype(np.uint8))
    save_models(Models(shipped.encoder, small_tree, shipped.training_observations, "x"), tmp_path, "bad")
    with pytest.raises(ValueError, match="disagree"):
        load_models(tmp_path, "bad")


def test_observation_tree_size_mismatch(shipped):
    fm = FabMap(shipped.tree)
    with pytest.raises(ValueError, match=str(shipped.tree.n_words_)):
        fm.compare(np.zeros((1, 1000), np.uint8))
