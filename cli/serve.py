"""``reloc serve``: the relocalization service (``reloc.service.app``) on a map."""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import logging
import signal
import sys
from pathlib import Path

import click

from reloc.cli.commands import (
    _quiet,
    config_from_options,
    matching_options,
    query_camera_option,
    verbosity_options,
)
from reloc.cli.main import FiniteFloatRange, Terminated, cli
from reloc.core.errors import RelocError

SERVE_EXTRA_HINT = 'pip install "reloc[serve]"'


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def read_token(path: Path) -> str:
    """The bearer token in ``path`` (surrounding white space removed); RelocError if none."""
    try:
        token = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise RelocError(f"cannot read token file: {getattr(exc, 'strerror', None) or exc}",
                         where=path) from None
    if not token:
        raise RelocError("token file is empty", where=path)
    return token


def _require_serve_extra() -> None:
    """RelocError naming the extra unless fastapi, uvicorn, python-multipart and
    fastapi-offline (the /docs page's scripts) are there
    (looked up, not imported: that happens when the server starts)."""
    from importlib.util import find_spec

    for modules, package in ((("fastapi",), "fastapi"), (("uvicorn",), "uvicorn"),
                             (("python_multipart", "multipart"), "python-multipart"),
                             (("fastapi_offline",), "fastapi-offline")):
        if not any(find_spec(m) for m in modules):
            raise RelocError(f"reloc serve needs the 'serve' extra ({package} is not "
                             "installed)", hint=SERVE_EXTRA_HINT)


def _access_log(enabled: bool) -> None:
    """JSON lines of ``reloc.service.app.access`` on stderr, as they are (no level prefix)."""
    log = logging.getLogger("reloc.service.app.access")
    log.propagate = False
    log.handlers[:] = []
    if enabled:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
    else:
        log.setLevel(logging.CRITICAL + 1)


@cli.command("serve")
@click.option("--map", "map_path", type=click.Path(path_type=Path), required=True,
              help="Map file built by reloc build-map (loaded once).")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on; other than loopback needs --token-file or --insecure.")
@click.option("--port", type=click.IntRange(min=1, max=65535), default=8765, show_default=True)
@click.option("--workers", type=click.IntRange(min=1, max=64), default=2, show_default=True,
              help="Queries run at the same time: worker processes sharing the "
              "memory-mapped map (1: a thread of the server process).")
@click.option("--in-process", is_flag=True,
              help="Run the workers as threads of the server process: one copy of the "
              "index and the interpreter, but several workers contend for the GIL.")
@click.option("--queue", type=click.IntRange(min=0, max=10_000), default=8, show_default=True,
              help="Requests waiting for a worker; beyond it: 503 with Retry-After.")
@click.option("--max-body-mb", type=FiniteFloatRange(min=0.0, min_open=True, max=1024.0),
              default=10.0, show_default=True, help="Largest request body (413 beyond).")
@click.option("--timeout-s", type=FiniteFloatRange(min=0.0, min_open=True), default=30.0,
              show_default=True, help="A request unanswered after this gets 504.")
@click.option("--token-file", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="File holding a bearer token every request must send "
              "(Authorization: Bearer TOKEN).")
@click.option("--insecure", is_flag=True,
              help="Allow a non-loopback --host without a token.")
@click.option("--certfile", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="TLS certificate (PEM): serve HTTPS (with --keyfile).")
@click.option("--keyfile", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="TLS private key (PEM).")
@query_camera_option
@matching_options
@click.option("--no-access-log", is_flag=True, help="No JSON access-log lines on stderr.")
@verbosity_options
def serve_cmd(map_path, host, port, workers, in_process, queue, max_body_mb, timeout_s, token_file,
              insecure, certfile, keyfile, camera, retrieval, no_access_log, **settings):
    """Serve localization over HTTP: POST /v1/localize, GET /v1/health, GET /v1/map, /docs.

    The map is loaded once; the settings options are the defaults of every request,
    which may override them within their ranges.
    """
    if (certfile is None) != (keyfile is None):
        raise click.UsageError("--certfile and --keyfile go together")
    if not _is_loopback(host) and token_file is None and not insecure:
        raise click.BadParameter(f"{host} is not a loopback address: give --token-file, or "
                                 "--insecure to serve it without authentication",
                                 param_hint="'--host'")
    _require_serve_extra()
    token = read_token(token_file) if token_file is not None else None
    config = config_from_options(retrieval, **settings)  # checked before the server starts
    if workers > 1:  # requests run side by side: one thread each (the same answers)
        config = dataclasses.replace(config, threads=1)
    from reloc.core.camera import resolve_camera
    from reloc.localization.localize import load_localizer
    from reloc.service.app import ServeConfig, run_server

    cam = resolve_camera(camera) if camera else None
    serve_config = ServeConfig(workers=workers, queue=queue,
                               max_body_bytes=int(max_body_mb * 2**20), timeout_s=timeout_s,
                               token=token, processes=False if in_process else None)
    _access_log(not no_access_log)
    if not _quiet():
        click.echo(f"reloc serve: {map_path} on {'https' if certfile else 'http'}://{host}:"
                   f"{port} (workers: {workers} "
                   f"{'processes' if serve_config.use_processes else 'in-process'}, queue {queue}"
                   + (", token required)" if token else ")"), err=True)
    # picklable: with several workers each worker process loads the map with it
    load = functools.partial(load_localizer, map_path, config, cam)
    stopped_by = run_server(load, map_path, serve_config,
                            host=host, port=port, certfile=certfile, keyfile=keyfile)
    # the exit code says how it ended (130 / 143), also when the signal was ignored at
    # start and uvicorn's re-raise of it therefore did nothing
    if stopped_by == signal.SIGINT:
        raise KeyboardInterrupt
    if stopped_by == signal.SIGTERM:
        raise Terminated
