"""What a run's checkpoint (and a service map's journal) is keyed by: run_fingerprint."""
from __future__ import annotations

import pytest

from fabplace.batch_encoding import encoder_fingerprint
from fabplace.config import resolve_config
from fabplace.evaluation.protocol import (
    FINGERPRINT_SCHEME,
    build_detector,
    build_fabmap,
    load_run_checkpoint,
    run_fingerprint,
    save_run_checkpoint,
)
from fabplace.exceptions import FormatError
from fabplace.training import load_models


def _shifted_binariser(models):
    """The same models with one binariser edge moved: other bits for some images."""
    group = next(g for g in models.encoder.groups if g.binarizer.edges_)
    group.binarizer.edges_[0] = group.binarizer.edges_[0] + 1e-3
    return models


def test_binariser_state_is_part_of_the_models_digest():
    cfg = resolve_config([])
    images = ["a.png", "b.png"]
    same = run_fingerprint(images, load_models(), cfg)
    assert run_fingerprint(images, load_models(), cfg) == same
    other = run_fingerprint(images, _shifted_binariser(load_models()), cfg)
    assert other["models"] != same["models"]
    assert other["images"] == same["images"] and other["config"] == same["config"]
    assert same["scheme"] == FINGERPRINT_SCHEME


def test_batch_encoding_and_runs_share_the_encoder_fingerprint():
    a, b = load_models(), _shifted_binariser(load_models())
    assert encoder_fingerprint(a.encoder) == a.encoder.fingerprint()
    assert a.encoder.fingerprint() != b.encoder.fingerprint()
    assert len(a.encoder.fingerprint()) == 64


def test_checkpoint_of_an_older_scheme_is_refused_in_one_line(tmp_path):
    cfg = resolve_config(["loop_closure.geometric_verification=false"])
    models = load_models()
    fp = run_fingerprint(["a.png"], models, cfg)
    fabmap = build_fabmap(models.tree, cfg, models.training_observations)
    detector = build_detector(fabmap, cfg)
    path = tmp_path / "run.ckpt.npz"
    old = {k: v for k, v in fp.items() if k != "scheme"}  # what scheme 1 wrote
    save_run_checkpoint(path, detector, [], old)
    with pytest.raises(FormatError, match="another fabplace version") as err:
        load_run_checkpoint(path, build_fabmap(models.tree, cfg, models.training_observations), fp)
    assert "\n" not in str(err.value)
    save_run_checkpoint(path, detector, [], fp)
    restored, results = load_run_checkpoint(path, build_fabmap(models.tree, cfg, models.training_observations), fp)
    assert results == [] and isinstance(restored, type(detector))
