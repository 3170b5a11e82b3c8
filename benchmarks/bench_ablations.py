"""Ablations: what each part of the pipeline is worth, on the protocol maps of
``bench_protocols`` (the same maps, built or reused from its workdir), index retrieval.

    python -m benchmarks.bench_ablations [--data ../shared/data] [--workdir DIR]

Variants (each one change against the defaults):

* ``default``: ``LocalizeConfig()`` on maps with the grid detector.
* ``one_view``: the hypothesis verified against its own view only (``local_map=False``).
* ``no_noise_model``: the map points' depth noise left out of the refinement's weights and
  covariance (``depth_noise_per_m=0``: pixel noise only).
* ``no_second_search``: one projection search (10 px) instead of two (10, then 3 px).
* ``opencv_detector``: maps built with OpenCV's ORB detector instead of the grid one.
* ``depth_cap_4m``: hypotheses only from map points measured within 4 m (the cap this
  version replaced by the covariance gate).
* ``no_covariance_gate``: no bound on the camera centre's uncertainty.

On the revisit split of fr1_xyz (the development split) and fr3_teddy, and the sparse
split (fr1_xyz every 20th frame, fr3_teddy every 10th). The floors of
``tests/test_protocols.py`` lie between ``default`` and the ablations they guard.
Results: a table on stdout, JSON at ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from benchmarks.bench_protocols import DEV, FR1, FR3, ensure_map, map_specs
from benchmarks.common import RESULTS_DIR, print_table, shared_data_dir, write_json

VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    # name: (LocalizeConfig fields, OrbConfig fields of the map)
    "default": ({}, {}),
    "one_view": ({"local_map": False}, {}),
    "no_noise_model": ({"depth_noise_per_m": 0.0}, {}),
    "no_second_search": ({"search_radii_px": (10.0,)}, {}),
    "opencv_detector": ({}, {"detector": "opencv"}),
    "depth_cap_4m": ({"hypothesis_max_depth_m": 4.0}, {}),
    "no_covariance_gate": ({"max_position_std_m": 100.0}, {}),
}
SPLITS = {("revisit", FR1), ("revisit", FR3), ("sparse20", FR1), ("sparse10", FR3)}


def main(argv: list[str] | None = None) -> None:
    from benchmarks.common import configure_process, run_started

    configure_process()
    run_started()
    from reloc.evaluation.evaluator import evaluate
    from reloc.features.orb import OrbConfig
    from reloc.localization.localize import LocalizeConfig, load_localizer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--workdir", type=Path, default=Path(__file__).resolve().parent / ".cache"
                    / "protocols", help="the maps of bench_protocols, reused")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "ablations.json")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for spec in map_specs(args.data, ["revisit", "sparse"], args.workdir):
        if (spec["protocol"], spec["sequence"]) not in SPLITS:
            continue
        for variant, (fields, orb) in VARIANTS.items():
            path = ensure_map(spec, args.data, args.workdir, OrbConfig(**orb))
            loc = load_localizer(path, LocalizeConfig(**fields))
            s = evaluate(spec["folder"], loc, jobs=2).summary
            te = s["trans_err_m"]["median"]
            rows.append({
                "protocol": spec["protocol"], "sequence": spec["sequence"].replace(
                    "rgbd_dataset_", ""), "split": "dev" if spec["sequence"] in DEV else "test",
                "variant": variant, "queries": s["n_queries"], "localized": s["n_localized"],
                **{f"within_{k}": v for k, v in s["within"].items()},
                "median_cm": None if te is None else 100.0 * te,
                "false_accepts": s["n_false_accepts_queries"],
                "worse_5cm_5deg": s["n_accepted_worse_5cm_5deg"],
                "inside_95": s["calibration"]["inside_95"]})
            print(rows[-1], flush=True)
    print()
    print_table(rows, ["protocol", "sequence", "split", "variant", "queries", "localized",
                       "within_1cm_1deg", "within_2cm_2deg", "within_5cm_5deg", "median_cm",
                       "false_accepts", "worse_5cm_5deg", "inside_95"])
    write_json(args.out, {"benchmark": "ablations", "variants": {
        k: {"config": v[0], "orb": v[1]} for k, v in VARIANTS.items()},
        "rows": rows, "seconds": time.perf_counter() - t0})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
