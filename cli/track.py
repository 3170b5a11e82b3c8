"""``reloc track``: continuous localization of a camera stream against a map."""

from __future__ import annotations

import json
from pathlib import Path

import click

from reloc.cli.commands import (
    _quiet,
    config_from_options,
    matching_options,
    query_camera_option,
    verbosity_options,
)
from reloc.cli.main import FiniteFloatRange, cli, progress_bar
from reloc.localization.settings import QUERY_SETTINGS


def _num(v, fmt: str, scale: float = 1.0, unit: str = "") -> str:
    return "-" if v is None else f"{v * scale:{fmt}}{unit}"


def format_track_summary(s: dict, out_dir: Path | None = None) -> str:
    """The terminal summary of a tracking run."""
    posed = _num(s["posed_rate"], ".1f", 100, " %")
    rows = [
        ("frames", f"{s['n_frames']} ({s['n_tracked']} tracked, {s['n_relocalized']} "
                   f"relocalized, {s['n_lost']} lost); posed {posed}"),
    ]
    if s.get("groundtruth"):
        ate, rpe_t, rpe_r = s.get("ate_m"), s.get("rpe_trans_m"), s.get("rpe_rot_deg")
        rows.append(("ATE", "-" if ate is None else
                     f"RMSE {_num(ate['rmse'], '.2f', 100, ' cm')}, median "
                     f"{_num(ate['median'], '.2f', 100, ' cm')}, max "
                     f"{_num(ate['max'], '.2f', 100, ' cm')} ({ate['n']} frames, no alignment)"))
        rows.append(("RPE", "-" if rpe_t is None or rpe_r is None else
                     f"RMSE {_num(rpe_t['rmse'], '.2f', 100, ' cm')}, "
                     f"{_num(rpe_r['rmse'], '.2f', unit=' deg')} per frame"))
        rows.append(("off", f"{s['n_off_10cm_10deg']} posed frames off by > 10 cm or 10 deg"))
    ms = s["ms"]
    tracked = _num(ms["tracked"]["median"], ".1f", unit=" ms")
    reloc = _num(ms["relocalized"]["median"], ".1f", unit=" ms")
    rows.append(("time", f"tracked median {tracked}, relocalized median {reloc}; "
                         f"{_num(s['frames_per_s'], '.1f', unit=' frames/s')}"))
    if out_dir is not None:
        rows.append(("output", str(out_dir)))
    width = max(len(k) for k, _ in rows) + 2
    return "\n".join(f"{k:<{width}}{v}" for k, v in rows)


@cli.command("track")
@click.argument("source", type=click.Path(path_type=Path))
@click.option("--map", "map_path", type=click.Path(path_type=Path), required=True,
              help="Map file built by reloc build-map (one map; read only).")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Output folder [default: ./reloc-track-<source name>].")
@click.option("--topic", default=None, metavar="TOPIC",
              help="ROS bag: the image topic [default: the bag's only image topic].")
@click.option("--depth-topic", default=None, metavar="TOPIC",
              help="ROS bag: a depth image topic (16UC1), paired with the nearest image.")
@click.option("--groundtruth", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="TUM trajectory to score the poses against [default: a recording "
              "folder's own ground truth].")
@click.option("--fps", type=FiniteFloatRange(min=0.0, min_open=True, max=10000.0), default=None,
              help="Frame rate of frames without timestamps (a video: its own rate; an "
              "image folder without stamps in the names: 30).")
@click.option("--start-time", "start_s", type=FiniteFloatRange(min=0.0), default=0.0,
              show_default=True, help="Timestamp of the first frame of a video or of an "
              "image folder without stamps, seconds.")
@click.option("--limit", type=click.IntRange(min=1), default=None,
              help="Track at most N frames.")
@query_camera_option
@matching_options
@click.option("--track-min-inliers", type=click.IntRange(min=6), default=30, show_default=True,
              help="Distinct inlier keypoints to accept a tracked pose.")
@click.option("--track-detector", type=click.Choice(["opencv", "map"]), default="opencv",
              show_default=True, help="ORB detector of tracked frames: OpenCV's (about half "
              "the cost) or the map's own; relocalized frames always extract as the map did.")
@click.option("--json", "as_json", is_flag=True,
              help="Print summary.json to stdout instead of the table.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder.")
@verbosity_options
def track_cmd(source, map_path, output, topic, depth_topic, groundtruth, fps, start_s, limit,
              camera, track_min_inliers, track_detector, as_json, overwrite, **kwargs):
    """Track SOURCE frame by frame against a map: a TUM / 7-Scenes / ScanNet folder, a
    folder of images, a video file, or a ROS 1 / ROS 2 bag. Writes OUT_DIR/trajectory.txt
    (TUM), frames.jsonl and summary.json."""
    import itertools

    from reloc.core.camera import resolve_camera
    from reloc.core.errors import MapError
    from reloc.evaluation.tracking import check_track_dir, track_stream
    from reloc.io.streams import open_stream
    from reloc.localization.localize import load_localizer
    from reloc.localization.mapset import is_map_set
    from reloc.localization.tracker import TrackConfig, Tracker

    settings = {k: kwargs.pop(k) for k in QUERY_SETTINGS}
    config = config_from_options(kwargs.pop("retrieval"), **settings)
    output = output or Path(f"reloc-track-{Path(source).resolve().name}")
    check_track_dir(output, overwrite)  # before the map is loaded
    if is_map_set(map_path):
        raise MapError("reloc track takes one map file, not a map set", where=map_path)
    cam = resolve_camera(camera) if camera else None
    localizer = load_localizer(map_path, config, cam)
    size = (localizer.camera.width, localizer.camera.height)
    stream = open_stream(source, expected_size=size, topic=topic, depth_topic=depth_topic,
                         fps=fps, start_s=start_s, groundtruth=groundtruth,
                         max_dt_s=localizer.data.max_dt_s)
    # a tracked pose passes the same covariance gate as a relocalized one
    tracker = Tracker(localizer, TrackConfig(
        min_inliers=track_min_inliers, max_position_std_m=config.max_position_std_m,
        detector=None if track_detector == "map" else track_detector))
    frames = stream if limit is None else itertools.islice(stream, limit)
    total = stream.n_frames if limit is None else min(limit, stream.n_frames or limit)
    info = {"source": {"kind": stream.kind, "path": str(stream.path),
                       "n_frames": stream.n_frames},
            "map": str(map_path), "settings": {**settings, "retrieval": config.retrieval,
                                               "track_min_inliers": track_min_inliers,
                                               "track_detector": track_detector}}
    with progress_bar(not _quiet(), total=total, desc="track") as wrap:
        result = track_stream(frames, tracker, output, overwrite=overwrite, progress=wrap,
                              info=info)
    if as_json:
        click.echo(json.dumps(result.summary, indent=2))
    elif not _quiet():
        click.echo(format_track_summary(result.summary, output))
