"""The dyno plant: LMTD limit, corrected heater coefficients against the linearised f, energy balance,
rig effects, the dataset maker and the shipped dataset."""

import json
import shlex

import casadi as ca
import mpmath
import numpy as np
import pytest

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.models.linearise import linearise
from tmscal.paths import shipped_datasets
from tmscal.plants import dyno as D
from tmscal.plants import dyno_make as M


def test_lmtd_is_the_log_mean_and_its_limit_where_the_differences_meet():
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    f = ca.Function("f", [a, b], [D.lmtd(a, b), ca.gradient(D.lmtd(a, b), ca.vertcat(a, b))])
    for x, y in ((60.0, 20.0), (5.0, 45.0), (30.0, 29.0)):
        assert float(f(x, y)[0]) == pytest.approx((x - y) / np.log(x / y), rel=1e-13)
    for y in (30.0, 30.0 * (1 + 1e-9), 30.0 * (1 + 5e-5), 30.0 * (1 - 5e-5), 30.0 * (1 + 2e-4)):
        with mpmath.workdps(50):
            exact = 30.0 if y == 30.0 else float((30 - mpmath.mpf(y)) / mpmath.log(30 / mpmath.mpf(y)))
        value, grad = f(30.0, y)
        assert float(value) == pytest.approx(exact, rel=1e-12)  # no 0/0, and continuous across the switch
        assert np.allclose(np.asarray(grad).ravel(), [0.5, 0.5], atol=1e-4)  # d/da = d/db = 1/2 at a = b
    assert float(f(30.0, 30.0)[0]) == 30.0
    assert np.allclose(D.lmtd_np([30.0, 60.0, 1e-9], [30.0, 20.0, 5.0]),
                       [float(f(30.0, 30.0)[0]), float(f(60.0, 20.0)[0]), float(f(1e-9, 5.0)[0])], rtol=1e-13)


def _heater_block(model, l, x, u, d):
    lin = linearise(model, x, u, d)
    s = model.state_names
    i = [s.index(f"T_ht_{l}"), s.index(f"T_coil_{l}")]
    A = lin.A[np.ix_(i, i)]
    b_Q = lin.B[i, D.INPUTS.index(f"Q_ht_{l}")]
    b_T = lin.A[i, s.index(f"T_eng_out_{l}")]  # the heater's inlet is the engine outlet in the grey-box model
    return A, b_Q, b_T


@pytest.mark.parametrize("l", ["c", "o"])
def test_corrected_heater_coefficients_equal_the_linearised_f(l):
    m = D.greybox_model()
    u, d = np.array([0.6, 0.4, 2.0, 1.5]), np.array([2800.0, 90.0, 20.0, 0.8, 0.6])
    x = D.steady_state(m, u, d)
    A, b_Q, b_T = _heater_block(m, l, x, u, d)
    den = np.poly(A)  # s^2 + d1 s + d0
    c = np.array([1.0, 0.0])  # the output is the fluid outlet
    num_Q = np.poly(A - np.outer(b_Q, c)) - den  # det(sI - A + b c) - det(sI - A) = c adj(sI - A) b
    num_T = np.poly(A - np.outer(b_T, c)) - den
    P = D.params_of(m)
    W_ht = u[0 if l == "c" else 1] * P[f"k_W_{l}"] * d[0]
    tf = D.heater_tf(P[f"hA_ht_{l}"], P[f"kA_ht_{l}"], P[f"m_fluid_{l}"], P[f"mC_ht_{l}"], P[f"C_{l}"], W_ht)
    assert den[1] == pytest.approx(tf["d1"], rel=1e-9) and den[2] == pytest.approx(tf["d0"], rel=1e-9)
    assert num_Q[1] == pytest.approx(0.0, abs=1e-12) and num_Q[2] == pytest.approx(tf["b0"], rel=1e-9)
    assert num_T[1] == pytest.approx(tf["c1"], rel=1e-9) and num_T[2] == pytest.approx(tf["d0"], rel=1e-9)  # dc gain 1
    # the printed (21), (23), (24) differ from the model's own
    H = P[f"hA_ht_{l}"] * W_ht**0.8 + P[f"kA_ht_{l}"]
    printed = {"d0": P[f"m_fluid_{l}"] * H / (W_ht * P[f"mC_ht_{l}"]), "c1": P[f"m_fluid_{l}"] / W_ht,
               "b0": P[f"mC_ht_{l}"] * H / (P[f"m_fluid_{l}"] * P[f"C_{l}"])}
    assert all(abs(printed[k] / tf[k] - 1) > 0.1 for k in printed)


def test_steady_state_closes_the_energy_balance_and_advection_heats_the_fluid():
    m = D.greybox_model()
    P = D.params_of(m)
    u, d = np.array([0.55, 0.45, 3.0, 1.0]), np.array([3000.0, 100.0, 18.0, 0.9, 0.7])
    x = D.steady_state(m, u, d)
    S, Y = dict(zip(m.state_names, x)), dict(zip(m.output_names, m.output(x, u, d)))
    Q_eng = sum(D.heat_rejection(P[f"a0_{i}"], P[f"a1_{i}"], P[f"a2_{i}"], P[f"a3_{i}"], d[0], d[1]) for i in (1, 2))
    out = sum(w * P["C_w"] * (Y[f"T_cw_out_{l}"] - d[2]) for l, w in zip("co", d[3:]))  # heat into the cooling water
    assert Q_eng + u[2] + u[3] == pytest.approx(out, rel=1e-9)
    for l in "co":
        W = P[f"k_W_{l}"] * d[0]
        gained = W * P[f"C_{l}"] * (Y[f"T_eng_out_{l}"] - Y[f"T_eng_in_{l}"])
        assert gained > 0  # flow carries heat in: outlet hotter than inlet
    assert S["T_eng1"] > Y["T_eng_out_c"] and S["T_eng2"] > Y["T_eng_out_o"]


def test_the_rig_loses_heat_in_its_pipes_and_lags_its_valve_and_thermocouples():
    ideal, rig = D.greybox_model(), D.dyno_model()
    assert ideal.nx == 12 and rig.nx == 12 + 4 * 3 + 2 + 10
    assert rig.state_names[:12] == D.CORE_STATES and ideal.output_names == rig.output_names == D.OUTPUTS
    u, d = np.array([0.55, 0.45, 3.0, 1.0]), np.array([3000.0, 100.0, 18.0, 0.9, 0.7])
    yi = dict(zip(D.OUTPUTS, ideal.output(D.steady_state(ideal, u, d), u, d)))
    yr = dict(zip(D.OUTPUTS, rig.output(D.steady_state(rig, u, d), u, d)))
    assert yr["T_eng_out_c"] < yi["T_eng_out_c"] - 0.2 and yr["T_eng_out_o"] < yi["T_eng_out_o"] - 0.2  # pipe losses
    # a valve step reaches the mixed temperature through the valve lag (4 s), not at once
    g, x = D.bypass_for_setpoints(rig, (90.0, 100.0), (3.0, 1.0), d)
    assert np.all((g > 0) & (g < 1))
    assert dict(zip(D.OUTPUTS, rig.output(x, np.r_[g, 3.0, 1.0], d)))["T_eng_out_c"] == pytest.approx(90.0, abs=1e-8)
    from tmscal.models.simulate import simulate

    t = np.arange(0.0, 30.0)
    U = np.tile(np.r_[g, 3.0, 1.0], (30, 1))
    U[:, 0] = 0.05
    res = simulate(rig, t, x, U, np.tile(d, (30, 1)), method="rk4", substeps=D.SUBSTEPS)
    pos = res.x[:, rig.state_names.index("gamma_c_pos")]
    assert pos[4] == pytest.approx(0.05 + (g[0] - 0.05) * np.exp(-4 / 4.0), rel=1e-6)


def test_rk4_substeps_cover_the_fastest_corner():
    from tmscal.models.simulate import choose_substeps

    for m in (D.greybox_model(), D.dyno_model()):
        assert choose_substeps([-D.fastest_eigenvalue(m)], D.DT) <= D.SUBSTEPS + 1


@pytest.fixture(scope="module")
def shipped():
    return store.load("dyno")


def test_shipped_dataset_holds_what_fig1_measures(shipped):
    names = shipped.channel_names
    assert set(names) == {*D.TEMPERATURES, "T_cw_in", *D.FLOWS, *D.INPUTS, "N", "L", "W_cw_c", "W_cw_o"}
    assert not any(n.startswith(("T_eng1", "T_eng2", "T_coil")) for n in names)
    camp = [c["campaign"] for c in shipped.cases]
    assert camp.count("steady") == 9 and camp.count("transient") == 4 and camp.count("validation") == 3
    flows = [c["W_ht_kg_s"][0] for c in shipped.cases if c["campaign"] == "transient"]
    assert len(set(np.round(flows, 3))) >= 3  # three or more constant heater flows
    for c in shipped.cases:
        if c["campaign"] == "transient":
            frame = shipped.table[shipped.table["case"] == shipped.cases.index(c)]
            assert frame["gamma_c"].nunique() == 1 and frame["N"].nunique() == 1 and frame["L"].nunique() > 5


def test_shipped_dataset_reproduces_a_case_from_its_recorded_command(shipped):
    args = shlex.split(shipped.provenance["command_line"])
    assert args[:4] == ["tmscal", "datasets", "make", "dyno"]
    seed = int(args[args.index("--seed") + 1])
    specs = M.case_specs(seed=seed, perturb=float(args[args.index("--perturb") + 1]), ideal="--ideal" in args)
    i = next(k for k, c in enumerate(shipped.cases) if c["campaign"] == "transient")
    cols = M.simulate_case(specs[i])["columns"]
    frame = shipped.table[shipped.table["case"] == i]
    for name, values in cols.items():
        assert np.array_equal(frame[name].to_numpy(), values), name


def test_noise_free_ideal_case_is_the_greybox_model_and_noise_has_its_size():
    specs = M.case_specs(seed=3, ideal=True, noise=0.0)
    spec = next(s for s in specs if s.campaign == "transient")
    for key in ("d", "u"):
        setattr(spec, key, getattr(spec, key)[:200])
    clean = M.simulate_case(spec)["columns"]
    from tmscal.models.simulate import simulate

    m = D.greybox_model(spec.params)
    res = simulate(m, clean["t"], spec.x0, spec.u, spec.d, method="rk4", substeps=D.SUBSTEPS)
    assert np.max(np.abs(res.y[:, 0] - clean["T_eng_out_c"])) <= M.RESOLUTION_K
    spec.realism = M.Realism()
    noisy = M.simulate_case(spec)["columns"]
    assert np.std(noisy["T_hex_c"] - clean["T_hex_c"]) == pytest.approx(0.2, rel=0.15)


def test_cli_help_lists_the_dyno_options(capsys):
    assert run(["datasets", "make", "dyno", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--seed", "--perturb", "--ideal", "--noise", "--dataset"):
        assert flag in out
    meta = json.loads((shipped_datasets() / "dyno" / "dataset.json").read_text())
    assert meta["provenance"]["command_line"] == "tmscal datasets make dyno --seed 0 --perturb 0 --dataset dyno"


def test_report_document_and_metrics_of_the_shipped_dataset(shipped):
    from tmscal.plants import dyno_report

    m = dyno_report.metrics(shipped)
    assert m["cases_by_campaign"] == {"steady": 9, "transient": 4, "validation": 3} and m["n_steady_holds"] == 36
    assert m["steady_holds_settled_share"] >= dyno_report.SETTLED_SHARE
    doc = dyno_report.document(shipped)
    titles = [s.title for s in doc.sections]
    assert titles[:2] == ["Dataset", "Steady holds"] and "Traces: validation" in titles
    holds = next(s for s in doc.sections if s.title == "Steady holds").tables[0]
    assert len(holds.rows) == 36
