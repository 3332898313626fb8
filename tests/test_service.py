"""``fabplace serve``: the real server in a subprocess on a loopback port, driven over HTTP.

Checks the contract of issue 13 item 1: the same answers as ``fabplace run`` on the same
frames, queries that change nothing, several maps and clients at once, no acknowledged frame
lost across ``kill -9``, a 4xx with a one-line reason for every bad request (and the server
still up), the bearer token, and the one-line hint when the ``[serve]`` extra is missing.

Bounded everywhere: every HTTP call has a timeout, readiness is a bounded poll, every
server is SIGKILLed in the finalizer of the `start_server` fixture (conftest.py, over
helpers.ServiceServer).
"""
from __future__ import annotations

import csv
import importlib.util
import random
import re
import shutil
import sqlite3
import threading
from pathlib import Path

import pytest

from fabplace.cli import main
from helpers import needs_serve  # the server fixture `start_server` is in conftest.py

DEMO = Path(__file__).resolve().parents[1] / "fabplace" / "data" / "demo" / "images"
N_FRAMES = 20
WINDOW = 3  # small: places join the map early, so 20 frames give real comparisons
SETTINGS = {"set": [f"loop_closure.window={WINDOW}"]}
DECISION = ("frame", "accepted", "best_frame", "probability", "new_place_probability")


def _frames() -> list[Path]:
    return sorted(DEMO.glob("*.png"))[:N_FRAMES]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[dict]:
    """``fabplace run`` on the frames (window 3): one row of detections.csv per frame."""
    root = tmp_path_factory.mktemp("run")
    images = root / "images"
    images.mkdir()
    for p in _frames():
        shutil.copy(p, images / p.name)
    assert main(["run", str(images), "--out", str(root / "out"), "--window", str(WINDOW), "-q"]) == 0
    with open(root / "out" / "detections.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == N_FRAMES
    # a reference worth comparing with: places are compared and some candidates verified
    assert any(int(r["best_frame"]) >= 0 for r in rows)
    return rows


def _assert_same(answer: dict, row: dict, frame: int) -> None:
    assert answer["frame"] == frame == int(row["frame"])
    assert answer["best_frame"] == int(row["best_frame"]), frame
    assert answer["accepted"] == (row["accepted"] == "True"), frame
    assert answer["probability"] == float(row["probability"]), frame
    assert answer["new_place_probability"] == float(row["new_place_probability"]), frame


def _one_line_error(r, status: int) -> str:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"error"} and body["error"] and "\n" not in body["error"], body
    return body["error"]


# ------------------------------------------------------------------------------ contract
@needs_serve
def test_two_maps_two_clients_answer_as_fabplace_run(start_server, reference):
    """Two clients feed two maps at once; each map answers frame by frame as `fabplace run`;
    a query answers what the insert then answers, and changes nothing."""
    s = start_server()
    for name in ("a", "b"):
        r = s.request("PUT", f"/maps/{name}", json=SETTINGS)
        assert r.status_code == 201, r.text
        assert r.json()["n_frames"] == 0 and r.json()["window"] == WINDOW
    frames = _frames()
    answers: dict[str, list] = {"a": [], "b": []}
    queries: dict[int, dict] = {}
    errors: list[BaseException] = []

    def feed(name: str) -> None:
        try:
            for i, p in enumerate(frames):
                if name == "a" and i % 5 == 4:  # a query first: same answer, nothing inserted
                    q = s.post_image(f"/maps/{name}/query", p)
                    assert q.status_code == 200, q.text
                    queries[i] = q.json()
                r = s.post_image(f"/maps/{name}/frames", p)
                assert r.status_code == 200, r.text
                answers[name].append(r.json())
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            errors.append(exc)

    threads = [threading.Thread(target=feed, args=(n,)) for n in answers]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not any(t.is_alive() for t in threads), "a client thread hung"
    assert not errors, errors[0]
    for name, got in answers.items():
        assert len(got) == N_FRAMES
        for i, (answer, row) in enumerate(zip(got, reference)):
            assert answer["inserted"] is True
            _assert_same(answer, row, i)
        assert s.request("GET", f"/maps/{name}").json()["n_frames"] == N_FRAMES
    assert any(a["inliers"] is not None for a in answers["a"]), "no frame was verified"
    assert len(queries) == N_FRAMES // 5
    for i, q in queries.items():
        assert q["inserted"] is False
        ins = answers["a"][i]
        assert {k: v for k, v in q.items() if k not in ("inserted", "inference_ms")} == \
               {k: v for k, v in ins.items() if k not in ("inserted", "inference_ms")}, i
    # the journal serves the answers given
    assert s.request("GET", "/maps/a/frames/7").json() == \
           {k: v for k, v in answers["a"][7].items() if k not in ("inserted", "inference_ms")}
    assert sorted(s.request("GET", "/maps").json()["maps"]) == ["a", "b"]


@needs_serve
def test_one_map_two_writers_get_distinct_consecutive_frames(start_server):
    """Concurrent inserts into one map are serialised: each gets its own frame number."""
    s = start_server()
    assert s.request("PUT", "/maps/m", json=SETTINGS).status_code == 201
    frames = _frames()[:6]
    got: list[int] = []
    lock = threading.Lock()

    def feed(part):
        for p in part:
            r = s.post_image("/maps/m/frames", p)
            assert r.status_code == 200, r.text
            with lock:
                got.append(r.json()["frame"])

    threads = [threading.Thread(target=feed, args=(frames[k::2],)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert sorted(got) == list(range(6))
    assert s.request("GET", "/maps/m").json()["n_frames"] == 6


@needs_serve
def test_kill_9_at_random_moments_loses_no_acknowledged_frame(start_server, reference, tmp_path):
    """SIGKILL mid-stream, three times; after each restart the map holds every acknowledged
    frame (and at most the one in flight), and the whole run answers as `fabplace run`."""
    import httpx

    data = tmp_path / "data"
    frames = _frames()
    rng = random.Random(13)
    answers: dict[int, dict] = {}
    # snapshots every 3 frames: restarts go through snapshot + journal tail (and a snapshot
    # that a kill may interrupt); the answers must not change
    args = ("--snapshot-every", "3", "-v")
    s = start_server(data, *args)
    assert s.request("PUT", "/maps/k", json=SETTINGS).status_code == 201
    interrupted = 0

    def post(i):
        r = s.post_image("/maps/k/frames", frames[i])
        assert r.status_code == 200, r.text
        answers[i] = r.json()

    for i in range(4):  # a snapshot (frame 3) before the first kill: every restart can use one
        post(i)
    for trial in range(3):
        n = s.request("GET", "/maps/k").json()["n_frames"]
        if n < N_FRAMES:  # one frame first: the kill's delay counts from a warm server
            post(n)
            n += 1
        killer = threading.Timer(rng.uniform(0.05, 0.8), s.kill)
        killer.start()
        acked = n - 1
        try:
            for i in range(n, N_FRAMES):
                r = s.post_image("/maps/k/frames", frames[i])
                assert r.status_code == 200, r.text
                answers[i] = r.json()
                acked = i
        except httpx.TransportError:
            interrupted += 1  # killed mid-request: that frame was not acknowledged
        killer.join(timeout=60)
        s.kill()
        s = start_server(data, *args)
        held = s.request("GET", "/maps/k").json()["n_frames"]
        assert acked + 1 <= held <= acked + 2, (trial, acked, held)
        for i in range(acked + 1, held):  # journaled but not acknowledged: its answer is kept
            answers[i] = s.request("GET", f"/maps/k/frames/{i}").json()
    for i in range(s.request("GET", "/maps/k").json()["n_frames"], N_FRAMES):
        r = s.post_image("/maps/k/frames", frames[i])
        assert r.status_code == 200, r.text
        answers[i] = r.json()
    assert interrupted >= 1, "no kill landed mid-stream: the test proved nothing"
    assert sorted(answers) == list(range(N_FRAMES))
    for i, row in enumerate(reference):
        _assert_same(answers[i], row, i)
    # the replayed journal reproduced every stored answer (the server logs any difference)
    assert "answered differently" not in (tmp_path / f"server-{s.port}.log").read_text()
    assert (data / "k" / "snapshot.npz").is_file()
    logs = "".join(p.read_text() for p in tmp_path.glob("server-*.log"))
    assert re.search(r"after [1-9][0-9]* from the snapshot", logs), "no restart started from a snapshot"


# --------------------------------------------------------------------------- bad requests
@needs_serve
def test_bad_requests_get_a_one_line_4xx_and_the_server_lives_on(start_server, tmp_path):
    s = start_server(tmp_path / "data", "--max-body-mb", "0.02")  # 20 KiB: the demo PNGs are larger
    image = _frames()[0]
    small = tmp_path / "small.png"
    import cv2

    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(image)), (60, 48)))
    assert small.stat().st_size < 20 * 1024 < image.stat().st_size
    assert s.request("PUT", "/maps/m", json=SETTINGS).status_code == 201
    assert "no map 'nope'" in _one_line_error(s.post_image("/maps/nope/frames", small), 404)
    _one_line_error(s.request("GET", "/maps/nope"), 404)
    assert "Content-Type" in _one_line_error(s.post_image("/maps/m/frames", small, "text/plain"), 415)
    _one_line_error(s.request("POST", "/maps/m/frames", content=small.read_bytes()), 415)  # none given
    _one_line_error(s.request("POST", "/maps/m/frames", content=b"\x89PNG\r\n\x1a\n" + b"\0" * 100,
                              headers={"Content-Type": "image/png"}), 400)  # undecodable
    _one_line_error(s.request("POST", "/maps/m/frames", content=b"GIF89a....",
                              headers={"Content-Type": "image/png"}), 400)  # not a PNG
    _one_line_error(s.request("POST", "/maps/m/frames", content=b"", headers={"Content-Type": "image/png"}), 400)
    assert "limit" in _one_line_error(s.post_image("/maps/m/frames", image), 413)
    assert "limit" in _one_line_error(s.post_image("/maps/m/query", image), 413)
    _one_line_error(s.request("PUT", "/maps/x", content=b"{not json"), 400)
    _one_line_error(s.request("PUT", "/maps/x", json=["a list"]), 400)
    _one_line_error(s.request("PUT", "/maps/x", json={"colour": "blue"}), 400)
    _one_line_error(s.request("PUT", "/maps/x", json={"set": ["loop_closure.window=-1"]}), 400)
    _one_line_error(s.request("PUT", "/maps/x", json={"models": str(tmp_path / "none")}), 400)
    _one_line_error(s.request("PUT", "/maps/m", json={"set": ["loop_closure.window=9"]}), 409)
    _one_line_error(s.request("PUT", "/maps/-bad-name"), 400)
    _one_line_error(s.request("GET", "/maps/m/frames/abc"), 400)
    _one_line_error(s.request("GET", "/maps/m/frames/0"), 404)
    _one_line_error(s.request("GET", "/nowhere"), 404)
    _one_line_error(s.request("DELETE", "/maps/m"), 405)
    assert not (tmp_path / "data" / "x").exists(), "a refused PUT left a map folder behind"
    # still serving, and nothing was inserted by the refused requests
    assert s.request("GET", "/health").json()["status"] == "ok"
    assert s.request("GET", "/maps/m").json()["n_frames"] == 0
    r = s.post_image("/maps/m/frames", small)
    assert r.status_code == 200 and r.json()["frame"] == 0
    # the same map opened again with an empty body
    assert s.request("PUT", "/maps/m").status_code == 200


@needs_serve
def test_token_is_required_on_every_request_when_set(start_server, tmp_path):
    s = start_server(tmp_path / "data", env={"FABPLACE_TOKEN": "s3cret"})
    for method, path in (("GET", "/health"), ("GET", "/maps"), ("PUT", "/maps/t"), ("GET", "/maps/t")):
        _one_line_error(s.request(method, path), 401)
        _one_line_error(s.request(method, path, headers={"Authorization": "Bearer wrong"}), 401)
    ok = {"Authorization": "Bearer s3cret"}
    assert s.request("GET", "/health", headers=ok).status_code == 200
    assert s.request("PUT", "/maps/t", json=SETTINGS, headers=ok).status_code == 201
    r = s.request("POST", "/maps/t/frames", content=_frames()[0].read_bytes(),
                  headers={**ok, "Content-Type": "image/png"})
    assert r.status_code == 200 and r.json()["frame"] == 0
    # --token wins over the environment
    s2 = start_server(tmp_path / "data2", "--token", "flag", env={"FABPLACE_TOKEN": "s3cret"})
    _one_line_error(s2.request("GET", "/health", headers=ok), 401)
    assert s2.request("GET", "/health", headers={"Authorization": "Bearer flag"}).status_code == 200


# ------------------------------------------------------------------------------ in-process
def test_serve_without_the_extra_says_what_to_install(tmp_path, monkeypatch, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a, **k: None if name in ("fastapi", "uvicorn") else real(name, *a, **k))
    assert main(["serve", "--data", str(tmp_path / "d"), "--port", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install 'fabplace[serve]'" in err and "\n" not in err


def test_journal_is_wal_fsynced_and_refuses_gaps(tmp_path):
    from fabplace.exceptions import FormatError
    from fabplace.service.journal import Journal

    j = Journal(tmp_path / "j.sqlite")
    assert j._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert j._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    j.append(0, "image/png", b"abc", {"frame": 0})
    j.append(1, "image/png", b"def", {"frame": 1})
    with pytest.raises(sqlite3.IntegrityError):
        j.append(1, "image/png", b"dup", {"frame": 1})
    assert [f[:3] for f in j.frames()] == [(0, "image/png", b"abc"), (1, "image/png", b"def")]
    j._db.execute("DELETE FROM frames WHERE frame = 0")
    with pytest.raises(FormatError, match="frame 0 is missing"):
        list(j.frames())
    j.close()
    (tmp_path / "bad.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(FormatError, match="not a readable journal"):
        Journal(tmp_path / "bad.sqlite")
