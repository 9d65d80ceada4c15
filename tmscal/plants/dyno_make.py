"""Make a dataset from the dyno plant: an identification campaign and a separate validation campaign.

Cases (``campaign`` attribute):

* ``steady``: one case per engine operating point ``(N, L)`` of a 3 × 3 grid (1500, 3000,
  4500 rpm × 40, 90, 140 N·m), each a sequence of :data:`HOLDS_PER_POINT` holds of
  :data:`HOLD_S` s. Every hold draws both bypass ratios, both heater powers and the cooling
  water (temperature and both flows), keeping draws whose steady engine outlets lie in a test
  cell's range; the rig's controller (a proportional trim of each bypass ratio over the
  steady-state feedforward, as a test cell holds its temperatures) settles the loops at those outlets. Varying γ, heater power and cooling water at fixed ``(N, L)`` is what
  separates the engine's heat-transfer from its heat-rejection parameters (at fixed settings
  they are collinear).
* ``transient``: :data:`TRANSIENT_SEGMENTS` open-loop segments at constant engine speed and
  bypass ratios, hence constant heater flows (one per segment, at least three), with random
  load steps and independent heater steps on both loops.
* ``validation``: open-loop runs over a range of speeds and loads (the paper's Fig. 4) with
  heater and cooling-water steps, the bypass ratios set at each change to the plant's
  steady-state feedforward for a changing pair of target temperatures and then held (no feedback
  trims them, so a model replaying the commands is not judged on the rig's own corrections);
  never used for fitting.

Every case starts at the plant's steady state for its first inputs. Sensors: thermocouple noise
σ = 0.2 K on every temperature (after the thermocouple lag when the rig effects are on),
flow-meter noise 0.5 % of reading on the loop and cooling-water flows; speed, load and commands
are logged as set. Everything in a case follows from ``(seed, case index)``.
"""

from __future__ import annotations

import shlex
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from tmscal.data.dataset import Channel, Dataset
from tmscal.errors import SolverError
from tmscal.parallel import Executor
from tmscal.plants import dyno as D
from tmscal.progress import Progress

SOURCE = "tmscal dyno plant (simulated)"
GRID_N = (1500.0, 3000.0, 4500.0)
GRID_L = (40.0, 90.0, 140.0)
HOLDS_PER_POINT = 4
HOLD_S = 1200
TRANSIENT_SEGMENTS = (  # (N rpm, base load N*m, T_cw degC, W_cw coolant, W_cw oil kg/s)
    (1800.0, 70.0, 18.0, 0.6, 0.5),
    (2600.0, 80.0, 20.0, 0.8, 0.6),
    (3400.0, 70.0, 22.0, 1.0, 0.7),
    (4200.0, 60.0, 16.0, 1.2, 0.8),
)
TRANSIENT_S = 1800
VALIDATION_CASES = 3
VALIDATION_S = 2400
GAMMA_LIMITS = (0.05, 0.95)
"""The rig controller's bypass-ratio limits (Remark IV.1)."""
P_AUTHORITY_K = 10.0
"""The rig controller: a proportional trim of each bypass ratio over the plant's own steady-state
feedforward (exact, so no integrator is needed and none adds a slow mode), with gain
``Kp = 1 / (|T_ht − T_hex| + 10 K)`` per K: the heater and exchanger outlets it mixes
(measured) are the valve's immediate authority over the mixed temperature, the 10 K stand for
its slow authority over the loop at a crossover of about 0.04 rad/s, so the loop crosses over
there at every operating point."""
RESOLUTION_K = 2.0**-7
"""Logger resolution of temperatures (about 0.008 K)."""
RESOLUTION_FLOW = 2.0**-10
"""Logger resolution of flows (about 0.001 kg/s)."""
RESOLUTION_GAMMA = 2.0**-12
"""Resolution of the valve command (a 12-bit output)."""
SETTLED_K_PER_S = 2e-3
"""A hold has settled when none of :data:`SLOW_STATES` moves faster at its end (the fluid volumes
in the exchangers follow the controller's trim of the valve within seconds)."""
SLOW_STATES = ("T_eng_out_c", "T_eng_out_o", "T_eng1", "T_eng2", "T_coil_c", "T_coil_o")
P_FILTER_S = 10.0
"""The rig controller filters its measurement through a first-order lag of this time constant."""


@dataclass(frozen=True)
class Realism:
    """Sensor noise: thermocouples (K) and flow meters (share of the reading)."""

    noise_T: float = 0.2
    noise_flow: float = 0.005

    def scaled(self, s: float) -> "Realism":
        return Realism(self.noise_T * s, self.noise_flow * s)


@dataclass
class CaseSpec:
    """Everything one case needs (picklable)."""

    index: int
    seed: int
    campaign: str
    label: str
    params: dict
    effects: D.Effects
    realism: Realism
    d: np.ndarray  # (n_t, 5) true disturbances
    u: np.ndarray  # (n_t, 4) open-loop commands, or the feedforward γ and the heater powers
    T_sp: np.ndarray | None  # (n_t, 2) setpoints of the rig controller, None: open loop
    x0: np.ndarray
    attrs: dict = field(default_factory=dict)


def _plant(spec: CaseSpec):
    return D.dyno_model(spec.params, spec.effects)


def _levels(n_t: int, lo: float, hi: float, hold: tuple[float, float], rng) -> np.ndarray:
    out, k = np.empty(n_t), 0
    while k < n_t:
        h = int(rng.uniform(*hold))
        out[k : k + h] = rng.uniform(lo, hi)
        k += h
    return out


def _feedforward(plant, T_sp, Q, d) -> np.ndarray:
    """The plant's steady-state bypass ratios for the setpoints, clipped to the controller's limits."""
    try:
        g, _ = D.bypass_for_setpoints(plant, T_sp, Q, d)
    except SolverError:
        g = np.array([0.5, 0.5])
    return np.clip(g, *GAMMA_LIMITS)


def _draw_hold(plant, N, L, rng, tries: int = 200):
    """Bypass ratios, heaters and cooling water for one steady hold, drawn until the plant's steady
    engine outlets lie in a test cell's range (coolant 65-105, oil 70-120 degC); the setpoints are
    those outlets."""
    i_out = [plant.output_names.index(f"T_eng_out_{l}") for l in D.LOOPS]
    i_coil = [plant.state_names.index(f"T_coil_{l}") for l in D.LOOPS]
    for _ in range(tries):
        g = rng.uniform(0.12, 0.88, 2)
        Q = np.array([rng.choice([0.0, rng.uniform(0.5, 4.5)]) for _ in range(2)])
        d = np.array([N, L, rng.uniform(12.0, 28.0), rng.uniform(0.3, 2.0), rng.uniform(0.3, 2.0)])
        u = np.r_[g, Q]
        try:
            x = D.steady_state(plant, u, d)
        except SolverError:
            continue
        T = plant.output(x, u, d)[i_out]
        if 65.0 <= T[0] <= 105.0 and 70.0 <= T[1] <= 120.0 and np.all(x[i_coil] < 250.0):
            return T, Q, d, g, x
    raise SolverError(f"dyno campaign: no steady hold in range found at N = {N:g} rpm, L = {L:g} N*m")


def _steady_spec(index, seed, N, L, params, effects, realism, plant) -> CaseSpec:
    rng = np.random.default_rng([seed, 1, index])
    n_t = HOLDS_PER_POINT * HOLD_S
    d, u, T_sp = np.empty((n_t, 5)), np.empty((n_t, 4)), np.empty((n_t, 2))
    draws = sorted((_draw_hold(plant, N, L, rng) for _ in range(HOLDS_PER_POINT)), key=lambda h: float(np.sum(h[0])))
    holds, x0 = [], draws[0][4]  # in order of temperature: small steps between holds settle sooner
    for h, (sp, Q, dh, g, _) in enumerate(draws):
        sl = slice(h * HOLD_S, (h + 1) * HOLD_S)
        d[sl], u[sl, :2], u[sl, 2:], T_sp[sl] = dh, np.clip(g, *GAMMA_LIMITS), Q, sp
        holds.append({"t_start_s": float(h * HOLD_S), "t_end_s": float((h + 1) * HOLD_S - 1), "T_sp": sp.tolist(),
                      "Q_ht": Q.tolist(), "T_cw_in": dh[2], "W_cw": dh[3:].tolist(), "gamma_ff": g.tolist()})
    return CaseSpec(index, seed, "steady", f"case{index:02d}-steady-N{N:.0f}-L{L:.0f}", params, effects, realism,
                    d, u, T_sp, x0, {"N_rpm": N, "L_Nm": L, "holds": holds})


def _transient_spec(index, seed, k, seg, params, effects, realism, plant) -> CaseSpec:
    rng = np.random.default_rng([seed, 1, index])
    N, L0, T_cw, Wc, Wo = seg
    n_t = TRANSIENT_S
    g = _feedforward(plant, (90.0, 100.0), (2.25, 2.25), [N, L0, T_cw, Wc, Wo])
    g = np.clip(g, 0.15, 0.85)
    L = _levels(n_t, max(L0 - 35.0, 5.0), L0 + 35.0, (60, 240), rng)
    Q = np.column_stack([_levels(n_t, 0.0, 4.5, (60, 240), rng) for _ in range(2)])
    d = np.column_stack([np.full(n_t, N), L, np.full(n_t, T_cw), np.full(n_t, Wc), np.full(n_t, Wo)])
    u = np.column_stack([np.full(n_t, g[0]), np.full(n_t, g[1]), Q])
    x0 = D.steady_state(plant, u[0], d[0])
    W = np.array([params["k_W_c"], params["k_W_o"]]) * N
    return CaseSpec(index, seed, "transient", f"case{index:02d}-transient-{k}", params, effects, realism, d, u, None, x0,
                    {"N_rpm": N, "gamma": g.tolist(), "W_ht_kg_s": (g * W).tolist()})


def _validation_spec(index, seed, k, params, effects, realism, plant) -> CaseSpec:
    rng = np.random.default_rng([seed, 1, index])
    n_t = VALIDATION_S
    N = _levels(n_t, 1500.0, 4500.0, (300, 600), rng).round(-1)
    L = _levels(n_t, 30.0, 150.0, (200, 500), rng).round()
    T_sp = np.column_stack([_levels(n_t, 84.0, 96.0, (400, 900), rng), _levels(n_t, 92.0, 106.0, (400, 900), rng)])
    Q = np.column_stack([_levels(n_t, 0.0, 4.5, (300, 800), rng) for _ in range(2)])
    T_cw = _levels(n_t, 14.0, 26.0, (600, 1200), rng)
    W_cw = np.column_stack([_levels(n_t, 0.5, 1.8, (600, 1200), rng) for _ in range(2)])
    d = np.column_stack([N, L, T_cw, W_cw])
    u = np.empty((n_t, 4))
    u[:, 2:] = Q
    change = np.flatnonzero(np.r_[True, np.any(np.diff(np.column_stack([d, Q, T_sp]), axis=0) != 0, axis=1)])
    for a, b in zip(change, np.r_[change[1:], n_t]):
        u[a:b, :2] = _feedforward(plant, T_sp[a], Q[a], d[a])
    x0 = D.steady_state(plant, u[0], d[0])
    return CaseSpec(index, seed, "validation", f"case{index:02d}-validation-{k}", params, effects, realism, d, u, None, x0,
                    {"targets_degC": "the bypass ratios are the plant's steady-state feedforward for changing targets, "
                                     "held open loop"})


def _lag(signal: np.ndarray, tau: float) -> np.ndarray:
    """A first-order lag of a signal held per sample (exact), from its first value."""
    if tau <= 0:
        return signal.copy()
    a = np.exp(-D.DT / tau)
    out = np.empty_like(signal)
    out[0] = signal[0]
    for k in range(1, signal.size):
        out[k] = a * out[k - 1] + (1 - a) * signal[k - 1]
    return out


def simulate_case(spec: CaseSpec) -> dict:
    """Simulate one case (with the rig controller when ``spec.T_sp`` is given) and log it."""
    import casadi as ca

    from tmscal.models.simulate import step_function

    plant = _plant(spec)
    n_t = spec.d.shape[0]
    noise = np.random.default_rng([spec.seed, 2, spec.index])
    r = spec.realism
    eps_T = r.noise_T * noise.standard_normal((n_t, len(D.TEMPERATURES) + 1))
    eps_W = r.noise_flow * noise.standard_normal((n_t, 4))
    step = step_function(plant, D.DT, D.SUBSTEPS)
    x_s, u_s, d_s, p_s = ca.SX.sym("x", plant.nx), ca.SX.sym("u", 4), ca.SX.sym("d", 5), ca.SX.sym("p", len(plant.params))
    both = ca.Function("sample", [x_s, u_s, d_s, p_s], [step(x_s, u_s, d_s, p_s), plant.h(x_s, u_s, d_s, p_s)])
    p = plant.p
    X = np.empty((n_t, plant.nx))
    Y = np.empty((n_t, plant.ny))
    U = spec.u.copy()
    x = spec.x0.copy()
    a_f = np.exp(-D.DT / P_FILTER_S)
    y_f = None
    i_out = [plant.output_names.index(f"T_eng_out_{l}") for l in D.LOOPS]
    i_auth = [(plant.output_names.index(f"T_ht_{l}"), plant.output_names.index(f"T_hex_{l}")) for l in D.LOOPS]
    for k in range(n_t):
        X[k] = x
        y_now = np.asarray(plant.h(x, U[k], spec.d[k], p)).reshape(-1)
        if spec.T_sp is not None:
            y_m = y_now[i_out] + eps_T[k, i_out]
            y_f = y_m if y_f is None else a_f * y_f + (1 - a_f) * y_m
            e = spec.T_sp[k] - y_f
            for j, l in enumerate(D.LOOPS):
                kp = 1.0 / (abs(y_now[i_auth[j][0]] - y_now[i_auth[j][1]]) + P_AUTHORITY_K)
                U[k, j] = min(max(spec.u[k, j] + kp * e[j], GAMMA_LIMITS[0]), GAMMA_LIMITS[1])
        x_next, y = both(x, U[k], spec.d[k], p)
        Y[k] = np.asarray(y).reshape(-1)
        x = np.asarray(x_next).reshape(-1)
        if not np.all(np.isfinite(x)):
            raise SolverError(f"dyno case {spec.label}: the plant became non-finite at t = {k:g} s")
    cols = {"t": np.arange(n_t) * D.DT}
    for j, name in enumerate(D.TEMPERATURES):
        cols[name] = Y[:, plant.output_names.index(name)] + eps_T[:, j]
    tau_tc = spec.params.get("tau_tc", 0.0) if spec.effects.thermocouple_lag else 0.0
    cols["T_cw_in"] = _lag(spec.d[:, 2], tau_tc) + eps_T[:, -1]
    for j, name in enumerate(D.FLOWS):
        cols[name] = Y[:, plant.output_names.index(name)] * (1 + eps_W[:, j])
    for j, name in enumerate(D.INPUTS):
        cols[name] = U[:, j]
    cols["N"], cols["L"] = spec.d[:, 0], spec.d[:, 1]
    cols["W_cw_c"], cols["W_cw_o"] = spec.d[:, 3] * (1 + eps_W[:, 2]), spec.d[:, 4] * (1 + eps_W[:, 3])
    if r.noise_T > 0 or r.noise_flow > 0:  # noise-free data (--noise 0) is logged exactly
        for names, step in (([*D.TEMPERATURES, "T_cw_in"], RESOLUTION_K), ([*D.FLOWS, "W_cw_c", "W_cw_o"], RESOLUTION_FLOW),
                            (["gamma_c", "gamma_o"], RESOLUTION_GAMMA)):
            for name in names:
                cols[name] = np.round(cols[name] / step) * step
    attrs = {"campaign": spec.campaign, "label": spec.label, "samples": n_t, "duration_s": float(n_t - 1), **spec.attrs}
    if spec.campaign == "steady":
        core = [plant.state_names.index(s) for s in SLOW_STATES]
        for h in attrs["holds"]:
            k = int(h["t_end_s"])
            rate = np.abs(plant.rhs(X[k], U[k], spec.d[k], p)[core])
            h["max_rate_K_s"] = float(rate.max())
            h["settled"] = bool(rate.max() < SETTLED_K_PER_S)
            h["true_T_eng"] = X[k, [plant.state_names.index("T_eng1"), plant.state_names.index("T_eng2")]].tolist()
    return {"columns": cols, "attrs": attrs}


def channels() -> list[Channel]:
    """The logged channels (what Fig. 1 measures), their units and roles."""
    out = []

    def add(names, unit, role, interpolation="linear"):
        out.extend(Channel(n, unit, role, source=SOURCE, source_unit=unit, interpolation=interpolation) for n in names)

    add([t for t in D.TEMPERATURES if not t.startswith("T_eng_in")], "degC", "state")
    add(["T_eng_in_c", "T_eng_in_o"], "degC", "output")
    add(D.FLOWS, "kg/s", "output")
    add(["gamma_c", "gamma_o"], "1", "input", "hold")
    add(["Q_ht_c", "Q_ht_o"], "kW", "input", "hold")
    add(["N"], "rpm", "disturbance", "hold")
    add(["L"], "N*m", "disturbance", "hold")
    add(["T_cw_in"], "degC", "disturbance")
    add(["W_cw_c", "W_cw_o"], "kg/s", "disturbance", "hold")
    return out


def canonical_command(*, seed: int, perturb: float, ideal: bool, noise: float, dataset: str) -> str:
    """The ``tmscal datasets make dyno`` command that reproduces a dataset."""
    args = ["tmscal", "datasets", "make", "dyno", "--seed", str(seed), "--perturb", f"{perturb:g}"]
    if ideal:
        args.append("--ideal")
    if noise != 1.0:
        args += ["--noise", f"{noise:g}"]
    return shlex.join(args + ["--dataset", dataset])


def plant_params(seed: int, perturb: float, effects: D.Effects) -> dict:
    """The plant's parameters: nominal, or each scaled by a seeded factor in [1 − F, 1 + F]."""
    params = D.nominal_params(effects)
    if perturb:
        params = D.perturb(params, perturb, np.random.default_rng([seed, 0]))
    return params


def case_specs(seed: int = 0, perturb: float = 0.0, ideal: bool = False, noise: float = 1.0) -> list[CaseSpec]:
    """The campaigns' cases: steady holds, transient segments, validation runs (in that order)."""
    effects = D.Effects.none() if ideal else D.Effects()
    params = plant_params(seed, perturb, effects)
    plant = D.dyno_model(params, effects)
    realism = Realism().scaled(noise)
    specs, i = [], 0
    for N in GRID_N:
        for L in GRID_L:
            specs.append(_steady_spec(i, seed, N, L, params, effects, realism, plant))
            i += 1
    for k, seg in enumerate(TRANSIENT_SEGMENTS):
        specs.append(_transient_spec(i, seed, k, seg, params, effects, realism, plant))
        i += 1
    for k in range(VALIDATION_CASES):
        specs.append(_validation_spec(i, seed, k, params, effects, realism, plant))
        i += 1
    return specs


def make_dyno(seed: int = 0, perturb: float = 0.0, ideal: bool = False, noise: float = 1.0, *, name: str = "dyno",
              jobs: int = 1, scheduler: str | None = None, progress: Progress | None = None) -> Dataset:
    """Simulate the dyno campaigns into a :class:`~tmscal.data.dataset.Dataset`.

    Parameters
    ----------
    seed : int
        Seeds the perturbation, every campaign draw and the sensor noise.
    perturb : float
        Scale every plant parameter (not the fluid properties) by a seeded factor in ``[1 − F, 1 + F]``.
    ideal : bool
        Turn the rig effects off: the plant is then exactly the grey-box model.
    noise : float
        Scale of the sensor noise (1: σ = 0.2 K, 0.5 % of flow; 0: none).
    name : str
    jobs, scheduler, progress
        As :func:`tmscal.plants.make.make_bev`; the result does not depend on them.

    Returns
    -------
    Dataset
        Channels of :func:`channels`; per case ``campaign``, ``label`` and its design (holds with
        their settings and whether the plant settled); provenance with the reproducing command,
        the true parameters and the rig effects.
    """
    specs = case_specs(seed, perturb, ideal, noise)
    with Executor(jobs=jobs, scheduler=scheduler) as ex:
        results = ex.map(simulate_case, specs, progress, description="simulating dyno cases")
    names = list(results[0]["columns"])
    frames = [pd.DataFrame({"case": np.full(len(r["columns"]["t"]), i, dtype=np.int64), **r["columns"]})
              for i, r in enumerate(results)]
    table = pd.concat(frames, ignore_index=True)[["case", *names]]
    spec0 = specs[0]
    units = D.param_units()
    provenance = {
        "plant": "dyno",
        "command_line": canonical_command(seed=seed, perturb=perturb, ideal=ideal, noise=noise, dataset=name),
        "seed": int(seed),
        "perturb": float(perturb),
        "ideal": bool(ideal),
        "effects": spec0.effects.to_dict(),
        "realism": asdict(spec0.realism),
        "fluids": {k: {"fluid": D.FLUID_OF[k], "T_ref_degC": D.T_REF[k]} for k in D.FLUID_OF},
        "controller": {"kind": "P on each bypass ratio over the steady-state feedforward, Kp = 1/(|T_ht - T_hex| + authority)",
                       "authority_K": P_AUTHORITY_K, "filter_s": P_FILTER_S,
                       "gamma_limits": list(GAMMA_LIMITS)},
        "integrator": {"method": "rk4", "substeps": D.SUBSTEPS, "dt_s": D.DT},
        "plant_params": {k: {"value": v, "unit": units[k]} for k, v in spec0.params.items()},
    }
    return Dataset(name=name, table=table, channels=channels(), dt=D.DT, cases=[r["attrs"] for r in results],
                   provenance=provenance)
