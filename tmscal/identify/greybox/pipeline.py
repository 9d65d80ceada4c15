"""``tmscal identify`` with ``kind = "greybox"``: the two-step identification of the dyno TMS, then validation.

Steps (each timed; a failure is a warning that degrades the run, and the step's starting values
stand in so that the rest still runs):

1. steady-state detection on the steady campaign (:mod:`.steady`);
2. loop flows per engine speed ``k_W`` (least squares through the origin);
3. per loop: exchanger conductances (14)–(17) and the invariance of (17); exchanger masses
   (18)–(19) from the transient records (:mod:`.exchanger`);
4. per loop: heater transfer function (20) at each constant heater flow, then its four
   parameters across flows; one flow only is a warning (:mod:`.heater`);
5. engine steady state (48)–(55), then the engine masses (56)–(57) (:mod:`.engine`);
6. optionally, every parameter refined jointly on simulation error from the two-step estimates
   (:func:`tmscal.identify.estimate.estimate`);
7. validation: the whole identified plant simulated on the validation campaign.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tmscal import metrics as M
from tmscal.data import store
from tmscal.errors import ConfigError, DataError, SolverError
from tmscal.identify.greybox import engine as E
from tmscal.identify.greybox import exchanger as X
from tmscal.identify.greybox import heater as H
from tmscal.identify.greybox.loop import STEADY_PARAMS as LOOP_PARAMS
from tmscal.identify.greybox.loop import fit_loop, loop_functions
from tmscal.identify.greybox.lsq import ParamFit, identifiability
from tmscal.identify.greybox.recipe import GreyboxRecipe
from tmscal.identify.evaluate import Judge, divergence_bounds, free_run
from tmscal.identify.greybox.steady import SteadyPoint, detect, slope_limits
from tmscal.identify.pieces import Piece, Roles
from tmscal.identify.summary import baselines
from tmscal.models.protocol import Model
from tmscal.plants import dyno as D
from tmscal.plants import fluids
from tmscal.progress import of

FIXED = ("C_c", "C_o", "C_w")
"""Parameters never fitted: the fluids' specific heats."""
INLET_NOISE_K = 0.02
"""Outlet noise (K) of the engine-mass fit above which a fluid too fast for the samples is warned of."""


@dataclass
class Step:
    """One step's record: what it fitted, how, and what the data could tell apart."""

    name: str
    status: str = "ok"
    wall_s: float = 0.0
    fit: ParamFit | None = None
    findings: list = field(default_factory=list)
    detail: dict = field(default_factory=dict)


@dataclass
class ValidationRun:
    """The identified plant simulated on one validation case."""

    name: str
    t: np.ndarray
    measured: dict
    simulated: dict
    rmse: dict
    status: str
    message: str = ""  # where and how it diverged


@dataclass
class GreyboxResult:
    recipe: GreyboxRecipe
    dataset: object
    params: dict
    ci95: dict
    identifiable: dict
    true: dict | None
    steps: list
    steady_points: list
    validation: list
    warnings: list
    model: Model
    two_step_params: dict
    refine: dict | None = None
    stage_s: dict = field(default_factory=dict)
    baselines: dict = field(default_factory=dict)  # channel -> {hold, mean, static}: RMSE on validation (identify.summary)

    def step(self, name: str) -> Step:
        return next(s for s in self.steps if s.name == name)


class _Skipped(Exception):
    """A step the recipe turned off."""


class _Run:
    """The pipeline's bookkeeping: steps, warnings, parameters and their intervals."""

    def __init__(self):
        self.steps: list[Step] = []
        self.warnings: list[tuple[str, str]] = []
        self.params: dict[str, float] = {}
        self.ci95: dict[str, float] = {}
        self.identifiable: dict[str, bool] = {}

    @contextmanager
    def step(self, name: str):
        s = Step(name)
        t0 = time.perf_counter()
        try:
            yield s
        except _Skipped:
            s.status = "skipped"
        except (SolverError, DataError, ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
            if isinstance(exc, ConfigError):
                raise
            s.status = "failed"
            self.warn(f"{name.replace(' ', '_')}_failed", f"{name}: {exc}; its starting values stand in")
        finally:
            s.wall_s = time.perf_counter() - t0
            self.steps.append(s)

    def warn(self, code: str, message: str, params: tuple = ()) -> None:
        """A warning; ``params``: the parameters it concerns (a later joint refinement of them covers it)."""
        self.warnings.append((code, message, tuple(params)))

    def take(self, fit: ParamFit, suffix: str = "", *, bounds=None, start: dict | None = None, step: str = "") -> None:
        """Record ``fit``'s values as parameters ``name + suffix``. A value at one of ``bounds`` is not
        an estimate but the bound: it is marked not identifiable, warned of, and its ``start`` stands in."""
        ident = fit.identifiability.identifiable
        lo, hi = ((np.full(len(fit.names), -np.inf), np.full(len(fit.names), np.inf)) if bounds is None else
                  (np.broadcast_to(np.asarray(b, float), (len(fit.names),)) for b in bounds))
        for n, v, c, a, b in zip(fit.names, fit.value, fit.ci95, lo, hi):
            key = f"{n}{suffix}"
            self.params[key], self.ci95[key] = float(v), float(c)
            self.identifiable[key] = bool(ident.get(n, False)) and bool(np.isfinite(c))
            at = [x for x in (a, b) if np.isfinite(x) and x != 0 and abs(v - x) <= 1e-6 * abs(x)]
            if at or not np.isfinite(v):
                self.identifiable[key], self.ci95[key] = False, float("inf")
                stand_in = (start or {}).get(key, float(v) if np.isfinite(v) else float("nan"))
                self.params[key] = stand_in
                what = f"ran into its bound {at[0]:g}" if at else f"is {v}"
                self.warn("parameter_at_bound", f"{step}: {key} {what}: the data do not determine it; {stand_in:g} stands in",
                          (key,))
        if not fit.success:
            self.warn("fit_not_converged", f"{step}: {fit.status} ({fit.message})")


def _frames(ds, attribute: str, values: list[str]) -> list[int]:
    missing = [i for i, c in enumerate(ds.cases) if attribute not in c]
    if missing:
        raise DataError(f"dataset {ds.name!r}: case {missing[0]} has no attribute {attribute!r} ([campaigns] attribute)")
    return [i for i, c in enumerate(ds.cases) if c[attribute] in values]


def _check_channels(ds) -> None:
    need = [*D.TEMPERATURES, "T_cw_in", *D.FLOWS, *D.INPUTS, "N", "L", "W_cw_c", "W_cw_o"]
    lacking = [c for c in need if c not in ds.channel_names]
    if lacking:
        raise DataError(f"dataset {ds.name!r} lacks the dyno channels {lacking} (the greybox kind reads {need})")


def heat_capacities(recipe: GreyboxRecipe) -> dict[str, float]:
    """``C_c, C_o, C_w`` (kJ/(kg K)) from the recipe's fluids."""
    f = recipe.fluids
    return {"C_c": fluids.heat_capacity(f.coolant, f.T_ref_coolant), "C_o": fluids.heat_capacity(f.oil, f.T_ref_oil),
            "C_w": fluids.heat_capacity(f.water, f.T_ref_water)}


def _col(frame, name) -> np.ndarray:
    return frame[name].to_numpy()


def _start_params(recipe: GreyboxRecipe) -> dict:
    out = {}
    for l in ("c", "o"):
        st = recipe.exchanger.start_c if l == "c" else recipe.exchanger.start_o
        out.update({f"{k}_{l}": v for k, v in st.items()})
        out.update({f"m_hot_{l}": 2.0, f"m_cold_{l}": 2.0, f"hA_ht_{l}": 0.5, f"kA_ht_{l}": 0.05,
                    f"m_fluid_{l}": 2.0, f"mC_ht_{l}": 5.0})
    out.update(recipe.engine.start_conductances)
    out.update(recipe.engine.start_masses)
    out.update({"a0_1": 1.0, "a1_1": 0.0, "a2_1": 0.0, "a3_1": 5e-5, "a0_2": 0.3, "a1_2": 0.0, "a2_2": 0.0, "a3_2": 1e-5})
    return out


def identify(recipe: GreyboxRecipe, *, store_dir=None, progress=None) -> GreyboxResult:
    """Run the two-step identification of ``recipe`` on its dataset, then validate."""
    t_all = time.perf_counter()
    if recipe.dataset is None:
        raise ConfigError(f"{recipe.path}: the greybox kind needs `dataset`")
    ds = store.load(recipe.dataset, store_dir)
    _check_channels(ds)
    dt = float(ds.dt)
    cp = recipe.campaigns
    steady_cases = _frames(ds, cp.attribute, cp.steady)
    transient_cases = _frames(ds, cp.attribute, cp.transient)
    validation_cases = _frames(ds, cp.attribute, cp.validation)
    if not steady_cases:
        raise DataError(f"dataset {ds.name!r}: no case has {cp.attribute} in {cp.steady} (the steady campaign)")
    slices = ds.case_slices()
    frame = lambda i: ds.table.iloc[slices[i]]  # noqa: E731
    run = _Run()
    C = heat_capacities(recipe)
    run.params.update(C)
    start = _start_params(recipe)
    prog = of(progress)

    with prog.task("grey-box identification", total=8) as advance:
        # 1. steady-state detection
        st = recipe.steady_state
        t0 = time.perf_counter()
        temps = [*D.TEMPERATURES, "T_cw_in"]
        if st.slope_K_s == "auto":
            W = max(2, round(st.window_s / dt))
            monitored, sigmas = slope_limits([frame(i) for i in steady_cases], temps, W, dt, st.significance,
                                             st.slope_floor_K_s)
            rule = (f"{st.significance:g} sds of each channel's noise over the window, at least "
                    f"{st.slope_floor_K_s:g} K/s")
        else:
            monitored, sigmas = {t: float(st.slope_K_s) for t in temps}, {}
            rule = "fixed by the recipe"
        monitored.update({"gamma_c": st.slope_gamma_s, "gamma_o": st.slope_gamma_s})
        points = detect(ds, steady_cases, monitored, list(st.held), st.window_s)
        detect_s = time.perf_counter() - t0
        if len(points) < st.min_points:
            raise DataError(
                f"dataset {ds.name!r}: {len(points)} steady points found in the steady campaign, fewer than "
                f"[steady_state] min_points = {st.min_points} (temperature slope limits {rule}: "
                f"{min(monitored[t] for t in temps):.3g} to {max(monitored[t] for t in temps):.3g} K/s); "
                f"set slope_K_s to a number, lower significance or change window_s")
        run.steps.append(Step("steady-state detection", wall_s=detect_s,
                              detail={"n_points": len(points), "window_s": st.window_s, "rule": rule,
                                      "slope_limits": {t: monitored[t] for t in temps}, "noise_sd": sigmas}))
        mean = lambda k: np.array([p.mean[k] for p in points])  # noqa: E731
        advance(1)

        # 2. flows per speed
        ident = steady_cases + transient_cases
        N_all = np.concatenate([_col(frame(i), "N") for i in ident])
        for l in recipe.loops:
            W_all = np.concatenate([_col(frame(i), f"W_{l}") for i in ident])
            run.params[f"k_W_{l}"] = float(N_all @ W_all / (N_all @ N_all))
            run.ci95[f"k_W_{l}"] = float(1.96 * np.std(W_all - run.params[f"k_W_{l}"] * N_all) / np.sqrt(N_all @ N_all))
            run.identifiable[f"k_W_{l}"] = True
        advance(1)

        # 3. exchangers
        for l in recipe.loops:
            sd = X.SteadyData(mean(f"T_eng_out_{l}"), mean(f"T_hex_{l}"), mean("T_cw_in"), mean(f"T_cw_out_{l}"),
                              (1 - mean(f"gamma_{l}")) * mean(f"W_{l}"), mean(f"W_cw_{l}"))
            st_c = recipe.exchanger.start_c if l == "c" else recipe.exchanger.start_o
            for k in X.PARAMS:
                run.params[f"{k}_{l}"] = st_c[k]
            with run.step(f"exchanger {l} conductances") as s:
                f = X.fit_conductances(sd, C[f"C_{l}"], C["C_w"], st_c)
                s.fit = f
                run.take(f, f"_{l}", bounds=(0.0, X.CONDUCTANCE_MAX), step=s.name)
                inv = X.invariance(sd, f.value, C[f"C_{l}"], C["C_w"])
                s.findings = f.identifiability.findings() + ["with C_hot, C_cold free, (17): " + "; ".join(inv.findings())]
                s.detail = {"invariance": inv.to_dict(), "data": sd}
            with run.step(f"exchanger {l} masses") as s:
                recs = [X.TransientRecord(_col(fr, f"T_eng_out_{l}"), _col(fr, f"T_hex_{l}"), _col(fr, "T_cw_in"),
                                          _col(fr, f"T_cw_out_{l}"), (1 - _col(fr, f"gamma_{l}")) * _col(fr, f"W_{l}"),
                                          _col(fr, f"W_cw_{l}")) for fr in map(frame, transient_cases)]
                if not recs:
                    raise DataError(f"no transient records ({cp.attribute} in {cp.transient})")
                theta = [run.params[f"{k}_{l}"] for k in X.PARAMS]
                fits = X.fit_masses(recs, theta, C[f"C_{l}"], C["C_w"], recipe.exchanger.filter_pole, dt)
                for key, inv_fit in fits.items():
                    m, half = X.mass_and_interval(inv_fit)
                    run.params[f"{key}_{l}"], run.ci95[f"{key}_{l}"] = m, half
                    ok = bool(np.isfinite(m) and X.MASS_RANGE[0] <= m <= X.MASS_RANGE[1])
                    run.identifiable[f"{key}_{l}"] = ok and bool(np.isfinite(half))
                    if not ok:
                        run.params[f"{key}_{l}"], run.ci95[f"{key}_{l}"] = start[f"{key}_{l}"], float("inf")
                        run.warn("exchanger_mass_implausible",
                                 f"exchanger {l}: the filtered regression gave 1/{key} = {inv_fit.value[0]:.3g} "
                                 f"(outside {X.MASS_RANGE[0]:g}..{X.MASS_RANGE[1]:g} kg); the start "
                                 f"{start[f'{key}_{l}']:g} kg stands in", (f"{key}_{l}",))
                s.detail = {k: v.to_dict() for k, v in fits.items()}
                s.findings = [f"{k}: {run.params[f'{k}_{l}']:.4g} ± {run.ci95[f'{k}_{l}']:.2g} kg" for k in fits]
        advance(1)

        # 4. heaters
        for l in recipe.loops:
            with run.step(f"heater {l}") as s:
                recs = [H.HeaterRecord(_col(fr, f"T_ht_{l}"), _col(fr, f"Q_ht_{l}"), _col(fr, f"T_eng_out_{l}"),
                                       float(np.mean(_col(fr, f"gamma_{l}") * _col(fr, f"W_{l}"))), ds.cases[i]["label"])
                        for i, fr in ((i, frame(i)) for i in transient_cases)]
                for k in H.PARAMS:
                    run.params[f"{k}_{l}"] = start[f"{k}_{l}"]
                if not recs:
                    raise DataError(f"no transient records ({cp.attribute} in {cp.transient})")
                per_flow = H.fit_per_flow(recs, recipe.heater.filter_pole, dt, recipe.heater.input_smoothing_s)
                flows = [r.W_ht for r in recs]
                f = H.fit_parameters(per_flow, flows, C[f"C_{l}"])
                s.fit = f
                run.take(f, f"_{l}", bounds=H.BOUNDS, start=start, step=s.name)
                n_flows = H.distinct_flows(flows)
                s.detail = {"flows": flows, "per_flow": [p.to_dict() for p in per_flow], "n_flows": n_flows}
                s.findings = f.identifiability.findings()
                msg = H.one_flow_warning(l, flows)
                if msg:
                    for k in ("hA_ht", "kA_ht"):
                        run.identifiable[f"{k}_{l}"] = False
                        run.ci95[f"{k}_{l}"] = float("inf")
                    s.findings.append(msg)
                    run.warn("heater_one_flow", msg)
        advance(1)

        # 5. engine
        for k in E.SS_PARAMS:
            run.params[k] = start[k]
        with run.step("engine steady state") as s:
            es = E.EngineSteady(mean("W_c"), mean("W_o"), mean("T_eng_in_c"), mean("T_eng_in_o"), mean("T_eng_out_c"),
                                mean("T_eng_out_o"), mean("N"), mean("L"))
            f = E.fit_steady(es, C["C_c"], C["C_o"], recipe.engine.start_conductances)
            s.fit = f
            run.take(f, bounds=(np.r_[[0.0] * 5, [-np.inf] * 8], np.r_[[E.CONDUCTANCE_MAX] * 5, [np.inf] * 8]),
                     start=start, step=s.name)
            s.findings = f.identifiability.findings()
            s.detail = {"data": es}
        for k in E.MASS_PARAMS:
            run.params[k] = start[k]
        with run.step("engine masses") as s:
            th = {k: run.params[k] for k in E.SS_PARAMS}
            recs = []
            for fr in map(frame, transient_cases):
                N_, L_ = _col(fr, "N"), _col(fr, "L")
                recs.append(E.EngineRecord(
                    _col(fr, "T_eng_out_c"), _col(fr, "T_eng_out_o"), _col(fr, "T_eng_in_c"), _col(fr, "T_eng_in_o"),
                    D.heat_rejection(th["a0_1"], th["a1_1"], th["a2_1"], th["a3_1"], N_, L_),
                    D.heat_rejection(th["a0_2"], th["a1_2"], th["a2_2"], th["a3_2"], N_, L_),
                    float(np.mean(_col(fr, "W_c"))), float(np.mean(_col(fr, "W_o")))))
            if not recs:
                raise DataError(f"no transient records ({cp.attribute} in {cp.transient})")
            f, c_ls = E.fit_masses(recs, th, C["C_c"], C["C_o"], recipe.engine.filter_pole, dt, recipe.engine.start_masses)
            s.fit = f
            run.take(f, bounds=E.MASS_BOUNDS, start=start, step=s.name)
            s.findings = f.identifiability.findings()
            W_c, W_o = (float(np.median([getattr(r, k) for r in recs])) for k in ("W_c", "W_o"))
            sigma = float(np.sqrt(max(f.sigma2, 0.0)))
            for fluid, mass, tau in zip(("coolant", "oil"), ("m_eng_c", "m_eng_o"), E.fluid_time_constants(
                    th, [recipe.engine.start_masses[k] for k in E.MASS_PARAMS], C["C_c"], C["C_o"], W_c, W_o)):
                if tau < 2 * dt and sigma > INLET_NOISE_K:
                    msg = (f"engine masses: the {fluid}'s time constant in the engine (about {tau:.2g} s at the start "
                           f"masses) is under two samples and the outlets' noise is {sigma:.2g} K: the measured inlet "
                           f"that drives the simulated (56) carries that noise, which biases {mass} up and the block's "
                           "heat capacity on that side down (their sum stays); the intervals take the inlet as exact")
                    s.findings.append(msg)
                    run.warn("engine_mass_inlet_noise", msg)
            s.detail = {"coefficients": [c.tolist() for c in c_ls]}
        advance(1)

        # 6. the whole loop at steady state
        with run.step("loop steady state") as s:
            if not recipe.loop.enabled:
                raise _Skipped
            free = [k for k in LOOP_PARAMS if k in run.params]
            u_pts = np.column_stack([mean(k) for k in D.INPUTS])
            d_pts = np.column_stack([mean(k) for k in D.DISTURBANCES])
            y_pts = np.column_stack([mean(k) for k in D.TEMPERATURES])
            x0_pts = np.vstack([_quasi_steady_states(run.params, _point_frame(p)) for p in points])
            f = fit_loop(run.params, free, u_pts, d_pts, x0_pts, y_pts, prior_sd=recipe.loop.prior_sd,
                         max_nfev=recipe.loop.max_nfev)
            before = float(np.sqrt(np.mean(fit_loop_residual(run.params, free, u_pts, d_pts, x0_pts, y_pts) ** 2)))
            s.fit = f
            run.take(f, step=s.name)
            after = float(np.sqrt(np.mean(f.residual ** 2)))
            s.findings = [f"rms of the equilibria's temperatures against the {len(points)} steady points: "
                          f"{before:.3g} K from the components, {after:.3g} K fitted together"] + f.identifiability.findings()
            s.detail = {"rms_before_K": before, "rms_after_K": after}
        two_step = dict(run.params)
        pieces: dict[int, Piece] = {}  # each record as a Piece, cut once for the judge, free runs and baselines

        def piece(i: int) -> Piece:
            if i not in pieces:
                pieces[i] = as_piece(frame(i), ds.cases[i].get("label", str(i)))
            return pieces[i]

        fitted_on = sorted({*steady_cases, *transient_cases})
        jd = judge([piece(i) for i in sorted({*fitted_on, *validation_cases})])
        refine_info = None
        if recipe.refine.enabled:
            refine_info = _refine(recipe, ds, run, two_step, frame, piece, jd)
        advance(1)

        model = D.greybox_model({k: v for k, v in run.params.items() if k in D.PARAMS})
        model.meta.update({"identified_from": ds.name, "recipe": recipe.name, "kind": "greybox",
                           "fluids": recipe.fluids.model_dump(), "refined": bool(refine_info and refine_info["kept"])})
        t0 = time.perf_counter()
        validation = [_validate(model, frame(i), piece(i), jd) for i in validation_cases]
        for v in validation:
            if v.status != "ok":
                run.warn("validation_diverged", f"the identified plant diverged on validation case {v.name}: {v.message}")
        run.steps.append(Step("validation", wall_s=time.perf_counter() - t0, detail={"n_cases": len(validation)}))
        simple = baselines([piece(i) for i in fitted_on], [piece(i) for i in validation_cases], ROLES)
        advance(1)

    prov = ds.provenance.get("plant_params")
    true = {k: v["value"] for k, v in prov.items()} if isinstance(prov, dict) else None
    stage = {s.name: s.wall_s for s in run.steps}
    stage["total"] = time.perf_counter() - t_all
    return GreyboxResult(recipe, ds, run.params, run.ci95, run.identifiable, true, run.steps, points, validation,
                         run.warnings, model, two_step, refine_info, stage, simple)


def fit_loop_residual(params, free, u, d, x0, y) -> np.ndarray:
    return loop_functions(params, free, u, d, x0, y)[0](np.array([params[k] for k in free]))


def _point_frame(p: SteadyPoint):
    import pandas as pd

    return pd.DataFrame({k: [v] for k, v in p.mean.items()})


# --- validation ---------------------------------------------------------------------------------
def _measured_inputs(fr):
    u = np.column_stack([_col(fr, k) for k in D.INPUTS])
    d = np.column_stack([_col(fr, k) for k in D.DISTURBANCES])
    return u, d


def initial_state(params: dict, fr, k: int = 0) -> np.ndarray:
    """The grey-box state at sample ``k`` of a record: the measured states as measured, the engine
    blocks and heater coils quasi-steady (:func:`_quasi_steady_states`)."""
    x = _quasi_steady_states(params, fr.iloc[k : k + 1])[0]
    return np.clip(x, fr["T_cw_in"].to_numpy()[k], 195.0)  # inside the model's state bounds whatever the estimates


ROLES = Roles(states=[], inputs=list(D.INPUTS), disturbances=list(D.DISTURBANCES), outputs=list(D.TEMPERATURES))
"""The grey box's channels as the shared free run sees them: its measured temperatures are
outputs (the engine blocks and heater coils are states the rig does not measure)."""


def as_piece(fr, name: str) -> Piece:
    """A dataset record as a :class:`~tmscal.identify.pieces.Piece` of :data:`ROLES`."""
    u, d = _measured_inputs(fr)
    t = _col(fr, "t")
    return Piece(name, {}, t - t[0], np.zeros((len(t), 0)), u, d, np.column_stack([_col(fr, k) for k in D.TEMPERATURES]),
                 t_start=float(t[0]))


def judge(pieces: list[Piece]) -> Judge:
    """The divergence judge of a grey-box run: each measured temperature's bounds from the records
    (:func:`as_piece`) the plant is identified and validated on
    (:func:`~tmscal.identify.evaluate.divergence_bounds`), the same rule as every identify kind."""
    units = dict.fromkeys(D.TEMPERATURES, "degC")
    return Judge(ROLES, units, divergence_bounds(pieces, ROLES, units), initial="raw")


def _validate(model: Model, fr, piece: Piece, jd: Judge) -> ValidationRun:
    """The identified plant's free run over record ``fr`` (``piece``: the same record, :func:`as_piece`)."""
    name = piece.name
    x0 = initial_state(D.params_of(model), fr)
    # a free run diverges when what is measured leaves its range, not when a state the rig does
    # not measure (a heater coil at a trickle of flow) passes the model's nominal bound
    run = free_run(model, piece, jd, x0=x0, simulate_options={"method": "rk4", "substeps": D.SUBSTEPS})
    t = _col(fr, "t")
    meas = {k: piece.y_raw[:, j] for j, k in enumerate(D.TEMPERATURES)}
    if not run.ok:
        nan = np.full(len(t), np.nan)
        return ValidationRun(name, t, meas, dict.fromkeys(D.TEMPERATURES, nan), dict.fromkeys(D.TEMPERATURES, float("nan")),
                             run.status, run.message)
    sim = {k: run.y[:, j] for j, k in enumerate(D.TEMPERATURES)}
    return ValidationRun(name, t, meas, sim, {k: float(M.rmse(meas[k], sim[k])) for k in D.TEMPERATURES}, "ok")


# --- joint refinement -----------------------------------------------------------------------------
FAST_MASSES = ("m_hot_c", "m_cold_c", "m_hot_o", "m_cold_o", "m_fluid_c", "m_fluid_o", "m_eng_c", "m_eng_o")
"""Fluid masses with residence times of about a second: a refinement on 1 s samples cannot see them
beside the thermocouple lag; ``refine.parameters = "slow"`` keeps them at their two-step values."""


def free_parameters(params: dict, which) -> list[str]:
    """The parameters a joint refinement moves: ``"all"`` grey-box parameters but the fluid properties and
    the flows; ``"slow"`` those less the fluid masses (:data:`FAST_MASSES`); or an explicit list."""
    movable = [k for k in D.GREYBOX_PARAMS if k not in FIXED and not k.startswith("k_W_") and k in params]
    if which == "all":
        return movable
    if which == "slow":
        return [k for k in movable if k not in FAST_MASSES]
    unknown = [k for k in which if k not in movable]
    if unknown:
        raise ConfigError(f"refine.parameters: {unknown} are not refinable grey-box parameters ({movable})")
    return list(which)


def reduced_model(params: dict, free: list[str]) -> Model:
    """The grey-box model with only ``free`` as its parameters, the rest fixed at ``params``."""
    full = D.greybox_model({k: v for k, v in params.items() if k in D.PARAMS})
    x, u, d = ca.SX.sym("x", full.nx), ca.SX.sym("u", full.nu), ca.SX.sym("d", full.nd)
    q = ca.SX.sym("q", len(free))
    names = [s.name for s in full.params]
    p = ca.vertcat(*[q[free.index(n)] if n in free else ca.DM(full.p[i]) for i, n in enumerate(names)])
    sig = {s.name: s for s in full.params}
    return Model.from_expressions(
        "dyno_greybox_refine", x=x, u=u, d=d, p=q, xdot=full.f(x, u, d, p), y=full.h(x, u, d, p),
        states=full.states, inputs=full.inputs, disturbances=full.disturbances, outputs=full.outputs,
        params=tuple(sig[n] for n in free), p_value=[params[n] for n in free], meta=dict(full.meta))


def _quasi_steady_states(params: dict, fr) -> np.ndarray:
    """Every grey-box state along a record: measured ones as measured; the engine blocks from (52) and
    the coils from ``Q_ht = H·(T_coil − T_ht)`` (quasi-steady), as starting guesses."""
    P = params
    n = len(fr)
    X = np.zeros((n, len(D.CORE_STATES)))
    col = {s: i for i, s in enumerate(D.CORE_STATES)}
    for s in D.CORE_STATES:
        if s in fr.columns:
            X[:, col[s]] = _col(fr, s)
    N_, L_ = _col(fr, "N"), _col(fr, "L")
    Q1 = D.heat_rejection(P["a0_1"], P["a1_1"], P["a2_1"], P["a3_1"], N_, L_)
    Q2 = D.heat_rejection(P["a0_2"], P["a1_2"], P["a2_2"], P["a3_2"], N_, L_)
    b1 = P["kA_cp"]
    b2 = P["hA_eng_c"] * (_col(fr, "W_c") + D.W_EPS) ** 0.8 + P["kA_eng_c"]
    b3 = P["hA_eng_o"] * (_col(fr, "W_o") + D.W_EPS) ** 0.8 + P["kA_eng_o"]
    det = (b1 + b2) * (b1 + b3) - b1 * b1
    r1, r2 = Q1 + b2 * _col(fr, "T_eng_out_c"), Q2 + b3 * _col(fr, "T_eng_out_o")
    X[:, col["T_eng1"]] = ((b1 + b3) * r1 + b1 * r2) / det
    X[:, col["T_eng2"]] = (b1 * r1 + (b1 + b2) * r2) / det
    for l in ("c", "o"):
        W_ht = _col(fr, f"gamma_{l}") * _col(fr, f"W_{l}")
        Hl = P[f"hA_ht_{l}"] * (W_ht + D.W_EPS) ** 0.8 + P[f"kA_ht_{l}"]
        X[:, col[f"T_coil_{l}"]] = _col(fr, f"T_ht_{l}") + np.minimum(_col(fr, f"Q_ht_{l}") / np.maximum(Hl, 1e-9), 250.0)
    return X


def _refine(recipe: GreyboxRecipe, ds, run: _Run, two_step: dict, frame, piece, jd: Judge) -> dict:
    """Refine every free parameter on segment simulation error; keep the result per ``refine.prefer``."""
    from tmscal.identify.estimate import Case, estimate

    spec = recipe.refine
    cases_idx = _frames(ds, recipe.campaigns.attribute, spec.campaigns)
    info = {"kept": False}
    with run.step("joint refinement") as s:
        if not cases_idx:
            raise DataError(f"no records for the refinement ({recipe.campaigns.attribute} in {spec.campaigns})")
        free = free_parameters(two_step, spec.parameters)
        model = reduced_model(two_step, free)
        out_idx = [model.output_names.index(o) for o in spec.outputs]
        cases = []
        for i in cases_idx:
            fr = frame(i)
            u, d = _measured_inputs(fr)
            cases.append(Case(_col(fr, "t"), _quasi_steady_states(two_step, fr), u, d, ds.cases[i].get("label", str(i)),
                              y=np.column_stack([_col(fr, o) for o in spec.outputs])))
        p0 = np.array([two_step[k] for k in free])
        L = max(2, int(round(spec.segment_s / ds.dt)) + 1)
        lower = np.where([k.startswith("a") for k in free], -np.inf, 0.0)  # heat-rejection coefficients may be negative
        res = estimate(model, p0, cases, (lower, np.inf),
                       outputs=out_idx, free_x0=["T_eng1", "T_eng2", "T_coil_c", "T_coil_o"], segment_samples=L,
                       n_segments=spec.n_segments, seed=recipe.seed, max_iter=spec.max_iter, ridge=spec.ridge,
                       substeps=D.SUBSTEPS, what="greybox refinement")
        refined = {**two_step, **dict(zip(free, res.p))}
        before = _training_error(two_step, cases_idx, frame, piece, jd)
        after = _training_error(refined, cases_idx, frame, piece, jd)
        keep = res.success and (spec.prefer == "refined" or after < before)
        info = {"kept": bool(keep), "result": res.to_dict(), "free": free, "training_rmse_before_K": before,
                "training_rmse_after_K": after, "refined": refined}
        s.detail = info
        s.findings = [f"{len(free)} parameters, {len(res.segments)} segments of {L} samples: cost {res.cost_before:.4g} -> "
                      f"{res.cost_after:.4g} ({res.status}); free-run RMSE of the engine outlets on its records "
                      f"{before:.3g} -> {after:.3g} K; {'kept' if keep else 'not kept (the two-step estimates simulate them better)'}"]
        if not res.success:
            run.warn("refinement_not_converged", f"joint refinement: {res.status} ({res.message}); the two-step estimates are kept")
        if keep:
            half = res.ci95()
            seen = identifiability(res.jacobian[:, : len(free)], res.p, free).identifiable
            for k, v, h in zip(free, res.p, half):
                run.params[k], run.ci95[k] = float(v), float(h) if seen[k] else float("inf")
                run.identifiable[k] = bool(seen[k])
    return info


def _training_error(params: dict, cases_idx, frame, piece, jd: Judge) -> float:
    """Mean RMSE (K) of the two engine outlets in free runs over records ``cases_idx`` (inf if one diverges)."""
    model = D.greybox_model({k: v for k, v in params.items() if k in D.PARAMS})
    errs = []
    for i in cases_idx:
        v = _validate(model, frame(i), piece(i), jd)
        errs += [v.rmse["T_eng_out_c"], v.rmse["T_eng_out_o"]]
    errs = np.asarray(errs)
    return float(np.mean(errs)) if np.all(np.isfinite(errs)) else float("inf")
