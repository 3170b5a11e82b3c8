"""Retrieval stage: the fast index (``ivf``) against exact k-NN, on real ORB descriptors.

    python -m benchmarks.bench_retrieval --map fr1.h5 [--frames 1000,10000] [--k 8]
        [--nprobe 2,4] [--threads 1,2] [--per-frame N] [--out benchmarks/results/retrieval.json]

Queries are always real: the ORB descriptors (the map's ORB settings, ~1000 per
image) of the map's held-out frames. One query = one search of all of a frame's
descriptors for k neighbours each, then ``frame_votes`` (ratio 0.8, max distance 64).

Part 1, the real map (``--map``, e.g. TUM fr1_xyz: 211 frames, 211k descriptors):
exact (``faiss.IndexBinaryFlat``) and ivf search every query frame; reported are
recall@1 (fraction of query descriptors whose nearest distance equals the exact
one -- tie-proof), recall@k (fraction of the exact k nearest found: a returned
neighbour counts when its distance is <= the exact k-th distance), the agreement of
the top-5 frames by votes (|top5_ivf & top5_exact| / 5), whether the top frame is
the same, the ratio of the votes in the top-5 frames (ivf / exact), and the time per
query (median and p95 over ``--repeats`` timed calls after 3 warm-up calls, queries
taken in turn) of both kinds measured in the same run, with their ratio.

Part 2, scale (``--frames``): map descriptors are synthesized from the real map.
Synthetic frame j is a copy of real frame s = j mod F (F real frames): every
descriptor is XORed with a bit-flip mask in which each of the 256 bits is set
independently with probability ``--flip-prob`` (default 0.05, ~12.8 bits; real
matches between neighbouring fr1 frames are at a median of ~15 bits) -- the masks
are drawn uniformly from a pool of 2^18 independently generated masks, so the
synthesis is fast -- and every keypoint response is multiplied by exp(N(0, 0.1^2))
(this only matters for ``--per-frame``, which indexes the strongest responses of
each frame). Keypoint positions play no part in retrieval and are not synthesized.
Each synthetic frame therefore looks like a frame taken near real frame s, and the
map holds ~frames/F near-copies of every real frame. Reported: build time
(training + assigning), index memory (``nbytes``: 36 bytes per descriptor, its code and
row, + centroids) and the growth of the process RSS while building, search time per query (median,
p95; 1 and 2 threads), recall@1 / recall@k against exact k-NN over the same
synthetic map, and vote agreement. Exact search of the whole map is done only
within ``--exact-budget`` Hamming distance evaluations per scale (default 3e10,
~30-60 s here): whole query frames while they fit (then the vote agreement is
measured too, also at the level of source frames, since the copies of one real
frame are near-ties for the votes), else a random sample of query descriptors
(recall only); the exact time per query is then the measured time scaled to 1000
descriptors. At scale exact search runs with max(``--threads``) threads, and the
speedup column divides its time by the ivf time at the row's thread count. With
``--per-frame`` the recall is still measured against exact search of the *whole*
map, so it counts the neighbours that were left out of the index as misses.

Results: a table per part on stdout and JSON (machine, versions, load average --
the timings are only as good as the machine is idle -- settings, all numbers) at
``--out``.
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    write_json,
)

POOL_BITS = 18
RATIO, MAX_DISTANCE, TOP = 0.8, 64, 5


# ----------------------------------------------------------------------------- helpers


def rss_bytes() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def query_descriptors(data) -> list[np.ndarray]:
    from reloc.features.orb import extract
    from reloc.io.images import read_gray

    out = []
    for rel in data.heldout.rgb:
        _, desc = extract(read_gray(Path(data.sequence_dir) / rel), data.orb_config)
        if len(desc):
            out.append(desc)
    if not out:
        raise SystemExit("the map has no held-out frames with ORB features to query with")
    return out


def timed(fn, queries: list[np.ndarray], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Wall and CPU ms per call of fn(query), queries taken in turn."""
    for i in range(warmup):
        fn(queries[i % len(queries)])
    wall, cpu = [], []
    for i in range(repeats):
        q = queries[i % len(queries)]
        t, c = time.perf_counter(), time.process_time()
        fn(q)
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return {"median_ms": median(wall), "p95_ms": percentile(wall, 95),
            "cpu_median_ms": median(cpu), "n": repeats}


def recall(d: np.ndarray, d_exact: np.ndarray) -> tuple[float, float]:
    """recall@1 and recall@k of one result against the exact one (distances only)."""
    k = d_exact.shape[1]
    r1 = float(np.mean(d[:, 0] == d_exact[:, 0]))
    rk = float(np.mean(np.minimum(k, (d <= d_exact[:, -1:]).sum(axis=1)) / k))
    return r1, rk


def vote_agreement(res, res_exact, feature_frame, n_frames, source=None) -> dict[str, float]:
    from reloc.retrieval.index import frame_votes, top_frames

    v, _ = frame_votes(*res, feature_frame, n_frames, RATIO, MAX_DISTANCE)
    ve, _ = frame_votes(*res_exact, feature_frame, n_frames, RATIO, MAX_DISTANCE)
    t, te = top_frames(v, TOP), top_frames(ve, TOP)
    out = {"top5": len(set(t) & set(te)) / TOP,
           "top1": float(len(t) > 0 and len(te) > 0 and t[0] == te[0]),
           "votes_ratio": float(v[t].sum() / max(1, ve[te].sum()))}
    if source is not None:
        # the copies of one real frame are near-ties; compare the best source frames
        vs = np.bincount(source, weights=v, minlength=source.max() + 1)
        vse = np.bincount(source, weights=ve, minlength=source.max() + 1)
        out["top5_source"] = len(set(top_frames(vs, TOP)) & set(top_frames(vse, TOP))) / TOP
    return out


def mean_of(dicts: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([d[k] for d in dicts])) for k in dicts[0]} if dicts else {}


def set_threads(n: int) -> None:
    from reloc.retrieval.index import set_num_threads

    set_num_threads(n)


def search_fn(index, k):
    return lambda q: index.search(q, k)


# ----------------------------------------------------------------------------- part 1


def run_real(data, queries, args) -> list[dict[str, Any]]:
    from reloc.retrieval.index import build_index, frame_votes

    desc, ff, nf = data.features.descriptors, data.feature_frame, data.n_frames
    k = args.k
    set_threads(max(args.threads))
    exact = build_index("exact", desc)
    exact_res = [exact.search(q, k) for q in queries]
    t = time.perf_counter()
    ivf = build_index("ivf", desc, **build_params(args, data))
    build_s = time.perf_counter() - t
    rows = []
    for nt in args.threads:
        set_threads(nt)
        te = timed(search_fn(exact, k), queries, max(3, args.repeats // 3))
        rows.append({"part": "real", "frames": nf, "descriptors": len(desc), "kind": "exact",
                     "threads": nt, "nprobe": "", "recall@1": 1.0, f"recall@{k}": 1.0,
                     "top5": 1.0, "top1": 1.0, "votes_ratio": 1.0,
                     "search_ms": te["median_ms"], "p95_ms": te["p95_ms"],
                     "cpu_ms": te["cpu_median_ms"], "speedup": 1.0, "build_s": 0.0,
                     "index_MB": exact.nbytes / 2**20, "load": loadavg()})
        for nprobe in args.nprobe:
            ivf.nprobe = nprobe
            res = [ivf.search(q, k) for q in queries]
            rec = [recall(r[0], e[0]) for r, e in zip(res, exact_res, strict=True)]
            agree = mean_of([vote_agreement(r, e, ff, nf)
                             for r, e in zip(res, exact_res, strict=True)])
            ti = timed(search_fn(ivf, k), queries, args.repeats)
            rows.append({"part": "real", "frames": nf, "descriptors": len(desc), "kind": "ivf",
                         "threads": nt, "nprobe": nprobe,
                         "recall@1": float(np.mean([r[0] for r in rec])),
                         f"recall@{k}": float(np.mean([r[1] for r in rec])), **agree,
                         "search_ms": ti["median_ms"], "p95_ms": ti["p95_ms"],
                         "cpu_ms": ti["cpu_median_ms"],
                         "speedup": te["median_ms"] / ti["median_ms"], "build_s": build_s,
                         "index_MB": ivf.nbytes / 2**20, "params": dict(ivf.params),
                         "load": loadavg()})
    ivf.nprobe = args.nprobe[0]
    res = ivf.search(queries[0], k)
    votes_t = timed(lambda _q: frame_votes(*res, ff, nf, RATIO, MAX_DISTANCE), queries,
                    args.repeats)
    for r in rows:
        r["votes_ms"] = votes_t["median_ms"]
    return rows


# ----------------------------------------------------------------------------- part 2


def synthesize(desc: np.ndarray, offsets: np.ndarray, response: np.ndarray, n_frames: int,
               flip_prob: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                       np.ndarray]:
    """Synthetic map of n_frames frames (see the module docstring).

    Returns descriptors (N, 32) uint8, offsets (n_frames+1,), responses (N,) float32
    and the source real frame of every synthetic frame (n_frames,).
    """
    rng = np.random.default_rng(seed)
    pool = np.concatenate([np.packbits(rng.random((1 << 16, 256), np.float32) < flip_prob,
                                       axis=1) for _ in range(1 << (POOL_BITS - 16))])
    n_real = len(offsets) - 1
    source = np.arange(n_frames) % n_real
    counts = np.diff(offsets)[source]
    new_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n = int(new_off[-1])
    out = np.empty((n, 32), np.uint8)
    resp = np.empty(n, np.float32)
    step = 2048
    for f0 in range(0, n_frames, step):
        f1 = min(n_frames, f0 + step)
        a, b = int(new_off[f0]), int(new_off[f1])
        # row of the real descriptor behind every synthetic row of frames f0..f1
        rows = np.arange(a, b) + np.repeat(offsets[source[f0:f1]] - new_off[f0:f1], counts[f0:f1])
        np.bitwise_xor(desc[rows], pool[rng.integers(0, len(pool), b - a)], out=out[a:b])
        resp[a:b] = response[rows] * np.exp(rng.normal(0.0, 0.1, b - a)).astype(np.float32)
    return out, new_off, resp, source


def run_scale(data, queries, n_frames: int, args) -> list[dict[str, Any]]:
    from reloc.retrieval.index import build_index

    k = args.k
    t = time.perf_counter()
    desc, off, resp, source = synthesize(data.features.descriptors, data.feature_offsets,
                                         data.features.keypoints[:, 5], n_frames,
                                         args.flip_prob, args.seed)
    synth_s = time.perf_counter() - t
    n = len(desc)
    ff = np.repeat(np.arange(n_frames, dtype=np.int64), np.diff(off))
    print(f"  {n_frames} frames: {n} descriptors synthesized in {synth_s:.1f} s", flush=True)
    set_threads(max(args.threads))
    gc.collect()
    rss0 = rss_bytes()
    t = time.perf_counter()
    params = build_params(args, data)
    if args.per_frame:
        ivf = build_index("ivf", desc, feature_offsets=off, response=resp, **params)
    else:
        ivf = build_index("ivf", desc, **params)
    build_s = time.perf_counter() - t
    rss_build = rss_bytes() - rss0
    print(f"  ivf built in {build_s:.1f} s: {ivf.params}", flush=True)

    # exact k-NN within the budget: whole query frames, else a descriptor sample
    budget_rows = int(args.exact_budget // n)
    n_full = min(len(queries), budget_rows // 1000, args.exact_queries)
    exact = build_index("exact", desc)
    if n_full >= 1:
        qsets = queries[:n_full]
        sample_note = f"{n_full} whole query frames"
    else:
        allq = np.concatenate(queries)
        m = max(100, min(len(allq), budget_rows))
        pick = np.random.default_rng(args.seed).choice(len(allq), m, replace=False)
        qsets = [allq[np.sort(pick)]]
        sample_note = f"{m} sampled query descriptors"
    t = time.perf_counter()
    exact_res = [exact.search(q, k) for q in qsets]
    exact_s = time.perf_counter() - t
    exact_ms = exact_s * 1e3 / sum(len(q) for q in qsets) * 1000  # per 1000 descriptors
    print(f"  exact on {sample_note}: {exact_s:.1f} s", flush=True)
    del exact
    gc.collect()
    rows = []
    for nt in args.threads:
        set_threads(nt)
        for nprobe in args.nprobe:
            ivf.nprobe = nprobe
            res = [ivf.search(q, k) for q in qsets]
            rec = [recall(r[0], e[0]) for r, e in zip(res, exact_res, strict=True)]
            agree = (mean_of([vote_agreement(r, e, ff, n_frames, source)
                              for r, e in zip(res, exact_res, strict=True)]) if n_full >= 1 else {})
            ti = timed(search_fn(ivf, k), queries, args.repeats)
            rows.append({"part": "scale", "frames": n_frames, "descriptors": n,
                         "indexed": ivf.ntotal, "kind": "ivf", "threads": nt, "nprobe": nprobe,
                         "recall@1": float(np.mean([r[0] for r in rec])),
                         f"recall@{k}": float(np.mean([r[1] for r in rec])), **agree,
                         "search_ms": ti["median_ms"], "p95_ms": ti["p95_ms"],
                         "cpu_ms": ti["cpu_median_ms"], "exact_ms": exact_ms,
                         "exact_threads": max(args.threads),
                         "speedup": exact_ms / ti["median_ms"], "build_s": build_s,
                         "index_MB": ivf.nbytes / 2**20, "rss_build_MB": rss_build / 2**20,
                         "map_desc_MB": desc.nbytes / 2**20, "recall_on": sample_note,
                         "params": dict(ivf.params), "load": loadavg()})
    return rows


def build_params(args, data) -> dict[str, Any]:
    p: dict[str, Any] = {"nprobe": args.nprobe[0]}
    if args.per_frame:
        p["per_frame"] = args.per_frame
    return p


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    from reloc.mapfile.mapdb import read_map

    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_retrieval",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--map", required=True, help="map file (reloc build-map) with held-out frames")
    ap.add_argument("--frames", default="1000",
                    help="comma-separated synthetic map sizes in frames ('' = none)")
    ap.add_argument("--k", type=int, default=8, help="neighbours per query descriptor")
    ap.add_argument("--nprobe", default="2,3,4", help="comma-separated ivf nprobe values")
    ap.add_argument("--threads", default="1,2", help="comma-separated faiss thread counts")
    ap.add_argument("--per-frame", type=int, default=0,
                    help="index only the N strongest keypoints per frame (0 = all)")
    ap.add_argument("--flip-prob", type=float, default=0.05, help="synthesis bit-flip probability")
    ap.add_argument("--repeats", type=int, default=30, help="timed searches per setting")
    ap.add_argument("--exact-budget", type=float, default=3e10,
                    help="Hamming distances the exact baseline may spend per scale")
    ap.add_argument("--exact-queries", type=int, default=5,
                    help="at most this many whole query frames for the exact baseline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-real", action="store_true", help="skip part 1")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "retrieval.json")
    args = ap.parse_args(argv)
    args.nprobe = _ints(args.nprobe)
    args.threads = _ints(args.threads)
    frames = _ints(args.frames)
    if not args.nprobe or not args.threads:
        ap.error("--nprobe and --threads need at least one value")

    data = read_map(args.map, load_index=False)
    queries = query_descriptors(data)
    print(f"map {args.map}: {data.n_frames} frames, {len(data.features)} descriptors; "
          f"{len(queries)} query frames, ~{int(np.mean([len(q) for q in queries]))} "
          f"descriptors each; k={args.k}; load {loadavg()}", flush=True)
    load_start = loadavg()
    rows: list[dict[str, Any]] = []
    cols = ["frames", "descriptors", "kind", "threads", "nprobe", "recall@1",
            f"recall@{args.k}", "top5", "top1", "votes_ratio", "search_ms", "p95_ms",
            "cpu_ms", "speedup", "build_s", "index_MB"]
    if not args.skip_real:
        print("\n## Real map (exact vs ivf, same run)")
        real = run_real(data, queries, args)
        print_table(real, cols + ["votes_ms"])
        rows += real
    scale_cols = ["frames", "descriptors", "indexed", "threads", "nprobe", "recall@1",
                  f"recall@{args.k}", "top5", "top5_source", "votes_ratio", "search_ms",
                  "p95_ms", "cpu_ms", "exact_ms", "speedup", "build_s", "index_MB",
                  "rss_build_MB"]
    for nf in frames:
        print(f"\n## Synthetic map of {nf} frames", flush=True)
        sc = run_scale(data, queries, nf, args)
        print_table(sc, scale_cols)
        rows += sc
        gc.collect()
    payload = {
        "benchmark": "retrieval",
        "settings": {"map": str(args.map), "k": args.k, "nprobe": args.nprobe,
                     "threads": args.threads, "per_frame": args.per_frame or None,
                     "flip_prob": args.flip_prob, "repeats": args.repeats,
                     "exact_budget": args.exact_budget, "exact_queries": args.exact_queries,
                     "seed": args.seed, "ratio": RATIO, "max_distance": MAX_DISTANCE,
                     "frames": frames, "n_queries": len(queries),
                     "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "")},
        "load_average": {"start": load_start, "end": loadavg()},
        "results": rows,
    }
    path = write_json(args.out, payload)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
