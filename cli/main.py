"""``reloc`` command line: parse options, call the library, print, map errors to exit codes.

Exit codes: 0 success (or localized), 1 unexpected internal error, 2 bad input
(a ``RelocError`` or a usage error), 3 no match found (single-image query).
"""

from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from pathlib import Path

import click

from reloc._version import __version__
from reloc.errors import RelocError

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_NO_MATCH = 3

logger = logging.getLogger("reloc.cli")


class RelocGroup(click.Group):
    """The error boundary: known errors become one line and exit 2."""

    def main(self, *args, **kwargs):  # type: ignore[override]
        kwargs.setdefault("standalone_mode", True)
        debug = "--debug" in sys.argv[1:]
        try:
            return super().main(*args, standalone_mode=False,
                                **{k: v for k, v in kwargs.items() if k != "standalone_mode"})
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except click.exceptions.Abort:
            click.echo("reloc: aborted", err=True)
            sys.exit(130)
        except KeyboardInterrupt:
            click.echo("reloc: interrupted", err=True)
            sys.exit(130)
        except RelocError as exc:
            if debug:
                raise
            click.echo(f"reloc: error: {exc}", err=True)
            sys.exit(EXIT_BAD_INPUT)
        except BrokenPipeError:
            sys.exit(EXIT_OK)
        except Exception as exc:  # noqa: BLE001 - the one place that catches everything
            if debug:
                raise
            click.echo(f"reloc: internal error: {type(exc).__name__}: {exc} "
                       "(rerun with --debug for the traceback)", err=True)
            sys.exit(EXIT_INTERNAL)


def configure_logging(verbose: int, quiet: int) -> None:
    level = logging.WARNING - 10 * verbose + 10 * quiet
    logging.basicConfig(level=max(logging.DEBUG, min(level, logging.CRITICAL)),
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("reloc").setLevel(max(logging.DEBUG, min(level, logging.CRITICAL)))


@contextlib.contextmanager
def progress_bar(enabled: bool, total: int | None = None, desc: str = "") -> Iterator:
    """Yield a wrapper for an iterable showing a tqdm bar (on stderr) when enabled."""
    if not enabled:
        yield lambda it: it
        return
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm():
        yield lambda it: tqdm(it, total=total, desc=desc, unit="frame", leave=False,
                              disable=None)


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GiB"


@click.group(cls=RelocGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="reloc")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for debug).")
@click.option("-q", "--quiet", count=True, help="Less output: no progress bars, warnings only.")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: int, debug: bool) -> None:
    """reloc: find where a camera is from one image, against an ORB map of a TUM RGB-D sequence."""
    configure_logging(verbose, quiet)
    ctx.ensure_object(dict)
    ctx.obj["quiet"] = quiet > 0
    ctx.obj["debug"] = debug


def main() -> None:
    cli(prog_name="reloc")


# Commands register themselves on import.
from reloc.cli import commands, query  # noqa: E402,F401
