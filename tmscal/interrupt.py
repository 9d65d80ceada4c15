"""Signals: SIGINT and SIGTERM become one exception that unwinds a run cleanly, and a
test-only hook that raises a signal at a chosen step.

The CLI installs :func:`handling_signals` around every command, so SIGINT (Ctrl-C) and
SIGTERM (``kill``, a batch system's time limit) both raise :class:`Interrupted`; everything
that writes (run directories, dataset temporaries, locks) cleans up on the way out, and the
CLI exits 130 or 143. Library callers keep Python's defaults (KeyboardInterrupt).

Test hook
---------
``TMSCAL_TEST_SIGNAL=SIG@K`` (``INT@3``, ``TERM@1``) sends this process signal ``SIG`` at its
``K``-th step. Steps are counted in one place, :func:`step`: every ``advance()`` of a progress
task (:func:`tmscal.progress.of` wraps every progress sink while the variable is set) and every
checkpoint of the run and store layers (a run started, a dataset staged, a run committed). Any
command that reports progress or writes a run is therefore covered without code of its own.
``TMSCAL_TEST_SIGNAL=list`` prints each step (``tmscal-step K: <what>``) to stderr, to choose K.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

TEST_SIGNAL_ENV = "TMSCAL_TEST_SIGNAL"
HANDLED = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived; a BaseException, so ``except Exception`` does not swallow it.

    Attributes
    ----------
    signum : int
    exit_code : int
        ``128 + signum``: 130 for SIGINT, 143 for SIGTERM.
    """

    def __init__(self, signum: int):
        self.signum = int(signum)
        self.exit_code = 128 + self.signum
        super().__init__(f"interrupted ({signal.Signals(self.signum).name})")


_state = {"raised": False, "steps": 0}


def _handler(signum, frame):
    if _state["raised"]:  # a second signal while unwinding: let the clean-up finish
        return
    _state["raised"] = True
    raise Interrupted(signum)


@contextlib.contextmanager
def handling_signals():
    """Within it, SIGINT and SIGTERM raise :class:`Interrupted` (once; repeats are ignored
    while the first unwinds). Outside the main thread it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in HANDLED}
    _state["raised"] = False
    for s in HANDLED:
        signal.signal(s, _handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _test_signal() -> tuple[str, int, int] | None:
    """The parsed ``TMSCAL_TEST_SIGNAL``: ``(mode, signum, k)``, or None when unset."""
    text = os.environ.get(TEST_SIGNAL_ENV, "").strip()
    if not text:
        return None
    if text == "list":
        return "list", 0, 0
    name, _, k = text.partition("@")
    name = name.upper().removeprefix("SIG")
    try:
        return "raise", int(signal.Signals[f"SIG{name}"]), int(k)
    except (KeyError, ValueError):
        raise ValueError(f"{TEST_SIGNAL_ENV}={text!r}: expected SIG@K such as TERM@3, or 'list'") from None


def hook_active() -> bool:
    """Whether the test hook is set (then every progress sink counts its steps)."""
    return bool(os.environ.get(TEST_SIGNAL_ENV, "").strip())


def step(what: str) -> None:
    """Count one step of work; with the test hook set, list it or send the signal at step K."""
    spec = _test_signal()
    if spec is None:
        return
    _state["steps"] += 1
    mode, signum, k = spec
    if mode == "list":
        print(f"tmscal-step {_state['steps']}: {what}", file=sys.stderr, flush=True)
    elif _state["steps"] == k:
        os.kill(os.getpid(), signum)


def reset_steps() -> None:
    """Start counting steps from zero (the CLI does this for each command)."""
    _state["steps"] = 0
