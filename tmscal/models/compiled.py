"""CasADi functions compiled to C once and cached on disk by the content of their code.

An SX function evaluates in CasADi's virtual machine at about 7 ns per instruction; the same
function compiled with ``gcc -O1`` runs about 13x faster. The per-interval Hessian of an OCP on
an identified BEV model has ~130 000 instructions, so the difference is the difference between
minutes and seconds per solve, but compiling it takes tens of seconds. Hence a cache: the C code
CasADi generates is hashed (with the compiler and flags), and the shared library is built once
per hash and reused by every later run, process and worker.

The cache lives in ``$TMSCAL_CACHE`` or ``~/.cache/tmscal``, under ``casadi-<version>/``. A library
is written under a temporary name and renamed into place, so concurrent builders never see half
a file. Without a C compiler, :func:`compile_functions` returns ``None`` for each and says why.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

CACHE_ENV = "TMSCAL_CACHE"
DEFAULT_FLAGS = ("-O1",)
"""``-O1``: 13x the virtual machine's speed for the OCP Hessian; ``-O2`` compiles 3x longer for ~5 % more."""


def cache_dir() -> Path:
    """``$TMSCAL_CACHE``, else ``~/.cache/tmscal``, with a folder per CasADi version."""
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "tmscal")
    return root / f"casadi-{ca.__version__}"


def compiler() -> str | None:
    """The C compiler: ``$CC``, else ``gcc``, else ``cc``; None when there is none."""
    for name in (os.environ.get("CC"), "gcc", "cc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def jit_options(flags=DEFAULT_FLAGS) -> dict:
    """Options of a :class:`casadi.Function` compiled at construction (``jit``) by the shell
    compiler, with its C source and objects in ``<tmp>/tmscal-jit/``: CasADi writes them to the
    working directory otherwise, and a process killed before it unloads them leaves them there."""
    where = Path(tempfile.gettempdir()) / "tmscal-jit"
    where.mkdir(parents=True, exist_ok=True)
    return {"jit": True, "compiler": "shell",
            "jit_options": {"flags": list(flags), "verbose": False, "directory": f"{where}{os.sep}"}}


@dataclass
class CompileReport:
    """What :func:`compile_functions` did: per function, ``"cached"`` or ``"compiled"``, and the time."""

    status: dict
    wall_s: float
    reason: str = ""

    def to_dict(self) -> dict:
        return {"status": dict(self.status), "wall_s": self.wall_s, "reason": self.reason}


def _source(fn: ca.Function) -> str:
    cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    cg.add(fn)
    return cg.dump()


def compile_functions(fns: dict[str, ca.Function], *, flags=DEFAULT_FLAGS) -> tuple[dict, CompileReport]:
    """Each function compiled (in parallel, one compiler process each) or taken from the cache.

    Parameters
    ----------
    fns : dict of str to casadi.Function
        SX functions (names must be distinct: the library exports each by its name).
    flags : sequence of str

    Returns
    -------
    dict of str to casadi.Function or None
        The compiled functions (:func:`casadi.external`, derivatives by finite differences), or None for all when there is no
        compiler or a compilation failed (the report says why).
    CompileReport
    """
    t0 = time.perf_counter()
    cc = compiler()
    if cc is None:
        return {k: None for k in fns}, CompileReport({}, 0.0, "no C compiler found ($CC, gcc, cc): the functions run in CasADi's virtual machine")
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    jobs, paths, status = {}, {}, {}
    for key, fn in fns.items():
        src = _source(fn)
        digest = hashlib.sha256("\0".join([src, cc, *flags]).encode()).hexdigest()[:20]
        so = root / f"{fn.name()}-{digest}.so"
        paths[key] = so
        if so.is_file():
            status[key] = "cached"
            continue
        tmpdir = Path(tempfile.mkdtemp(prefix="tmscal-cc-", dir=root))
        c_file = tmpdir / f"{fn.name()}.c"
        c_file.write_text(src)
        out = tmpdir / so.name
        jobs[key] = (subprocess.Popen([cc, "-shared", "-fPIC", *flags, "-o", str(out), str(c_file)],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), out, tmpdir, so)
    failed = ""
    for key, (proc, out, tmpdir, so) in jobs.items():
        _, err = proc.communicate()
        if proc.returncode == 0 and out.is_file():
            os.replace(out, so)
            status[key] = "compiled"
        else:
            failed = failed or f"{cc} failed on {fns[key].name()}: {err.strip()[:300]}"
        shutil.rmtree(tmpdir, ignore_errors=True)
    wall = time.perf_counter() - t0
    if failed:
        return {k: None for k in fns}, CompileReport(status, wall, failed + "; the functions run in CasADi's virtual machine")
    # a compiled function has no derivatives; should CasADi ask for one (it builds the NLP's
    # gradient for its multiplier bookkeeping), finite differences answer
    loaded = {key: ca.external(fns[key].name(), str(paths[key]), {"enable_fd": True}) for key in fns}
    how = ", ".join(f"{fns[k].name()} {status[k]}" for k in fns)
    return loaded, CompileReport(status, wall, f"compiled with {Path(cc).name} {' '.join(flags)} ({how}; cache {root})")
