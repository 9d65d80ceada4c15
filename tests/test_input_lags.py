"""Actuator lags: the exact ZOH recursion by hand, and the pipeline recovering a known lag."""

import numpy as np
import pandas as pd
import pytest

from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.identify.sindy.pipeline import identify, metrics
from tmscal.identify.sindy.recipe import SindyRecipe
from tmscal.signals.lags import first_order_lag


def test_lag_is_the_exact_solution_for_held_commands():
    u = np.r_[np.zeros(3), np.ones(6)][:, None]
    z = first_order_lag(u, [2.0], 1.0)[:, 0]
    # the command steps to 1 at sample 3 and is held: z rises from sample 4 on as 1 - exp(-(k-3)/2)
    np.testing.assert_allclose(z[:4], 0.0, atol=0)
    np.testing.assert_allclose(z[4:], 1 - np.exp(-np.arange(1, 6) / 2.0), rtol=1e-14)
    # τ = 0 is no lag; a column at rest stays at its first command
    both = first_order_lag(np.column_stack([u[:, 0], np.full(9, 7.0)]), [0.0, 3.0], 0.5)
    np.testing.assert_array_equal(both[:, 0], u[:, 0])
    np.testing.assert_allclose(both[:, 1], 7.0, rtol=1e-15)
    with pytest.raises(ValueError, match="must be finite and >= 0"):
        first_order_lag(u, [-1.0], 1.0)
    with pytest.raises(ValueError, match=r"expected \(n, 2\)"):
        first_order_lag(u, [1.0, 2.0], 1.0)


@pytest.fixture(scope="module")
def lagged_store(tmp_path_factory):
    """One state x' = 0.05·(y − x), an output y = 3·z of a command u through a 2 s lag."""
    rng = np.random.default_rng(4)
    n = 3000
    u = np.repeat(rng.uniform(0, 1, n // 20), 20)
    z = first_order_lag(u[:, None], [2.0], 1.0)[:, 0]
    y = 3.0 * z
    x = np.empty(n)
    x[0] = 1.0
    for k in range(n - 1):  # exact for y held over the step
        x[k + 1] = y[k] + (x[k] - y[k]) * np.exp(-0.05)
    table = pd.DataFrame({"case": np.zeros(n, dtype=np.int64), "t": np.arange(n, dtype=float),
                          "x": x, "u": u, "y": y + rng.normal(0, 0.01, n)})
    channels = [Channel("x", "1", role="state"), Channel("u", "1", role="input"), Channel("y", "1", role="output")]
    root = tmp_path_factory.mktemp("lag-store")
    store.save(Dataset("lagged", table, channels, dt=1.0, cases=[{"label": "lagged"}]), store=root)
    return root


def test_pipeline_recovers_a_known_actuator_lag(lagged_store):
    spec = {
        "kind": "sindy", "dataset": "lagged", "derivatives": {"method": "central"},
        "library": {"degree": 1}, "output_library": {"degree": 1},
        "optimizer": {"thresholds": [0.01]}, "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]},
        "refine": {"enabled": False},
    }
    plain = identify(SindyRecipe.model_validate(spec), store_dir=lagged_store)
    lagged = identify(SindyRecipe.model_validate({**spec, "input_lags": {"channels": ["u"], "grid_s": [0, 1, 2, 3, 4]}}),
                      store_dir=lagged_store)
    assert lagged.input_lags == {"u": 2.0}
    m = metrics(lagged)
    assert m["input_lags_s"] == {"u": 2.0}
    assert lagged.selected.models[None].meta["input_lags_s"] == {"u": 2.0}
    # measured 0.083 (y) and 0.031 (x) against 0.327 and 0.138 without the lag; what is left is the
    # test piece's start: cut from a recording, its lag starts at rest at its first command
    mp = metrics(plain)
    for c in ("y", "x"):
        assert m["states"][c]["test_sim_rmse"] < mp["states"][c]["test_sim_rmse"] / 3
    assert m["states"]["y"]["test_sim_rmse"] < 0.1


def test_model_of_commands_carries_the_actuator_as_a_state(lagged_store):
    from tmscal.models.simulate import simulate

    spec = {"kind": "sindy", "dataset": "lagged", "derivatives": {"method": "central"}, "library": {"degree": 1},
            "output_library": {"degree": 1}, "optimizer": {"thresholds": [0.01]},
            "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]}, "refine": {"enabled": False},
            "input_lags": {"channels": ["u"], "grid_s": [0, 2]}}
    model = identify(SindyRecipe.model_validate(spec), store_dir=lagged_store).selected.models[None]
    t = np.arange(200.0)
    u = np.repeat([[0.2], [0.9], [0.4], [0.7]], 50, axis=0)
    positions = model.to_model("positions")
    commands = model.to_model("commands", commands=True)
    assert commands.state_names == ["x", "u_act"] and commands.input_names == ["u"]
    assert positions.state_names == ["x"]
    a = simulate(positions, t, np.array([1.0]), first_order_lag(u, [2.0], 1.0), np.zeros((200, 0)))
    b = simulate(commands, t, np.array([1.0, 0.2]), u, np.zeros((200, 0)))
    # the actuator state is the exact lag at the samples (RK4 of the model against the data's recursion)
    np.testing.assert_allclose(b.x[:, 1], first_order_lag(u, [2.0], 1.0)[:, 0], atol=5e-4)  # RK4 at Δt/τ = 0.5
    # x differs by what holding the sampled position over each step (the free run on positions)
    # misses of the position moving within it: at most half a step of x's rate, 0.05/s here
    assert np.max(np.abs(b.x[:, 0] - a.x[:, 0])) < 0.05
    assert np.max(np.abs(b.x[:, 0] - a.x[:, 0])) > 1e-3  # and they are different computations


def test_without_outputs_the_lag_is_chosen_on_the_state_equations(lagged_store):
    spec = {"kind": "sindy", "dataset": "lagged", "channels": {"outputs": []}, "derivatives": {"method": "central"},
            "library": {"degree": 1}, "optimizer": {"thresholds": [0.01]},
            "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]}, "refine": {"enabled": False},
            "input_lags": {"channels": ["u"], "grid_s": [0, 1, 2, 3, 4]}}
    res = identify(SindyRecipe.model_validate(spec), store_dir=lagged_store)
    # measured 3 s: a central difference is the mean rate over two steps, which reads as about a
    # second more lag; the output equations (above) see the lag itself
    assert res.roles.outputs == [] and res.input_lags["u"] in (2.0, 3.0)


def test_a_fixed_lag_is_used_as_given_not_chosen(lagged_store):
    spec = {"kind": "sindy", "dataset": "lagged", "derivatives": {"method": "central"}, "library": {"degree": 1},
            "output_library": {"degree": 1}, "optimizer": {"thresholds": [0.01]},
            "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]}, "refine": {"enabled": False},
            "input_lags": {"fixed": {"u": 1.5}}}
    res = identify(SindyRecipe.model_validate(spec), store_dir=lagged_store)
    assert res.input_lags == {"u": 1.5} and res.lag_history == []  # a grid of one would have been tested against 0
    assert metrics(res)["input_lags_s"] == {"u": 1.5}
    with pytest.raises(Exception, match=r"input_lags.fixed \['v'\] are not inputs"):
        identify(SindyRecipe.model_validate({**spec, "input_lags": {"fixed": {"v": 1.0}}}), store_dir=lagged_store)
