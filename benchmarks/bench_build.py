"""build-map throughput: ``--jobs N`` against ``--jobs 1``, measured in the same run.

Builds the same sequence (default: the shared fr1_xyz, 266 frames) with 1 and N
worker processes, alternating, ``--repeats`` times each, and reports frames per
second and the speed-up (of the medians; ``min_s`` is the best run, the least
disturbed by other load). The maps are checked to be identical. The machine's load
average (1 min) is recorded before every build (after the first one it includes this
benchmark's own previous build), and the CPU seconds of every build (this process and
its workers): timings taken while other processes compete for the cores are not
comparable (a quiet 2-core machine gives ``cpu_s / seconds`` ~1 with ``--jobs 1`` and
~2 with ``--jobs 2``).

    python -m benchmarks.bench_build [--sequence DIR] [--jobs 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    print_table,
    shared_data_dir,
    write_json,
)


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return float("nan")


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    # imported here, not at module level: every worker process of the build imports
    # this module (multiprocessing's spawn re-imports __main__)
    import numpy as np

    from reloc.build.builder import build_map, default_jobs
    from reloc.mapfile.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path,
                    default=shared_data_dir() / "tum" / "rgbd_dataset_freiburg1_xyz")
    ap.add_argument("--jobs", type=int, default=default_jobs())
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "build.json")
    args = ap.parse_args(argv)

    times: dict[int, list[float]] = {1: [], args.jobs: []}
    cpu: dict[int, list[float]] = {1: [], args.jobs: []}
    loads: list[float] = []
    frames = 0
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for jobs in (1, args.jobs):
                loads.append(_load())
                c0 = _cpu_s()
                rep = build_map(args.sequence, Path(tmp) / f"j{jobs}.h5", jobs=jobs,
                                overwrite=True, index="none")
                cpu[jobs].append(_cpu_s() - c0)
                times[jobs].append(rep.seconds)
                frames = rep.n_mapped
        a, b = read_map(Path(tmp) / "j1.h5"), read_map(Path(tmp) / f"j{args.jobs}.h5")
        identical = all(np.array_equal(getattr(a.features, n), getattr(b.features, n),
                                       equal_nan=True)
                        for n in ("keypoints", "descriptors", "points_world"))
    rows = []
    for jobs, ts in times.items():
        rows.append({"jobs": jobs, "frames": frames, "median_s": median(ts), "min_s": min(ts),
                     "frames_per_s": frames / median(ts),
                     "speedup": median(times[1]) / median(ts),
                     "speedup_min": min(times[1]) / min(ts),
                     "cores_used": median([c / t for c, t in zip(cpu[jobs], ts, strict=True)]),
                     "runs_s": ts, "cpu_s": cpu[jobs]})
    print(f"build-map of {args.sequence.name}: {frames} mapped frames, {args.repeats} repeats, "
          f"maps identical: {identical}, load average {min(loads):.2f}..{max(loads):.2f} "
          f"on {os.cpu_count()} cpus")
    print_table(rows, ["jobs", "frames", "median_s", "min_s", "frames_per_s", "speedup",
                       "speedup_min", "cores_used"])
    write_json(args.out, {"benchmark": "build", "sequence": str(args.sequence),
                          "repeats": args.repeats, "rows": rows, "identical": identical,
                          "load_average_1min": loads})


if __name__ == "__main__":
    main()
