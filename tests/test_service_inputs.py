"""Frames posted to ``fabplace serve`` as precomputed features or as an observation vector.

Issue 13, part 1: besides an image file, a frame may be posted as its keypoints and
descriptors, or as its binary observation (``fabplace.service.inputs``). Checked here:

- over HTTP (the real server in a subprocess, the ``start_server`` fixture of conftest.py):
  the features fabplace extracts from an image give the same answers as the image, field
  for field, verification included; the observation vector gives the same answers as the
  image on a map that does not verify; one map fed all three kinds answers as one fed
  images; malformed bodies get a one-line 4xx and change nothing; a ``kill -9`` and a
  restart replay these frames from the journal (keypoints included: later frames verify
  against them); the C++ client of ``docs/examples/client.cpp``, compiled with g++, gets the
  answers the image path gives;
- in-process: the parser round-trips any features and observation exactly (lists and
  base64), refuses each kind of damage with a one-line error naming the field, the journal
  records round-trip, and a map's models decide which kinds it takes.

The reference answers are those of :class:`~fabplace.service.ServiceMap` fed the image
files in-process (``tests/test_service.py`` shows that the server answers images exactly as
``fabplace run``), computed once per setting and frame.
"""
from __future__ import annotations

import base64
import json
import shutil
import sqlite3
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fabplace.features import Features
from fabplace.service.errors import BadRequest, Conflict
from fabplace.service import inputs as service_inputs
from fabplace.service.inputs import (FEATURES_RECORD, OBSERVATION_RECORD, FrameInputs, pack_record,
                                     parse_json_frame, unpack_record)
from helpers import needs_serve

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "fabplace" / "data" / "demo" / "images"
CLIENT_CPP = ROOT / "docs" / "examples" / "client.cpp"
N_FRAMES = 10
WINDOW = [f"loop_closure.window={3}"]  # small: places join the map early, so 10 frames verify
NO_VERIFY = ["loop_closure.geometric_verification=false"]
SETTINGS = {
    "bow": {"models_name": "bow", "set": WINDOW},
    "bow-noverify": {"models_name": "bow", "set": WINDOW + NO_VERIFY},
    "default": {"set": WINDOW},
    "default-noverify": {"set": WINDOW + NO_VERIFY},
}
# per-request figures that legitimately differ between two posts of one frame
VOLATILE = ("inference_ms", "input", "inserted")
JSON = {"Content-Type": "application/json"}


def _frames() -> list[Path]:
    return sorted(DEMO.glob("*.png"))[:N_FRAMES]


def _stable(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k not in VOLATILE}


def _one_line_error(r, status: int) -> str:
    assert r.status_code == status, (r.status_code, r.text[:300])
    body = r.json()
    assert set(body) == {"error"} and body["error"] and "\n" not in body["error"], body
    return body["error"]


# ------------------------------------------------------------------ shared references
@pytest.fixture(scope="module")
def encoded():
    """``encoded(models_name)``: the :class:`~fabplace.encoder.Observation` of each frame, from
    that bundle's encoder at the service's working resolution (as ``fabplace run`` sets it)."""
    from fabplace.config import resolve_config
    from fabplace.evaluation.run import image_max_side
    from fabplace.training import load_models

    cache: dict[str, list] = {}

    def get(name: str) -> list:
        if name not in cache:
            enc = load_models(None, name).encoder
            enc.max_side = image_max_side(resolve_config([]), enc.max_side)
            cache[name] = [enc.encode(p) for p in _frames()]
        return cache[name]

    return get


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """``reference(key, n)``: the first ``n`` answers of an in-process ServiceMap with
    ``SETTINGS[key]`` fed the image files (computed lazily, kept for the module)."""
    from fabplace.service.registry import ServiceMap, check_settings

    root = tmp_path_factory.mktemp("reference")
    maps: dict[str, ServiceMap] = {}
    answers: dict[str, list] = {}

    def get(key: str, n: int = N_FRAMES) -> list[dict]:
        if key not in maps:
            maps[key] = ServiceMap(key, root / key, check_settings(SETTINGS[key]), snapshot_every=0)
            answers[key] = []
        for p in _frames()[len(answers[key]):n]:
            answers[key].append(maps[key].insert("image/png", p.read_bytes()))
        return answers[key][:n]

    yield get
    for m in maps.values():
        m.close()


def features_body(f: Features, how: str = "lists") -> dict:
    """The JSON features frame of ``f``: nested lists, or base64 of the little-endian bytes."""
    dtype = "uint8" if f.binary else "float32"
    if how == "lists":
        return {"keypoints": f.keypoints.tolist(), "descriptors": f.descriptors.tolist(), "dtype": dtype}
    kp = np.ascontiguousarray(f.keypoints, dtype="<f4").tobytes()
    desc = np.ascontiguousarray(f.descriptors, dtype="<f4" if not f.binary else "u1").tobytes()
    return {"keypoints": base64.b64encode(kp).decode(), "descriptors": base64.b64encode(desc).decode(),
            "dtype": dtype}


def observation_body(bits: np.ndarray) -> dict:
    return {"observation": [int(b) for b in bits]}


# --------------------------------------------------------------------------- over HTTP
@needs_serve
def test_posted_features_answer_as_the_image(start_server, encoded, reference):
    """The features fabplace extracts from each frame, posted as lists or base64, give the
    image's answers field for field, geometric verification (with the posted keypoints)
    included; a features query answers what the insert then does and inserts nothing."""
    s = start_server()
    r = s.request("PUT", "/maps/feat", json=SETTINGS["bow"])
    assert r.status_code == 201, r.text
    inputs = r.json()["inputs"]
    assert inputs["features"] == {"accepted": True, "extractor": "sift", "descriptor_size": 128,
                                  "dtype": "float32", "max_keypoints": service_inputs.MAX_KEYPOINTS}
    assert inputs["observation"]["accepted"] is False and "geometric" in inputs["observation"]["reason"]
    ref = reference("bow")
    got = []
    for i, obs in enumerate(encoded("bow")):
        body = features_body(obs.features, "lists" if i % 2 else "base64")
        if i == 7:
            q = s.request("POST", "/maps/feat/query", json=body)
            assert q.status_code == 200, q.text
            assert q.json()["inserted"] is False and q.json()["input"] == "features"
            assert _stable(q.json()) == _stable(ref[i])
        r = s.request("POST", "/maps/feat/frames", json=body)
        assert r.status_code == 200, r.text
        assert r.json()["input"] == "features" and r.json()["inserted"] is True
        got.append(r.json())
    for i, (a, b) in enumerate(zip(got, ref)):
        assert _stable(a) == _stable(b), i
    assert any(a["verified"] for a in got), "no candidate passed verification: the test proved little"
    assert s.request("GET", "/maps/feat").json()["n_frames"] == N_FRAMES


@needs_serve
def test_observation_vectors_and_mixed_inputs_answer_as_the_images(start_server, encoded, reference):
    """On maps that do not verify: the observation vector gives the image's answer (verified
    null), and one map fed images, features and observations in turn answers as a map fed
    only images."""
    s = start_server()
    assert s.request("PUT", "/maps/obs", json=SETTINGS["default-noverify"]).status_code == 201
    assert s.request("PUT", "/maps/mixed", json=SETTINGS["bow-noverify"]).status_code == 201
    info = s.request("GET", "/maps/obs").json()["inputs"]
    assert info["observation"] == {"accepted": True, "n_bits": len(encoded("default")[0].bits)}
    assert info["features"]["accepted"] is False and "colour, edge" in info["features"]["reason"]
    kinds = ("image", "features", "observation")
    for i, (p, full, bow) in enumerate(zip(_frames(), encoded("default"), encoded("bow"))):
        r = s.request("POST", "/maps/obs/frames", json=observation_body(full.bits))
        assert r.status_code == 200, r.text
        assert r.json()["input"] == "observation" and r.json()["verified"] is None
        assert _stable(r.json()) == _stable(reference("default-noverify", i + 1)[i]), i
        kind = kinds[i % 3]
        if kind == "image":
            r = s.post_image("/maps/mixed/frames", p)
        else:
            r = s.request("POST", "/maps/mixed/frames",
                          json=features_body(bow.features) if kind == "features" else observation_body(bow.bits))
        assert r.status_code == 200, r.text
        assert r.json()["input"] == kind
        assert _stable(r.json()) == _stable(reference("bow-noverify", i + 1)[i]), i
    assert any(a["best_frame"] >= 0 for a in reference("default-noverify")), "no place was ever compared"


@needs_serve
def test_malformed_json_frames_get_a_one_line_4xx_and_change_nothing(start_server, tmp_path, encoded):
    s = start_server(tmp_path / "data", "--max-body-mb", "0.05")  # 52 KB: a whole frame's lists are larger
    for name, key in (("m", "bow"), ("o", "default-noverify"), ("d", "default")):
        assert s.request("PUT", f"/maps/{name}", json=SETTINGS[key]).status_code == 201
    f = encoded("bow")[3].features
    small = Features(f.keypoints[:8], f.descriptors[:8])
    good = features_body(small)
    n_bits = len(encoded("default")[0].bits)
    bits = [int(b) for b in encoded("default")[0].bits]

    def post(name, body, path="frames"):
        content = body if isinstance(body, bytes) else json.dumps(body).encode()
        return s.request("POST", f"/maps/{name}/{path}", content=content, headers=JSON)

    row = good["descriptors"][0]
    text = json.dumps(good)
    cases = [  # (map, body, status, words the reason names)
        ("d", good, 409, ["colour, edge", "bow"]),
        ("m", {"observation": [0] * 1500}, 409, ["geometric_verification=false"]),
        ("o", {"observation": bits[:-1]}, 400, [f"{n_bits} bits"]),
        ("o", {"observation": bits[:-1] + [2]}, 400, ["0 and 1", "2"]),
        ("o", {"observation": bits[:-1] + [True]}, 400, ["0 and 1", "true"]),
        ("o", {"observation": bits[:-1] + [1.0]}, 400, ["0 and 1"]),
        ("o", {"observation": bits[:-1] + ["1"]}, 400, ["0 and 1"]),
        ("o", {"observation": "0101"}, 400, ["observation", "list"]),
        ("m", text.replace(str(row[0]), "NaN", 1).encode(), 400, ["NaN"]),
        ("m", text.replace(str(good["keypoints"][0][0]), "-Infinity", 1).encode(), 400, ["Infinity"]),
        ("m", {**good, "descriptors": [[1e39] * 128] + good["descriptors"][1:]}, 400, ["finite float32"]),
        ("m", {**good, "dtype": "uint8"}, 400, ["float32", "128", "uint8"]),
        ("m", {**good, "dtype": "float64"}, 400, ["dtype"]),
        ("m", {**good, "descriptors": [r[:127] for r in good["descriptors"]]}, 400, ["128"]),
        ("m", {**good, "descriptors": [r[:127] for r in good["descriptors"][:-1]] + [row]}, 400, ["ragged"]),
        ("m", {**good, "descriptors": [["a"] * 128] * 8}, 400, ["numbers"]),
        ("m", {**good, "keypoints": [k[:3] for k in good["keypoints"]]}, 400, ["keypoints", "4"]),
        ("m", {**good, "keypoints": good["keypoints"][:-1]}, 400, ["7 keypoints but 8 descriptors"]),
        ("m", {**good, "keypoints": [[1, 2, -3, 0]] * 8}, 400, ["size"]),
        ("m", {"keypoints": good["keypoints"]}, 400, ["descriptors"]),
        ("m", {**good, "colour": 1}, 400, ["unknown", "colour"]),
        ("m", {**good, "observation": bits}, 400, ["not both"]),
        ("m", {}, 400, ["keypoints", "observation"]),
        ("m", [good], 400, ["object"]),
        ("m", b"{not json", 400, ["not valid JSON"]),
        ("m", b"[" * 40000, 400, ["not valid JSON"]),
        ("m", b"\xff\xfe\x00garbage", 400, ["not valid JSON"]),
        ("m", b"", 400, ["empty body"]),
        ("m", {**good, "descriptors": "@@not base64@@"}, 400, ["base64"]),
        ("m", {**good, "descriptors": base64.b64encode(b"\0" * 100).decode()}, 400, ["bytes", "rows"]),
        ("m", features_body(f), 413, ["limit"]),
    ]
    for name, body, status, words in cases:
        reason = _one_line_error(post(name, body), status)
        assert all(w in reason for w in words), (status, words, reason)
    _one_line_error(post("m", {**good, "dtype": "uint8"}, "query"), 400)
    _one_line_error(post("d", good, "query"), 409)
    for name in ("m", "o", "d"):  # nothing was inserted, and the server lives on
        assert s.request("GET", f"/maps/{name}").json()["n_frames"] == 0
    assert post("m", good).json()["frame"] == 0
    assert post("o", {"observation": bits}).json()["frame"] == 0


@needs_serve
def test_kill_9_and_restart_replay_json_frames_from_the_journal(start_server, tmp_path, encoded, reference):
    """Features and observation frames survive SIGKILL: after the restart each map holds
    every acknowledged frame with its answer, and later frames (which verify against the
    replayed keypoints) answer as the uninterrupted image run."""
    data = tmp_path / "data"
    args = ("--snapshot-every", "4", "-v")  # restart = snapshot (frame 4) + journal tail (4, 5)
    s = start_server(data, *args)
    assert s.request("PUT", "/maps/feat", json=SETTINGS["bow"]).status_code == 201
    assert s.request("PUT", "/maps/obs", json=SETTINGS["default-noverify"]).status_code == 201
    bow, full = encoded("bow"), encoded("default")
    answers: dict[str, list] = {"feat": [], "obs": []}

    def post(i: int) -> None:
        for name, body in (("feat", features_body(bow[i].features, "base64")), ("obs", observation_body(full[i].bits))):
            r = s.request("POST", f"/maps/{name}/frames", json=body)
            assert r.status_code == 200, r.text
            answers[name].append(r.json())

    for i in range(6):
        post(i)
    s.kill()
    with sqlite3.connect(data / "feat" / "journal.sqlite") as db:  # what the journal keeps
        kinds = {row[0] for row in db.execute("SELECT DISTINCT content_type FROM frames")}
    assert kinds == {FEATURES_RECORD}
    s = start_server(data, *args)
    for name in answers:
        assert s.request("GET", f"/maps/{name}").json()["n_frames"] == 6
        for i, a in enumerate(answers[name]):
            assert s.request("GET", f"/maps/{name}/frames/{i}").json() == \
                   {k: v for k, v in a.items() if k not in ("inserted", "inference_ms")}
    for i in range(6, N_FRAMES):
        post(i)
    for name, key in (("feat", "bow"), ("obs", "default-noverify")):
        for i, (a, b) in enumerate(zip(answers[name], reference(key))):
            assert _stable(a) == _stable(b), (name, i)
    assert any(a["verified"] for a in answers["feat"][6:]), "no frame after the restart was verified"
    logs = "".join(p.read_text() for p in tmp_path.glob("server-*.log"))
    assert "after 4 from the snapshot" in logs and "answered differently" not in logs


@needs_serve
@pytest.mark.skipif(shutil.which("g++") is None, reason="g++ not found: the C++ client example is not compiled")
def test_cpp_client_example_compiles_and_gets_the_image_answers(start_server, tmp_path, reference):
    """docs/examples/client.cpp, compiled with g++ (POSIX sockets, nothing else), creates a map,
    posts PNG frames and prints the answers the image path gives; an HTTP error is its exit 1."""
    exe = tmp_path / "fabplace-client"
    build = subprocess.run(["g++", "-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror", "-o", str(exe),
                            str(CLIENT_CPP)], capture_output=True, text=True, timeout=120)
    assert build.returncode == 0, build.stderr
    s = start_server()
    settings = json.dumps(SETTINGS["default"])
    for i, p in enumerate(_frames()[:5]):
        run = subprocess.run([str(exe), "127.0.0.1", str(s.port), "cpp", str(p), settings],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr
        answer = json.loads(run.stdout)
        assert answer["input"] == "image"
        assert _stable(answer) == _stable(reference("default", i + 1)[i]), i
    assert s.request("GET", "/maps/cpp").json()["n_frames"] == 5
    bad = subprocess.run([str(exe), "127.0.0.1", str(s.port), "cpp", str(_frames()[0]), '{"colour": 1}'],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "HTTP 400" in bad.stderr and "unknown field" in bad.stderr, bad.stderr
    missing = subprocess.run([str(exe), "127.0.0.1", str(s.port), "cpp", str(tmp_path / "none.png")],
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "cannot read" in missing.stderr


# ---------------------------------------------------------------------------- in-process
SIFT = FrameInputs(n_bits=40, extractor="sift", descriptor_size=128, binary=False, image_groups=(),
                   fused_descriptor=None, verification=True)
ORB = FrameInputs(n_bits=40, extractor="orb", descriptor_size=32, binary=True, image_groups=(),
                  fused_descriptor=None, verification=False)

_f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@st.composite
def features(draw, binary: bool):
    n = draw(st.integers(0, 12))
    kp = np.array(draw(st.lists(st.tuples(_f32, _f32, st.floats(0, 1e4, width=32), _f32),
                                min_size=n, max_size=n)), dtype=np.float32).reshape(n, 4)
    if binary:
        desc = np.array(draw(st.lists(st.integers(0, 255), min_size=32 * n, max_size=32 * n)), np.uint8)
        return Features(kp, desc.reshape(n, 32), True)
    desc = np.array(draw(st.lists(_f32, min_size=128 * n, max_size=128 * n)), np.float32)
    return Features(kp, desc.reshape(n, 128), False)


def _parse(body, inputs=SIFT):
    return parse_json_frame(json.dumps(body).encode(), inputs)


@settings(max_examples=60)
@given(st.booleans().flatmap(lambda b: st.tuples(st.just(b), features(b))), st.sampled_from(["lists", "base64"]),
       st.booleans())
def test_features_round_trip_exactly_through_json(case, how, with_dtype):
    binary, f = case
    body = features_body(f, how)
    if not with_dtype:
        del body["dtype"]
    posted = _parse(body, ORB if binary else SIFT)
    assert posted.kind == "features" and posted.observation is None
    assert posted.features == f  # same dtype, bit-for-bit the same keypoints and descriptors


@settings(max_examples=60)
@given(st.lists(st.integers(0, 1), min_size=40, max_size=40))
def test_observation_round_trips_exactly(bits):
    posted = _parse({"observation": bits}, ORB)
    assert posted.kind == "observation" and posted.observation.dtype == np.uint8
    np.testing.assert_array_equal(posted.observation, bits)


def _refused(body, inputs=SIFT, error=BadRequest) -> str:
    with pytest.raises(error) as info:
        parse_json_frame(body if isinstance(body, bytes) else json.dumps(body).encode(), inputs)
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def test_orb_features_must_be_bytes():
    kp = [[1.0, 2.0, 3.0, 0.0]]
    assert "0-255" in _refused({"keypoints": kp, "descriptors": [[256] * 32]}, ORB)
    assert "0-255" in _refused({"keypoints": kp, "descriptors": [[-1] * 32]}, ORB)
    assert "floating-point" in _refused({"keypoints": kp, "descriptors": [[0.5] * 32]}, ORB)
    assert "uint8" in _refused({"keypoints": kp, "descriptors": [[0] * 32], "dtype": "float32"}, ORB)
    assert "32" in _refused({"keypoints": kp, "descriptors": [[0] * 128]}, ORB)
    assert "true/false" in _refused({"keypoints": kp, "descriptors": [[True] * 32]}, ORB)
    f = _parse({"keypoints": kp, "descriptors": [list(range(32))]}, ORB).features
    assert f.binary and f.descriptors.dtype == np.uint8 and f.descriptors.tolist() == [list(range(32))]


def test_base64_descriptors_with_nan_and_too_many_keypoints_are_refused(monkeypatch):
    kp = base64.b64encode(np.zeros((2, 4), "<f4").tobytes()).decode()
    desc = np.zeros((2, 128), "<f4")
    desc[1, 5] = np.nan
    assert "finite" in _refused({"keypoints": kp, "descriptors": base64.b64encode(desc.tobytes()).decode()})
    monkeypatch.setattr(service_inputs, "MAX_KEYPOINTS", 1)
    assert "at most 1 keypoints" in _refused({"keypoints": kp, "descriptors": [[0] * 128] * 2})
    assert "dict" in _refused({"keypoints": {"x": 1}, "descriptors": []})


def test_empty_features_are_a_frame_without_keypoints():
    f = _parse({"keypoints": [], "descriptors": []}).features
    assert f.n == 0 and f.descriptors.shape == (0, 128) and f.descriptors.dtype == np.float32


@settings(max_examples=60)
@given(st.booleans().flatmap(lambda b: st.tuples(st.just(b), features(b))), st.booleans())
def test_journal_records_round_trip(case, observation_only):
    binary, f = case
    bits = np.random.default_rng(f.n).integers(0, 2, 40).astype(np.uint8)
    kind, data = pack_record(bits, None if observation_only else f)
    assert kind == (OBSERVATION_RECORD if observation_only else FEATURES_RECORD)
    got_bits, got_f = unpack_record(kind, data)
    np.testing.assert_array_equal(got_bits, bits)
    assert (got_f is None) if observation_only else (got_f == f)


def test_damaged_journal_records_are_refused():
    from fabplace.exceptions import FormatError

    kind, data = pack_record(np.zeros(4, np.uint8), Features(np.zeros((1, 4)), np.zeros((1, 128))))
    for bad_kind, bad_data, words in ((kind, data[: len(data) // 2], "unreadable"),
                                      (kind, b"not an npz", "unreadable"),
                                      (OBSERVATION_RECORD, data, "expected"),
                                      ("image/gif", data, "unknown journal record type")):
        with pytest.raises(FormatError, match=words):
            unpack_record(bad_kind, bad_data)


def test_the_models_decide_which_inputs_a_map_takes():
    from fabplace.training import load_models

    default = load_models(None, "default").encoder
    bow = load_models(None, "bow").encoder
    full = FrameInputs.from_encoder(default, verification=False, fused_descriptor=None)
    assert (full.n_bits, full.extractor, full.descriptor_size) == (default.n_bits, "sift", 128)
    assert "colour, edge" in full.refusal("features") and full.refusal("observation") is None
    words = FrameInputs.from_encoder(bow, verification=True, fused_descriptor=None)
    assert words.refusal("features") is None and "geometric" in words.refusal("observation")
    fused = FrameInputs.from_encoder(bow, verification=False, fused_descriptor="thumbnail")
    assert "thumbnail" in fused.refusal("features") and "thumbnail" in fused.refusal("observation")
    # the refusal comes first: a map that cannot take the kind says so, whatever the fields
    assert "colour, edge" in _refused({"keypoints": "?"}, full, Conflict)
    assert "geometric" in _refused({"observation": "?"}, words, Conflict)


def test_a_json_record_marks_an_old_journal_version_2(tmp_path):
    from fabplace.service.journal import Journal

    j = Journal(tmp_path / "j.sqlite")
    j.set_meta("journal_version", 1)  # as written by fabplace before JSON frames
    j.close()
    j = Journal(tmp_path / "j.sqlite")
    j.append(0, "image/png", b"png", {"frame": 0})
    assert j.get_meta("journal_version") == 1  # images alone keep it readable by older versions
    kind, data = pack_record(np.zeros(3, np.uint8), None)
    j.append(1, kind, data, {"frame": 1})
    assert j.get_meta("journal_version") == 2
    assert [(f, c) for f, c, _, _ in j.frames()] == [(0, "image/png"), (1, OBSERVATION_RECORD)]
    j.close()
