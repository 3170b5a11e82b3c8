"""QueryRunner: results in input order, and queued queries dropped when the consumer stops."""

import threading
import time
from types import SimpleNamespace

import numpy as np

from reloc.localization.runner import QueryRunner


class _SlowLocalizer:
    """Stands in for Localizer: 'localizes' by sleeping and echoing the image name."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.calls = 0
        self.lock = threading.Lock()
        self.camera = SimpleNamespace(width=8, height=6)
        self.data = SimpleNamespace(max_dt_s=0.02)

    def for_parallel_queries(self, jobs):
        return self

    def localize(self, q):
        with self.lock:
            self.calls += 1
        first = q.name.endswith("000.png")
        time.sleep(self.seconds / 10 if first else self.seconds)
        return q.name


def _runner(tmp_path, n, seconds):
    import cv2

    paths = []
    for i in range(n):
        p = tmp_path / f"{i:03d}.png"
        cv2.imwrite(str(p), np.full((6, 8), i, np.uint8))
        paths.append(p)
    loc = _SlowLocalizer(seconds)
    return QueryRunner(loc), loc, paths


def test_parallel_results_keep_input_order(tmp_path):
    runner, loc, paths = _runner(tmp_path, 12, 0.01)
    out = list(runner.run(paths, jobs=3))
    assert [p for p, _ in out] == paths
    assert [r for _, r in out] == [str(p) for p in paths]
    assert loc.calls == 12


def test_stopping_early_drops_queued_queries(tmp_path):
    runner, loc, paths = _runner(tmp_path, 40, 0.6)
    gen = runner.run(paths, jobs=2)
    assert next(gen)[0] == paths[0]
    # 4 (2 x jobs) queries were submitted: the first (0.06 s) is done, the second and
    # third (0.6 s each) are running on the 2 threads, the fourth waits in the queue
    gen.close()  # what Ctrl-C in the consumer amounts to
    assert loc.calls == 3  # the queued query was dropped, not run
