"""Accuracy of the fast index against exact matching on the shared held-out frames.

For each shared sequence (fr1_xyz, fr3_teddy) a map is built with every 5th frame
held out; every held-out frame with ground truth is localized with both retrieval
modes in the same run. Printed: localized %, median / p90 translation and rotation
errors, median latency, and the differences (index - exact).

    python -m benchmarks.bench_accuracy [--data ../shared/data]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)

SEQUENCES = ("rgbd_dataset_freiburg1_xyz", "rgbd_dataset_freiburg3_teddy")


def evaluate_mode(data, mode: str) -> dict:
    from reloc.images import read_gray
    from reloc.localize import LocalizeConfig, Localizer, QueryInput

    loc = Localizer(data, LocalizeConfig(retrieval=mode))
    te, re, lat = [], [], []
    n = n_loc = 0
    for i in range(len(data.heldout)):
        gt = data.heldout.t_world_cam[i]
        if not np.isfinite(gt).all():
            continue
        n += 1
        img = read_gray(Path(data.sequence_dir) / data.heldout.rgb[i])
        t = time.perf_counter()
        r = loc.localize(QueryInput(img, gt_t_world_cam=gt))
        lat.append((time.perf_counter() - t) * 1e3)
        if r.localized:
            n_loc += 1
            te.append(r.gt["trans_err_m"])
            re.append(r.gt["rot_err_deg"])
    return {"mode": mode, "n": n, "localized_pct": 100.0 * n_loc / max(n, 1),
            "median_trans_cm": 100 * median(te), "p90_trans_cm": 100 * percentile(te, 90),
            "median_rot_deg": median(re), "p90_rot_deg": percentile(re, 90),
            "median_ms": median(lat)}


def main(argv: list[str] | None = None) -> None:
    from reloc.build import build_map
    from reloc.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "accuracy.json")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in SEQUENCES:
            path = build_map(args.data / "tum" / name, Path(tmp) / f"{name}.h5",
                             holdout_every=5).path
            data = read_map(path)
            ex, ix = evaluate_mode(data, "exact"), evaluate_mode(data, "index")
            for r in (ex, ix):
                rows.append({"sequence": name.replace("rgbd_dataset_", ""), **r})
            rows.append({"sequence": "  index - exact", "mode": "diff",
                         **{k: ix[k] - ex[k] for k in ("localized_pct", "median_trans_cm",
                                                       "median_rot_deg")},
                         "median_ms": f"{ex['median_ms'] / ix['median_ms']:.0f}x faster"})
    print_table(rows, ["sequence", "mode", "n", "localized_pct", "median_trans_cm",
                       "p90_trans_cm", "median_rot_deg", "p90_rot_deg", "median_ms"])
    write_json(args.out, {"benchmark": "accuracy", "rows": rows})


if __name__ == "__main__":
    main()
