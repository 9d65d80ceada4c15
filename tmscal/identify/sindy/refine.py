"""Simulation-error refinement of a sparse fit (the step the thesis lacked), and a stability check.

The sparse regression chooses the terms by fitting derivatives; a model that fits
derivatives well can still drift or diverge in free run. :func:`refine` keeps the chosen
terms and moves their coefficients to minimise the free-run error over **segments** of the
training cases: it is :func:`tmscal.identify.estimate.estimate` (the output-error estimator of
any model's parameters) applied to the model's parametric form, whose parameters are the
active state coefficients ``θ`` (:attr:`SindyModel.theta`); algebraic output equations and
inactive terms are kept as they are. The ridge pulls toward the sparse-fit coefficients ``θ₀``
in relative terms, ``ridge · Σ ((θ - θ₀)/|θ₀|)²``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from tmscal import metrics
from tmscal.errors import ConfigError
from tmscal.identify.estimate import Case, EstimateResult, estimate
from tmscal.identify.sindy.model import SindyModel
from tmscal.models.protocol import Model
from tmscal.models.simulate import SimulationResult, simulate
from tmscal.progress import Progress


@dataclass(kw_only=True)
class RefineResult(EstimateResult):
    """The outcome of :func:`refine`: the :class:`~tmscal.identify.estimate.EstimateResult` of
    the active state coefficients (``p`` is θ) and the refined model.

    Attributes
    ----------
    model : SindyModel
        The refined model (the sparse fit's terms, refined coefficients).
    """

    model: SindyModel

    @property
    def theta_before(self) -> np.ndarray:
        return self.p0

    @property
    def theta_after(self) -> np.ndarray:
        return self.p

    @property
    def theta_names(self) -> list[str]:
        return self.names

    @property
    def state_scale(self) -> np.ndarray:
        return self.scale


def refine(
    model: SindyModel,
    cases: Sequence[Case],
    *,
    segment_samples: int = 120,
    n_segments: int = 100,
    seed: int = 0,
    max_iter: int = 50,
    ridge: float = 0.0,
    bounds: tuple | None = None,
    state_scale=None,
    substeps: int | None = None,
    progress: Progress | None = None,
) -> RefineResult:
    """Refine the active state coefficients of ``model`` on segment free-run error
    (:func:`~tmscal.identify.estimate.estimate` of the model's parametric form, ``p = θ``).

    Parameters
    ----------
    model : SindyModel
        The sparse fit; its active masks are kept.
    cases : sequence of Case
        Training cases, one sample step for all.
    segment_samples : int
        ``L``, samples per segment including its start (``(L-1)·dt`` seconds simulated).
    n_segments : int
        Segments drawn (seeded) among all start samples; all of them if there are fewer.
    seed : int
    max_iter : int
        Residual evaluations allowed (least_squares ``max_nfev``).
    ridge : float
        Weight of ``Σ ((θ - θ₀)/|θ₀|)²`` against the mean squared scaled residual.
    bounds : (lower, upper), optional
        Bounds on θ, each a scalar or shape (n_theta,); θ₀ must lie within them.
    state_scale : array_like, shape (n_x,), optional
        Residual scale per state; the states' standard deviation over ``cases`` by default.
    substeps : int, optional
        RK4 sub-steps per sample; by default the fewest that keep every segment start's
        eigenvalues inside RK4's stability region at θ₀.
    progress : Progress, optional

    Returns
    -------
    RefineResult

    Raises
    ------
    ConfigError
        Bad settings, or no case as long as one segment.
    SolverError
        The sparse fit diverges on every drawn segment.
    """
    theta0 = model.theta
    if theta0.size == 0:
        raise ConfigError("refine: the model has no active state terms")
    pm = model.to_model(f"{model.meta.get('name', 'sindy')}_refine", parametric=True)
    res = estimate(pm, theta0, cases, bounds, segment_samples=segment_samples, n_segments=n_segments, seed=seed,
                   max_iter=max_iter, ridge=ridge, scale=state_scale, substeps=substeps, keep_jacobian=False,
                   progress=progress, what="refine")
    refined = model.with_theta(res.p)
    refined.meta.update({"refined": True, "refine_segments": int(len(res.segments)), "refine_segment_samples": res.segment_samples})
    fields = {f: getattr(res, f) for f in res.__dataclass_fields__}
    return RefineResult(**fields, model=refined)


# --- stability --------------------------------------------------------------------------------
@dataclass
class StabilityReport:
    """Free runs of a model over cases.

    Attributes
    ----------
    names : list of str
        Case names.
    results : list of SimulationResult
    rmse : ndarray, shape (n_cases, n_x)
        Free-run RMSE per case and state against the case's measured states; NaN where the
        run diverged.
    """

    names: list
    results: list
    rmse: np.ndarray

    @property
    def diverged(self) -> list[str]:
        """Names of the cases whose free run diverged (or failed)."""
        return [n for n, r in zip(self.names, self.results) if not r.success]

    @property
    def n_diverged(self) -> int:
        return len(self.diverged)

    @property
    def stable(self) -> bool:
        return self.n_diverged == 0


def check_stability(
    model: SindyModel | Model, cases: Sequence[Case], *, method: str = "auto", substeps: int | None = None
) -> StabilityReport:
    """Simulate ``model`` in free run over each case from its measured initial state, with its
    measured inputs and disturbances (:func:`tmscal.models.simulate.simulate`, whose guard stops
    a run that leaves the state bounds or becomes non-finite), and report which diverge."""
    m = model.to_model("free_run") if isinstance(model, SindyModel) else model
    results: list[SimulationResult] = []
    rmse = np.full((len(cases), m.nx), np.nan)
    for k, c in enumerate(cases):
        res = simulate(m, c.t, c.x[0], c.u, c.d, method=method, substeps=substeps)
        results.append(res)
        if res.success:
            rmse[k] = metrics.rmse(c.x, res.x)
    return StabilityReport(names=[c.name or str(k) for k, c in enumerate(cases)], results=results, rmse=rmse)
