"""``reloc demo``: the whole job on a synthetic sequence, no download.

``run_demo`` synthesizes a sequence (``reloc.synth``) into ``out_dir/synthetic_room``,
builds ``out_dir/map.h5`` with every ``holdout_every``-th frame held out
(``reloc.build``), evaluates those frames (``reloc.evaluation``) and writes the report
to ``out_dir/report`` (``reloc.evaluation.report``).

``out_dir`` belongs to the demo: it is marked by a ``.reloc-demo`` file, and a folder
so marked is replaced by the next run; any other non-empty folder is refused.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from reloc.core.errors import EvaluationError
from reloc.evaluation.evaluator import EvaluationResult, evaluate
from reloc.localization.localize import LocalizeConfig

__all__ = ["DEMO_MARKER", "DemoResult", "run_demo"]

DEMO_MARKER = ".reloc-demo"


@dataclass
class DemoResult:
    """What ``run_demo`` wrote and measured."""

    out_dir: Path
    sequence_dir: Path
    map_path: Path
    report_dir: Path
    holdout_every: int
    result: EvaluationResult
    seconds: float


def _ordinal(n: int) -> str:
    """1st, 2nd, 3rd, 4th, ..., 11th, 12th, 13th, 21st."""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _prepare_demo_dir(out_dir: Path) -> None:
    """Create ``out_dir``, replacing an earlier demo's output; refuse anything else."""
    if out_dir.exists() or out_dir.is_symlink():
        if not out_dir.is_dir() or out_dir.is_symlink():
            raise EvaluationError("exists and is not a folder", where=out_dir)
        if any(out_dir.iterdir()):
            if not (out_dir / DEMO_MARKER).is_file():
                raise EvaluationError(
                    "folder exists and was not written by reloc demo; refusing to replace it",
                    where=out_dir, hint="pass --out with a new folder")
            shutil.rmtree(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / DEMO_MARKER).write_text(
            "written by reloc demo; the whole folder is replaced by the next demo run\n",
            encoding="utf-8")
    except OSError as exc:
        raise EvaluationError(f"cannot create folder: {exc.strerror or exc}",
                              where=out_dir) from exc


def run_demo(
    out_dir: str | Path = "reloc-demo",
    *,
    seed: int = 0,
    n_frames: int = 100,
    holdout_every: int = 5,
    config: LocalizeConfig | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
    plots: bool = True,
    notify: Callable[[str], None] | None = None,
) -> DemoResult:
    """The whole job on a synthetic sequence: synthesize ``n_frames`` (seed ``seed``)
    into ``out_dir/synthetic_room``, build ``out_dir/map.h5`` with every
    ``holdout_every``-th frame held out, evaluate those frames and write the report to
    ``out_dir/report``. ``out_dir`` belongs to the demo: a previous demo's folder
    (marked by ``.reloc-demo``) is replaced, any other non-empty folder is refused.
    notify: called with a line of text before each step (e.g. to print it)."""
    from reloc.build.builder import build_map, default_jobs
    from reloc.evaluation.report import write_report
    from reloc.io.images import read_gray
    from reloc.localization.localize import QueryInput, load_localizer
    from reloc.synth import synthesize_sequence

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    config = config or LocalizeConfig()
    if n_frames < 2 * holdout_every:
        raise EvaluationError(f"the demo needs at least {2 * holdout_every} frames",
                              where="--frames")
    say = notify or (lambda text: None)
    _prepare_demo_dir(out_dir)
    seq_dir = out_dir / "synthetic_room"
    map_path = out_dir / "map.h5"
    report_dir = out_dir / "report"
    say(f"synthesizing {n_frames} frames (seed {seed}) into {seq_dir}")
    synthesize_sequence(seq_dir, n_frames=n_frames, seed=seed)
    index_kind = "none"
    if config.retrieval == "index":
        from reloc.retrieval.index import DEFAULT_INDEX

        index_kind = DEFAULT_INDEX
    say(f"building {map_path}, every {_ordinal(holdout_every)} frame held out")
    build_map(seq_dir, map_path, holdout_every=holdout_every, holdout_offset=0,
              jobs=min(default_jobs(), 4), index=index_kind)
    say("localizing the held-out frames")
    localizer = load_localizer(map_path, config)
    # one untimed query first: on a fresh install numba compiles its kernels in it
    localizer.localize(QueryInput(read_gray(seq_dir / localizer.data.heldout.rgb[0])))
    result = evaluate(seq_dir, localizer, progress=progress)
    say(f"writing {report_dir}")
    write_report(result, report_dir, plots=plots)
    return DemoResult(out_dir=out_dir, sequence_dir=seq_dir, map_path=map_path,
                      report_dir=report_dir, holdout_every=holdout_every, result=result,
                      seconds=time.perf_counter() - t0)
