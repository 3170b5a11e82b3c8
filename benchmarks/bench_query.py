"""End-to-end query latency at 1000 map frames: the fast index against exact matching.

The map is a real build (``reloc build-map``) of a synthetic TUM-layout sequence
(``reloc synth``, seed 0) of ``--frames`` + held-out frames: every 11th frame is held
out, so 1100 synthesized frames give a 1000-frame map of ~1000 ORB features each and
100 query images with exact ground truth. Both retrieval modes localize the same
held-out frames in the same run (exact on the first ``--exact-queries`` only: it costs
seconds per query); each query is timed end to end (ORB extraction, retrieval,
matching, verification, PnP) after a warm-up, and the ratio of the medians is printed.
The default and the numpy baseline take turns in blocks of ``BLOCK`` queries (exact and
index on its few queries, query by query).
Map load time (``read_map`` + index deserialization) is measured too.

    python -m benchmarks.bench_query [--frames 1000] [--workdir benchmarks/.cache]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from pathlib import Path

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    write_json,
)

CACHE = Path(__file__).resolve().parent / ".cache"


def ensure_map(frames: int, workdir: Path, every: int = 11) -> Path:
    """Synthesize and build (once, cached in workdir) a map with ``frames`` mapped frames."""
    import hashlib
    import json

    from reloc.build.builder import build_map, default_jobs
    from reloc.features.orb import OrbConfig
    from reloc.mapfile.mapdb import FORMAT_VERSION
    from reloc.retrieval.index import DEFAULT_INDEX
    from reloc.synth import synthesize_sequence

    n_total = frames + frames // (every - 1)
    seq = workdir / f"synth_{n_total}"
    orb = OrbConfig()
    tag = hashlib.sha1(json.dumps(orb.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    map_path = workdir / f"synth_{n_total}-{DEFAULT_INDEX}-{orb.name}-{tag}-v{FORMAT_VERSION}.h5"
    if not (seq / "rgb.txt").is_file():
        t = time.perf_counter()
        synthesize_sequence(seq, n_frames=n_total, seed=0, overwrite=True)
        print(f"synthesized {n_total} frames in {time.perf_counter() - t:.0f} s")
    if not map_path.is_file():
        rep = build_map(seq, map_path, holdout_every=every, holdout_offset=every - 1,
                        jobs=default_jobs(), index=DEFAULT_INDEX)
        print(f"built {rep.n_mapped}-frame map in {rep.seconds:.0f} s")
    return map_path


STAGES = ("extract", "retrieve", "match", "verify", "pose")
BLOCK = 10  # queries in a row per variant (``run_queries``)


@contextlib.contextmanager
def kernels_mode(mode: str | None):
    """``$RELOC_KERNELS`` set to ``mode`` (None: as it was) while inside."""
    from reloc.core.kernels import KERNELS_ENV

    old = os.environ.get(KERNELS_ENV)
    if mode is not None:
        os.environ[KERNELS_ENV] = mode
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(KERNELS_ENV, None)
        else:
            os.environ[KERNELS_ENV] = old


def run_queries(variants: dict, data, rows, warmup: int = 1,
                wrong_place_m: float = float("inf"), block: int = 1) -> dict[str, dict]:
    """Localize the held-out frames ``rows`` end to end with each variant, name ->
    (localizer, kernels mode or None), after ``warmup`` untimed queries each. The
    variants take turns, ``block`` queries at a time, so that the machine's load drifts
    alike for all (with blocks longer than one query a variant's queries follow each
    other, as a user's do).

    A pose more than ``wrong_place_m`` from the ground truth counts as ``wrong_place``
    (localized, but elsewhere) and stays out of the error medians.
    """
    from reloc.io.images import read_gray
    from reloc.localization.localize import QueryInput

    rows = list(rows)
    images = [read_gray(Path(data.sequence_dir) / data.heldout.rgb[i]) for i in rows]
    acc = {name: {"total": [], "stages": {k: [] for k in STAGES}, "te": [], "re": [],
                  "n_loc": 0, "wrong": 0} for name in variants}
    for localizer, mode in variants.values():
        with kernels_mode(mode):
            for img in images[:warmup]:
                localizer.localize(QueryInput(img))
    for lo in range(0, len(rows), block):
        for name, (localizer, mode) in variants.items():
            a = acc[name]
            for i, img in zip(rows[lo:lo + block], images[lo:lo + block], strict=True):
                gt = data.heldout.t_world_cam[i]
                with kernels_mode(mode):
                    t = time.perf_counter()
                    r = localizer.localize(QueryInput(img, gt_t_world_cam=gt))
                    a["total"].append((time.perf_counter() - t) * 1e3)
                for k in STAGES:
                    a["stages"][k].append(r.timings_ms[k])
                if r.localized:
                    a["n_loc"] += 1
                    if r.gt["trans_err_m"] > wrong_place_m:
                        a["wrong"] += 1
                    else:
                        a["te"].append(r.gt["trans_err_m"])
                        a["re"].append(r.gt["rot_err_deg"])
    return {name: {"n": len(images), "localized": a["n_loc"], "wrong_place": a["wrong"],
                   "median_ms": median(a["total"]), "p95_ms": percentile(a["total"], 95),
                   "stage_median_ms": {k: median(v) for k, v in a["stages"].items()},
                   "median_trans_err_m": median(a["te"]), "median_rot_err_deg": median(a["re"])}
            for name, a in acc.items()}


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    from reloc.core import kernels
    from reloc.localization.localize import LocalizeConfig, Localizer
    from reloc.mapfile.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--workdir", type=Path, default=CACHE)
    ap.add_argument("--exact-queries", type=int, default=8)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "query.json")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    map_path = ensure_map(args.frames, args.workdir)

    loads = []
    for _ in range(3):
        t = time.perf_counter()
        data = read_map(map_path)
        fast = Localizer(data, LocalizeConfig(retrieval="index"))
        loads.append(time.perf_counter() - t)
    plain = Localizer(data, LocalizeConfig(retrieval="index", threads=1))
    exact = Localizer(data, LocalizeConfig(retrieval="exact"))
    n_q = len(data.heldout)
    default_name = "index" + ("" if kernels.enabled() else " (numba missing)")
    variants = {default_name: (fast, None), "index, numpy, 1 thread": (plain, "numpy")}
    res = run_queries(variants, data, range(n_q), block=BLOCK)
    res_fast = res[default_name]
    few = range(min(args.exact_queries, n_q))
    res_few = run_queries({"exact": (exact, None), "index": (fast, None)}, data, few)
    res_exact, res_fast_same = res_few["exact"], res_few["index"]
    ratio = res_exact["median_ms"] / res_fast_same["median_ms"]
    plain_ratio = res["index, numpy, 1 thread"]["median_ms"] / res_fast["median_ms"]
    rows = [{"retrieval": "exact", **{k: v for k, v in res_exact.items()
                                      if k != "stage_median_ms"}}]
    rows += [{"retrieval": f"{name} ({data.index_kind})",
              **{k: v for k, v in r.items() if k != "stage_median_ms"}} for name, r in res.items()]
    print(f"map: {data.n_frames} frames, {len(data.features)} features, "
          f"{map_path.stat().st_size / 2**20:.0f} MiB; load + index: median "
          f"{median(loads):.2f} s")
    print_table(rows, ["retrieval", "n", "localized", "median_ms", "p95_ms",
                       "median_trans_err_m", "median_rot_err_deg"])
    for name, r in res.items():
        print(f"stage medians (ms), {name}: " + ", ".join(
            f"{k} {v:.1f}" for k, v in r["stage_median_ms"].items()))
    print(f"speed-up of index over exact on the same {res_exact['n']} queries: {ratio:.0f}x")
    print(f"speed-up of the default (compiled kernels, 2 threads) over numpy on 1 thread: "
          f"{plain_ratio:.2f}x")
    write_json(args.out, {"benchmark": "query", "map_frames": data.n_frames,
                          "map_features": len(data.features), "index_kind": data.index_kind,
                          "kernels": kernels.enabled(), "load_s": loads, "exact": res_exact,
                          "index": res_fast, "index_numpy_1_thread": res["index, numpy, 1 thread"],
                          "index_same_queries": res_fast_same, "speedup": ratio,
                          "speedup_over_numpy_1_thread": plain_ratio})


if __name__ == "__main__":
    main()
