"""Writing an evaluation report folder (``reloc evaluate -o REPORT_DIR``).

Files
-----
``summary.json``              the numbers (keys in docs/cli.md, "summary.json")
``per_query.csv``             one row per query (``QueryRecord.row``)
``per_query.jsonl``           per query the ``reloc query --json`` object plus an
                              ``evaluation`` block (errors, recall hit, false accept)
``negatives.csv``             one row per negative image (only with negatives)
``estimated.txt``             the localized poses as a TUM trajectory (evo, evaluate_ate.py)
``groundtruth_at_queries.txt`` the ground-truth poses used, interpolated at the query
                              timestamps (TUM trajectory), for an exact comparison
``error_cdf.png``             cumulative translation / rotation error over all queries
``top_view.png``              map frames, query ground truth and estimates, joined by
                              error lines, on the two axes of largest spread
``relative_rotation.png``     homography / essential rotation errors against theta
``latency.png``               histogram of the per-query time and the stage medians
``calibration.png``           cumulative normalised position error against chi-square (3 dof)
``report.md``                 tables and the pictures
``.reloc-report``             marker: this folder is a reloc report (may be replaced)

The folder is written into a hidden sibling ``.<name>.partial-<pid>`` and renamed
into place only when every file is complete, so an error never leaves half a
report; an existing report is replaced only with ``overwrite`` (and a folder that
is not a reloc report never).
"""

from __future__ import annotations

import csv
import json
import math
import os
import secrets
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from reloc._version import __version__
from reloc.core.errors import EvaluationError
from reloc.core.fsutil import swap_into_place
from reloc.core.geometry import CHI2_3DOF_95
from reloc.evaluation.evaluator import EvaluationResult, QueryRecord
from reloc.evaluation.metrics import STAGES, WITHIN_THRESHOLDS, as_float
from reloc.io.tum import write_trajectory

MARKER = ".reloc-report"
PLOTS = ("error_cdf.png", "top_view.png", "relative_rotation.png", "latency.png",
         "calibration.png")


# ----------------------------------------------------------------------- helpers


def json_ready(obj: Any) -> Any:
    """Recursively: numpy scalars/arrays to Python, NaN/inf to None, Paths to str."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def summary_json(result: EvaluationResult) -> str:
    return json.dumps(json_ready(result.summary), indent=2, allow_nan=False) + "\n"


def _cell(key: str, v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(float(v)):
            return ""
        return f"{float(v):.6f}" if "timestamp" in key else f"{float(v):.10g}"
    return str(v)


def write_csv(path: Path, records: list[QueryRecord]) -> None:
    rows = [r.row() for r in records]
    header = QueryRecord.columns()
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in rows:
            w.writerow([_cell(k, row[k]) for k in header])


def write_jsonl(path: Path, records: list[QueryRecord]) -> None:
    """One JSON object per line: the ``reloc query --json`` object of the image
    (``Localization.to_dict``) plus an ``evaluation`` block."""
    with open(path, "w", encoding="utf-8") as fh:
        for r in records:
            d = r.result.to_dict()
            gt = r.gt_t_world_cam
            d["evaluation"] = {
                "index": r.index,
                "gt_t_world_cam": None if not np.isfinite(gt).all() else gt[:3],
                "gt_quat_world_cam_xyzw": None if not np.isfinite(gt).all() else gt[3:],
                "trans_err_m": r.trans_err_m,
                "rot_err_deg": r.rot_err_deg,
                "recall_hit": r.recall_hit,
                "false_accept": r.false_accept,
                "position_nees": r.position_nees,
                "distance_n": r.distance_n,
                "distance_est_m": r.distance_est_m,
                "distance_ref_m": r.distance_ref_m,
                "distance_err_m": r.distance_err_m,
            }
            fh.write(json.dumps(json_ready(d), allow_nan=False) + "\n")


def _trajectories(result: EvaluationResult, folder: Path) -> None:
    s = result.summary
    head = (f"reloc {__version__} evaluate, sequence {s['sequence']['name']}, "
            f"map {s['map']['path']}")
    loc = result.localized
    est = np.array([q.est_t_world_cam for q in loc]).reshape(-1, 7)
    write_trajectory(folder / "estimated.txt", np.array([q.timestamp_s for q in loc], float),
                     est[:, :3], est[:, 3:], header=head + "\nestimated t_world_cam of the "
                     "localized queries")
    gt = np.array([q.gt_t_world_cam for q in result.queries]).reshape(-1, 7)
    write_trajectory(folder / "groundtruth_at_queries.txt",
                     np.array([q.timestamp_s for q in result.queries], float), gt[:, :3],
                     gt[:, 3:], header=head + "\nground truth interpolated at every query "
                     "timestamp (the poses the errors are measured against)")


# -------------------------------------------------------------------------- plots


def _figure(w: float, h: float):
    """A matplotlib Figure on the Agg canvas (no pyplot, no display needed)."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")  # never switch the backend of a session that uses pyplot
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _cdf(ax, values: np.ndarray, n_total: int, thresholds: list[float], unit: str,
         title: str) -> None:
    v = np.sort(values[np.isfinite(values)])
    if n_total and len(v):
        floor = max(float(v[v > 0].min()) if (v > 0).any() else 1e-3, 1e-4) / 2
        x = np.maximum(v, floor)
        y = np.arange(1, len(v) + 1) / n_total
        right = max(float(x[-1]), max(thresholds)) * 1.5  # flat at the localized fraction
        ax.step(np.concatenate([[floor], x, [right]]), np.concatenate([[0], y, [y[-1]]]),
                where="post", color="tab:blue")
        ax.set_xscale("log")
    else:
        ax.text(0.5, 0.5, "no localized query", ha="center", va="center",
                transform=ax.transAxes)
    for t in thresholds:
        ax.axvline(t, color="0.6", lw=0.8, ls="--")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel(f"{title} ({unit}, log scale)")
    ax.set_ylabel("fraction of all queries")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(f"{title}: cumulative distribution")


def plot_error_cdf(result: EvaluationResult, path: Path) -> None:
    fig = _figure(10, 4)
    a1, a2 = fig.subplots(1, 2)
    trans = as_float([q.trans_err_m for q in result.queries]) * 100.0
    rot = as_float([q.rot_err_deg for q in result.queries])
    loc = np.array([q.localized for q in result.queries], bool)
    n = len(result.queries)
    _cdf(a1, np.where(loc, trans, np.nan), n, [m * 100 for _, m, _ in WITHIN_THRESHOLDS], "cm",
         "translation error")
    _cdf(a2, np.where(loc, rot, np.nan), n, [d for _, _, d in WITHIN_THRESHOLDS], "deg",
         "rotation error")
    fig.savefig(path)


def plot_top_view(result: EvaluationResult, path: Path) -> None:
    fig = _figure(7, 6)
    ax = fig.subplots()
    mp = result.map_positions_xyz
    gt = np.array([q.gt_t_world_cam[:3] for q in result.queries]).reshape(-1, 3)
    loc = [q for q in result.queries if q.localized]
    est = np.array([q.est_t_world_cam[:3] for q in loc]).reshape(-1, 3)
    gt_loc = np.array([q.gt_t_world_cam[:3] for q in loc]).reshape(-1, 3)
    allp = np.vstack([mp, gt, est])
    allp = allp[np.isfinite(allp).all(axis=1)]
    spread = np.ptp(allp, axis=0) if len(allp) else np.ones(3)
    a, b = sorted(np.argsort(-spread)[:2])
    names = "xyz"
    ax.plot(mp[:, a], mp[:, b], "-", color="0.75", lw=0.8, zorder=1)
    ax.plot(mp[:, a], mp[:, b], ".", color="0.55", ms=3, label=f"map frames ({len(mp)})",
            zorder=2)
    ax.plot(gt[:, a], gt[:, b], "o", mfc="none", mec="tab:green", ms=6,
            label=f"queries, ground truth ({len(gt)})", zorder=3)
    if len(est):
        segs = np.stack([gt_loc[:, [a, b]], est[:, [a, b]]], axis=1)
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors="k", linewidths=0.8, zorder=4,
                                         label="error"))
        ax.plot(est[:, a], est[:, b], "x", color="tab:red", ms=5,
                label=f"estimates ({len(est)})", zorder=5)
    fa = [q for q in loc if q.false_accept]
    if fa:
        e = np.array([q.est_t_world_cam[:3] for q in fa])
        ax.plot(e[:, a], e[:, b], "s", mfc="none", mec="m", ms=9, label="false accepts")
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"top view ({names[a]}-{names[b]}, the axes of largest spread)")
    fig.savefig(path)


def plot_relative_rotation(result: EvaluationResult, path: Path) -> None:
    fig = _figure(7, 4.5)
    ax = fig.subplots()
    loc = result.localized
    theta = as_float([q.gt_value("theta_deg") for q in loc])
    for key, label, marker in (("homography_rot_err_deg", "homography", "o"),
                               ("essential_rot_err_deg", "essential matrix", "^")):
        err = as_float([q.gt_value(key) for q in loc])
        ok = np.isfinite(theta) & np.isfinite(err)
        ax.plot(theta[ok], err[ok], marker, mfc="none", ms=5, label=f"{label} ({ok.sum()})")
    ax.plot(theta, as_float([q.rot_err_deg for q in loc]), ".", color="k", ms=4,
            label="PnP pose (absolute rotation error)")
    ax.set_xlabel("theta: ground-truth angle between query and best view (deg)")
    ax.set_ylabel("rotation error (deg)")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("relative rotation to the best view vs ground truth")
    fig.savefig(path)


def plot_latency(result: EvaluationResult, path: Path) -> None:
    fig = _figure(10, 4)
    a1, a2 = fig.subplots(1, 2)
    total = as_float([q.result.timings_ms.get("total") for q in result.queries])
    total = total[np.isfinite(total)]
    if len(total):
        a1.hist(total, bins=min(30, max(5, len(total) // 2)), color="tab:blue", alpha=0.8)
        for p, ls in ((50, "-"), (95, "--")):
            v = float(np.percentile(total, p))
            a1.axvline(v, color="k", ls=ls, lw=1, label=f"p{p} {v:.1f} ms")
        a1.legend(fontsize=8)
    a1.set_xlabel("time per query (ms)")
    a1.set_ylabel("queries")
    a1.set_title("latency")
    med = [float(np.median(as_float([q.result.timings_ms.get(s, 0.0)
                                     for q in result.queries]))) for s in STAGES]
    a2.barh(list(STAGES)[::-1], med[::-1], color="tab:orange")
    a2.set_xlabel("median time (ms)")
    a2.set_title("stages")
    fig.savefig(path)


def _groundtruth_allowance(cal: dict[str, Any]) -> str:
    """How the calibration allowed for the ground truth's own error, in one sentence."""
    by = cal.get("groundtruth_error")
    if by:
        steps = ", ".join(f"{_f(s, '.1f', 1000.0)} mm at {_f(d, '.0f', 100.0)} cm"
                          for d, s in zip(by["baseline_m"], by["std_m"], strict=True))
        return ("Measured against this folder's ground truth, its relative error between a "
                "query and its nearest mapped view taken as measured by baseline "
                f"({by['source']}): {steps} per axis.")
    return ("Measured against this folder's ground truth, its own error taken as "
            f"{_f(cal['groundtruth_std_m'], '.1f', 1000.0, ' mm')} per axis.")


def plot_calibration(result: EvaluationResult, path: Path) -> None:
    """Cumulative fraction of the localized queries' normalised position errors
    (``QueryRecord.position_nees``) beside chi-square with 3 degrees of freedom, the
    distribution of a calibrated covariance."""
    fig = _figure(6, 4)
    ax = fig.subplots()
    v = np.sort(as_float([q.position_nees for q in result.queries]))
    v = v[np.isfinite(v)]
    x = np.linspace(0.0, max(20.0, float(v.max()) if len(v) else 20.0), 400)
    # chi-square CDF with 3 dof: erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2)
    cdf = (np.array([math.erf(math.sqrt(a / 2)) for a in x])
           - np.sqrt(2 * x / np.pi) * np.exp(-x / 2))
    ax.plot(x, cdf, color="k", lw=1, label="chi-square, 3 dof (calibrated)")
    if len(v):
        ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", color="tab:blue",
                label=f"queries ({len(v)})")
    ax.axvline(CHI2_3DOF_95, color="tab:red", ls="--", lw=1, label="95 % ellipsoid")
    ax.set_xlim(0, 20)
    ax.set_xlabel("normalised squared position error")
    ax.set_ylabel("fraction of localized queries")
    ax.set_title("covariance calibration")
    ax.legend(fontsize=8)
    fig.savefig(path)


# ------------------------------------------------------------------------- report.md


def _f(v: Any, fmt: str = ".2f", scale: float = 1.0, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v * scale:{fmt}}{unit}"


def _pct(v: Any) -> str:
    return _f(v, ".1f", 100.0, " %")


def _stats_row(label: str, st: dict[str, Any], scale: float = 1.0, fmt: str = ".2f") -> str:
    cells = [_f(st.get(k), fmt, scale) for k in ("median", "mean", "rmse", "p90", "max")]
    return f"| {label} | {st.get('n', 0)} | " + " | ".join(cells) + " |"


def report_markdown(result: EvaluationResult, plots: bool = True) -> str:
    s = result.summary
    m = s["map"]
    q = s["queries"]
    n = s["n_queries"]
    src = {"heldout": "the map's held-out frames",
           "unmapped": "the frames of the map's folder with ground truth that it did not map "
                       f"(held out, or {q.get('n_unposed_in_map', 0)} without a pose in its "
                       "build)"}.get(
        q["source"], "the frames of the folder with ground truth that are not in the map")
    g = s.get("groundtruth") or {}
    gt_text = (f"Scored against the ground truth `{g.get('path')}` ({g.get('format')} format; "
               + ("given as `--groundtruth`" if g.get("source") == "file"
                  else "the folder's own") + f", {g.get('n_frames_posed')} frames posed).")
    sub = []
    if q["every"] > 1:
        sub.append(f"every {q['every']}-th")
    if q["limit"]:
        sub.append(f"at most {q['limit']}")
    lines = [
        f"# reloc evaluation: {s['sequence']['name']}",
        "",
        f"reloc {s['reloc_version']}, {s['created_utc']}. Sequence `{s['sequence']['dir']}`; "
        f"map `{m['path']}` ({m['n_frames']} mapped frames of {m['sequence_name']}, "
        f"{m['n_heldout']} held out, index {m['index_kind'] or 'none'}). "
        f"Queries: {src} ({n} of {q['n_available']}"
        + (f", {', '.join(sub)}" if sub else "") + "), localized without their depth image. "
        + gt_text,
        "",
        "## Results",
        "",
        "| | |",
        "|---|---|",
        f"| queries | {n} |",
        f"| localized | {s['n_localized']} ({_pct(s['localized_rate'])}) |",
        f"| no match | {s['n_no_match']} |",
        f"| false accepts | {s['n_false_accepts']} (pose off by > "
        f"{s['thresholds']['false_accept']['m']} m or > {s['thresholds']['false_accept']['deg']}"
        " deg, plus accepted negatives) |",
        f"| accepted worse than {s['thresholds']['worse']['m'] * 100:g} cm / "
        f"{s['thresholds']['worse']['deg']:g} deg | {s['n_accepted_worse_5cm_5deg']} |",
        f"| recall@1 | {_pct(s['recall_at_1'])} (the best view sees >= "
        f"{s['thresholds']['recall_at_1']['min_overlap']:.0%} of the query's depth points) |",
        f"| ceiling | {s['overlap']['n_with_overlapping_view']} of {n} queries have a mapped "
        f"view that sees >= {s['thresholds']['recall_at_1']['min_overlap']:.0%} of their depth "
        f"points ({s['overlap']['n_with_depth']} with depth) |",
        f"| latency | median {_f(s['latency_ms']['median'], '.1f')} ms, "
        f"p95 {_f(s['latency_ms']['p95'], '.1f')} ms |",
    ]
    neg = s.get("negatives")
    if neg:
        lines.append(f"| negatives | {neg['n_accepted']} of {neg['n']} accepted "
                     f"({_pct(neg['rate'])}), from `{s['negatives_dir']}` |")
    lines += [
        "",
        "## Pose error of the localized queries",
        "",
        "| | n | median | mean | RMSE | p90 | max |",
        "|---|---|---|---|---|---|---|",
        _stats_row("translation (cm)", s["trans_err_m"], 100.0),
        _stats_row("rotation (deg)", s["rot_err_deg"]),
        "",
        "Fraction of all queries localized within both thresholds:",
        "",
        "| " + " | ".join(name.replace("_", ", ") for name in s["within"]) + " |",
        "|" + "---|" * len(s["within"]),
        "| " + " | ".join(_pct(v) for v in s["within"].values()) + " |",
        "",
    ]
    if plots:
        lines += ["![error CDF](error_cdf.png)", "", "![top view](top_view.png)", ""]
    cal = s.get("calibration") or {}
    if cal.get("n"):
        lines += [
            "## Covariance calibration",
            "",
            f"{_pct(cal['inside_95'])} of {cal['n']} localized queries have their position "
            "error inside the 95 % ellipsoid of their covariance (93-97 % when calibrated); "
            f"median normalised error {_f(cal['nees_median'])} (2.37 when calibrated). "
            + _groundtruth_allowance(cal),
            "",
        ]
        if plots:
            lines += ["![calibration](calibration.png)", ""]
    lines += [
        "## Relative rotation to the best view and distance to the scene",
        "",
        "theta: ground-truth angle between the query and its best view. Homography and "
        "essential: error of their relative rotation against the ground-truth relative "
        "rotation. Distance error: the median depth of the inlier map points seen from the "
        "estimated pose against the median of the query's own depth image, both over the "
        "inlier keypoints with a valid depth reading (absolute difference).",
        "",
        "| | n | median | mean | RMSE | p90 | max |",
        "|---|---|---|---|---|---|---|",
        _stats_row("theta (deg)", s["theta_deg"]),
        _stats_row("homography rotation error (deg)", s["homography_rot_err_deg"]),
        _stats_row("essential rotation error (deg)", s["essential_rot_err_deg"]),
        _stats_row("distance error (cm)", s["distance_err_m"], 100.0),
        "",
    ]
    if plots:
        lines += ["![relative rotation](relative_rotation.png)", ""]
    lines += [
        "## Time per query (ms)",
        "",
        "| stage | median | p95 |",
        "|---|---|---|",
    ]
    for stage, st in s["stage_ms"].items():
        lines.append(f"| {stage} | {_f(st['median'], '.1f')} | {_f(st['p95'], '.1f')} |")
    lines.append(f"| **total** | {_f(s['latency_ms']['median'], '.1f')} | "
                 f"{_f(s['latency_ms']['p95'], '.1f')} |")
    lines.append("")
    if plots:
        lines += ["![latency](latency.png)", ""]
    lines += ["## Settings", "", "| option | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in s["config"].items()]
    lines += [
        "",
        "## Files",
        "",
        "* `summary.json`: every number above",
        "* `per_query.csv`: one row per query",
        "* `per_query.jsonl`: per query the `reloc query --json` object and its errors",
    ]
    if result.negatives is not None:
        lines.append("* `negatives.csv`: one row per negative image")
    lines += [
        "* `estimated.txt`: the localized poses (TUM trajectory format)",
        "* `groundtruth_at_queries.txt`: the ground truth at the query timestamps",
        "",
        "Cross-check: `evo_ape tum groundtruth_at_queries.txt estimated.txt` gives the "
        "translation RMSE above (no alignment, exact timestamps).",
        "",
    ]
    return "\n".join(lines)


# -------------------------------------------------------------------------- writing


def check_report_dir(out_dir: str | Path, overwrite: bool) -> Path:
    """Fail early if a report may not be written to ``out_dir``."""
    return check_output_dir(out_dir, overwrite, marker=MARKER, kind="a reloc report",
                            noun="report folder")


def check_output_dir(out_dir: str | Path, overwrite: bool, *, marker: str, kind: str,
                     noun: str = "output folder") -> Path:
    """Fail early (``EvaluationError``) if an output folder may not be written: it is not a
    folder, holds files but no ``marker`` (not ``kind``: never replaced), is there without
    ``overwrite``, or its parent is missing or not writable."""
    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise EvaluationError("exists and is not a folder", where=out_dir)
        if any(out_dir.iterdir()):
            if not (out_dir / marker).is_file():
                raise EvaluationError(
                    f"folder exists and is not {kind}; refusing to replace it",
                    where=out_dir, hint="choose a new or empty folder with -o")
            if not overwrite:
                raise EvaluationError(f"{noun} already exists", where=out_dir,
                                      hint="pass --overwrite to replace it")
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    if not parent.is_dir():
        raise EvaluationError("output folder's parent does not exist", where=parent)
    if not os.access(parent, os.W_OK):
        raise EvaluationError("output folder's parent is not writable", where=parent)
    return out_dir


def write_report(result: EvaluationResult, out_dir: str | Path, *, overwrite: bool = False,
                 plots: bool = True) -> Path:
    """Write the report folder atomically (see the module docstring); returns it."""
    out_dir = check_report_dir(out_dir, overwrite)
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    tmp = parent / f".{out_dir.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        tmp.mkdir()  # (not mkdtemp: the report gets the umask's permissions, not 0700)
    except OSError as exc:
        raise EvaluationError(f"cannot create folder: {exc.strerror or exc}",
                              where=tmp) from exc
    try:
        (tmp / MARKER).write_text(f"reloc {__version__} evaluation report\n", encoding="utf-8")
        write_csv(tmp / "per_query.csv", result.queries)
        write_jsonl(tmp / "per_query.jsonl", result.queries)
        if result.negatives is not None:
            write_csv(tmp / "negatives.csv", result.negatives)
        _trajectories(result, tmp)
        if plots:
            plot_error_cdf(result, tmp / "error_cdf.png")
            plot_top_view(result, tmp / "top_view.png")
            plot_relative_rotation(result, tmp / "relative_rotation.png")
            plot_latency(result, tmp / "latency.png")
            plot_calibration(result, tmp / "calibration.png")
        (tmp / "report.md").write_text(report_markdown(result, plots), encoding="utf-8")
        (tmp / "summary.json").write_text(summary_json(result), encoding="utf-8")
        swap_into_place(tmp, out_dir)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise EvaluationError(f"cannot write report: {exc.strerror or exc}",
                                  where=out_dir) from exc
        raise
    return out_dir
