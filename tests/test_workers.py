"""The query's worker pool (reloc.workers)."""

from __future__ import annotations

import threading

import pytest

from reloc.workers import background


def test_background_runs_in_a_pool_thread_and_delivers_errors():
    assert background(lambda: threading.current_thread().name).result().startswith(
        "reloc-worker")
    with pytest.raises(ZeroDivisionError):
        background(lambda: 1 / 0).result()


def test_work_submitted_from_the_pool_runs_inline_instead_of_deadlocking():
    def nested(depth: int) -> int:  # every pool thread waits for more pool work
        if depth == 0:
            return 0
        futures = [background(nested, depth - 1) for _ in range(8)]
        return 1 + sum(f.result(timeout=10) for f in futures)

    assert background(nested, 2).result(timeout=30) == 1 + 8 * (1 + 0)
