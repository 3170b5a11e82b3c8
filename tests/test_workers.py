"""The query's worker pool (reloc.core.workers)."""

from __future__ import annotations

import threading

import pytest

from reloc.core.workers import background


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


def test_run_shared_covers_every_range_once_and_never_waits_for_a_busy_pool():
    import time

    from reloc.core.workers import run_shared

    def record(seen):
        def fn(lo, hi):
            with lock:
                seen.append((lo, hi, threading.current_thread().name))
        return fn

    lock = threading.Lock()
    for n, parts in ((10, 2), (7, 3), (1, 2), (5, 1)):
        seen = []
        run_shared(record(seen), n, parts)
        spans = sorted((lo, hi) for lo, hi, _ in seen)
        assert [i for lo, hi in spans for i in range(lo, hi)] == list(range(n))
    # every pool thread busy: this thread takes both ranges and returns without waiting
    release = threading.Event()
    blockers = [background(release.wait, 10) for _ in range(8)]
    seen = []
    t = time.perf_counter()
    run_shared(record(seen), 10, 2)
    assert time.perf_counter() - t < 1.0
    assert {name for *_, name in seen} == {threading.current_thread().name}
    release.set()
    for b in blockers:
        b.result(timeout=10)
    # from a pool thread: inline, in that thread
    seen = []
    background(run_shared, record(seen), 10, 2).result(timeout=10)
    assert len(seen) == 1 and seen[0][:2] == (0, 10) and seen[0][2].startswith("reloc-worker")
