"""The two-step grey-box identification, step by step, on noise-free data of the grey-box model
(the dyno plant with --ideal) against its true parameters; the filtered least squares on a case
solved by hand; the invariance; the one-flow heater; the engine's steady-state fit against a
direct scipy least_squares with covariance; the engine store."""

import json

import numpy as np
import pytest
from scipy import stats
from scipy.optimize import least_squares

from tmscal import engines
from tmscal.cli.main import run
from tmscal.errors import ExistsError, NotFoundError
from tmscal.identify.greybox import engine as E
from tmscal.identify.greybox import exchanger as X
from tmscal.identify.greybox import heater as H
from tmscal.identify.greybox.lsq import identifiability
from tmscal.identify.greybox.steady import bridged, detect, noise_sd, rolling_slope, slope_limits, slope_sd
from tmscal.models.simulate import simulate
from tmscal.plants import dyno as D

TRUE = D.nominal_params(D.Effects.none())
MODEL = D.greybox_model()


@pytest.fixture(scope="module")
def steady_points():
    """Equilibria of the grey-box model over speeds, loads, bypass ratios, heaters and cooling water."""
    rng = np.random.default_rng(0)
    out = []
    for N in (1500.0, 3000.0, 4500.0):
        for L in (40.0, 90.0, 140.0):
            for _ in range(3):
                u = np.r_[rng.uniform(0.15, 0.85, 2), rng.uniform(0, 4.5, 2)]
                d = np.array([N, L, rng.uniform(12, 28), rng.uniform(0.3, 2.0), rng.uniform(0.3, 2.0)])
                x = D.steady_state(MODEL, u, d)
                out.append((u, d, dict(zip(D.OUTPUTS, MODEL.output(x, u, d)))))
    return out


def _hex_data(points, l):
    col = lambda k: np.array([y[k] for _, _, y in points])  # noqa: E731
    u = np.array([p[0] for p in points])
    d = np.array([p[1] for p in points])
    W = TRUE[f"k_W_{l}"] * d[:, 0]
    g = u[:, 0 if l == "c" else 1]
    return X.SteadyData(col(f"T_eng_out_{l}"), col(f"T_hex_{l}"), d[:, 2], col(f"T_cw_out_{l}"), (1 - g) * W,
                        d[:, 3 if l == "c" else 4])


@pytest.mark.parametrize("l", ["c", "o"])
def test_exchanger_conductances_from_ideal_steady_points(steady_points, l):
    sd = _hex_data(steady_points, l)
    f = X.fit_conductances(sd, TRUE[f"C_{l}"], TRUE["C_w"], {"hA_hot": 0.5, "kA_hot": 0.05, "hA_cold": 1.0, "kA_cold": 0.1})
    for n, v in zip(f.names, f.value):
        assert v == pytest.approx(TRUE[f"{n}_{l}"], rel=1e-5), n  # noise-free equilibria: exact to the solver
    assert f.identifiability.rank == 4


def test_the_ua_over_c_invariance_is_detected_and_named(steady_points):
    sd = _hex_data(steady_points, "c")
    theta = [TRUE[f"{k}_c"] for k in X.PARAMS]
    inv = X.invariance(sd, theta, TRUE["C_c"], TRUE["C_w"])
    assert inv.rank == 5 and inv.n_params == 6
    (null,) = inv.null_directions
    assert null["uniform_scaling"] and set(null["parameters"]) == {*X.PARAMS, "C_hot", "C_cold"}
    assert "invariance: scaling hA_hot, kA_hot, hA_cold, kA_cold, C_hot, C_cold together" in inv.findings()[1]


@pytest.mark.parametrize("l", ["c", "o"])
def test_exchanger_masses_from_ideal_transients(transients, l):
    """(18), (19) filtered, with the true conductances: both masses within 0.1 % on noise-free records."""
    j, cw = (0, 3) if l == "c" else (1, 4)
    recs = [X.TransientRecord(y[f"T_eng_out_{l}"], y[f"T_hex_{l}"], d[:, 2], y[f"T_cw_out_{l}"],
                              (1 - u[:, j]) * TRUE[f"k_W_{l}"] * d[:, 0], d[:, cw]) for u, d, y in transients]
    fits = X.fit_masses(recs, [TRUE[f"{k}_{l}"] for k in X.PARAMS], TRUE[f"C_{l}"], TRUE["C_w"], 0.05, 1.0)
    for k, f in fits.items():
        m, half = X.mass_and_interval(f)
        assert m == pytest.approx(TRUE[f"{k}_{l}"], rel=1e-3) and 0 < half < 1e-3 * m, k


def test_loop_steady_state_returns_to_the_true_parameters_from_a_perturbed_start(steady_points):
    """The assembled model's equilibria fitted to noise-free steady points: the 21 steady-state
    parameters back from ±5 % to 1e-6 (the noise-scaled prior vanishes without noise)."""
    from tmscal.identify.greybox.loop import STEADY_PARAMS, fit_loop

    u = np.array([p[0] for p in steady_points])
    d = np.array([p[1] for p in steady_points])
    y = np.array([[p[2][k] for k in D.TEMPERATURES] for p in steady_points])
    x0 = np.array([D.steady_state(MODEL, ui, di) for ui, di in zip(u, d)])
    rng = np.random.default_rng(1)
    start = dict(TRUE) | {k: TRUE[k] * (1 + 0.05 * rng.uniform(-1, 1)) for k in STEADY_PARAMS}
    f = fit_loop(start, list(STEADY_PARAMS), u, d, x0, y)
    assert f.identifiability.rank == len(STEADY_PARAMS) and np.sqrt(np.mean(f.residual ** 2)) < 1e-6
    for n, v in zip(f.names, f.value):
        assert v == pytest.approx(TRUE[n], rel=1e-6), n


def test_filtered_least_squares_on_a_case_solved_by_hand():
    """m·ẏ = f with y = a·t (so f = m·a): z = s/(s+λ)·y = a(1 − e^{−λt})/λ, φ = 1/(s+λ)·f = m·z, so 1/m exactly."""
    m, a, lam, dt = 3.0, 0.4, 0.2, 1.0
    t = np.arange(0.0, 120.0, dt)
    z, phi = X.filtered_regression(a * t, np.full(t.size, m * a), lam, dt)
    hand = a * (1 - np.exp(-lam * t)) / lam
    assert np.allclose(z, hand, atol=1e-12) and np.allclose(phi, m * hand, atol=1e-12)
    from tmscal.identify.greybox.lsq import linear_fit

    est = linear_fit(phi[:, None], z, ["1/m"])
    assert X.mass_and_interval(est)[0] == pytest.approx(m, rel=1e-12)
    # a record not at rest: y = sin, f = m·cos, the filter of the deviation still gives m
    y = np.sin(0.05 * t)
    z, phi = X.filtered_regression(y, m * 0.05 * np.cos(0.05 * t), lam, dt)
    assert X.mass_and_interval(linear_fit(phi[:, None], z, ["1/m"]))[0] == pytest.approx(m, rel=2e-3)


def _transient(gamma, N, seconds=1500, seed=1):
    """An open-loop record of the grey-box model at constant speed and bypass ratios: load and heater steps."""
    rng = np.random.default_rng(seed)
    n = seconds
    steps = lambda lo, hi: np.repeat(rng.uniform(lo, hi, n // 100 + 1), 100)[:n]  # noqa: E731
    u = np.column_stack([np.full(n, gamma), np.full(n, gamma), steps(0, 4.5), steps(0, 4.5)])
    d = np.column_stack([np.full(n, N), steps(40, 110), np.full(n, 20.0), np.full(n, 0.8), np.full(n, 0.6)])
    x0 = D.steady_state(MODEL, u[0], d[0])
    res = simulate(MODEL, np.arange(n, dtype=float), x0, u, d, method="rk4", substeps=D.SUBSTEPS)
    y = dict(zip(D.OUTPUTS, res.y.T))
    return u, d, y


@pytest.fixture(scope="module")
def transients():
    return [_transient(g, N, seed=i) for i, (g, N) in enumerate(((0.5, 1800.0), (0.6, 2800.0), (0.7, 3800.0)))]


def test_heater_parameters_across_three_flows_and_the_one_flow_case(transients):
    l = "o"
    recs = [H.HeaterRecord(y[f"T_ht_{l}"], u[:, 3], y[f"T_eng_out_{l}"], float(u[0, 1] * TRUE["k_W_o"] * d[0, 0]))
            for u, d, y in transients]
    fits = H.fit_per_flow(recs, 0.05, 1.0)
    for f, r in zip(fits, recs):  # the corrected (20) at each flow
        tf = D.heater_tf(*(TRUE[f"{k}_{l}"] for k in ("hA_ht", "kA_ht", "m_fluid", "mC_ht")), TRUE["C_o"], r.W_ht)
        assert np.allclose(f.value, [tf[k] for k in H.COEFFS], rtol=2e-3)
    pf = H.fit_parameters(fits, [r.W_ht for r in recs], TRUE["C_o"])
    for n, v in zip(pf.names, pf.value):
        assert v == pytest.approx(TRUE[f"{n}_{l}"], rel=0.02), n
    assert H.distinct_flows([r.W_ht for r in recs]) == 3
    one = H.fit_parameters(fits[:1], [recs[0].W_ht], TRUE["C_o"])
    assert one.identifiability.rank == 3 and H.distinct_flows([recs[0].W_ht] * 2) == 1
    (null,) = one.identifiability.null_directions
    assert {"hA_ht", "kA_ht"} <= set(null["parameters"])  # only H = hA·W^0.8 + kA is seen at one flow
    # what the run warns of (heater_one_flow): one flow (within the spread), not three
    w1 = [recs[0].W_ht, recs[0].W_ht * (1 + 0.5 * H.FLOW_SPREAD)]
    assert "hA and kA cannot be told apart" in H.one_flow_warning("o", w1) and "heater o" in H.one_flow_warning("o", w1)
    assert H.one_flow_warning("o", [r.W_ht for r in recs]) is None


def _engine_data(points, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    d = np.array([p[1] for p in points])
    col = lambda k: np.array([y[k] for _, _, y in points]) + noise * rng.standard_normal(len(points))  # noqa: E731
    return E.EngineSteady(TRUE["k_W_c"] * d[:, 0], TRUE["k_W_o"] * d[:, 0], col("T_eng_in_c"), col("T_eng_in_o"),
                          col("T_eng_out_c"), col("T_eng_out_o"), d[:, 0], d[:, 1])


START = {"hA_eng_c": 0.5, "kA_eng_c": 0.2, "hA_eng_o": 0.3, "kA_eng_o": 0.05, "kA_cp": 0.05}


def test_engine_steady_state_13_parameters_from_ideal_points(steady_points):
    f = E.fit_steady(_engine_data(steady_points), TRUE["C_c"], TRUE["C_o"], START)
    for n, v in zip(f.names, f.value):
        assert v == pytest.approx(TRUE[n], rel=0.02), n
    assert f.identifiability.rank == 13


def test_engine_steady_fit_equals_a_direct_scipy_least_squares_with_covariance(steady_points):
    """The same estimates and 95 % intervals as scipy's least_squares on a plain numpy residual
    (the 4×4 steady-state system solved point by point) with covariance s²(JᵀJ)⁻¹."""
    data = _engine_data(steady_points, noise=1e-4)  # small enough that the optimum is inside the bounds
    ours = E.fit_steady(data, TRUE["C_c"], TRUE["C_o"], START, prior_sd=None)

    def residual(th):
        out = []
        for k in range(len(data.N)):
            b1 = th[4]
            b2 = th[0] * (data.W_c[k] + D.W_EPS) ** 0.8 + th[1]
            b3 = th[2] * (data.W_o[k] + D.W_EPS) ** 0.8 + th[3]
            Gc, Go = data.W_c[k] * TRUE["C_c"], data.W_o[k] * TRUE["C_o"]
            Q1 = th[5] + th[6] * data.N[k] + th[7] * data.L[k] + th[8] * data.N[k] * data.L[k]
            Q2 = th[9] + th[10] * data.N[k] + th[11] * data.L[k] + th[12] * data.N[k] * data.L[k]
            A = np.array([[Gc + b2, 0, -b2, 0], [0, Go + b3, 0, -b3], [-b2, 0, b2 + b1, -b1], [0, -b3, -b1, b3 + b1]],
                         dtype=complex)
            T = np.linalg.solve(A, np.array([Gc * data.T_in_c[k], Go * data.T_in_o[k], Q1, Q2]))
            out += [T[0] - data.T_out_c[k], T[1] - data.T_out_o[k]]
        return np.array(out)

    def jacobian(th):  # complex step: exact to rounding (the problem is too ill-conditioned for differences)
        h = 1e-30 * np.maximum(np.abs(th), 1e-300)
        return np.column_stack([residual(th + 1j * h[k] * e).imag / h[k] for k, e in enumerate(np.eye(th.size))])

    direct = least_squares(lambda th: residual(th).real, ours.value * 1.01, jac=jacobian, method="trf", x_scale="jac",
                           ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=500)
    assert np.allclose(direct.x, ours.value, rtol=1e-5)
    dof = direct.fun.size - direct.x.size
    cov = (direct.fun @ direct.fun / dof) * np.linalg.inv(direct.jac.T @ direct.jac)
    half = stats.t.ppf(0.975, dof) * np.sqrt(np.diag(cov))
    assert np.allclose(half, ours.ci95, rtol=2e-3)


def test_engine_masses_from_the_transfer_matrix(transients, steady_points):
    """(57)'s start, then the output error of the simulated (56): the true masses within 2 % on noise-free data."""
    th = {k: TRUE[k] for k in E.SS_PARAMS}
    recs = []
    for u, d, y in transients:
        Q1 = D.heat_rejection(th["a0_1"], th["a1_1"], th["a2_1"], th["a3_1"], d[:, 0], d[:, 1])
        Q2 = D.heat_rejection(th["a0_2"], th["a1_2"], th["a2_2"], th["a3_2"], d[:, 0], d[:, 1])
        recs.append(E.EngineRecord(y["T_eng_out_c"], y["T_eng_out_o"], y["T_eng_in_c"], y["T_eng_in_o"], Q1, Q2,
                                   TRUE["k_W_c"] * d[0, 0], TRUE["k_W_o"] * d[0, 0]))
    f, c = E.fit_masses(recs, th, TRUE["C_c"], TRUE["C_o"], 0.1, 1.0, {"m_eng_c": 3, "m_eng_o": 3, "mC_eng1": 30, "mC_eng2": 30})
    for n, v in zip(f.names, f.value):
        assert v == pytest.approx(TRUE[n], rel=0.02), n
    assert len(c) == 3 and c[0].shape == (36,)
    # (56)'s coefficients of the true masses: the common denominator is the engine's characteristic polynomial
    A, B = E.state_space(th, [TRUE[k] for k in E.MASS_PARAMS], TRUE["C_c"], TRUE["C_o"], recs[0].W_c, recs[0].W_o)
    assert np.allclose(E.charpoly(A), np.poly(A), rtol=1e-10)
    # the simulated (56) of the true coefficients is the record (what the output-error fit of the masses matches)
    for r in recs:
        AB = E.state_space(th, [TRUE[k] for k in E.MASS_PARAMS], TRUE["C_c"], TRUE["C_o"], r.W_c, r.W_o)
        sim_c, sim_o = E.simulate_outlets(*AB, r, 1.0)
        assert np.max(np.abs(sim_c - r.T_out_c)) < 0.02 and np.max(np.abs(sim_o - r.T_out_o)) < 0.02
    # a record that does not start at rest (its first 300 s cut off): the initial state is solved for
    r = recs[0]
    cut = E.EngineRecord(*(v[300:] for v in (r.T_out_c, r.T_out_o, r.T_in_c, r.T_in_o, r.Q1, r.Q2)), r.W_c, r.W_o)
    sim_c, sim_o = E.simulate_outlets(*E.state_space(th, [TRUE[k] for k in E.MASS_PARAMS], TRUE["C_c"], TRUE["C_o"],
                                                     r.W_c, r.W_o), cut, 1.0)
    assert np.max(np.abs(sim_c - cut.T_out_c)) < 0.02 and np.max(np.abs(sim_o - cut.T_out_o)) < 0.02
    tau_c, tau_o = E.fluid_time_constants(th, [TRUE[k] for k in E.MASS_PARAMS], TRUE["C_c"], TRUE["C_o"], recs[0].W_c,
                                          recs[0].W_o)
    b2 = TRUE["hA_eng_c"] * (recs[0].W_c + D.W_EPS) ** 0.8 + TRUE["kA_eng_c"]
    assert tau_c == pytest.approx(TRUE["m_eng_c"] / (recs[0].W_c + b2 / TRUE["C_c"]), rel=1e-3) and tau_c < 2.0 < tau_o


def test_identifiability_names_near_dependent_pairs():
    rng = np.random.default_rng(1)
    a = rng.standard_normal(200)
    J = np.column_stack([a, a + 1e-4 * rng.standard_normal(200), rng.standard_normal(200)])
    ident = identifiability(J, np.ones(3), ["p", "q", "r"])
    assert ident.rank == 3 and ident.pairs and {ident.pairs[0]["a"], ident.pairs[0]["b"]} == {"p", "q"}


def test_steady_detection_slope_and_bridging():
    t = np.arange(300.0)
    y = np.r_[np.linspace(0, 10, 100), np.full(200, 10.0)]
    s = rolling_slope(y, 50, 1.0)
    assert np.isnan(s[48]) and s[60] == pytest.approx(10 / 99) and s[-1] == 0.0
    mask = np.array([True] * 10 + [False] * 3 + [True] * 10 + [False] * 40 + [True] * 5)
    b = bridged(mask, 5)
    assert b[:23].all() and not b[23:63].any()
    assert t.size == 300


def _two_holds(sigma: float, seed: int = 3):
    """One case, two holds of a first-order approach: hold 0 (1000 s) 55 -> 50 K with τ = 50 s, settled
    (end slope ~1e-9 K/s); hold 1 (600 s) 53 -> 52 K with τ = 400 s, still drifting (end slope
    -(1/400)·e^(-539.5/400) ≈ -6.5e-4 K/s at the last window's middle); white noise of sd ``sigma``."""
    from types import SimpleNamespace

    import pandas as pd

    t = np.arange(1600.0)
    y = np.where(t < 1000, 50 + 5 * np.exp(-t / 50), 52 + np.exp(-(t - 1000) / 400))
    y = y + sigma * np.random.default_rng(seed).standard_normal(t.size)
    frame = pd.DataFrame({"t": t, "y": y, "Q": np.where(t < 1000, 1.0, 2.0)})
    ds = SimpleNamespace(dt=1.0, table=frame, channel_names=list(frame.columns), case_slices=lambda: [slice(0, t.size)])
    return ds, frame


def test_steady_slope_limit_follows_the_measured_noise():
    # the slope sd of white noise over W samples, by hand: 0.2·sqrt(12 / (120·(120² − 1))) = 5.2705e-4 K/s
    assert slope_sd(0.2, 120, 1.0) == pytest.approx(0.2 * np.sqrt(12 / (120 * 14399)), rel=1e-12)
    assert slope_sd(0.2, 120, 1.0) == pytest.approx(5.2705e-4, rel=1e-4)
    # and it is what the rolling slope of white noise shows
    e = 0.2 * np.random.default_rng(0).standard_normal(20000)
    assert np.nanstd(rolling_slope(e, 120, 1.0)) == pytest.approx(5.2705e-4, rel=0.05)
    assert noise_sd(e) == pytest.approx(0.2, rel=0.03)
    noisy, clean = _two_holds(0.2)[1], _two_holds(0.0)[1]
    lim, sig = slope_limits([noisy], ["y"], 120, 1.0, 3.0, 1e-6)
    assert sig["y"] == pytest.approx(0.2, rel=0.05) and lim["y"] == pytest.approx(3 * 5.2705e-4, rel=0.05)
    lim, sig = slope_limits([clean], ["y"], 120, 1.0, 3.0, 1e-6)
    assert sig["y"] < 1e-4 and lim["y"] == 1e-6  # noise-free: the floor


def test_steady_slope_setting_is_auto_or_a_positive_number():
    from pydantic import ValidationError

    from tmscal.identify.greybox.recipe import SteadySpec

    assert SteadySpec().slope_K_s == "auto" and SteadySpec(slope_K_s=2e-3).slope_K_s == 2e-3
    with pytest.raises(ValidationError, match="positive number of K/s"):
        SteadySpec(slope_K_s=-1.0)


def test_steady_holds_accepted_as_computed_by_hand():
    # noise-free: limit 1e-6 K/s -> hold 0 (end slope ~1e-9) kept, hold 1 (6.5e-4) rejected; the point is
    # the window ending at the hold's last sample, its mean the asymptote 50 K
    ds, frame = _two_holds(0.0)
    lim, _ = slope_limits([frame], ["y"], 120, 1.0, 3.0, 1e-6)
    pts = detect(ds, [0], lim, ["Q"], 120.0)
    assert [(p.start, p.stop) for p in pts] == [(880, 1000)]
    assert pts[0].mean["y"] == pytest.approx(50.0, abs=1e-6)
    # the old fixed 2e-3 K/s keeps hold 1 too, a quarter kelvin off its asymptote 52 K
    pts = detect(ds, [0], {"y": 2e-3}, ["Q"], 120.0)
    assert len(pts) == 2 and pts[1].mean["y"] - 52.0 == pytest.approx(np.exp(-(np.arange(480, 600)) / 400).mean(), rel=1e-9)
    assert 0.2 < pts[1].mean["y"] - 52.0 < 0.3
    # 0.2 K noise: limit 3 sds = 1.58e-3 K/s > 6.5e-4: both holds kept, each one point
    ds, frame = _two_holds(0.2)
    lim, _ = slope_limits([frame], ["y"], 120, 1.0, 3.0, 1e-6)
    pts = detect(ds, [0], lim, ["Q"], 120.0)
    assert len(pts) == 2 and pts[0].stop <= 1000 < pts[1].start
    assert pts[0].mean["y"] == pytest.approx(50.0, abs=3 * 0.2 / np.sqrt(120))


def test_engine_store_versions_never_overwrite(tmp_path, capsys):
    def writer(text):
        return lambda stem: stem.with_suffix(".json").write_text(json.dumps({"x": text}))

    e1 = engines.add("e2l", "model", writer("a"), {"source": {"recipe": "r1"}}, tmp_path)
    e2 = engines.add("e2l", "model", writer("b"), {"source": {"recipe": "r2"}}, tmp_path)
    c1 = engines.add("e2l", "calibration", writer("c"), {}, tmp_path)
    assert (e1.version, e1.file.name, e2.version, e2.file.name, c1.file.name) == (1, "model.json", 2, "model-v2.json", "calibration.json")
    assert json.loads(e1.file.read_text()) == {"x": "a"}  # version 1 untouched
    assert engines.latest("e2l", "model", tmp_path).version == 2 and engines.list_engines(tmp_path)[0] == "e2l"
    (tmp_path / "engines" / "e2l" / "model-v3.json").write_text("{}")  # a stray file where v3 would go
    with pytest.raises(ExistsError):
        engines.add("e2l", "model", writer("d"), {}, tmp_path)
    with pytest.raises(NotFoundError):
        engines.entries("nosuch", tmp_path)
    assert run(["engines", "show", "e2l", "--store", str(tmp_path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [(e["kind"], e["version"]) for e in shown] == [("model", 1), ("model", 2), ("calibration", 1)]
    assert run(["engines", "show", "nosuch", "--store", str(tmp_path)]) == 2


def test_validation_free_run_is_judged_by_the_shared_divergence_rule(transients):
    import pandas as pd

    from tmscal.identify.greybox.pipeline import _validate, as_piece, judge

    u, d, y = transients[0]
    fr = pd.DataFrame({"t": np.arange(len(u), dtype=float), **dict(zip(D.INPUTS, u.T)), **dict(zip(D.DISTURBANCES, d.T)),
                       **{k: y[k] for k in D.OUTPUTS}})
    own = as_piece(fr, "own data")
    jd = judge([own])
    span = fr["T_eng_out_c"].max() - fr["T_eng_out_c"].min()
    assert jd.bounds["T_eng_out_c"].upper == pytest.approx(fr["T_eng_out_c"].max() + span)
    good = _validate(MODEL, fr, own, jd)
    assert good.status == "ok" and max(good.rmse.values()) < 1e-9  # its own noise-free data, from its steady state
    hot = D.greybox_model({**TRUE, "a0_1": 40 * TRUE["a0_1"]})  # far more heat than the data saw: the coolant runs away
    bad = _validate(hot, fr, own, jd)
    assert bad.status == "diverged" and "left its bounds" in bad.message and np.isnan(bad.rmse["T_eng_out_c"])


def test_whole_structure_free_run_divergence_is_named():
    from tmscal.identify.estimate import Case
    from tmscal.identify.greybox.structures import structure_model
    from tmscal.identify.greybox.whole import free_runs

    t = np.arange(200.0)
    u = np.ones((200, 1))
    y = (20.0 + 10.0 * (1 - np.exp(-t / 30.0)))[:, None]  # dT/dt = -(T - 30)/30 = -T/30 + 1
    fit, held = Case(t[:100], y[:100], u[:100], np.zeros((100, 0)), "fit"), Case(t[:100], y[100:], u[100:], np.zeros((100, 0)), "held")
    test, e, diverged = free_runs(structure_model("first_order", {"a": 1 / 30, "b": 0.0, "c": 1.0}), [fit], [held])
    assert diverged == [] and np.max(np.abs(e)) < 0.02  # the true law, RK4 at 1 s
    test, e, diverged = free_runs(structure_model("first_order", {"a": -0.05, "b": 0.0, "c": 0.0}), [fit], [held])
    assert len(diverged) == 1 and diverged[0].startswith("held: 'T' = ") and "left its bounds" in diverged[0]
    assert np.isnan(test[0][2]).all() and np.isnan(e).all()
