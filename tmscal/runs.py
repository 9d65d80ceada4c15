"""Run directories and ``summary.json``: the contract for automation.

Every run writes ``<out>/<name>/<UTC-timestamp>/`` with ``index.html``, ``summary.json`` and
``artifacts/``, and points ``<out>/<name>/latest`` at it. ``<name>`` is the recipe's file stem,
or ``<command>-<dataset>`` for a command without a recipe. The directory is built under a
temporary name and renamed into place when complete.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from tmscal import __version__
from tmscal.data.atomic import write_json
from tmscal.document import Document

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
        """Write ``summary.json`` (and the document), render, rename into place, update ``latest``.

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
        if status not in STATUSES:
            raise ValueError(f"status {status!r} is not one of {STATUSES}")
        if self.document is not None:
            self.document.save(self.artifacts)
        write_json(self.tmp_dir / "summary.json", self.summary(status, message))
        if render is not None:
            render(self.tmp_dir)
        final = self.tmp_dir.parent / self.started
        n = 1
        while final.exists():
            final = self.tmp_dir.parent / f"{self.started}-{n}"
            n += 1
        os.replace(self.tmp_dir, final)
        point_latest(final)
        self.tmp_dir = final
        return final

    def abandon(self) -> None:
        if self.tmp_dir is not None and self.tmp_dir.exists():
            shutil.rmtree(self.tmp_dir, ignore_errors=True)


def point_latest(run_dir: Path) -> None:
    """Point ``<run_dir.parent>/latest`` at ``run_dir`` atomically (a relative symlink)."""
    link = run_dir.parent / "latest"
    tmp = run_dir.parent / f".latest.{os.getpid()}.tmp"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(run_dir.name, tmp)
    os.replace(tmp, link)


def start_run(command: str, *, name: str, out_root: str | Path = "reports", recipe: dict | None = None,
              dataset: dict | None = None, seed: int | None = None) -> Run:
    """Create the temporary run directory and return the :class:`Run`."""
    now = _dt.datetime.now(_dt.timezone.utc)
    started = now.strftime("%Y%m%dT%H%M%SZ")
    parent = Path(out_root) / name
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".{started}.tmp"
    (tmp / "artifacts").mkdir(parents=True)
    return Run(command=command, name=name, out_root=Path(out_root), recipe=recipe, dataset=dataset, seed=seed,
               started=started, t0=time.perf_counter(), tmp_dir=tmp)


def load_summary(run_dir: str | Path) -> dict:
    return json.loads((Path(run_dir) / "summary.json").read_text())
