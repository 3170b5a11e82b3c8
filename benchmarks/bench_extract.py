"""ORB extraction time on real 640x480 TUM frames, one core: the grid detector (ORB-SLAM's
spread, reloc's default) against OpenCV's ORB (the baseline, measured in the same run).

    python -m benchmarks.bench_extract [--data ../shared/data] [--repeats 3]

Every shared fr1_xyz and fr3_teddy colour frame is extracted ``--repeats`` times with
each detector, alternating, after a warm-up; OpenCV runs single-threaded
(``cv2.setNumThreads(1)``). Printed: median / p95 ms per frame, keypoints per frame
(median, min) and the ratio grid / OpenCV of the medians.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)

SEQUENCES = ("rgbd_dataset_freiburg1_xyz", "rgbd_dataset_freiburg3_teddy")


def main(argv: list[str] | None = None) -> None:
    configure_process()
    import cv2

    from reloc.features.orb import OrbConfig, extract
    from reloc.io.images import read_gray

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=shared_data_dir())
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=RESULTS_DIR / "extract.json")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    configs = {"opencv": OrbConfig(detector="opencv"), "grid": OrbConfig(detector="grid")}
    rows = []
    for name in SEQUENCES:
        folder = Path(args.data) / "tum" / name / "rgb"
        images = [read_gray(p) for p in sorted(folder.glob("*.png"))]
        for cfg in configs.values():
            extract(images[0], cfg)
        times = {k: [] for k in configs}
        counts = {k: [] for k in configs}
        for _ in range(args.repeats):
            for img in images:
                for k, cfg in configs.items():
                    t = time.perf_counter()
                    kp, _ = extract(img, cfg)
                    times[k].append((time.perf_counter() - t) * 1e3)
                    counts[k].append(len(kp))
        for k in configs:
            rows.append({"sequence": name.replace("rgbd_dataset_", ""), "detector": k,
                         "frames": len(images), "median_ms": median(times[k]),
                         "p95_ms": percentile(times[k], 95),
                         "keypoints_median": float(np.median(counts[k])),
                         "keypoints_min": int(np.min(counts[k]))})
        rows.append({"sequence": name.replace("rgbd_dataset_", ""), "detector": "grid/opencv",
                     "median_ms": median(times["grid"]) / median(times["opencv"])})
    print_table(rows, ["sequence", "detector", "frames", "median_ms", "p95_ms",
                       "keypoints_median", "keypoints_min"])
    write_json(args.out, {"benchmark": "extract", "repeats": args.repeats, "threads": 1,
                          "rows": rows})


if __name__ == "__main__":
    main()
