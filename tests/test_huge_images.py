"""Huge images: the working resolution is bounded (image.max_side), shared datasets untouched."""
import shutil
import struct
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace import images
from fabplace.cli import main
from fabplace.encoder import ObservationEncoder
from fabplace.exceptions import ImageError
from fabplace.images import read_image
from fabplace.training import load_models

# attribute access (not from-imports) so that, on code without the bound, each test fails
# on its own instead of the whole module failing to import
DEFAULT_MAX_SIDE = getattr(images, "DEFAULT_MAX_SIDE", None)


def read_image_info(path, **kw):
    return images.read_image_info(path, **kw)

DEMO = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo" / "images"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _scene(h, w, *, grey=False, seed=0) -> np.ndarray:
    """A smooth synthetic BGR (or grey) photograph: JPEG-friendly, with structure at all sizes."""
    small = np.random.default_rng(seed).integers(0, 256, (max(h // 50, 2), max(w // 50, 2), 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if grey else img


def _write(path: Path, img: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), img)
    return path


def _area(img: np.ndarray, shape) -> np.ndarray:
    return cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def test_large_jpeg_is_decoded_reduced_and_shrunk_to_max_side(tmp_path):
    p = _write(tmp_path / "big.jpg", _scene(2600, 3400))
    assert read_image(p).shape == (1224, 1600, 3)  # 2600 * 1600 / 3400 = 1223.5 -> 1224
    img, info = read_image_info(p)
    assert img.shape == (1224, 1600, 3)
    assert info.original_shape == (2600, 3400) and info.shape == (1224, 1600)
    assert info.downscaled and info.decode_reduction == 2  # 3400 / 2 = 1700 >= 1600
    assert info.scale == pytest.approx(1600 / 3400)
    # DCT-domain reduction + area resize ~ full decode + area resize
    full = read_image(p, max_side=0)
    assert full.shape == (2600, 3400, 3)
    diff = np.abs(img.astype(int) - _area(full, img.shape).astype(int))
    assert diff.mean() < 1.0 and diff.max() <= 12
    np.testing.assert_array_equal(read_image(p), img)  # read_image applies the same default bound


def test_grey_jpeg_stays_grey_when_decoded_reduced(tmp_path):
    p = _write(tmp_path / "grey.jpg", _scene(3300, 6600, grey=True))
    img, info = read_image_info(p)
    assert img.ndim == 2 and img.shape == (800, 1600) and info.decode_reduction == 4


def test_large_png_is_area_resized_exactly(tmp_path):
    bgr = _scene(1800, 2000, seed=3)
    p = _write(tmp_path / "big.png", bgr)
    img, info = read_image_info(p, max_side=1000)
    assert info.decode_reduction == 1 and img.shape == (900, 1000, 3)
    np.testing.assert_array_equal(img, _area(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), (900, 1000)))


def _exif_orientation_app1(orientation: int) -> bytes:
    """A minimal APP1 Exif segment holding only the Orientation tag (0x0112)."""
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def test_exif_rotated_jpeg_is_turned_like_a_full_decode(tmp_path):
    ok, buf = cv2.imencode(".jpg", _scene(2600, 3400, seed=5))
    data = buf.tobytes()
    p = tmp_path / "phone.jpg"
    p.write_bytes(data[:2] + _exif_orientation_app1(6) + data[2:])  # 6 = rotate 90 degrees
    full = read_image(p, max_side=0)
    img, info = read_image_info(p)
    assert full.shape[:2] == (3400, 2600)  # OpenCV honours the orientation
    assert img.shape[:2] == (1600, 1224) and info.original_shape == (3400, 2600)
    diff = np.abs(img.astype(int) - _area(full, img.shape).astype(int))
    assert diff.mean() < 1.0


def test_max_side_zero_or_none_keeps_the_stored_size(tmp_path):
    p = _write(tmp_path / "big.png", _scene(500, 1700))
    for m in (0, None):
        img, info = read_image_info(p, max_side=m)
        assert img.shape[:2] == (500, 1700) and not info.downscaled
    arr = np.zeros((10, 30, 3), np.uint8)
    assert images.limit_side(arr, 30) is arr and images.limit_side(arr, 0) is arr
    assert images.limit_side(arr, 15).shape == (5, 15, 3)
    assert images.limit_side(np.zeros((1, 2000), np.uint8), 100).shape == (1, 100)  # never 0 pixels


@pytest.mark.parametrize("bad", [-1, 1.5, "1600", True])
def test_bad_max_side_is_refused(bad, tmp_path):
    with pytest.raises(ValueError, match="max_side"):
        images.check_max_side(bad)
    with pytest.raises(ValueError, match="max_side"):
        ObservationEncoder(groups=[], max_side=bad)._check()


def test_config_key_with_fallback():
    from fabplace.evaluation.run import image_max_side

    assert image_max_side({}) == DEFAULT_MAX_SIDE
    assert image_max_side({"image": {"max_side": 0}}) == 0
    assert image_max_side({"image": {}}, 777) == 777
    with pytest.raises(ValueError):
        image_max_side({"image": {"max_side": -5}})


# --------------------------------------------------------------- shared datasets unchanged
def test_default_does_not_touch_lip6_sized_images():
    models = load_models()
    frames = sorted(DEMO.iterdir())[:3]  # lip6-outdoor frames, 240 x 192
    assert DEFAULT_MAX_SIDE >= 240
    off = ObservationEncoder(models.encoder.extractor, models.encoder.vocabulary, models.encoder.groups,
                             max_side=0)
    for p in frames:
        img, info = read_image_info(p)
        assert img.shape == (192, 240, 3) and not info.downscaled and info.decode_reduction == 1
        np.testing.assert_array_equal(img, read_image(p, max_side=0))
        a, b = models.encoder.encode(p), off.encode(p)
        np.testing.assert_array_equal(a.bits, b.bits)
        np.testing.assert_array_equal(a.features.keypoints, b.features.keypoints)


@pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data is absent")
def test_no_shared_dataset_image_exceeds_the_default():
    largest = {}
    for ds in sorted(p for p in DATA.iterdir() if (p / "dataset.json").exists()):
        files = sorted(f for f in ds.rglob("*") if f.suffix.lower() in {".png", ".jpg", ".jpeg"})
        sample = files[:: max(1, len(files) // 25)] + files[-1:]
        largest[ds.name] = max(max(read_image_info(f, max_side=0)[1].original_shape) for f in sample)
    assert largest and max(largest.values()) <= DEFAULT_MAX_SIDE, largest


# --------------------------------------------------------------- encoder and CLI
def test_encoder_bounds_in_memory_arrays_too():
    enc = load_models().encoder
    assert enc.max_side == DEFAULT_MAX_SIDE  # bundles saved before the bound get the default
    enc.max_side = 400  # small, to keep the test fast; the default works the same way
    rgb = cv2.cvtColor(_scene(1200, 1600, seed=7), cv2.COLOR_BGR2RGB)
    obs = enc.encode(rgb)
    kp = obs.features.keypoints
    assert kp.size and kp[:, 0].max() < 400 and kp[:, 1].max() < 300
    np.testing.assert_array_equal(obs.bits, enc.encode(_area(rgb, (300, 400))).bits)


def test_run_reports_and_saves_the_working_resolution(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for p in sorted(DEMO.iterdir())[:4]:
        shutil.copy(p, folder / p.name)
    out = tmp_path / "out"
    assert main(["run", str(folder), "--out", str(out), "--window", "1", "--no-geometric", "-q",
                 "--max-side", "200"]) == 0
    assert "4 frames larger than 200 px were shrunk" in capsys.readouterr().out
    assert ObservationEncoder.load(out / "models" / "default.encoder.npz").max_side == 200


def test_cli_refuses_a_negative_max_side(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    shutil.copy(sorted(DEMO.iterdir())[0], folder)
    with pytest.raises(SystemExit) as exc:  # argparse's usage error
        main(["run", str(folder), "--out", str(tmp_path / "o"), "-q", "--max-side", "-3"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--max-side: must be >= 0, got -3" in err and "Traceback" not in err
    assert main(["run", str(folder), "--out", str(tmp_path / "o2"), "-q", "--set", "image.max_side=-3"]) == 2
    err = capsys.readouterr().err
    assert "image.max_side must be an integer >= 0" in err and "Traceback" not in err


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_after_a_jpeg_signature_is_an_image_error_or_an_image(tail):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "x.jpg"
        p.write_bytes(b"\xff\xd8" + tail)
        try:
            img = read_image(p, max_side=4)
        except ImageError as exc:
            assert "x.jpg" in str(exc)
        else:
            assert img.dtype == np.uint8 and max(img.shape[:2]) <= 4
