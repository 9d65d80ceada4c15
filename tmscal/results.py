"""Result objects: every fit and solve returns one.

IPOPT's own ``return_status`` is kept verbatim; ``Solved_To_Acceptable_Level`` is a success,
but it is counted apart from ``Solve_Succeeded`` (see :class:`SolverTally`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

IPOPT_SUCCESS = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})


@dataclass
class SolveResult:
    """The outcome of one fit or solve.

    Attributes
    ----------
    success : bool
    status : str
        The solver's raw status string (IPOPT ``return_status``, a QP solver's status,
        ``"diverged"`` for a simulation, ...).
    iterations : int
    wall_s : float
    message : str
    """

    success: bool
    status: str
    iterations: int = 0
    wall_s: float = 0.0
    message: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SolverTally:
    """Counts of solver outcomes over a sweep or a closed loop, keyed by raw status."""

    counts: Counter = field(default_factory=Counter)
    wall_s: float = 0.0
    failures: list[tuple[float, str]] = field(default_factory=list)

    def add(self, result: SolveResult, t: float | None = None) -> None:
        self.counts[result.status] += 1
        self.wall_s += result.wall_s
        if not result.success:
            self.failures.append((t, result.status))

    @property
    def n_solved(self) -> int:
        return self.counts.get("Solve_Succeeded", 0)

    @property
    def n_acceptable(self) -> int:
        return self.counts.get("Solved_To_Acceptable_Level", 0)

    @property
    def n_failed(self) -> int:
        return len(self.failures)

    def to_dict(self) -> dict:
        return {
            "counts": dict(self.counts),
            "n_total": sum(self.counts.values()),
            "n_failed": self.n_failed,
            "n_acceptable": self.n_acceptable,
            "wall_s": self.wall_s,
            "failures": [{"t": t, "status": s} for t, s in self.failures],
        }
