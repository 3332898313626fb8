"""Monochrome cameras: the default models must encode grey frames, alone or mixed with colour.

The contract (fabplace.encoder module notes): a colour descriptor sees a grey frame as the
neutral image R = G = B = grey, so a grey frame stored with one channel is encoded exactly
as the same pixels stored with three equal channels.
"""
import csv
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabplace import encoder as encoder_module
from fabplace import images
from fabplace.cli import main
from fabplace.descriptors import ColourHistogram
from fabplace.exceptions import ImageError
from fabplace.images import read_image
from fabplace.training import load_models

DEMO = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo" / "images"


@pytest.fixture(scope="module")
def models():
    return load_models()


def _grey(path) -> np.ndarray:
    return cv2.cvtColor(read_image(path), cv2.COLOR_RGB2GRAY)


def test_default_bundle_needs_colour_and_encodes_a_grey_frame(models):
    # the default bundle has a colour group, so this is the case that used to fail
    assert "colour" in models.encoder.preset
    grey = _grey(sorted(DEMO.iterdir())[0])
    obs = models.encoder.encode(grey)
    assert obs.bits.shape == (models.encoder.n_bits,)
    assert obs.words.size > 50  # the visual words are unaffected by the lack of colour
    # exactly the encoding of the neutral three-channel image
    neutral = np.repeat(grey[:, :, None], 3, axis=2)
    np.testing.assert_array_equal(obs.bits, models.encoder.encode(neutral).bits)


def test_grey_colour_bits_are_those_of_the_neutral_histogram(models):
    grey = _grey(sorted(DEMO.iterdir())[5])
    enc = models.encoder
    sl = enc.group_slices()["colour"]
    group = next(g for g in enc.groups if g.name == "colour")
    hist = group.descriptor.compute(images.as_rgb(grey))
    # the neutral histogram: R = G = B = L histograms, no hue, all saturation in bin 0
    h = hist.reshape(6, -1)
    np.testing.assert_array_equal(h[0], h[1])
    np.testing.assert_array_equal(h[0], h[2])
    assert h[3].sum() == 0.0 and h[4, 0] == 1.0
    expected = group.binarizer.transform(hist[None, :])[0]
    np.testing.assert_array_equal(enc.encode(grey).bits[sl], expected)
    # one bit per kept dimension still fires (quantile one-hot): it is not an all-zero block
    assert enc.encode(grey).bits[sl].sum() == group.binarizer.transform(hist[None, :]).sum() > 0


def test_grey_file_on_disk_is_encoded(models, tmp_path):
    src = sorted(DEMO.iterdir())[3]
    p = tmp_path / "grey.png"
    cv2.imwrite(str(p), _grey(src))
    assert read_image(p).ndim == 2
    obs = models.encoder.encode(p)
    np.testing.assert_array_equal(obs.bits, models.encoder.encode(_grey(src)).bits)


def test_colour_descriptor_alone_still_refuses_grey_but_the_input_helper_converts():
    g = np.zeros((10, 12), np.uint8)
    with pytest.raises(ImageError, match="as_rgb"):
        ColourHistogram().compute(g)
    d = ColourHistogram()
    assert encoder_module.descriptor_input(d, g).shape == (10, 12, 3)
    assert encoder_module.descriptor_input(d, np.zeros((10, 12, 3), np.uint8)).shape == (10, 12, 3)


def test_training_groups_on_grey_images_works(models):
    # fitting the binarizers (fit_groups) sees grey frames through the same rule
    from fabplace.presets import make_groups
    from fabplace.encoder import ObservationEncoder

    imgs = [_grey(p) for p in sorted(DEMO.iterdir())[:6]]
    enc = ObservationEncoder(groups=make_groups(["colour", "edge"])).fit_groups(imgs)
    assert enc.encode(imgs[0]).bits.sum() > 0


def test_folder_mixing_grey_and_colour_runs(tmp_path):
    src = sorted(DEMO.iterdir())[:10]
    folder = tmp_path / "mixed"
    folder.mkdir()
    for i, p in enumerate(src):
        if i % 3 == 1:  # every third frame from a monochrome camera, saved with one channel
            cv2.imwrite(str(folder / p.name), cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY))
        else:
            shutil.copy(p, folder / p.name)
    assert sum(read_image(p).ndim == 2 for p in folder.iterdir()) == 3
    out = tmp_path / "out"
    assert main(["run", str(folder), "--out", str(out), "--window", "2", "--no-geometric", "-q",
                 "--on-bad-image", "error"]) == 0
    rows = list(csv.DictReader((out / "detections.csv").open()))
    assert [r["image"] for r in rows] == [p.name for p in src]
    assert all(r["status"] == "ok" for r in rows)


def test_compact_descriptors_take_grey_frames_as_neutral_rgb():
    """`fabplace compact --descriptor colour` on a grey camera: the same rule as the encoder."""
    import numpy as np

    from fabplace.evaluation.compact_eval import compute_descriptors

    grey = np.random.default_rng(0).integers(0, 256, (48, 64), dtype=np.uint8)
    rows = compute_descriptors([grey, np.dstack([grey] * 3)], "colour")
    assert rows.shape == (2, 24)
    np.testing.assert_array_equal(rows[0], rows[1])
