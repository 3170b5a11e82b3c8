"""Growth: end-to-end query time, map load, build, memory and file size against map size.

    python -m benchmarks.bench_growth [--sizes 1000,10000,100000] [--workdir DIR] [--keep]
        [--exact-queries N] [--real TUM_DIR] [--distractor TUM_DIR]

How the maps are made
---------------------
Every map holds the *real* map of the shared fr1_xyz sequence -- ``reloc
build-map`` with every 5th frame held out: 211 mapped frames with their real ORB
features and depth-backed 3D points -- plus ``size - 211`` *distractor* frames: real
frames of another indoor scene, each at a place of its own near the real one.
Distractor j copies mapped frame s = j mod 75 of the shared fr3_teddy map (every 5th
frame held out; another room), changed as follows (``--real`` and ``--distractor``
choose other sequences; the counts then change accordingly):

* descriptors: XORed with a bit-flip mask in which each of the 256 bits is set
  independently with probability ``--flip-prob`` (default 0.05, ~13 bits), the
  masks drawn uniformly from a pool of 2^18 independently generated masks (as in
  ``bench_retrieval``);
* keypoints (x, y, size, angle, octave, response) and undistorted keypoints: the
  source's, with x and y moved by N(0, 1 px) each (both arrays by the same amount)
  and the response scaled by exp(N(0, 0.1^2));
* depth and camera-frame points ``points_cam``: the source's;
* pose: camera centre c_j uniform in the bounding box of the real map's camera
  centres enlarged by 2 m in x and y and by 0.5 m in z (z is the vertical of the
  TUM ground truth), rotation R_j = Rz(theta_j) R_s with theta_j uniform in
  [0, 2 pi) -- a turn about the vertical on top of the source's orientation, so the
  camera stays upright. Its world points are R_j points_cam + c_j, computed in
  float64 and stored float32: the same coordinate range as the real map (no
  quantisation), so a distractor that matches a query *can* pass PnP and be counted.

The queries are the 54 held-out *real* fr1_xyz images with ground truth, localized
end to end by ``Localizer.localize`` (ORB extraction, index retrieval, matching, PnP
verification, pose refinement, homography and essential matrix) with the map's
stored ``ivf`` index and the default settings. ``wrong_place``: localized more than
1 m from the ground truth; ``off_5cm5deg``: localized more than 5 cm or 5 degrees
off (the wrong places included). Pose errors: camera-centre distance and the angle
of the relative rotation.

The can-fail check (first, at the smallest size, on a map of its own)
--------------------------------------------------------------------
The smallest map plus a *planted* copy of each query's true view, posed elsewhere.
The true view is the frame of the real sequence nearest to the query's ground
truth when the sequence is mapped without a hold-out (``build_map`` with
holdout_every 0), i.e. the query's own frame as a map would hold it. (A copy of the
nearest frame of the held-out map can never come first: it shares that frame's
features, and its flipped bits cost it votes.) It is copied like a distractor,
but with bits flipped at p = 0.02 and its own pose: the centre moved 1.5-3 m
horizontally in a uniform direction, turned about the vertical by 45-180 degrees
either way. The queries run twice: with verification off (the answer is the stored
pose of the top retrieved candidate frame, retrieval only) and end to end. With
verification off, planted copies must come first and be counted as wrong places. If
none is, the benchmark could not have failed, and it exits non-zero before
measuring anything else.

What is measured (each map size in fresh processes)
----------------------------------------------------
* ``build``: the real fr1 ``build_map`` (ORB on 211 images, in this run, no index)
  gives seconds per frame; ``extract_s`` is that times the map size (a projection:
  the distractors are synthesized, not extracted). ``index_s`` is the training and
  filling of the ivf index over all descriptors; ``write_s`` writing and sealing the
  HDF5 file. Peak RSS of the build process. With ``--keep`` a map an earlier run
  left with the same settings is reused: the row says so and gives its build time.
* ``load_s``: ``read_map`` (integrity check of the small parts -- tables, centroids,
  block digests --, reading the tables; the per-feature arrays and the index lists are
  memory maps, their 4 KiB blocks checked when a query first reads them) plus
  ``Localizer`` (the index's coarse quantizer from its centroids), median of 3 loads in
  one process; the file was just written, so it is in the page cache (a cold read from
  disk adds the disk's time for what is read). ``first_query_ms``: the first query
  after the loads, which checks the blocks it touches (the first warm-up query).
* ``file_KiB_per_frame``: file size over mapped frames (1000 features per frame).
* memory after load and after the queries: RSS and its anonymous part (RssAnon:
  memory the process owns; the rest is file-backed map pages, shared between
  processes and reclaimable); the peak of RssAnon while querying and while building
  (sampled every 50 ms) and the peak RSS (which counts the touched file pages too).
* ``query``: median and p95 over the 54 queries (after 3 warm-up queries), the
  stage medians, localized share, median translation / rotation error.
* ``exact``: after those, ``--exact-queries`` of the same queries (evenly spread;
  default 5 up to 10^4 frames, 2 above) again with exact retrieval (every map frame
  matched in turn), in the same process (no warm-up of their own: they follow the
  index queries); the ratio of the medians of exact and index on those queries.
* ``file``: size of the map file.

Results: tables on stdout, JSON at ``--out`` (with the run's provenance: commit, command,
load average; see ``benchmarks.common``) and a plot at ``--plot``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    git_state,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)

RECIPE = 2  # version of the map recipe above: maps of another recipe are never reused
POOL_BITS = 18
REAL_SEQUENCE = "rgbd_dataset_freiburg1_xyz"
DISTRACTOR_SEQUENCE = "rgbd_dataset_freiburg3_teddy"
HOLDOUT_EVERY = 5
WRONG_PLACE_M = 1.0
OFF_M, OFF_DEG = 0.05, 5.0
WARMUP = 3
BOX_MARGIN_M = (2.0, 2.0, 0.5)  # distractor centres: real camera box enlarged by (x, y, z)
PLANT_FLIP_PROB = 0.02
PLANT_MOVE_M = (1.5, 3.0)
PLANT_TURN_DEG = (45.0, 180.0)
STEP = 1024  # copied frames per chunk while synthesizing
STAGES = ("extract", "retrieve", "match", "verify", "pose")


# ------------------------------------------------- the library, behind small functions
# Every use of reloc is here, so a change in its API is adapted in one place.


def lib_build_real(sequence: Path, out: Path, jobs: int | None,
                   holdout_every: int = HOLDOUT_EVERY) -> int:
    """``build_map`` of a TUM sequence (every ``holdout_every``-th frame held out, 0 =
    none), no index; returns the number of mapped frames."""
    from reloc.build.builder import build_map

    rep = build_map(sequence, out, overwrite=True, holdout_every=holdout_every, index="none",
                    **({} if jobs is None else {"jobs": jobs}))
    return rep.n_mapped


def lib_read_map(path: Path, full: bool = False):
    """A map file as ``MapData``; ``full``: arrays in RAM, no index (a source map)."""
    from reloc.mapfile.mapdb import read_map

    return read_map(path, load_index=False, mmap=False) if full else read_map(path)


def lib_assemble(real, frames: dict[str, Any], offsets: np.ndarray,
                 arrays: dict[str, np.ndarray], name: str, build: dict[str, Any]):
    """A ``MapData`` with ``real``'s camera, settings and queries and the given rows."""
    from reloc.mapfile.mapdb import Features, FrameTable, MapData

    return MapData(
        camera=real.camera, orb_config=real.orb_config, frames=FrameTable(**frames),
        feature_offsets=offsets, features=Features(**arrays), heldout=real.heldout,
        sequence_dir=real.sequence_dir, sequence_name=name, max_dt_s=real.max_dt_s,
        holdout_every=real.holdout_every, holdout_offset=real.holdout_offset, build=build)


def lib_index_and_write(data, path: Path) -> dict[str, Any]:
    """Build the default retrieval index into ``data`` and write the map; timings."""
    from reloc.mapfile.mapdb import write_map
    from reloc.retrieval.index import DEFAULT_INDEX, build_index, store_index, use_default_threads

    use_default_threads()
    t = time.perf_counter()
    index = build_index(DEFAULT_INDEX, data.features.descriptors)
    index_s = time.perf_counter() - t
    store_index(data, index)
    del index
    t = time.perf_counter()
    write_map(path, data, overwrite=True)
    return {"index_s": index_s, "write_s": time.perf_counter() - t,
            "index_params": data.index_params}


def lib_localizer(data, retrieval: str):
    """A ``Localizer`` with the default settings and ``retrieval`` "index" or "exact"."""
    from reloc.localization.localize import LocalizeConfig, Localizer

    return Localizer(data, LocalizeConfig(retrieval=retrieval))


def lib_query_rows(data) -> tuple[list[int], np.ndarray]:
    """The held-out frames with ground truth: their rows and ``t_world_cam`` (Q, 7)."""
    poses = np.asarray(data.heldout.t_world_cam, np.float64)
    todo = [i for i in range(len(poses)) if np.isfinite(poses[i]).all()]
    return todo, poses[todo]


def lib_queries(data) -> tuple[list[np.ndarray], np.ndarray]:
    """The held-out frames with ground truth: gray images and ``t_world_cam`` (Q, 7)."""
    from reloc.io.images import read_gray

    todo, poses = lib_query_rows(data)
    images = [read_gray(Path(data.sequence_dir) / data.heldout.rgb[i]) for i in todo]
    return images, poses


@dataclass
class Answer:
    """One query's answer: pose (TUM ``t_world_cam``) or None, best map frame, timings."""

    t_world_cam: np.ndarray | None
    best_frame: int | None
    total_ms: float
    stage_ms: dict[str, float] = field(default_factory=dict)


def lib_localize(localizer, image: np.ndarray) -> Answer:
    """End to end: ``Localizer.localize``, timed around the call."""
    from reloc.localization.localize import QueryInput

    t = time.perf_counter()
    r = localizer.localize(QueryInput(image))
    total_ms = (time.perf_counter() - t) * 1e3
    return Answer(r.t_world_cam if r.localized else None, r.best_frame, total_ms,
                  {k: r.timings_ms.get(k, 0.0) for k in STAGES})


def lib_top_candidate(localizer, image: np.ndarray) -> Answer:
    """Verification off: the stored pose of the top retrieved frame (retrieval only)."""
    t = time.perf_counter()
    cands = localizer.retrieve(localizer.extract(image))
    total_ms = (time.perf_counter() - t) * 1e3
    if not cands:
        return Answer(None, None, total_ms)
    f = int(cands[0].frame)
    return Answer(np.asarray(localizer.data.frames.t_world_cam[f], np.float64), f, total_ms)


# ------------------------------------------------------------------ poses and outcomes


def rotations(t_world_cam: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(t_world_cam, np.float64)[..., 3:7])  # xyzw


def pose_error(est: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """Camera-centre distance (m) and relative rotation angle (deg) of two TUM poses."""
    rel = rotations(est).inv() * rotations(gt)
    return float(np.linalg.norm(est[:3] - gt[:3])), float(np.degrees(rel.magnitude()))


def summarize(answers: list[Answer], gts: np.ndarray) -> dict[str, Any]:
    """Counts, timings and errors of answers to queries with ground truth ``gts``."""
    te, re = [], []
    loc = wrong = off = 0
    for a, gt in zip(answers, gts, strict=True):
        if a.t_world_cam is None:
            continue
        loc += 1
        dt, dr = pose_error(a.t_world_cam, gt)
        wrong += dt > WRONG_PLACE_M
        off += dt > OFF_M or dr > OFF_DEG
        if dt <= WRONG_PLACE_M:
            te.append(dt)
            re.append(dr)
    total = [a.total_ms for a in answers]
    return {"n": len(answers), "localized": loc, "wrong_place": wrong, "off_5cm5deg": off,
            "median_ms": median(total), "p95_ms": percentile(total, 95),
            "stage_median_ms": {k: median([a.stage_ms.get(k, 0.0) for a in answers])
                                for k in STAGES},
            "median_trans_cm": 100 * median(te), "median_rot_deg": median(re)}


# ------------------------------------------------------------------------- memory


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


def _memory() -> dict[str, int]:
    return {"rss": _status("VmRSS"), "rss_anon": _status("RssAnon")}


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


# ------------------------------------------------------------------ synthesizing maps


@dataclass
class CopyBlock:
    """Copies of frames of a source map, each with its own pose (see the docstring).

    frames (n,) source frame numbers; R_world_cam (n, 3, 3) and centre_world (n, 3)
    float64: the copies' poses; flip_prob: of each descriptor bit; name: the copies'
    image names are ``name/<j>.png``.
    """

    name: str
    source: Any
    frames: np.ndarray
    R_world_cam: np.ndarray
    centre_world: np.ndarray
    flip_prob: float


def turn_about_vertical(R_world_cam: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Rz(angle) R for each of the (n, 3, 3) rotations (world z is the vertical)."""
    axis = np.asarray(angle_rad, np.float64)[:, None] * np.array([0.0, 0.0, 1.0])
    return Rotation.from_rotvec(axis).as_matrix() @ R_world_cam


def distractor_block(real, source, n: int, flip_prob: float, seed: int) -> CopyBlock:
    """Distractor j: source frame j mod F at a random upright pose near the real map."""
    rng = np.random.default_rng([seed, 0])
    frames = np.arange(n) % source.n_frames
    centres = np.asarray(real.frames.t_world_cam, np.float64)[:, :3]
    margin = np.asarray(BOX_MARGIN_M)
    lo, hi = centres.min(axis=0) - margin, centres.max(axis=0) + margin
    centre = lo + (hi - lo) * rng.random((n, 3))
    R = turn_about_vertical(rotations(source.frames.t_world_cam[frames]).as_matrix(),
                            rng.uniform(0.0, 2 * np.pi, n))
    return CopyBlock("distractor", source, frames, R, centre, flip_prob)


def nearest_mapped_frames(data, gts: np.ndarray) -> np.ndarray:
    """The mapped frame whose camera centre is nearest to each ground-truth pose."""
    centres = np.asarray(data.frames.t_world_cam, np.float64)[:, :3]
    d = np.linalg.norm(gts[:, None, :3] - centres[None], axis=2)
    return d.argmin(axis=1)


def planted_block(full, gts: np.ndarray, seed: int) -> CopyBlock:
    """A near-copy of each query's true view -- the frame of ``full`` (the sequence mapped
    without a hold-out) nearest to its ground truth: its own frame -- posed elsewhere."""
    rng = np.random.default_rng([seed, 1])
    frames = np.unique(nearest_mapped_frames(full, gts))
    n = len(frames)
    pose = np.asarray(full.frames.t_world_cam, np.float64)[frames]
    move = rng.uniform(*PLANT_MOVE_M, n)
    heading = rng.uniform(0.0, 2 * np.pi, n)
    centre = pose[:, :3] + move[:, None] * np.stack(
        [np.cos(heading), np.sin(heading), np.zeros(n)], axis=1)
    turn = np.radians(rng.uniform(*PLANT_TURN_DEG, n)) * rng.choice([-1.0, 1.0], n)
    R = turn_about_vertical(rotations(pose).as_matrix(), turn)
    return CopyBlock("planted", full, frames, R, centre, PLANT_FLIP_PROB)


def _flip_pool(rng: np.random.Generator, flip_prob: float) -> np.ndarray:
    return np.concatenate([np.packbits(rng.random((1 << 16, 256), np.float32) < flip_prob,
                                       axis=1) for _ in range(1 << (POOL_BITS - 16))])


def _write_copies(block: CopyBlock, arrays: dict[str, np.ndarray], out_offsets: np.ndarray,
                  rng: np.random.Generator) -> None:
    """Fill the rows of ``block``'s copies (their ``out_offsets``, (n+1,)) in ``arrays``."""
    pool = _flip_pool(rng, block.flip_prob)
    sf = block.source.features
    src_off = block.source.feature_offsets
    counts = np.diff(out_offsets)
    for j0 in range(0, len(block.frames), STEP):
        j1 = min(len(block.frames), j0 + STEP)
        a, b = int(out_offsets[j0]), int(out_offsets[j1])
        copy = np.repeat(np.arange(j0, j1), counts[j0:j1])  # the copy behind every row
        rows = np.arange(a, b) + (src_off[block.frames] - out_offsets[:-1])[copy]
        arrays["descriptors"][a:b] = np.bitwise_xor(sf.descriptors[rows],
                                                    pool[rng.integers(0, len(pool), b - a)])
        jitter = rng.normal(0.0, 1.0, (b - a, 2)).astype(np.float32)
        kp = sf.keypoints[rows].copy()
        kp[:, :2] += jitter
        kp[:, 5] *= np.exp(rng.normal(0.0, 0.1, b - a)).astype(np.float32)
        arrays["keypoints"][a:b] = kp
        arrays["keypoints_undist"][a:b] = sf.keypoints_undist[rows] + jitter
        arrays["depth_m"][a:b] = sf.depth_m[rows]
        pc = np.asarray(sf.points_cam[rows], np.float64)
        arrays["points_cam"][a:b] = pc
        pw = np.einsum("nij,nj->ni", block.R_world_cam[copy], pc) + block.centre_world[copy]
        arrays["points_world"][a:b] = pw.astype(np.float32)


def synthesize_map(real, blocks: list[CopyBlock], seed: int, scratch: Path, name: str):
    """The real map followed by the copies of ``blocks`` (a ``MapData``).

    The per-feature arrays are written into memory-mapped scratch files in
    ``scratch`` (disk, not RAM: at 10^5 frames they hold ~9 GB).
    """
    n_real_feat = int(real.feature_offsets[-1])
    offsets = [np.asarray(real.feature_offsets, np.int64)]
    for blk in blocks:
        counts = np.diff(blk.source.feature_offsets)[blk.frames]
        offsets.append(offsets[-1][-1] + np.cumsum(counts))
    all_offsets = np.concatenate(offsets).astype(np.int64)
    n = int(all_offsets[-1])
    widths = {"keypoints": 6, "keypoints_undist": 2, "descriptors": 32, "depth_m": None,
              "points_cam": 3, "points_world": 3}
    arrays = {}
    for key, width in widths.items():
        dtype = getattr(real.features, key).dtype
        arrays[key] = np.lib.format.open_memmap(scratch / f"{key}.npy", mode="w+", dtype=dtype,
                                                shape=(n,) if width is None else (n, width))
        arrays[key][:n_real_feat] = getattr(real.features, key)
    frames: dict[str, Any] = {k: [getattr(real.frames, k)] for k in
                              ("index", "timestamp_s", "t_world_cam")}
    rgb = list(real.frames.rgb)
    next_index = -1
    for k, blk in enumerate(blocks):
        out_off = np.concatenate([[offsets[k][-1]], offsets[k + 1]])
        _write_copies(blk, arrays, out_off, np.random.default_rng([seed, 2, k]))
        m = len(blk.frames)
        frames["index"].append(next_index - np.arange(m))
        next_index -= m
        frames["timestamp_s"].append(blk.source.frames.timestamp_s[blk.frames])
        quat = Rotation.from_matrix(blk.R_world_cam).as_quat()  # xyzw, TUM order
        frames["t_world_cam"].append(np.concatenate([blk.centre_world, quat], axis=1))
        rgb += [f"{blk.name}/{j}.png" for j in range(m)]
    for arr in arrays.values():
        arr.flush()
    table = {k: np.concatenate(v) for k, v in frames.items()}
    table["index"] = table["index"].astype(np.int64)
    table["t_world_cam"] = table["t_world_cam"].astype(np.float64)
    table.update(rgb=rgb, depth=list(rgb))
    build = {"benchmark": "bench_growth", "recipe": RECIPE, "seed": seed,
             **{blk.name: {"frames": len(blk.frames), "flip_prob": blk.flip_prob}
                for blk in blocks}}
    return lib_assemble(real, table, all_offsets, arrays, name, build)


# ------------------------------------------------------------- subprocess workers


def build_worker(args: argparse.Namespace) -> dict[str, Any]:
    """Synthesize, index and write the map of ``args.size`` frames; returns timings."""
    with AnonPeak() as anon:
        real = lib_read_map(args.real_map, full=True)
        distractor = lib_read_map(args.distractor_map, full=True)
        n_dis = args.size - real.n_frames
        if n_dis < 1:
            raise SystemExit(f"size {args.size} leaves no room for distractors next to the "
                             f"real map's {real.n_frames} frames")
        blocks = [distractor_block(real, distractor, n_dis, args.flip_prob, args.seed)]
        if args.planted_map:
            full = lib_read_map(args.planted_map, full=True)
            blocks.append(planted_block(full, lib_query_rows(real)[1], args.seed))
        with tempfile.TemporaryDirectory(dir=args.workdir) as scratch:
            t = time.perf_counter()
            data = synthesize_map(real, blocks, args.seed, Path(scratch),
                                  f"{real.sequence_name}+{n_dis}dis")
            synth_s = time.perf_counter() - t
            out = lib_index_and_write(data, args.map)
    return {**out, "synth_s": synth_s, "frames": data.n_frames,
            "features": len(data.features),
            "planted": len(blocks[1].frames) if len(blocks) > 1 else 0,
            "peak_rss": _peak_rss(), "peak_anon": anon.peak}


def query_worker(args: argparse.Namespace) -> dict[str, Any]:
    """Load the map (3 times), localize its held-out real frames end to end with the
    index, then ``args.exact_queries`` of them again with exact retrieval."""
    with AnonPeak() as anon:
        loads = []
        for _ in range(3):
            loc = None
            t = time.perf_counter()
            data = lib_read_map(args.map)
            loc = lib_localizer(data, "index")
            loads.append(time.perf_counter() - t)
        after_load = _memory()
        images, gts = lib_queries(data)
        warm = [lib_localize(loc, img) for img in images[:WARMUP]]
        answers = [lib_localize(loc, img) for img in images]
    out = {"load_s": loads, "first_query_ms": warm[0].total_ms,
           "index": summarize(answers, gts), "after_load": after_load,
           "after_queries": _memory(), "peak_rss": _peak_rss(), "peak_anon": anon.peak}
    del loc
    pick = np.unique(np.linspace(0, len(images) - 1, args.exact_queries).round().astype(int))
    exact = lib_localizer(data, "exact")
    ex = [lib_localize(exact, images[i]) for i in pick]
    out["exact"] = summarize(ex, gts[pick])
    out["index_same_queries"] = summarize([answers[i] for i in pick], gts[pick])
    out["exact_queries"] = pick.tolist()
    out["exact_over_index"] = (out["exact"]["median_ms"]
                               / out["index_same_queries"]["median_ms"])
    return out


def check_worker(args: argparse.Namespace) -> dict[str, Any]:
    """The can-fail check on a map with planted copies: verification off, then on."""
    data = lib_read_map(args.map)
    loc = lib_localizer(data, "index")
    planted = np.array([r.startswith("planted/") for r in data.frames.rgb])
    images, gts = lib_queries(data)
    for img in images[:WARMUP]:
        lib_localize(loc, img)
    out = {}
    for mode, run in (("verification_off", lib_top_candidate), ("verification_on",
                                                                 lib_localize)):
        answers = [run(loc, img) for img in images]
        res = summarize(answers, gts)
        on_planted = [a.best_frame is not None and bool(planted[a.best_frame])
                      for a in answers]
        res["best_frame_planted"] = sum(on_planted)
        res["wrong_place_planted"] = sum(
            p and a.t_world_cam is not None and pose_error(a.t_world_cam, gt)[0] > WRONG_PLACE_M
            for p, a, gt in zip(on_planted, answers, gts, strict=True))
        out[mode] = res
    out["planted"] = int(planted.sum())
    out["frames"] = data.n_frames
    return out


# ------------------------------------------------------------------------------ driver


def _run(role: str, **kw: Any) -> dict[str, Any]:
    """Run ``role`` in a fresh interpreter (for its own memory figures); returns its JSON."""
    cmd = [sys.executable, "-m", "benchmarks.bench_growth", "--role", role]
    for k, v in kw.items():
        cmd += [f"--{k.replace('_', '-')}", str(v)]
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout
    return json.loads(out.strip().splitlines()[-1])


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def ensure_map(args: argparse.Namespace, work: Path, name: str, settings: dict[str, Any],
               **build_kw: Any) -> tuple[Path, dict[str, Any]]:
    """Build the map ``name`` (or, with ``--keep``, reuse an earlier run's with the same
    settings); returns its path and its build record (``reused``, ``built_utc`` ...)."""
    path = work / f"{name}.h5"
    sidecar = path.with_suffix(".build.json")
    if args.keep and path.is_file() and sidecar.is_file():
        b = json.loads(sidecar.read_text())
        if b.get("settings") == settings:
            print(f"{name}: reusing {path} (built {b['built_utc']})", flush=True)
            return path, {**b, "reused": True}
    b = _run("build", map=path, workdir=work, **build_kw)
    b.update(settings=settings, built_utc=_utc(), build_commit=git_state()["commit"])
    sidecar.write_text(json.dumps(b))
    return path, {**b, "reused": False}


def _discard(path: Path, keep: bool) -> None:
    if not keep:
        path.unlink()
        path.with_suffix(".build.json").unlink()


def can_fail_check(args, work: Path, size: int, settings: dict[str, Any],
                   build_kw: dict[str, Any]) -> dict[str, Any]:
    """Build the smallest map with planted copies and run the check on it; exits
    non-zero when verification off never lands on a planted copy elsewhere."""
    full_map = work / "real_all_frames.h5"
    lib_build_real(build_kw["real_sequence"], full_map, jobs=None, holdout_every=0)
    kw = {k: v for k, v in build_kw.items() if k != "real_sequence"}
    path, b = ensure_map(args, work, f"check_{size}", {**settings, "planted": True},
                         planted_map=full_map, **kw)
    c = _run("check", map=path)
    _discard(path, args.keep)
    off, on = c["verification_off"], c["verification_on"]
    print(f"can-fail check at {size} + {c['planted']} planted frames: verification off "
          f"{off['wrong_place']}/{off['n']} wrong places ({off['wrong_place_planted']} on "
          f"planted copies); verification on {on['wrong_place']}/{on['n']} wrong places, "
          f"{on['localized']} localized", flush=True)
    if off["wrong_place_planted"] == 0:
        raise SystemExit("can-fail check failed: with verification off no query was "
                         "answered from a planted copy elsewhere, so this benchmark could "
                         "not count a wrong place")
    return {**c, "built_utc": b["built_utc"], "build_reused": b["reused"]}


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
    fig.suptitle("reloc growth: real fr1_xyz map + distractor frames of another room")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _row(b: dict[str, Any], q: dict[str, Any], s_per_frame: float, path: Path) -> dict:
    ix, ex = q["index"], q["exact"]
    return {"frames": b["frames"], "features": b["features"],
            "built": f"reused ({b['built_utc']})" if b["reused"] else "this run",
            "query_median_ms": ix["median_ms"], "query_p95_ms": ix["p95_ms"],
            "localized": f"{ix['localized']}/{ix['n']}", "wrong_place": ix["wrong_place"],
            "off_5cm5deg": ix["off_5cm5deg"], "median_trans_cm": ix["median_trans_cm"],
            "median_rot_deg": ix["median_rot_deg"], "load_s": median(q["load_s"]),
            "extract_s": s_per_frame * b["frames"], "index_s": b["index_s"],
            "write_s": b["write_s"], "file_MB": path.stat().st_size / 2**20,
            "file_KiB_per_frame": path.stat().st_size / 2**10 / b["frames"],
            "first_query_ms": q["first_query_ms"],
            "anon_after_load_MB": q["after_load"]["rss_anon"] / 2**20,
            "anon_after_queries_MB": q["after_queries"]["rss_anon"] / 2**20,
            "rss_after_queries_MB": q["after_queries"]["rss"] / 2**20,
            "peak_rss_query_MB": q["peak_rss"] / 2**20,
            "peak_anon_query_MB": q["peak_anon"] / 2**20,
            "peak_rss_build_MB": b["peak_rss"] / 2**20,
            "peak_anon_build_MB": b["peak_anon"] / 2**20,
            "exact_queries": ex["n"], "exact_median_ms": ex["median_ms"],
            "index_median_ms_same": q["index_same_queries"]["median_ms"],
            "exact_over_index": q["exact_over_index"],
            "exact_localized": f"{ex['localized']}/{ex['n']}",
            "exact_wrong_place": ex["wrong_place"],
            "stage_median_ms": ix["stage_median_ms"], "index_params": b["index_params"],
            "synth_s": b["synth_s"], "load_all_s": q["load_s"], "exact": ex,
            "build_reused": b["reused"], "built_utc": b["built_utc"],
            "build_commit": b.get("build_commit")}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,10000",
                    help="comma-separated map sizes in frames (>= 211); 100000 needs ~25 GB "
                         "of disk in --workdir, ~12 GB of RAM and ~15 min plus the exact "
                         "queries")
    ap.add_argument("--exact-queries", type=int, default=None,
                    help="queries timed with exact retrieval too, at every size "
                         "(default 5 up to 10^4 frames, 2 above)")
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
    ap.add_argument("--role", choices=("build", "query", "check"), help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--planted-map", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--map", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--real-map", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--distractor-map", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    configure_process()  # before faiss loads; the role subprocesses inherit the setting
    workers = {"build": build_worker, "query": query_worker, "check": check_worker}
    if args.role:
        print(json.dumps(workers[args.role](args)))
        return

    t_run = time.perf_counter()
    sizes = sorted(int(s) for s in args.sizes.split(",") if s.strip())
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        work = Path(args.workdir) if (args.workdir and args.keep) else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        real_map, dis_map = work / "real.h5", work / "distractor.h5"
        real_dir = args.real or args.data / "tum" / REAL_SEQUENCE
        dis_dir = args.distractor or args.data / "tum" / DISTRACTOR_SEQUENCE
        t = time.perf_counter()
        n_mapped = lib_build_real(real_dir, real_map, jobs=1)
        s_per_frame = (time.perf_counter() - t) / n_mapped
        lib_build_real(dis_dir, dis_map, jobs=None)
        print(f"real build: {n_mapped} frames, {s_per_frame * 1e3:.1f} ms per frame "
              f"(jobs 1)", flush=True)
        settings = {"recipe": RECIPE, "flip_prob": args.flip_prob, "seed": args.seed,
                  "real": str(Path(real_dir).resolve()),
                  "distractor": str(Path(dis_dir).resolve())}
        build_kw = {"real_map": real_map, "distractor_map": dis_map,
                    "flip_prob": args.flip_prob, "seed": args.seed}
        t = time.perf_counter()
        check = can_fail_check(args, work, sizes[0], {**settings, "size": sizes[0]},
                               {**build_kw, "size": sizes[0], "real_sequence": real_dir})
        check["seconds"] = time.perf_counter() - t
        rows = []
        for size in sizes:
            t = time.perf_counter()
            path, b = ensure_map(args, work, f"growth_{size}", {**settings, "size": size},
                                 size=size, **build_kw)
            n_exact = args.exact_queries or (5 if size <= 10_000 else 2)
            q = _run("query", map=path, exact_queries=n_exact)
            row = _row(b, q, s_per_frame, path)
            row["seconds"] = time.perf_counter() - t
            rows.append(row)
            print(f"{size} frames: query median {row['query_median_ms']:.1f} ms, "
                  f"load {row['load_s']:.2f} s, index {row['index_s']:.0f} s, exact "
                  f"{row['exact_median_ms'] / 1e3:.1f} s ({row['exact_over_index']:.0f}x), "
                  f"{row['built']}", flush=True)
            _discard(path, args.keep)
    print()
    print_table(rows, ["frames", "built", "query_median_ms", "query_p95_ms", "localized",
                       "wrong_place", "off_5cm5deg", "median_trans_cm", "load_s",
                       "extract_s", "index_s", "write_s", "file_MB", "file_KiB_per_frame",
                       "first_query_ms", "peak_rss_build_MB", "anon_after_queries_MB",
                       "rss_after_queries_MB", "peak_anon_query_MB", "peak_anon_build_MB"])
    print()
    print_table(rows, ["frames", "exact_queries", "exact_median_ms", "index_median_ms_same",
                       "exact_over_index", "exact_localized", "exact_wrong_place"])
    print()
    print_table([{"frames": check["frames"], "planted": check["planted"], "verification": k,
                  **check[f"verification_{k}"]} for k in ("off", "on")],
                ["frames", "planted", "verification", "n", "localized", "wrong_place",
                 "wrong_place_planted", "best_frame_planted", "off_5cm5deg"])
    print("stage medians (ms): " + "; ".join(
        f"{r['frames']}: " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_median_ms"].items())
        for r in rows))
    write_json(args.out, {"benchmark": "growth", "sizes": sizes, "flip_prob": args.flip_prob,
                          "seed": args.seed, "recipe": RECIPE,
                          "real_s_per_frame": s_per_frame, "can_fail_check": check,
                          "rows": rows, "seconds": time.perf_counter() - t_run})
    _plot(rows, args.plot)
    print(f"wrote {args.out} and {args.plot}")


if __name__ == "__main__":
    main()
