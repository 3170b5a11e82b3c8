"""The reloc subcommands. Each parses options, calls one library function and prints."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click

from reloc.cli.main import FiniteFloatRange, cli, configure_logging, human_bytes, progress_bar
from reloc.core.camera import PRESETS
from reloc.io.layout_kinds import LAYOUTS
from reloc.localization.settings import QUERY_SETTINGS
from reloc.retrieval.index_kinds import DEFAULT_INDEX, INDEX_KINDS, canonical_index_kind


def verbosity_options(func):
    """-v/-q on a subcommand too (``reloc build-map ... -v``)."""

    @click.option("-v", "--verbose", "sub_verbose", count=True, help="More log output.")
    @click.option("-q", "--quiet", "sub_quiet", count=True, help="Less output, no progress bar.")
    @click.pass_context
    @functools.wraps(func)
    def wrapper(ctx: click.Context, *args, sub_verbose: int = 0, sub_quiet: int = 0, **kwargs):
        if sub_verbose or sub_quiet:
            configure_logging(sub_verbose, sub_quiet)
            ctx.obj["quiet"] = ctx.obj.get("quiet", False) or sub_quiet > 0
        return ctx.invoke(func, *args, **kwargs)

    return wrapper


def _quiet() -> bool:
    ctx = click.get_current_context()
    return bool(ctx.obj and ctx.obj.get("quiet"))


CAMERA_HELP = ("Camera model: " + "|".join(PRESETS) + " or an OpenCV/ORB-SLAM YAML file "
               "(default: SEQUENCE_DIR/camera.yaml, else the layout's camera -- 7scenes, "
               "ScanNet's intrinsic/ files -- else the preset named by the folder).")


query_camera_option = click.option(
    "--camera", default=None, metavar="PRESET|FILE.yaml",
    help="Camera of the query images when it differs from the map's: a preset ("
         + "|".join(PRESETS) + ") or an OpenCV/ORB-SLAM YAML file.")


def _setting_type(setting):
    """The click type of a ``reloc.localization.settings.Setting`` (its range included)."""
    if setting.kind is int:
        return click.IntRange(min=setting.low, max=setting.high)
    return FiniteFloatRange(min=setting.low, min_open=setting.low_open, max=setting.high)


def setting_options():
    """click options for ``QUERY_SETTINGS`` (``--top-k``, ...), in their order."""
    out = []
    for name, s in QUERY_SETTINGS.items():
        flag = "--" + name.replace("_", "-")
        if s.kind is bool:
            out.append(click.option(flag, is_flag=True, default=s.default, help=s.help))
        else:
            out.append(click.option(flag, type=_setting_type(s), default=s.default,
                                    show_default=True, help=s.help))
    return out


# query and evaluate: the map's shards queried on a Dask cluster
query_scheduler_option = click.option(
    "--scheduler", default=None, metavar="ADDRESS|local:N",
    help="Query the map's shards on a Dask cluster (workers keep them loaded): a scheduler "
    "address or local:N [default: $RELOC_SCHEDULER, else here]. Needs reloc[distributed].")


def matching_options(func):
    """The localization pipeline options shared by ``reloc query`` and ``reloc evaluate``:
    ``--retrieval`` and one option per ``reloc.localization.settings.QUERY_SETTINGS``."""
    options = [
        click.option("--retrieval", type=click.Choice(["index", "exact"]), default="index",
                     show_default=True,
                     help="Candidate retrieval: binary index or every frame in turn."),
        *setting_options(),
    ]
    for opt in reversed(options):
        func = opt(func)
    return func


def config_from_options(retrieval, **settings):
    """The ``LocalizeConfig`` of the ``matching_options`` values."""
    from reloc.localization.settings import config_from_settings

    return config_from_settings(settings, retrieval)


# ------------------------------------------------------------------------- build-map


@cli.command("build-map")
@click.argument("sequence_dirs", metavar="SEQUENCE_DIR...", nargs=-1, required=True,
                type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Map file to write (HDF5) [default with --append-to: that map].")
@click.option("--poses", "poses_files", multiple=True, type=click.Path(path_type=Path),
              metavar="FILE", help="Pose file posing the frames instead of the folder's own "
              "poses: a TUM trajectory (t tx ty tz qx qy qz qw, e.g. of a SLAM run) or a "
              "names list (name qw qx qy qz tx ty tz [f], world to camera, e.g. the 7-Scenes "
              "SfM pseudo ground truth); once per SEQUENCE_DIR, in order.")
@click.option("--append-to", type=click.Path(path_type=Path), default=None, metavar="MAP.h5",
              help="Add the recordings to this map (its frames are kept, not re-extracted; "
              "same ORB settings).")
@click.option("--camera", default=None, metavar="PRESET|FILE.yaml", help=CAMERA_HELP)
@click.option("--features", type=click.IntRange(min=1, max=100_000), default=1000,
              show_default=True, help="ORB features per frame.")
@click.option("--levels", type=click.IntRange(min=1, max=32), default=8, show_default=True,
              help="ORB pyramid levels.")
@click.option("--scale-factor", type=FiniteFloatRange(min=1.0, min_open=True, max=4.0),
              default=1.2, show_default=True, help="ORB pyramid scale factor.")
@click.option("--fast-threshold", type=click.IntRange(min=1, max=255), default=20,
              show_default=True, help="ORB FAST threshold.")
@click.option("--detector", type=click.Choice(["grid", "opencv"]), default="grid",
              show_default=True, help="Keypoint detector: grid (spread over the image, "
              "ORB-SLAM's) or opencv (cv2.ORB's strongest corners).")
@click.option("--min-fast-threshold", type=click.IntRange(min=1, max=255), default=None,
              help="grid: FAST threshold in 30-pixel cells without a corner at "
              "--fast-threshold [default: 7, or --fast-threshold if lower].")
@click.option("--holdout-every", type=click.IntRange(min=1), default=None,
              help="Hold out frames with index % N == K (the queries of reloc evaluate).")
@click.option("--holdout-offset", type=click.IntRange(min=0), default=0, show_default=True,
              help="K in --holdout-every.")
@click.option("--range", "range_text", default=None, metavar="START:END",
              help="Map only the frames in this time range, in seconds from the first frame "
              "(end exclusive; 0:15, :15 or 15:); the others are held out.")
@click.option("--stride", type=click.IntRange(min=1), default=1, show_default=True,
              help="Map every N-th frame (of those in --range with depth and a pose, from the "
              "first of them); the others are held out.")
@click.option("--max-dt", type=FiniteFloatRange(min=0.0, min_open=True, max=1.0), default=0.02,
              show_default=True, help="Association tolerance in seconds (depth and ground truth).")
@click.option("--index", "index_kind", type=click.Choice(("none", *INDEX_KINDS)),
              default=DEFAULT_INDEX, show_default=True,
              help="Retrieval index stored in the map for reloc query --retrieval index: "
              "ivf (approximate, fast) or flat (exhaustive search of all descriptors).")
@click.option("--jobs", type=click.IntRange(min=1, max=256), default=None,
              help="Worker processes for feature extraction [default: number of cores].")
@click.option("--scheduler", default=None, metavar="ADDRESS|local:N",
              help="Extract features on a Dask cluster: a scheduler address "
              "(tcp://host:8786) or local:N worker processes [default: $RELOC_SCHEDULER, "
              "else --jobs on this machine]. Needs reloc[distributed].")
@click.option("--send-images", is_flag=True,
              help="With --scheduler: send the image bytes to the workers instead of "
              "letting them read the same paths (no shared storage).")
@click.option("--shards", is_flag=True,
              help="One map per SEQUENCE_DIR (NAME.h5) into the folder -o, a map set.")
@click.option("--overwrite", is_flag=True, help="Replace an existing map.")
@click.option("--ignore-pose-check", is_flag=True,
              help="Write the map even when its pose check fails (features matched between "
              "neighbouring frames do not reproject through the poses and depths); the "
              "result is printed and stored in the map.")
@verbosity_options
def build_map_cmd(sequence_dirs, output, poses_files, append_to, camera, features, levels,
                  scale_factor, fast_threshold, detector, min_fast_threshold, holdout_every,
                  holdout_offset, range_text, stride, max_dt, index_kind, jobs, scheduler,
                  send_images, shards, overwrite, ignore_pose_check):
    """Build a map of SEQUENCE_DIR... (TUM RGB-D, 7-Scenes or ScanNet folders, one
    recording each, in one world frame) into one HDF5 file, or with --shards one file
    each into a folder."""
    from reloc.build.builder import build_map, build_shards, parse_range
    from reloc.distributed.cluster import resolve_scheduler
    from reloc.features.orb import OrbConfig

    ctx = click.get_current_context()
    if output is None and append_to is None:
        raise click.UsageError("Missing option '-o' / '--output' (or --append-to MAP).")
    scheduler = resolve_scheduler(scheduler)
    if send_images and scheduler is None:
        raise click.UsageError("--send-images needs --scheduler (or $RELOC_SCHEDULER)")
    if shards and (append_to is not None or output is None):
        raise click.UsageError("--shards writes a new folder -o DIR; it cannot --append-to")
    if poses_files and len(poses_files) != len(sequence_dirs):
        raise click.BadParameter(f"given {len(poses_files)} times for {len(sequence_dirs)} "
                                 "sequence folders (once per folder, in order)",
                                 param_hint="'--poses'")
    orb_given = any(ctx.get_parameter_source(n) not in (click.core.ParameterSource.DEFAULT,
                                                        None)
                    for n in ("features", "levels", "scale_factor", "fast_threshold",
                              "detector", "min_fast_threshold"))
    offset_given = ctx.get_parameter_source("holdout_offset") not in (
        click.core.ParameterSource.DEFAULT, None)
    if holdout_every is None and offset_given:
        raise click.BadParameter("needs --holdout-every", param_hint="'--holdout-offset'")
    if holdout_every and holdout_offset >= holdout_every:
        raise click.BadParameter(f"{holdout_offset} is not smaller than --holdout-every "
                                 f"({holdout_every})", param_hint="'--holdout-offset'")
    range_s = (None, None)
    if range_text is not None:
        try:
            range_s = parse_range(range_text)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="'--range'") from None
    if min_fast_threshold is None:
        min_fast_threshold = min(7, fast_threshold)
    if min_fast_threshold > fast_threshold:
        raise click.BadParameter(f"{min_fast_threshold} is above --fast-threshold "
                                 f"({fast_threshold})", param_hint="'--min-fast-threshold'")
    orb = OrbConfig(n_features=features, n_levels=levels, scale_factor=scale_factor,
                    fast_threshold=fast_threshold, detector=detector,
                    min_fast_threshold=min_fast_threshold)
    common = dict(camera=camera, holdout_every=holdout_every or 0,
                  holdout_offset=holdout_offset, range_s=range_s, stride=stride,
                  max_dt_s=max_dt, overwrite=overwrite, jobs=jobs,
                  index=index_kind, scheduler=scheduler, send_images=send_images,
                  pose_check="warn" if ignore_pose_check else "refuse")
    with progress_bar(not _quiet(), desc="build-map") as wrap:
        if shards:
            reports = build_shards(list(sequence_dirs), output, orb=orb, progress=wrap,
                                   poses=list(poses_files) if poses_files else None,
                                   **common)
        else:
            reports = [build_map(
                list(sequence_dirs), output,
                orb=orb if orb_given or append_to is None else None, progress=wrap,
                poses=list(poses_files) if poses_files else None, append_to=append_to,
                **common)]
    if _quiet():
        return
    if shards:
        click.echo(f"map set      {output} ({len(reports)} shards)")
    for report in reports:
        _print_build_report(report)


def _print_build_report(report) -> None:
    skipped = ", ".join(f"{v} {_SKIP_WORDS.get(k, k.replace('_', ' '))}"
                        for k, v in report.skipped.items() if v)
    click.echo(f"map          {report.path}"
               + (f" ({report.n_recordings_kept} recordings kept)"
                  if report.n_recordings_kept else ""))
    click.echo(f"frames       {report.n_mapped} mapped, {report.n_heldout} held out, "
               f"{sum(report.skipped.values())} skipped" + (f" ({skipped})" if skipped else "")
               + f" of {report.n_frames}")
    for rec in report.recordings:
        click.echo(f"recording    {rec['name']}: {rec['n_mapped']} mapped, {rec['n_heldout']} "
                   f"held out; poses {_poses_text(rec['poses'])}")
    click.echo(f"features     {report.mean_features:.0f} per frame "
               f"({report.mean_features_with_depth:.0f} with depth), {report.orb}")
    click.echo(f"camera       {report.camera}; index {report.index_kind}")
    if report.pose_check:
        click.echo(f"poses        {_pose_check_text(report.pose_check)}")
    click.echo(f"size         {human_bytes(report.size_bytes)}")
    click.echo(f"time         {report.seconds:.1f} s")
    peaks = report.peak_rss_bytes
    if peaks.get("workers"):
        click.echo(f"memory       peak {human_bytes(peaks['client'])} here, "
                   f"{human_bytes(max(peaks['workers'].values()))} per worker (most of "
                   f"{len(peaks['workers'])})")


_SKIP_WORDS = {"invalid_pose": "with a pose of -inf/NaN",
               "no_pose_file": "without a pose file",
               "no_pose_outside_trajectory": "without a pose: outside the trajectory",
               "no_pose_trajectory_gap": "without a pose: in a gap between its samples",
               "no_pose_not_in_file": "without a pose: not in the pose file"}


def _pose_check_text(check: dict) -> str:
    """One line of a ``PoseCheck.to_dict``."""
    parts = []
    for rc in check["recordings"]:
        if rc["passed"] is None:
            parts.append(f"{rc['recording']}: not checked ({rc['n_pairs']} frame pairs "
                         "matched, too few)")
        elif rc["passed"]:
            parts.append(f"{rc['recording']}: consistent, median reprojection "
                         f"{rc['median_px']:.1f} px ({rc['n_pairs']} frame pairs)")
        else:
            parts.append(f"{rc['recording']}: FAILED, median reprojection "
                         f"{rc['median_px']:.1f} px, likely cause {rc['cause']}")
    return "; ".join(parts)


def _poses_text(poses: dict) -> str:
    if poses.get("kind") == "file":
        return f"from {poses.get('path')} ({poses.get('n_samples')} samples)"
    return "ground truth" + (f" ({poses['path']})" if poses.get("path") else "")


# ------------------------------------------------------------------------------ info


@cli.command("info")
@click.argument("map_path", metavar="MAP.h5|MAPSET", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--check", "check", is_flag=True,
              help="Also check that the poses, camera and depths agree (features matched "
              "between neighbouring frames reproject; as build-map does); exit 2 with the "
              "likely cause when they do not.")
@verbosity_options
def info_cmd(map_path, as_json, check):
    """Describe a map file, or a map set (a folder of maps or a NAME.mapset.json)."""
    from reloc.localization.mapset import is_map_set, set_summary, shard_paths
    from reloc.mapfile.mapdb import map_summary

    checks = []
    if check:
        from reloc.build.posecheck import check_map

        paths = shard_paths(map_path) if is_map_set(map_path) else [map_path]
        checks = [(p, check_map(p)) for p in paths]
    if is_map_set(map_path):
        s = set_summary(map_path)
        if checks:
            s["pose_check"] = {str(p): c.to_dict() for p, c in checks}
        if as_json:
            click.echo(json.dumps(s, indent=2))
            _raise_failed(checks)
            return
        click.echo(f"map set        {s['path']}: {s['n_shards']} shards, {s['n_frames']} "
                   f"mapped frames, {s['n_heldout']} held out, {s['n_features']} features, "
                   f"{s['orb_config']}, {human_bytes(s['size_bytes'])}")
        for sh in s["shards"]:
            click.echo("")
            _print_map_summary(sh)
        _print_checks(checks)
        return
    s = map_summary(map_path)
    if checks:
        s["pose_check"] = checks[0][1].to_dict()
    if as_json:
        click.echo(json.dumps(s, indent=2))
        _raise_failed(checks)
        return
    _print_map_summary(s)
    _print_checks(checks)


def _print_checks(checks: list) -> None:
    for path, c in checks:
        where = f"{path}: " if len(checks) > 1 else ""
        click.echo(f"pose check     {where}{_pose_check_text(c.to_dict())} ({c.seconds:.2f} s)")
    _raise_failed(checks)


def _raise_failed(checks: list) -> None:
    for path, c in checks:
        c.raise_if_failed(where=path)


def _print_map_summary(s: dict) -> None:
    cam = s["camera"]
    click.echo(f"map            {s['path']}")
    click.echo(f"format         version {s['format_version']} (reloc {s['reloc_version']}, "
               f"created {s['created_utc']})")
    click.echo(f"sequence       {s['sequence_name']} ({s['sequence_dir']}), "
               f"max dt {s['max_dt_s']} s")
    click.echo(f"frames         {s['n_frames']} mapped, {s['n_heldout']} held out"
               + (f" (every {s['holdout_every']}, offset {s['holdout_offset']})"
                  if s["holdout_every"] else ""))
    fpf = s["features_per_frame"]
    click.echo(f"features       {s['n_features']} total; per frame min {fpf['min']}, "
               f"mean {fpf['mean']:.0f}, max {fpf['max']}; {s['n_features_with_depth']} with depth")
    click.echo(f"orb            {s['orb_config']}")
    click.echo(f"camera         {cam['name']}: fx {cam['fx']} fy {cam['fy']} cx {cam['cx']} "
               f"cy {cam['cy']} dist {cam['dist']} {cam['width']}x{cam['height']}, "
               f"depth scale {cam['depth_scale']}")
    for i, rec in enumerate(s["recordings"]):
        click.echo(f"recording {i:<4d} {rec['name']} ({rec['sequence_dir']}): "
                   f"{rec['n_frames']} mapped, {rec['n_heldout']} held out; camera "
                   f"{rec['camera']['name']}; poses {_poses_text(rec['poses'])}")
    kind = s["index_kind"] or "none"
    if canonical_index_kind(kind) != kind:
        kind = f"{canonical_index_kind(kind)} (stored as {kind!r} by an earlier reloc)"
    click.echo(f"index          {kind}")
    build = s["build"] if isinstance(s.get("build"), dict) else {}
    built = [b["pose_check"] for b in [build, *build.get("appended", [])]
             if isinstance(b, dict) and b.get("pose_check")]
    if built:  # the checks of the build and of each append
        click.echo(f"poses at build {'; '.join(_pose_check_text(c) for c in built)}")
    click.echo(f"file size      {human_bytes(s['size_bytes'])}")


# ----------------------------------------------------------------------------- synth


@cli.command("synth")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--frames", type=click.IntRange(min=1, max=100000), default=60, show_default=True,
              help="Number of colour frames (30 Hz).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seed of the scene textures and the camera path.")
@click.option("--layout", type=click.Choice(LAYOUTS), default="tum", show_default=True,
              help="Folder layout: TUM RGB-D, 7-Scenes (seq-XX folders, split files) or "
              "ScanNet export (color/ depth/ pose/ intrinsic/).")
@click.option("--overwrite", is_flag=True, help="Replace an existing synthetic sequence.")
@verbosity_options
def synth_cmd(out_dir, frames, seed, layout, overwrite):
    """Write a synthetic RGB-D recording (textured room, smooth camera path) in a layout."""
    from reloc.synth.layouts import synthesize_layout

    info = synthesize_layout(out_dir, layout, n_frames=frames, seed=seed, overwrite=overwrite)
    if not _quiet():
        click.echo(f"wrote {len(info.rgb)} frames (seed {info.seed}, {layout} layout) to "
                   f"{info.out_dir}")
