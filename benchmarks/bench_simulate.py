"""Simulation speed: a 10-state nonlinear thermal chain, 1800 samples of 1 s, RK4 with 2 sub-steps.

Peers: scipy's ``solve_ivp`` (RK45, restarted every sample for the zero-order hold) and a
hand-written numpy RK4 loop; the floor is the bare CasADi ``mapaccum`` with no guards.
Run: ``python benchmarks/bench_simulate.py``.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from tmscal.models import Model, signals
from tmscal.models.simulate import simulate, step_function

N_X, N_T, SUBSTEPS = 10, 1800, 2


def chain_model() -> Model:
    """Ten thermal masses in a loop, coolant flow set by three valves, heat to ambient."""
    x, u, d, p = ca.SX.sym("x", N_X), ca.SX.sym("u", 3), ca.SX.sym("d", 2), ca.SX.sym("p", 3)
    xdot = ca.vertcat(*[
        -p[0] * (x[i] - d[0]) + p[1] * u[i % 3] * (x[(i + 1) % N_X] - x[i])
        + 0.01 * ca.tanh(x[i] / 50) * d[1] - p[2] * 1e-3 * (x[i] / 50) ** 2
        for i in range(N_X)
    ])
    return Model.from_expressions(
        "chain", x=x, u=u, d=d, p=p, xdot=xdot, y=x[:5],
        states=signals([f"T_{i}" for i in range(N_X)], lower=[-50] * N_X, upper=[200] * N_X),
        inputs=signals(["V1", "V2", "V3"]), disturbances=signals(["T_amb", "Q"]),
        outputs=signals([f"T_{i}" for i in range(5)]), params=signals(["k_amb", "k_flow", "k_sq"]),
        p_value=[0.01, 0.2, 0.3],
    )


def best_of(fn, repeat=7) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    model = chain_model()
    rng = np.random.default_rng(0)
    t = np.arange(N_T, dtype=float)
    u = np.repeat(rng.uniform(0, 1, (N_T // 60, 3)), 60, axis=0)
    d = np.column_stack([np.full(N_T, 35.0), rng.uniform(0, 1, N_T)])
    x0 = np.full(N_X, 20.0)

    def numpy_rk4():
        f = lambda x, k: model.rhs(x, u[k], d[k])  # noqa: E731
        x, h, out = x0.copy(), 1.0 / SUBSTEPS, [x0]
        for k in range(N_T - 1):
            for _ in range(SUBSTEPS):
                k1 = f(x, k); k2 = f(x + h / 2 * k1, k); k3 = f(x + h / 2 * k2, k); k4 = f(x + h * k3, k)  # noqa: E702
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(x)
        return np.array(out)

    def scipy_rk45():
        x, out = x0.copy(), [x0]
        for k in range(N_T - 1):
            x = solve_ivp(lambda _t, x: model.rhs(x, u[k], d[k]), (0, 1), x, rtol=1e-8, atol=1e-8).y[:, -1]
            out.append(x)
        return np.array(out)

    step = step_function(model, 1.0, SUBSTEPS)
    floor_fn = step.mapaccum("acc", N_T - 1, [0], [0])
    P = np.tile(model.p[:, None], (1, N_T - 1))
    floor = lambda: floor_fn(x0, u[:-1].T, d[:-1].T, P)  # noqa: E731

    ours = lambda: simulate(model, t, x0, u, d, method="rk4", substeps=SUBSTEPS)  # noqa: E731
    ours_jit = lambda: simulate(model, t, x0, u, d, method="rk4", substeps=SUBSTEPS, jit=True)  # noqa: E731
    t0 = time.perf_counter()
    ours()
    first = time.perf_counter() - t0
    ours_jit()
    ref = ours()
    cvodes = simulate(model, t, x0, u, d, method="cvodes")
    err_numpy = np.abs(numpy_rk4() - ref.x).max()

    rebuilt = iter([chain_model() for _ in range(7)])  # same expressions, new Function objects
    ours_rebuilt = lambda: simulate(next(rebuilt), t, x0, u, d, method="rk4", substeps=SUBSTEPS)  # noqa: E731

    rows = [
        ("numpy RK4 loop (peer)", best_of(numpy_rk4, 1)),
        ("scipy solve_ivp RK45 per sample (peer)", best_of(scipy_rk45, 1)),
        ("bare CasADi mapaccum, no guards (floor)", best_of(floor)),
        ("tmscal simulate rk4 (first call, builds)", first),
        ("tmscal simulate rk4 (cached)", best_of(ours)),
        ("tmscal simulate rk4 (Model rebuilt, same content)", best_of(ours_rebuilt)),
        ("tmscal simulate rk4 jit=True (cached)", best_of(ours_jit)),
        ("tmscal simulate cvodes (cached)", best_of(lambda: simulate(model, t, x0, u, d, method="cvodes"), 3)),
    ]
    print(f"{N_X}-state nonlinear model, {N_T} samples, RK4 with {SUBSTEPS} sub-steps per sample")
    for name, s in rows:
        print(f"  {name:<50s} {s * 1e3:10.2f} ms")
    print(f"  max |tmscal - numpy RK4| = {err_numpy:.2e}; max |rk4 - cvodes| = {np.abs(cvodes.x - ref.x).max():.2e} K")
    print(f"  700 cases at the cached rate: {700 * best_of(ours):.1f} s on one core")


if __name__ == "__main__":
    main()
