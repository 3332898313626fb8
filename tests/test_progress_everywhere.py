"""Every subcommand with long work shows a progress bar on stderr, and ``-q`` silences it;
``python -m fabplace`` is the ``fabplace`` command.

:func:`fabplace.progress.progress_bar` draws a tqdm bar on stderr whenever it is enabled
(a terminal or not: a pipe or a CI log gets the bar too), so the checks read stderr through
a pipe. ``encode`` runs as a real subprocess (every byte of stderr, logging and Python
warnings included, is seen); the other commands run in this process with stderr captured.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import SHARED_DATA

from fabplace.batch import load_observation_matrix

LIP6 = SHARED_DATA / "lip6-outdoor" / "images"
N_IMAGES = 6
#: What tqdm draws: "desc:  50%|#####     | 3/6 [00:01<00:01, 2.95it/s]".
BAR = re.compile(r"\d+/\d+ \[")
TIMEOUT = 120  # seconds per subprocess, on a loaded 2-core machine


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    if not LIP6.is_dir():
        pytest.skip(f"shared data absent: {LIP6}")
    out = tmp_path_factory.mktemp("imgs")
    for p in sorted(LIP6.glob("*.png"))[:N_IMAGES]:
        shutil.copy2(p, out / p.name)
    return out


def _module(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fabplace", *map(str, args)], capture_output=True, text=True,
                          timeout=TIMEOUT, cwd=cwd)


# ---------------------------------------------------------------- encode
def test_encode_shows_progress_and_quiet_prints_nothing_on_stderr(images, tmp_path):
    loud = _module("encode", images, "--out", tmp_path / "loud.npz")
    assert loud.returncode == 0, loud.stderr
    assert "encoding" in loud.stderr and BAR.search(loud.stderr), loud.stderr
    assert f"/{N_IMAGES} [" in loud.stderr  # the bar knows how many images are left
    quiet = _module("encode", images, "--out", tmp_path / "quiet.npz", "-q")
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == ""
    np.testing.assert_array_equal(load_observation_matrix(tmp_path / "loud.npz"),
                                  load_observation_matrix(tmp_path / "quiet.npz"))


def test_encode_bar_counts_only_the_images_left_to_encode(images, tmp_path, capsys):
    from fabplace.batch_encoding import encode_collection
    from fabplace.training import load_models

    encoder = load_models().encoder
    paths = sorted(images.iterdir())
    encode_collection(encoder, paths[:2], cache_dir=tmp_path / "c")  # two rows cached
    capsys.readouterr()
    encode_collection(encoder, paths, cache_dir=tmp_path / "c", progress=True)
    err = capsys.readouterr().err
    # the cached rows are read before the bar starts: it runs over the four still to encode
    assert f"/{N_IMAGES - 2} [" in err and f"/{N_IMAGES} [" not in err, err
    encode_collection(encoder, paths, cache_dir=tmp_path / "d", progress=False)
    assert not BAR.search(capsys.readouterr().err)


def test_encode_on_dask_shows_progress(images, tmp_path, capsys):
    pytest.importorskip("distributed", reason="the [dask] extra is not installed")
    from fabplace.batch_encoding import encode_collection
    from fabplace.cluster import dask_client
    from fabplace.training import load_models

    encoder = load_models().encoder
    paths = sorted(images.iterdir())
    serial = encode_collection(encoder, paths).observations
    with dask_client(workers=1) as client:
        client.wait_for_workers(1, timeout=60)
        capsys.readouterr()
        quiet = encode_collection(encoder, paths, client=client, progress=False).observations
        assert "encoding" not in capsys.readouterr().err
        loud = encode_collection(encoder, paths, client=client, progress=True).observations
        err = capsys.readouterr().err
    assert "encoding (Dask)" in err and f"/{N_IMAGES} [" in err, err
    np.testing.assert_array_equal(quiet, serial)
    np.testing.assert_array_equal(loud, serial)


# ---------------------------------------------------------------- the other long commands
def _sequence_dataset(images: Path, root: Path) -> Path:
    from fabplace.datasets import write_dataset

    return write_dataset(root, name="lip6-6", kind="sequence", images=sorted(images.iterdir()),
                         pairs=[(5, 0)])


# command -> argv after the command name (IMAGES, DS and OUT are filled in)
LONG_COMMANDS = {
    "features": ["IMAGES"],
    "vocab": ["IMAGES", "--out", "OUT/v.encoder.npz", "--n-words", "8"],
    "train": ["IMAGES", "--out", "OUT", "--n-words", "8"],
    "tree": ["IMAGES", "--encoder", "ENCODER", "--out", "OUT/t.tree.npz"],
    "compact": ["DS", "--out", "OUT", "--n-clusters", "2"],
    "evaluate": ["DS", "--out", "OUT", "--window", "2", "--no-plots"],
    "run": ["IMAGES", "--out", "OUT", "--window", "2", "--no-geometric"],
}


@pytest.fixture(scope="module")
def encoder_file(images, tmp_path_factory):
    from fabplace.cli import main

    out = tmp_path_factory.mktemp("enc") / "v.encoder.npz"
    assert main(["vocab", str(images), "--out", str(out), "--n-words", "8", "-q"]) == 0
    return out


@pytest.mark.parametrize("command", sorted(LONG_COMMANDS))
def test_long_commands_show_progress_unless_quiet(command, images, encoder_file, tmp_path, capsys):
    from fabplace.cli import main

    ds = _sequence_dataset(images, tmp_path / "ds")

    def argv(out):
        subs = {"IMAGES": str(images), "DS": str(ds), "ENCODER": str(encoder_file), "OUT": str(out)}
        return [command] + [subs.get(a, a.replace("OUT", str(out))) for a in LONG_COMMANDS[command]]

    (tmp_path / "loud").mkdir()
    assert main(argv(tmp_path / "loud")) == 0
    err = capsys.readouterr().err
    assert BAR.search(err), f"{command}: no progress bar on stderr:\n{err}"
    (tmp_path / "quiet").mkdir()
    assert main(argv(tmp_path / "quiet") + ["-q"]) == 0
    err = capsys.readouterr().err
    assert not BAR.search(err), f"{command} -q still draws a bar:\n{err}"


# ---------------------------------------------------------------- python -m fabplace
def _console_script() -> str:
    exe = Path(sys.executable).with_name("fabplace")
    found = str(exe) if exe.is_file() else shutil.which("fabplace")
    if found is None:
        pytest.skip("the fabplace console script is not installed (pip install -e .)")
    return found


@pytest.mark.parametrize("args", [
    ["--version"], ["encode", "--help"],
    ["run", "MISSING", "--out", "OUT"],  # a bad input: the same one line, the same exit code
    ["evaluate", "--no-such-flag"],  # argparse's usage error
])
def test_python_m_fabplace_answers_as_the_fabplace_command(args, tmp_path):
    script = _console_script()
    args = [str(tmp_path / a) if a in ("MISSING", "OUT") else a for a in args]
    a = subprocess.run([script, *args], capture_output=True, text=True, timeout=TIMEOUT)
    b = _module(*args)
    assert (a.returncode, a.stdout, a.stderr) == (b.returncode, b.stdout, b.stderr)
    assert a.stdout or a.stderr  # something was said, so equality means something


def test_python_m_fabplace_does_the_same_work(images, tmp_path):
    """The same matrix and the same report (but for the output paths)."""
    script = _console_script()
    a = subprocess.run([script, "encode", str(images), "--out", str(tmp_path / "a.npz"), "--json", "-q"],
                       capture_output=True, text=True, timeout=TIMEOUT)
    b = _module("encode", images, "--out", tmp_path / "b.npz", "--json", "-q")
    assert a.returncode == b.returncode == 0, (a.stderr, b.stderr)
    ja, jb = json.loads(a.stdout), json.loads(b.stdout)
    for j in (ja, jb):
        j.pop("out"), j.pop("cache")
    assert ja == jb and ja["n_images"] == N_IMAGES
    np.testing.assert_array_equal(load_observation_matrix(tmp_path / "a.npz"),
                                  load_observation_matrix(tmp_path / "b.npz"))
