"""do-mpc as a tmscal controller, for the benchmarks that run it beside ours (bench_mpc, bench_hetv_mpc).

:class:`DoMPC` gives do-mpc's MPC the same estimate, preview and fallback as tmscal's
controllers: it is a :class:`~tmscal.control.predictive.PredictiveController` whose one mode is
solved by do-mpc's ``make_step``. A benchmark's subclass states only its problem: the model's
right-hand side and the stage cost (:meth:`DoMPC.problem`), and what the time-varying parameters
hold at each step of the horizon (:meth:`DoMPC.fill`).
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from tmscal.control.predictive import PredictiveController
from tmscal.results import SolveResult


class DoMPC(PredictiveController):
    """do-mpc's MPC of one mode, with ``move_weight`` on the moves of inputs normalised by their range."""

    name = "do-mpc"

    def __init__(self, objective, steps, modes, *, move_weight, **kw):
        super().__init__(objective, steps, modes, **kw)
        self.move_weight = move_weight

    def prepare(self, index, mode):
        pass

    def problem(self, do_mpc, obs) -> tuple:
        """The subclass's problem at the first observation ``obs``.

        Returns
        -------
        model : do_mpc.model.Model
            Set up, with ``_x`` ``x`` (n_x,), ``_u`` ``u`` (n_u,) and the time-varying parameters
            :meth:`fill` sets.
        lterm, mterm : casadi.SX
            The stage and terminal cost over the model's symbols after its setup.
        """
        raise NotImplementedError

    def fill(self, tvp, k: int) -> None:
        """Set the time-varying parameters of horizon step ``k`` (0..N) in ``tvp`` from the preview."""
        raise NotImplementedError

    def input_span(self, m) -> np.ndarray:
        """Each of ``m``'s inputs' range, shape (n_u,)."""
        sig = self.signals_
        return np.array([sig.u_upper[sig.inputs.index(n)] - sig.u_lower[sig.inputs.index(n)] for n in m.input_names])

    def start(self, obs):
        super().start(obs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc

        mode, est = self.modes_[0], self.estimators_[0]
        model, lterm, mterm = self.problem(do_mpc, obs)
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = self.horizon_steps
        mpc.settings.t_step = self.dt_
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        mpc.set_objective(lterm=lterm, mterm=mterm)
        mpc.set_rterm(u=np.full(mode.model.nu, float(self.move_weight)) / self.input_span(mode.model) ** 2)
        mpc.bounds["lower", "_u", "u"] = mode.u_lower
        mpc.bounds["upper", "_u", "u"] = mode.u_upper
        tvp = mpc.get_tvp_template()

        def tvp_fun(t_now):
            for k in range(self.horizon_steps + 1):
                self.fill(tvp, k)
            return tvp

        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        mpc.x0 = est.x_
        mpc.u0 = est.u_of(self.u_last_)
        mpc.set_initial_guess()
        self.mpc = mpc

    def make_step(self, x0: np.ndarray) -> tuple:
        """do-mpc's step from state ``x0``: ``(plan (1, n_u) or (0, n_u), objective 0 or inf, SolveResult)``."""
        t0 = time.perf_counter()
        u = np.asarray(self.mpc.make_step(np.asarray(x0, float).reshape(-1, 1))).ravel()
        stats = self.mpc.solver_stats
        status, ok = str(stats.get("return_status", "unknown")), bool(stats.get("success", False))
        result = SolveResult(ok, status, int(stats.get("iter_count", 0)), time.perf_counter() - t0)
        return (u[None, :], 0.0, result) if ok else (np.zeros((0, len(u))), np.inf, result)
