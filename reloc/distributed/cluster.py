"""Running reloc's work on a Dask cluster (``dask.distributed``; extra ``reloc[distributed]``).

``connect`` opens a client: an address (``tcp://host:8786``), ``local:N`` for a
``LocalCluster`` of N single-threaded worker processes, or an existing ``Client``; dask
is imported on first use. Tasks return a ``RelocError`` rather than raise it, and are
retried (``TASK_RETRIES``) only when their worker is lost; a task that still fails is a
``SchedulerError``, never a dropped result.

Build: ``extract`` runs ``reloc.features.frames.run_chunk`` (the local build's per-frame code, so
the same map) as one task per chunk of frames; the workers read the images at the paths
the client gives, or get their bytes from the client (``send_images``).

Query: ``ShardClient``'s workers load the shards (at the paths given; the client opens
none) and keep them loaded between tasks (``_LOCALIZERS``); a query's features go to
every shard, each returns its best answer, the one with most inliers wins.
"""

from __future__ import annotations

import contextlib
import os
import resource
import sys
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from reloc.core.errors import RelocError, SchedulerError
from reloc.localization.mapset import MapSet

ENV_SCHEDULER = "RELOC_SCHEDULER"
TASK_RETRIES = 2  # a task whose worker died runs again on another worker this many times
EXTRA_HINT = 'pip install "reloc[distributed]"'


def _dask():
    try:
        import distributed
    except ImportError:
        raise SchedulerError("--scheduler needs dask.distributed, which is not installed",
                             hint=EXTRA_HINT) from None
    return distributed


def resolve_scheduler(value: str | None) -> str | None:
    """The scheduler to use: ``value``, else ``$RELOC_SCHEDULER``, else None (local)."""
    return value or os.environ.get(ENV_SCHEDULER) or None


@contextlib.contextmanager
def connect(scheduler: Any) -> Iterator[Any]:
    """A ``distributed.Client`` for ``scheduler`` (an address, ``local:N`` or a Client,
    which is used as it is and left open)."""
    distributed = _dask()
    if isinstance(scheduler, distributed.Client):
        yield scheduler
        return
    text = str(scheduler)
    if text.startswith("local:"):
        try:
            n = int(text.split(":", 1)[1])
            if n < 1:
                raise ValueError
        except ValueError:
            raise SchedulerError(f"{text!r}: expected local:N with N >= 1 worker "
                                 "processes") from None
        with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cluster, \
                distributed.Client(cluster) as client:
            yield client
        return
    try:
        client = distributed.Client(text, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"cannot reach the Dask scheduler {text!r}: {exc}") from None
    with client:
        yield client


def n_workers(client: Any) -> int:
    return max(1, len(client.scheduler_info()["workers"]))


def peak_rss_bytes() -> int:
    """The peak resident memory of this process so far, bytes."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


def worker_peak_rss(client: Any) -> dict[str, int]:
    """Peak resident memory of every worker process, bytes, by worker address."""
    return {str(k): int(v) for k, v in client.run(peak_rss_bytes).items()}


def _returning_errors(fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` on a worker, a ``RelocError`` returned instead of raised: Dask would
    retry a raised one (``retries`` is meant for lost workers), and it is the answer."""
    try:
        return fn(*args)
    except RelocError as exc:
        return exc


def _raising_errors(value: Any) -> Any:
    if isinstance(value, RelocError):
        raise value
    return value


def _failed(exc: BaseException) -> SchedulerError:
    return SchedulerError(f"a Dask task failed after {TASK_RETRIES} retries: "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}",
                          hint="a worker died or ran out of memory; nothing was written")


# --------------------------------------------------------------------------- build


def _extract_task(root: Path, camera, orb, specs, blobs):
    import cv2

    from reloc.features.frames import run_chunk

    cv2.setNumThreads(1)  # one task per worker thread
    return run_chunk(root, camera, orb, specs, blobs)


def _read_blobs(root: Path, specs) -> list[tuple[bytes, bytes]]:
    from reloc.io.images import _read_bytes

    return [(_read_bytes(root / s.rgb).tobytes(), _read_bytes(root / s.depth).tobytes())
            for s in specs]


def extract(groups: list[tuple[Path, Any, list]], orb: Any, client: Any, *,
            send_images: bool = False, progress: Callable[[Iterable], Iterable] | None = None,
            chunks: Callable[[int, int], list[tuple[int, int]]],
            consume: Callable[[Iterable], Any] = list) -> Any:
    """``consume`` of the ``frame_arrays`` of every frame of every (root, camera, specs)
    group, in order, as they arrive, computed as Dask tasks over the chunks
    ``chunks(n_frames, n_workers)`` of each group. A
    ``reloc.RelocError`` of a frame is raised as it is; a task lost with its worker
    ``TASK_RETRIES`` times raises SchedulerError."""
    workers = n_workers(client)
    futures = []
    for root, cam, specs in groups:
        for a, b in chunks(len(specs), workers):
            blobs = _read_blobs(root, specs[a:b]) if send_images else None
            futures.append(client.submit(_returning_errors, _extract_task, root, cam, orb,
                                         specs[a:b], blobs, pure=False,
                                         retries=TASK_RETRIES))

    def results() -> Iterator:
        for fut in futures:
            yield from _raising_errors(fut.result())

    try:
        return consume((progress or (lambda it: it))(results()))
    except RelocError:
        raise
    except Exception as exc:  # KilledWorker, CommClosedError, ...
        raise _failed(exc) from exc
    finally:
        client.cancel(futures)


# --------------------------------------------------------------------------- query

# On a worker: the Localizers of the shards it was sent, by (path, retrieval mode), and
# their copies for other settings or query cameras, by (path, config, camera); kept
# between tasks (a copy shares the map's memory maps and the retrieval index)
_LOCALIZERS: dict[tuple, Any] = {}


def _shard_localizer(path: str, shard: str, config: Any, camera: Any = None) -> Any:
    import copy

    from reloc.localization.localize import load_localizer

    loc = _LOCALIZERS.get((path, config.retrieval))
    if loc is None:
        loc = _LOCALIZERS[(path, config.retrieval)] = load_localizer(path, config)
        loc.shard = shard
    camera = camera or loc.data.camera
    if config == loc.config and camera == loc.camera:
        return loc
    key = (path, config, camera)
    if key not in _LOCALIZERS:
        variant = copy.copy(loc)
        variant.config, variant.camera = config, camera
        _LOCALIZERS[key] = variant
    return _LOCALIZERS[key]


def _shard_catalog(path: str, shard: str, config: Any) -> Any:
    """Load a shard on this worker (integrity checked) and return its catalog."""
    from reloc.localization.mapset import catalog

    return catalog(_shard_localizer(path, shard, config).data)


def _shard_task(path: str, shard: str, config: Any, camera: Any, query: Any, feats: Any
                ) -> Any:
    """Stages 2-5 of a query on one shard (on a worker): its best answer."""
    from reloc.core.timing import Stopwatch

    loc = _shard_localizer(path, shard, config, camera)
    watch = Stopwatch()
    cands = loc.retrieve(feats)
    watch.lap("retrieve")
    return loc.conclude(query, feats, [(loc, c) for c in cands], watch)


def best_answer(answers: list) -> int:
    """Which shard's answer a distributed query gives: localized before not, then most
    inlier keypoints, then the earlier shard."""
    return min(range(len(answers)),
               key=lambda i: (not answers[i].localized, -answers[i].n_inliers, i))


class ShardClient(MapSet):
    """A map set whose shards are queried on Dask workers (module docstring).

    The shard files are opened by the workers only: shard i is loaded (and its integrity
    checked) on worker i mod W when the set is created, and sent there first (to another
    worker if that one is lost). This process holds the shards' catalogs (frames, no
    features; ``reloc.localization.mapset.catalog``) and extracts the queries' features."""

    def __init__(self, paths: list[Path], client: Any, config: Any = None,
                 camera: Any = None, path: Path | None = None):
        from reloc.localization.localize import LocalizeConfig, Localizer
        from reloc.localization.mapset import shard_name

        config = config or LocalizeConfig()
        self.client = client
        self._resolved = [str(Path(p).resolve()) for p in paths]
        workers = sorted(client.scheduler_info()["workers"])
        self._home = [workers[i % len(workers)] for i in range(len(paths))]
        futures = [client.submit(_returning_errors, _shard_catalog, p, shard_name(Path(p)),
                                 config, pure=False, retries=TASK_RETRIES, workers=[home],
                                 allow_other_workers=True)
                   for p, home in zip(self._resolved, self._home, strict=True)]
        catalogs = self._gather(futures)
        shards = [Localizer(c, config, camera, retrieval=False) for c in catalogs]
        super().__init__(shards, paths, path)

    def _gather(self, futures: list) -> list:
        try:
            values = self.client.gather(futures)
        except Exception as exc:  # KilledWorker, CommClosedError, ...
            raise _failed(exc) from exc
        return [_raising_errors(v) for v in values]

    def localize(self, query: Any) -> Any:
        import dataclasses
        import time

        import numpy as np

        t0 = time.perf_counter()
        first = self.shards[0]
        feats = first.extract(query.image)
        extract_ms = (time.perf_counter() - t0) * 1e3
        if len(feats) < self.config.min_keypoints:
            from reloc.core.timing import Stopwatch

            res = first.conclude(query, feats, [], Stopwatch())
        else:
            light = dataclasses.replace(query, image=np.zeros((0, 0), np.uint8))
            futures = [self.client.submit(_returning_errors, _shard_task, p, name,
                                          self.config, self.camera, light, feats, pure=False,
                                          retries=TASK_RETRIES, workers=[home],
                                          allow_other_workers=True)
                       for p, name, home in zip(self._resolved, self.names, self._home,
                                                strict=True)]
            answers = self._gather(futures)
            res = answers[best_answer(answers)]
            shard_ms = {n: a.timings_ms.get("retrieve", 0.0)
                        for n, a in zip(self.names, answers, strict=True)}
            res.timings_ms = {**res.timings_ms, "extract": extract_ms,
                              "retrieve": max(shard_ms.values())}
            res = self.to_set_frames(res, shard_ms)
        res.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
        return res


def load_map(path: str | Path, config: Any = None, camera: Any = None,
             client: Any = None) -> Any:
    """``reloc.localization.mapset.load_map`` (a ``Localizer`` or ``MapSet`` in this
    process), or with a ``distributed.Client`` a ``ShardClient`` whose workers open the
    map's shards."""
    if client is not None:
        return shard_client(path, client, config, camera)
    from reloc.localization.mapset import load_map as load_here

    return load_here(path, config, camera)


def shard_client(path: str | Path, client: Any, config: Any = None, camera: Any = None):
    """A ``ShardClient`` for a map set or a single map file (a one-shard set)."""
    from reloc.localization.mapset import is_map_set, shard_paths

    path = Path(path)
    paths = shard_paths(path) if is_map_set(path) else [path]
    return ShardClient(paths, client, config, camera, path)
