"""The ``tmscal`` command: one Typer app, and the one place that maps errors to exit codes.

Exit codes: 0 ok; 1 ran, but the recipe's acceptance thresholds were not met; 2 usage, config
or data error (message on stderr, no traceback unless ``--debug``); 3 solver or numerical
failure; 4 ran, but degraded (a warning that changes the result: see ``warnings`` in
summary.json); 5 internal error (an unexpected exception: a bug in tmscal); 130 interrupted by
SIGINT, 143 by SIGTERM (both clean up first: see :mod:`tmscal.interrupt`).
"""

from __future__ import annotations

import errno
import sys
import traceback

import click
import typer

from tmscal import __version__
from tmscal import interrupt
from tmscal.errors import TmscalError
from tmscal.text import one_line

EXIT_OK, EXIT_ACCEPTANCE, EXIT_USAGE, EXIT_SOLVER, EXIT_DEGRADED, EXIT_INTERNAL = 0, 1, 2, 3, 4, 5
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143

app = typer.Typer(
    name="tmscal",
    help="Thermal-management-system workbench: ingest logs, identify models, calibrate and validate controllers.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
datasets_app = typer.Typer(help="List, show and make datasets.", no_args_is_help=True)
app.add_typer(datasets_app, name="datasets")

_state = {"debug": False}


def _version(value: bool):
    if value:
        typer.echo(f"tmscal {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks of errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
):
    _state["debug"] = debug


def _register() -> None:
    # Each command module adds itself to `app` / `datasets_app` on import.
    from tmscal.cli import assess_ocp, calibrate, datasets, datasets_make, engines, identify, ingest, quickstart, report, validate  # noqa: F401


def run(argv: list[str] | None = None) -> int:
    """Run the CLI on ``argv`` and return the exit code (never raises)."""
    _register()
    argv = list(sys.argv[1:] if argv is None else argv)
    outer = _state.get("depth", 0) == 0  # quickstart runs commands through run() too
    if outer:
        _state["debug"] = "--debug" in argv
        interrupt.reset_steps()
    _state["depth"] = _state.get("depth", 0) + 1
    try:
        if not outer:
            return _run(argv)
        with interrupt.handling_signals():
            return _run(argv)
    except interrupt.Interrupted as exc:  # a signal during the clean-up of another failure
        if not outer:
            raise
        _error("interrupted")
        return exc.exit_code
    finally:
        _state["depth"] -= 1


def _error(message: str) -> None:
    typer.echo(one_line(message), err=True)


def _run(argv: list[str]) -> int:
    try:
        result = app(args=argv, prog_name="tmscal", standalone_mode=False)
        return int(result or 0) if isinstance(result, int) else 0
    except TmscalError as exc:
        if _state["debug"]:
            traceback.print_exc()
        _error(f"error: {exc}")
        return exc.exit_code
    except interrupt.Interrupted as exc:
        if _state["depth"] > 1:  # a command inside another (quickstart): the signal stops the outer one too
            raise
        _error("interrupted")
        return exc.exit_code
    except (click.exceptions.Exit, typer.Exit) as exc:
        if exc.exit_code == EXIT_INTERRUPTED:  # typer's translation of a KeyboardInterrupt
            _error("interrupted")
        return exc.exit_code
    except (click.exceptions.Abort, typer.Abort, KeyboardInterrupt):
        _error("interrupted")
        return EXIT_INTERRUPTED
    except (click.ClickException, typer.TyperException) as exc:
        # typer >= 0.29 raises its own copy of click's usage errors (TyperException)
        exc.show()
        return EXIT_USAGE
    except OSError as exc:
        machine = exc.errno in _MACHINE_ERRNOS or (exc.filename is not None and exc.errno not in _BUG_ERRNOS)
        if not machine:
            return _internal(exc)
        # the machine, not the input or tmscal: a full disk, a read-only or unreadable place
        if _state["debug"]:
            traceback.print_exc()
        where = "" if exc.filename is None else f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 else "") + ": "
        _error(f"error: {where}{exc.strerror or exc}")
        return EXIT_USAGE
    except Exception as exc:  # an unexpected failure is a bug; say so plainly
        return _internal(exc)


_MACHINE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EMFILE, errno.ENFILE}
"""OSErrors that are the machine's state (a full disk, no permission), whatever file they name."""
_BUG_ERRNOS = {None, errno.EBADF, errno.EINVAL, errno.EFAULT}
"""OSErrors that mean tmscal misused a file."""


def _internal(exc: Exception) -> int:
    if _state["debug"]:
        traceback.print_exc()
    _error(f"internal error (a bug in tmscal): {type(exc).__name__}: {exc} (rerun with --debug for the traceback, and report it)")
    return EXIT_INTERNAL


def main() -> None:
    sys.exit(run())
