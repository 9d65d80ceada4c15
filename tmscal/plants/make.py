"""Make a dataset from the BEV plant: designed cases over the WLTC, logged like a bench.

Each case is 1800 s of the WLTC class 3b (rotated by a random offset, so cases do not share
one load history; the cycle starts and ends at standstill, so the rotation is continuous)
with a random auxiliary electrical load, at a constant ambient, from every temperature at
ambient, under one configuration's designed excitation
(:mod:`tmscal.plants.excitation`). The plant is simulated noise-free with its heat balance
(:func:`tmscal.plants.bev.bev_energy_model`); then the sensors are applied: thermocouple
noise, flow-meter noise in proportion to the reading, and a seeded high-frequency ripple on
temperatures and flows standing in for the simulator's numerical jitter the thesis filtered
out (:class:`Realism`). Everything in a case follows from ``(seed, case index)`` alone, so a
dataset does not depend on how many jobs made it.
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
from tmscal.plants import bev
from tmscal.plants.cycles import load_cycle
from tmscal.plants.excitation import BY_NAME, CONFIGURATIONS, actuator_settings
from tmscal.plants.vehicle import drive_loads, nominal_vehicle
from tmscal.progress import Progress

DURATION_S = 1800
DT = 1.0
DEFAULT_AMBIENTS = (35.0, -15.0)
P_AUX_KW = (0.5, 3.0)
"""Range of the per-case auxiliary electrical load (HVAC, 12 V net), kW."""
CYCLE = "wltc_class3b"
SOURCE = "tmscal bev plant (simulated)"
RESOLUTION = {"degC": 2.0**-7, "l/min": 2.0**-10, "kW": 2.0**-17, "A": 2.0**-7}
"""Logger resolution per unit (about 0.008 K, 0.001 l/min, 0.008 W, 0.008 A): measured channels
are stored as whole multiples of these binary steps, far below the sensor noise, which keeps
the table's float64 columns compressible. Commands, speed and traction power are stored as computed."""


@dataclass(frozen=True)
class Realism:
    """Sensor effects applied to the simulated signals.

    Attributes
    ----------
    noise_T : float
        Thermocouple noise, standard deviation in K.
    noise_flow : float
        Flow-meter noise, standard deviation as a share of the reading.
    jitter_T : float
        Amplitude (K) of the ripple on temperatures: a sum of three sines at random
        frequencies between 0.1 and 0.45 Hz and random phases, scaled to this peak.
    jitter_flow : float
        Amplitude of the ripple on flows, as a share of the reading.
    """

    noise_T: float = 0.1
    noise_flow: float = 0.01
    jitter_T: float = 0.05
    jitter_flow: float = 0.005

    def scaled(self, noise: float = 1.0, jitter: float = 1.0) -> "Realism":
        """Noise amplitudes times ``noise``, ripple amplitudes times ``jitter`` (0 turns either off)."""
        if not (0 <= noise < float("inf") and 0 <= jitter < float("inf")):
            raise ConfigError(f"noise and jitter scales must be finite and >= 0, got {noise} and {jitter}")
        return Realism(self.noise_T * noise, self.noise_flow * noise, self.jitter_T * jitter, self.jitter_flow * jitter)


def climate_of(T_amb: float) -> str:
    """``"hot"`` at 25 degC and above, ``"cold"`` at 5 degC and below, else ``"mild"``."""
    return "hot" if T_amb >= 25.0 else "cold" if T_amb <= 5.0 else "mild"


def case_plan(cases: int, ambients) -> list[tuple[str, float]]:
    """``(configuration, T_amb)`` per case: ambients alternate, configurations advance every round of ambients.

    Cycling through configurations × ambients this way keeps both as even as the number of cases allows.
    """
    n_a = len(ambients)
    return [(CONFIGURATIONS[(i // n_a) % len(CONFIGURATIONS)].name, float(ambients[i % n_a])) for i in range(cases)]


@dataclass(frozen=True)
class CaseSpec:
    """Everything one case needs; picklable, so it can go to another process."""

    index: int
    seed: int
    configuration: str
    T_amb: float
    plant: dict
    vehicle: dict
    realism: Realism = field(default_factory=Realism)


@dataclass
class CaseResult:
    """One simulated case: the logged columns, its attributes and its truth checks."""

    columns: dict
    attrs: dict


def _ripple(n_t: int, rng: np.random.Generator) -> np.ndarray:
    """Three sines at random frequencies in [0.1, 0.45] Hz and random phases, peak-normalised, shape (n_t,)."""
    t = np.arange(n_t) * DT
    f = rng.uniform(0.1, 0.45, 3)
    phase = rng.uniform(0, 2 * np.pi, 3)
    r = np.sin(2 * np.pi * f[:, None] * t[None, :] + phase[:, None]).sum(axis=0)
    return r / np.max(np.abs(r))


def drive_disturbances(T_amb: float, plant: dict, vehicle: dict, P_aux_kW: float, *, cycle: str = CYCLE,
                       shift: int = 0, duration_s: float | None = None, dt: float = DT) -> np.ndarray:
    """The BEV plant's disturbances over a drive cycle: ``[T_amb, v, I_bat, P_trac]`` per sample.

    The one source of the loads for ``datasets make bev`` and for closed loops on the BEV plant.

    Parameters
    ----------
    T_amb : float
        Ambient temperature, degC, constant.
    plant, vehicle : dict
        BEV plant and vehicle parameters (the loss maps, pack resistance, road load).
    P_aux_kW : float
        Auxiliary electrical load (HVAC, 12 V net), kW.
    cycle : str
        A shipped drive cycle (:func:`tmscal.plants.cycles.load_cycle`), sampled at ``dt`` = 1 s.
    shift : int
        Rotate the cycle by this many samples (it starts and ends at standstill, so the rotation is continuous).
    duration_s : float, optional
        Keep the first ``duration_s`` s of the (rotated) cycle; default the whole cycle.

    Returns
    -------
    ndarray, shape (n_t, 4)
    """
    if dt != DT:
        raise ConfigError(f"drive cycles are sampled at {DT:g} s, got dt = {dt:g} s")
    _, v_cycle = load_cycle(cycle)
    if not 0 <= shift < len(v_cycle) - 1:
        raise ConfigError(f"cycle shift must be in [0, {len(v_cycle) - 2}] samples, got {shift}")
    v = np.r_[v_cycle[shift:-1], v_cycle[:shift + 1]] if shift else np.array(v_cycle)
    loads = drive_loads(v, vehicle, plant, P_aux_kW, dt)
    d = np.column_stack([np.full(len(v), float(T_amb)), v, loads["I_bat"], loads["P_trac"]])
    if duration_s is None:
        return d
    n_t = int(round(duration_s / dt)) + 1
    if not 2 <= n_t <= len(v):
        raise ConfigError(f"cycle {cycle!r} lasts {(len(v) - 1) * dt:g} s; duration_s = {duration_s:g} s is outside (0, that]")
    return d[:n_t]


def _inputs(spec: CaseSpec, rng: np.random.Generator):
    n_t = DURATION_S + 1
    u = actuator_settings(BY_NAME[spec.configuration], n_t, rng, DT)
    _, v_cycle = load_cycle(CYCLE)
    shift = int(rng.integers(0, len(v_cycle) - 1))
    aux = float(rng.uniform(*P_AUX_KW))
    d = drive_disturbances(spec.T_amb, spec.plant, spec.vehicle, aux, shift=shift)
    return u, d, shift, aux


def simulate_case(spec: CaseSpec) -> CaseResult:
    """Simulate one case and log it: noise-free plant, then the sensors of ``spec.realism``."""
    rng = np.random.default_rng([spec.seed, 1, spec.index])
    u, d, shift, aux = _inputs(spec, rng)
    model = bev.bev_energy_model(spec.plant)
    n_t = u.shape[0]
    t = np.arange(n_t) * DT
    x0 = np.r_[np.full(8, spec.T_amb), u[0], np.zeros(len(bev.HEAT_TERMS))]
    res = simulate(model, t, x0, u, d, method="rk4", substeps=bev.SUBSTEPS)
    if not res.success:
        raise SolverError(f"BEV case {spec.index} ({spec.configuration}, {spec.T_amb:g} degC): {res.message}")
    names = model.output_names
    y = dict(zip(names, res.y.T))
    E = dict(zip(model.state_names[13:], res.x[-1, 13:]))
    stored = float(y["E_stored"][-1] - y["E_stored"][0])
    gen, out = E["E_gen"], E["E_rad"] + E["E_chil"] + E["E_amb"]
    balance = {
        "gen_kJ": gen, "rad_kJ": E["E_rad"], "chil_kJ": E["E_chil"], "amb_kJ": E["E_amb"], "stored_kJ": stored,
        "residual_kJ": gen - out - stored, "residual_pct": 100.0 * abs(gen - out - stored) / abs(gen),
    }
    split_err = float(np.max(np.abs(y["m_2"] - bev.SPLIT * y["m_1"]) + np.abs(y["m_1"] - y["m_2"] - y["m_3"])))

    noise = np.random.default_rng([spec.seed, 2, spec.index])
    r = spec.realism
    cols = {"t": t}
    for k in bev.TEMPERATURES:
        cols[k] = y[k] + r.noise_T * noise.standard_normal(n_t) + r.jitter_T * _ripple(n_t, noise)
    for k in bev.FLOWS:
        rel = r.noise_flow * noise.standard_normal(n_t) + r.jitter_flow * _ripple(n_t, noise)
        cols[k] = y[k] * (1.0 + rel)
    for k in bev.POWERS:
        cols[k] = y[k]
    for j, k in enumerate(bev.ACTUATORS):
        cols[k] = u[:, j]
    for j, k in enumerate(bev.DISTURBANCES):
        cols[k] = d[:, j]
    for group, unit in ((bev.TEMPERATURES, "degC"), (bev.FLOWS, "l/min"), (bev.POWERS, "kW"), (["I_bat"], "A")):
        for k in group:
            cols[k] = np.round(cols[k] / RESOLUTION[unit]) * RESOLUTION[unit]
    attrs = {
        "configuration": spec.configuration,
        "climate": climate_of(spec.T_amb),
        "T_amb": spec.T_amb,
        "samples": n_t,
        "duration_s": float(t[-1] - t[0]),
        "cycle_shift_s": shift,
        "P_aux_kW": aux,
        "heat_balance": balance,
        "split_max_abs_error": split_err,
        "Q_cpl_mean_kW": float(np.mean(y["Q_cpl"])),
    }
    return CaseResult(cols, attrs)


def channels() -> list[Channel]:
    """The logged channels with units and roles.

    Temperatures are ``state``; flows are ``output``: in the plant they are algebraic functions
    of the pump and valve positions, which follow the commands through lags of seconds, so a
    model may treat them as outputs ``y = g(x, u, d)`` or, with those lags, as states.
    """
    out = []

    def add(names, unit, role, interpolation="linear"):
        out.extend(Channel(n, unit, role, source=SOURCE, source_unit=unit, interpolation=interpolation) for n in names)

    add(bev.TEMPERATURES, "degC", "state")
    add(bev.FLOWS, "l/min", "output")
    add(bev.POWERS, "kW", "output")
    add(bev.ACTUATORS[:3], "1", "input", "hold")
    add(bev.ACTUATORS[3:], "rpm", "input", "hold")
    for name, unit in zip(bev.DISTURBANCES, ["degC", "km/h", "A", "kW"]):
        add([name], unit, "disturbance", "hold")
    return out


def canonical_command(*, cases: int, seed: int, perturb: float, ambients, dataset: str,
                      noise: float = 1.0, jitter: float = 1.0) -> str:
    """The ``tmscal datasets make bev`` command that reproduces a dataset (options that change no value left out)."""
    args = ["tmscal", "datasets", "make", "bev", "--cases", str(cases), "--seed", str(seed), "--perturb", f"{perturb:g}",
            f"--ambients={','.join(f'{a:g}' for a in ambients)}", "--dataset", dataset]
    if noise != 1.0:
        args += ["--noise", f"{noise:g}"]
    if jitter != 1.0:
        args += ["--jitter", f"{jitter:g}"]
    return shlex.join(args)


def plant_params(seed: int, perturb: float) -> tuple[dict, dict]:
    """The plant and vehicle parameters of a dataset: nominal, or each scaled by a seeded factor in [1 − F, 1 + F]."""
    plant, vehicle = bev.nominal_params(), nominal_vehicle()
    if perturb:
        rng = np.random.default_rng([seed, 0])
        plant, vehicle = bev.perturb(plant, perturb, rng), bev.perturb(vehicle, perturb, rng)
    return plant, vehicle


def plant_draw(seed: int, perturb: float):
    """:func:`plant_params` as a :class:`~tmscal.plants.registry.PlantDraw` (the vehicle in ``extras``)."""
    from tmscal.plants.registry import PlantDraw

    plant, vehicle = plant_params(seed, perturb)
    return PlantDraw(plant, {"vehicle": vehicle})


def cycle_loads(draw, ambient: float, *, cycle: str = CYCLE, duration_s: float | None = None, shift: int = 0,
                aux_kW: float = 1.5) -> np.ndarray:
    """The BEV's disturbances over a drive cycle for a closed loop: :func:`drive_disturbances` of a
    :class:`~tmscal.plants.registry.PlantDraw` (the plant's parameters with recipe overrides, its vehicle)."""
    return drive_disturbances(ambient, {**bev.nominal_params(), **draw.params}, draw.extras.get("vehicle") or nominal_vehicle(),
                              aux_kW, cycle=cycle, shift=shift, duration_s=duration_s)


def check_options(cases: int, perturb: float, ambients) -> tuple[float, ...]:
    """Validate the options of :func:`make_bev`; return the ambients (the default climates for None)."""
    if isinstance(cases, bool) or not isinstance(cases, (int, np.integer)) or cases < 1:
        raise ConfigError(f"cases must be a whole number >= 1, got {cases!r}")
    if not 0.0 <= perturb < 1.0:
        raise ConfigError(f"perturb must be in [0, 1), got {perturb}")
    ambients = tuple(float(a) for a in (DEFAULT_AMBIENTS if ambients is None else ambients))
    if not ambients or any(not -30.0 <= a <= 50.0 for a in ambients):
        raise ConfigError(f"ambients must be one or more temperatures in [-30, 50] degC, got {list(ambients)}")
    return ambients


def make_bev(cases: int = 48, seed: int = 0, perturb: float = 0.0, ambients=None, jobs: int = 1,
             progress: Progress | None = None, *, name: str = "bev", noise: float = 1.0, jitter: float = 1.0,
             scheduler: str | None = None) -> Dataset:
    """Simulate ``cases`` cases of the BEV plant into a :class:`~tmscal.data.dataset.Dataset`.

    Parameters
    ----------
    cases : int
        Number of cases, 1800 s each, sampled at 1 s.
    seed : int
        Seeds the plant perturbation and every case (case ``i`` from ``(seed, i)``).
    perturb : float
        Scale every plant and vehicle parameter by a seeded factor in ``[1 − perturb, 1 + perturb]``.
    ambients : sequence of float, optional
        Ambient temperatures (degC) the cases cycle through; default hot 35 and cold −15.
    jobs : int
        Worker processes (:class:`tmscal.parallel.Executor`); the result does not depend on it.
    progress : Progress, optional
    name : str
        The dataset's name.
    noise, jitter : float
        Scales of the sensor noise and of the ripple (:class:`Realism`); 0 turns them off.
    scheduler : str, optional
        A Dask scheduler address to run the cases on instead of local processes.

    Returns
    -------
    Dataset
        Channels of :func:`channels`; per case ``label``, ``configuration``, ``climate``,
        ``T_amb``, the load draw, the heat balance (kJ) and the noise-free flow-split error;
        provenance with the reproducing command and the plant's true parameters.
    """
    ambients = check_options(cases, perturb, ambients)
    realism = Realism().scaled(noise, jitter)
    plant, vehicle = plant_params(seed, perturb)
    specs = [CaseSpec(i, int(seed), cfg, amb, plant, vehicle, realism) for i, (cfg, amb) in enumerate(case_plan(cases, ambients))]
    with Executor(jobs=jobs, scheduler=scheduler) as ex:
        results = ex.map(simulate_case, specs, progress, description="simulating BEV cases")

    names = list(results[0].columns)
    n_t = len(results[0].columns["t"])
    values = np.empty((len(names), len(results) * n_t))
    for i, r in enumerate(results):
        for j, k in enumerate(names):
            values[j, i * n_t : (i + 1) * n_t] = r.columns[k]
        r.columns = None  # the table holds it now
    table = pd.DataFrame({"case": np.repeat(np.arange(len(results), dtype=np.int64), n_t), **dict(zip(names, values))})
    case_attrs = [{"label": f"case{i:03d}-{r.attrs['configuration']}-{r.attrs['climate']}", **r.attrs}
                  for i, r in enumerate(results)]
    model = bev.bev_model(plant)
    provenance = {
        "plant": "bev",
        "command_line": canonical_command(cases=cases, seed=seed, perturb=perturb, ambients=ambients, dataset=name,
                                          noise=noise, jitter=jitter),
        "seed": int(seed),
        "perturb": float(perturb),
        "ambients_degC": list(ambients),
        "cycle": CYCLE,
        "duration_s": DURATION_S,
        "split": bev.SPLIT,
        "realism": asdict(realism),
        "configurations": {c.name: {"description": c.description, "ranges": c.ranges} for c in CONFIGURATIONS},
        "integrator": {"method": "rk4", "substeps": bev.SUBSTEPS, "fastest_eigenvalue_per_s": bev.fastest_eigenvalue(model)},
        "plant_params": {k: {"value": v, "unit": bev.PLANT[k][1]} for k, v in plant.items()},
        "vehicle_params": vehicle,
    }
    return Dataset(name=name, table=table, channels=channels(), dt=DT, cases=case_attrs, provenance=provenance)
