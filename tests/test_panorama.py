"""360-degree panoramas: detected from the map's frames, thumbnails compared at their best
circular column shift (a change of heading rolls a panorama's columns)."""
import json
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.cli import main
from fabplace.config import resolve_config
from fabplace.evaluation.protocol import rescore_traverse
from fabplace.fusion import similarity_matrix
from fabplace.images import looks_panoramic, wrap_ratio

DEMO = sorted(Path(str(resources.files("fabplace") / "data" / "demo" / "images")).iterdir())


def _periodic_texture(h, w, seed):
    """Smooth noise that wraps around its columns (blurred with circular borders)."""
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (h, w))
    img = cv2.GaussianBlur(np.hstack([img, img, img]), (0, 0), 3.0)[:, w:2 * w]
    return np.clip(img, 0, 255).astype(np.uint8)


def _reference_sad_circular(Q, P, width):
    out = np.empty((len(Q), len(P)))
    for i, q in enumerate(Q):
        rows = q.reshape(-1, width)
        for j, p in enumerate(P):
            best = min(np.abs(np.roll(rows, -s, axis=1).ravel() - p).sum() for s in range(width))
            out[i, j] = -best / (0.5 * (np.abs(q).sum() + np.abs(p).sum()))
    return out


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), width=st.integers(1, 9), n_rows=st.integers(1, 4),
       n_q=st.integers(1, 10))
def test_circular_sad_equals_the_minimum_over_rolls(seed, width, n_rows, n_q):
    rng = np.random.default_rng(seed)
    P = rng.integers(-5, 6, (5, n_rows * width)).astype(np.float64)  # integers: exact sums
    Q = rng.integers(-5, 6, (n_q, n_rows * width)).astype(np.float64)
    got = similarity_matrix(Q, P, similarity="sad_circular", width=width)
    want = _reference_sad_circular(Q, P, width)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # never below plain SAD (shift 0 is one of the shifts), and invariant to rolling a query
    assert np.all(got >= similarity_matrix(Q, P, similarity="sad") - 1e-12)
    rolled = np.roll(Q.reshape(n_q, n_rows, width), int(rng.integers(0, width)), axis=2).reshape(n_q, -1)
    np.testing.assert_allclose(similarity_matrix(rolled, P, similarity="sad_circular", width=width), got,
                               rtol=1e-12, atol=1e-12)


def test_circular_sad_over_several_blocks_of_places():
    """More places than one block of running sums (256): every block is scored."""
    rng = np.random.default_rng(7)
    P = rng.integers(-3, 4, (600, 3 * 5)).astype(np.float64)
    Q = np.roll(P[[5, 300, 599]].reshape(3, 3, 5), 2, axis=2).reshape(3, -1)
    got = similarity_matrix(Q, P, similarity="sad_circular", width=5)
    np.testing.assert_allclose(got, _reference_sad_circular(Q, P, 5), rtol=1e-12, atol=1e-12)
    assert np.all(got[[0, 1, 2], [5, 300, 599]] == 0.0)  # a turned copy is at distance 0


@pytest.mark.parametrize("width", [None, 0, 5, True, 2.5])
def test_circular_sad_needs_a_width_that_divides_the_length(width):
    with pytest.raises(ValueError, match="width") as err:
        similarity_matrix(np.zeros((2, 8)), np.ones((3, 8)), similarity="sad_circular", width=width)
    assert "\n" not in str(err.value)


def test_wrap_ratio_tells_a_panorama_from_a_frame():
    pano = _periodic_texture(64, 256, 0)
    assert wrap_ratio(pano) < 1.5
    frame = pano[:, 40:200]  # the same texture cut: its borders are unrelated
    assert wrap_ratio(frame) > 3.0
    assert wrap_ratio(np.full((10, 30), 7, np.uint8)) == float("inf")  # nothing to compare


def test_looks_panoramic_needs_wide_frames_that_wrap(tmp_path):
    panos = [_periodic_texture(64, 256, s) for s in range(5)]
    assert looks_panoramic(panos)[0]
    assert not looks_panoramic([p[:, 40:200] for p in panos])[0]  # do not wrap
    assert not looks_panoramic([_periodic_texture(128, 160, s) for s in range(5)])[0]  # not wide
    paths = []
    for k, p in enumerate(panos):
        paths.append(tmp_path / f"{k}.png")
        cv2.imwrite(str(paths[-1]), p)
    (tmp_path / "bad.png").write_bytes(b"not an image")
    ok, ratio = looks_panoramic(paths + [tmp_path / "bad.png"])  # an unreadable frame is skipped
    assert ok and ratio < 1.5
    assert looks_panoramic([]) == (False, pytest.approx(float("nan"), nan_ok=True))
    # real frames of the shared kind are not panoramas
    assert not looks_panoramic(DEMO[:8])[0]


def test_rescore_uses_the_circular_similarity_for_panoramas():
    rng = np.random.default_rng(1)
    width, n = 16, 6
    M = rng.normal(size=(n, 4 * width))
    Q = np.roll(M.reshape(n, 4, width), 5, axis=2).reshape(n, -1)  # the map, turned
    ll = np.zeros((n, 1 + n))
    cfg = resolve_config([])
    plain = rescore_traverse(ll, cfg, map_descriptors=M, query_descriptors=Q)
    circ = rescore_traverse(ll, cfg, map_descriptors=M, query_descriptors=Q, circular_width=width)
    # FAB-MAP is flat here: the fused thumbnail decides; turned, only the circular one finds them
    assert np.all(np.argmax(circ[:, 1:], axis=1) == np.arange(n))
    assert np.mean(np.argmax(plain[:, 1:], axis=1) == np.arange(n)) < 1.0


def _panorama_traverses(root):
    """Mirrored demo frames as 360-degree panoramas ([frame | its mirror] wraps around);
    the queries are the same panoramas turned by a random heading."""
    rng = np.random.default_rng(0)
    (root / "reference").mkdir(parents=True)
    (root / "query").mkdir()
    for k, src in enumerate(DEMO[:12:2]):
        img = cv2.imread(str(src))
        pano = np.hstack([img, img[:, ::-1]])
        cv2.imwrite(str(root / "reference" / f"{k:03d}.png"), pano)
        cv2.imwrite(str(root / "query" / f"{k:03d}.png"), np.roll(pano, int(rng.integers(50, 400)), axis=1))
    (root / "matches.csv").write_text("query,reference\n" + "".join(f"{k:03d}.png,{k:03d}.png\n" for k in range(6)))
    (root / "dataset.json").write_text(json.dumps({
        "name": "panoramas", "kind": "traverses", "layout_version": 1, "description": "", "source": "",
        "license": "", "ground_truth": "", "positions": False}))
    return root


def test_evaluate_detects_panoramas_and_says_so(tmp_path):
    root = _panorama_traverses(tmp_path / "d")
    for setting, circular in (("auto", True), ("no", False), ("yes", True)):
        out = tmp_path / setting
        assert main(["evaluate", str(root), "--out", str(out), "--no-plots", "-q",
                     "--set", f"descriptor.panorama={setting}"]) == 0
        m = json.loads((out / "metrics.json").read_text())
        p = m["panorama"]
        assert p["setting"] == setting and p["circular"] is circular and p["width"] == 64
        assert p["detected"] is (True if setting == "auto" else None)
        if setting == "auto":
            assert p["median_wrap_ratio"] < 1.0
    # ordinary frames: auto looks and finds no panorama
    out = tmp_path / "frames"
    flat = tmp_path / "flat"
    (flat / "reference").mkdir(parents=True)
    (flat / "query").mkdir()
    for k, src in enumerate(DEMO[:6]):
        img = cv2.imread(str(src))
        cv2.imwrite(str(flat / "reference" / f"{k:03d}.png"), img)
        cv2.imwrite(str(flat / "query" / f"{k:03d}.png"), img)
    (flat / "matches.csv").write_text((root / "matches.csv").read_text())
    (flat / "dataset.json").write_text((root / "dataset.json").read_text())
    assert main(["evaluate", str(flat), "--out", str(out), "--no-plots", "-q"]) == 0
    p = json.loads((out / "metrics.json").read_text())["panorama"]
    assert p["detected"] is False and p["circular"] is False


def test_panorama_report_only_applies_to_image_shaped_descriptors():
    from fabplace.descriptors import make_descriptor
    from fabplace.evaluation.runners import panorama_report

    panos = [_periodic_texture(64, 256, s) for s in range(4)]
    thumb = make_descriptor("thumbnail")
    assert panorama_report("auto", thumb, panos) == {
        "setting": "auto", "detected": True, "median_wrap_ratio": pytest.approx(looks_panoramic(panos)[1]),
        "circular": True, "width": 64}
    assert panorama_report("no", thumb, panos)["circular"] is False
    # a descriptor that is not an image (gist) or none at all: nothing to roll, whatever the setting
    for desc in (make_descriptor("gist"), None):
        for setting in ("auto", "yes"):
            r = panorama_report(setting, desc, panos)
            assert r["circular"] is False and r["width"] is None and r["detected"] is None
