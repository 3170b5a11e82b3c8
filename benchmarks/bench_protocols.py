"""Every evaluation protocol of ../shared/PROTOCOLS.md that the shared frames allow, index
and exact retrieval in the same run.

    python -m benchmarks.bench_protocols [--data ../shared/data] [--protocols revisit,sparse,...]
        [--modes index,exact] [--set key=value ...] [--workdir DIR]

Protocols (each a split of one shared recording into map and query frames; the queries
never enter the map; maps built by ``reloc.build.builder.build_map`` as ``reloc build-map`` does):

* ``revisit``: map the first half of the recording by time (``--range :T/2``), query every
  frame of the second half (fr1_xyz, fr3_teddy; 7-Scenes redkitchen seq-01: the first 125
  of its 250 frames).
* ``sparse``: map every N-th frame, N = 10, 20 and 30 (``--stride N``), query all others
  (fr1_xyz, fr3_teddy; 7-Scenes redkitchen seq-01: N = 10).
* ``wide``: wide baseline. Keyframes of the recording (fr3_teddy: each >= 15 degrees from
  the last, as the camera turns around the teddy; fr1_xyz: 1 s apart, ground truth),
  every other one mapped, the others queried (a folder of the keyframes in the workdir).
* ``interleaved``: every 5th frame held out, at the 5 offsets (five maps per recording), so
  that every frame with ground truth is a query once; the index/exact ratio of the median
  errors with a 95 % paired bootstrap interval.
* negatives: every frame of *another* recording is queried against the revisit, sparse
  and interleaved (offset 0) maps; each one localized is a false accept.
Cross-recording is not run: ../shared has no second recording of one scene.

The split: every default of ``LocalizeConfig`` that was chosen on data was chosen on
fr1_xyz (the development split, ``split`` = dev); fr3_teddy and 7-Scenes (``test``) never
informed one (docs/evaluation.md).

Per protocol and mode: queries, localized, within 1 cm/1 deg ... 10 cm/10 deg (fractions of
all queries), median / p90 / max errors, accepted queries worse than 25 cm or 10 deg and
worse than 5 cm / 5 deg, the covariance calibration (localized queries whose position error
lies inside the 95 % ellipsoid of their covariance), latency median / p95, recall@1 by
view overlap, and the ceiling: the queries that have a mapped view seeing >= 30 % of their
depth points (ground truth). Every query is localized with the library's
``reloc.evaluate``, so the figures are ``reloc evaluate``'s. Results: a table on stdout,
JSON at ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import RESULTS_DIR, print_table, shared_data_dir, write_json

FR1 = "rgbd_dataset_freiburg1_xyz"
FR3 = "rgbd_dataset_freiburg3_teddy"
KITCHEN = "7scenes_redkitchen"
KITCHEN_SFM = "7scenes_redkitchen_sfm"  # the same frames, posed and scored by the SfM pseudo GT
SFM_POSES = "sfm_pgt_seq-01.txt"  # (beside seq-01 in ../shared/data/7scenes/redkitchen)
OTHER = {FR1: FR3, FR3: FR1, KITCHEN: FR3, KITCHEN_SFM: FR3}
SPARSE_STRIDES = (10, 20, 30)
KITCHEN_STRIDE = 10  # PROTOCOLS.md's 7-Scenes sparse split: map every 10th frame
HOLDOUT_EVERY = 5
KITCHEN_MAPPED = 125  # revisit on 7-Scenes: the first 125 of the 250 shared frames
PROTOCOLS = ("revisit", "sparse", "wide", "interleaved")
MODES = ("index", "exact")
DEV = (FR1,)  # the development split: the recordings defaults were chosen on


def recording_dir(data: Path, name: str) -> Path:
    if name in (KITCHEN, KITCHEN_SFM):
        return data / "7scenes" / "redkitchen" / "seq-01"
    return data / "tum" / name


def keyframe_folder(data: Path, name: str, workdir: Path) -> Path:
    """A TUM folder (symbolic links to the recording's images) of the recording's
    keyframes: fr3_teddy a frame each >= 15 degrees (ground truth) from the last keyframe,
    fr1_xyz a frame each >= 1 s after it."""
    from reloc.core.geometry import quat_angle_deg
    from reloc.io.tum import read_file_list

    src = data / "tum" / name
    out = workdir / f"keyframes-{name}"
    stamps, rows = read_file_list(src / "rgb.txt")
    gt = np.loadtxt(src / "groundtruth.txt", comments="#", ndmin=2)
    keep: list[int] = []
    for i, t in enumerate(stamps):
        if not keep:
            keep.append(i)
            continue
        j = keep[-1]
        if name == FR3:
            a = gt[min(np.searchsorted(gt[:, 0], t), len(gt) - 1), 4:8]
            b = gt[min(np.searchsorted(gt[:, 0], stamps[j]), len(gt) - 1), 4:8]
            if quat_angle_deg(a, b) >= 15.0:
                keep.append(i)
        elif t - stamps[j] >= 1.0:
            keep.append(i)
    out.mkdir(parents=True, exist_ok=True)
    text = "".join(f"{stamps[i]:.6f} {rows[i]}\n" for i in keep)
    if not (out / "rgb.txt").is_file() or (out / "rgb.txt").read_text() != text:
        (out / "rgb.txt").write_text(text)
    for f in ("depth.txt", "groundtruth.txt"):
        (out / f).write_text((src / f).read_text())
    for d in ("rgb", "depth"):
        if not (out / d).exists():
            (out / d).symlink_to(src / d, target_is_directory=True)
    return out


def _duration_s(seq_dir: Path) -> float:
    from reloc.io.tum import read_file_list

    stamps, _ = read_file_list(seq_dir / "rgb.txt")
    return float(stamps[-1] - stamps[0])


def map_specs(data: Path, protocols: list[str], workdir: Path) -> list[dict[str, Any]]:
    """One entry per map: protocol, recording, its folder, build_map keyword arguments."""
    specs = []

    def add(protocol: str, name: str, folder: Path, build: dict[str, Any], cli: str,
            phase: int = 0, negatives: bool = True, groundtruth: Path | None = None) -> None:
        specs.append({"protocol": protocol, "sequence": name, "phase": phase,
                      "folder": folder, "build": build, "cli": cli,
                      "split": "dev" if name in DEV else "test", "negatives": negatives,
                      "groundtruth": groundtruth})

    for name in (FR1, FR3):
        seq = recording_dir(data, name)
        if "revisit" in protocols:
            half = round(_duration_s(seq) / 2, 3)
            add("revisit", name, seq, {"range_s": (None, half)}, f"--range :{half}")
        if "sparse" in protocols:
            for n in SPARSE_STRIDES:
                add(f"sparse{n}", name, seq, {"stride": n}, f"--stride {n}",
                    negatives=n == SPARSE_STRIDES[0])
        if "wide" in protocols:
            add("wide", name, keyframe_folder(data, name, workdir),
                {"holdout_every": 2, "holdout_offset": 1},
                "--holdout-every 2 --holdout-offset 1 (on the keyframes)", negatives=False)
        if "interleaved" in protocols:
            for k in range(HOLDOUT_EVERY):
                add("interleaved", name, seq,
                    {"holdout_every": HOLDOUT_EVERY, "holdout_offset": k},
                    f"--holdout-every {HOLDOUT_EVERY} --holdout-offset {k}", phase=k,
                    negatives=k == 0)
    kitchen = recording_dir(data, KITCHEN)
    if not kitchen.is_dir():
        return specs
    sfm = kitchen.parent / SFM_POSES
    splits = []  # PROTOCOLS.md's two 7-Scenes splits of the shared frames
    if "revisit" in protocols:
        from reloc.io.layouts import open_recording

        frames = open_recording(kitchen).frames
        end = round((frames[KITCHEN_MAPPED - 1].timestamp_s + frames[KITCHEN_MAPPED].timestamp_s)
                    / 2 - frames[0].timestamp_s, 3)
        splits.append(("revisit", {"range_s": (None, end)}, f"--range :{end}"))
    if "sparse" in protocols:
        n = KITCHEN_STRIDE
        splits.append((f"sparse{n}", {"stride": n}, f"--stride {n}"))
    for protocol, build, cli in splits:
        add(protocol, KITCHEN, kitchen, build, cli)
        if sfm.is_file():  # the same split, posed and scored by the SfM pseudo ground truth
            add(protocol, KITCHEN_SFM, kitchen, {**build, "poses": sfm},
                f"{cli} --poses {SFM_POSES} (evaluate --groundtruth {SFM_POSES})",
                negatives=False, groundtruth=sfm)
    return specs


def kitchen_groundtruth_error(data: Path):
    """The 7-Scenes ground truths' own relative error by baseline: KinectFusion's and the
    SfM pseudo ground truth's camera centres of the shared frames compared
    (``evaluator.groundtruth_error_between``: rigidly aligned, half the variance each).
    The calibration of the 7-Scenes rows allows for it, against either ground truth."""
    from reloc.evaluation.evaluator import groundtruth_error_between

    kitchen = recording_dir(data, KITCHEN)
    return groundtruth_error_between(kitchen, kitchen.parent / SFM_POSES)


def ensure_map(spec: dict[str, Any], data: Path, workdir: Path, orb) -> Path:
    """Build (or reuse from an earlier run with the same settings) the map of a spec."""
    from reloc.build.builder import build_map
    from reloc.mapfile.mapdb import FORMAT_VERSION

    key = json.dumps({"seq": spec["sequence"], "folder": str(spec["folder"]),
                      "build": spec["build"], "orb": orb.to_dict(),
                      "format": FORMAT_VERSION}, sort_keys=True, default=str)
    tag = hashlib.sha1(key.encode()).hexdigest()[:10]
    path = workdir / f"{spec['protocol']}-{spec['sequence']}-{spec['phase']}-{tag}.h5"
    if not path.is_file():
        build_map(spec["folder"], path, orb=orb, jobs=2, **spec["build"])
    return path


def _row(summary: dict[str, Any], protocol: str, sequence: str, mode: str) -> dict[str, Any]:
    s = summary
    cal = s.get("calibration") or {}
    te, re_ = s["trans_err_m"], s["rot_err_deg"]
    ov = s.get("overlap") or {}

    def cm(v):
        return None if v is None else 100.0 * v

    return {
        "protocol": protocol, "sequence": sequence.replace("rgbd_dataset_", ""), "mode": mode,
        "split": "dev" if sequence in DEV else "test",
        "queries": s["n_queries"], "localized": s["n_localized"],
        **{f"within_{k}": s["within"][k] for k in s["within"]},
        "median_cm": cm(te["median"]), "p90_cm": cm(te["p90"]), "max_cm": cm(te["max"]),
        "median_deg": re_["median"], "p90_deg": re_["p90"], "max_deg": re_["max"],
        "false_accepts": s["n_false_accepts_queries"],
        "worse_5cm_5deg": s.get("n_accepted_worse_5cm_5deg"),
        "inside_95": cal.get("inside_95"), "groundtruth_std_m": cal.get("groundtruth_std_m"),
        "groundtruth_error": cal.get("groundtruth_error"),
        "recall_at_1": s["recall_at_1"], "ceiling": ov.get("n_with_overlapping_view"),
        "latency_median_ms": s["latency_ms"]["median"], "latency_p95_ms": s["latency_ms"]["p95"],
        "negatives": (s["negatives"] or {}).get("n"),
        "negatives_accepted": (s["negatives"] or {}).get("n_accepted"),
    }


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


def _parse_set(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        k, _, v = item.partition("=")
        out[k] = json.loads(v) if v[:1] in "[{0123456789-tfn" else v
        if isinstance(out[k], list):
            out[k] = tuple(out[k])
    return out


def main(argv: list[str] | None = None) -> None:
    from benchmarks.common import configure_process

    configure_process()
    from reloc.evaluation.evaluator import evaluate, summarize_records
    from reloc.features.orb import OrbConfig
    from reloc.localization.localize import LocalizeConfig, load_localizer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--protocols", default=",".join(PROTOCOLS))
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a LocalizeConfig field for every query (repeatable)")
    ap.add_argument("--orb", action="append", default=[], metavar="KEY=VALUE",
                    help="an OrbConfig field of every map (repeatable)")
    ap.add_argument("--no-negatives", action="store_true")
    ap.add_argument("--workdir", type=Path, default=Path(__file__).resolve().parent / ".cache"
                    / "protocols", help="maps are kept here and reused by later runs")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "protocols.json")
    args = ap.parse_args(argv)
    protocols = [p for p in args.protocols.split(",") if p]
    modes = [m for m in args.modes.split(",") if m]
    overrides = _parse_set(args.set)
    orb = OrbConfig(**_parse_set(args.orb))
    args.workdir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    ratios: list[dict[str, Any]] = []
    per_query: dict[str, dict[str, list]] = {}
    t_start = time.perf_counter()
    specs = map_specs(args.data, protocols, args.workdir)
    for spec in specs:
        path = ensure_map(spec, args.data, args.workdir, orb)
        seq_dir = spec["folder"]
        neg = None
        if not args.no_negatives and spec["negatives"]:
            neg = recording_dir(args.data, OTHER[spec["sequence"]])
        for mode in modes:
            config = LocalizeConfig(**{**overrides, "retrieval": mode})
            loc = load_localizer(path, config)
            res = evaluate(seq_dir, loc, negatives_dir=neg, groundtruth=spec["groundtruth"])
            key = f"{spec['protocol']}/{spec['sequence']}/{mode}"
            acc = per_query.setdefault(key, {"queries": [], "negatives": []})
            acc["queries"] += res.queries
            acc["negatives"] += res.negatives or []
            print(f"{key} phase {spec['phase']}: {res.summary['n_localized']}/"
                  f"{res.summary['n_queries']} localized, within 5cm/5deg "
                  f"{res.summary['within']['5cm_5deg']:.3f}, 2cm/2deg "
                  f"{res.summary['within']['2cm_2deg']:.3f}"
                  + (f", negatives {res.summary['negatives']['n_accepted']}/"
                     f"{res.summary['negatives']['n']}" if res.summary["negatives"] else ""),
                  flush=True)
    gt_std: dict[str, Any] = {name: LocalizeConfig(**overrides).map_pose_std_m
                              for name in (FR1, FR3)}
    if any(s["sequence"] in (KITCHEN, KITCHEN_SFM) for s in specs):
        by_baseline = kitchen_groundtruth_error(args.data)
        gt_std[KITCHEN] = gt_std[KITCHEN_SFM] = by_baseline
        print("7-Scenes: the two ground truths give each a relative error, by baseline, of "
              + ", ".join(
                  f"{s * 1000:.1f} mm at {d * 100:.0f} cm"
                  for d, s in zip(by_baseline.baseline_m, by_baseline.std_m, strict=True)),
              flush=True)
    for key, acc in per_query.items():
        protocol, sequence, mode = key.split("/")
        summary = summarize_records(acc["queries"], acc["negatives"],
                                    groundtruth_std_m=gt_std[sequence],
                                    map_pose_std_m=LocalizeConfig(**overrides).map_pose_std_m)
        rows.append(_row(summary, protocol, sequence, mode))
    for protocol in sorted({s["protocol"] for s in specs}):
        for name in (FR1, FR3, KITCHEN, KITCHEN_SFM):
            ix = per_query.get(f"{protocol}/{name}/index")
            ex = per_query.get(f"{protocol}/{name}/exact")
            if not ix or not ex:
                continue
            a = np.array([q.trans_err_m if q.localized else np.nan for q in ix["queries"]])
            b = np.array([q.trans_err_m if q.localized else np.nan for q in ex["queries"]])
            if np.isfinite(a).any() and np.isfinite(b).any():
                r, lo, hi = bootstrap_ratio(a, b)
                ratios.append({"protocol": protocol, "sequence": name.replace("rgbd_dataset_", ""),
                               "quantity": "median translation error, index / exact",
                               "ratio": r, "ci95_low": lo, "ci95_high": hi})
    cols = ["protocol", "sequence", "split", "mode", "queries", "localized", "within_1cm_1deg",
            "within_2cm_2deg", "within_5cm_5deg", "within_10cm_10deg", "median_cm", "p90_cm",
            "max_cm", "median_deg", "false_accepts", "worse_5cm_5deg", "inside_95",
            "recall_at_1", "ceiling",
            "latency_median_ms", "latency_p95_ms", "negatives", "negatives_accepted"]
    print()
    print_table(rows, cols)
    if ratios:
        print()
        print_table(ratios, ["protocol", "sequence", "quantity", "ratio", "ci95_low",
                             "ci95_high"])
    write_json(args.out, {
        "benchmark": "protocols", "protocols": protocols, "modes": modes,
        "config": dataclasses.asdict(LocalizeConfig(**overrides)), "orb_config": orb.to_dict(),
        "maps": [{k: (str(v) if k in ("folder", "groundtruth") and v is not None else v)
                  for k, v in s.items() if k != "build"} for s in specs],
        "dev_split": [d.replace("rgbd_dataset_", "") for d in DEV],
        "rows": rows, "ratios": ratios, "seconds": time.perf_counter() - t_start})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
