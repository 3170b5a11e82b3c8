"""``reloc serve`` under load: N concurrent clients against one server on a 1000-frame map.

The map is bench_query's (``ensure_map``: 1000 synthetic frames mapped, every 11th held
out). The clients send the map's 100 held-out frames, not fr1 frames: against a
synthetic room those would all be "no match", which measures nothing. Each of N client
threads (``reloc.client.ServiceClient``, one request at a time) cycles through the
frames for ``--seconds``; every answer is checked against the frame's ground truth
(localized within 5 cm, else counted in ``wrong``). Reported per N: throughput
(answers/s), p50/p95/p99 latency as the client sees it, errors (non-200 or no answer),
and the server's resident memory (psutil, else /proc VmRSS) before and after.
Baseline in the same run: the same frames through ``reloc query --jobs 2 --json``
(a process per batch), end to end and without its start-up (the batch of 1 subtracted).

    python -m benchmarks.bench_serve [--clients 1,2,4,8,16] [--seconds 60] [--workers 2]
"""

from __future__ import annotations

import argparse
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
    write_json,
)

WRONG_M = 0.05


def rss_bytes(pid: int) -> int:
    """Resident set size of process ``pid``."""
    try:
        import psutil

        return int(psutil.Process(pid).memory_info().rss)
    except ImportError:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError("no VmRSS") from None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(map_path: Path, workers: int, queue: int) -> tuple[subprocess.Popen, str]:
    from reloc.client import ServiceClient
    from reloc.errors import ServiceError

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "reloc", "serve", "--map", str(map_path),
                             "--port", str(port), "--workers", str(workers), "--queue",
                             str(queue), "--no-access-log", "-q"])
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


def load_level(url: str, frames: list[tuple[bytes, object]], n_clients: int,
               seconds: float) -> dict:
    """``n_clients`` threads sending ``frames`` (bytes, true t_world_cam) for ``seconds``."""
    import numpy as np

    from reloc.client import ServiceClient
    from reloc.errors import ServiceError
    from reloc.geometry import pose_errors

    client = ServiceClient(url)
    latencies_ms: list[float] = []
    counts = {"errors": 0, "wrong": 0, "localized": 0}
    lock = threading.Lock()
    stop_at = time.perf_counter() + seconds

    def run(offset: int) -> None:
        i = offset
        while time.perf_counter() < stop_at:
            data, gt = frames[i % len(frames)]
            i += 1
            t = time.perf_counter()
            try:
                d = client.localize(data)
            except ServiceError:
                with lock:
                    counts["errors"] += 1
                continue
            ms = (time.perf_counter() - t) * 1e3
            ok = d["status"] == "localized" and pose_errors(
                np.array(d["pose"]["t_world_cam"] + d["pose"]["quat_world_cam_xyzw"]),
                gt)[0] <= WRONG_M
            with lock:
                latencies_ms.append(ms)
                counts["localized"] += d["status"] == "localized"
                counts["wrong"] += not ok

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
            "p99_ms": percentile(latencies_ms, 99), **counts}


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
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--workdir", type=Path, default=CACHE)
    ap.add_argument("--clients", default="1,2,4,8,16")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--queue", type=int, default=32,
                    help="server queue: above the largest client count, so none is refused")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR / "serve.json")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    levels = [int(x) for x in args.clients.split(",")]

    from reloc.mapdb import read_map

    map_path = ensure_map(args.frames, args.workdir)
    data = read_map(map_path, load_index=False)
    paths = [Path(data.sequence_dir) / r for r in data.heldout.rgb]
    frames = [(p.read_bytes(), data.heldout.t_world_cam[i]) for i, p in enumerate(paths)]

    proc, url = start_server(map_path, args.workers, args.queue)
    try:
        load_level(url, frames, args.workers, min(5.0, args.seconds))  # warm-up
        rss_start = rss_bytes(proc.pid)
        rows = []
        for n in levels:
            rows.append(load_level(url, frames, n, args.seconds))
            print(f"{n} clients: {rows[-1]['throughput_qps']:.1f} q/s", file=sys.stderr)
        rss_end = rss_bytes(proc.pid)
    finally:
        proc.terminate()
        proc.wait(60)
    baseline = cli_baseline(map_path, paths)
    single = next((r["throughput_qps"] for r in rows if r["clients"] == 1), float("nan"))
    for r in rows:
        r["speedup_vs_1_client"] = r["throughput_qps"] / single
        r["p95_over_p50"] = r["p95_ms"] / r["p50_ms"]
    growth = rss_end / rss_start - 1
    print_table(rows, ["clients", "answers", "throughput_qps", "speedup_vs_1_client", "p50_ms",
                       "p95_ms", "p99_ms", "p95_over_p50", "errors", "wrong"])
    print(f"server RSS {rss_start / 2**20:.0f} MiB at start, {rss_end / 2**20:.0f} MiB at end "
          f"({100 * growth:+.1f} %)")
    print(f"reloc query --jobs 2 over the {baseline['images']} frames: "
          f"{baseline['throughput_qps']:.1f} q/s end to end, "
          f"{baseline['throughput_without_startup_qps']:.1f} q/s without its start-up "
          f"({baseline['one_image_wall_s']:.1f} s)")
    write_json(args.out, {"benchmark": "serve", "map": map_path.name,
                          "map_frames": data.n_frames, "queries": len(frames),
                          "workers": args.workers, "queue": args.queue,
                          "seconds_per_level": args.seconds, "wrong_if_off_m": WRONG_M,
                          "levels": rows, "server_rss_start_bytes": rss_start,
                          "server_rss_end_bytes": rss_end, "server_rss_growth": growth,
                          "baseline_reloc_query": baseline})


if __name__ == "__main__":
    main()
