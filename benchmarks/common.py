"""Shared helpers of the benchmarks: timing, machine facts, tables, JSON results."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def configure_process() -> None:
    """The first call of every benchmark's ``main``: the process settings the ``reloc``
    CLI uses (``OMP_WAIT_POLICY=PASSIVE`` before faiss loads; see ``reloc.process``),
    so that a benchmark measures what the CLI runs."""
    from reloc.process import configure_process as configure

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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine_info(), "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                    time.gmtime()), **payload}
    path.write_text(json.dumps(payload, indent=2, default=str))
    return path


def shared_data_dir() -> Path:
    return Path(os.environ.get("RELOC_SHARED_DATA",
                               Path(__file__).resolve().parents[1].parent / "shared" / "data"))
