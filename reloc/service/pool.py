"""Where the queries of ``reloc serve`` run: worker processes, or threads in the server.

``ProcessPool`` (``--workers N``, N > 1): N spawned processes, each loading the map
once with the same ``load`` (the HDF5 arrays memory-mapped, so their pages are shared
through the page cache; each holds its own retrieval index). The server process keeps
only HTTP, admission and logs; a query crosses a pipe as the image bytes and settings,
and comes back as the JSON line. The GIL-bound parts of a query (numpy glue, Python)
then run side by side instead of contending with each other and the event loop. A
thread per worker hands it one query at a time; a worker that dies fails the query it
held (503) and is replaced. Spawn, not fork: forking a process whose OpenCV/OpenMP
threads have run can deadlock. ``ThreadPool`` (N = 1, ``--in-process``): the query in a
thread of the server process, around one ``Localizer``. Both answer ``submit`` with a
``concurrent.futures.Future`` of the JSON line (or ``reloc.service.handler.HTTPError``).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

from reloc.core.errors import RelocError
from reloc.service.handler import HTTPError, localize_bytes

logger = logging.getLogger(__name__)

STOP_TIMEOUT_S = 30.0  # a worker asked to stop that is still there after this is killed
WATCH_S = 0.5  # an idle worker's thread checks this often that its process lives


def worker_threads_init(workers: int) -> None:
    """faiss and OpenCV threads of a worker: the cores shared among the workers (OpenMP
    keeps the count per thread, and a thread started outside OpenMP gets all cores).
    With several workers OpenCV runs single-threaded too: the requests, not one
    request's pixels, are what runs side by side."""
    import cv2

    from reloc.retrieval.index import set_num_threads, use_default_threads

    n = use_default_threads()
    if workers > 1:
        set_num_threads(max(1, n // workers))
        cv2.setNumThreads(1)


class _Loaded:
    """What the pools share: the map description, load time and error, readiness."""

    def __init__(self, workers: int, on_load_error: Callable[[BaseException], None] | None):
        self.workers = workers
        self.map_info: dict[str, Any] | None = None
        self.load_s: float | None = None
        self.load_error: BaseException | None = None
        self.started = False  # every worker was ready once: queries are accepted
        self._on_load_error = on_load_error

    def _failed(self, exc: BaseException) -> None:
        if self.load_error is None:
            self.load_error = exc
            logger.error("cannot load the map: %s", exc)
            if self._on_load_error is not None:
                self._on_load_error(exc)


class ThreadPool(_Loaded):
    """The query in one of ``workers`` threads of this process, around one Localizer."""

    mode = "threads"

    def __init__(self, load: Callable[[], Any], map_path: Path, workers: int,
                 on_load_error: Callable[[BaseException], None] | None = None):
        super().__init__(workers, on_load_error)
        self._load, self._map_path = load, map_path
        self.localizer: Any = None
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="reloc-serve",
                                        initializer=worker_threads_init, initargs=(workers,))

    def start(self) -> None:
        threading.Thread(target=self._load_map, name="reloc-serve-load", daemon=True).start()

    def _load_map(self) -> None:
        from reloc.mapfile.mapdb import describe_map

        t0 = time.perf_counter()
        try:
            localizer = self._load()
            self.map_info = describe_map(localizer.data, self._map_path)
        except BaseException as exc:  # noqa: BLE001 - reported through health and the CLI
            self._failed(exc)
            return
        self.load_s = time.perf_counter() - t0
        self.localizer = localizer
        self.started = True  # last: it means ready
        logger.info("map %s loaded in %.2f s; %d worker threads", self._map_path,
                    self.load_s, self.workers)

    @property
    def n_ready(self) -> int:
        return self.workers if self.started else 0

    def pids(self) -> list[int]:
        return []

    def submit(self, *query: Any) -> Future:
        """RuntimeError once closed."""

        return self._pool.submit(localize_bytes, self.localizer, *query)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _worker_main(load: Callable[[], Any], conn: Any, map_path: Path, workers: int) -> None:
    """A worker process: load the map, say so, then answer queries until told to stop
    (None) or the server is gone (the pipe closes)."""
    # the server handles Ctrl-C and SIGTERM (sent to the whole process group or
    # cgroup) and stops its workers once the requests in flight are answered
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    t0 = time.perf_counter()
    try:
        worker_threads_init(workers)
        from reloc.mapfile.mapdb import describe_map

        localizer = load()
        info = describe_map(localizer.data, map_path)
        ready: tuple = ("ready", os.getpid(), info, time.perf_counter() - t0)
    except BaseException as exc:  # noqa: BLE001 - sent to the server, which stops
        ready = ("failed", _picklable(exc))
    try:
        conn.send(ready)
    except OSError:  # the server is gone
        return
    while ready[0] == "ready":
        try:
            query = conn.recv()
        except (EOFError, OSError):
            return
        if query is None:
            return
        try:
            reply: tuple = ("ok", localize_bytes(localizer, *query))
        except HTTPError as exc:
            reply = ("http", exc.status, exc.body, exc.headers)
        except Exception as exc:  # noqa: BLE001 - a bug: answered (500), logged by the server
            reply = ("error", f"{type(exc).__name__}: {exc}", traceback.format_exc())
        try:
            conn.send(reply)
        except OSError:
            return


def _picklable(exc: BaseException) -> BaseException:
    try:
        return pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001
        return RelocError(f"{type(exc).__name__}: {exc}")


class _Worker:
    """One worker process and the pipe to it, as seen by its thread in the server."""

    def __init__(self, ctx: Any, load: Callable[[], Any], map_path: Path, workers: int,
                 k: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(load, child, map_path, workers),
                                name=f"reloc-serve-worker-{k}", daemon=True)
        self.proc.start()
        child.close()
        self.pid: int | None = None

    def receive(self) -> tuple | None:
        """The worker's next message, or None if it died first."""
        ready = wait([self.conn, self.proc.sentinel])
        if self.conn in ready or self.conn.poll():
            try:
                return self.conn.recv()
            except (EOFError, OSError):
                pass
        return None

    def died(self) -> str:
        self.proc.join(5)
        code = self.proc.exitcode
        how = (f"killed by signal {-code}" if code is not None and code < 0
               else f"exit code {code}")
        return f"worker process {self.proc.pid} died ({how})"

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except OSError:
            pass
        self.proc.join(STOP_TIMEOUT_S)
        if self.proc.is_alive():
            logger.warning("worker process %d did not stop: killed", self.proc.pid)
            self.proc.kill()
            self.proc.join(5)
        self.conn.close()


class ProcessPool(_Loaded):
    """``workers`` spawned processes, each with the map loaded by ``load`` (picklable:
    a module-level function or a ``functools.partial`` of one)."""

    mode = "processes"

    def __init__(self, load: Callable[[], Any], map_path: Path, workers: int,
                 on_load_error: Callable[[BaseException], None] | None = None):
        super().__init__(workers, on_load_error)
        self._load, self._map_path = load, map_path
        self._ctx = multiprocessing.get_context("spawn")
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._ready: dict[int, int] = {}  # worker slot -> pid of its ready process
        self._threads: list[threading.Thread] = []
        self._closed = False

    def start(self) -> None:
        self._t0 = time.perf_counter()
        for k in range(self.workers):
            t = threading.Thread(target=self._run, args=(k,), name=f"reloc-serve-worker-{k}",
                                 daemon=True)
            t.start()
            self._threads.append(t)

    @property
    def n_ready(self) -> int:
        return len(self._ready)

    def pids(self) -> list[int]:
        """Process ids of the ready workers, by slot."""
        with self._lock:
            return [self._ready[k] for k in sorted(self._ready)]

    def submit(self, *query: Any) -> Future:
        """RuntimeError once closed."""
        if self._closed:
            raise RuntimeError("the pool is closed")
        fut: Future = Future()
        self._jobs.put((fut, query))
        return fut

    def close(self) -> None:
        """Stop taking queries; the worker threads answer what is queued, stop their
        processes and end (the processes are gone when this returns)."""
        self._closed = True
        for _ in self._threads:
            self._jobs.put(None)
        for t in self._threads:
            t.join()

    # ----------------------------------------------------------- one worker slot

    def _spawn(self, k: int) -> _Worker | None:
        """A ready worker in slot ``k``, or None if it could not load the map (the
        pool's load error is set then: the server stops)."""
        worker = _Worker(self._ctx, self._load, self._map_path, self.workers, k)
        message = worker.receive()
        if message is None or message[0] != "ready":
            exc = (message[1] if message is not None
                   else RelocError(f"{worker.died()} while loading the map"))
            worker.stop()
            self._failed(exc)
            return None
        _, worker.pid, info, load_s = message
        with self._lock:
            self._ready[k] = worker.pid
            if self.map_info is None:
                self.map_info = info
            pids = sorted(self._ready.values())
            all_ready = len(pids) == self.workers and not self.started
            if all_ready:
                self.load_s = time.perf_counter() - self._t0
                self.started = True
        if all_ready:
            logger.info("%d worker processes ready in %.2f s (pids %s)", self.workers,
                        self.load_s, " ".join(map(str, pids)))
        logger.debug("worker %d (pid %d) loaded the map in %.2f s", k, worker.pid, load_s)
        return worker

    def _run(self, k: int) -> None:
        worker = self._spawn(k)
        while worker is not None:
            try:
                job = self._jobs.get(timeout=WATCH_S)
            except queue.Empty:  # idle: is the process still there?
                if not worker.proc.is_alive():
                    worker = self._replace(k, worker, "while idle")
                continue
            if job is None:
                worker.stop()
                return
            if not worker.proc.is_alive():  # died since: the query goes to a live worker
                self._jobs.put(job)
                worker = self._replace(k, worker, "while idle")
                continue
            fut, query = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                worker.conn.send(query)
                reply = worker.receive()
            except OSError:
                reply = None
            if reply is not None:
                _settle(fut, reply)
                continue
            # the process died with the query: fail it clearly, and replace the process
            why = worker.died()

            fut.set_exception(HTTPError(503, f"{why} while answering this request",
                                        "/v1/localize", "retry: the worker is replaced",
                                        headers={"Retry-After": "1"}))
            worker = self._replace(k, worker, "during a query")
        # no worker: the map could not be loaded (the server stops), or the pool is
        # closing; refuse the queries that reach this slot

        while True:
            job = self._jobs.get()
            if job is None:
                return
            job[0].set_exception(HTTPError(503, "no worker process: the map could not be "
                                           "loaded", str(self._map_path)))

    def _replace(self, k: int, worker: _Worker, when: str) -> _Worker | None:
        """A new process in slot ``k`` for ``worker``, which died (None when closing)."""
        with self._lock:
            self._ready.pop(k, None)
        logger.error("%s %s; starting a replacement", worker.died(), when)
        worker.conn.close()
        return None if self._closed else self._spawn(k)


def _settle(fut: Future, reply: tuple) -> None:

    kind = reply[0]
    if kind == "ok":
        fut.set_result(reply[1])
    elif kind == "http":
        exc = HTTPError(reply[1], reply[2]["error"], reply[2].get("where"),
                        reply[2].get("hint"), headers=reply[3])
        fut.set_exception(exc)
    else:
        logger.error("internal error in a worker process:\n%s", reply[2])
        fut.set_exception(RuntimeError(f"in a worker process: {reply[1]}"))
