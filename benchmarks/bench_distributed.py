"""Dask on this machine: a LocalCluster build against ``--jobs``, and a sharded map's query
latency against one map with the same frames, measured in the same run.

Build: the same sequence (default: the shared fr1_xyz) with ``--jobs N`` and on a
``LocalCluster`` of N single-threaded worker processes (started once, outside the
timing; its start-up is reported apart), alternating, ``--repeats`` times each; the maps
are checked to be identical. Query: the sequence mapped once with every 5th frame held
out, and as 4 shards cut by time (its quarters, same frames, same held-out frames); the
held-out frames (every ``--query-every``-th) are localized against the one map, the
local 4-shard ``MapSet`` and the 4 shards on the LocalCluster (``ShardClient``: every
shard verifies its own candidates, so it does up to 4 times the verification work), after
a warm-up of 10 queries each. The localized counts are compared. ``--jobs`` starts its
processes inside its timing, the cluster outside (``overhead_ratio_with_startup`` adds
the cluster's start-up).

    python -m benchmarks.bench_distributed [--sequence DIR] [--workers 2] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from benchmarks.bench_build import _load
from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)


def _latencies(localizer, queries) -> tuple[list[float], int, list[dict]]:
    ms, n_ok, timings = [], 0, []
    for q in queries:
        t = time.perf_counter()
        r = localizer.localize(q)
        ms.append((time.perf_counter() - t) * 1e3)
        n_ok += r.localized
        timings.append(r.timings_ms)
    return ms, n_ok, timings


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    # imported here: the cluster's worker processes re-import __main__ (spawn)
    import numpy as np
    from distributed import Client, LocalCluster

    from reloc.build.builder import build_map
    from reloc.distributed.cluster import shard_client
    from reloc.io.images import read_gray
    from reloc.io.tum import load_sequence
    from reloc.localization.localize import QueryInput, load_localizer
    from reloc.localization.mapset import load_map_set
    from reloc.mapfile.mapdb import read_map

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path,
                    default=shared_data_dir() / "tum" / "rgbd_dataset_freiburg1_xyz")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--query-every", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "distributed.json")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                           dashboard_address=None)
    client = Client(cluster)
    client.run(lambda: __import__("reloc.build.builder"))  # the imports of a first task
    startup_s = time.perf_counter() - t0
    build_s: dict[str, list[float]] = {"jobs": [], "dask": []}
    loads, peaks = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        frames = 0
        for _ in range(args.repeats):
            for kind in ("jobs", "dask"):
                loads.append(_load())
                rep = build_map(args.sequence, tmp / f"{kind}.h5", overwrite=True,
                                index="none", jobs=args.workers,
                                scheduler=client if kind == "dask" else None)
                build_s[kind].append(rep.seconds)
                frames = rep.n_mapped
                if kind == "dask":
                    peaks = rep.peak_rss_bytes
        a, b = read_map(tmp / "jobs.h5"), read_map(tmp / "dask.h5")
        identical = all(np.array_equal(getattr(a.features, n), getattr(b.features, n),
                                       equal_nan=True)
                        for n in ("keypoints", "descriptors", "points_world"))
        build_rows = [{"build": f"--jobs {args.workers}" if k == "jobs" else
                       f"LocalCluster({args.workers})", "frames": frames,
                       "median_s": median(ts), "min_s": min(ts),
                       "frames_per_s": frames / median(ts),
                       "overhead_ratio": median(ts) / median(build_s["jobs"]),
                       "overhead_ratio_with_startup": (median(ts) + (startup_s if k == "dask"
                                                                     else 0.0))
                       / median(build_s["jobs"]), "runs_s": ts}
                      for k, ts in build_s.items()]

        # ---- query: one map against 4 shards cut by time, same frames
        one = build_map(args.sequence, tmp / "one.h5", holdout_every=5, jobs=args.workers)
        seq = load_sequence(args.sequence)
        span = seq.frames[-1].timestamp_s - seq.frames[0].timestamp_s
        cuts = [None, span / 4, span / 2, 3 * span / 4, None]
        (tmp / "set").mkdir()
        for i in range(4):
            build_map(args.sequence, tmp / "set" / f"q{i}.h5", holdout_every=5,
                      range_s=(cuts[i], cuts[i + 1]), scheduler=client)
        single = load_localizer(one.path)
        sharded = load_map_set(tmp / "set")
        remote = shard_client(tmp / "set", client)
        assert sharded.data.n_frames == single.data.n_frames, "the shards hold other frames"
        held = [seq.frames[int(i)] for i in single.data.heldout.index[::args.query_every]]
        queries = [QueryInput(read_gray(args.sequence / f.rgb)) for f in held
                   if f.t_world_cam is not None]
        query_rows = []
        for name, loc in (("one map", single), ("4 shards, local MapSet", sharded),
                          (f"4 shards on LocalCluster({args.workers})", remote)):
            _latencies(loc, queries[:10])  # warm-up: page in the maps, load on the workers
            ms, n_ok, timings = _latencies(loc, queries)
            shard_ms = [sum(t.get("retrieve_shards", {}).values()) /
                        max(1, len(t.get("retrieve_shards", {}))) for t in timings]
            query_rows.append({"map": name, "queries": len(queries), "localized": n_ok,
                               "median_ms": median(ms), "p95_ms": percentile(ms, 95),
                               "retrieve_ms": median([t["retrieve"] for t in timings]),
                               "retrieve_per_shard_ms": median(shard_ms) if shard_ms[0]
                               else None})
    client.close()
    cluster.close()
    print(f"build of {args.sequence.name}: {frames} frames, {args.repeats} repeats, maps "
          f"identical: {identical}; cluster start-up {startup_s:.1f} s (not in the timings); "
          f"load average {min(loads):.2f}..{max(loads):.2f} on {os.cpu_count()} cpus")
    print_table(build_rows, ["build", "frames", "median_s", "min_s", "frames_per_s",
                             "overhead_ratio", "overhead_ratio_with_startup"])
    print_table(query_rows, ["map", "queries", "localized", "median_ms", "p95_ms",
                             "retrieve_ms", "retrieve_per_shard_ms"])
    write_json(args.out, {"benchmark": "distributed", "sequence": str(args.sequence),
                          "workers": args.workers, "repeats": args.repeats,
                          "cluster_startup_s": startup_s, "identical": identical,
                          "build": build_rows, "build_peak_rss_bytes": peaks,
                          "query": query_rows, "load_average_1min": loads})


if __name__ == "__main__":
    main()
