"""The ``tmscal`` command: one Typer app, and the one place that maps errors to exit codes.

Exit codes: 0 ok; 1 ran, but the recipe's acceptance thresholds were not met; 2 usage, config
or data error (message on stderr, no traceback unless ``--debug``); 3 solver or numerical
failure; 4 ran, but degraded (a warning that changes the result: see ``warnings`` in
summary.json); 130 interrupted.
"""

from __future__ import annotations

import sys
import traceback

import click
import typer

from tmscal import __version__
from tmscal.errors import TmscalError

EXIT_OK, EXIT_ACCEPTANCE, EXIT_USAGE, EXIT_SOLVER, EXIT_DEGRADED, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 130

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
    from tmscal.cli import datasets, datasets_make, engines, identify, ingest, quickstart, report, validate  # noqa: F401


def run(argv: list[str] | None = None) -> int:
    """Run the CLI on ``argv`` and return the exit code (never raises)."""
    _register()
    argv = list(sys.argv[1:] if argv is None else argv)
    _state["debug"] = "--debug" in argv
    try:
        result = app(args=argv, prog_name="tmscal", standalone_mode=False)
        return int(result or 0) if isinstance(result, int) else 0
    except TmscalError as exc:
        if _state["debug"]:
            traceback.print_exc()
        typer.echo(f"error: {exc}", err=True)
        return exc.exit_code
    except (click.exceptions.Exit, typer.Exit) as exc:
        return exc.exit_code
    except (click.exceptions.Abort, typer.Abort):
        typer.echo("interrupted", err=True)
        return EXIT_INTERRUPTED
    except (click.ClickException, typer.TyperException) as exc:
        # typer >= 0.29 raises its own copy of click's usage errors (TyperException)
        exc.show()
        return EXIT_USAGE
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        return EXIT_INTERRUPTED
    except Exception as exc:  # an unexpected failure is a bug; say so plainly
        if _state["debug"]:
            traceback.print_exc()
        typer.echo(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", err=True)
        return EXIT_SOLVER


def main() -> None:
    sys.exit(run())
