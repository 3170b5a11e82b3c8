"""``reloc query``: localize one or many images against a map."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import sys
from collections.abc import Iterator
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
from reloc.cli.main import EXIT_NO_MATCH, EXIT_OK, cli
from reloc.core.errors import FormatError, ImageError, RelocError
from reloc.io.images import IMAGE_SUFFIXES


def iter_image_paths(images: tuple[str, ...], from_list: Path | None) -> Iterator[Path]:
    """Paths from arguments (files or folders), ``--from-list FILE`` and ``-`` (stdin)."""
    def expand(p: str) -> Iterator[Path]:
        path = Path(p)
        if path.is_dir():
            found = sorted(q for q in path.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                hint = (f"a TUM sequence keeps its colour frames in {path / 'rgb'}"
                        if (path / "rgb").is_dir() else None)
                raise ImageError("folder holds no images", where=path, hint=hint)
            yield from found
        else:
            yield path

    for item in images:
        if item == "-":
            for line in sys.stdin:
                if line.strip():
                    yield from expand(line.strip())
        else:
            yield from expand(item)
    if from_list is not None:
        try:
            lines = from_list.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise FormatError(f"cannot read list: {exc.strerror}", where=from_list) from None
        except UnicodeDecodeError as exc:
            raise FormatError(f"list is not UTF-8 text (byte offset {exc.start})",
                              where=from_list) from None
        for line in lines:
            line = line.strip()
            if line and not line.startswith("#"):
                yield from expand(line)


DRAW_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


def _check_draw_path(value: Path | None) -> Path | None:
    """--draw must name an image file OpenCV can write (checked before any work)."""
    if value is not None and value.suffix.lower() not in DRAW_SUFFIXES:
        raise click.BadParameter(f"{str(value)!r} needs an image suffix ("
                                 + ", ".join(sorted(DRAW_SUFFIXES)) + ")")
    return value


def _fmt_vec(v, digits: int = 4) -> str:
    return "(" + ", ".join(f"{x:.{digits}f}" for x in v) + ")"


def format_human(d: dict) -> str:
    lines = [f"image        {d['image']}"]
    status = d["status"]
    lines.append(f"status       {status}" + (f": {d['reason']}" if d["reason"] else ""))
    bf = d.get("best_frame")
    if bf:
        shard = f"shard {bf['shard']}, " if bf.get("shard") else ""
        lines.append(f"best view    {shard}map frame {bf['map_frame']} (sequence index "
                     f"{bf['index']}, t={bf['timestamp']:.6f}, {bf['rgb']})")
    lines.append(f"features     {d['n_keypoints']} keypoints, {d['n_matches']} matches to the "
                 f"best view (ratio {d['match_ratio']:.2f}), {d['n_inliers']} inlier keypoints "
                 f"over {d['n_local_frames']} mapped views")
    if d.get("pose"):
        p = d["pose"]
        lines.append(f"position     t_world_cam {_fmt_vec(p['t_world_cam'])} m")
        lines.append(f"orientation  quat_world_cam_xyzw {_fmt_vec(p['quat_world_cam_xyzw'])}, "
                     f"reprojection RMSE {p['reproj_rmse_px']:.2f} px")
    for key, label in (("homography", "homography "), ("essential", "essential  ")):
        r = d.get(key)
        if r:
            lines.append(f"{label}  rotation to best view {r['rotation_deg']:.2f} deg about "
                         f"{_fmt_vec(r['axis'], 3)}, translation dir "
                         f"{_fmt_vec(r['translation_dir'], 3)}")
    if d.get("pose") and d["pose"].get("relative_rotation_deg") is not None:
        lines.append(f"pnp          rotation to best view {d['pose']['relative_rotation_deg']:.2f}"
                     " deg")
    if d.get("homography_vs_essential_deg") is not None:
        lines.append(f"disagreement homography vs essential {d['homography_vs_essential_deg']:.2f}"
                     " deg")
    if d.get("distance_m") is not None:
        extra = (f", image centre {d['distance_centre_m']:.3f} m"
                 if d.get("distance_centre_m") is not None else "")
        lines.append(f"distance     {d['distance_m']:.3f} m to the scene "
                     f"({d['distance_source'].replace('_', ' ')}){extra}")
    if d.get("gt"):
        g = d["gt"]
        txt = f"ground truth theta to best view {g['theta_deg']:.2f} deg"
        if "trans_err_m" in g:
            txt += (f"; pose error {g['trans_err_m'] * 100:.2f} cm, "
                    f"{g['rot_err_deg']:.2f} deg")
        lines.append(txt)
    t = d["timings_ms"]
    lines.append("time         " + ", ".join(f"{k} {t[k]:.1f}" for k in
                                            ("extract", "retrieve", "match", "verify", "pose"))
                 + f" ms; total {t['total']:.1f} ms")
    return "\n".join(lines)


def _given_settings(ctx: click.Context, values: dict) -> dict:
    """The settings options given on the command line (not left at their default)."""
    return {k: v for k, v in values.items()
            if ctx.get_parameter_source(k) not in (click.core.ParameterSource.DEFAULT, None)}


def _remote_results(server: str, token_file: Path | None, settings: dict,
                    paths, jobs: int):
    """(path, answer dict or RelocError) from a running ``reloc serve``, in input order."""
    from reloc.cli.serve import read_token
    from reloc.localization.runner import map_in_order
    from reloc.service.client import ServiceClient

    client = ServiceClient(server, token=read_token(token_file) if token_file else None)

    def one(path: Path):
        try:
            return path, client.localize(path, settings=settings)
        except RelocError as exc:
            return path, exc

    return map_in_order(one, paths, jobs)


@cli.command("query")
@click.argument("images", nargs=-1)
@click.option("--map", "map_path", type=click.Path(path_type=Path), default=None,
              help="Map file built by reloc build-map, or a map set (a folder of maps or a "
              "NAME.mapset.json manifest); required unless --server.")
@click.option("--server", default=None, metavar="URL",
              help="Send the images to a running reloc serve at URL instead of loading a map "
              "(the same answers); settings options given are sent with each image.")
@click.option("--token-file", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="With --server: file holding the service's bearer token.")
@click.option("--from-list", type=click.Path(path_type=Path), default=None,
              help="Text file with one image path per line.")
@query_camera_option
@matching_options
@click.option("--depth", "depth_path", type=click.Path(path_type=Path), default=None,
              help="Depth PNG of the query (single image): distance from measured depth.")
@click.option("--groundtruth", type=click.Path(path_type=Path), default=None,
              help="TUM trajectory: compare with the pose at the timestamp in the file name.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object per image (JSON lines).")
@click.option("--draw", type=click.Path(path_type=Path, dir_okay=False), default=None,
              callback=lambda ctx, param, value: _check_draw_path(value),
              help="Write query and best view side by side with the 20 best inlier matches.")
@click.option("--jobs", type=click.IntRange(min=1, max=64), default=1, show_default=True,
              help="Parallel queries (threads; with --server: requests in flight).")
@query_scheduler_option
@verbosity_options
def query_cmd(images, map_path, server, token_file, from_list, camera, retrieval, depth_path,
              groundtruth, as_json, draw, jobs, scheduler, **settings):
    """Localize IMAGES (files, folders, or - for paths on stdin) against a map.

    Exit code for a single image: 0 localized, 3 no match found; 2 bad input.
    With several images: 0 when all were processed.
    """
    from reloc.localization.localize import STATUS_LOCALIZED, dumps_localization

    ctx = click.get_current_context()
    if not images and from_list is None:
        raise click.UsageError("give at least one IMAGE, a folder, - (stdin) or --from-list")
    if map_path is None and server is None:
        raise click.UsageError("Missing option '--map' (or --server URL).")
    if map_path is not None and server is not None:
        raise click.UsageError("--map and --server exclude each other")
    if server is not None and scheduler is not None:
        raise click.UsageError("--scheduler and --server exclude each other")
    single = len(images) == 1 and images[0] != "-" and from_list is None \
        and not Path(images[0]).is_dir()
    if (depth_path or draw) and not single:
        raise click.UsageError("--depth and --draw take a single IMAGE")
    paths = iter_image_paths(images, from_list)
    runner = None
    if server is not None:
        local_only = {"retrieval": "--retrieval", "camera": "--camera",
                      "depth_path": "--depth", "groundtruth": "--groundtruth", "draw": "--draw"}
        given = [flag for name, flag in local_only.items()
                 if ctx.get_parameter_source(name) not in (click.core.ParameterSource.DEFAULT,
                                                           None)]
        if given:
            raise click.UsageError(f"{', '.join(given)} cannot be used with --server (the "
                                   "service's map and camera are set by reloc serve)")
        results = _remote_results(server, token_file, _given_settings(ctx, settings), paths,
                                  jobs)
    else:
        if token_file is not None:
            raise click.UsageError("--token-file goes with --server")
        from reloc.core.camera import resolve_camera
        from reloc.distributed.cluster import connect, load_map, resolve_scheduler
        from reloc.localization.runner import QueryRunner

        config = config_from_options(retrieval, **settings)
        cam = resolve_camera(camera) if camera else None
        scheduler = resolve_scheduler(scheduler)
        if draw and scheduler is not None:
            raise click.UsageError("--draw reads the map here; it cannot be used with "
                                   "--scheduler")
        if single:  # loading numba's kernels costs one query more than they save it
            from reloc.core import kernels

            kernels.use(False)
            ctx.call_on_close(lambda: kernels.use(None))  # (a command run in-process)
        client = None
        if scheduler is not None:  # open while the results are read; closed with the command
            stack = contextlib.ExitStack()
            ctx.call_on_close(stack.close)
            client = stack.enter_context(connect(scheduler))
        localizer = load_map(map_path, config, cam, client)
        cameras = {r.camera for r in localizer.data.recordings}
        if cam is None and len(cameras) > 1:
            logging.getLogger("reloc.cli").warning(
                "the map's recordings have %d cameras; the images are taken as %s's (%s): "
                "pass --camera if they are not", len(cameras), localizer.data.recordings[0].name,
                localizer.camera.name)
        runner = QueryRunner(localizer, groundtruth=groundtruth)
        results = runner.run(paths, depth_path=depth_path, jobs=jobs)
    n_done = n_localized = 0
    last = None
    for path, result in results:
        n_done += 1
        if isinstance(result, RelocError):
            if single:
                raise result
            click.echo(f"reloc: error: {result}", err=True)
            if as_json:
                click.echo(json.dumps({"status": "error", "image": str(path),
                                       "reason": str(result)}), nl=True)
            continue
        last = result
        d = result if isinstance(result, dict) else result.to_dict()
        localized = d["status"] == STATUS_LOCALIZED
        n_localized += localized
        if as_json:
            click.echo(dumps_localization(d))
        else:
            click.echo(format_human(d) + ("\n" if not single else ""))
        sys.stdout.flush()
    if draw and last is not None and runner is not None:
        from reloc.evaluation.draw import draw_matches
        from reloc.localization.mapset import MapSet

        owner = runner.localizer
        if isinstance(owner, MapSet):  # the best view's shard draws it
            owner, frame = owner.owner(last)
            last = dataclasses.replace(last, best_frame=frame)
        draw_matches(owner, runner.last_image_path, last, draw)
        if not as_json:
            click.echo(f"drawing      {draw}")
    if n_done == 0:
        raise click.UsageError("no images to query")
    if single:
        sys.exit(EXIT_OK if last is not None and localized else EXIT_NO_MATCH)
    if not as_json and not _quiet():
        click.echo(f"{n_localized}/{n_done} localized", err=True)
