"""build-map throughput: ``--jobs N`` against ``--jobs 1``, measured in the same run.

Builds the same sequence (default: the shared fr1_xyz, 266 frames) with 1 and N
worker processes, alternating, ``--repeats`` times each, and reports frames per
second and the speed-up. The maps are checked to be identical.

    python -m benchmarks.bench_build [--sequence DIR] [--jobs 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS_DIR, median, print_table, shared_data_dir, write_json


def main(argv: list[str] | None = None) -> None:
    from reloc.build import build_map, default_jobs
    from reloc.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path,
                    default=shared_data_dir() / "tum" / "rgbd_dataset_freiburg1_xyz")
    ap.add_argument("--jobs", type=int, default=default_jobs())
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "build.json")
    args = ap.parse_args(argv)

    times: dict[int, list[float]] = {1: [], args.jobs: []}
    frames = 0
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for jobs in (1, args.jobs):
                rep = build_map(args.sequence, Path(tmp) / f"j{jobs}.h5", jobs=jobs,
                                overwrite=True, index="none")
                times[jobs].append(rep.seconds)
                frames = rep.n_mapped
        a, b = read_map(Path(tmp) / "j1.h5"), read_map(Path(tmp) / f"j{args.jobs}.h5")
        identical = all(np.array_equal(getattr(a.features, n), getattr(b.features, n),
                                       equal_nan=True)
                        for n in ("keypoints", "descriptors", "points_world"))
    rows = []
    for jobs, ts in times.items():
        rows.append({"jobs": jobs, "frames": frames, "median_s": median(ts),
                     "frames_per_s": frames / median(ts),
                     "speedup": median(times[1]) / median(ts)})
    print(f"build-map of {args.sequence.name}: {frames} mapped frames, {args.repeats} repeats, "
          f"maps identical: {identical}")
    print_table(rows, ["jobs", "frames", "median_s", "frames_per_s", "speedup"])
    write_json(args.out, {"benchmark": "build", "sequence": str(args.sequence),
                          "repeats": args.repeats, "rows": rows, "identical": identical})


if __name__ == "__main__":
    main()
