"""Query latency on real frames: the default against the best path without numba, and a
one-shot ``reloc query`` against a bare Python that opens the map.

The map holds the shared fr1_xyz (every 5th frame held out) and fr3_teddy (every 5th held
out) recordings, grown to ``--frames`` map frames with a synthetic recording (``reloc
synth``, seed 0) where size matters; the queries are the real held-out frames of both,
with TUM ground truth. Each query is timed end to end (ORB extraction with the overlapped
index search, retrieval, matching, verification, pose). Variants, in one process, taking
turns in blocks of ``BLOCK`` queries (the machine's drift hits them alike):

- default: the compiled kernels (numba), two pipeline threads;
- no numba: the same pipeline with the kernels off (``reloc.core.kernels.use(False)``):
  faiss' ``IndexBinaryIVF`` scans a copy of the map's lists, numpy does the rest;
- exact retrieval on the first ``--exact-queries`` (every map frame matched in full).

Also measured: map load; the first query of a new process against the median of the
next ones (default); and the wall time of ``reloc query IMAGE --map MAP --json`` in a new
process against ``python -c`` that imports cv2, numpy, h5py and faiss and opens the map
(the modules are byte-compiled first, as an install does).

    python -m benchmarks.bench_query [--frames 500] [--workdir benchmarks/.cache]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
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
RECORDINGS = ("rgbd_dataset_freiburg1_xyz", "rgbd_dataset_freiburg3_teddy")
HOLDOUT_EVERY = 5
STAGES = ("extract", "retrieve", "match", "verify", "pose")
BLOCK = 10  # queries in a row per variant
ONESHOT_RUNS = 5


def ensure_map(frames: int, workdir: Path, data_dir: Path) -> Path:
    """Build (once, cached in workdir) the map of the real recordings plus synthetic frames
    up to ``frames`` map frames."""
    import hashlib

    from reloc.build.builder import build_map
    from reloc.features.orb import OrbConfig
    from reloc.mapfile.mapdb import FORMAT_VERSION
    from reloc.synth import synthesize_sequence

    real = [data_dir / "tum" / name for name in RECORDINGS]
    n_real = sum(sum(1 for line in open(r / "rgb.txt") if not line.startswith("#"))
                 for r in real)
    n_real_mapped = n_real - n_real // HOLDOUT_EVERY
    n_synth = max(0, frames - n_real_mapped)
    tag = hashlib.sha1(json.dumps(OrbConfig().to_dict(), sort_keys=True).encode()).hexdigest()
    map_path = workdir / f"real-{frames}-{tag[:8]}-v{FORMAT_VERSION}.h5"
    if map_path.is_file():
        return map_path
    dirs = list(real)
    if n_synth:
        synth = workdir / f"synth_{n_synth}"
        if not (synth / "rgb.txt").is_file():
            synthesize_sequence(synth, n_frames=n_synth, seed=0, overwrite=True)
        dirs.append(synth)
    # the synthetic frames are all mapped: hold out only the real recordings' every 5th
    rep = build_map(dirs[:2], map_path.with_suffix(".real.h5"), holdout_every=HOLDOUT_EVERY,
                    overwrite=True)
    if n_synth:
        rep = build_map(dirs[2:], map_path, append_to=rep.path, overwrite=True)
        rep.path.with_suffix(".real.h5").unlink(missing_ok=True)
        map_path.with_suffix(".real.h5").unlink(missing_ok=True)
    else:
        map_path.with_suffix(".real.h5").rename(map_path)
    print(f"built a {rep.n_mapped}-frame map ({n_synth} synthetic frames) in "
          f"{rep.seconds:.0f} s")
    return map_path


def run_queries(variants: dict, queries: list, warmup: int = 2,
                block: int = BLOCK) -> dict[str, dict]:
    """Localize ``queries`` (gray image, ground truth) with each variant, name ->
    (localizer, kernels on), taking turns ``block`` queries at a time after ``warmup``
    untimed queries each. Per variant: counts, latency and stage medians, errors, poses."""
    from reloc.core import kernels
    from reloc.localization.localize import QueryInput

    acc = {name: {"total": [], "stages": {k: [] for k in STAGES}, "te": [], "re": [],
                  "poses": [], "n_loc": 0} for name in variants}
    for localizer, on in variants.values():
        kernels.use(on)
        for img, _ in queries[:warmup]:
            localizer.localize(QueryInput(img))
    try:
        for lo in range(0, len(queries), block):
            for name, (localizer, on) in variants.items():
                kernels.use(on)
                a = acc[name]
                for img, gt in queries[lo:lo + block]:
                    t = time.perf_counter()
                    r = localizer.localize(QueryInput(img, gt_t_world_cam=gt))
                    a["total"].append((time.perf_counter() - t) * 1e3)
                    for k in STAGES:
                        a["stages"][k].append(r.timings_ms[k])
                    a["poses"].append(list(r.t_world_cam) if r.localized else None)
                    if r.localized:
                        a["n_loc"] += 1
                        a["te"].append(r.gt["trans_err_m"])
                        a["re"].append(r.gt["rot_err_deg"])
    finally:
        kernels.use(None)
    return {name: {"n": len(a["total"]), "localized": a["n_loc"],
                   "median_ms": median(a["total"]), "p95_ms": percentile(a["total"], 95),
                   "stage_median_ms": {k: median(v) for k, v in a["stages"].items()},
                   "median_trans_err_m": median(a["te"]), "median_rot_err_deg": median(a["re"]),
                   "poses": a["poses"]}
            for name, a in acc.items()}


def _pose_gap(a: list, b: list) -> dict:
    """How far two variants' answers are apart: localized sets and pose differences."""
    import numpy as np

    from reloc.core.geometry import pose_errors

    same_set = all((p is None) == (q is None) for p, q in zip(a, b, strict=True))
    gaps = [pose_errors(np.array(p), np.array(q)) for p, q in zip(a, b, strict=True)
            if p is not None and q is not None]
    return {"same_localized_set": same_set,
            "max_trans_diff_mm": 1000 * max((g[0] for g in gaps), default=0.0),
            "max_rot_diff_deg": max((g[1] for g in gaps), default=0.0)}


FIRST_QUERY = r"""
import json, sys, time
import reloc
from reloc.io.images import read_gray
from reloc.localization.localize import QueryInput
t = time.perf_counter()
loc = reloc.load_localizer(sys.argv[1])
load_s = time.perf_counter() - t
ms = []
for path in sys.argv[2:]:
    img = read_gray(path)
    t = time.perf_counter()
    loc.localize(QueryInput(img))
    ms.append((time.perf_counter() - t) * 1e3)
print(json.dumps({"load_s": load_s, "ms": ms}))
"""


def first_query(map_path: Path, paths: list[Path]) -> dict:
    """A new process: load the map, query ``paths`` in order; the first query's time
    against the median of the others."""
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    out = subprocess.run([sys.executable, "-c", FIRST_QUERY, str(map_path),
                          *map(str, paths)], capture_output=True, text=True, check=True,
                         env=env, cwd=REPO_DIR)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    rest = median(r["ms"][1:])
    return {"load_s": r["load_s"], "first_ms": r["ms"][0], "median_rest_ms": rest,
            "first_over_median": r["ms"][0] / rest}


def oneshot(map_path: Path, image: Path, runs: int = ONESHOT_RUNS) -> dict:
    """Wall time of ``reloc query`` of one image in a new process, and of a bare Python
    that imports cv2, numpy, h5py and faiss and opens the map; the two take turns."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(REPO_DIR / "reloc"),
                    str(REPO_DIR / "cli")], check=True)
    reloc_exe = Path(sys.executable).with_name("reloc")
    cmds = {"reloc query": [str(reloc_exe), "query", str(image), "--map", str(map_path),
                            "--json"],
            "bare python": [sys.executable, "-c", "import cv2, numpy, h5py, faiss; "
                            f"h5py.File({str(map_path)!r}, 'r').close()"]}
    walls: dict[str, list[float]] = {k: [] for k in cmds}
    query_ms = []
    for _ in range(runs):
        for name, cmd in cmds.items():
            t = time.perf_counter()
            out = subprocess.run(cmd, capture_output=True, text=True, check=True)
            walls[name].append(time.perf_counter() - t)
            if name == "reloc query":
                ans = json.loads(out.stdout.splitlines()[0])
                query_ms.append(ans["timings_ms"]["total"])
                status = ans["status"]
    res = {name: {"median_s": median(w), "runs_s": w} for name, w in walls.items()}
    res["reloc query"].update(status=status, query_median_ms=median(query_ms))
    res["ratio"] = res["reloc query"]["median_s"] / res["bare python"]["median_s"]
    return res


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    from reloc.core import kernels
    from reloc.io.images import read_gray
    from reloc.localization.localize import LocalizeConfig, Localizer
    from reloc.mapfile.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500, help="map frames (real + synthetic)")
    ap.add_argument("--workdir", type=Path, default=CACHE)
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--exact-queries", type=int, default=8)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "query.json")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    map_path = ensure_map(args.frames, args.workdir, args.data.resolve())

    loads = []
    for _ in range(3):
        t = time.perf_counter()
        data = read_map(map_path)
        default = Localizer(data, LocalizeConfig())
        loads.append(time.perf_counter() - t)
    exact = Localizer(data, LocalizeConfig(retrieval="exact"))
    held = data.heldout
    paths = [Path(data.recordings[int(held.recording[i])].sequence_dir) / held.rgb[i]
             for i in range(len(held))]
    queries = [(read_gray(p), held.t_world_cam[i]) for i, p in enumerate(paths)]
    n_rec = {r.name: int((held.recording == i).sum()) for i, r in enumerate(data.recordings)
             if (held.recording == i).any()}
    res = run_queries({"default": (default, True), "no numba": (default, False)}, queries)
    few = queries[:args.exact_queries]
    res_few = run_queries({"exact": (exact, True), "default": (default, True)}, few, block=1)
    gap = _pose_gap(res["default"]["poses"], res["no numba"]["poses"])
    ratio_numba = res["no numba"]["median_ms"] / res["default"]["median_ms"]
    ratio_exact = res_few["exact"]["median_ms"] / res_few["default"]["median_ms"]
    first = first_query(map_path, paths[:21])
    shot = oneshot(map_path, paths[0])

    print(f"map: {data.n_frames} frames ({', '.join(f'{k}: {v} queries' for k, v in n_rec.items())}"
          f"), {map_path.stat().st_size / 2**20:.0f} MiB; load: median {median(loads):.2f} s; "
          f"kernels {'on' if kernels.enabled() else 'missing'}")
    rows = [{"variant": name, **{k: v for k, v in r.items() if k in
                                 ("n", "localized", "median_ms", "p95_ms", "median_trans_err_m",
                                  "median_rot_err_deg")}} for name, r in res.items()]
    rows.append({"variant": f"exact ({len(few)} queries)",
                 **{k: v for k, v in res_few["exact"].items() if k in rows[0]}})
    print_table(rows, ["variant", "n", "localized", "median_ms", "p95_ms",
                       "median_trans_err_m", "median_rot_err_deg"])
    for name, r in res.items():
        print(f"stage medians (ms), {name}: " + ", ".join(
            f"{k} {v:.1f}" for k, v in r["stage_median_ms"].items()))
    print(f"default vs no numba, same run: {ratio_numba:.2f}x; same localized set: "
          f"{gap['same_localized_set']}, poses apart by at most "
          f"{gap['max_trans_diff_mm']:.3f} mm / {gap['max_rot_diff_deg']:.4f} deg")
    print(f"default vs exact on {len(few)} queries: {ratio_exact:.0f}x")
    print(f"first query of a new process {first['first_ms']:.1f} ms, the next 20: median "
          f"{first['median_rest_ms']:.1f} ms ({first['first_over_median']:.2f}x)")
    print(f"one-shot reloc query: {shot['reloc query']['median_s']:.2f} s wall (query "
          f"{shot['reloc query']['query_median_ms']:.0f} ms), bare python + map "
          f"{shot['bare python']['median_s']:.2f} s: {shot['ratio']:.2f}x")
    for r in (*res.values(), *res_few.values()):
        r.pop("poses")
    write_json(args.out, {"benchmark": "query", "map_frames": data.n_frames,
                          "map_features": len(data.features), "index_kind": data.index_kind,
                          "queries_per_recording": n_rec, "kernels": kernels.enabled(),
                          "load_s": loads, "default": res["default"],
                          "no_numba": res["no numba"], "answers_default_vs_no_numba": gap,
                          "speedup_over_no_numba": ratio_numba, "exact": res_few["exact"],
                          "default_same_queries": res_few["default"],
                          "speedup_over_exact": ratio_exact, "first_query": first,
                          "oneshot": shot})


if __name__ == "__main__":
    main()
