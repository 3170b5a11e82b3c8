"""Timestamps in file names (TUM RGB-D names its frames by their time of capture)."""

from __future__ import annotations

import re
from pathlib import Path

_STAMP = re.compile(r"(\d+\.\d+)")


def timestamp_from_name(path: str | Path) -> float | None:
    """The TUM timestamp in a file name like ``1305031102.175304.png``, or None."""
    m = _STAMP.search(Path(path).name)
    return float(m.group(1)) if m else None
