"""``fabplace encode`` and :func:`fabplace.batch_encoding.encode_collection`: serial, on Dask, resumable.

The reference is what ``fabplace run`` encodes: :func:`fabplace.evaluation.protocol.encode_frames`
with the shipped models, image by image.
"""
import json
import logging
import shutil
import sys

import numpy as np
import pytest

from fabplace.batch import load_observation_matrix
from fabplace.batch_encoding import cache_key, encode_collection, encoder_fingerprint
from fabplace.cli import main
from fabplace.exceptions import ImageError
from fabplace.training import load_models
from helpers import SHARED_DATA

N_IMAGES = 20


@pytest.fixture(scope="module")
def models():
    return load_models()


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory):
    src = SHARED_DATA / "lip6-outdoor" / "images"
    if not src.is_dir():
        pytest.skip(f"shared dataset not found at {src}")
    out = tmp_path_factory.mktemp("lip6")
    for p in sorted(src.iterdir())[:N_IMAGES]:
        shutil.copy2(p, out / p.name)
    return out


@pytest.fixture(scope="module")
def reference(models, image_dir):
    """The rows ``fabplace run`` computes for these images (its own encoding loop)."""
    from fabplace.evaluation.protocol import encode_frames

    images = sorted(image_dir.iterdir())
    rows = [bits for bits, _, _ in encode_frames(models.encoder, images, features=False)]
    return np.vstack(rows).astype(np.uint8)


def encode_cli(*args):
    return main(["encode", *map(str, args), "-q"])


def test_serial_cli_encode_equals_what_run_encodes(tmp_path, image_dir, reference, capsys):
    out = tmp_path / "obs.npz"
    assert encode_cli(image_dir, "--out", out, "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_images"] == N_IMAGES and report["n_encoded"] == N_IMAGES and report["n_cached"] == 0
    np.testing.assert_array_equal(load_observation_matrix(out), reference)
    assert len(list((tmp_path / "obs.cache").glob("*.npy"))) == N_IMAGES
    # a second run reads every row from the cache and writes the same matrix
    assert encode_cli(image_dir, "--out", tmp_path / "again.npz", "--cache", tmp_path / "obs.cache", "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_encoded"] == 0 and report["n_cached"] == N_IMAGES
    np.testing.assert_array_equal(load_observation_matrix(tmp_path / "again.npz"), reference)


def test_dask_encode_equals_serial(tmp_path, image_dir, reference, dask_workers, capsys):
    out = tmp_path / "obs.npz"
    assert encode_cli(image_dir, "--out", out, "--scheduler", dask_workers.scheduler.address, "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_encoded"] == N_IMAGES
    np.testing.assert_array_equal(load_observation_matrix(out), reference)
    # the library on the same client, no cache: the same rows
    images = sorted(image_dir.iterdir())
    got = encode_collection(load_models().encoder, images, client=dask_workers)
    np.testing.assert_array_equal(got.observations, reference)
    assert got.n_encoded == N_IMAGES and got.n_cached == 0


def test_local_cluster_workers_flag(tmp_path, image_dir, reference):
    """--workers 2 starts (and stops) its own local cluster; a handful of images keeps it short."""
    pytest.importorskip("distributed")
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(image_dir.iterdir())[:4]:
        shutil.copy2(p, few / p.name)
    assert encode_cli(few, "--out", tmp_path / "obs.npz", "--workers", "2") == 0
    np.testing.assert_array_equal(load_observation_matrix(tmp_path / "obs.npz"), reference[:4])


def test_a_killed_run_resumes_with_only_the_missing_images(tmp_path, image_dir, reference, models,
                                                             monkeypatch, caplog):
    images = sorted(image_dir.iterdir())
    cache = tmp_path / "cache"
    encoder = models.encoder
    real = type(encoder).encode_image
    seen = []

    def dies_after_seven(self, image):
        if len(seen) == 7:
            raise KeyboardInterrupt  # the run is killed while encoding image 8
        seen.append(image)
        return real(self, image)

    monkeypatch.setattr(type(encoder), "encode_image", dies_after_seven)
    with pytest.raises(KeyboardInterrupt):
        encode_collection(encoder, images, cache_dir=cache)
    monkeypatch.undo()
    assert len(list(cache.glob("*.npy"))) == 7
    assert not list(cache.glob("*.tmp*"))  # atomic writes: no half-written entry is left
    calls = []
    monkeypatch.setattr(type(encoder), "encode_image",
                        lambda self, image: calls.append(image) or real(self, image))
    with caplog.at_level(logging.INFO, logger="fabplace.batch_encoding"):
        got = encode_collection(encoder, images, cache_dir=cache)
    assert got.n_cached == 7 and got.n_encoded == N_IMAGES - 7
    assert sorted(calls) == images[7:]
    assert f"{N_IMAGES} images: 7 from the cache, {N_IMAGES - 7} to encode" in caplog.text
    np.testing.assert_array_equal(got.observations, reference)


def test_partial_cache_on_dask_encodes_only_the_missing(tmp_path, image_dir, reference, dask_workers, capsys):
    out = tmp_path / "obs.npz"
    assert encode_cli(image_dir, "--out", out) == 0
    entries = sorted((tmp_path / "obs.cache").glob("*.npy"))
    for p in entries[::3]:
        p.unlink()
    capsys.readouterr()
    assert encode_cli(image_dir, "--out", out, "--scheduler", dask_workers.scheduler.address, "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_encoded"] == len(entries[::3]) and report["n_cached"] == N_IMAGES - len(entries[::3])
    np.testing.assert_array_equal(load_observation_matrix(out), reference)


def test_cache_keys_follow_the_file_and_the_models(tmp_path, image_dir, models, reference, caplog):
    img = tmp_path / "a.png"
    shutil.copy2(sorted(image_dir.iterdir())[0], img)
    fp = encoder_fingerprint(models.encoder)
    k0 = cache_key(img, fp)
    assert cache_key(img, fp) == k0 and len(k0) == 40
    assert cache_key(img, fp[::-1]) != k0  # other models
    st = img.stat()
    import os

    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert cache_key(img, fp) != k0  # the file changed
    other = load_models()
    other.encoder.max_side = 320
    assert encoder_fingerprint(other.encoder) != fp
    # a damaged entry is ignored (with a warning) and rewritten
    cache = tmp_path / "cache"
    encode_collection(models.encoder, [img], cache_dir=cache)
    entry = cache / f"{cache_key(img, fp)}.npy"
    entry.write_bytes(b"not an npy file")
    with caplog.at_level(logging.WARNING):
        got = encode_collection(models.encoder, [img], cache_dir=cache)
    assert got.n_encoded == 1 and "damaged cache entry" in caplog.text
    np.testing.assert_array_equal(got.observations[0], reference[0])
    assert encode_collection(models.encoder, [img], cache_dir=cache).n_cached == 1


def test_bad_images(tmp_path, image_dir, models, reference, capsys):
    folder = tmp_path / "imgs"
    folder.mkdir()
    good = sorted(image_dir.iterdir())[:2]
    for p in good:
        shutil.copy2(p, folder / p.name)
    (folder / good[0].name.replace(".png", "_broken.png")).write_bytes(b"\x89PNG garbage")
    images = sorted(folder.iterdir())
    with pytest.raises(ImageError, match="_broken.png"):
        encode_collection(models.encoder, images, cache_dir=tmp_path / "c1")
    got = encode_collection(models.encoder, images, cache_dir=tmp_path / "c2", on_bad_image="skip")
    assert list(got.skipped) == [1] and "_broken.png" in got.skipped[1]
    assert got.n_encoded == 2 and not got.observations[1].any()
    np.testing.assert_array_equal(got.observations[[0, 2]], reference[:2])
    assert len(list((tmp_path / "c2").glob("*.npy"))) == 2  # a skipped image is never cached
    assert encode_cli(folder, "--out", tmp_path / "o.npz") == 2  # one line, exit 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "_broken.png" in err
    with pytest.raises(ValueError, match="on_bad_image"):
        encode_collection(models.encoder, images, on_bad_image="ignore")


def test_bad_image_on_dask_is_one_line_and_skip_works(tmp_path, image_dir, reference, dask_workers, capfd):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in sorted(image_dir.iterdir())[:2]:
        shutil.copy2(p, folder / p.name)
    (folder / "zz_broken.png").write_bytes(b"\x89PNG garbage")
    capfd.readouterr()
    address = dask_workers.scheduler.address
    assert encode_cli(folder, "--out", tmp_path / "o.npz", "--scheduler", address) == 2
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "zz_broken.png" in err and err.startswith("fabplace encode: error:")
    assert encode_cli(folder, "--out", tmp_path / "o.npz", "--scheduler", address, "--on-bad-image", "skip") == 0
    X = load_observation_matrix(tmp_path / "o.npz")
    np.testing.assert_array_equal(X[:2], reference[:2])
    assert not X[2].any()


def test_cli_refusals(tmp_path, image_dir, monkeypatch):
    with pytest.raises(SystemExit, match="ending in .npz"):
        encode_cli(image_dir, "--out", tmp_path / "obs.npy")
    with pytest.raises(SystemExit):  # argparse: --workers and --scheduler exclude each other
        encode_cli(image_dir, "--out", tmp_path / "o.npz", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1")
    monkeypatch.setitem(sys.modules, "distributed", None)  # the extra is missing
    with pytest.raises(SystemExit) as exc:
        encode_cli(image_dir, "--out", tmp_path / "o.npz", "--workers", "2")
    assert str(exc.value) == "fabplace encode: --workers needs the [dask] extra: pip install 'fabplace[dask]'"
    with pytest.raises(SystemExit) as exc:
        encode_cli(image_dir, "--out", tmp_path / "o.npz", "--scheduler", "tcp://127.0.0.1:1")
    assert "--scheduler needs the [dask] extra" in str(exc.value)
    # without Dask options the command works without the extra
    few = tmp_path / "few"
    few.mkdir()
    shutil.copy2(sorted(image_dir.iterdir())[0], few / "a.png")
    assert encode_cli(few, "--out", tmp_path / "o.npz") == 0


def test_library_helpers_validate(models):
    from fabplace.cluster import MissingExtraError, dask_client

    with pytest.raises(ValueError, match="not both"):
        with dask_client(workers=1, scheduler="tcp://127.0.0.1:1"):
            pass
    with pytest.raises(ValueError, match="workers must be an integer"):
        with dask_client(workers=0):
            pass
    with dask_client() as none:
        assert none is None
    assert issubclass(MissingExtraError, ImportError)
