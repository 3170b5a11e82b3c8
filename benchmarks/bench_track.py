"""Tracking a whole recording against a sparse map: time per tracked frame against the
relocalization of the same frames, frame rate of ``reloc track``, ATE and frames posed.

For each shared recording (fr1_xyz: 266 frames at ~10 Hz; fr3_teddy: 100 at ~15 Hz), a map
of every 10th frame (``--stride 10``) is built, then:

1. one core (this process pinned to one CPU, ``LocalizeConfig(threads=1)``): every frame
   in turn is tracked by ``reloc.Tracker`` (tracked frames by OpenCV's detector, the
   default), tracked again by a second Tracker that uses the map's own detector, and
   relocalized from scratch by ``Localizer.localize`` (the same image; the trackers never
   see that answer), so the medians share the machine's drift frame by frame. Ratio =
   median tracked-frame time / median relocalization time (the target is <= 0.4), for
   each tracker; beside it the tracked frames' ORB extraction as a share of the
   relocalization time, and the relocalization's stages. Image reading is outside both.
2. two cores (a new process on CPUs 0-1, default settings): ``reloc track SEQ --map MAP``
   (its ``summary.json``: frames per second over the frame loop, image reading and the
   output included; ATE, frames posed), and beside it a relocalization-only loop in
   another new process (every frame read and ``Localizer.localize``d, map loaded first).

    python -m benchmarks.bench_track [--workdir benchmarks/.cache]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import (
    REPO_DIR,
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)

CACHE = Path(__file__).resolve().parent / ".cache"
RECORDINGS = {"fr1_xyz": "rgbd_dataset_freiburg1_xyz", "fr3_teddy": "rgbd_dataset_freiburg3_teddy"}
STRIDE = 10
WARMUP = 3  # frames localized before the timed run (numba's kernels, caches)

RELOC_ONLY = r"""
import json, sys, time
from reloc.core.process import configure_process
configure_process()
from reloc.io.streams import open_stream
from reloc.localization.localize import QueryInput, load_localizer
loc = load_localizer(sys.argv[2])
stream = open_stream(sys.argv[1], expected_size=(loc.camera.width, loc.camera.height))
frames = iter(stream)
first = next(frames)
loc.localize(QueryInput(first.image))  # warm-up (kernels), as reloc track's first frame
t0, n, ok = time.perf_counter(), 0, 0
for f in frames:
    ok += loc.localize(QueryInput(f.image, timestamp_s=f.timestamp_s)).localized
    n += 1
print(json.dumps({"frames_per_s": n / (time.perf_counter() - t0), "n": n, "n_localized": ok}))
"""


def ensure_map(seq: Path, workdir: Path) -> Path:
    from reloc.build.builder import build_map

    out = workdir / f"track-{seq.name}-s{STRIDE}.h5"
    if not out.exists():
        build_map(seq, out, stride=STRIDE, jobs=2, overwrite=True)
    return out


def one_core(seq: Path, map_path: Path) -> dict:
    """Track every frame and relocalize it too, in turn, on one CPU (see the docstring)."""
    from reloc.io.streams import open_stream
    from reloc.localization.localize import LocalizeConfig, QueryInput, load_localizer
    from reloc.localization.tracker import TrackConfig, Tracker

    loc = load_localizer(map_path, LocalizeConfig(threads=1))
    stream = open_stream(seq, expected_size=(loc.camera.width, loc.camera.height))
    frames = list(stream)  # read first: image reading is outside both timings
    for f in frames[:WARMUP]:
        loc.localize(QueryInput(f.image))
    tracker = Tracker(loc)
    other = Tracker(loc, TrackConfig(detector=None))  # tracked frames by the map's detector
    track_ms: dict[str, list[float]] = {"tracked": [], "relocalized": [], "lost": []}
    reloc_ms: list[float] = []
    extract_ms: list[float] = []  # of the tracked frames (the tracker's detector)
    other_ms: dict[str, list[float]] = {"tracked": [], "extract": []}
    reloc_stages: dict[str, list[float]] = {}
    records = []
    other_records = []
    n_reloc_ok = 0
    for f in frames:
        q = QueryInput(f.image, name=f.name, timestamp_s=f.timestamp_s,
                       gt_t_world_cam=f.gt_t_world_cam)
        t0 = time.perf_counter()
        out = tracker.track(q)
        track_ms[out.status].append((time.perf_counter() - t0) * 1e3)
        if out.status == "tracked":
            extract_ms.append(out.timings_ms["extract"])
        t0 = time.perf_counter()
        o = other.track(q)
        if o.status == "tracked":
            other_ms["tracked"].append((time.perf_counter() - t0) * 1e3)
            other_ms["extract"].append(o.timings_ms["extract"])
        other_records.append({"status": o.status, "timestamp_s": o.timestamp_s,
                              "t_world_cam": o.t_world_cam, "gt_t_world_cam": f.gt_t_world_cam,
                              "total_ms": o.timings_ms["total"]})
        t0 = time.perf_counter()
        res = loc.localize(QueryInput(f.image))
        reloc_ms.append((time.perf_counter() - t0) * 1e3)
        n_reloc_ok += res.localized
        for k, v in res.timings_ms.items():
            reloc_stages.setdefault(k, []).append(v)
        records.append({"status": out.status, "timestamp_s": out.timestamp_s,
                        "t_world_cam": out.t_world_cam, "gt_t_world_cam": f.gt_t_world_cam,
                        "total_ms": out.timings_ms["total"]})
    from reloc.evaluation.tracking import tracking_summary

    s = tracking_summary(records)
    so = tracking_summary(other_records)
    tracked, reloc = median(track_ms["tracked"]), median(reloc_ms)
    return {
        "detector": tracker.config.detector,
        "n_frames": len(frames), "n_tracked": s["n_tracked"],
        "n_relocalized": s["n_relocalized"], "n_lost": s["n_lost"],
        "posed_rate": s["posed_rate"],
        "ate_rmse_m": s["ate_m"]["rmse"] if s.get("ate_m") else None,
        "rpe_trans_rmse_m": s["rpe_trans_m"]["rmse"] if s.get("rpe_trans_m") else None,
        "n_off_10cm_10deg": s.get("n_off_10cm_10deg"),
        "tracked_ms": {"median": tracked, "p95": percentile(track_ms["tracked"], 95),
                       "extract_median": median(extract_ms)},
        "relocalized_frames_ms": (median(track_ms["relocalized"])
                                  if track_ms["relocalized"] else None),
        "relocalization_ms": {"median": reloc, "p95": percentile(reloc_ms, 95),
                              "n": len(reloc_ms), "n_localized": n_reloc_ok,
                              "stages_median": {k: median(v) for k, v in reloc_stages.items()}},
        "extract_share_of_relocalization": median(extract_ms) / reloc,
        "ratio": tracked / reloc,
        "map_detector": {  # the same frames tracked with the map's own detector, same run
            "posed_rate": so["posed_rate"],
            "ate_rmse_m": so["ate_m"]["rmse"] if so.get("ate_m") else None,
            "n_off_10cm_10deg": so.get("n_off_10cm_10deg"),
            "tracked_ms_median": median(other_ms["tracked"]),
            "extract_median": median(other_ms["extract"]),
            "ratio": median(other_ms["tracked"]) / reloc},
    }


def two_cores(seq: Path, map_path: Path, all_cpus: set[int]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO_DIR)}

    def pinned() -> None:
        os.sched_setaffinity(0, set(sorted(all_cpus)[:2]))

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "track"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "reloc", "track", str(seq), "--map",
                        str(map_path), "-o", str(out), "-q"], check=True, env=env,
                       preexec_fn=pinned, timeout=1200)
        wall = time.perf_counter() - t0
        s = json.loads((out / "summary.json").read_text())
    run = subprocess.run([sys.executable, "-c", RELOC_ONLY, str(seq), str(map_path)],
                         check=True, env=env, preexec_fn=pinned, capture_output=True,
                         text=True, timeout=1200)
    reloc = json.loads(run.stdout.strip().splitlines()[-1])
    return {"track_frames_per_s": s["frames_per_s"], "track_command_wall_s": wall,
            "track_posed_rate": s["posed_rate"],
            "track_ate_rmse_m": s["ate_m"]["rmse"] if s.get("ate_m") else None,
            "track_tracked_ms_median": s["ms"]["tracked"]["median"],
            "relocalization_only_frames_per_s": reloc["frames_per_s"],
            "relocalization_only_localized": reloc["n_localized"] / max(reloc["n"], 1)}


def main() -> None:
    configure_process()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=CACHE)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "track.json")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    data = shared_data_dir() / "tum"
    all_cpus = os.sched_getaffinity(0)
    maps = {name: ensure_map(data / d, args.workdir) for name, d in RECORDINGS.items()}
    os.sched_setaffinity(0, {min(all_cpus)})  # one core from here on (this process)
    results = {}
    for name, d in RECORDINGS.items():
        results[name] = {"one_core": one_core(data / d, maps[name])}
    for name, d in RECORDINGS.items():
        results[name]["two_cores"] = two_cores(data / d, maps[name], all_cpus)
    rows = []
    for name, r in results.items():
        a, b = r["one_core"], r["two_cores"]
        rows.append({"recording": name, "frames": a["n_frames"],
                     "posed %": 100 * a["posed_rate"],
                     "ATE cm": None if a["ate_rmse_m"] is None else 100 * a["ate_rmse_m"],
                     "off >10cm/10deg": a["n_off_10cm_10deg"],
                     "tracked ms": a["tracked_ms"]["median"],
                     "of which extract": a["tracked_ms"]["extract_median"],
                     "reloc ms": a["relocalization_ms"]["median"], "ratio": a["ratio"],
                     "map's detector: tracked ms": a["map_detector"]["tracked_ms_median"],
                     "ratio ": a["map_detector"]["ratio"],
                     "ATE cm ": 100 * (a["map_detector"]["ate_rmse_m"] or float("nan")),
                     "track fps (2 cores)": b["track_frames_per_s"],
                     "reloc-only fps (2 cores)": b["relocalization_only_frames_per_s"],
                     "track posed % (2 cores)": 100 * b["track_posed_rate"]})
    print_table(rows, list(rows[0]))
    write_json(args.out, {"map_stride": STRIDE, "recordings": results,
                          "definitions": __doc__})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
