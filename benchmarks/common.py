"""Shared helpers of the benchmarks: timing, machine facts, provenance, tables, JSON results.

Every results JSON (``write_json``) records the machine, the time and the run's
provenance: the git commit of the code (and whether the tree was dirty), the exact
command, and the load average when the run started and when it wrote its results.
The start snapshot (time, load average) is taken when this module is imported (a
benchmark imports it first thing); a driver calls ``run_started()`` when it starts,
which takes it again and also records the git state then, so that a commit made
during a long run is not mistaken for the code that ran (without it, the git state
is read when the results are written).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"
REPO_DIR = Path(__file__).resolve().parents[1]


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


_START = {"started_utc": _utc_now(), "load_average": _load_average()}


def run_started() -> dict[str, Any]:
    """Take the start snapshot (time, load average 1/5/15 min, git state) now; returns it."""
    _START.update(started_utc=_utc_now(), load_average=_load_average(), git=git_state())
    return dict(_START)


def git_state(repo: Path = REPO_DIR) -> dict[str, Any]:
    """The commit checked out in ``repo``, whether tracked or new files differ from
    it (``dirty``) and the first of those paths; ``commit`` is None outside git."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(repo), *args], check=True, text=True,
                              capture_output=True, timeout=30).stdout

    try:
        commit = git("rev-parse", "HEAD").strip()
        changed = [line[3:] for line in git("status", "--porcelain").splitlines()]
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None, "dirty_paths": []}
    return {"commit": commit, "dirty": bool(changed), "dirty_paths": changed[:20]}


def command_line() -> str:
    """The command that started this process, as it can be run again (``-m`` kept)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        argv = ["-m", spec.name.removesuffix(".__main__"), *sys.argv[1:]]
    else:
        argv = list(sys.argv)
    return shlex.join([sys.executable, *argv])


def provenance() -> dict[str, Any]:
    """Commit, command, working directory and load average at start and now."""
    git = _START.get("git") or {**git_state(), "read_at": "end"}
    return {"git": git, "command": command_line(), "cwd": os.getcwd(),
            "started_utc": _START["started_utc"],
            "load_average_start": _START["load_average"],
            "load_average_end": _load_average()}


def configure_process() -> None:
    """The first call of every benchmark's ``main``: the process settings the ``reloc``
    CLI uses (``OMP_WAIT_POLICY=PASSIVE`` before faiss loads; see ``reloc.core.process``),
    so that a benchmark measures what the CLI runs; and the start snapshot of the
    provenance (``run_started``: the commit that runs, not the one at the end)."""
    from reloc.core.process import configure_process as configure

    run_started()
    warning = configure()
    if warning:
        print(f"warning: {warning}", file=sys.stderr)


def machine_info() -> dict[str, Any]:
    import cv2
    import numpy as np

    info: dict[str, Any] = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }
    try:
        import faiss

        info["faiss"] = faiss.__version__
    except ImportError:
        pass
    from reloc import __version__

    info["reloc"] = __version__
    return info


def measure(fn: Callable[[], Any], warmup: int = 1, repeats: int = 5) -> list[float]:
    """Seconds per call over ``repeats`` calls after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def print_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """Print (and return) a Markdown table."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |")
    text = "\n".join(lines)
    print(text)
    return text


def write_json(path: Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` with the machine, the time and the ``provenance()`` on top."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine_info(), "time_utc": _utc_now(),
               "provenance": provenance(), **payload}
    path.write_text(json.dumps(payload, indent=2, default=str))
    return path


def shared_data_dir() -> Path:
    return Path(os.environ.get("RELOC_SHARED_DATA",
                               Path(__file__).resolve().parents[1].parent / "shared" / "data"))
