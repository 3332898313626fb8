"""Latency and throughput of ``fabplace serve`` under N concurrent clients, against the library.

Starts the real server (``python -m fabplace serve --port FREE --data TMP`` on 127.0.0.1) in a
subprocess, creates one map per client (``PUT /maps/bench-<i>``), then drives it with
``--clients`` threads, each posting the first ``--frames`` demo frames
(``fabplace/data/demo/images``, PNG) in order to its own map (``POST /maps/bench-<i>/frames``,
the next frame only once the previous one was answered, as the service's order policy asks).
Per request it times the round trip (HTTP + decoding + encoding + FAB-MAP + verification +
the journal's fsync); overall it reports frames/s = all frames / wall time of the drive.

Two in-process baselines run on the same frames and settings, one client, no threads:

- ``library``: a :class:`~fabplace.loop_closure.LoopClosureDetector` built as the service
  builds a map (shipped models at their working resolution, ``build_fabmap`` /
  ``build_detector`` of the configuration, ``encode_frames``), timing encode + process per
  frame (the image read from its file, as the service reads the posted bytes);
- ``service map``: :class:`~fabplace.service.ServiceMap` ``.insert`` without HTTP (adds the
  short-lived frame file and the journal's fsync to the library's work).

Before timing, a throwaway map (server) and detector (in-process) take ``--warmup`` frames, so
numba compilation and model loading are not counted. Each phase is bounded by ``--budget``
seconds (a client stops posting when it is exhausted; the frames done are reported) and every
HTTP call has a timeout. The server is SIGKILLed in ``finally``. Prints a table and
optionally writes JSON:

    python benchmarks/bench_service.py [--json benchmarks/results/service.json]
        [--clients 2] [--frames 48] [--set loop_closure.window=3]

``--set`` (repeatable) goes to every map's ``PUT`` body and to the baselines; the default
window of 3 frames (as in ``tests/test_service.py``) lets places join the maps early, so 48
frames give real comparisons and verification (the shipped default of 40 would leave only 8
places). Needs the ``[serve]`` extra (FastAPI, uvicorn, httpx).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("bench_service")

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "fabplace" / "data" / "demo" / "images"
HTTP_TIMEOUT = 60.0  # seconds per request (a loaded 2-core machine; a frame is ~0.1 s)
START_TIMEOUT = 120.0  # seconds for the server to answer /health
DEFAULT_SET = ["loop_closure.window=3"]
MAX_CLIENTS = 16


def summarize(latencies_s, wall_s: float) -> dict:
    """Latency percentiles and throughput of one phase.

    Parameters
    ----------
    latencies_s : sequence of float, shape (n_requests,)
        Seconds per request (or per frame), over every client.
    wall_s : float
        Wall-clock seconds of the whole phase (all clients together).

    Returns
    -------
    dict
        ``n`` (requests), ``p50_ms``, ``p99_ms``, ``mean_ms``, ``max_ms`` (None when there
        are no requests), ``wall_s`` and ``fps`` (``n / wall_s``; 0 when nothing ran).

    Raises
    ------
    ValueError
        A negative or non-finite latency, or a wall time that is not > 0 while requests ran.
    """
    lat = np.asarray(list(latencies_s), dtype=float).reshape(-1)
    if lat.size and (not np.all(np.isfinite(lat)) or lat.min() < 0):
        raise ValueError("latencies must be finite and >= 0 seconds")
    if lat.size and not (np.isfinite(wall_s) and wall_s > 0):
        raise ValueError(f"wall_s must be > 0 seconds when requests ran, got {wall_s!r}")
    out = {"n": int(lat.size), "wall_s": float(wall_s), "fps": float(lat.size / wall_s) if lat.size else 0.0}
    if lat.size:
        ms = 1e3 * lat
        out.update(p50_ms=float(np.percentile(ms, 50)), p99_ms=float(np.percentile(ms, 99)),
                   mean_ms=float(ms.mean()), max_ms=float(ms.max()))
    else:
        out.update(p50_ms=None, p99_ms=None, mean_ms=None, max_ms=None)
    return out


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------- server
def _start_server(data: Path, log_path: Path) -> tuple[subprocess.Popen, str]:
    """``python -m fabplace serve`` on a free loopback port, once it answers /health."""
    import httpx

    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "fabplace", "serve", "--port", str(port), "--data", str(data)],
                            stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
    log.close()  # the child holds its own descriptor
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}: {log_path.read_text()[-2000:]}")
        try:
            httpx.get(f"{url}/health", timeout=2.0)
            return proc, url
        except httpx.TransportError:
            if time.monotonic() > deadline:
                _kill(proc)
                raise RuntimeError(f"the server did not answer within {START_TIMEOUT:.0f} s")
            time.sleep(0.2)


def _kill(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)


def _put_map(client, url: str, name: str, sets: list[str]) -> None:
    r = client.put(f"{url}/maps/{name}", json={"set": sets}, timeout=HTTP_TIMEOUT)
    if r.status_code not in (200, 201):
        raise RuntimeError(f"PUT /maps/{name}: {r.status_code} {r.text}")


def _post_frames(client, url: str, name: str, frames: list[bytes], deadline: float, out: dict) -> None:
    """Post ``frames`` in order to map ``name``; fills ``out`` with latencies and answers."""
    lat, inference = [], []
    for k, data in enumerate(frames):
        if time.monotonic() > deadline:
            out["stopped"] = f"budget exhausted after {k} frames"
            break
        t0 = time.perf_counter()
        r = client.post(f"{url}/maps/{name}/frames", content=data, headers={"Content-Type": "image/png"},
                        timeout=HTTP_TIMEOUT)
        dt = time.perf_counter() - t0
        if r.status_code != 200:
            raise RuntimeError(f"POST /maps/{name}/frames (frame {k}): {r.status_code} {r.text}")
        answer = r.json()
        if answer["frame"] != k:  # one writer per map, one client per map: frames numbered in order
            raise RuntimeError(f"map {name}: frame {k} was numbered {answer['frame']}")
        lat.append(dt)
        inference.append(answer["inference_ms"])
    out["latencies"] = lat
    out["inference_ms"] = inference


def bench_server(frames: list[bytes], n_clients: int, sets: list[str], warmup: int, budget: float,
                 tmp: Path) -> dict:
    """Drive the real server with ``n_clients`` threads, one map each; :func:`summarize` + extras."""
    import httpx

    proc = None
    try:
        proc, url = _start_server(tmp / "data", tmp / "server.log")
        with httpx.Client() as c:
            _put_map(c, url, "warmup", sets)
            for data in frames[:warmup]:
                r = c.post(f"{url}/maps/warmup/frames", content=data, headers={"Content-Type": "image/png"},
                           timeout=HTTP_TIMEOUT)
                r.raise_for_status()
            names = [f"bench-{i}" for i in range(n_clients)]
            for name in names:
                _put_map(c, url, name, sets)
        results = [{} for _ in names]
        clients = [httpx.Client() for _ in names]  # one connection per client thread
        deadline = time.monotonic() + budget
        threads = [threading.Thread(target=_guarded, args=(_post_frames, (cl, url, name, frames, deadline, res), res),
                                    name=f"client-{name}") for cl, name, res in zip(clients, names, results)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            # bounded: each client stops at the budget, plus at most one request's timeout
            t.join(timeout=budget + HTTP_TIMEOUT + 10)
        wall = time.perf_counter() - t0
        for cl in clients:
            cl.close()
        if any(t.is_alive() for t in threads):
            raise RuntimeError("a client thread did not finish within its bound")
        errors = [res["error"] for res in results if "error" in res]
        if errors:
            raise RuntimeError(f"a client failed: {errors[0]}")
        with httpx.Client() as c:
            n_frames = [c.get(f"{url}/maps/{name}", timeout=HTTP_TIMEOUT).json()["n_frames"] for name in names]
        lat = [x for res in results for x in res["latencies"]]
        inf = [x for res in results for x in res["inference_ms"]]
        out = summarize(lat, wall)
        out.update(clients=n_clients, maps_n_frames=n_frames,
                   server_inference_p50_ms=float(np.median(inf)) if inf else None,
                   stopped=[res["stopped"] for res in results if "stopped" in res])
        return out
    finally:
        _kill(proc)


def _guarded(fn, args, res: dict) -> None:
    """Run a client; an exception is recorded for the main thread instead of lost."""
    try:
        fn(*args)
    except Exception as exc:  # noqa: BLE001 - reported by bench_server
        res["error"] = f"{type(exc).__name__}: {exc}"


# --------------------------------------------------------------------------- in-process
def build_library(sets: list[str]):
    """``(encoder, descriptor, features, new_detector)`` as the service builds a map.

    Mirrors ``fabplace.service.registry``'s pipeline, which has no public builder: the
    configuration with ``sets``, the shipped models at their working resolution, no
    geometric verification when the encoder has no words, ``build_fabmap`` with the
    training observations and ``build_detector``.
    """
    from fabplace.config import resolve_config
    from fabplace.evaluation.protocol import build_descriptor, build_detector, build_fabmap
    from fabplace.evaluation.run import image_max_side
    from fabplace.training import load_models

    cfg = resolve_config(sets)
    models = load_models()
    if not models.encoder.uses_words:
        cfg["loop_closure"]["geometric_verification"] = False
    models.encoder.max_side = image_max_side(cfg, models.encoder.max_side)
    features = bool(cfg["loop_closure"]["geometric_verification"])
    descriptor = build_descriptor(cfg, "sequence")

    def new_detector():
        return build_detector(build_fabmap(models.tree, cfg, models.training_observations), cfg)

    return models.encoder, descriptor, features, new_detector


def bench_library(paths: list[Path], sets: list[str], warmup: int, budget: float) -> dict:
    """Encode + process each frame in-process, one detector, one thread."""
    from fabplace.evaluation.protocol import encode_frames

    encoder, descriptor, features, new_detector = build_library(sets)

    def step(det, k, p):
        bits, feats, desc = next(iter(encode_frames(encoder, [p], descriptor=descriptor, features=features)))
        return det.process(bits, features=feats, descriptor=desc, frame_id=k)

    warm = new_detector()
    for k, p in enumerate(paths[:warmup]):
        step(warm, k, p)
    det = new_detector()
    lat, answers = [], []
    deadline = time.monotonic() + budget
    t_all = time.perf_counter()
    for k, p in enumerate(paths):
        if time.monotonic() > deadline:
            break
        t0 = time.perf_counter()
        r = step(det, k, p)
        lat.append(time.perf_counter() - t0)
        answers.append(r)
    out = summarize(lat, time.perf_counter() - t_all)
    out.update(clients=1, accepted=int(sum(bool(r.accepted) for r in answers)))
    return out


def bench_service_map(frames: list[bytes], sets: list[str], warmup: int, budget: float, tmp: Path) -> dict:
    """:meth:`ServiceMap.insert` in-process: the service's work per frame without HTTP."""
    from fabplace.service import ServiceMap
    from fabplace.service.registry import check_settings

    settings = check_settings({"set": sets})
    warm = ServiceMap("warmup", tmp / "inproc" / "warmup", settings)
    for data in frames[:warmup]:
        warm.insert("image/png", data)
    warm.close()
    m = ServiceMap("bench", tmp / "inproc" / "bench", settings)
    lat = []
    deadline = time.monotonic() + budget
    t_all = time.perf_counter()
    try:
        for data in frames:
            if time.monotonic() > deadline:
                break
            t0 = time.perf_counter()
            m.insert("image/png", data)
            lat.append(time.perf_counter() - t0)
    finally:
        m.close()
    out = summarize(lat, time.perf_counter() - t_all)
    out["clients"] = 1
    return out


# ------------------------------------------------------------------------------- main
def _row(label: str, s: dict) -> str:
    def f(x):
        return "   -  " if x is None else f"{x:6.1f}"

    return f"{label:28s} {s['clients']:7d} {s['n']:6d} {f(s['p50_ms'])} {f(s['p99_ms'])} {s['fps']:8.2f}"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--clients", type=int, default=2, help="concurrent clients, one map each (default 2)")
    ap.add_argument("--frames", type=int, default=48, help="demo frames per client, in order (default 48)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed frames first (default 3)")
    ap.add_argument("--budget", type=float, default=300.0, help="seconds per phase at most (default 300)")
    ap.add_argument("--set", dest="sets", action="append", default=None, metavar="SECTION.KEY=VALUE",
                    help=f"configuration override for every map and the baselines (default {DEFAULT_SET})")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request otherwise
    paths = sorted(DEMO.glob("*.png"))
    if not 1 <= args.frames <= len(paths):
        ap.error(f"--frames must be in 1..{len(paths)} (the demo frames)")
    if not 1 <= args.clients <= MAX_CLIENTS:
        ap.error(f"--clients must be in 1..{MAX_CLIENTS}")
    if not 0 <= args.warmup <= len(paths) or not args.budget > 0:
        ap.error("--warmup must be in 0..48 and --budget > 0")
    sets = DEFAULT_SET if args.sets is None else args.sets
    paths = paths[:args.frames]
    frames = [p.read_bytes() for p in paths]
    # the machine may be shared: the load before the run says how far to trust the figures
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        tmp = Path(tmp)
        logger.info("server: %d clients x %d frames ...", args.clients, args.frames)
        server = bench_server(frames, args.clients, sets, args.warmup, args.budget, tmp)
        logger.info("in-process library ...")
        library = bench_library(paths, sets, args.warmup, args.budget)
        logger.info("in-process service map ...")
        service_map = bench_service_map(frames, sets, args.warmup, args.budget, tmp)
    print(f"{'':28s} {'clients':>7s} {'frames':>6s} {'p50 ms':>6s} {'p99 ms':>6s} {'frames/s':>8s}")
    print(_row("server over HTTP", server))
    print(_row("in-process service map", service_map))
    print(_row("in-process library", library))
    meta = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "frames_per_client": args.frames, "warmup": args.warmup, "set": sets,
            "images": "fabplace/data/demo/images (PNG)", "budget_s": args.budget,
            "load_average_before": load}
    result = {"meta": meta, "server": server, "service_map": service_map, "library": library}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
