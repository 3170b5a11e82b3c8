"""Growth: end-to-end query time, map load, build, memory and file size against map size.

    python -m benchmarks.bench_growth [--sizes 1000,10000,100000] [--workdir DIR] [--keep]
        [--real TUM_DIR] [--distractor TUM_DIR]   (other sequences than the shared two)

How the maps are made
---------------------
Every map holds the *real* map of the shared fr1_xyz sequence -- ``reloc
build-map`` with every 5th frame held out: 211 mapped frames with their real ORB
features and depth-backed 3D points -- plus ``size - 211`` *distractor* frames, so
that the queries have one true place among many others. Distractor frame j is a
copy of mapped frame s = j mod 75 of the shared fr3_teddy map (every 5th frame held
out; a different room), changed as follows (``--real`` and ``--distractor`` choose
other sequences; the counts then change accordingly):

* descriptors: every descriptor XORed with a bit-flip mask in which each of the
  256 bits is set independently with probability ``--flip-prob`` (default 0.05,
  ~13 bits), the masks drawn uniformly from a pool of 2^18 independently generated
  masks (as in ``bench_retrieval``);
* keypoints (x, y, size, angle, octave, response) and undistorted keypoints: the
  source's, with x and y moved by N(0, 1 px) each (both arrays by the same amount)
  and the response scaled by exp(N(0, 0.1^2));
* depth and 3D points: the source's, in the camera frame; the frame's pose is the
  source's pose moved by (100 m * (j + 1), 0, 0), and so are its world points: every
  distractor is a place of its own, far from the others.

The queries are the 54 held-out *real* fr1_xyz images with ground truth,
localized end to end by ``Localizer.localize`` (ORB extraction, index retrieval,
matching, PnP verification, pose refinement, homography and essential matrix), with
the map's stored ``ivf`` index and the default settings. A localization more than
1 m from the ground truth went to a distractor and is counted as ``wrong_place``.

What is measured (each map size in fresh processes)
----------------------------------------------------
* ``build``: the real fr1 ``build_map`` (ORB on 211 images, in this run, no index)
  gives seconds per frame; ``extract_s`` is that times the map size (a projection:
  the distractors are synthesized, not extracted). ``index_s`` is the training and
  filling of the ivf index over all descriptors; ``write_s`` writing and sealing the
  HDF5 file (SHA-256 of the whole file included). Peak RSS of the build process.
* ``load_s``: ``read_map`` (integrity check over the whole file, tables; the
  per-feature arrays are memory maps) plus ``Localizer`` (index deserialization),
  median of 3 loads in one process; the file was just written, so it is in the page
  cache (a cold read from disk adds the disk's time for the file size).
* memory after load and after the queries: RSS and its anonymous part (RssAnon:
  memory the process owns; the rest is file-backed map pages, shared between
  processes and reclaimable); the peak of RssAnon while querying and while building
  (sampled every 50 ms) and the peak RSS (which counts the touched file pages too).
* ``query``: median and p95 over the 54 queries (after 3 warm-up queries), the
  stage medians, localized share, median translation / rotation error.
* ``file``: size of the map file.

Results: a table on stdout, JSON at ``--out`` and a plot at ``--plot``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    median,
    print_table,
    shared_data_dir,
    write_json,
)

POOL_BITS = 18
OFFSET_M = 100.0
REAL_SEQUENCE = "rgbd_dataset_freiburg1_xyz"
DISTRACTOR_SEQUENCE = "rgbd_dataset_freiburg3_teddy"
HOLDOUT_EVERY = 5
WRONG_PLACE_M = 1.0
WARMUP = 3


def _status(key: str) -> int:
    """A /proc/self/status value in bytes (0 where unknown)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class AnonPeak:
    """The peak of RssAnon (memory the process owns, without file-backed map pages),
    sampled every 50 ms in a thread while in the ``with`` block."""

    def __init__(self) -> None:
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _status("RssAnon"))
            self._stop.wait(0.05)

    def __enter__(self) -> AnonPeak:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _status("RssAnon"))


# ------------------------------------------------------------------ building (subprocess)


def _flip_pool(rng: np.random.Generator, flip_prob: float) -> np.ndarray:
    return np.concatenate([np.packbits(rng.random((1 << 16, 256), np.float32) < flip_prob,
                                       axis=1) for _ in range(1 << (POOL_BITS - 16))])


def synthesize_map(real, distractor, size: int, flip_prob: float, seed: int, scratch: Path):
    """The map of ``size`` frames described in the module docstring (a ``MapData``).

    The per-feature arrays are written into memory-mapped scratch files in
    ``scratch`` (disk, not RAM: at 10^5 frames they hold ~9 GB).
    """
    from reloc.mapdb import Features, FrameTable, MapData

    n_real = real.n_frames
    n_dis = size - n_real
    if n_dis < 0:
        raise SystemExit(f"size {size} is below the real map's {n_real} frames")
    rng = np.random.default_rng(seed)
    pool = _flip_pool(rng, flip_prob)
    src = np.arange(n_dis) % distractor.n_frames
    src_off = distractor.feature_offsets
    counts = np.diff(src_off)[src]
    n_real_feat = int(real.feature_offsets[-1])
    offsets = np.concatenate([real.feature_offsets,
                              n_real_feat + np.cumsum(counts)]).astype(np.int64)
    n = int(offsets[-1])
    widths = {"keypoints": 6, "keypoints_undist": 2, "descriptors": 32, "depth_m": None,
              "points_cam": 3, "points_world": 3}
    arrays = {}
    for name, width in widths.items():
        dtype = getattr(real.features, name).dtype
        shape = (n,) if width is None else (n, width)
        arrays[name] = np.lib.format.open_memmap(scratch / f"{name}.npy", mode="w+",
                                                 dtype=dtype, shape=shape)
        arrays[name][:n_real_feat] = getattr(real.features, name)
    dis_pose = distractor.frames.t_world_cam[src].copy()
    dis_pose[:, 0] += OFFSET_M * (np.arange(n_dis) + 1)
    step = 4096
    for j0 in range(0, n_dis, step):
        j1 = min(n_dis, j0 + step)
        a, b = int(offsets[n_real + j0]), int(offsets[n_real + j1])
        # the source row behind every synthetic row of distractors j0..j1
        rows = np.arange(a, b) + np.repeat(src_off[src[j0:j1]] - offsets[n_real + j0:
                                                                      n_real + j1],
                                           counts[j0:j1])
        sf = distractor.features
        arrays["descriptors"][a:b] = np.bitwise_xor(sf.descriptors[rows],
                                                    pool[rng.integers(0, len(pool), b - a)])
        jitter = rng.normal(0.0, 1.0, (b - a, 2)).astype(np.float32)
        kp = sf.keypoints[rows].copy()
        kp[:, :2] += jitter
        kp[:, 5] *= np.exp(rng.normal(0.0, 0.1, b - a)).astype(np.float32)
        arrays["keypoints"][a:b] = kp
        arrays["keypoints_undist"][a:b] = sf.keypoints_undist[rows] + jitter
        arrays["depth_m"][a:b] = sf.depth_m[rows]
        arrays["points_cam"][a:b] = sf.points_cam[rows]
        shift = np.repeat(OFFSET_M * (np.arange(j0, j1) + 1), counts[j0:j1]).astype(np.float32)
        pw = sf.points_world[rows].copy()
        pw[:, 0] += shift
        arrays["points_world"][a:b] = pw
    for arr in arrays.values():
        arr.flush()
    frames = FrameTable(
        index=np.concatenate([real.frames.index, -1 - np.arange(n_dis)]).astype(np.int64),
        timestamp_s=np.concatenate([real.frames.timestamp_s,
                                    distractor.frames.timestamp_s[src]]),
        rgb=list(real.frames.rgb) + [f"distractor/{j}.png" for j in range(n_dis)],
        depth=list(real.frames.depth) + [f"distractor/{j}.png" for j in range(n_dis)],
        t_world_cam=np.concatenate([real.frames.t_world_cam, dis_pose]),
    )
    return MapData(
        camera=real.camera, orb_config=real.orb_config, frames=frames,
        feature_offsets=offsets, features=Features(**arrays), heldout=real.heldout,
        sequence_dir=real.sequence_dir, sequence_name=f"{real.sequence_name}+{n_dis}dis",
        max_dt_s=real.max_dt_s, holdout_every=real.holdout_every,
        holdout_offset=real.holdout_offset,
        build={"benchmark": "bench_growth", "distractors": n_dis, "flip_prob": flip_prob,
               "seed": seed},
    )


def build_worker(args: argparse.Namespace) -> dict[str, Any]:
    """Synthesize, index and write the map of ``args.size`` frames; returns timings."""
    from reloc.index import DEFAULT_INDEX, build_index, use_default_threads
    from reloc.mapdb import read_map, write_map

    use_default_threads()
    with AnonPeak() as anon:
        out = _build(args, build_index, DEFAULT_INDEX, read_map, write_map)
    return {**out, "peak_anon": anon.peak}


def _build(args, build_index, kind, read_map, write_map) -> dict[str, Any]:
    real = read_map(args.real_map, load_index=False, mmap=False)
    distractor = read_map(args.distractor_map, load_index=False, mmap=False)
    with tempfile.TemporaryDirectory(dir=args.workdir) as scratch:
        t = time.perf_counter()
        data = synthesize_map(real, distractor, args.size, args.flip_prob, args.seed,
                              Path(scratch))
        synth_s = time.perf_counter() - t
        t = time.perf_counter()
        index = build_index(kind, data.features.descriptors)
        index_s = time.perf_counter() - t
        data.index_blob = index.serialize()
        data.index_kind, data.index_params = index.kind, dict(index.params)
        del index
        t = time.perf_counter()
        write_map(args.map, data, overwrite=True)
        write_s = time.perf_counter() - t
    return {"synth_s": synth_s, "index_s": index_s, "write_s": write_s,
            "frames": data.n_frames, "features": len(data.features),
            "index_params": data.index_params, "peak_rss": _peak_rss()}


# ------------------------------------------------------------------ querying (subprocess)


def query_worker(args: argparse.Namespace) -> dict[str, Any]:
    """Load the map (3 times) and localize its held-out real frames end to end."""

    with AnonPeak() as anon:
        out = _query(args)
    return {**out, "peak_anon": anon.peak}


def _query(args: argparse.Namespace) -> dict[str, Any]:
    from benchmarks.bench_query import run_queries
    from reloc.localize import LocalizeConfig, Localizer
    from reloc.mapdb import read_map

    loads = []
    for _ in range(3):
        loc = None
        t = time.perf_counter()
        data = read_map(args.map)
        loc = Localizer(data, LocalizeConfig(retrieval="index"))
        loads.append(time.perf_counter() - t)
    after_load = {"rss": _status("VmRSS"), "rss_anon": _status("RssAnon")}
    todo = [i for i in range(len(data.heldout)) if np.isfinite(data.heldout.t_world_cam[i]).all()]
    res = run_queries(loc, data, todo, warmup=WARMUP, wrong_place_m=WRONG_PLACE_M)
    return {"load_s": loads, "queries": res["n"], "localized": res["localized"],
            "wrong_place": res["wrong_place"], "median_ms": res["median_ms"],
            "p95_ms": res["p95_ms"], "stage_median_ms": res["stage_median_ms"],
            "median_trans_cm": 100 * res["median_trans_err_m"],
            "median_rot_deg": res["median_rot_err_deg"], "after_load": after_load,
            "after_queries": {"rss": _status("VmRSS"), "rss_anon": _status("RssAnon")},
            "peak_rss": _peak_rss()}


# ------------------------------------------------------------------------------ driver


def _run(role: str, **kw: Any) -> dict[str, Any]:
    """Run ``role`` in a fresh interpreter (for its own memory figures); returns its JSON."""
    cmd = [sys.executable, "-m", "benchmarks.bench_growth", "--role", role]
    for k, v in kw.items():
        cmd += [f"--{k.replace('_', '-')}", str(v)]
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout
    return json.loads(out.strip().splitlines()[-1])


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["frames"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    axes[0].plot(x, [r["query_median_ms"] for r in rows], "o-", label="median")
    axes[0].plot(x, [r["query_p95_ms"] for r in rows], "s--", label="p95")
    axes[0].axhline(60, color="grey", lw=0.8, ls=":", label="60 ms")
    axes[0].set_ylabel("query, end to end (ms)")
    axes[0].set_ylim(bottom=0)
    axes[0].legend()
    axes[1].plot(x, [r["load_s"] for r in rows], "o-", label="map load")
    axes[1].plot(x, [r["index_s"] for r in rows], "s--", label="index build")
    axes[1].set_ylabel("seconds")
    axes[1].set_yscale("log")
    axes[1].legend()
    axes[2].plot(x, [r["file_MB"] / 1024 for r in rows], "o-", label="file")
    axes[2].plot(x, [r["anon_after_queries_MB"] / 1024 for r in rows], "s--",
                 label="process memory (anon)")
    axes[2].set_ylabel("GiB")
    axes[2].set_yscale("log")
    axes[2].legend()
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("map frames")
        ax.grid(alpha=0.3)
    fig.suptitle("reloc growth: real fr1_xyz map + synthetic distractor frames")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000",
                    help="comma-separated map sizes in frames (>= 211); 100000 needs ~25 GB "
                         "of disk in --workdir, ~12 GB of RAM and ~15 min")
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--real", type=Path, default=None,
                    help="TUM sequence of the real map and the queries "
                         "(default: the shared fr1_xyz)")
    ap.add_argument("--distractor", type=Path, default=None,
                    help="TUM sequence the distractors are copied from "
                         "(default: the shared fr3_teddy)")
    ap.add_argument("--workdir", type=Path, default=None,
                    help="where maps and scratch files go (default: a temporary folder)")
    ap.add_argument("--flip-prob", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", action="store_true",
                    help="keep the maps in --workdir, and query (not rebuild) the maps an "
                         "earlier --keep run left there with the same settings")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "growth.json")
    ap.add_argument("--plot", type=Path,
                    default=Path(__file__).resolve().parents[1] / "docs" / "growth.png")
    # internal: one step in a subprocess
    ap.add_argument("--role", choices=("build", "query"), help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--map", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--real-map", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--distractor-map", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "build":
        print(json.dumps(build_worker(args)))
        return
    if args.role == "query":
        print(json.dumps(query_worker(args)))
        return

    from reloc.build import build_map

    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        work = Path(args.workdir) if (args.workdir and args.keep) else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        real_map, dis_map = work / "real_fr1.h5", work / "distractor_fr3.h5"
        t = time.perf_counter()
        real_dir = args.real or args.data / "tum" / REAL_SEQUENCE
        dis_dir = args.distractor or args.data / "tum" / DISTRACTOR_SEQUENCE
        rep = build_map(real_dir, real_map, overwrite=True,
                        holdout_every=HOLDOUT_EVERY, index="none", jobs=1)
        s_per_frame = (time.perf_counter() - t) / rep.n_mapped
        build_map(dis_dir, dis_map, overwrite=True,
                  holdout_every=HOLDOUT_EVERY, index="none")
        print(f"real fr1 build: {rep.n_mapped} frames, {s_per_frame * 1e3:.1f} ms per frame "
              f"(jobs 1)", flush=True)
        rows = []
        for size in sizes:
            path = work / f"growth_{size}.h5"
            sidecar = path.with_suffix(".build.json")
            settings = {"size": size, "flip_prob": args.flip_prob, "seed": args.seed,
                        "real": str(Path(real_dir).resolve()),
                        "distractor": str(Path(dis_dir).resolve())}
            if args.keep and path.is_file() and sidecar.is_file() and \
                    json.loads(sidecar.read_text()).get("settings") == settings:
                b = json.loads(sidecar.read_text())  # --keep: the map of an earlier run
                print(f"{size} frames: reusing {path} (built {b['built_utc']})", flush=True)
            else:
                b = _run("build", size=size, map=path, real_map=real_map,
                         distractor_map=dis_map, workdir=work, flip_prob=args.flip_prob,
                         seed=args.seed)
                b.update(settings=settings,
                         built_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
                sidecar.write_text(json.dumps(b))
            q = _run("query", map=path)
            row = {"frames": b["frames"], "features": b["features"],
                   "query_median_ms": q["median_ms"], "query_p95_ms": q["p95_ms"],
                   "localized": f"{q['localized']}/{q['queries']}",
                   "wrong_place": q["wrong_place"],
                   "median_trans_cm": q["median_trans_cm"],
                   "median_rot_deg": q["median_rot_deg"],
                   "load_s": median(q["load_s"]),
                   "extract_s": s_per_frame * b["frames"],
                   "index_s": b["index_s"], "write_s": b["write_s"],
                   "file_MB": path.stat().st_size / 2**20,
                   "anon_after_load_MB": q["after_load"]["rss_anon"] / 2**20,
                   "anon_after_queries_MB": q["after_queries"]["rss_anon"] / 2**20,
                   "rss_after_queries_MB": q["after_queries"]["rss"] / 2**20,
                   "peak_rss_query_MB": q["peak_rss"] / 2**20,
                   "peak_anon_query_MB": q["peak_anon"] / 2**20,
                   "peak_rss_build_MB": b["peak_rss"] / 2**20,
                   "peak_anon_build_MB": b["peak_anon"] / 2**20,
                   "stage_median_ms": q["stage_median_ms"], "index_params": b["index_params"],
                   "synth_s": b["synth_s"], "load_all_s": q["load_s"],
                   "built_utc": b["built_utc"]}
            rows.append(row)
            print(f"{size} frames: query median {row['query_median_ms']:.1f} ms, "
                  f"load {row['load_s']:.2f} s, index {row['index_s']:.0f} s", flush=True)
            if not args.keep:
                path.unlink()
                sidecar.unlink()
    cols = ["frames", "query_median_ms", "query_p95_ms", "localized", "wrong_place",
            "median_trans_cm", "load_s", "extract_s", "index_s", "write_s", "file_MB",
            "anon_after_queries_MB", "rss_after_queries_MB", "peak_anon_query_MB",
            "peak_anon_build_MB"]
    print()
    print_table(rows, cols)
    print("stage medians (ms): " + "; ".join(
        f"{r['frames']}: " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_median_ms"].items())
        for r in rows))
    write_json(args.out, {"benchmark": "growth", "sizes": sizes, "flip_prob": args.flip_prob,
                          "seed": args.seed, "real_s_per_frame": s_per_frame,
                          "load_average": list(os.getloadavg()), "rows": rows})
    _plot(rows, args.plot)
    print(f"wrote {args.out} and {args.plot}")


if __name__ == "__main__":
    main()
