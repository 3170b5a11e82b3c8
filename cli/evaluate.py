"""``reloc evaluate``: a map on frames with ground truth."""

from __future__ import annotations

import contextlib
from pathlib import Path

import click

from reloc.cli.commands import (
    _quiet,
    config_from_options,
    matching_options,
    query_camera_option,
    query_scheduler_option,
    verbosity_options,
)
from reloc.cli.main import FiniteFloatRange, cli, progress_bar
from reloc.localization.settings import QUERY_SETTINGS


def _config_kwargs(kwargs: dict) -> dict:
    return {k: kwargs.pop(k) for k in ("retrieval", *QUERY_SETTINGS)}


def _num(v, fmt: str, scale: float = 1.0, unit: str = "") -> str:
    return "-" if v is None else f"{v * scale:{fmt}}{unit}"


def format_table(summary: dict, report_dir: Path | None = None) -> str:
    """The terminal summary of an evaluation."""
    s = summary
    n = s["n_queries"]
    src = {"heldout": "held-out frames of the map",
           "unmapped": "frames of the map's folder it did not map"}.get(
        s["queries"]["source"], "frames of the folder not in the map")
    g = s.get("groundtruth") or {}
    te, re_ = s["trans_err_m"], s["rot_err_deg"]
    rows = [
        ("queries", f"{n} ({src})"),
        ("ground truth", f"{g.get('path')} ({g.get('format')}; "
                         + ("--groundtruth" if g.get("source") == "file" else "the folder's own")
                         + ")"),
        ("localized", f"{s['n_localized']} ({_num(s['localized_rate'], '.1f', 100, ' %')})"),
        ("no match", str(s["n_no_match"])),
        ("false accepts", str(s["n_false_accepts"])),
        ("recall@1", _num(s["recall_at_1"], ".1f", 100, " %")),
        ("translation", f"median {_num(te['median'], '.2f', 100, ' cm')}, "
                        f"p90 {_num(te['p90'], '.2f', 100, ' cm')}, "
                        f"max {_num(te['max'], '.2f', 100, ' cm')}"),
        ("rotation", f"median {_num(re_['median'], '.2f', unit=' deg')}, "
                     f"p90 {_num(re_['p90'], '.2f', unit=' deg')}, "
                     f"max {_num(re_['max'], '.2f', unit=' deg')}"),
        ("within", "  ".join(f"{k.replace('_', '/')} {_num(v, '.1f', 100, ' %')}"
                             for k, v in s["within"].items())),
        ("latency", f"median {_num(s['latency_ms']['median'], '.1f', unit=' ms')}, "
                    f"p95 {_num(s['latency_ms']['p95'], '.1f', unit=' ms')}"),
    ]
    neg = s.get("negatives")
    if neg:
        rows.append(("negatives", f"{neg['n_accepted']} of {neg['n']} accepted "
                                  f"({_num(neg['rate'], '.1f', 100, ' %')})"))
    if report_dir is not None:
        rows.append(("report", str(Path(report_dir) / "report.md")))
    width = max(len(k) for k, _ in rows) + 2
    return "\n".join(f"{k:<{width}}{v}" for k, v in rows)


# -------------------------------------------------------------------------- evaluate


@cli.command("evaluate")
@click.argument("sequence_dir", type=click.Path(path_type=Path))
@click.option("--map", "map_path", type=click.Path(path_type=Path), required=True,
              help="Map file built by reloc build-map, or a map set (a folder of maps or "
              "a NAME.mapset.json manifest).")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Report folder [default: ./reloc-report-<sequence name>].")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Query every N-th frame only (negatives too).")
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Query at most N frames (and N negatives).")
@click.option("--negatives", "negatives_dir", type=click.Path(path_type=Path), default=None,
              help="Folder of images of other scenes (or a TUM sequence): each one "
                   "localized is a false accept.")
@click.option("--groundtruth", "groundtruth_file", type=click.Path(path_type=Path),
              default=None, metavar="FILE",
              help="Score against this pose file instead of the folder's own ground truth: a "
              "TUM trajectory or a names list (name qw qx qy qz tx ty tz [f], world to camera, "
              "e.g. the 7-Scenes SfM pseudo ground truth), frames matched by name stem.")
@click.option("--groundtruth-std-m", type=FiniteFloatRange(min=0.0), default=None,
              metavar="M", help="The ground truth's own position error (m, each axis) that "
              "the covariance calibration allows for [default: the map pose error the covariance "
              "assumes].")
@click.option("--groundtruth-error-from", "groundtruth_other", type=click.Path(path_type=Path),
              default=None, metavar="FILE",
              help="A second ground truth of the same frames (either pose file format): the two "
              "measure the ground truth's relative error by baseline, and the calibration allows "
              "for it at each query's distance to its nearest mapped view (instead of "
              "--groundtruth-std-m).")
@query_camera_option
@click.option("--max-dt", type=FiniteFloatRange(min=0.0, min_open=True, max=1.0),
              default=None, help="Association tolerance in seconds [default: the map's].")
@matching_options
@click.option("--json", "as_json", is_flag=True,
              help="Print summary.json to stdout instead of the table.")
@click.option("--no-plots", is_flag=True, help="Skip the pictures (faster).")
@click.option("--overwrite", is_flag=True, help="Replace an existing report folder.")
@click.option("--jobs", type=click.IntRange(min=1, max=64), default=1, show_default=True,
              help="Parallel queries (threads); the results are the same.")
@query_scheduler_option
@verbosity_options
def evaluate_cmd(sequence_dir, map_path, output, every, limit, negatives_dir, groundtruth_file,
                 groundtruth_std_m, groundtruth_other, camera, max_dt, as_json, no_plots,
                 overwrite, jobs, scheduler, **kwargs):
    """Localize the frames of SEQUENCE_DIR that are not in the map (the map's held-out
    frames when it was built from SEQUENCE_DIR) and write a report of the errors."""
    from reloc.core.camera import resolve_camera
    from reloc.distributed.cluster import connect, resolve_scheduler
    from reloc.evaluation.evaluator import evaluate, groundtruth_error_between
    from reloc.evaluation.report import check_report_dir, summary_json, write_report

    if groundtruth_other is not None and groundtruth_std_m is not None:
        raise click.UsageError("--groundtruth-error-from and --groundtruth-std-m exclude "
                               "each other")
    config = config_from_options(**_config_kwargs(kwargs))
    output = output or Path(f"reloc-report-{Path(sequence_dir).resolve().name}")
    check_report_dir(output, overwrite)  # fail before the long part
    if groundtruth_other is not None:
        from reloc.io.tum import DEFAULT_MAX_DT_S

        groundtruth_std_m = groundtruth_error_between(
            sequence_dir, groundtruth_other, groundtruth=groundtruth_file,
            max_dt_s=DEFAULT_MAX_DT_S if max_dt is None else max_dt)
    cam = resolve_camera(camera) if camera else None
    scheduler = resolve_scheduler(scheduler)
    with contextlib.ExitStack() as stack:
        client = None if scheduler is None else stack.enter_context(connect(scheduler))
        wrap = stack.enter_context(progress_bar(not _quiet(), desc="evaluate"))
        result = evaluate(sequence_dir, map_path, config=config, every=every, limit=limit,
                          negatives_dir=negatives_dir, progress=wrap, max_dt_s=max_dt,
                          camera=cam, jobs=jobs, client=client,
                          groundtruth=groundtruth_file, groundtruth_std_m=groundtruth_std_m)
    write_report(result, output, overwrite=overwrite, plots=not no_plots)
    if as_json:
        click.echo(summary_json(result), nl=False)
    elif not _quiet():
        click.echo(format_table(result.summary, output))
