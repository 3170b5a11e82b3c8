"""Accuracy of the fast index against exact matching on the shared frames.

For each shared sequence (fr1_xyz, fr3_teddy) ``--phases`` maps are built, each
with every 5th frame held out at a different offset (``holdout_offset`` 0..4), so
that with the default 5 phases every frame of the sequence with ground truth is a
query once, against a map that does not contain it (fr1: 265 queries, fr3: 97;
one phase alone gives only 54 and 19, too few for a median to mean much: the
medians of one phase moved by +-20 % between pipeline variants that were equally
good on all frames). Every query is localized with both retrieval modes in the
same run.

Printed per sequence and mode: localized %, median / p90 translation and rotation
errors, median latency; then the ratio index / exact of the median translation
and rotation errors with a 95 % paired bootstrap interval (queries resampled with
replacement, 2000 times; the same resample for both modes).

    python -m benchmarks.bench_accuracy [--data ../shared/data] [--phases 5]
        [--sequence TUM_DIR ...]   (other sequences instead of the shared two)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    print_table,
    shared_data_dir,
    write_json,
)

SEQUENCES = ("rgbd_dataset_freiburg1_xyz", "rgbd_dataset_freiburg3_teddy")
MODES = ("exact", "index")
HOLDOUT_EVERY = 5


def localize_all(data, modes=MODES) -> dict[str, np.ndarray]:
    """Per mode an (H, 3) array: translation error m, rotation error deg, latency ms
    (NaN errors where not localized); H = held-out frames with ground truth."""
    from reloc.images import read_gray
    from reloc.localize import LocalizeConfig, Localizer, QueryInput

    locs = {m: Localizer(data, LocalizeConfig(retrieval=m)) for m in modes}
    out: dict[str, list[tuple[float, float, float]]] = {m: [] for m in modes}
    for i in range(len(data.heldout)):
        gt = data.heldout.t_world_cam[i]
        if not np.isfinite(gt).all():
            continue
        img = read_gray(Path(data.sequence_dir) / data.heldout.rgb[i])
        for m, loc in locs.items():
            t = time.perf_counter()
            r = loc.localize(QueryInput(img, gt_t_world_cam=gt))
            ms = (time.perf_counter() - t) * 1e3
            if r.localized:
                out[m].append((r.gt["trans_err_m"], r.gt["rot_err_deg"], ms))
            else:
                out[m].append((np.nan, np.nan, ms))
    return {m: np.array(v, np.float64).reshape(-1, 3) for m, v in out.items()}


def bootstrap_ratio(a: np.ndarray, b: np.ndarray, n: int = 2000,
                    seed: int = 0) -> tuple[float, float, float]:
    """median(a) / median(b) (NaN-ignoring) and its 95 % paired bootstrap interval."""
    rng = np.random.default_rng(seed)
    ratios = []
    for _ in range(n):
        idx = rng.integers(0, len(a), len(a))
        ratios.append(np.nanmedian(a[idx]) / np.nanmedian(b[idx]))
    lo, hi = np.percentile(ratios, [2.5, 97.5])
    return float(np.nanmedian(a) / np.nanmedian(b)), float(lo), float(hi)


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    from reloc.build import build_map
    from reloc.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--sequence", type=Path, action="append", default=None,
                    help="a TUM sequence folder to use instead of the shared fr1_xyz and "
                         "fr3_teddy (repeatable)")
    ap.add_argument("--phases", type=int, default=HOLDOUT_EVERY,
                    help="holdout offsets to run, 1..5 (5 = every frame is a query once)")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "accuracy.json")
    args = ap.parse_args(argv)
    if not 1 <= args.phases <= HOLDOUT_EVERY:
        ap.error(f"--phases must lie in 1..{HOLDOUT_EVERY}")
    rows, ratios = [], []
    with tempfile.TemporaryDirectory() as tmp:
        seq_dirs = args.sequence or [args.data / "tum" / name for name in SEQUENCES]
        for seq_dir in seq_dirs:
            name = Path(seq_dir).name
            parts: dict[str, list[np.ndarray]] = {m: [] for m in MODES}
            for offset in range(args.phases):
                path = build_map(seq_dir, Path(tmp) / f"{name}-{offset}.h5",
                                 holdout_every=HOLDOUT_EVERY, holdout_offset=offset,
                                 index="ivf").path
                for m, v in localize_all(read_map(path)).items():
                    parts[m].append(v)
            res = {m: np.concatenate(v) for m, v in parts.items()}
            short = name.replace("rgbd_dataset_", "")
            for m, v in res.items():
                te, re, ms = v[:, 0] * 100, v[:, 1], v[:, 2]
                rows.append({"sequence": short, "mode": m, "queries": len(v),
                             "localized_pct": 100.0 * np.isfinite(te).mean(),
                             "median_trans_cm": np.nanmedian(te),
                             "p90_trans_cm": np.nanpercentile(te, 90),
                             "median_rot_deg": np.nanmedian(re),
                             "p90_rot_deg": np.nanpercentile(re, 90),
                             "median_ms": float(np.median(ms))})
            ix, ex = res["index"], res["exact"]
            for col, what in ((0, "median translation error"), (1, "median rotation error")):
                r, lo, hi = bootstrap_ratio(ix[:, col], ex[:, col])
                ratios.append({"sequence": short, "quantity": what, "index_over_exact": r,
                               "ci95_low": lo, "ci95_high": hi})
            ratios.append({"sequence": short, "quantity": "localized (pp)",
                           "index_over_exact": 100.0 * (np.isfinite(ix[:, 0]).mean()
                                                        - np.isfinite(ex[:, 0]).mean())})
            ratios.append({"sequence": short, "quantity": "median latency",
                           "index_over_exact": float(np.median(ix[:, 2]) / np.median(ex[:, 2]))})
    print(f"holdout every {HOLDOUT_EVERY}, {args.phases} phase(s)")
    print_table(rows, ["sequence", "mode", "queries", "localized_pct", "median_trans_cm",
                       "p90_trans_cm", "median_rot_deg", "p90_rot_deg", "median_ms"])
    print()
    print_table(ratios, ["sequence", "quantity", "index_over_exact", "ci95_low", "ci95_high"])
    write_json(args.out, {"benchmark": "accuracy", "holdout_every": HOLDOUT_EVERY,
                          "phases": args.phases, "rows": rows, "ratios": ratios})


if __name__ == "__main__":
    main()
