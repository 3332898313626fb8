"""The HTTP/JSON face of the service: a FastAPI app over a :class:`MapRegistry`, run by uvicorn.

FastAPI and uvicorn are the optional extra ``fabplace[serve]``; they are imported only
when an app is made, so :mod:`fabplace.service` itself imports without them.

Endpoints (every answer is JSON; every error is ``{"error": "one line"}`` with a 4xx, or a
5xx for the server's own failures, and the server keeps running):

- ``GET /health``: ``{"status": "ok", "maps": n}``.
- ``GET /maps``: ``{"maps": [names]}``.
- ``PUT /maps/{name}``: create (201) or open (200) a map; optional JSON body
  ``{"models": DIR, "models_name": NAME, "set": ["section.key=value", ...]}``.
- ``GET /maps/{name}``: ``n_frames``, ``n_places``, settings, and ``inputs`` (what a frame
  may be posted as on this map).
- ``POST /maps/{name}/frames``: body = the image file (``image/png`` / ``image/jpeg``), or
  ``application/json`` with the frame's keypoints and descriptors or its observation vector
  (:mod:`~fabplace.service.inputs`); inserts it and answers the decision once it is durable.
- ``POST /maps/{name}/query``: the same answer, without inserting.
- ``GET /maps/{name}/frames/{frame}``: the answer given when that frame was inserted.
"""
# no ``from __future__ import annotations`` here: FastAPI reads the endpoints' annotations
# (``request: Request``) at definition time, and Request is imported inside create_app
import hmac
import json
import logging
from typing import Any

from .errors import BadRequest, PayloadTooLarge, ServiceError, Unauthorized
from .registry import MapRegistry

logger = logging.getLogger(__name__)

__all__ = ["create_app", "serve", "DEFAULT_MAX_BODY_MB", "missing_extra"]

DEFAULT_MAX_BODY_MB = 32.0
#: What to install when the extra is missing (``fabplace serve`` prints it).
INSTALL_HINT = "pip install 'fabplace[serve]'"


def missing_extra() -> str | None:
    """None when FastAPI and uvicorn can be imported, else the install hint."""
    import importlib.util

    missing = [m for m in ("fastapi", "uvicorn") if importlib.util.find_spec(m) is None]
    return None if not missing else f"{INSTALL_HINT} (missing: {', '.join(missing)})"


def _one_line(text: Any) -> str:
    return " ".join(str(text).split()) or "error"


async def _read_body(request, limit: int) -> bytes:
    """The request body, refused with :class:`PayloadTooLarge` past ``limit`` bytes.

    The declared ``Content-Length`` is checked first; the body is then read in chunks and
    counted, so a chunked upload cannot exceed the bound either.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise BadRequest(f"bad Content-Length {declared!r}") from None
        if n > limit:
            raise PayloadTooLarge(f"body of {n} bytes is over the limit of {limit} bytes (--max-body-mb)")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"body is over the limit of {limit} bytes (--max-body-mb)")
        chunks.append(chunk)
    return b"".join(chunks)


def create_app(registry: MapRegistry, *, token: str | None = None, max_body_mb: float = DEFAULT_MAX_BODY_MB):
    """The FastAPI application serving ``registry``.

    Parameters
    ----------
    registry : MapRegistry
    token : str, optional
        When set, every request needs ``Authorization: Bearer <token>`` (else 401).
    max_body_mb : float, default 32
        Largest request body accepted, in MiB (else 413).

    Returns
    -------
    fastapi.FastAPI
    """
    from fastapi import FastAPI, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse
    from starlette.concurrency import run_in_threadpool
    from starlette.exceptions import HTTPException as StarletteHTTPException

    if not max_body_mb > 0:
        raise ValueError(f"max_body_mb must be > 0, got {max_body_mb}")
    limit = int(max_body_mb * 1024 * 1024)
    expected = None if not token else f"Bearer {token}".encode()
    app = FastAPI(title="fabplace", description="FAB-MAP loop closure as a service",
                  docs_url=None, redoc_url=None, openapi_url=None)

    def error(status: int, message: Any, headers: dict | None = None):
        return JSONResponse({"error": _one_line(message)}, status_code=status, headers=headers)

    @app.exception_handler(ServiceError)
    async def _service_error(request, exc: ServiceError):
        headers = {"WWW-Authenticate": "Bearer"} if isinstance(exc, Unauthorized) else None
        return error(exc.status, exc, headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request, exc):
        return error(exc.status_code, exc.detail)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, exc):
        parts = [f"{'.'.join(str(x) for x in e.get('loc', ()))}: {e.get('msg', '')}" for e in exc.errors()]
        return error(400, "; ".join(parts) or "bad request")

    @app.exception_handler(Exception)
    async def _internal_error(request, exc):
        logger.exception("internal error on %s %s", request.method, request.url.path)
        return error(500, f"internal error ({type(exc).__name__}: {exc})")

    @app.middleware("http")
    async def _auth(request: Request, call_next):
        if expected is not None:
            given = request.headers.get("authorization", "").encode()
            # constant-time comparison: the token is not leaked by timing
            if not hmac.compare_digest(given, expected):
                return error(401, "missing or wrong bearer token (Authorization: Bearer <token>)",
                             {"WWW-Authenticate": "Bearer"})
        return await call_next(request)

    @app.get("/health")
    async def health():
        return {"status": "ok", "maps": len(registry.names())}

    @app.get("/maps")
    async def list_maps():
        return {"maps": registry.names()}

    @app.put("/maps/{name}")
    async def put_map(name: str, request: Request):
        raw = await _read_body(request, limit)
        body = None
        if raw.strip():
            try:
                body = json.loads(raw)
            except (ValueError, UnicodeDecodeError) as exc:
                raise BadRequest(f"the body is not valid JSON ({exc})") from None
        m, created = await run_in_threadpool(registry.put, name, body)
        info = await run_in_threadpool(m.info)
        return JSONResponse({**info, "created": created}, status_code=201 if created else 200)

    @app.get("/maps/{name}")
    async def get_map(name: str):
        return await run_in_threadpool(registry.get(name).info)

    @app.post("/maps/{name}/frames")
    async def post_frame(name: str, request: Request):
        m = registry.get(name)
        data = await _read_body(request, limit)
        return await run_in_threadpool(m.insert, request.headers.get("content-type"), data)

    @app.post("/maps/{name}/query")
    async def post_query(name: str, request: Request):
        m = registry.get(name)
        data = await _read_body(request, limit)
        return await run_in_threadpool(m.query, request.headers.get("content-type"), data)

    @app.get("/maps/{name}/frames/{frame}")
    async def get_frame(name: str, frame: int):
        return await run_in_threadpool(registry.get(name).frame_result, frame)

    return app


def serve(data, *, host: str = "127.0.0.1", port: int = 8765, token: str | None = None,
          max_body_mb: float = DEFAULT_MAX_BODY_MB, snapshot_every: int = 100, log_level: str = "warning") -> None:
    """Open the maps under ``data`` (replaying their journals), then serve until stopped.

    Parameters
    ----------
    data : path-like
        Folder of the maps and their journals.
    host : str, default "127.0.0.1"
        Interface to bind (loopback only unless changed).
    port : int, default 8765
    token : str, optional
        Bearer token required on every request.
    max_body_mb : float, default 32
    snapshot_every : int, default 100
        Frames between two snapshots of a map's detector state (0 = never).
    log_level : str, default "warning"
        uvicorn's log level.
    """
    import uvicorn

    registry = MapRegistry(data, snapshot_every=snapshot_every)
    try:
        app = create_app(registry, token=token, max_body_mb=max_body_mb)
        logger.info("serving %d maps from %s on http://%s:%d", len(registry.names()), data, host, port)
        uvicorn.run(app, host=host, port=int(port), log_level=log_level, access_log=False,
                    limit_concurrency=256)
    finally:
        registry.close()
