"""Tracking sessions of ``reloc serve``: ``POST /v1/track/{session}`` takes one frame of a
camera stream per request and answers its ``TrackedFrame`` (the ``frames.jsonl`` object of
``reloc track``, plus ``session``); ``DELETE /v1/track/{session}`` ends a session.

A session is a ``reloc.localization.tracker.Tracker`` (its motion model and last pose)
kept in the server process, created by the first frame that names it; its frames are
tracked one at a time in the order they arrive (a client sends them in time order). A
session idle for ``ttl_s`` is forgotten (its next frame starts a new one: relocalized).
At most ``max_sessions`` live at once (more: 503). The map is the service's: the thread
pool's Localizer, or with worker processes one loaded in the server process on the first
tracking request. Requests count against the service's admission like ``/v1/localize``.
"""

from __future__ import annotations

import asyncio
import json
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from reloc.service.handler import HTTPError

SESSION_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
DEFAULT_TTL_S = 60.0
DEFAULT_MAX_SESSIONS = 64


@dataclass
class _Session:
    tracker: Any
    last_used: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    n_frames: int = 0


class TrackSessions:
    """The live sessions (see the module docstring); thread-safe."""

    def __init__(self, localizer: Callable[[], Any], ttl_s: float = DEFAULT_TTL_S,
                 max_sessions: int = DEFAULT_MAX_SESSIONS,
                 clock: Callable[[], float] = time.monotonic):
        self._localizer, self.ttl_s, self.max_sessions = localizer, ttl_s, max_sessions
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: dict[str, _Session] = {}

    def expire(self) -> list[str]:
        """Forget the sessions idle for ``ttl_s`` (not those tracking a frame); their ids."""
        now = self._clock()
        with self._lock:
            old = [k for k, s in self._sessions.items()
                   if now - s.last_used > self.ttl_s and not s.lock.locked()]
            for k in old:
                del self._sessions[k]
        return old

    def __len__(self) -> int:
        return len(self._sessions)

    def get(self, session: str) -> _Session:
        """The session, created if new (HTTPError 503 beyond ``max_sessions``)."""
        from reloc.localization.tracker import Tracker

        self.expire()
        with self._lock:
            s = self._sessions.get(session)
            if s is None:
                if len(self._sessions) >= self.max_sessions:
                    raise HTTPError(503, f"{self.max_sessions} tracking sessions are open",
                                    f"/v1/track/{session}", "end one (DELETE) or retry "
                                    f"after {self.ttl_s:g} s idle", headers={"Retry-After": "1"})
                s = self._sessions[session] = _Session(Tracker(self._localizer()),
                                                       self._clock())
            s.last_used = self._clock()
            return s

    def end(self, session: str) -> bool:
        with self._lock:
            return self._sessions.pop(session, None) is not None

    def track(self, session: str, data: bytes, name: str, timestamp_s: float | None) -> str:
        """One frame of a session (in a worker thread): decode, track, the JSON line."""
        from reloc.core.errors import ImageError, ImageSizeError
        from reloc.io.images import decode_gray
        from reloc.localization.localize import QueryInput

        s = self.get(session)
        cam = s.tracker.localizer.camera
        try:
            image = decode_gray(data, (cam.width, cam.height), where=name or "image")
        except ImageSizeError as exc:
            raise HTTPError.from_reloc(422, exc) from None
        except ImageError as exc:
            raise HTTPError.from_reloc(400, exc) from None
        with s.lock:  # a session's frames one at a time
            out = s.tracker.track(QueryInput(image, name=name, timestamp_s=timestamp_s))
            s.n_frames += 1
            s.last_used = self._clock()
        return json.dumps({"session": session, **out.to_dict()})


def add_track_routes(app: Any, service: Any, parse_request: Callable, split_fields: Callable,
                     error_response: Callable, not_ready: Callable, *,
                     ttl_s: float = DEFAULT_TTL_S,
                     max_sessions: int = DEFAULT_MAX_SESSIONS) -> TrackSessions:
    """Register ``POST`` / ``DELETE /v1/track/{session}`` on the app of ``service``
    (``parse_request``, ``split_fields``, ``error_response``, ``not_ready``: the app's own
    helpers, so both endpoints read requests and answer errors alike)."""
    from fastapi import Request
    from fastapi.responses import JSONResponse, Response

    loaded: dict[str, Any] = {}
    load_lock = threading.Lock()

    def localizer() -> Any:
        own = getattr(service.pool, "localizer", None)
        if own is not None:
            return own
        with load_lock:
            if "localizer" not in loaded:
                loaded["localizer"] = service.load()
            return loaded["localizer"]

    sessions = TrackSessions(localizer, ttl_s=ttl_s, max_sessions=max_sessions)
    app.state.track_sessions = sessions

    def check_id(session: str) -> None:
        if not SESSION_ID.match(session):
            raise HTTPError(422, "a session id is 1-64 letters, digits, '_', '.' or '-'",
                            "session")

    async def track(session: str, request):
        try:
            check_id(session)
            if not service.ready:
                raise not_ready()
            data, fields, filename = await parse_request(request,
                                                         service.config.max_body_bytes)
            name, timestamp_s, settings = split_fields(fields, filename)
            if settings:
                raise HTTPError(422, "settings are not taken per frame by a tracking session",
                                next(iter(settings)), "use POST /v1/localize for them")
            if not service.admit():
                raise HTTPError(503, f"busy: {service.capacity} requests running or queued",
                                f"/v1/track/{session}", "retry later",
                                headers={"Retry-After": str(service.config.retry_after_s)})
            fut = asyncio.get_running_loop().run_in_executor(
                None, sessions.track, session, data, name, timestamp_s)
            fut.add_done_callback(lambda _f: service._release())  # when the frame is done
            try:
                line = await asyncio.wait_for(asyncio.shield(fut), service.config.timeout_s)
            except asyncio.TimeoutError:
                raise HTTPError(504, f"no answer within {service.config.timeout_s:g} s",
                                f"/v1/track/{session}") from None
        except HTTPError as exc:
            return error_response(exc)
        return Response(line, media_type="application/json")

    async def end(session: str):
        try:
            check_id(session)
            if not sessions.end(session):
                raise HTTPError(404, "no such tracking session", f"/v1/track/{session}")
        except HTTPError as exc:
            return error_response(exc)
        return JSONResponse({"session": session, "ended": True})

    from reloc.service import openapi

    track.__annotations__["request"] = Request  # (as the app's localize: by annotation)
    app.post("/v1/track/{session}", summary="track one frame of a camera stream: the "
             "frames.jsonl object of reloc track", openapi_extra=openapi.track_request(),
             responses=openapi.responses(openapi.schema_ref("TrackedFrame"),
                                         400, 413, 415, 422, 503, 504))(track)
    app.delete("/v1/track/{session}", summary="end a tracking session",
               responses=openapi.responses(openapi.schema_ref("TrackEnded"), 404, 422))(end)
    return sessions
