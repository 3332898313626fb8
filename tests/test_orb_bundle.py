"""The shipped ORB bundle (`--models-name orb`): it loads, is an ORB words-only encoder, and on a
lip6-outdoor subset (map frames and their first revisits) it beats the thumbnail baseline of
the same run, with the verification setting vocab/README.md gives for it."""
from __future__ import annotations

import numpy as np
import pytest

from fabplace.config import resolve_config
from fabplace.datasets import load_dataset, subset_sequence
from fabplace.evaluation.run import evaluate_dataset
from fabplace.training import load_models, shipped_model_dir
from helpers import SHARED_DATA

pytestmark = pytest.mark.skipif(not (shipped_model_dir() / "orb.encoder.npz").is_file(),
                                reason="vocab/orb.* not built (python scripts/train_default_vocab.py --orb)")


def test_orb_bundle_loads_as_orb_words():
    models = load_models(None, "orb")
    enc = models.encoder
    assert enc.uses_words and not enc.groups and enc.extractor.name == "orb"
    assert enc.n_bits == enc.n_words == models.tree.n_words_ == models.training_observations.shape[1]
    assert enc.vocabulary.metric_ == "hamming"
    # the settings the README states: detection on a 2x upsample of lip6's 240x192 frames
    assert enc.extractor.upsample_factor((192, 240)) == 2


def test_orb_bundle_beats_the_thumbnail_baseline_on_lip6(tmp_path):
    root = SHARED_DATA / "lip6-outdoor"
    if not root.is_dir():
        pytest.skip(f"shared dataset not found at {root}")
    # frames 0-119 of the map and 460-579, the start of the first revisit (their true matches)
    ds = subset_sequence(load_dataset(root), [*range(0, 120), *range(460, 580)])
    assert ds.n_pairs > 0
    cfg = resolve_config(["loop_closure.min_inliers=40"])
    metrics = evaluate_dataset(ds, load_models(None, "orb"), cfg, tmp_path / "out", plots=False,
                               baseline="thumbnail")
    base = metrics["baseline"]
    assert base["n_queries"] == metrics["n_queries"]
    assert metrics["accuracy"] > base["accuracy"]
    # at the stated verification setting, every accepted loop closure on the subset is right
    assert metrics["n_accepted"] > 0 and metrics["n_true_accepted"] == metrics["n_accepted"]
    assert np.isfinite(metrics["average_precision"]) and metrics["recall_at_100_precision"] > 0
