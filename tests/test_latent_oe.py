"""The output-error start of the latent rung: a linear system with a state nobody logs,
recovered from the logged one alone."""

import numpy as np

from tmscal.identify.pieces import Piece
from tmscal.identify.sindy import latent as LT
from tmscal.identify.sindy import latent_oe

# x' = -0.05 x + 0.02 u + 0.08 z + 0.1 (logged), z' = (u - z)/400 (not): eigenvalues -0.05 and -0.0025
A = np.array([[-0.05, 0.08], [0.0, -1 / 400.0]])
B = np.array([[0.02, 0.1], [1 / 400.0, 0.0]])


def _record(seed, n=4000, noise=0.01):
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(0, 10, n // 100 + 1), 100)[:n]
    Phi, Gam = LT.discrete(A, B, 1.0)
    s = LT.rest(A, B, np.array([u[0], 1.0]))
    x = np.empty(n)
    for k in range(n):
        x[k] = s[0]
        s = Phi @ s + Gam @ np.array([u[k], 1.0])
    return x + rng.normal(0, noise, n), u


def _piece(x, u, lead=None):
    n = len(x)
    return Piece("p", {}, np.arange(n, dtype=float), x[:, None], u[:, None], np.zeros((n, 0)), np.zeros((n, 0)),
                 x=x[:, None], u_lead=lead)


def test_the_hidden_mode_and_the_free_run_are_recovered_from_the_logged_state():
    x, u = _record(0)
    a = 3000
    oe = latent_oe.fit([_piece(x[:a], u[:a])], 1, 1, 1.0, LT.oe_spreads(1, 1.0, a)[1:2])  # one start: 750 s
    lam = np.sort(np.linalg.eigvals(oe["A"]).real)
    np.testing.assert_allclose(lam, [-0.05, -0.0025], rtol=0.05)
    # the held-out part, its latent state run over the inputs before it: the noise level
    test = latent_oe._Problem([_piece(x[a:], u[a:], u[:a, None])], 1, 1, 1.0)
    sim, _ = test.simulate(oe["theta"], 0)
    assert np.sqrt(np.mean((sim[:, 0] - x[a:]) ** 2)) < 0.03
    # the continuous model's DC gain from u to x: (0.02 + 0.08) / 0.05 = 2
    gain = -np.linalg.solve(oe["A"], oe["B"][:, :1])[0, 0]
    np.testing.assert_allclose(gain, 2.0, rtol=0.03)


def test_the_simulation_by_modes_is_the_recursion():
    rng = np.random.default_rng(1)
    Phi = np.array([[0.9, 0.05], [-0.04, 0.95]])  # complex modes
    drive, x0 = rng.normal(size=(60, 2)), np.array([1.0, -2.0])
    want = np.empty((60, 2))
    want[0] = x0
    for k in range(59):
        want[k + 1] = Phi @ want[k] + drive[k]
    np.testing.assert_allclose(latent_oe._modes_run(Phi, drive, x0), want, atol=1e-12)
