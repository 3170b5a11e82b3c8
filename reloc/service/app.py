"""``reloc serve``: the query pipeline as a long-lived HTTP service (FastAPI on uvicorn).

A device that lost tracking cannot start a process and load a map per frame. The
service loads the map once per worker (in the background: ``GET /v1/health`` is 503
until every worker is ready) and answers ``POST /v1/localize`` with exactly the JSON of
``reloc query --json`` (``dumps_localization``); ``GET /v1/map`` is ``reloc info --json``
(``describe_map``). This process holds HTTP, auth, admission and the access log; with
``workers > 1`` the queries run in that many worker processes (``reloc.service.pool``: the
memory-mapped map shared through the page cache, a dead worker replaced), because in
one process the GIL-bound parts of concurrent queries and the event loop contend;
``workers = 1`` runs them in a thread here. Admission is bounded (``workers`` running
plus ``queue`` waiting, else 503 with ``Retry-After``); bodies are capped; every bad
input is a 4xx ``{"error", "where"}``. Per-request settings are
``reloc.localization.settings.QUERY_SETTINGS``. Each request is logged as one JSON line on the
``reloc.service.app.access`` logger. Needs the ``serve`` extra.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from reloc.localization.settings import QUERY_SETTINGS, SettingError, parse_settings
from reloc.service import openapi
from reloc.service.handler import HTTPError
from reloc.service.openapi import IMAGE_CONTENT_TYPES

logger = logging.getLogger(__name__)
access_logger = logging.getLogger("reloc.service.app.access")

API_PREFIX = "/v1"
# form fields / query parameters of POST /v1/localize besides the settings
_QUERY_FIELDS = ("timestamp", "name")


@dataclass(frozen=True)
class ServeConfig:
    """Limits of the service. ``queue``: requests admitted beyond the ``workers`` running
    ones; more get 503. ``timeout_s``: a request still unanswered after it gets 504 (its
    query finishes in the background and keeps its place until then)."""

    workers: int = 2
    queue: int = 8
    max_body_bytes: int = 10 * 2**20
    timeout_s: float = 30.0
    retry_after_s: int = 1
    token: str | None = None  # bearer token every request must carry
    processes: bool | None = None  # queries in worker processes; None: when workers > 1

    @property
    def use_processes(self) -> bool:
        return self.workers > 1 if self.processes is None else self.processes

    def __post_init__(self) -> None:
        if self.workers < 1 or self.queue < 0 or self.max_body_bytes < 1 \
                or not self.timeout_s > 0 or self.retry_after_s < 0:
            raise ValueError("workers >= 1, queue >= 0, max_body_bytes >= 1, timeout_s > 0 "
                             "and retry_after_s >= 0 are required")


class Service:
    """The query pool, the admission count and the health behind the app.

    ``load`` returns the ``Localizer``. With ``workers > 1`` (``config.processes``) it
    runs in each worker process (so it must be picklable: a module-level function or a
    ``functools.partial``), else in a thread of this process; ``start`` begins it, so
    the server answers (503) while the map loads. ``on_load_error`` is called with the
    exception if loading fails (``run_server`` stops the server then)."""

    def __init__(self, load: Callable[[], Any], map_path: str | Path, config: ServeConfig,
                 on_load_error: Callable[[BaseException], None] | None = None):
        from reloc.service.pool import ProcessPool, ThreadPool

        self.config = config
        self.load = load  # (also for tracking sessions: reloc.service.track)
        self.map_path = Path(map_path)
        self._lock = threading.Lock()
        self.admitted = 0  # running or waiting
        self.pool: ProcessPool | ThreadPool
        if config.use_processes:
            self.pool = ProcessPool(load, self.map_path, config.workers, on_load_error)
        else:
            self.pool = ThreadPool(load, self.map_path, config.workers, on_load_error)

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> None:
        self.pool.start()

    @property
    def ready(self) -> bool:
        """Queries are accepted: every worker has loaded the map (a worker being
        replaced later leaves its queries to the others)."""
        return self.pool.started

    @property
    def map_info(self) -> dict[str, Any] | None:
        return self.pool.map_info

    @property
    def load_error(self) -> BaseException | None:
        return self.pool.load_error

    def close(self) -> None:
        self.pool.close()

    # ----------------------------------------------------------------- admission

    @property
    def capacity(self) -> int:
        return self.config.workers + self.config.queue

    def admit(self) -> bool:
        with self._lock:
            if self.admitted >= self.capacity:
                return False
            self.admitted += 1
            return True

    def _release(self, _fut: Future | None = None) -> None:
        with self._lock:
            self.admitted -= 1

    def health(self) -> tuple[int, dict[str, Any]]:
        """200 while every worker is ready, else 503 (loading, failed, or a worker
        being replaced)."""
        n_ready = self.pool.n_ready
        all_ready = self.ready and n_ready == self.config.workers
        status = ("ready" if all_ready else "failed" if self.load_error
                  else "replacing a worker" if self.ready else "loading")
        body: dict[str, Any] = {"status": status, "admitted": self.admitted,
                                "capacity": self.capacity, "workers": self.config.workers,
                                "workers_ready": n_ready, "worker_mode": self.pool.mode,
                                "worker_pids": self.pool.pids()}
        if self.load_error is not None:
            body["error"] = str(self.load_error)
        return (200 if all_ready else 503), body

    # ------------------------------------------------------------------- queries

    async def submit(self, data: bytes, name: str, timestamp_s: float | None,
                     settings: dict[str, Any]) -> str:
        if not self.admit():
            raise HTTPError(503, f"busy: {self.capacity} requests running or queued",
                            "/v1/localize", "retry later",
                            headers={"Retry-After": str(self.config.retry_after_s)})
        try:
            fut = self.pool.submit(data, name, timestamp_s, settings)
        except RuntimeError:  # the pool is shut down: the server is stopping
            self._release()
            raise HTTPError(503, "shutting down", "/v1/localize", "retry later",
                            headers={"Retry-After": str(self.config.retry_after_s)}) from None
        fut.add_done_callback(self._release)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), self.config.timeout_s)
        except asyncio.TimeoutError:
            raise HTTPError(504, f"no answer within {self.config.timeout_s:g} s",
                            "/v1/localize", "retry later or raise --timeout-s") from None


def _bearer_ok(header: str | None, token: str) -> bool:
    scheme, _, given = (header or "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(),
                                                             token.encode())


async def _read_body(receive_stream: AsyncIterator[bytes], declared: str | None,
                     limit: int) -> bytes:
    too_large = HTTPError(413, f"request body larger than {limit} bytes", "body",
                          "send a smaller image or raise --max-body-mb")
    if declared is not None and declared.strip().isdigit() and int(declared) > limit:
        raise too_large
    chunks, n = [], 0
    async for chunk in receive_stream:
        n += len(chunk)
        if n > limit:
            raise too_large
        chunks.append(chunk)
    return b"".join(chunks)


async def _once(data: bytes) -> AsyncIterator[bytes]:
    yield data


def _fields(items: Any) -> dict[str, str]:
    """``items`` (key, value) as a dict; a key given twice is a 422 (which one counts would
    be a guess)."""
    fields: dict[str, str] = {}
    for key, value in items:
        if key in fields:
            raise HTTPError(422, "given more than once", key, "give each field once")
        fields[key] = value
    return fields


async def _parse_request(request: Any, limit: int) -> tuple[bytes, dict[str, str], str]:
    """The image bytes, the other fields (query string, then form fields) and the upload's
    file name, from a multipart form (field ``image``) or a raw image body."""
    from starlette.formparsers import MultiPartException, MultiPartParser

    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "multipart/form-data" and ctype not in IMAGE_CONTENT_TYPES:
        raise HTTPError(415, f"unsupported content type {ctype or 'none'!r}", "content-type",
                        "send multipart/form-data with a file field 'image', or the image "
                        "as the body with Content-Type " + " or ".join(IMAGE_CONTENT_TYPES))
    body = await _read_body(request.stream(), request.headers.get("content-length"), limit)
    fields = _fields(request.query_params.multi_items())
    if ctype != "multipart/form-data":
        return body, fields, ""
    parser = MultiPartParser(request.headers, _once(body), max_files=1,
                             max_fields=len(QUERY_SETTINGS) + len(_QUERY_FIELDS),
                             max_part_size=limit)
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise HTTPError(400, f"malformed multipart form: {exc.message}", "body") from None
    upload = None
    texts = []
    for key, value in form.multi_items():
        if isinstance(value, str):
            texts.append((key, value))
        elif key == "image" and upload is None:
            upload = value
        else:
            raise HTTPError(422, f"unexpected file field {key!r}", key,
                            "send one image, in the field 'image'")
    fields.update(_fields(texts))  # a form field overrides the query string's
    if upload is None:
        raise HTTPError(400, "the form has no file field 'image'", "image")
    return await upload.read(), fields, upload.filename or ""


def _split_fields(fields: dict[str, str], filename: str
                  ) -> tuple[str, float | None, dict[str, Any]]:
    """name, timestamp_s and the checked settings of a request (HTTPError 422 if bad)."""
    from reloc.io.names import timestamp_from_name

    name = fields.pop("name", filename)
    timestamp_s = None
    if "timestamp" in fields:
        text = fields.pop("timestamp")
        try:
            timestamp_s = float(text)
        except ValueError:
            raise HTTPError(422, f"{text!r} is not a number", "timestamp") from None
        if not math.isfinite(timestamp_s):
            raise HTTPError(422, f"{text!r} is not a finite number", "timestamp")
    elif name:
        timestamp_s = timestamp_from_name(name)
    try:
        settings = parse_settings(fields)
    except SettingError as exc:
        raise HTTPError(422, exc.message, exc.name) from None
    return name, timestamp_s, settings


def create_app(service: Service, routers: Iterable[Any] = ()) -> Any:
    """The FastAPI application of ``service`` (the lifespan starts loading its map), with
    the endpoints of ``routers`` (``fastapi.APIRouter``) besides its own, behind the token
    check and the access log.

    Its OpenAPI document (``/openapi.json``) is FastAPI's for the routes, completed by
    ``reloc.service.openapi`` (every status with its schema; see there how an endpoint
    declares its own). ``/docs`` (Swagger UI) and ``/redoc`` load their scripts from
    this server (the ``fastapi-offline`` package ships them), not from a CDN, so they
    work on a robot without internet."""
    import contextlib

    from fastapi import Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse, Response
    from fastapi_offline import FastAPIOffline
    from starlette.exceptions import HTTPException as StarletteHTTPException

    from reloc import __version__

    @contextlib.asynccontextmanager
    async def lifespan(app):
        service.start()
        yield
        service.close()

    app = FastAPIOffline(title="reloc", version=__version__, lifespan=lifespan,
                         static_url="/docs-assets",
                         description="Camera relocalization against a reloc map: POST an "
                                     "image to /v1/localize, get its pose.")

    def error_response(exc: HTTPError) -> Response:
        return JSONResponse(exc.body, status_code=exc.status, headers=exc.headers)

    # refusals of the framework (404, 405, a typed parameter's 422) in the error schema too
    @app.exception_handler(StarletteHTTPException)
    async def http_exception(request, exc):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # every method of the path, not only its first route's
            methods = set()
            for route in app.routes:
                regex = getattr(route, "path_regex", None)
                if regex is not None and regex.match(request.url.path):
                    methods |= set(getattr(route, "methods", None) or ())
            if methods:
                headers["Allow"] = ", ".join(sorted(methods))
        return error_response(HTTPError(exc.status_code, str(exc.detail), request.url.path,
                                        headers=headers))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request, exc):
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ())[1:]) or request.url.path
        return error_response(HTTPError(422, first.get("msg", "invalid request"), where))

    def not_ready() -> HTTPError:
        what = "the map could not be loaded" if service.load_error else "the map is loading"
        return HTTPError(503, what, str(service.map_path), "retry later",
                         headers={"Retry-After": str(service.config.retry_after_s)})

    @app.get(f"{API_PREFIX}/health", summary="ready (200) once the map is loaded, else 503",
             responses={200: {"description": "every worker has loaded the map",
                              "content": {"application/json": {
                                  "schema": openapi.schema_ref("Health")}}},
                        503: {"description": "loading, a worker being replaced, or the map "
                                             "could not be loaded ('failed', with 'error')",
                              "content": {"application/json": {
                                  "schema": openapi.schema_ref("Health")}}}})
    async def health():
        status, body = service.health()
        return JSONResponse(body, status_code=status)

    @app.get(f"{API_PREFIX}/map", summary="the map, as reloc info --json",
             responses=openapi.responses(openapi.schema_ref("MapInfo"), 503, descriptions={
                 503: "the map is loading or could not be loaded"}))
    async def map_info():
        if not service.ready:
            return error_response(not_ready())
        return JSONResponse(service.map_info)

    async def localize(request):
        try:
            if not service.ready:
                raise not_ready()
            data, fields, filename = await _parse_request(request,
                                                          service.config.max_body_bytes)
            name, timestamp_s, settings = _split_fields(fields, filename)
            line = await service.submit(data, name, timestamp_s, settings)
        except HTTPError as exc:
            return error_response(exc)
        except Exception as exc:  # noqa: BLE001 - a bug: answered and logged, workers live on
            logger.exception("internal error in POST /v1/localize")
            return JSONResponse({"error": f"internal error: {type(exc).__name__}: {exc}",
                                 "where": None}, status_code=500)
        return Response(line, media_type="application/json")

    # (FastAPI injects by annotation; with postponed annotations a local name is not found)
    localize.__annotations__["request"] = Request
    app.post(f"{API_PREFIX}/localize", openapi_extra=openapi.localize_request(),
             summary="localize one image: the JSON of reloc query --json",
             responses=openapi.responses(openapi.schema_ref("Localization"),
                                         400, 413, 415, 422, 503, 504,
                                         ok_description="localized, or no match (the "
                                                        "reason in 'reason')"))(localize)
    from reloc.service.track import add_track_routes  # POST/DELETE /v1/track/{session}
    add_track_routes(app, service, _parse_request, _split_fields, error_response, not_ready)
    for router in routers:
        app.include_router(router)

    fastapi_openapi = app.openapi  # FastAPI's, cached in app.openapi_schema

    def document() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = openapi.finish(fastapi_openapi(),
                                                token_required=service.config.token is not None)
        return app.openapi_schema

    app.openapi = document
    return _guard(app, service.config.token)


def _guard(app: Any, token: str | None) -> Any:
    """ASGI wrapper: the bearer token check (401) and one JSON access-log line per request
    (method, path, status, latency_ms, client)."""

    async def send_json(send, status: int, body: dict, headers: dict[str, str]) -> None:
        payload = json.dumps(body).encode()
        raw = [(b"content-type", b"application/json"),
               (b"content-length", str(len(payload)).encode())]
        raw += [(k.lower().encode(), v.encode()) for k, v in headers.items()]
        await send({"type": "http.response.start", "status": status, "headers": raw})
        await send({"type": "http.response.body", "body": payload})

    async def guarded(scope, receive, send):
        if scope["type"] != "http":
            return await app(scope, receive, send)
        t0 = time.perf_counter()
        status = {"code": 500}

        async def send_logged(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                       for k, v in scope.get("headers", [])}
            if token is not None and not _bearer_ok(headers.get("authorization"), token):
                await send_json(send_logged, 401, {"error": "missing or wrong bearer token",
                                                   "where": "authorization"},
                                {"WWW-Authenticate": "Bearer"})
            else:
                await app(scope, receive, send_logged)
        finally:
            client = scope.get("client")
            access_logger.info(json.dumps({
                "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "method": scope.get("method"), "path": scope.get("path"),
                "status": status["code"],
                "latency_ms": round((time.perf_counter() - t0) * 1e3, 3),
                "client": f"{client[0]}:{client[1]}" if client else None}))

    return guarded


def run_server(load: Callable[[], Any], map_path: str | Path, config: ServeConfig, *,
               host: str = "127.0.0.1", port: int = 8765, certfile: str | Path | None = None,
               keyfile: str | Path | None = None) -> int | None:
    """Serve until SIGINT/SIGTERM (uvicorn's graceful shutdown: the listening socket is
    closed, requests in flight are answered). Raises the map's load error, if any.

    Returns the signal that stopped the server (None: it stopped for another reason).
    uvicorn raises that signal again once it has shut down, so with the default handlers
    a SIGINT ends in ``KeyboardInterrupt`` before this returns; but a process started with
    SIGINT ignored (a background job of a non-interactive shell) is still stopped by it
    and returns here, and the caller tells how it ended (``reloc serve``: exit 130)."""
    import uvicorn

    class _Server(uvicorn.Server):
        stop_signal: int | None = None

        def handle_exit(self, sig: int, frame: Any) -> None:
            if self.stop_signal is None:
                self.stop_signal = sig
            super().handle_exit(sig, frame)

    holder: dict[str, Any] = {}

    def stop(_exc: BaseException) -> None:
        holder["server"].should_exit = True

    service = Service(load, map_path, config, on_load_error=stop)
    uv_config = uvicorn.Config(create_app(service), host=host, port=port, log_config=None,
                               access_log=False, lifespan="on", server_header=False,
                               ssl_certfile=None if certfile is None else str(certfile),
                               ssl_keyfile=None if keyfile is None else str(keyfile))
    server = holder["server"] = _Server(uv_config)
    server.run()
    if service.load_error is not None:
        raise service.load_error
    return server.stop_signal
