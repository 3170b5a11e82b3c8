"""This version against an earlier release on the interleaved protocol, query by query.

    python -m benchmarks.bench_release [--ref 6eaded1] [--data ../shared/data]

The earlier release is checked out with ``git worktree`` into a temporary folder and run
in a subprocess (its own code, imported from there); both versions build their maps of
the shared fr1_xyz and fr3_teddy with every 5th frame held out at each of the 5 offsets
(each with its own default ORB settings) and localize every held-out frame with their
default pipeline (index retrieval). Printed per sequence: localized, median / p90
translation and rotation error and the median query time of both, and the ratio now / then
of the medians with a 95 % paired bootstrap interval (queries resampled with replacement,
the same resample for both). The two versions run one after the other, so the ratio of
query times carries the host's drift between them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import (
    REPO_DIR,
    RESULTS_DIR,
    configure_process,
    print_table,
    shared_data_dir,
    write_json,
)

SEQUENCES = ("rgbd_dataset_freiburg1_xyz", "rgbd_dataset_freiburg3_teddy")
HOLDOUT_EVERY = 5

# Runs inside either version: the public API both have (build_map, load_localizer), and
# the query input and image reader where each version keeps them.
WORKER = r"""
import json, sys, tempfile
from pathlib import Path
import numpy as np
from reloc import build_map, load_localizer
try:
    from reloc.io.images import read_gray
    from reloc.localization.localize import QueryInput
except ImportError:  # a release before the subpackages
    from reloc.images import read_gray
    from reloc.localize import QueryInput

data_dir, every = Path(sys.argv[1]), int(sys.argv[2])
out = []
with tempfile.TemporaryDirectory() as tmp:
    for name in sys.argv[3:]:
        seq = data_dir / "tum" / name
        for k in range(every):
            path = build_map(seq, Path(tmp) / f"{name}-{k}.h5", holdout_every=every,
                             holdout_offset=k, jobs=2, index="ivf").path
            loc = load_localizer(path)
            data = loc.data
            for i in range(len(data.heldout)):
                gt = data.heldout.t_world_cam[i]
                if not np.isfinite(gt).all():
                    continue
                r = loc.localize(QueryInput(read_gray(seq / data.heldout.rgb[i]),
                                            gt_t_world_cam=gt))
                te = r.gt["trans_err_m"] if r.localized else None
                re = r.gt["rot_err_deg"] if r.localized else None
                out.append([name, int(data.heldout.index[i]), te, re, r.timings_ms["total"]])
print(json.dumps(out))
"""


def run_version(code_dir: Path, data: Path, env_extra: dict[str, str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code_dir), "OMP_WAIT_POLICY": "PASSIVE",
           **env_extra}
    res = subprocess.run([sys.executable, "-c", WORKER, str(data), str(HOLDOUT_EVERY),
                          *SEQUENCES], env=env, check=True, capture_output=True, text=True,
                         cwd=tempfile.gettempdir())
    rows = json.loads(res.stdout.strip().splitlines()[-1])
    return {(r[0], r[1]): (np.nan if r[2] is None else r[2], np.nan if r[3] is None else r[3],
                           r[4]) for r in rows}


def paired_ratio(a: np.ndarray, b: np.ndarray, n: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    ratios = [np.nanmedian(a[idx]) / np.nanmedian(b[idx])
              for idx in (rng.integers(0, len(a), len(a)) for _ in range(n))]
    lo, hi = np.percentile(ratios, [2.5, 97.5])
    return float(np.nanmedian(a) / np.nanmedian(b)), float(lo), float(hi)


def main(argv: list[str] | None = None) -> None:
    configure_process()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", default="6eaded1", help="the earlier release (a git ref)")
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "release.json")
    args = ap.parse_args(argv)
    data = args.data.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        old_dir = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(REPO_DIR), "worktree", "add", "--detach", "-q",
                        str(old_dir), args.ref], check=True)
        try:
            commit = subprocess.run(["git", "-C", str(old_dir), "rev-parse", "HEAD"],
                                    check=True, capture_output=True, text=True).stdout.strip()
            then = run_version(old_dir, data, {})
        finally:
            subprocess.run(["git", "-C", str(REPO_DIR), "worktree", "remove", "--force",
                            str(old_dir)], check=False)
    now = run_version(REPO_DIR, data, {})
    rows, ratios = [], []
    for name in SEQUENCES:
        keys = sorted(k for k in now if k[0] == name and k in then)
        a = np.array([now[k] for k in keys])
        b = np.array([then[k] for k in keys])
        short = name.replace("rgbd_dataset_", "")
        for label, v in (("now", a), (f"then ({args.ref})", b)):
            rows.append({"sequence": short, "version": label, "queries": len(v),
                         "localized": int(np.isfinite(v[:, 0]).sum()),
                         "median_cm": 100 * np.nanmedian(v[:, 0]),
                         "p90_cm": 100 * np.nanpercentile(v[:, 0], 90),
                         "median_deg": np.nanmedian(v[:, 1]),
                         "p90_deg": np.nanpercentile(v[:, 1], 90),
                         "median_ms": float(np.median(v[:, 2]))})
        for col, what in ((0, "median translation error"), (1, "median rotation error"),
                          (2, "median query time")):
            r, lo, hi = paired_ratio(a[:, col], b[:, col])
            ratios.append({"sequence": short, "quantity": what, "now_over_then": r,
                           "ci95_low": lo, "ci95_high": hi})
    print_table(rows, ["sequence", "version", "queries", "localized", "median_cm", "p90_cm",
                       "median_deg", "p90_deg"])
    print()
    print_table(ratios, ["sequence", "quantity", "now_over_then", "ci95_low", "ci95_high"])
    write_json(args.out, {"benchmark": "release", "ref": args.ref, "ref_commit": commit,
                          "protocol": f"interleaved, every {HOLDOUT_EVERY}th held out, "
                          f"{HOLDOUT_EVERY} offsets", "rows": rows, "ratios": ratios})


if __name__ == "__main__":
    main()
