"""Datasets from the tracked vehicle: excitation runs of the TMS plant, and bench campaigns of its engine map.

``make_hetv``: each case is a random training segment of driving (:func:`tmscal.plants.hetv_cycle.training_cycle`)
at one ambient, the plant simulated open loop (no controller) with each actuator holding a
random speed for 30–300 s, then jumping, each on its own schedule; from a warm vehicle
(HT 85 °C, LT 50 °C). Logged like a vehicle: thermocouple noise on the temperatures, flow-meter
noise on the flows; the heat rejections are what the ECU computes from its maps (no noise).
Everything in a case follows from ``(seed, case index)``, so a dataset does not depend on how
many jobs made it.

``make_hetv_bench``: a bench campaign of the engine map (:func:`tmscal.plants.hetv_bench.campaign`).
A campaign is a set of steady points, not a time series; the store holds it as a dataset whose
cases are the points, each one sample at ``t = 0`` with no sampling step (``dt`` null) and
``provenance["layout"] = "points"``, so the time-series contract (a table of ``case``, ``t`` and
channels) holds and nothing treats a point as a trajectory.
"""

from __future__ import annotations

import shlex
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from tmscal.data.dataset import Channel, Dataset
from tmscal.errors import ConfigError, SolverError
from tmscal.models.simulate import simulate
from tmscal.parallel import Executor
from tmscal.plants import hetv
from tmscal.plants import hetv_bench as HB
from tmscal.plants import hetv_powertrain as HP
from tmscal.plants import parameters as PA
from tmscal.plants.hetv_cycle import state_durations, training_cycle

DT = 1.0
DEFAULT_AMBIENTS = (25.0, 45.0)
P_AMB = 101.325
"""Ambient pressure of the drive cycles, kPa."""
SOURCE = "tmscal hetv plant (simulated)"
BENCH_SOURCE = "tmscal hetv engine bench map (sampled)"
EXCITATION = {"fan": (0.4, 1.0), "pump_ht": (0.35, 1.0), "pump_lt": (0.35, 1.0)}
"""Range of each actuator's random holds, as a share of its top speed."""
FIXED = {"n_low", "n_high", "P_up", "P_down", "dwell_down", "n_rate", "SOC_0", "SOC_ref", "tau_soc", "P_batt_max",
         "T_ref_ht", "T_ref_lt", "n_ref", "V_c0_ht", "V_c0_lt", "m_a0", "share_mot", "share_gen"}
"""Settings and reference points, not physical properties: ``--perturb`` leaves them as they are."""
RESOLUTION = {"degC": 2.0**-7, "l/min": 2.0**-10, "kg/s": 2.0**-12, "kW": 2.0**-14}
BALANCE_TOLERANCE_PCT = 1.0
LOGGED_OUTPUTS = [k for k in hetv.OUTPUTS if k not in hetv.TEMPERATURES]


@dataclass(frozen=True)
class Realism:
    """Sensor noise: thermocouples σ ``noise_T`` K, flow meters σ ``noise_flow`` of the reading."""

    noise_T: float = 0.2
    noise_flow: float = 0.01

    def scaled(self, k: float) -> "Realism":
        if k < 0:
            raise ConfigError(f"noise scale must be >= 0, got {k}")
        return Realism(self.noise_T * k, self.noise_flow * k)


def plant_params(seed: int, perturb: float) -> tuple[dict, dict]:
    """The plant (with its bench map) and vehicle parameters of ``--seed S --perturb F``."""
    plant, vehicle = hetv.nominal_params(), HP.nominal_vehicle()
    if perturb:
        rng = np.random.default_rng([seed, 0])
        plant, vehicle = (PA.perturbed(q, perturb, rng, fixed=FIXED, efficiencies=True) for q in (plant, vehicle))
    return plant, vehicle


def plant_draw(seed: int, perturb: float):
    """:func:`plant_params` as a :class:`~tmscal.plants.registry.PlantDraw` (the vehicle in ``extras``)."""
    from tmscal.plants.registry import PlantDraw

    plant, vehicle = plant_params(seed, perturb)
    return PlantDraw(plant, {"vehicle": vehicle})


def cycle_loads(draw, ambient: float, *, cycle: str = "hetv_tracked", duration_s: float | None = None, shift: int = 0,
                aux_kW: float = 0.0, p_amb: float = P_AMB) -> np.ndarray:
    """The plant's disturbances over a shipped drive cycle for a closed loop (``plants.registry.CYCLE_LOADS``).

    ``aux_kW`` adds to the vehicle's own auxiliary load ``P_acs``; a cycle without grade or
    terrain columns is driven on the flat road.
    """
    from tmscal.plants.cycles import load_cycle_table

    table = load_cycle_table(cycle)
    n = table.t.size if duration_s is None else min(table.t.size, int(round(duration_s)) + 1)
    cols = {k: np.roll(table.column(k, 0.0), -int(shift))[:n] for k in ("v_kmh", "grade_pct", "f_terrain", "steer")}
    vehicle = dict(draw.extras.get("vehicle") or HP.nominal_vehicle())
    vehicle["P_acs"] = vehicle["P_acs"] + float(aux_kW)
    d, _ = cycle_disturbances(cols, {**hetv.nominal_params(), **draw.params}, vehicle, float(ambient), p_amb)
    return d


def bench_of(plant: dict) -> dict:
    """The bench-map constants among the plant's parameters."""
    return {k: plant[k] for k in HB.BENCH_NAMES}


def cycle_disturbances(cycle: dict, plant: dict, vehicle: dict, T_amb: float, p_amb: float = P_AMB):
    """The plant's disturbances (n_t, 9) over a cycle's columns, and the powertrain signals."""
    loads = HP.drive_loads(cycle, vehicle, bench_of(plant), T_amb, p_amb, DT)
    return hetv.disturbances(loads, T_amb, p_amb, cycle["v_kmh"]), loads


# --- excitation runs -------------------------------------------------------------------------
@dataclass(frozen=True)
class CaseSpec:
    index: int
    seed: int
    T_amb: float
    duration_s: int
    plant: dict
    vehicle: dict
    realism: Realism = field(default_factory=Realism)


def climate_of(T_amb: float) -> str:
    return "hot" if T_amb >= 35.0 else "standard" if T_amb >= 15.0 else "cold"


def _commands(n_t: int, rng: np.random.Generator) -> np.ndarray:
    from tmscal.plants.excitation import piecewise_constant

    tops = (hetv.N_FAN_MAX, hetv.N_PUMP_MAX, hetv.N_PUMP_MAX)
    return np.column_stack([piecewise_constant(n_t, lo * top, hi * top, rng, DT)
                            for (lo, hi), top in zip(EXCITATION.values(), tops)])


def simulate_case(spec: CaseSpec) -> dict:
    """One excitation run: columns and attributes."""
    rng = np.random.default_rng([spec.seed, 1, spec.index])
    cyc = training_cycle(int(rng.integers(1 << 31)), spec.duration_s)
    cols_in = {k: cyc[k].to_numpy(float) for k in ("v_kmh", "grade_pct", "f_terrain", "steer")}
    d, loads = cycle_disturbances(cols_in, spec.plant, spec.vehicle, spec.T_amb)
    n_t = d.shape[0]
    u = _commands(n_t, rng)
    model = hetv.hetv_model(spec.plant, energy=True)
    t = np.arange(n_t) * DT
    res = simulate(model, t, hetv.initial_state(model, spec.T_amb, u[0]), u, d, method="rk4", substeps=hetv.SUBSTEPS)
    if not res.success:
        raise SolverError(f"HETV case {spec.index} ({spec.T_amb:g} degC): {res.message}")
    y = dict(zip(model.output_names, res.y.T))
    E = dict(zip(model.state_names[15:], res.x[-1, 15:]))
    stored = float(y["E_stored"][-1] - y["E_stored"][0])
    gen, out = float(E["E_gen"]), float(E["E_out"])
    balance = {"gen_kJ": gen, "out_kJ": out, "stored_kJ": stored, "residual_kJ": gen - out - stored,
               "residual_pct": 100.0 * abs(gen - out - stored) / max(abs(gen), 1e-9)}
    noise = np.random.default_rng([spec.seed, 2, spec.index])
    r = spec.realism
    cols = {"t": t}
    for k in hetv.TEMPERATURES:
        cols[k] = y[k] + r.noise_T * noise.standard_normal(n_t)
    for k in LOGGED_OUTPUTS:
        cols[k] = y[k] * (1.0 + r.noise_flow * noise.standard_normal(n_t)) if k in ("V_ht", "V_lt", "m_air") else y[k]
    for j, k in enumerate(hetv.ACTUATORS):
        cols[k] = u[:, j]
    for j, k in enumerate(hetv.DISTURBANCES):
        cols[k] = d[:, j]
    for k, unit in zip(hetv.OUTPUTS, hetv.OUTPUT_UNITS):
        if unit in RESOLUTION:
            cols[k] = np.round(cols[k] / RESOLUTION[unit]) * RESOLUTION[unit]
    attrs = {
        "climate": climate_of(spec.T_amb), "T_amb": spec.T_amb, "samples": n_t, "duration_s": float(t[-1]),
        "states_s": state_durations(cyc["state"].to_numpy()), "heat_balance": balance,
        "max_T_high_in": float(y["T_high_in"].max()), "max_T_low_out": float(y["T_low_out"].max()),
        "mean_P_ice_kW": float(np.mean(loads["P_ice"])),
    }
    return {"columns": cols, "attrs": attrs}


def channels() -> list[Channel]:
    """Logged channels: temperatures are states, commands inputs, the powertrain's loads and the
    ambient disturbances, the rest outputs (map heats, radiator heats, flows, powers, speeds)."""
    out = [Channel(k, "degC", "state", source=SOURCE, source_unit="degC") for k in hetv.TEMPERATURES]
    out += [Channel(k, "rpm", "input", source=SOURCE, source_unit="rpm", interpolation="hold") for k in hetv.ACTUATORS]
    out += [Channel(k, u, "disturbance", source=SOURCE, source_unit=u, interpolation="hold")
            for k, u in zip(hetv.DISTURBANCES, hetv.DISTURBANCE_UNITS)]
    units = dict(zip(hetv.OUTPUTS, hetv.OUTPUT_UNITS))
    out += [Channel(k, units[k], "output", source=SOURCE, source_unit=units[k]) for k in LOGGED_OUTPUTS]
    return out


def check_options(cases: int, perturb: float, ambients, duration_s: int) -> tuple[float, ...]:
    if isinstance(cases, bool) or not isinstance(cases, (int, np.integer)) or cases < 1:
        raise ConfigError(f"cases must be a whole number >= 1, got {cases!r}")
    if not 0.0 <= perturb < 1.0:
        raise ConfigError(f"perturb must be in [0, 1), got {perturb}")
    if not 60 <= duration_s <= 36_000:
        raise ConfigError(f"duration must be 60..36000 s, got {duration_s}")
    ambients = tuple(float(a) for a in (DEFAULT_AMBIENTS if ambients is None else ambients))
    if not ambients or any(not -30.0 <= a <= 50.0 for a in ambients):
        raise ConfigError(f"ambients must be one or more temperatures in [-30, 50] degC (the bench map's range), got {list(ambients)}")
    return ambients


def canonical_command(**kw) -> str:
    args = ["tmscal", "datasets", "make", "hetv", "--cases", str(kw["cases"]), "--seed", str(kw["seed"]),
            "--perturb", f"{kw['perturb']:g}", f"--ambients={','.join(f'{a:g}' for a in kw['ambients'])}",
            "--duration", str(kw["duration_s"]), "--dataset", kw["dataset"]]
    if kw.get("noise", 1.0) != 1.0:
        args += ["--noise", f"{kw['noise']:g}"]
    return shlex.join(args)


def make_hetv(cases: int = 8, seed: int = 0, perturb: float = 0.0, ambients=None, duration_s: int = 1800, noise: float = 1.0,
              jobs: int = 1, progress=None, *, name: str = "hetv", scheduler: str | None = None) -> Dataset:
    """Excitation runs of the HETV TMS plant (see the module notes).

    Parameters
    ----------
    cases : int
        Number of runs of ``duration_s`` s at 1 s.
    seed : int
        Seeds the plant perturbation and every run (run ``i`` from ``(seed, i)``).
    perturb : float
        Scale every physical parameter (plant, bench map, vehicle) by a seeded factor in ``[1 − F, 1 + F]``.
    ambients : sequence of float, optional
        Ambient temperatures the runs cycle through (default 25 and 45 degC, the seed's).
    duration_s : int
    noise : float
        Scale of the sensor noise (0: none).
    jobs, progress, name, scheduler
        As for :func:`tmscal.plants.make.make_bev`.
    """
    ambients = check_options(cases, perturb, ambients, duration_s)
    realism = Realism().scaled(noise)
    plant, vehicle = plant_params(seed, perturb)
    specs = [CaseSpec(i, int(seed), ambients[i % len(ambients)], int(duration_s), plant, vehicle, realism) for i in range(cases)]
    with Executor(jobs=jobs, scheduler=scheduler) as ex:
        results = ex.map(simulate_case, specs, progress, description="simulating HETV runs")
    names = list(results[0]["columns"])
    n_t = len(results[0]["columns"]["t"])
    table = pd.DataFrame({"case": np.repeat(np.arange(len(results), dtype=np.int64), n_t),
                          **{k: np.concatenate([r["columns"][k] for r in results]) for k in names}})
    case_attrs = [{"label": f"case{i:03d}-{r['attrs']['climate']}", **r["attrs"]} for i, r in enumerate(results)]
    model = hetv.hetv_model(plant)
    provenance = {
        "plant": "hetv",
        "command_line": canonical_command(cases=cases, seed=seed, perturb=perturb, ambients=ambients, duration_s=duration_s,
                                          dataset=name, noise=noise),
        "seed": int(seed), "perturb": float(perturb), "ambients_degC": list(ambients), "duration_s": int(duration_s),
        "p_amb_kPa": P_AMB, "excitation": {k: list(v) for k, v in EXCITATION.items()}, "realism": asdict(realism),
        "integrator": {"method": "rk4", "substeps": hetv.SUBSTEPS, "fastest_eigenvalue_per_s": hetv.fastest_eigenvalue(model)},
        "plant_params": {k: {"value": v, "unit": hetv.PARAMS[k][1]} for k, v in plant.items()},
        "vehicle_params": vehicle,
    }
    return Dataset(name=name, table=table, channels=channels(), dt=DT, cases=case_attrs, provenance=provenance)


# --- bench campaigns ---------------------------------------------------------------------------
def bench_command(*, seed: int, perturb: float, points: int, noise: float, dataset: str) -> str:
    args = ["tmscal", "datasets", "make", "hetv-bench", "--seed", str(seed), "--perturb", f"{perturb:g}",
            "--points", str(points), "--dataset", dataset]
    if noise != 1.0:
        args += ["--noise", f"{noise:g}"]
    return shlex.join(args)


def make_hetv_bench(seed: int = 0, perturb: float = 0.0, points: int = HB.N_POINTS, noise: float = 1.0, *,
                    name: str = "hetv-bench") -> Dataset:
    """A bench campaign of the HETV engine map: ``points`` steady points, one case each.

    Parameters
    ----------
    seed : int
        Seeds the map perturbation (as ``datasets make hetv`` draws it), the design and the noise.
    perturb : float
        Scale every constant of the map (and the plant) by a seeded factor in ``[1 − F, 1 + F]``.
    points : int
        Number of steady points (the seed's Table S2: 1146).
    noise : float
        Scale of the noise (1: σ = 1 % of each output's range over the campaign).
    """
    if not 0.0 <= perturb < 1.0:
        raise ConfigError(f"perturb must be in [0, 1), got {perturb}")
    if points < 10:
        raise ConfigError(f"points must be >= 10, got {points}")
    plant, _ = plant_params(seed, perturb)
    E, Q, _, sigma = HB.campaign(seed, bench_of(plant), points, noise)
    table = pd.DataFrame({"case": np.arange(points, dtype=np.int64), "t": np.zeros(points),
                          **{k: E[:, j] for j, k in enumerate(HB.INPUTS)}, **{k: Q[:, j] for j, k in enumerate(HB.OUTPUTS)}})
    chans = [Channel(k, u, "input", source=BENCH_SOURCE, source_unit=u, interpolation="hold") for k, u in zip(HB.INPUTS, HB.INPUT_UNITS)]
    chans += [Channel(k, "kW", "output", source=BENCH_SOURCE, source_unit="kW") for k in HB.OUTPUTS]
    provenance = {
        "plant": "hetv-bench", "layout": "points",
        "layout_note": "a bench campaign: each case is one steady point (one sample at t = 0), not a time series",
        "command_line": bench_command(seed=seed, perturb=perturb, points=points, noise=noise, dataset=name),
        "seed": int(seed), "perturb": float(perturb), "points": int(points),
        "ranges": {k: [v[0], v[1]] for k, v in HB.RANGES.items()},
        "design": "load fraction and speed Chebyshev-spaced, Temp_out, Temp_env, Pres_env space-filling (scrambled Sobol)",
        "noise_sigma_kW": dict(zip(HB.OUTPUTS, sigma.tolist())), "noise_share_of_range": HB.NOISE_SHARE * noise,
        "map_params": {k: {"value": plant[k], "unit": HB.BENCH[k][1]} for k in HB.BENCH_NAMES},
    }
    return Dataset(name=name, table=table, channels=chans, dt=None, cases=[{"label": f"p{i:04d}"} for i in range(points)],
                   provenance=provenance)
