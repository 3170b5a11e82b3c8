"""Background threads for the work one query can overlap (OpenCV, faiss and most of
numpy release the GIL while they compute).

One pool per process, one thread per core, created on first use (nothing at import
time). Work submitted here must not itself wait for this pool.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

T = TypeVar("T")

_POOL: ThreadPoolExecutor | None = None
_LOCK = threading.Lock()


def background(fn: Callable[..., T], *args: Any, **kwargs: Any) -> Future[T]:
    """Run ``fn(*args, **kwargs)`` in the process' worker pool."""
    global _POOL
    with _LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=os.cpu_count() or 1,
                                       thread_name_prefix="reloc-worker")
    return _POOL.submit(fn, *args, **kwargs)
