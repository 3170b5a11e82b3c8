"""Running many queries against one loaded map (``reloc query a.png b.png ...``)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

import numpy as np

from reloc.core.errors import RelocError
from reloc.io.images import read_gray, read_registered_depth
from reloc.io.names import timestamp_from_name
from reloc.io.tum import interpolate_poses, read_trajectory
from reloc.localization.localize import Localization, Localizer, QueryInput

T = TypeVar("T")
R = TypeVar("R")


class QueryRunner:
    """Reads query images, attaches ground truth and depth, calls ``Localizer.localize``."""

    def __init__(self, localizer: Localizer, groundtruth: str | Path | None = None):
        self.localizer = localizer
        self.traj = read_trajectory(groundtruth) if groundtruth else None
        self.last_image_path: Path | None = None

    def make_input(self, path: Path, depth_path: Path | None = None) -> QueryInput:
        cam = self.localizer.camera
        size = (cam.width, cam.height)
        image = read_gray(path, expected_size=size)
        stamp = timestamp_from_name(path)
        gt = None
        if self.traj is not None and stamp is not None:
            poses, valid = interpolate_poses(self.traj, np.array([stamp]),
                                             self.localizer.data.max_dt_s)
            gt = poses[0] if valid[0] else None
        depth = read_registered_depth(depth_path, cam) if depth_path else None
        return QueryInput(image=image, name=str(path), timestamp_s=stamp, depth_raw=depth,
                          gt_t_world_cam=gt)

    def one(self, path: Path, depth_path: Path | None = None,
            localizer: Localizer | None = None) -> Localization | RelocError:
        """One image with ``localizer`` (default: the runner's)."""
        try:
            q = self.make_input(path, depth_path)
        except RelocError as exc:
            return exc
        self.last_image_path = path
        return (localizer or self.localizer).localize(q)

    def run(self, paths: Iterable[Path], depth_path: Path | None = None,
            jobs: int = 1) -> Iterator[tuple[Path, Localization | RelocError]]:
        """Results in input order; with jobs > 1 queries run in a thread pool
        (OpenCV and faiss release the GIL)."""
        loc = self.localizer.for_parallel_queries(jobs)  # one thread each side by side
        return map_in_order(lambda p: (p, self.one(p, depth_path, loc)), paths, jobs)


def map_in_order(fn: Callable[[T], R], items: Iterable[T], jobs: int = 1) -> Iterator[R]:
    """``fn`` over ``items``, results in input order; with jobs > 1 in a thread pool with
    a bounded window of queued items (2 * jobs), so that a consumer that stops early
    (Ctrl-C, a closed pipe) drops the queued ones and waits only for those running."""
    if jobs <= 1:
        yield from map(fn, items)
        return
    pool = ThreadPoolExecutor(max_workers=jobs)
    try:
        window: list = []
        for item in items:
            window.append(pool.submit(fn, item))
            if len(window) >= 2 * jobs:
                yield window.pop(0).result()
        for fut in window:
            yield fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
