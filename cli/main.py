"""``reloc`` command line: parse options, call the library, print, map errors to exit codes.

Exit codes: 0 success (or localized), 1 unexpected internal error, 2 bad input
(a ``RelocError`` or a usage error), 3 no match found (single-image query), 130
interrupted (Ctrl-C), 143 terminated (SIGTERM).

The error boundary is ``RelocGroup.main``: the library raises, only this layer
prints. A known error (``RelocError``) becomes one line on stderr,
``reloc: error: <where>: <what is wrong> (<what to do>)``, and exit code 2;
anything else one line with a hint to rerun with ``--debug`` and exit code 1.
``--debug`` (accepted before or after the subcommand, or ``RELOC_DEBUG=1``) adds
the traceback to the message; the exit code stays the same.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import traceback
from collections.abc import Callable, Iterator

import click

from reloc._version import __version__
from reloc.core.errors import RelocError
from reloc.core.process import configure_process

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_NO_MATCH = 3
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM

logger = logging.getLogger("reloc.cli")


class _State:
    """Per-invocation flags of the boundary (reset by every ``RelocGroup.main``).

    A module-level object rather than ``sys.argv`` or the click context: the
    context is gone when an exception reaches the boundary, and ``sys.argv`` is
    not the command line under ``click.testing.CliRunner``.
    """

    debug = False
    # set by ``main`` before the command line is parsed, logged once logging is set up
    process_warning: str | None = None


state = _State()


class Terminated(BaseException):
    """Raised by the SIGTERM handler ``main`` installs, so cleanup code runs."""


class _OutputClosed(Exception):
    """stdout's reader went away; not an OSError, so click does not handle it itself."""


def _set_debug(ctx: click.Context, param: click.Parameter, value: bool) -> bool:
    if value:
        state.debug = True
    return value


def debug_option() -> click.Option:
    """``--debug`` for a subcommand (``reloc query ... --debug``); sets the same flag."""
    return click.Option(["--debug"], is_flag=True, expose_value=False, is_eager=True,
                        callback=_set_debug, help="Show the traceback of an error.")


def _one_line(text: str, limit: int = 500) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _print_traceback(exc: BaseException) -> None:
    click.echo("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)).rstrip(),
               err=True)


def _stdout_closed() -> bool:
    """True when stdout is a pipe whose reader went away (``reloc ... | head``)."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        return True
    except (OSError, ValueError):
        return False
    try:
        import select

        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError, ImportError):
        return False


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (AttributeError, OSError, ValueError):
        pass


class RelocGroup(click.Group):
    """The error boundary (see the module docstring) and ``--debug`` on every subcommand."""

    def add_command(self, cmd: click.Command, name: str | None = None) -> None:
        if not any(p.name == "debug" for p in cmd.params):
            cmd.params.append(debug_option())
        super().add_command(cmd, name)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except BrokenPipeError as exc:
            if _stdout_closed():
                raise _OutputClosed() from exc
            raise

    def main(self, args=None, prog_name=None, complete_var=None,  # type: ignore[override]
             standalone_mode=True, **extra):
        state.debug = os.environ.get("RELOC_DEBUG", "").strip() not in ("", "0")
        try:
            # output still buffered (e.g. ``reloc info --json | head -c1``) is flushed
            # here, so a closed pipe is noticed by the boundary, not at interpreter exit
            try:
                rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
            except SystemExit:
                sys.stdout.flush()
                raise
            sys.stdout.flush()
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.ClickException as exc:  # usage errors: click's message, exit 2
            exc.show()
            sys.exit(exc.exit_code)
        except click.exceptions.Abort as exc:
            # click turns KeyboardInterrupt (and EOFError) into Abort
            if isinstance(exc.__cause__, KeyboardInterrupt):
                self._fail(exc.__cause__, "reloc: interrupted", EXIT_INTERRUPTED)
            self._fail(exc, "reloc: aborted", EXIT_INTERNAL)
        except KeyboardInterrupt as exc:
            self._fail(exc, "reloc: interrupted", EXIT_INTERRUPTED)
        except Terminated as exc:
            self._fail(exc, "reloc: terminated", EXIT_TERMINATED)
        except RelocError as exc:
            self._fail(exc, f"reloc: error: {_one_line(str(exc))}", EXIT_BAD_INPUT)
        except (BrokenPipeError, _OutputClosed) as exc:
            if isinstance(exc, _OutputClosed) or _stdout_closed():
                # the reader of our output has gone (``reloc query --json | head``): stop
                # quietly, like a pipeline stage whose consumer had enough
                _silence_stdout()
                sys.exit(EXIT_OK)
            self._internal(exc)
        except Exception as exc:  # noqa: BLE001 - the one place that catches everything
            self._internal(exc)
        if not standalone_mode:
            return rv
        # click returns the code of ``ctx.exit(code)`` when not standalone
        sys.exit(rv if isinstance(rv, int) else EXIT_OK)

    @staticmethod
    def _fail(exc: BaseException, message: str, code: int) -> None:
        if state.debug:
            _print_traceback(exc)
        click.echo(message, err=True)
        sys.exit(code)

    def _internal(self, exc: BaseException) -> None:
        if isinstance(exc, MemoryError):
            what = "out of memory"
        else:
            what = _one_line(f"{type(exc).__name__}: {exc}", 300)
        hint = "" if state.debug else " (rerun with --debug for the traceback)"
        self._fail(exc, f"reloc: internal error: {what}{hint}", EXIT_INTERNAL)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time of the record (so several
    in-process runs, e.g. under CliRunner, never log into a closed stream)."""

    @property  # type: ignore[override]
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


def _dask_filter(level: int) -> Callable[[logging.LogRecord], bool]:
    """Dask sets its own loggers to INFO on import (a local scheduler runs in this
    process): its records below ``level`` are dropped."""
    def keep(record: logging.LogRecord) -> bool:
        return record.levelno >= level or not record.name.startswith(("distributed",
                                                                         "dask"))
    return keep


def configure_logging(verbose: int, quiet: int) -> None:
    level = max(logging.DEBUG, min(logging.WARNING - 10 * verbose + 10 * quiet,
                                   logging.CRITICAL))
    root = logging.getLogger()
    for h in [h for h in root.handlers if isinstance(h, _StderrHandler)]:
        root.removeHandler(h)
    handler = _StderrHandler()
    handler.addFilter(_dask_filter(level if verbose >= 2 else max(level, logging.WARNING)))
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    root.setLevel(level)
    logging.getLogger("reloc").setLevel(level)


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


class FiniteFloatRange(click.FloatRange):
    """``click.FloatRange`` that also rejects nan (which passes every range check)."""

    name = "float range"

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return rv


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} GiB"


@click.group(cls=RelocGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="reloc")
@click.option("-v", "--verbose", count=True, help="More log output (repeat for debug).")
@click.option("-q", "--quiet", count=True, help="Less output: no progress bars, errors only.")
@click.option("--debug", is_flag=True, is_eager=True, callback=_set_debug,
              help="Show the traceback of an error (also accepted after the subcommand).")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: int, debug: bool) -> None:
    """reloc: find where a camera is from one image, against an ORB map of a TUM RGB-D sequence."""
    configure_logging(verbose, quiet)
    if state.process_warning:
        logger.warning(state.process_warning)
        state.process_warning = None
    ctx.ensure_object(dict)
    ctx.obj["quiet"] = quiet > 0
    ctx.obj["debug"] = debug or state.debug


def _on_sigterm(signum, frame):  # pragma: no cover - exercised in a subprocess
    raise Terminated()


def main() -> None:
    """The ``reloc`` entry point (also ``python -m reloc``)."""
    # before anything imports faiss (nothing in reloc.cli does at import time): passive
    # OpenMP waits, so that faiss may search on every core (see reloc.core.process)
    state.process_warning = configure_process()
    # SIGTERM unwinds like Ctrl-C, so a build removes its partial map file
    with contextlib.suppress(ValueError, OSError, AttributeError):
        if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
            signal.signal(signal.SIGTERM, _on_sigterm)
    cli(prog_name="reloc")


# Commands register themselves on import.
from reloc.cli import commands, demo, evaluate, query, serve, track  # noqa: E402,F401
