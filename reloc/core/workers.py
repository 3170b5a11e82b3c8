"""Background threads for the work one query can overlap (OpenCV, faiss and most of
numpy release the GIL while they compute).

One pool per process, one thread per usable core (``usable_cores``), created on first
use (nothing at import time). Work submitted from a pool thread runs in that thread.
"""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")

_PREFIX = "reloc-worker"
_POOL: ThreadPoolExecutor | None = None
_LOCK = threading.Lock()


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, which ``os.cpu_count`` ignores):
    the thread and process budget of every pool reloc makes."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def background(fn: Callable[..., T], *args: Any, **kwargs: Any) -> Future[T]:
    """Run ``fn(*args, **kwargs)`` in the process' worker pool; called from one of the
    pool's own threads, run it at once in that thread (a pool thread waiting for the
    pool could wait for ever)."""
    global _POOL
    if in_worker_thread():
        done: Future[T] = Future()
        try:
            done.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # delivered by .result(), as from the pool
            done.set_exception(exc)
        return done
    with _LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=usable_cores(),
                                       thread_name_prefix=_PREFIX)
    return _POOL.submit(fn, *args, **kwargs)


def in_worker_thread() -> bool:
    """Whether the calling thread is one of the pool's (where ``background`` runs work
    at once)."""
    return threading.current_thread().name.startswith(_PREFIX)


def run_shared(fn: Callable[[int, int], Any], n: int, parts: int = 2) -> None:
    """``fn(lo, hi)`` over ``parts`` consecutive ranges covering range(n), taken in turn
    by this thread and one pool thread; a pool thread that is not free before this one
    is done takes none (this thread does not wait for it). ``fn`` must treat its ranges
    independently (e.g. fill its own rows of preallocated outputs). From a pool thread,
    or with one part, ``fn(0, n)`` runs here."""
    if parts <= 1 or n < parts or in_worker_thread():
        fn(0, n)
        return
    cuts = [n * i // parts for i in range(parts + 1)]
    todo = itertools.count()  # next(): atomic under the GIL

    def take() -> None:
        while (i := next(todo)) < parts:
            fn(cuts[i], cuts[i + 1])

    helper = background(take)
    take()
    if not helper.cancel():  # started: it may hold a range
        helper.result()
