"""The seed's MPC (000, S2.2) as a configuration of the generic Δu-MPC.

- its augmented states (S21)-(S23) ``ξ = [K·(T_target − T), u(k−1)]`` and weighted errors, built
  by hand for a two-state example, give the same first move as the generic MPC configured with
  the seed's errors (and differ from (S31) as printed, which lacks the disturbance term);
- one stacked QP for three subsystems gives the moves of three separate QPs when they are
  uncoupled (a block-diagonal model, or a coupled one with ``subsystems``).
"""

import numpy as np
import pytest

from tmscal.control.base import LoopSignals, Observation
from tmscal.control.mpc import MPC, LinearError
from tmscal.control.objective import Objective
from tmscal.models.linear import linear_model
from tmscal.models.protocol import Signal

K = -0.0022  # the seed's K1
A_LOSS, B_FAN, E_Q, T_AMB, T_TARGET = 0.01, 0.5, 0.02, 25.0, 90.0


def one_temperature():
    """dT/dt = −a (T − T_amb) − b u + e Q: one coolant temperature, one fan (normalised), one heat load."""
    return linear_model("one", [Signal("T", "degC", -50, 200)], [Signal("u", "1", -100, 100)], [Signal("Q", "kW", 0, 1000)],
                        [[-A_LOSS]], [[-B_FAN]], [[E_Q]], [0.0], [T_AMB], [0.0], [0.0])


def observation(model, x, d, steps):
    y = model.output(x, np.zeros(model.nu), d)
    return Observation(0, 0.0, y, np.asarray(d, float), np.zeros(0), np.tile(d, (steps, 1)), np.zeros((steps, 0)),
                       np.asarray(x, float))


def seed_augmented(dt, Q_load):
    """The seed's ξ(k+1) = A_ξ ξ(k) + B_ξ Δu(k) + w for ξ = [ΔT, u(k−1)], ΔT = K (T_target − T), Euler."""
    A = np.array([[1 - A_LOSS * dt, K * B_FAN * dt], [0.0, 1.0]])
    B = np.array([K * B_FAN * dt, 1.0])
    w = np.array([K * dt * (A_LOSS * (T_TARGET - T_AMB) - E_Q * Q_load), 0.0])
    return A, B, w


def seed_condensed(A, B, w, C, Np, Nc):
    """Φ, θ and the disturbance column W of Y = Φ ξ + θ ΔU + W (Δu = 0 from N_c on)."""
    ny = C.shape[0]
    Phi = np.vstack([C @ np.linalg.matrix_power(A, i) for i in range(1, Np + 1)])
    theta = np.zeros((Np * ny, Nc))
    W = np.zeros(Np * ny)
    for i in range(1, Np + 1):
        for j in range(i):
            blk = C @ np.linalg.matrix_power(A, i - 1 - j)
            if j < Nc:
                theta[(i - 1) * ny:i * ny, j] = blk @ B
            W[(i - 1) * ny:i * ny] += blk @ w
    return Phi, theta, W


@pytest.mark.parametrize("weigh_input", [False, True])
def test_seed_augmented_states_give_the_generic_mpcs_first_move(weigh_input):
    """C = [1 0] weighs the error only; C = I the whole augmented state (the seed's 10·eye(Nx·Np))."""
    dt, Np, Nc, Qw, Rw, Q_load = 1.0, 50, 15, 10.0, 3.0, 300.0
    T0, u_prev = 104.0, 0.4
    errors = [LinearError("dT", {"T": 1.0}, T_TARGET, gain=-K, weight=Qw)]  # K·(T_target − T) = −K·(T − T_target)
    if weigh_input:
        errors.append(LinearError("u_level", {"u": 1.0}, 0.0, gain=1.0, weight=Qw))
    m = one_temperature()
    mpc = MPC(Objective(), Np, Nc, errors=errors, move_weight=Rw, slack_weight=(0.0, 100.0), discretisation="euler",
              estimator="plant", input_scale={"u": (0.0, 1.0)})
    mpc.reset(m, dt, np.array([u_prev]), LoopSignals.of_plant(m, []))
    obs = observation(m, [T0], [Q_load], Np + 1)
    mpc.start(obs)
    step = mpc.step(obs)
    assert step.result.success
    # by hand, in the seed's coordinates
    A, B, w = seed_augmented(dt, Q_load)
    C = np.eye(2) if weigh_input else np.array([[1.0, 0.0]])
    Phi, theta, W = seed_condensed(A, B, w, C, Np, Nc)
    xi = np.array([K * (T_TARGET - T0), u_prev])
    Qbar, Rbar = Qw * np.eye(Np * C.shape[0]), Rw * np.eye(Nc)
    H = theta.T @ Qbar @ theta + Rbar
    dU = -np.linalg.solve(H, theta.T @ Qbar @ (Phi @ xi + W))
    assert step.u[0] - u_prev == pytest.approx(dU[0], rel=1e-6, abs=1e-9)
    # (S31) as printed: H = θᵀQθ + R with f = 2 (Φξ)ᵀQθ and no disturbance term: another move
    printed = -np.linalg.solve(H, 2 * theta.T @ Qbar @ (Phi @ xi))
    assert abs(printed[0] - dU[0]) > 0.05 * abs(dU[0])
    # each actuator integrates its own increment: u(k) = u(k−1) + Δu*(k), not u_fan(k−1) + Δu (S33)-(S34)
    assert mpc.plan_.u[1, 0] - mpc.plan_.u[0, 0] == pytest.approx(dU[1], rel=1e-6, abs=1e-9)


# --- three subsystems stacked in one QP ------------------------------------------------------------
STATES = [Signal("T_high_out", "degC"), Signal("T_low_out", "degC"), Signal("dT_high", "K"), Signal("dT_low", "K")]
INPUTS = [Signal("fan", "1", 0, 1), Signal("pump_high", "1", 0, 1), Signal("pump_low", "1", 0, 1)]
DISTS = [Signal("Q_high", "kW"), Signal("Q_low", "kW")]
A_BLOCK = np.array([[-0.02, 0.004, 0, 0], [0.003, -0.03, 0, 0], [0, 0, -0.05, 0], [0, 0, 0, -0.04]])
B_BLOCK = np.array([[-0.6, 0, 0], [-0.4, 0, 0], [0, -0.8, 0], [0, 0, -0.5]])
E_BLOCK = np.array([[0.05, 0], [0, 0.04], [0.02, 0], [0, 0.03]])
SUBSYSTEMS = [([0, 1], [0], ["e_high", "e_low"]), ([2], [1], ["e_hio"]), ([3], [2], ["e_lio"])]
TARGETS = {"e_high": ("T_high_out", 95.0, -0.0022), "e_low": ("T_low_out", 60.0, -0.002),
           "e_hio": ("dT_high", 8.0, -0.0017), "e_lio": ("dT_low", 6.0, -0.0015)}


def seed_errors(names):
    return [LinearError(e, {TARGETS[e][0]: 1.0}, TARGETS[e][1], gain=-TARGETS[e][2], weight=10.0) for e in names]


def block_model(rows, cols, A=A_BLOCK, B=B_BLOCK):
    drows = [0 if r in (0, 2) else 1 for r in rows] if len(rows) < 4 else [0, 1]
    E = E_BLOCK[np.ix_(rows, sorted(set(drows)))]
    return linear_model("sub", [STATES[r] for r in rows], [INPUTS[c] for c in cols], [DISTS[i] for i in sorted(set(drows))],
                        A[np.ix_(rows, rows)], B[np.ix_(rows, cols)], E, np.zeros(len(rows)),
                        np.zeros(len(rows)), np.zeros(len(cols)), np.zeros(len(set(drows))))


def first_move(model, errors, x0, u_prev, d, rate=0.02, **kw):
    Np, Nc = 50, 15
    mpc = MPC(Objective(), Np, Nc, errors=errors, move_weight=3.0, slack_weight=(0.0, 100.0), discretisation="euler",
              estimator="plant", rate_limits={n: rate for n in model.input_names}, **kw)
    mpc.reset(model, 1.0, np.asarray(u_prev, float), LoopSignals.of_plant(model, []))
    obs = observation(model, x0, d, Np + 1)
    mpc.start(obs)
    step = mpc.step(obs)
    assert step.result.success, step.result.status
    return step.u - np.asarray(u_prev, float), mpc


X0 = np.array([99.0, 62.0, 10.0, 5.0])
U_PREV = np.array([0.5, 0.3, 0.7])
D0 = np.array([400.0, 150.0])


def test_stacked_qp_equals_three_separate_qps_when_the_subsystems_are_uncoupled():
    full = block_model([0, 1, 2, 3], [0, 1, 2])
    limits = {"T_high_out": (None, 130.0), "T_low_out": (None, 90.0)}  # inactive: the slack stays 0
    stacked, mpc = first_move(full, seed_errors(TARGETS), X0, U_PREV, D0, rate=0.05, limits=limits)
    assert np.sum(np.isclose(np.abs(stacked), 0.05)) == 2  # two moves at their rate bound, one inside
    for rows, cols, errs in SUBSYSTEMS:
        sub = block_model(rows, cols)
        d = D0[[0] if rows in ([2],) else [1]] if len(rows) == 1 else D0
        own = {k: v for k, v in limits.items() if k in sub.state_names}
        moves, _ = first_move(sub, seed_errors(errs), X0[rows], U_PREV[cols], d, rate=0.05, limits=own)
        np.testing.assert_allclose(stacked[cols], moves, atol=1e-7)


def test_subsystems_option_decouples_a_coupled_model_as_the_seed_does():
    """With ``subsystems`` each error moves with its own actuator only: the stacked QP then equals,
    per subsystem, a QP on the whole model that moves only that subsystem's inputs."""
    A = A_BLOCK.copy()
    A[2, 0], A[0, 2] = 0.01, 0.002  # the pump's circuit and the fan's air path interact
    B = B_BLOCK.copy()
    B[2, 0], B[0, 1], B[3, 0] = -0.3, -0.2, -0.1  # and each actuator moves the other circuits' temperatures
    full = block_model([0, 1, 2, 3], [0, 1, 2], A, B)
    groups = [(errs, [INPUTS[c].name for c in cols]) for _, cols, errs in SUBSYSTEMS]
    x0 = np.array([97.0, 62.0, 9.0, 5.0])
    stacked, _ = first_move(full, seed_errors(TARGETS), x0, U_PREV, D0, rate=1.0, subsystems=groups)
    coupled, _ = first_move(full, seed_errors(TARGETS), x0, U_PREV, D0, rate=1.0)
    assert np.max(np.abs(stacked)) < 0.5  # no rate bound acts
    assert np.max(np.abs(stacked - coupled)) > 1e-3  # the decoupling changes the answer
    for _, cols, errs in SUBSYSTEMS:
        frozen = {INPUTS[c].name: 0.0 for c in range(3) if c not in cols}
        mpc = MPC(Objective(), 50, 15, errors=seed_errors(errs), move_weight=3.0, slack_weight=(0.0, 100.0),
                  discretisation="euler", estimator="plant", rate_limits={n: frozen.get(n, 1.0) for n in full.input_names})
        mpc.reset(full, 1.0, U_PREV, LoopSignals.of_plant(full, []))
        obs = observation(full, x0, D0, 51)
        mpc.start(obs)
        step = mpc.step(obs)
        assert step.result.success
        np.testing.assert_allclose(stacked[cols], (step.u - U_PREV)[cols], atol=1e-7)


def test_subsystems_naming_unknown_errors_or_inputs_is_a_config_error():
    from tmscal.errors import ConfigError

    full = block_model([0, 1, 2, 3], [0, 1, 2])
    with pytest.raises(ConfigError, match="subsystem 0 names \\['nope'\\]"):
        first_move(full, seed_errors(TARGETS), X0, U_PREV, D0, subsystems=[(["nope"], ["fan"])])
    with pytest.raises(ConfigError, match="more than one subsystem"):
        first_move(full, seed_errors(TARGETS), X0, U_PREV, D0, subsystems=[(["e_high"], ["fan"]), (["e_high"], ["pump_low"])])


def test_a_limit_side_beyond_no_bound_is_no_bound_so_the_slack_keeps_its_unit():
    """``[-1e9, 130]`` (TOML has no null) is the one-sided limit ``(None, 130)``: the same QP, the slack
    in kelvin, not in half-widths of a 5e8 K range."""
    full = block_model([0, 1, 2, 3], [0, 1, 2])
    x0 = np.array([99.0, 62.0, 10.0, 5.0])
    tight = {"T_high_out": (None, 99.5)}
    a, ma = first_move(full, seed_errors(TARGETS), x0, U_PREV, D0, rate=1.0, limits=tight)
    b, mb = first_move(full, seed_errors(TARGETS), x0, U_PREV, D0, rate=1.0, limits={"T_high_out": (-1e9, 99.5)})
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_array_equal(ma.mqp_[0].A, mb.mqp_[0].A)
    free, _ = first_move(full, seed_errors(TARGETS), x0, U_PREV, D0, rate=1.0)
    assert a[0] > free[0] + 1e-3  # the limit acts: more fan than without it


# --- a switched weight (the HETV recipe's two-mode LT pump) -----------------------------------------
def _first_move_one(errors, T0, u_prev=0.4, mpc=None):
    m = one_temperature()
    if mpc is None:
        mpc = MPC(Objective(), 50, 15, errors=errors, move_weight=3.0, slack_weight=(0.0, 100.0), discretisation="euler",
                  estimator="plant", input_scale={"u": (0.0, 1.0)})
        mpc.reset(m, 1.0, np.array([u_prev]), LoopSignals.of_plant(m, []))
    obs = observation(m, [T0], [300.0], 51)
    mpc.start(obs)
    step = mpc.step(obs)
    assert step.result.success
    return step.u[0] - u_prev, mpc


def test_an_error_active_only_above_or_below_an_output_is_the_mpc_with_or_without_it():
    """Above 100 degC only the input-level error counts, at or below it only the temperature error; the
    switch renews the QP's matrices and switching back gives the first move again."""
    track = LinearError("dT", {"T": 1.0}, T_TARGET, gain=-K, weight=10.0)
    level = LinearError("u_level", {"u": 1.0}, 0.9, gain=1.0, weight=10.0)
    switched = [LinearError("dT", {"T": 1.0}, T_TARGET, gain=-K, weight=10.0, active={"output": "T", "below": 100.0}),
                LinearError("u_level", {"u": 1.0}, 0.9, gain=1.0, weight=10.0, active={"output": "T", "above": 100.0})]
    below, mpc = _first_move_one(switched, 96.0)
    assert below == pytest.approx(_first_move_one([track], 96.0)[0], rel=1e-9)
    above = _first_move_one(switched, 104.0, mpc=mpc)[0]
    assert above == pytest.approx(_first_move_one([level], 104.0)[0], rel=1e-9)
    assert above > 0.01 and abs(above - _first_move_one([track], 104.0)[0]) > 0.01  # toward the level 0.9, not the track's
    assert _first_move_one(switched, 96.0, mpc=mpc)[0] == pytest.approx(below, rel=1e-9)


def test_an_active_naming_no_output_or_no_side_is_a_config_error():
    from tmscal.errors import ConfigError

    for active in ({"output": "X", "above": 1.0}, {"output": "T"}, {"output": "T", "above": 1.0, "below": 2.0}):
        with pytest.raises(ConfigError, match="active must be"):
            _first_move_one([LinearError("dT", {"T": 1.0}, T_TARGET, gain=-K, weight=10.0, active=active)], 96.0)
