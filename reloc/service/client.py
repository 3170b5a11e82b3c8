"""A client of ``reloc serve`` (standard library only: ``urllib``), for programs and
``reloc query --server URL``.

``ServiceClient.localize`` sends one image and returns the answer as the dict of
``Localization.to_dict()`` (the service answers with exactly that JSON). A refusal
(4xx/5xx ``{"error", "where", "hint"}``) or an unreachable service raises
``reloc.core.errors.ServiceError`` carrying the service's message, ``where`` and the HTTP
status, so a bad image reads the same as in a local query.
"""

from __future__ import annotations

import json
import ssl
import urllib.error
import urllib.parse
import urllib.request
import uuid
from pathlib import Path
from typing import Any

from reloc.core.errors import ServiceError
from reloc.io.images import read_image_bytes

DEFAULT_TIMEOUT_S = 60.0


def _multipart(fields: dict[str, str], image: bytes, filename: str) -> tuple[bytes, str]:
    """A multipart/form-data body (the text fields and the file field ``image``) and its
    Content-Type."""
    boundary = uuid.uuid4().hex
    parts = []
    for key, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{key}"\r\n\r\n'
                     f"{value}\r\n".encode())
    safe_name = filename.replace('"', "%22").replace("\r", "").replace("\n", "")
    parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="image"; '
                 f'filename="{safe_name}"\r\nContent-Type: application/octet-stream\r\n\r\n'
                 .encode() + image + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def _field(value: Any) -> str:
    return ("true" if value else "false") if isinstance(value, bool) else str(value)


class ServiceClient:
    """Talks to one ``reloc serve`` at ``url`` (``http://host:port`` or ``https://...``).

    token: the service's bearer token; cafile: a CA bundle (PEM) to check an HTTPS
    service's certificate with (e.g. a self-signed one); timeout_s: per request."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = DEFAULT_TIMEOUT_S,
                 cafile: str | Path | None = None):
        parsed = urllib.parse.urlsplit(url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ServiceError(f"not an http(s) URL: {url!r}", where="--server",
                               hint="e.g. http://127.0.0.1:8765")
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        self._ssl = (ssl.create_default_context(cafile=str(cafile))
                     if parsed.scheme == "https" else None)

    def _request(self, method: str, path: str, body: bytes | None = None,
                 content_type: str | None = None) -> dict[str, Any]:
        req = urllib.request.Request(self.url + path, data=body, method=method)
        if content_type:
            req.add_header("Content-Type", content_type)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s, context=self._ssl) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as exc:
            raise self._refusal(exc) from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ServiceError(f"cannot reach the service: {reason}", where=self.url,
                               hint="is reloc serve running there?") from None

    def _refusal(self, exc: urllib.error.HTTPError) -> ServiceError:
        try:
            body = json.loads(exc.read())
            message, where, hint = body["error"], body.get("where"), body.get("hint")
        except (ValueError, KeyError, TypeError, OSError):
            message, where, hint = f"HTTP {exc.code} {exc.reason}", self.url, None
        if exc.code == 503 and not hint:
            hint = "retry later"
        return ServiceError(message, where=where, hint=hint, status=exc.code)

    def health(self) -> dict[str, Any]:
        """``GET /v1/health`` (raises ServiceError with status 503 while the map loads)."""
        return self._request("GET", "/v1/health")

    def map_info(self) -> dict[str, Any]:
        """``GET /v1/map``: what ``reloc info --json`` says about the service's map."""
        return self._request("GET", "/v1/map")

    def localize(self, image: bytes | str | Path, *, name: str | None = None,
                 timestamp_s: float | None = None,
                 settings: dict[str, Any] | None = None) -> dict[str, Any]:
        """Localize one image: encoded bytes (PNG, JPEG, ...) or a file path.

        name: echoed as ``image`` in the answer (default: the path); timestamp_s: the
        query's time (default: from the name, as ``reloc query``); settings: names of
        ``reloc.localization.settings.QUERY_SETTINGS``. Returns ``Localization.to_dict()``."""
        if not isinstance(image, bytes):
            name = str(image) if name is None else name
            image = read_image_bytes(image)
        fields = {k: _field(v) for k, v in (settings or {}).items()}
        if name:
            fields["name"] = name
        if timestamp_s is not None:
            fields["timestamp"] = repr(float(timestamp_s))
        body, ctype = _multipart(fields, image, Path(name).name if name else "image")
        return self._request("POST", "/v1/localize", body, ctype)
