"""The stages of a query and a stopwatch that adds up their times (``timings_ms``)."""

from __future__ import annotations

import time

STAGES = ("extract", "retrieve", "match", "verify", "pose")


class Stopwatch:
    """Adds up the time of the pipeline stages (``STAGES``) for ``timings_ms``."""

    def __init__(self) -> None:
        self.t0 = self.last = time.perf_counter()
        self.ms = {k: 0.0 for k in STAGES}

    def lap(self, stage: str) -> None:
        """Add the time since the last lap (or the start) to ``stage``."""
        now = time.perf_counter()
        self.ms[stage] += (now - self.last) * 1e3
        self.last = now

    def timings(self) -> dict[str, float]:
        """The stages' times and the ``total`` since the start, milliseconds."""
        return {**self.ms, "total": (time.perf_counter() - self.t0) * 1e3}
