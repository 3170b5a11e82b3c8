"""End-to-end query latency at 1000 map frames: the fast index against exact matching.

The map is a real build (``reloc build-map``) of a synthetic TUM-layout sequence
(``reloc synth``, seed 0) of ``--frames`` + held-out frames: every 11th frame is held
out, so 1100 synthesized frames give a 1000-frame map of ~1000 ORB features each and
100 query images with exact ground truth. Both retrieval modes localize the same
held-out frames in the same run (exact on the first ``--exact-queries`` only: it costs
seconds per query); each query is timed end to end (ORB extraction, retrieval,
matching, verification, PnP) after a warm-up, and the ratio of the medians is printed.
Map load time (``read_map`` + index deserialization) is measured too.

    python -m benchmarks.bench_query [--frames 1000] [--workdir benchmarks/.cache]
"""

from __future__ import annotations

import argparse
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

    from reloc.build import build_map, default_jobs
    from reloc.features import OrbConfig
    from reloc.index import DEFAULT_INDEX
    from reloc.synth import synthesize_sequence

    n_total = frames + frames // (every - 1)
    seq = workdir / f"synth_{n_total}"
    orb = OrbConfig()
    tag = hashlib.sha1(json.dumps(orb.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    map_path = workdir / f"synth_{n_total}-{DEFAULT_INDEX}-{orb.name}-{tag}.h5"
    if not (seq / "rgb.txt").is_file():
        t = time.perf_counter()
        synthesize_sequence(seq, n_frames=n_total, seed=0, overwrite=True)
        print(f"synthesized {n_total} frames in {time.perf_counter() - t:.0f} s")
    if not map_path.is_file():
        rep = build_map(seq, map_path, holdout_every=every, holdout_offset=every - 1,
                        jobs=default_jobs(), index=DEFAULT_INDEX)
        print(f"built {rep.n_mapped}-frame map in {rep.seconds:.0f} s")
    return map_path


def run_queries(localizer, data, rows, warmup: int = 1,
                wrong_place_m: float = float("inf")) -> dict:
    """Localize the held-out frames ``rows`` end to end after ``warmup`` untimed queries.

    A pose more than ``wrong_place_m`` from the ground truth counts as ``wrong_place``
    (localized, but elsewhere) and stays out of the error medians.
    """
    from reloc.images import read_gray
    from reloc.localize import QueryInput

    rows = list(rows)
    images = [read_gray(Path(data.sequence_dir) / data.heldout.rgb[i]) for i in rows]
    for img in images[:warmup]:
        localizer.localize(QueryInput(img))
    total, stages, te, re = [], {k: [] for k in ("extract", "retrieve", "match", "verify",
                                                 "pose")}, [], []
    n_loc = wrong = 0
    for i, img in zip(rows, images, strict=True):
        gt = data.heldout.t_world_cam[i]
        t = time.perf_counter()
        r = localizer.localize(QueryInput(img, gt_t_world_cam=gt))
        total.append((time.perf_counter() - t) * 1e3)
        for k in stages:
            stages[k].append(r.timings_ms[k])
        if r.localized:
            n_loc += 1
            if r.gt["trans_err_m"] > wrong_place_m:
                wrong += 1
            else:
                te.append(r.gt["trans_err_m"])
                re.append(r.gt["rot_err_deg"])
    return {"n": len(images), "localized": n_loc, "wrong_place": wrong,
            "median_ms": median(total), "p95_ms": percentile(total, 95),
            "stage_median_ms": {k: median(v) for k, v in stages.items()},
            "median_trans_err_m": median(te), "median_rot_err_deg": median(re)}


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    from reloc.localize import LocalizeConfig, Localizer
    from reloc.mapdb import read_map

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
    exact = Localizer(data, LocalizeConfig(retrieval="exact"))
    n_q = len(data.heldout)
    res_fast = run_queries(fast, data, range(n_q))
    res_exact = run_queries(exact, data, range(min(args.exact_queries, n_q)))
    res_fast_same = run_queries(fast, data, range(min(args.exact_queries, n_q)))
    ratio = res_exact["median_ms"] / res_fast_same["median_ms"]
    rows = [
        {"retrieval": "exact", **{k: v for k, v in res_exact.items() if k != "stage_median_ms"}},
        {"retrieval": f"index ({data.index_kind})",
         **{k: v for k, v in res_fast.items() if k != "stage_median_ms"}},
    ]
    print(f"map: {data.n_frames} frames, {len(data.features)} features, "
          f"{map_path.stat().st_size / 2**20:.0f} MiB; load + index: median "
          f"{median(loads):.2f} s")
    print_table(rows, ["retrieval", "n", "localized", "median_ms", "p95_ms",
                       "median_trans_err_m", "median_rot_err_deg"])
    print("stage medians (ms), index: " + ", ".join(
        f"{k} {v:.1f}" for k, v in res_fast["stage_median_ms"].items()))
    print(f"speed-up of index over exact on the same {res_exact['n']} queries: {ratio:.0f}x")
    write_json(args.out, {"benchmark": "query", "map_frames": data.n_frames,
                          "map_features": len(data.features), "index_kind": data.index_kind,
                          "load_s": loads, "exact": res_exact, "index": res_fast,
                          "index_same_queries": res_fast_same, "speedup": ratio})


if __name__ == "__main__":
    main()
