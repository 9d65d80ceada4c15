"""The exceptions of tmscal and the exit code each one maps to.

The CLI maps these in one place (:mod:`tmscal.cli.main`); the library only raises them.
They subclass builtins, as python-control does, so callers may catch ``ValueError``.
"""

from __future__ import annotations


class TmscalError(Exception):
    """Base class of every error tmscal raises on purpose."""

    exit_code = 2


class DataError(TmscalError, ValueError):
    """Bad input data: a file, column or row that is not what was expected.

    Parameters
    ----------
    message : str
        What was expected and what was found.
    file, column, row : optional
        Where: the source file, the column name and the 1-based row (as a text editor
        counts lines, header included) of the offending cell.
    """

    def __init__(self, message: str, *, file=None, column=None, row=None):
        self.file, self.column, self.row = file, column, row
        where = []
        if file is not None:
            where.append(f"file {file}")
        if column is not None:
            where.append(f"column {column!r}")
        if row is not None:
            where.append(f"row {row}")
        super().__init__(f"{', '.join(where)}: {message}" if where else message)


class UnitError(DataError):
    """A unit outside the allow-list, or of the wrong quantity for its channel."""


class ConfigError(TmscalError, ValueError):
    """A bad recipe, channel map, option or override."""


class ArtifactError(TmscalError, ValueError):
    """An artifact that does not match its schema (missing key, wrong shape, NaN, newer version)."""


class ExistsError(TmscalError, FileExistsError):
    """A write would replace something that exists, and ``--force`` was not given."""


class NotFoundError(TmscalError, FileNotFoundError):
    """A dataset, recipe or run directory that does not exist."""


class SolverError(TmscalError, RuntimeError):
    """A solver or numerical failure that the run cannot recover from."""

    exit_code = 3
