"""The one exception hierarchy of reloc.

The library raises these; only the CLI turns them into a one-line message and
exit code 2. Each error carries an optional ``where`` (a file, a file:line or an
option) and an optional ``hint`` (what to do), so the CLI can print
``reloc: error: <where>: <what is wrong> (<what to do>)``.
"""

from __future__ import annotations


class RelocError(Exception):
    """Base class of every error reloc raises on purpose."""

    def __init__(self, message: str, where: object | None = None, hint: str | None = None):
        super().__init__(message)
        self.message = message
        self.where = None if where is None else str(where)
        self.hint = hint

    def __str__(self) -> str:
        text = self.message
        if self.where:
            text = f"{self.where}: {text}"
        if self.hint:
            text = f"{text} ({self.hint})"
        return text


class FormatError(RelocError):
    """A text file (TUM list, trajectory, camera YAML) is malformed."""


class SequenceError(RelocError):
    """A sequence folder is missing, empty, or its files do not fit together."""


class ImageError(RelocError):
    """An image or depth image cannot be read or does not fit the camera."""


class ImageSizeError(ImageError):
    """An image is readable but not of the size the camera model expects."""


class CameraError(RelocError):
    """A camera specification is unknown or invalid."""


class MapError(RelocError):
    """A map file is missing, unreadable, of an unsupported version or incomplete."""


class ServiceError(RelocError):
    """A reloc service cannot be reached or refused a request (``status``: the HTTP
    status, None without an answer)."""

    def __init__(self, message: str, where: object | None = None, hint: str | None = None,
                 status: int | None = None):
        super().__init__(message, where, hint)
        self.status = status


class EvaluationError(RelocError):
    """An evaluation cannot be run (no queries, no ground truth, ...)."""


class SchedulerError(RelocError):
    """A Dask scheduler cannot be used: dask missing, unreachable, or a worker lost."""


class PoseCheckError(MapError):
    """A map's poses, camera and depths do not agree: matched features between its frames
    do not reproject (``reloc.build.posecheck``); the message names the likely cause."""
