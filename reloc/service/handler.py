"""What the app and the worker pool share: the error answer (``HTTPError``) and one
query's work in a worker (``localize_bytes``: decode, apply the request's settings,
localize, the JSON line)."""

from __future__ import annotations

from typing import Any

from reloc.core.errors import ImageError, ImageSizeError, RelocError


class HTTPError(Exception):
    """An answer other than 200: status, the JSON error body and extra headers."""

    def __init__(self, status: int, error: str, where: str | None = None,
                 hint: str | None = None, headers: dict[str, str] | None = None):
        super().__init__(error)
        self.status, self.headers = status, headers or {}
        self.body: dict[str, Any] = {"error": error, "where": where}
        if hint:
            self.body["hint"] = hint

    @classmethod
    def from_reloc(cls, status: int, exc: RelocError) -> HTTPError:
        return cls(status, exc.message, exc.where, exc.hint)


def camera_hint(localizer: Any) -> str:
    """What a client sending an image of the wrong size is told: the size the server's
    camera takes, and that the camera was fixed when the server started."""
    cam = localizer.camera
    data = getattr(localizer, "data", None)
    whose = "the map's camera" if data is not None and cam == data.camera else "--camera"
    return (f"this server was started with {whose} {cam.name!r}, which takes "
            f"{cam.width}x{cam.height} images: send images of that camera at that size")


def localize_bytes(localizer: Any, data: bytes, name: str, timestamp_s: float | None,
                   settings: dict[str, Any]) -> str:
    """One query (in a worker): decode, localize, the JSON line. Raises HTTPError."""
    from reloc.io.images import decode_gray
    from reloc.localization.localize import QueryInput
    from reloc.localization.settings import apply_settings

    cam = localizer.camera
    try:
        image = decode_gray(data, (cam.width, cam.height), where=name or "image")
    except ImageSizeError as exc:
        # "pass --camera" is advice for a local query: a client cannot choose the camera
        raise HTTPError(422, exc.message, exc.where, camera_hint(localizer)) from None
    except ImageError as exc:
        raise HTTPError.from_reloc(400, exc) from None
    if settings:
        try:
            config = apply_settings(localizer.config, settings)
        except ValueError as exc:  # a combination LocalizeConfig refuses
            raise HTTPError(422, str(exc), "settings") from None
        localizer = localizer.with_config(config)
    result = localizer.localize(QueryInput(image, name=name, timestamp_s=timestamp_s))
    return result.to_json()
