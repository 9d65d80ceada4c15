"""The data's own scales: a first-order lag logged at 0.08 s and one logged at 300 s, and the
settings a template leaves "auto" read from them."""

import numpy as np
import pytest

from tmscal.identify import scales as SC
from tmscal.identify.pieces import Piece, Roles
from tmscal.identify.sindy.pipeline import resolve_auto
from tmscal.identify.sindy.recipe import SindyRecipe


def lag_piece(dt: float, tau: float, n: int, seed: int = 0) -> Piece:
    """x' = (u - x)/τ, u held steps of about 2 τ, 0.5 % noise."""
    rng = np.random.default_rng(seed)
    hold = max(1, int(2 * tau / dt))
    u = np.repeat(rng.uniform(0, 10, n // hold + 1), hold)[:n]
    x = np.empty(n)
    x[0] = u[0]
    a = np.exp(-dt / tau)
    for k in range(n - 1):
        x[k + 1] = u[k] + (x[k] - u[k]) * a
    x += rng.normal(0, 0.05, n)
    return Piece("p", {}, np.arange(n) * dt, x[:, None], u[:, None], np.zeros((n, 0)), np.zeros((n, 0)))


@pytest.mark.parametrize("dt, tau, n", [(0.08, 1.0, 500), (300.0, 6 * 3600.0, 1200)])
def test_time_constant_and_settings_follow_the_data(dt, tau, n):
    sc = SC.data_scales([lag_piece(dt, tau, n)])
    assert sc.dt == dt and sc.n_max == n
    assert sc.tau_slow == pytest.approx(tau, rel=0.2)
    recipe = SindyRecipe.model_validate({
        "kind": "sindy", "filter": {"kind": "centred", "window": "auto"},
        "derivatives": {"method": "smoothed_fd", "options": {"window_length": "auto"}},
        "refine": {"segment_s": "auto", "n_segments": "auto"},
        "input_lags": {"channels": "all", "grid_s": "auto"},
    })
    resolved, done = resolve_auto(recipe, sc, Roles(["x"], ["u"], [], []), {"x": "degC", "u": "1"})
    ratio = tau / dt  # 12.5 samples per time constant at 0.08 s, 72 at 300 s
    assert done["filter.window"] == (1 if ratio < 15 else 7)  # odd, about τ/(10 dt)
    assert done["derivatives.options.window_length"] % 2 == 1
    assert done["derivatives.options.window_length"] == pytest.approx(max(5, tau / (2 * dt)), abs=2)
    # two horizons: five time constants, and the whole piece
    assert done["refine.segment_s"] == pytest.approx([round(5 * sc.tau_slow / dt) * dt, (n - 1) * dt], rel=1e-9)
    assert all(k >= 1 for k in done["refine.n_segments"])
    assert done["input_lags.grid_s"][0] == 0 and done["input_lags.grid_s"][1] == pytest.approx(dt)
    assert done["input_lags.grid_s"][-1] == pytest.approx(2 * sc.tau_slow, rel=1e-3)
    assert resolved.refine.horizons()[0][0] == done["refine.segment_s"][0]


def test_a_piece_too_short_for_smoothed_differences_falls_back_to_central_ones():
    sc = SC.data_scales([lag_piece(1.0, 3.0, 6)])
    recipe = SindyRecipe.model_validate({"kind": "sindy", "derivatives": {"method": "smoothed_fd", "options": {"window_length": "auto"}}})
    resolved, done = resolve_auto(recipe, sc, Roles(["x"], ["u"], [], []), {"x": "degC", "u": "1"})
    assert done == {"derivatives.method": "central"} and resolved.derivatives.options == {}
