"""reloc: relocalization and place recognition against an ORB map of a TUM RGB-D sequence."""

import logging

from reloc._version import __version__
from reloc.errors import (
    CameraError,
    EvaluationError,
    FormatError,
    ImageError,
    MapError,
    RelocError,
    SequenceError,
)

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "__version__",
    "RelocError",
    "FormatError",
    "SequenceError",
    "ImageError",
    "CameraError",
    "MapError",
    "EvaluationError",
]
