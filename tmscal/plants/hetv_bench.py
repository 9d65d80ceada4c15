"""The HETV engine's bench map: heat rejected to coolant by its five engine-related parts.

The map stands for the bench test data of the seed's Fig. S3 (a powertrain bench, extended
by a combustion and heat-transfer model): the heat (kW) the engine block, the first-stage,
inter-stage and second-stage intercoolers and the oil cooler reject to their coolant, as a
smooth function of ``E = [T_eng, n_eng, T_out, T_env, p_env]`` (engine torque N·m, speed
r/min, the part's coolant outlet temperature degC, ambient temperature degC and pressure kPa).

Structure (each factor smooth; the constants are :data:`BENCH`):

- brake power ``P_b = T·n/9550`` (seed eq. S5) and friction plus pumping power
  ``P_fr = Pfr0 + Pfr2·(n/n_ref)²``; fuel power by a Willans line ``P_f = (P_b + P_fr)/η_i``;
- load fraction ``λ = T/T_max(n)`` on the full-load curve ``T_max = T_peak − k_tmax·(n − n_tpk)²``;
- block: ``k_blk·P_f``; oil cooler: ``k_oil·P_f + k_ofr·P_fr`` (friction heats the oil);
- intercoolers: charge-air heat ``k_ic·P_f·(a_lin·λ + (1 − a_lin)·λ²)`` (boost rises with load, so
  the charge air is hotter and more of it: nothing at zero load, most at full load);
- each part times ``(1 − β·(T_out − T_ref))·(1 + γ·(T_env − 25))·(101.325/p_env)^κ``: a hotter
  coolant takes less heat, a hotter or thinner ambient makes the turbochargers work harder.

The three weak inputs move the heat by about ±1–1.5 % each over the campaign's ranges. That
is a choice measured against the GRNN: a Nadaraya–Watson regressor on 1146 points with 1 %
noise keeps R² ≥ 0.996 on held-out points only while three of its five inputs matter this
little (measured over 40 campaign seeds: R² ≥ 0.9964 on every output; with five times these
effects the same GRNN gives R² 0.993–0.996, and with none 0.997–0.998). The plant takes the
radiators' ambient dependence from the air, which is where most of it is.

A bench campaign (:func:`campaign`) samples the map like the seed's Table S2: 1146 steady
points over :data:`RANGES`, load fraction and speed spaced like a Chebyshev grid (denser at
zero and full load and at the speed limits, where a bench measures the full-load and motoring
lines and where a kernel regressor's boundary bias is largest), the other three inputs
space-filling (a scrambled Sobol sequence), every output with Gaussian noise of 1 % of its
range over the campaign.
"""

from __future__ import annotations

import warnings

import numpy as np

INPUTS = ["T_eng", "n_eng", "T_out", "T_env", "p_env"]
INPUT_UNITS = ["N*m", "rpm", "degC", "degC", "kPa"]
OUTPUTS = ["Q_blk", "Q_ic1", "Q_ici", "Q_ic2", "Q_oil"]
DESCRIPTIONS = {
    "T_eng": "engine torque", "n_eng": "engine speed", "T_out": "the part's coolant outlet temperature",
    "T_env": "ambient temperature", "p_env": "ambient pressure",
    "Q_blk": "engine block (cylinder liners, head) to high-temperature coolant",
    "Q_ic1": "first-stage intercooler (after the low-pressure compressor) to high-temperature coolant",
    "Q_ici": "inter-stage intercooler (after the high-pressure compressor) to high-temperature coolant",
    "Q_ic2": "second-stage intercooler (charge-air aftercooler) to low-temperature coolant",
    "Q_oil": "engine oil cooler to low-temperature coolant",
}
RANGES = {"T_eng": (0.0, None), "n_eng": (1000.0, 4000.0), "T_out": (40.0, 120.0), "T_env": (0.0, 50.0), "p_env": (80.0, 102.0)}
"""The campaign's ranges; torque runs from zero to the full-load curve at each speed."""
N_POINTS = 1146
NOISE_SHARE = 0.01
"""Noise standard deviation of each output, as a share of its range over the campaign."""

BENCH = {
    # name: (value, unit, description); the engine and its heat rejection
    "T_peak": (2100.0, "N*m", "peak of the full-load torque curve"),
    "n_tpk": (2600.0, "rpm", "speed of the torque peak"),
    "k_tmax": (8e-5, "N*m/rpm^2", "fall of full-load torque away from n_tpk"),
    "n_ref": (3800.0, "rpm", "reference speed of the friction law"),
    "Pfr0": (20.0, "kW", "friction and pumping power at standstill of the crank (extrapolated)"),
    "Pfr2": (65.0, "kW", "friction and pumping power rise to n_ref"),
    "eta_i": (0.46, "1", "indicated efficiency (slope of the Willans line)"),
    "k_blk": (0.09, "1", "share of fuel power to the block coolant"),
    "k_ic1": (0.069, "1", "first-stage intercooler heat per fuel power at full load"),
    "k_ici": (0.041, "1", "inter-stage intercooler heat per fuel power at full load"),
    "k_ic2": (0.048, "1", "second-stage intercooler heat per fuel power at full load"),
    "a_lin": (0.55, "1", "linear share of the charge-air heat's rise with load fraction"),
    "k_oil": (0.028, "1", "share of fuel power to the oil cooler"),
    "k_ofr": (0.25, "1", "share of friction power to the oil cooler"),
    "beta_blk": (3e-4, "1/K", "block: relative fall of heat per K of coolant outlet"),
    "beta_ic": (3e-4, "1/K", "intercoolers: relative fall of heat per K of coolant outlet"),
    "beta_oil": (4e-4, "1/K", "oil cooler: relative fall of heat per K of coolant outlet"),
    "gamma_blk": (2e-4, "1/K", "block: relative rise of heat per K of ambient"),
    "gamma_ic": (4e-4, "1/K", "intercoolers: relative rise of heat per K of ambient"),
    "kappa_blk": (0.03, "1", "block: exponent of the ambient pressure ratio 101.325/p_env"),
    "kappa_ic": (0.03, "1", "intercoolers: exponent of the ambient pressure ratio"),
    "T_ref_ht": (90.0, "degC", "coolant outlet temperature of the high-temperature parts' reference"),
    "T_ref_lt": (60.0, "degC", "coolant outlet temperature of the low-temperature parts' reference"),
}
BENCH_NAMES = list(BENCH)


def nominal_bench() -> dict[str, float]:
    """The nominal map constants by name (units in :data:`BENCH`)."""
    return {k: v[0] for k, v in BENCH.items()}


def full_load_torque(n, b: dict):
    """Full-load torque (N·m) at engine speed ``n`` (r/min); floats, arrays or CasADi symbols."""
    return b["T_peak"] - b["k_tmax"] * (n - b["n_tpk"]) ** 2


def heat(E, b: dict):
    """The five heat rejections (kW) at ``E``.

    Parameters
    ----------
    E : sequence of five (floats, arrays of one shape, or CasADi symbols)
        ``T_eng, n_eng, T_out, T_env, p_env``. ``T_out`` may itself be a sequence of five, one
        coolant outlet temperature per part (the plant's use); the bench holds them equal.
    b : dict
        Map constants (:data:`BENCH`).

    Returns
    -------
    list of five
        ``Q_blk, Q_ic1, Q_ici, Q_ic2, Q_oil`` in kW, of the type of the inputs.
    """
    T, n, T_out, T_env, p_env = E
    T_out = list(T_out) if isinstance(T_out, (list, tuple)) else [T_out] * 5
    P_b = T * n / 9550.0
    P_fr = b["Pfr0"] + b["Pfr2"] * (n / b["n_ref"]) ** 2
    P_f = (P_b + P_fr) / b["eta_i"]
    lam = T / full_load_torque(n, b)
    charge = P_f * (b["a_lin"] * lam + (1 - b["a_lin"]) * lam**2)
    alt = 101.325 / p_env
    amb_blk = (1 + b["gamma_blk"] * (T_env - 25.0)) * alt ** b["kappa_blk"]
    amb_ic = (1 + b["gamma_ic"] * (T_env - 25.0)) * alt ** b["kappa_ic"]
    hot = lambda beta, To, ref: 1 - beta * (To - ref)  # noqa: E731
    return [
        b["k_blk"] * P_f * hot(b["beta_blk"], T_out[0], b["T_ref_ht"]) * amb_blk,
        b["k_ic1"] * charge * hot(b["beta_ic"], T_out[1], b["T_ref_ht"]) * amb_ic,
        b["k_ici"] * charge * hot(b["beta_ic"], T_out[2], b["T_ref_ht"]) * amb_ic,
        b["k_ic2"] * charge * hot(b["beta_ic"], T_out[3], b["T_ref_lt"]) * amb_ic,
        (b["k_oil"] * P_f + b["k_ofr"] * P_fr) * hot(b["beta_oil"], T_out[4], b["T_ref_lt"]),
    ]


def heat_array(E: np.ndarray, b: dict) -> np.ndarray:
    """:func:`heat` on rows of ``E``, shape (n, 5) -> (n, 5)."""
    E = np.asarray(E, dtype=float)
    return np.column_stack(heat(list(E.T), b))


def campaign(seed: int, b: dict, n: int = N_POINTS, noise: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sample a bench campaign of ``n`` steady points.

    Parameters
    ----------
    seed : int
        Seeds the design (scrambled Sobol) and the noise.
    b : dict
        Map constants.
    n : int
    noise : float
        Scale of the measurement noise (1: σ = 1 % of each output's range; 0: none).

    Returns
    -------
    E : ndarray, shape (n, 5)
        The inputs of each point (columns :data:`INPUTS`).
    Q : ndarray, shape (n, 5)
        The measured heat rejections (kW; noise added).
    Q_true : ndarray, shape (n, 5)
        The map's values.
    sigma : ndarray, shape (5,)
        The noise standard deviation of each output (kW).
    """
    from scipy.stats import qmc

    rng = np.random.default_rng([seed, 16])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # balance needs n a power of 2; a prefix is still space-filling
        u = qmc.Sobol(5, scramble=True, seed=rng).random(n)
    cheb = lambda v: 0.5 * (1 - np.cos(np.pi * v))  # noqa: E731
    n_lo, n_hi = RANGES["n_eng"]
    speed = n_lo + (n_hi - n_lo) * cheb(u[:, 1])
    torque = cheb(u[:, 0]) * full_load_torque(speed, b)
    rest = [RANGES[k][0] + (RANGES[k][1] - RANGES[k][0]) * u[:, 2 + i] for i, k in enumerate(INPUTS[2:])]
    E = np.column_stack([torque, speed, *rest])
    Q_true = heat_array(E, b)
    sigma = NOISE_SHARE * noise * (Q_true.max(axis=0) - Q_true.min(axis=0))
    Q = Q_true + sigma * rng.standard_normal(Q_true.shape)
    return E, Q, Q_true, sigma


def noise_free(ds, E) -> np.ndarray:
    """The map's own values at inputs ``E`` (n, 5) of a ``datasets make hetv-bench`` dataset
    (its constants are in ``provenance["map_params"]``), shape (n, 5) in :data:`OUTPUTS` order."""
    b = {k: v["value"] for k, v in ds.provenance["map_params"].items()}
    return heat_array(E, b)
