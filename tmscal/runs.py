"""Run directories and ``summary.json``: the contract for automation.

Every run writes ``<out>/<name>/<UTC-timestamp>/`` with ``index.html``, ``summary.json`` and
``artifacts/``, and points ``<out>/<name>/latest`` at it. ``<name>`` is the recipe's file stem,
or ``<command>-<dataset>`` for a command without a recipe (checked by
:func:`tmscal.paths.check_name`). The directory is built under a temporary name unique to the
process (``.<timestamp>.<pid>-<random>.tmp``) and renamed into place when complete: to
``<timestamp>``, or ``<timestamp>-1``, ``-2``, ... when a run of the same second took it first.
A temporary left by a process that was killed (SIGKILL, a power cut) is removed by the next
run of the same name on the same host.
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import math
import os
import secrets
import shlex
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from tmscal import __version__, interrupt
from tmscal.data.atomic import write_json
from tmscal.document import Document
from tmscal.errors import ArtifactError, NotFoundError
from tmscal.paths import check_name

KEY_PACKAGES = ("numpy", "scipy", "pandas", "pyarrow", "pysindy", "scikit-learn", "casadi", "matplotlib", "pydantic")
STATUSES = ("ok", "acceptance_failed", "degraded", "error")
"""``degraded``: the run finished, but something it was asked for failed, was skipped or was
replaced by a fallback (a :class:`RunWarning` with ``degrades=True``); see ``warnings``."""


@dataclass(frozen=True)
class RunWarning:
    """Something a run met that the user must know of.

    Attributes
    ----------
    code : str
        A stable machine-readable name (``selected_model_diverged``, ``refinement_failed``, ...).
    message : str
        One line for the user: what happened, where, and what it means for the result.
    degrades : bool
        True when it changes what the user gets (a diverged model, a failed or skipped step, a
        fallback): the run's status is then ``degraded`` instead of ``ok``.
    """

    code: str
    message: str
    degrades: bool = True

    def to_dict(self) -> dict:
        return {"code": self.code, "message": self.message, "degrades": self.degrades}



def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in KEY_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def recipe_info(path: str | Path) -> dict:
    """``{name, path, sha256, text}`` of a recipe file."""
    path = Path(path)
    data = path.read_bytes()
    return {
        "name": path.stem,
        "path": str(path.resolve()),
        "sha256": hashlib.sha256(data).hexdigest(),
        "text": data.decode("utf-8", errors="replace"),
    }


def jsonable(obj):
    """``obj`` with numpy scalars and arrays made plain; non-finite floats become None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


@dataclass
class Run:
    """One run in progress: its directory, provenance and outcome.

    Use :func:`start_run`, fill :attr:`metrics` and :attr:`document`, save artifacts into
    :attr:`artifacts`, then call :meth:`finish`.
    """

    command: str
    name: str
    out_root: Path
    recipe: dict | None = None
    dataset: dict | None = None
    seed: int | None = None
    started: str = ""
    t0: float = 0.0
    tmp_dir: Path | None = None
    metrics: dict = field(default_factory=dict)
    document: Document | None = None
    extra: dict = field(default_factory=dict)
    warnings: list[RunWarning] = field(default_factory=list)
    created: list[Path] = field(default_factory=list)
    """Directories :func:`start_run` created (the run's parent, the reports root), innermost first."""

    @property
    def artifacts(self) -> Path:
        return self.tmp_dir / "artifacts"

    def summary(self, status: str, message: str = "") -> dict:
        return jsonable(
            {
                "command": self.command,
                "recipe": self.recipe,
                "dataset": self.dataset,
                "tmscal_version": __version__,
                "versions": package_versions(),
                "seed": self.seed,
                "started": self.started,
                "wall_s": time.perf_counter() - self.t0,
                "command_line": shlex.join(["tmscal", *sys.argv[1:]]) if sys.argv else "tmscal",
                "status": status,
                "message": message,
                "warnings": [w.to_dict() for w in self.warnings],
                "n_warnings": len(self.warnings),
                "metrics": self.metrics,
                **self.extra,
            }
        )

    def finish(self, status: str, message: str = "", render=None) -> Path:
        """:meth:`prepare` then :meth:`commit`: the finished run directory.

        Parameters
        ----------
        status : {"ok", "acceptance_failed", "degraded", "error"}
        render : callable(run_dir) or None
            Writes ``index.html`` from the run's files (the CLI passes the report renderer).

        Returns
        -------
        Path
            The final run directory.
        """
        self.prepare(status, message, render)
        return self.commit()

    def prepare(self, status: str, message: str = "", render=None) -> None:
        """Write ``summary.json`` (and the document) and render, still under the temporary name."""
        if status not in STATUSES:
            raise ValueError(f"status {status!r} is not one of {STATUSES}")
        if self.document is not None:
            self.document.save(self.artifacts)
        write_json(self.tmp_dir / "summary.json", self.summary(status, message))
        if render is not None:
            render(self.tmp_dir)

    def commit(self) -> Path:
        """Rename the prepared directory into place (the first free of ``<started>``,
        ``<started>-1``, ...) and point ``latest`` at it; returns the final directory."""
        interrupt.step(f"commit run {self.name}")
        (self.tmp_dir / OWNER_FILE).unlink(missing_ok=True)
        n = 0
        while True:
            final = self.tmp_dir.parent / (self.started if n == 0 else f"{self.started}-{n}")
            n += 1
            if final.exists() or final.is_symlink():
                continue
            try:
                os.rename(self.tmp_dir, final)  # never onto a run that exists: they are not empty
                break
            except OSError as exc:
                if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
        point_latest(final)
        self.tmp_dir = final
        return final

    def abandon(self) -> None:
        """Remove the unfinished run, and the directories made for it if they are empty now."""
        if self.tmp_dir is not None and self.tmp_dir.name.endswith(".tmp") and self.tmp_dir.exists():
            shutil.rmtree(self.tmp_dir, ignore_errors=True)
        for d in self.created:
            try:
                d.rmdir()
            except OSError:  # not empty: another run is there, or was meanwhile
                break


def point_latest(run_dir: Path) -> None:
    """Point ``<run_dir.parent>/latest`` at ``run_dir`` atomically (a relative symlink)."""
    link = run_dir.parent / "latest"
    tmp = run_dir.parent / f".latest.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    os.symlink(run_dir.name, tmp)
    os.replace(tmp, link)


OWNER_FILE = ".owner"
"""In a temporary run directory: ``{"host", "pid"}`` of the process building it."""


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temporaries(parent: Path) -> list[Path]:
    """Remove temporary run directories in ``parent`` left by dead processes of this host."""
    removed = []
    host = socket.gethostname()
    for tmp in parent.glob(".*.tmp"):
        try:
            owner = json.loads((tmp / OWNER_FILE).read_text())
            stale = owner["host"] == host and not pid_alive(int(owner["pid"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue  # not ours to judge (no or unreadable owner file)
        if stale:
            shutil.rmtree(tmp, ignore_errors=True)
            removed.append(tmp)
    for link in parent.glob(".latest.*.tmp"):
        with_pid = link.name.split(".")
        if len(with_pid) > 2 and with_pid[2].isdigit() and not pid_alive(int(with_pid[2])):
            link.unlink(missing_ok=True)
    return removed


def start_run(command: str, *, name: str, out_root: str | Path = "reports", recipe: dict | None = None,
              dataset: dict | None = None, seed: int | None = None) -> Run:
    """Create the temporary run directory and return the :class:`Run`.

    Raises
    ------
    ConfigError
        ``name`` is not allowed as a directory name (:func:`tmscal.paths.check_name`).
    """
    check_name(name, "run name")
    now = _dt.datetime.now(_dt.timezone.utc)
    started = now.strftime("%Y%m%dT%H%M%SZ")
    parent = Path(out_root) / name
    created = [d for d in (parent, Path(out_root)) if not d.exists()]
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(parent)
    tmp = parent / f".{started}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    run = Run(command=command, name=name, out_root=Path(out_root), recipe=recipe, dataset=dataset, seed=seed,
              started=started, t0=time.perf_counter(), tmp_dir=tmp, created=created)
    try:
        (tmp / "artifacts").mkdir(parents=True)
        (tmp / OWNER_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid()}))
        interrupt.step(f"start run {name}")
    except BaseException:
        run.abandon()
        raise
    return run


SUMMARY_TYPES = {
    "command": (str,), "recipe": (dict, type(None)), "dataset": (dict, type(None)), "status": (str,),
    "message": (str,), "metrics": (dict,), "warnings": (list,), "acceptance": (list,), "versions": (dict,),
    "started": (str,), "wall_s": (int, float, type(None)), "command_line": (str,), "seed": (int, type(None)),
    "recipe_resolved": (dict,), "tmscal_version": (str,), "n_warnings": (int,), "store_path": (str,),
}


def load_summary(run_dir: str | Path) -> dict:
    """A run's ``summary.json``, checked: an object whose known keys have their types.

    Raises
    ------
    NotFoundError
        No ``summary.json``: not a run directory.
    ArtifactError
        Not JSON, not an object, or a key of the wrong type, naming the file and the key.
    """
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        raise NotFoundError(f"{run_dir}: no summary.json, so this is not a run directory (reports/<name>/<timestamp>/)")
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{path}: cannot read the run summary ({exc})") from None
    if not isinstance(summary, dict):
        raise ArtifactError(f"{path}: expected a JSON object, found {type(summary).__name__}")
    for key, types in SUMMARY_TYPES.items():
        if key in summary and not (isinstance(summary[key], types) and not (isinstance(summary[key], bool) and bool not in types)):
            raise ArtifactError(
                f"{path}: key {key!r} is {type(summary[key]).__name__} {str(summary[key])[:40]!r}, expected "
                + " or ".join("null" if t is type(None) else {dict: "an object", list: "a list", str: "a string",
                                                               int: "a number", float: "a number"}[t] for t in types)
            )
    for key in ("warnings", "acceptance"):
        bad = next((i for i, v in enumerate(summary.get(key) or []) if not isinstance(v, dict)), None)
        if bad is not None:
            raise ArtifactError(f"{path}: key {key!r} item {bad} is not an object")
    return summary
