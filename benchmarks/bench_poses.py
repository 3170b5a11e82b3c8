"""What a map posed by a drifting trajectory (as from a SLAM run) costs in accuracy, against
the ground-truth-posed map on the same queries.

    python -m benchmarks.bench_poses [--data ../shared/data] [--seeds 0,1,2] [--workdir DIR]

Protocol: revisit on fr1_xyz (``../shared/PROTOCOLS.md``): map the first half of the
recording by time (``build-map --range :T/2``), query every frame of the second half with
``reloc.evaluation.evaluator.evaluate`` (errors against the folder's ``groundtruth.txt``).

Maps: ``groundtruth`` (``build-map`` as usual); ``drift-sN`` (``build-map --poses FILE``)
with FILE the ground truth at the colour timestamps (as a SLAM run writes its camera
trajectory) plus, seeded with N: a position random walk of 1 cm/sqrt(s) per axis (a
random-walk drift of ~1 cm after 1 s, ~3.6 cm after the 13 s mapped), a heading random
walk about the world z axis of 0.5 deg/sqrt(s) (the orientation turned by it, the
position not), and white position noise of 2 mm per axis and frame; ``keyframes-sN``:
the same trajectory at every 5th frame only (a keyframe trajectory: the frames between
keyframes get no pose and are skipped). Reported per map: recall within 5 cm/5 deg and
2 cm/2 deg (fractions of all queries), median errors, and the drift of the poses the map
was built from (their error against the ground truth at the mapped frames).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS_DIR, print_table, shared_data_dir, write_json

FR1 = "rgbd_dataset_freiburg1_xyz"
POS_WALK_M_PER_SQRT_S = 0.01  # position random walk, per axis
HEADING_WALK_DEG_PER_SQRT_S = 0.5  # heading random walk about world z
POS_WHITE_M = 0.002  # white position noise per axis and frame
KEYFRAME_EVERY = 5


def drifting_trajectory(timestamps_s: np.ndarray, poses_gt: np.ndarray, seed: int
                        ) -> np.ndarray:
    """Poses (N, 7) tx ty tz qx qy qz qw: ``poses_gt`` (N, 7) at ``timestamps_s`` with the
    drift and noise of the module docstring (zero at the first sample)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    dt = np.diff(timestamps_s, prepend=timestamps_s[0])
    walk = np.cumsum(rng.normal(size=(len(dt), 3)) * POS_WALK_M_PER_SQRT_S
                     * np.sqrt(dt)[:, None], axis=0)
    heading_deg = np.cumsum(rng.normal(size=len(dt)) * HEADING_WALK_DEG_PER_SQRT_S
                            * np.sqrt(dt))
    white = rng.normal(size=(len(dt), 3)) * POS_WHITE_M
    out = np.empty_like(poses_gt)
    out[:, :3] = poses_gt[:, :3] + walk + white
    turn = Rotation.from_euler("z", heading_deg[:, None], degrees=True)
    out[:, 3:] = (turn * Rotation.from_quat(poses_gt[:, 3:])).as_quat()
    return out


def write_poses(seq_dir: Path, path: Path, seed: int, every: int = 1) -> dict[str, Any]:
    """Write the drifting trajectory of the colour frames (every ``every``-th) to ``path``;
    returns its error against the ground truth."""
    from reloc.core.geometry import pose_errors
    from reloc.io.tum import load_sequence, write_trajectory

    seq = load_sequence(seq_dir)
    frames = [f for f in seq.frames if f.t_world_cam is not None]
    stamps = np.array([f.timestamp_s for f in frames])
    gt = np.array([f.t_world_cam for f in frames])
    noisy = drifting_trajectory(stamps, gt, seed)
    keep = slice(None, None, every)
    write_trajectory(path, stamps[keep], noisy[keep, :3], noisy[keep, 3:],
                     header=f"fr1_xyz ground truth + drift (benchmarks/bench_poses.py, seed "
                     f"{seed}, every {every})")
    trans, rot = pose_errors(noisy, gt)
    return {"trans_err_m": trans, "rot_err_deg": rot, "stamps": stamps}


def main(argv: list[str] | None = None) -> None:
    from benchmarks.common import configure_process

    configure_process()
    from reloc.build.builder import build_map
    from reloc.evaluation.evaluator import evaluate
    from reloc.io.tum import read_file_list

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workdir", type=Path, default=Path(__file__).resolve().parent / ".cache"
                    / "poses")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "poses.json")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    seq_dir = args.data / "tum" / FR1
    args.workdir.mkdir(parents=True, exist_ok=True)
    stamps, _ = read_file_list(seq_dir / "rgb.txt")
    half = round(float(stamps[-1] - stamps[0]) / 2, 3)
    t_start = time.perf_counter()
    maps: list[dict[str, Any]] = [{"map": "groundtruth", "poses": None, "seed": None}]
    for seed in seeds:
        for name, every in (("drift", 1), ("keyframes", KEYFRAME_EVERY)):
            path = args.workdir / f"{name}-s{seed}.txt"
            err = write_poses(seq_dir, path, seed, every)
            mapped = err["stamps"] - stamps[0] < half
            maps.append({"map": f"{name}-s{seed}", "poses": path, "seed": seed,
                         "pose_err_median_cm": 100 * float(np.median(err["trans_err_m"][mapped])),
                         "pose_err_max_cm": 100 * float(np.max(err["trans_err_m"][mapped])),
                         "pose_rot_err_max_deg": float(np.max(err["rot_err_deg"][mapped]))})
    rows = []
    for m in maps:
        out = args.workdir / f"{m['map']}.h5"
        rep = build_map(seq_dir, out, range_s=(None, half), jobs=2, poses=m["poses"],
                        overwrite=True)
        res = evaluate(seq_dir, out)
        s = res.summary
        row = {"map": m["map"], "mapped": rep.n_mapped, "skipped": sum(rep.skipped.values()),
               "queries": s["n_queries"], "localized": s["n_localized"],
               "within_5cm_5deg": s["within"]["5cm_5deg"],
               "within_2cm_2deg": s["within"]["2cm_2deg"],
               "median_cm": 100 * (s["trans_err_m"]["median"] or np.nan),
               "median_deg": s["rot_err_deg"]["median"],
               "pose_err_median_cm": m.get("pose_err_median_cm"),
               "pose_err_max_cm": m.get("pose_err_max_cm"),
               "pose_rot_err_max_deg": m.get("pose_rot_err_max_deg"),
               "skipped_by_reason": rep.skipped}
        rows.append(row)
        print(f"{m['map']}: {row['localized']}/{row['queries']} localized, within 5cm/5deg "
              f"{row['within_5cm_5deg']:.3f}, 2cm/2deg {row['within_2cm_2deg']:.3f}, "
              f"median {row['median_cm']:.2f} cm / {row['median_deg']:.2f} deg", flush=True)
    print()
    print_table(rows, ["map", "mapped", "skipped", "queries", "localized", "within_5cm_5deg",
                       "within_2cm_2deg", "median_cm", "median_deg", "pose_err_median_cm",
                       "pose_err_max_cm", "pose_rot_err_max_deg"])
    write_json(args.out, {
        "benchmark": "poses", "protocol": "revisit", "sequence": FR1,
        "map_range_s": [None, half],
        "drift": {"position_walk_m_per_sqrt_s": POS_WALK_M_PER_SQRT_S,
                  "heading_walk_deg_per_sqrt_s": HEADING_WALK_DEG_PER_SQRT_S,
                  "position_white_m": POS_WHITE_M, "keyframe_every": KEYFRAME_EVERY,
                  "seeds": seeds},
        "rows": rows, "seconds": time.perf_counter() - t_start})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
