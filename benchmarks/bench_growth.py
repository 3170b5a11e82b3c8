"""Growth: end-to-end query time, map load, build, memory and file size against map size.

    python -m benchmarks.bench_growth [--sizes 1000,10000,100000] [--workdir DIR] [--keep]
        [--exact-queries N] [--real TUM_DIR] [--far DIR ...] [--synth-rooms N]

How the maps are made
---------------------
Every map holds the *real* map of the shared fr1_xyz sequence -- ``reloc
build-map`` with every 5th frame held out: 211 mapped frames with their real ORB
features and depth-backed 3D points -- plus ``size - 211`` *distractor* frames from
places that really are elsewhere. The sources, each mapped by ``build_map`` (no
hold-out: ORB on the images, 3D points from their depth, their own camera), and their
shares of the distractor frames (``--synth-share``; JSON ``distractors``):

* 40 %, 10 % each: 4 synthetic rooms of ``reloc.synth`` (``--synth-rooms``), seeds
  101-104 (own box and panel positions, own textures, own camera path), 48 frames each,
  written in the 7-Scenes, ScanNet, TUM and 7-Scenes layouts (``reloc.synth.layouts``:
  own cameras and frame spacing); rendered once into ``--workdir``/growth_synth and reused;
* 30 % each: the shared fr3_teddy recording (another room) and the 7-Scenes redkitchen
  ``seq-01`` (another building) (``--far``: other recordings, the shares then change).

Copy c of a source (c = 0, 1, ...: its whole recording again while its share lasts,
the last copy cut short) is placed by one rigid transform of its own: a turn about the
vertical (world z) by a uniform angle, then a shift putting the source's mean camera
centre at the middle of a cell of a 25 m grid around the real map (cells assigned at
random, never the real map's own; 7-Scenes' world is not z-up, so its places stand
tilted, which localization never assumes against), so every copy is a consistent place
of its own (its local map is its own) at least 5 m from every real camera (the run
checks it; JSON ``min_distractor_distance_m``): a query answered from one is a wrong
place.
Copy 0 is the source frame unchanged (``--flip-prob``, default 0: they are other
places already). Copies c >= 1 are made distinct -- no two identical rows in the
index -- by XORing each descriptor with a bit-flip mask (each bit set with probability
``--copy-flip-prob``, default 0.05, ~13 bits; masks drawn from a pool of 2^18, as in
``bench_retrieval``), moving keypoints by N(0, 1 px) and scaling responses by
exp(N(0, 0.1^2)). Flips only move a copy's descriptors away from whatever a query
matched in its source, so a copy is never a stronger distractor than the source
frame, which is there unchanged: the wrong-place count rests on the distinct real and
rendered source views (531 with the defaults; JSON ``distractors``); the copies add
the crowding of a large index (timings, memory, retrieval among 10^5 frames) with
realistic descriptors.
World points are R points_cam + centre, computed in float64 and stored float32 (a few
hundred metres at most: steps < 0.1 mm), so a distractor that matches *can* pass PnP.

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
features, and its flipped bits cost it votes.) It is copied like a distractor copy
(keypoints jittered), with bits flipped at p = 0.02, and posed elsewhere: every other
one near (its centre moved 1.5-3 m horizontally in a uniform direction, turned about
the vertical by 45-180 degrees either way), the others far, all by one rigid transform
as a distractor copy is placed (~18 m away, between the distractors' cells), so the
check covers both placements (``wrong_place_planted_far``). The queries run twice:
with verification off (the answer is the stored pose of the top retrieved candidate
frame, retrieval only) and end to end. With verification off, planted copies must come
first and be counted as wrong places. If none is, the benchmark could not have failed,
and it exits non-zero before measuring anything else.

What is measured (each map size in fresh processes)
----------------------------------------------------
* ``build``: the real fr1 ``build_map`` (ORB on 211 images, in this run, no index)
  gives seconds per frame; ``extract_s`` is that times the map size (a projection:
  the distractor frames are copied from their source maps, not extracted again).
  ``index_s`` is the training and filling of the ivf index over all descriptors;
  ``write_s`` writing and sealing the HDF5 file. Peak RSS of the build process. With
  ``--keep`` a map an earlier run left with the same settings is reused: the row says
  so and gives its build time.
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
  stage medians, localized share, median translation / rotation error, and per
  source the wrong places answered from it (``wrong_place_by_source``) and the queries
  localized with a distractor as best view (``localized_on_distractor``).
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

RECIPE = 3  # version of the map recipe above: maps of another recipe are never reused
POOL_BITS = 18
REAL_SEQUENCE = "tum/rgbd_dataset_freiburg1_xyz"
FAR_RECORDINGS = ("tum/rgbd_dataset_freiburg3_teddy", "7scenes/redkitchen/seq-01")
SYNTH_SEED0 = 101  # synthetic room k: seed SYNTH_SEED0 + k, layout SYNTH_LAYOUTS[k % 3]
SYNTH_LAYOUTS = ("7scenes", "scannet", "tum")
SYNTH_FRAMES = 48
SYNTH_ROOMS = 4
SYNTH_SHARE = 0.4  # of the distractor frames, split evenly between the rooms
COPY_FLIP_PROB = 0.05
PLACE_PITCH_M = 25.0  # grid of the places the distractor copies are put at
MIN_FAR_M = 5.0  # every distractor camera at least this far from every real one
HOLDOUT_EVERY = 5
WRONG_PLACE_M = 1.0
OFF_M, OFF_DEG = 0.05, 5.0
WARMUP = 3
PLANT_FLIP_PROB = 0.02
PLANT_MOVE_M = (1.5, 3.0)
PLANT_TURN_DEG = (45.0, 180.0)
STEP = 1024  # copied frames per chunk while synthesizing
STAGES = ("extract", "retrieve", "match", "verify", "pose")


# ------------------------------------------------- the library, behind small functions
# Every use of reloc is here, so a change in its API is adapted in one place.


def lib_build_real(sequence: Path | list[Path], out: Path, jobs: int | None,
                   holdout_every: int = HOLDOUT_EVERY) -> int:
    """``build_map`` of a recording of any layout reloc reads (a list: one map of them
    all), every ``holdout_every``-th frame held out (0 = none), no index; returns the
    number of mapped frames."""
    from reloc.build.builder import build_map

    folders: Path | list[str | Path] = (sequence if isinstance(sequence, Path)
                                        else [p for p in sequence])
    rep = build_map(folders, out, overwrite=True, holdout_every=holdout_every, index="none",
                    **({} if jobs is None else {"jobs": jobs}))
    return rep.n_mapped


def lib_synth_room(out: Path, layout: str, n_frames: int, seed: int) -> list[Path]:
    """Render the synthetic room of ``seed`` in ``layout`` into ``out`` unless it is
    there (the writer is atomic and deterministic: a folder present is complete and
    what these arguments give); returns the recording folders to map (7-Scenes: its
    sequences, so its test split is mapped too)."""
    from reloc.synth.layouts import synthesize_layout

    if not out.is_dir():
        out.parent.mkdir(parents=True, exist_ok=True)
        synthesize_layout(out, layout, n_frames, seed=seed)
    return sorted(out.glob("seq-*")) if layout == "7scenes" else [out]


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


def by_source(answers: list[Answer], gts: np.ndarray, source: list[str]) -> dict[str, Any]:
    """Per source of the best view: the wrong places and the localized answers."""
    wrong: dict[str, int] = {}
    on: dict[str, int] = {}
    for a, gt in zip(answers, gts, strict=True):
        if a.t_world_cam is None or a.best_frame is None:
            continue
        src = source[a.best_frame]
        on[src] = on.get(src, 0) + 1
        if pose_error(a.t_world_cam, gt)[0] > WRONG_PLACE_M:
            wrong[src] = wrong.get(src, 0) + 1
    return {"wrong_place_by_source": wrong,
            "localized_on_distractor": sum(v for k, v in on.items() if k != "real"),
            "localized_by_source": on}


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
    float64: the copies' poses; flip_prob: of each descriptor bit; jitter: move the
    keypoints and scale the responses (else the source's); name: the copies' image
    names are ``name/<j>.png``.
    """

    name: str
    source: Any
    frames: np.ndarray
    R_world_cam: np.ndarray
    centre_world: np.ndarray
    flip_prob: float
    jitter: bool = True


def turn_about_vertical(R_world_cam: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Rz(angle) R for each of the (n, 3, 3) rotations (world z is the vertical)."""
    axis = np.asarray(angle_rad, np.float64)[:, None] * np.array([0.0, 0.0, 1.0])
    return Rotation.from_rotvec(axis).as_matrix() @ R_world_cam


def split_counts(n: int, shares: list[float]) -> list[int]:
    """``n`` split in proportion to ``shares`` (largest remainders; the sum is ``n``)."""
    w = np.asarray(shares, np.float64) / np.sum(shares)
    counts = np.floor(n * w).astype(int)
    counts[np.argsort(counts - n * w)[:n - counts.sum()]] += 1
    return counts.tolist()


def far_places(real, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` place centres (n, 3): middles of distinct cells of a ``PLACE_PITCH_M`` grid
    in x-y around the real map's mean camera centre (its height), never its own cell,
    the nearest rings first, in random order."""
    mid = np.asarray(real.frames.t_world_cam, np.float64)[:, :3].mean(axis=0)
    r = 1
    while (2 * r + 1) ** 2 - 1 < n:
        r += 1
    i, j = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    cells = np.stack([i.ravel(), j.ravel()], axis=1)
    ring = np.abs(cells).max(axis=1)
    cells = cells[np.lexsort((rng.random(len(cells)), ring))][1:n + 1]  # cell (0, 0) first
    cells = cells[rng.permutation(n)]
    return mid + PLACE_PITCH_M * np.concatenate([cells, np.zeros((n, 1))], axis=1)


def distractor_blocks(real, sources: list[tuple[str, Any]], n: int, shares: list[float],
                      flip_prob: float, copy_flip_prob: float, seed: int
                      ) -> tuple[list[CopyBlock], dict[str, dict[str, Any]]]:
    """``n`` distractor frames from ``sources`` ((name, source map), in ``shares``): per
    source its whole recording again and again, each copy rigidly placed at a place of
    its own (``far_places``, a turn about the vertical); copy 0 as it is with
    ``flip_prob``, the later copies with ``copy_flip_prob`` and jitter. Returns the
    blocks and per source its counts (frames, source frames, copies)."""
    rng = np.random.default_rng([seed, 0])
    counts = split_counts(n, shares)
    n_copies = [-(-c // src.n_frames) for c, (_, src) in zip(counts, sources, strict=True)]
    places = far_places(real, sum(n_copies), rng)
    blocks, record, p0 = [], {}, 0
    for (name, src), count, k in zip(sources, counts, n_copies, strict=True):
        record[name] = {"frames": count, "source_frames": src.n_frames, "copies": k}
        if count == 0:
            continue
        frames = np.arange(count) % src.n_frames
        copy = np.arange(count) // src.n_frames
        pose = np.asarray(src.frames.t_world_cam, np.float64)
        turn = turn_about_vertical(np.broadcast_to(np.eye(3), (k, 3, 3)),
                                   rng.uniform(0.0, 2 * np.pi, k))
        R = turn[copy] @ rotations(pose[frames]).as_matrix()
        centre = (np.einsum("nij,nj->ni", turn[copy], pose[frames, :3] - pose[:, :3].mean(0))
                  + places[p0:p0 + k][copy])
        p0 += k
        for tag, pick, flip in (("source", copy == 0, flip_prob),
                                ("copies", copy > 0, copy_flip_prob)):
            if pick.any():
                blocks.append(CopyBlock(f"distractor/{name}/{tag}", src, frames[pick],
                                        R[pick], centre[pick], flip, jitter=tag == "copies"))
    return blocks, record


def min_distance_m(a_xyz: np.ndarray, b_xyz: np.ndarray) -> float:
    """The smallest distance between a point of ``a_xyz`` (n, 3) and one of ``b_xyz``."""
    best = np.inf
    for j in range(0, len(a_xyz), 4096):
        d = np.linalg.norm(a_xyz[j:j + 4096, None] - b_xyz[None], axis=2)
        best = min(best, float(d.min()))
    return best


def source_of(rgb: list[str]) -> list[str]:
    """The source of each map frame from its image name: "real", "planted" or the
    distractor source's name."""
    return [r.split("/")[1] if r.startswith("distractor/") else
            "planted" if r.startswith("planted/") else "real" for r in rgb]


def nearest_mapped_frames(data, gts: np.ndarray) -> np.ndarray:
    """The mapped frame whose camera centre is nearest to each ground-truth pose."""
    centres = np.asarray(data.frames.t_world_cam, np.float64)[:, :3]
    d = np.linalg.norm(gts[:, None, :3] - centres[None], axis=2)
    return d.argmin(axis=1)


def planted_blocks(full, gts: np.ndarray, seed: int) -> list[CopyBlock]:
    """A near-copy of each query's true view -- the frame of ``full`` (the sequence mapped
    without a hold-out) nearest to its ground truth: its own frame -- posed elsewhere:
    every other one near (each moved and turned on its own), the others far (together,
    by one rigid transform, as a distractor copy is placed)."""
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
    far = np.arange(n) % 2 == 1
    k = int(far.sum())
    turn_far = np.radians(rng.uniform(*PLANT_TURN_DEG)) * rng.choice([-1.0, 1.0])
    R_far = turn_about_vertical(np.eye(3)[None], np.array([turn_far]))[0]
    R[far] = R_far @ rotations(pose[far]).as_matrix()
    spot = pose[:, :3].mean(axis=0) + PLACE_PITCH_M * np.array([0.5, -0.5, 0.0])  # between
    centre[far] = (pose[far, :3] - pose[far, :3].mean(axis=0)) @ R_far.T + spot  # the cells
    return [CopyBlock(f"planted/{tag}", full, frames[pick], R[pick], centre[pick],
                      PLANT_FLIP_PROB) for tag, pick in (("near", ~far), ("far", far)) if k]


def _flip_pool(rng: np.random.Generator, flip_prob: float) -> np.ndarray:
    return np.concatenate([np.packbits(rng.random((1 << 16, 256), np.float32) < flip_prob,
                                       axis=1) for _ in range(1 << (POOL_BITS - 16))])


def _write_copies(block: CopyBlock, arrays: dict[str, np.ndarray], out_offsets: np.ndarray,
                  rng: np.random.Generator) -> None:
    """Fill the rows of ``block``'s copies (their ``out_offsets``, (n+1,)) in ``arrays``."""
    pool = _flip_pool(rng, block.flip_prob) if block.flip_prob > 0 else None
    sf = block.source.features
    src_off = block.source.feature_offsets
    counts = np.diff(out_offsets)
    for j0 in range(0, len(block.frames), STEP):
        j1 = min(len(block.frames), j0 + STEP)
        a, b = int(out_offsets[j0]), int(out_offsets[j1])
        copy = np.repeat(np.arange(j0, j1), counts[j0:j1])  # the copy behind every row
        rows = np.arange(a, b) + (src_off[block.frames] - out_offsets[:-1])[copy]
        desc = sf.descriptors[rows]
        if pool is not None:
            desc = np.bitwise_xor(desc, pool[rng.integers(0, len(pool), b - a)])
        arrays["descriptors"][a:b] = desc
        kp = sf.keypoints[rows].copy()
        jitter = np.zeros((b - a, 2), np.float32)
        if block.jitter:
            jitter = rng.normal(0.0, 1.0, (b - a, 2)).astype(np.float32)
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
        spec = json.loads(Path(args.sources).read_text())
        sources = [(s["name"], lib_read_map(Path(s["map"]), full=True)) for s in spec]
        n_dis = args.size - real.n_frames
        if n_dis < 1:
            raise SystemExit(f"size {args.size} leaves no room for distractors next to the "
                             f"real map's {real.n_frames} frames")
        blocks, by_source = distractor_blocks(real, sources, n_dis,
                                              [s["share"] for s in spec], args.flip_prob,
                                              args.copy_flip_prob, args.seed)
        real_xyz = np.concatenate([np.asarray(real.frames.t_world_cam, np.float64)[:, :3],
                                   lib_query_rows(real)[1][:, :3]])
        far_m = min(min_distance_m(b.centre_world, real_xyz) for b in blocks)
        if far_m < MIN_FAR_M:
            raise SystemExit(f"a distractor camera is {far_m:.2f} m from a real one "
                             f"(< {MIN_FAR_M} m): it would not be a wrong place")
        if args.planted_map:
            full = lib_read_map(args.planted_map, full=True)
            blocks += planted_blocks(full, lib_query_rows(real)[1], args.seed)
        with tempfile.TemporaryDirectory(dir=args.workdir) as scratch:
            t = time.perf_counter()
            data = synthesize_map(real, blocks, args.seed, Path(scratch),
                                  f"{real.sequence_name}+{n_dis}dis")
            synth_s = time.perf_counter() - t
            out = lib_index_and_write(data, args.map)
    return {**out, "synth_s": synth_s, "frames": data.n_frames,
            "features": len(data.features),
            "planted": sum(len(b.frames) for b in blocks if b.name.startswith("planted/")),
            "distractors_by_source": by_source, "min_distractor_distance_m": far_m,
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
           "after_queries": _memory(), "peak_rss": _peak_rss(), "peak_anon": anon.peak,
           **by_source(answers, gts, source_of(list(data.frames.rgb)))}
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
    far = np.array([r.startswith("planted/far/") for r in data.frames.rgb])
    images, gts = lib_queries(data)
    for img in images[:WARMUP]:
        lib_localize(loc, img)
    out: dict[str, Any] = {}
    for mode, run in (("verification_off", lib_top_candidate), ("verification_on",
                                                                 lib_localize)):
        answers = [run(loc, img) for img in images]
        res = summarize(answers, gts)
        on_planted = [a.best_frame is not None and bool(planted[a.best_frame])
                      for a in answers]
        res["best_frame_planted"] = sum(on_planted)
        wrong = [p and a.t_world_cam is not None
                 and pose_error(a.t_world_cam, gt)[0] > WRONG_PLACE_M
                 for p, a, gt in zip(on_planted, answers, gts, strict=True)]
        res["wrong_place_planted"] = sum(wrong)
        res["wrong_place_planted_far"] = sum(w and bool(far[a.best_frame])
                                             for w, a in zip(wrong, answers, strict=True))
        out[mode] = res
    out["planted"] = int(planted.sum())
    out["planted_far"] = int(far.sum())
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
    print(f"can-fail check at {size} + {c['planted']} planted frames ({c['planted_far']} "
          f"far): verification off {off['wrong_place']}/{off['n']} wrong places "
          f"({off['wrong_place_planted']} on planted copies, "
          f"{off['wrong_place_planted_far']} far); verification on "
          f"{on['wrong_place']}/{on['n']} wrong places ({on['wrong_place_planted']} on "
          f"planted copies, {on['wrong_place_planted_far']} far), {on['localized']} "
          f"localized", flush=True)
    if off["wrong_place_planted"] == 0:
        raise SystemExit("can-fail check failed: with verification off no query was "
                         "answered from a planted copy elsewhere, so this benchmark could "
                         "not count a wrong place")
    return {**c, "built_utc": b["built_utc"], "build_reused": b["reused"]}


def prepare_sources(args: argparse.Namespace, work: Path) -> list[dict[str, Any]]:
    """Render (or reuse, from ``--workdir``/growth_synth) the synthetic rooms and map
    them and the far recordings (no hold-out, no index) into ``work``; returns the
    sources with their shares, maps and mapped frame counts."""
    cache = Path(args.workdir or work) / "growth_synth"
    todo = []
    for k in range(args.synth_rooms):
        seed, layout = SYNTH_SEED0 + k, SYNTH_LAYOUTS[k % len(SYNTH_LAYOUTS)]
        name = f"synth-{seed}-{layout}"
        folders = lib_synth_room(cache / f"{name}-n{args.synth_frames}", layout,
                                 args.synth_frames, seed)
        todo.append((name, "synthetic room", folders, args.synth_share / args.synth_rooms))
    far = [Path(d) for d in args.far] if args.far else [args.data / r for r in FAR_RECORDINGS]
    for d in far:
        name = f"{d.parent.name}-{d.name}" if d.name.startswith("seq-") else d.name
        todo.append((name.removeprefix("rgbd_dataset_"), "recording", [d],
                     (1.0 - args.synth_share if args.synth_rooms else 1.0) / len(far)))
    spec = []
    for name, kind, folders, share in todo:
        path = work / f"source-{name}.h5"
        n = lib_build_real(folders if len(folders) > 1 else folders[0], path, jobs=None,
                           holdout_every=0)
        spec.append({"name": name, "kind": kind, "share": share, "mapped_frames": n,
                     "folders": [str(f.resolve()) for f in folders], "map": str(path)})
    return spec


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
    fig.suptitle("reloc growth: real fr1_xyz map + distractor frames of other places")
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
            "build_commit": b.get("build_commit"),
            "distractors_by_source": b["distractors_by_source"],
            "min_distractor_distance_m": b["min_distractor_distance_m"],
            "wrong_place_by_source": q["wrong_place_by_source"],
            "localized_on_distractor": q["localized_on_distractor"],
            "localized_by_source": q["localized_by_source"]}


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
    ap.add_argument("--far", type=Path, action="append", default=None,
                    help="a recording (any layout reloc reads) placed far away as a "
                         "distractor source; repeat for more (default: the shared fr3_teddy "
                         "and 7-Scenes redkitchen seq-01)")
    ap.add_argument("--synth-rooms", type=int, default=SYNTH_ROOMS,
                    help="synthetic rooms rendered as distractor sources")
    ap.add_argument("--synth-frames", type=int, default=SYNTH_FRAMES,
                    help="frames rendered per synthetic room")
    ap.add_argument("--synth-share", type=float, default=SYNTH_SHARE,
                    help="share of the distractor frames from the synthetic rooms (the rest "
                         "split evenly between the --far recordings)")
    ap.add_argument("--workdir", type=Path, default=None,
                    help="where maps and scratch files go (default: a temporary folder)")
    ap.add_argument("--flip-prob", type=float, default=0.0,
                    help="bit-flip probability of the distractor sources' own frames "
                         "(copy 0)")
    ap.add_argument("--copy-flip-prob", type=float, default=COPY_FLIP_PROB,
                    help="bit-flip probability of the further copies (they are jittered too)")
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
    ap.add_argument("--sources", type=Path, help=argparse.SUPPRESS)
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
        real_map = work / "real.h5"
        real_dir = args.real or args.data / REAL_SEQUENCE
        t = time.perf_counter()
        n_mapped = lib_build_real(real_dir, real_map, jobs=1)
        s_per_frame = (time.perf_counter() - t) / n_mapped
        print(f"real build: {n_mapped} frames, {s_per_frame * 1e3:.1f} ms per frame "
              f"(jobs 1)", flush=True)
        t = time.perf_counter()
        spec = prepare_sources(args, work)
        sources_json = work / "sources.json"
        sources_json.write_text(json.dumps(spec))
        sources = [{k: v for k, v in s.items() if k != "map"} for s in spec]
        print(f"distractor sources ({time.perf_counter() - t:.0f} s): " + ", ".join(
            f"{s['name']} {s['mapped_frames']} frames {100 * s['share']:.0f} %"
            for s in sources), flush=True)
        settings = {"recipe": RECIPE, "flip_prob": args.flip_prob,
                    "copy_flip_prob": args.copy_flip_prob, "seed": args.seed,
                    "real": str(Path(real_dir).resolve()), "sources": sources}
        build_kw = {"real_map": real_map, "sources": sources_json,
                    "flip_prob": args.flip_prob, "copy_flip_prob": args.copy_flip_prob,
                    "seed": args.seed}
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
            print(f"{size} frames: {row['wrong_place']} wrong places "
                  f"({row['localized_on_distractor']} localized on a distractor), "
                  f"query median {row['query_median_ms']:.1f} ms, "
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
                 "wrong_place_planted", "wrong_place_planted_far", "best_frame_planted",
                 "off_5cm5deg"])
    for r in rows:
        print(f"distractors at {r['frames']} (frames / copies): " + ", ".join(
            f"{k} {v['frames']} / {v['copies']}" for k, v in r["distractors_by_source"].items())
            + f"; nearest to a real camera {r['min_distractor_distance_m']:.1f} m; wrong "
            f"places by source {r['wrong_place_by_source'] or 'none'}")
    print("stage medians (ms): " + "; ".join(
        f"{r['frames']}: " + ", ".join(f"{k} {v:.1f}" for k, v in r["stage_median_ms"].items())
        for r in rows))
    write_json(args.out, {"benchmark": "growth", "sizes": sizes, "flip_prob": args.flip_prob,
                          "copy_flip_prob": args.copy_flip_prob,
                          "distractors": {"sources": sources, "place_pitch_m": PLACE_PITCH_M,
                                          "min_far_m": MIN_FAR_M},
                          "seed": args.seed, "recipe": RECIPE,
                          "real_s_per_frame": s_per_frame, "can_fail_check": check,
                          "rows": rows, "seconds": time.perf_counter() - t_run})
    _plot(rows, args.plot)
    print(f"wrote {args.out} and {args.plot}")


if __name__ == "__main__":
    main()
