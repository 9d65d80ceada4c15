"""One closed loop for every plant × controller × cycle.

Each sample ``k``: the plant's outputs are measured (with seeded noise), the controller maps
an :class:`~tmscal.control.base.Observation` (measurement, measured disturbances, references,
and their preview over the controller's horizon) to an input, the input is saturated to the
plant's bounds and held while the plant is simulated to the next sample, and the controller is
told what was applied. A controller step that fails (status not a success, or an exception)
is replaced by the controller's fallback, counted with its time, and the loop goes on. A plant
that leaves its state bounds stops the loop with ``status="diverged"``.

The plant is the "real system"; the controller gets its own prediction model (``model``),
which may be an identified one with other states: the two meet only through the names of
inputs, measured outputs and disturbances (:class:`~tmscal.control.base.LoopSignals`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tmscal.control.base import Controller, LoopSignals, Observation
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model
from tmscal.models.simulate import choose_substeps, eigenvalues, step_function
from tmscal.progress import Progress, of
from tmscal.results import SolveResult, SolverTally


@dataclass
class Cycle:
    """What the loop is driven by: sample times, measured disturbances and references.

    Attributes
    ----------
    name : str
    t : ndarray, shape (n_t,)
        Uniform sample times, s.
    d : ndarray, shape (n_t, n_d)
        Disturbances in the plant's disturbance order.
    r : ndarray, shape (n_t, n_r)
        References, one column per entry of ``reference_names``.
    reference_names : list of str
        The plant outputs the references are for.
    """

    name: str
    t: np.ndarray
    d: np.ndarray
    r: np.ndarray
    reference_names: list[str]

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    def preview(self, k: int, steps: int, ahead: bool) -> tuple[np.ndarray, np.ndarray]:
        """Disturbances and references a controller expects over ``steps`` samples from ``k``.

        Returns
        -------
        d : ndarray, shape (steps, n_d)
        r : ndarray, shape (steps, n_r)
            With ``ahead`` the cycle's rows ``k … k+steps−1`` (the last row held past the end);
            without, row ``k`` repeated: a controller that knows only the present assumes it lasts.
        """
        n = len(self.t)
        rows = np.minimum(np.arange(k, k + steps), n - 1) if ahead else np.full(steps, k)
        return self.d[rows], self.r[rows]


@dataclass
class ClosedLoopResult:
    """What one closed-loop run recorded.

    Attributes
    ----------
    t : ndarray, shape (n,)
    x : ndarray, shape (n, n_x)
        Plant states at each sample.
    y : ndarray, shape (n, n_y)
        Measured outputs (with noise) the controller saw.
    u : ndarray, shape (n, n_u)
        Inputs applied over ``[t_k, t_k+1)``.
    d, r : ndarray
        Disturbances and references of the cycle at each sample.
    controller_s : ndarray, shape (n,)
        Wall time of each controller step (its solve, estimation and fallback together).
    setup_s : float
        Wall time of the controller's setup on the first sample (solver builds), not in ``controller_s``.
    results : list of SolveResult
        Each controller step's result.
    fallback : ndarray of bool, shape (n,)
        Samples where the fallback acted.
    tally : SolverTally
    status : str
        ``"ok"`` or ``"diverged"`` (the plant left its bounds; arrays end there).
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    r: np.ndarray
    controller_s: np.ndarray
    results: list[SolveResult]
    fallback: np.ndarray
    tally: SolverTally = field(default_factory=SolverTally)
    status: str = "ok"
    message: str = ""
    wall_s: float = 0.0
    state_names: list = field(default_factory=list)
    output_names: list = field(default_factory=list)
    input_names: list = field(default_factory=list)
    controller_info: dict = field(default_factory=dict)
    setup_s: float = 0.0


def run_closed_loop(
    plant: Model,
    controller: Controller,
    cycle: Cycle,
    x0,
    u0,
    *,
    model: Model | None = None,
    noise_std=None,
    seed: int = 0,
    progress: Progress | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` on ``plant`` over ``cycle``.

    Parameters
    ----------
    plant : Model
        The "real system", simulated between samples.
    controller : Controller
    cycle : Cycle
    x0 : array_like, shape (n_x,)
    u0 : array_like, shape (n_u,)
        The input before the first step (the fallback's first hold value).
    model : Model, optional
        The model the controller is given; default the plant's (a model-based controller on an
        identified model gets that model here).
    noise_std : array_like, shape (n_y,), optional
        Standard deviation of the measurement noise per output.
    seed : int
    progress : Progress, optional
    """
    t0_wall = time.perf_counter()
    if cycle.d.shape != (len(cycle.t), plant.nd):
        raise ConfigError(f"cycle {cycle.name!r}: d has shape {cycle.d.shape}, the plant needs ({len(cycle.t)}, {plant.nd})")
    dt = cycle.dt
    x = np.asarray(x0, dtype=float).reshape(plant.nx)
    u_prev = np.asarray(u0, dtype=float).reshape(plant.nu)
    u_lo, u_hi = plant.bounds("inputs")
    x_lo, x_hi = plant.bounds("states")
    rng = np.random.default_rng(seed)
    noise = np.zeros(plant.ny) if noise_std is None else np.asarray(noise_std, dtype=float).reshape(plant.ny)
    # the start point's eigenvalues, but never fewer sub-steps than the plant's author states are
    # stable over its range (faster flows later in the cycle would otherwise destabilise RK4)
    substeps = max(choose_substeps(eigenvalues(plant, x, u_prev, cycle.d[0]), dt), int(plant.meta.get("substeps", 1)))
    advance = step_function(plant, dt, substeps)
    signals = LoopSignals.of_plant(plant, cycle.reference_names)
    controller.reset(model if model is not None else plant, dt, u_prev, signals)
    steps = max(1, int(controller.preview_steps))

    n = len(cycle.t)
    X = np.empty((n, plant.nx))
    Y = np.empty((n, plant.ny))
    Uu = np.empty((n, plant.nu))
    ctrl_s = np.zeros(n)
    fell_back = np.zeros(n, dtype=bool)
    results: list[SolveResult] = []
    tally = SolverTally()
    status, message, k_end = "ok", "", n
    setup_s = 0.0
    with of(progress).task(f"closed loop {controller.name} on {cycle.name}", total=n) as advance_bar:
        for k in range(n):
            tk, dk, rk = float(cycle.t[k]), cycle.d[k], cycle.r[k]
            yk = plant.output(x, u_prev, dk) + noise * rng.standard_normal(plant.ny)
            d_ahead, r_ahead = cycle.preview(k, steps, controller.preview)
            obs = Observation(k, tk, yk, dk, rk, d_ahead, r_ahead, x.copy() if controller.needs_plant_state else None)
            if k == 0:
                s0 = time.perf_counter()
                controller.start(obs)
                setup_s = time.perf_counter() - s0
            c0 = time.perf_counter()
            try:
                step = controller.step(obs)
                res, uk = step.result, np.asarray(step.u, dtype=float).reshape(plant.nu)
                if not np.all(np.isfinite(uk)):
                    res = SolveResult(False, "non_finite_input", res.iterations, res.wall_s, f"controller returned {uk}")
            except Exception as exc:  # a controller bug or solver crash must not stop the loop
                res = SolveResult(False, f"exception:{type(exc).__name__}", 0, time.perf_counter() - c0, str(exc))
            if not res.success:
                uk = np.asarray(controller.fallback(obs), dtype=float).reshape(plant.nu)
                fell_back[k] = True
            uk = np.clip(uk, u_lo, u_hi)
            controller.applied(uk, obs)
            ctrl_s[k] = time.perf_counter() - c0
            results.append(res)
            tally.add(res, tk)
            X[k], Y[k], Uu[k] = x, yk, uk
            x = np.asarray(advance(x, uk, dk, plant.p)).reshape(-1)
            u_prev = uk
            advance_bar(1)
            bad = ~np.isfinite(x) | (x < x_lo) | (x > x_hi)
            if bad.any() and k + 1 < n:
                i = int(np.flatnonzero(bad)[0])
                status = "diverged"
                message = f"plant state {plant.state_names[i]!r} left its bounds at t = {cycle.t[k + 1]:g} s (value {x[i]:g})"
                k_end = k + 1
                break
    sl = slice(0, k_end)
    return ClosedLoopResult(
        t=cycle.t[sl], x=X[sl], y=Y[sl], u=Uu[sl], d=cycle.d[sl], r=cycle.r[sl], controller_s=ctrl_s[sl],
        results=results, fallback=fell_back[sl], tally=tally, status=status, message=message,
        wall_s=time.perf_counter() - t0_wall, state_names=plant.state_names, output_names=plant.output_names,
        input_names=plant.input_names, controller_info=controller.info(), setup_s=setup_s,
    )
