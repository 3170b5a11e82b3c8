"""``reloc serve`` under load: N concurrent clients against one server on bench_query's map.

The map is bench_query's (``ensure_map``: the shared fr1_xyz and fr3_teddy recordings,
every 5th frame held out, grown to ``--frames`` map frames with synthetic ones); the
queries are ``--queries`` of its real held-out frames, spread over both recordings.

First, in this process and before the server starts, the same frames go through the
library (``load_localizer`` with the server workers' config, one thread per query):
decode the PNG bytes, localize, encode the answer as JSON, each timed; and localize once
more with the default config (two pipeline threads, as bench_query measures). These
answers are the reference: a served answer that differs from its frame's (timings aside)
counts as ``wrong``.

Then each of N client threads (``reloc.service.client.ServiceClient``, one request at a
time) cycles through the frames for ``--seconds``. Reported per N: throughput, the ideal
throughput for this machine (the single client's rate times min(N, workers, usable
cores): a worker runs one query on one core, so with 2 workers on 2 cores 2x the single
client is the ceiling, not a gain) and achieved / ideal; p50/p95/p99 latency as the
client sees it; errors (non-200 or no answer); wrong answers; the CPU time of the server
(all its processes) and of the client threads (this process: they share the cores with
the server); the server's memory after the warm-up (until it is steady, ``warm_up``) and
at the end, summed over the server and its worker processes: PSS (shared pages such as
the memory-mapped map counted once; /proc smaps_rollup), and RSS for comparison.

The single client's latency is taken apart: the query in the server's worker (the
answers' ``timings_ms.total``), the PNG decode and the JSON encode around it (timed in
this process), and the remainder, HTTP (the client's multipart body, the connection, the
server's parsing, the pipe to the worker process and back); beside it the same query in
this process, with the workers' one thread and with the default two.
Baseline in the same run: the same frames through ``reloc query --jobs 2 --json``
(a process per batch), end to end and without its start-up (the batch of 1 subtracted).

    python -m benchmarks.bench_serve [--clients 1,2,4,8,16] [--seconds 60] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from benchmarks.bench_query import CACHE, ensure_map
from benchmarks.common import (
    RESULTS_DIR,
    configure_process,
    median,
    percentile,
    print_table,
    shared_data_dir,
    write_json,
)


def process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (the server, its worker processes, their helpers)."""
    out = [pid]
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children = (task / "children").read_text().split()
        except OSError:  # the thread ended
            continue
        for child in children:
            out += process_tree(int(child))
    return out


def memory_bytes(pid: int) -> dict[str, int]:
    """Memory of ``pid`` and its descendants: the sum of PSS (a page shared by k
    processes, such as the memory-mapped map, counts 1/k in each, so once in all; split
    into anonymous memory and file pages, the map among them) and, for comparison, the
    sum of RSS (shared pages counted in every process)."""
    total = {"pss": 0, "pss_anon": 0, "pss_file": 0, "rss": 0, "processes": 0}
    for p in process_tree(pid):
        try:
            text = Path(f"/proc/{p}/smaps_rollup").read_text()
        except OSError:  # it ended meanwhile
            continue
        fields = {ln.split(":")[0]: ln.split()[1] for ln in text.splitlines()[1:]}
        for key in ("pss", "pss_anon", "pss_file", "rss"):
            total[key] += int(fields[key.title()]) * 1024
        total["processes"] += 1
    return total


def cpu_s(pid: int) -> float:
    """CPU time (user + system) of ``pid`` and its live descendants, seconds."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for p in process_tree(pid):
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])
    return total / tick


def own_cpu_s() -> float:
    """CPU time of this process (the client threads), seconds."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(map_path: Path, workers: int, queue: int, in_process: bool = False
                 ) -> tuple[subprocess.Popen, str]:
    from reloc.core.errors import ServiceError
    from reloc.service.client import ServiceClient

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "reloc", "serve", "--map", str(map_path),
                             "--port", str(port), "--workers", str(workers), "--queue",
                             str(queue), "--no-access-log", "-q",
                             *(["--in-process"] if in_process else [])])
    url = f"http://127.0.0.1:{port}"
    client = ServiceClient(url, timeout_s=5)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"reloc serve exited with {proc.returncode}")
        try:
            client.health()
            return proc, url
        except ServiceError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("reloc serve not ready in 120 s")


def _answer(d: dict) -> dict:
    """An answer without what may differ between two runs of the same query: its timings
    and the name it echoes."""
    return {k: v for k, v in d.items() if k not in ("timings_ms", "image")}


def in_process(map_path: Path, frames: list[bytes], threads: int | None) -> dict:
    """The frames through the library in this process: per frame the decode, localize and
    JSON-encode times (ms) and the answer (``threads``: per query, None for the default),
    after two untimed queries."""
    import dataclasses
    import json

    from reloc.io.images import decode_gray
    from reloc.localization.localize import LocalizeConfig, QueryInput, load_localizer

    config = LocalizeConfig()
    if threads is not None:
        config = dataclasses.replace(config, threads=threads)
    localizer = load_localizer(map_path, config)
    size = (localizer.camera.width, localizer.camera.height)
    for data in frames[:2]:
        localizer.localize(QueryInput(decode_gray(data, size)))
    out: dict = {"threads": config.threads, "decode_ms": [], "localize_ms": [],
                 "encode_ms": [], "total_ms": [], "answers": []}
    for data in frames:
        t0 = time.perf_counter()
        image = decode_gray(data, size)
        t1 = time.perf_counter()
        result = localizer.localize(QueryInput(image))
        t2 = time.perf_counter()
        line = result.to_json()
        t3 = time.perf_counter()
        for key, ms in (("decode_ms", t1 - t0), ("localize_ms", t2 - t1),
                        ("encode_ms", t3 - t2), ("total_ms", t3 - t0)):
            out[key].append(ms * 1e3)
        out["answers"].append(_answer(json.loads(line)))
    return out


def _p50s(run: dict) -> dict:
    return {"threads": run["threads"],
            **{f"{k[:-3]}_p50_ms": median(run[k])
               for k in ("decode_ms", "localize_ms", "encode_ms", "total_ms")}}


def load_level(url: str, frames: list[bytes], reference: list[dict], n_clients: int,
               seconds: float) -> dict:
    """``n_clients`` threads sending ``frames`` for ``seconds``; an answer other than the
    frame's ``reference`` (``_answer``) is ``wrong``."""
    from reloc.core.errors import ServiceError
    from reloc.service.client import ServiceClient

    client = ServiceClient(url)
    latencies_ms: list[float] = []
    pipeline_ms: list[float] = []  # the answers' timings_ms.total: the query in the worker
    counts = {"errors": 0, "wrong": 0, "localized": 0}
    lock = threading.Lock()
    stop_at = time.perf_counter() + seconds

    def run(offset: int) -> None:
        i = offset
        while time.perf_counter() < stop_at:
            k = i % len(frames)
            i += 1
            t = time.perf_counter()
            try:
                d = client.localize(frames[k])
            except ServiceError:
                with lock:
                    counts["errors"] += 1
                continue
            ms = (time.perf_counter() - t) * 1e3
            with lock:
                latencies_ms.append(ms)
                pipeline_ms.append(d["timings_ms"]["total"])
                counts["localized"] += d["status"] == "localized"
                counts["wrong"] += _answer(d) != reference[k]

    t0 = time.perf_counter()
    threads = [threading.Thread(target=run, args=(k * len(frames) // n_clients,))
               for k in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return {"clients": n_clients, "seconds": elapsed, "answers": len(latencies_ms),
            "throughput_qps": len(latencies_ms) / elapsed,
            "p50_ms": median(latencies_ms), "p95_ms": percentile(latencies_ms, 95),
            "p99_ms": percentile(latencies_ms, 99),
            "server_pipeline_p50_ms": median(pipeline_ms), **counts}


def warm_up(url: str, frames: list[bytes], reference: list[dict], clients: int, pid: int,
            round_s: float = 5.0, max_rounds: int = 12) -> dict:
    """Rounds of ``clients`` clients until the server's memory (PSS) grew by less than
    0.5 % in a round (at least two rounds): each worker maps the pages of the map its
    queries read, so memory rises until every worker has seen the frames; growth after
    that would be a leak."""
    before, answers = memory_bytes(pid)["pss"], 0
    for k in range(1, max_rounds + 1):
        answers += load_level(url, frames, reference, clients, round_s)["answers"]
        after = memory_bytes(pid)["pss"]
        if k >= 2 and after < before * 1.005:
            break
        before = after
    return {"seconds": k * round_s, "answers": answers}


def cli_baseline(map_path: Path, paths: list[Path], jobs: int = 2) -> dict:
    """``reloc query --jobs N --json`` over ``paths``: wall time of the batch and of one
    image (start-up and map load), and the rate without the start-up."""
    def wall(items: list[Path]) -> float:
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "reloc", "query", "--map", str(map_path),
                        "--jobs", str(jobs), "--json", "-q", *map(str, items)], check=True,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t

    one_s, all_s = wall(paths[:1]), wall(paths)
    return {"jobs": jobs, "images": len(paths), "wall_s": all_s, "one_image_wall_s": one_s,
            "throughput_qps": len(paths) / all_s,
            "throughput_without_startup_qps": (len(paths) - 1) / max(all_s - one_s, 1e-9)}


def main(argv: list[str] | None = None) -> None:
    configure_process()  # before anything imports faiss
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500, help="map frames (bench_query's map)")
    ap.add_argument("--workdir", type=Path, default=CACHE)
    ap.add_argument("--data", type=Path, default=shared_data_dir())
    ap.add_argument("--queries", type=int, default=100,
                    help="held-out frames sent (spread over the recordings)")
    ap.add_argument("--clients", default="1,2,4,8,16")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--warm-up-round-s", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--queue", type=int, default=32,
                    help="server queue: above the largest client count, so none is refused")
    ap.add_argument("--in-process", action="store_true",
                    help="the workers as threads of the server process (for comparison)")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the reloc query --jobs 2 baseline")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "serve.json")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    levels = [int(x) for x in args.clients.split(",")]
    if 1 not in levels:
        ap.error("--clients must include 1: the ideal throughput is the single client's "
                 "rate times the usable workers")

    from reloc.core.workers import usable_cores
    from reloc.mapfile.mapdb import read_map

    map_path = ensure_map(args.frames, args.workdir, args.data.resolve())
    data = read_map(map_path, load_index=False)
    held = data.heldout
    n = len(held)
    picks = sorted({round(k * (n - 1) / max(args.queries - 1, 1))
                    for k in range(min(args.queries, n))})
    paths = [Path(data.recordings[int(held.recording[i])].sequence_dir) / held.rgb[i]
             for i in picks]
    frames = [p.read_bytes() for p in paths]
    cores = usable_cores()
    # the server's workers run each query on one thread when there are several of them
    worker_threads = 1 if args.workers > 1 else None
    library = in_process(map_path, frames, worker_threads)
    library_default = in_process(map_path, frames, None)
    reference = library["answers"]

    proc, url = start_server(map_path, args.workers, args.queue, args.in_process)
    try:
        mem_loaded = memory_bytes(proc.pid)
        warmup = warm_up(url, frames, reference, args.workers, proc.pid,
                         round_s=args.warm_up_round_s)
        mem_start = memory_bytes(proc.pid)
        rows = []
        for n_clients in levels:
            server_cpu, client_cpu = cpu_s(proc.pid), own_cpu_s()
            row = load_level(url, frames, reference, n_clients, args.seconds)
            server_cpu, client_cpu = cpu_s(proc.pid) - server_cpu, own_cpu_s() - client_cpu
            answers = max(row["answers"], 1)
            row.update(server_cpu_ms_per_query=1e3 * server_cpu / answers,
                       client_cpu_ms_per_query=1e3 * client_cpu / answers,
                       server_cores=server_cpu / row["seconds"],
                       client_cores=client_cpu / row["seconds"],
                       load_average_1min=round(os.getloadavg()[0], 2))
            rows.append(row)
            print(f"{n_clients} clients: {row['throughput_qps']:.1f} q/s", file=sys.stderr)
        mem_end = memory_bytes(proc.pid)
    finally:
        proc.terminate()
        proc.wait(60)
    baseline = None if args.no_baseline else cli_baseline(map_path, paths)
    single = next(r for r in rows if r["clients"] == 1)
    for r in rows:
        parallel = min(r["clients"], args.workers, cores)
        r["speedup_vs_1_client"] = r["throughput_qps"] / single["throughput_qps"]
        r["ideal_parallel"] = parallel
        r["ideal_qps"] = single["throughput_qps"] * parallel
        r["of_ideal"] = r["throughput_qps"] / r["ideal_qps"]
        r["p95_over_p50"] = r["p95_ms"] / r["p50_ms"]
    lib = _p50s(library)
    latency = {"client_p50_ms": single["p50_ms"],
               "server_pipeline_p50_ms": single["server_pipeline_p50_ms"],
               "in_process": lib, "in_process_default": _p50s(library_default),
               # what the client waits for beyond the query in the worker and the
               # decode and encode around it there
               "http_p50_ms": single["p50_ms"] - single["server_pipeline_p50_ms"]
               - lib["decode_p50_ms"] - lib["encode_p50_ms"]}
    growth = {k: mem_end[k] / mem_start[k] - 1 for k in ("pss", "rss")}
    print_table(rows, ["clients", "answers", "throughput_qps", "ideal_qps", "of_ideal",
                       "p50_ms", "p95_ms", "p99_ms", "p95_over_p50", "errors", "wrong",
                       "server_cores", "client_cores", "load_average_1min"])
    print(f"ideal: the single client's {single['throughput_qps']:.1f} q/s x min(clients, "
          f"{args.workers} workers, {cores} usable cores)")
    print(f"one client, p50: {latency['client_p50_ms']:.1f} ms over HTTP = the query in the "
          f"server's worker {latency['server_pipeline_p50_ms']:.1f} + decode "
          f"{lib['decode_p50_ms']:.1f} + encode {lib['encode_p50_ms']:.2f} + HTTP and the "
          f"pipe {latency['http_p50_ms']:.1f} ms; the query in this process: "
          f"{lib['localize_p50_ms']:.1f} ms with {lib['threads']} thread, "
          f"{latency['in_process_default']['localize_p50_ms']:.1f} ms with the default "
          f"{latency['in_process_default']['threads']}")
    print(f"server memory over its {mem_end['processes']} processes: PSS "
          f"{mem_loaded['pss'] / 2**20:.0f} MiB loaded, {warmup['seconds']:.0f} s warm-up, "
          f"{mem_start['pss'] / 2**20:.0f} MiB at start, {mem_end['pss'] / 2**20:.0f} MiB at "
          f"end ({100 * growth['pss']:+.1f} %); RSS summed {mem_start['rss'] / 2**20:.0f} -> "
          f"{mem_end['rss'] / 2**20:.0f} MiB ({100 * growth['rss']:+.1f} %)")
    if baseline is not None:
        print(f"reloc query --jobs 2 over the {baseline['images']} frames: "
              f"{baseline['throughput_qps']:.1f} q/s end to end, "
              f"{baseline['throughput_without_startup_qps']:.1f} q/s without its start-up "
              f"({baseline['one_image_wall_s']:.1f} s)")
    write_json(args.out, {"benchmark": "serve", "map": map_path.name,
                          "map_frames": data.n_frames, "queries": len(frames),
                          "workers": args.workers, "usable_cores": cores,
                          "in_process": args.in_process, "queue": args.queue,
                          "seconds_per_level": args.seconds,
                          "wrong_means": "the answer differs from the library's answer "
                                         "for the frame in this process (timings aside)",
                          "warm_up": warmup, "levels": rows,
                          "latency_1_client": latency,
                          "server_processes": mem_end["processes"],
                          "server_memory_loaded_bytes": mem_loaded,
                          "server_memory_start_bytes": mem_start,
                          "server_memory_end_bytes": mem_end,
                          "server_pss_growth": growth["pss"],
                          "server_rss_growth": growth["rss"],
                          "baseline_reloc_query": baseline})


if __name__ == "__main__":
    main()
