"""Models by reference: load_model in a fresh process, and [model] run / artifact / plant resolved
with the training data's range per configuration."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.errors import ArtifactError, ConfigError, NotFoundError
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.splits import split_cases
from tmscal.identify.sindy.terms import polynomial, library
from tmscal.models.artifacts import load_model
from tmscal.models.reference import Box, ModelRef, resolve_model
from tmscal.paths import repo_root


def small_model(gain: float) -> SindyModel:
    """dT/dt = -0.1 (T - T_amb) + gain * u, read through a 2 s actuator lag."""
    lib = library(["T", "u", "T_amb"], polynomial(["T", "u", "T_amb"], 1))
    coef = np.zeros((len(lib), 1))
    coef[lib.names.index("T"), 0], coef[lib.names.index("T_amb"), 0], coef[lib.names.index("u"), 0] = -0.1, 0.1, gain
    return SindyModel(terms=lib, coef=coef, states=["T"], inputs=["u"], disturbances=["T_amb"],
                      meta={"input_lags_s": {"u": 2.0}})


def fresh_load(path, commands=None) -> dict:
    """Load ``path`` with load_model in a new interpreter that imported nothing else of tmscal."""
    code = (
        "import json, sys; from tmscal.models.artifacts import load_model; "
        f"m = load_model({str(path)!r}, commands={commands!r}); "
        "print(json.dumps({'states': m.state_names, 'inputs': m.input_names, "
        "'xdot': [float(v) for v in m.rhs([30.0] * m.nx, [1.0], [20.0])], "
        "'sindy_imported_before': False}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=repo_root(), timeout=120,
                         env={"PYTHONPATH": str(repo_root()), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_both_model_artifacts_load_in_a_fresh_process(tmp_path):
    m = small_model(0.5)
    own = m.save(tmp_path / "model-a.json")  # what the SINDy runner writes
    generic = m.save_model(tmp_path / "generic", "small")  # a tmscal.model of kind sindy (commands form)
    got = fresh_load(own)
    assert got["states"] == ["T"] and got["inputs"] == ["u"]
    assert got["xdot"] == pytest.approx([-0.1 * 10 + 0.5])  # T = 30, T_amb = 20, u_pos = 1
    got = fresh_load(own, commands=True)
    assert got["states"] == ["T", "u_act"]
    # the lag state: (u - u_act) / 2 = (1 - 30) / 2
    assert got["xdot"] == pytest.approx([-1.0 + 0.5 * 30.0, (1.0 - 30.0) / 2.0])
    assert fresh_load(generic)["states"] == ["T", "u_act"]
    with pytest.raises(ArtifactError, match="saved with commands=True"):
        load_model(generic, commands=False)


# --- a fake identify run on a small dataset ----------------------------------------------------
CONFIGS = ["heat_pumping", "radiator"]


@pytest.fixture(scope="module")
def run_tree(tmp_path_factory):
    """A store with a 12-case dataset and a run directory as the SINDy runner leaves it."""
    root = tmp_path_factory.mktemp("ref")
    rng = np.random.default_rng(3)
    frames, cases = [], []
    for i in range(12):
        conf = CONFIGS[i % 2]
        hi = 0.3 if conf == "heat_pumping" else 1.0
        n = 20
        frames.append(pd.DataFrame({"case": i, "t": np.arange(n, dtype=float), "T": rng.uniform(10, 40, n) + i,
                                    "u": rng.uniform(0, hi, n), "T_amb": np.full(n, 20.0 + i), "m": rng.uniform(1, 20, n)}))
        cases.append({"label": f"c{i}", "configuration": conf, "climate": "hot"})
    table = pd.concat(frames, ignore_index=True)
    channels = [Channel("T", "degC", "state"), Channel("u", "1", "input"), Channel("T_amb", "degC", "disturbance"),
                Channel("m", "l/min", "output")]
    ds = Dataset("tiny", table, channels, dt=1.0, cases=cases)
    store.save(ds, store=root / "store")
    run = root / "reports" / "tiny-sindy" / "20260101T000000Z"
    (run / "artifacts").mkdir(parents=True)
    for k, conf in enumerate(CONFIGS):
        small_model(0.5 + k).save(run / "artifacts" / f"model-{conf}.json")
    summary = {"status": "ok", "command": "identify", "recipe": {"name": "tiny-sindy"}, "started": "20260101T000000Z",
               "dataset": {"name": "tiny", "sha256": ds.content_sha256()},
               "recipe_resolved": {"seed": 5, "split": {"by": "case", "fractions": [0.6, 0.2, 0.2],
                                                        "stratify": ["configuration"]},
                                   "models": {"attribute": "configuration"}}}
    (run / "summary.json").write_text(json.dumps(summary))
    (run.parent / "latest").symlink_to(run.name)
    return root, ds


def test_run_reference_gives_the_model_and_the_training_box_of_its_configuration(run_tree):
    root, ds = run_tree
    res = resolve_model(ModelRef(run="tiny-sindy", configuration="heat_pumping"), out_root=root / "reports",
                        store=root / "store")
    assert res.model.state_names == ["T", "u_act"] and res.model.name == "tiny-sindy:heat_pumping"
    assert res.configurations == CONFIGS and res.dataset == "tiny"
    train = split_cases(ds.cases, (0.6, 0.2, 0.2), ["configuration"], 5)["train"]
    mine = [i for i in train if ds.cases[i]["configuration"] == "heat_pumping"]
    rows = ds.table[ds.table["case"].isin(mine)]
    tr = res.trusted
    assert tr.cases == [f"c{i}" for i in mine] and tr.configuration == "heat_pumping"
    assert tr.box.get("u") == (rows["u"].min(), rows["u"].max()) and rows["u"].max() <= 0.3
    assert tr.box.get("u_act") == tr.box.get("u")  # an actuator state takes its command's range
    assert tr.box.get("m") == (rows["m"].min(), rows["m"].max())
    assert set(tr.by_configuration) == set(CONFIGS) and tr.by_configuration["radiator"].upper["u"] > 0.3
    assert res.provenance["dataset"]["name"] == "tiny" and len(res.provenance["artifact_sha256"]) == 64
    # the same model as an artifact path finds its run, and the configuration from the file name
    art = resolve_model(ModelRef(artifact=str(res.artifact)), store=root / "store")
    assert art.configuration == "heat_pumping" and art.trusted.box.to_dict() == tr.box.to_dict()


def test_missing_runs_and_configurations_say_what_exists(run_tree, tmp_path):
    root, _ = run_tree
    with pytest.raises(NotFoundError, match=r"make it with `tmscal identify recipes/bev-sindy.toml --out "):
        resolve_model(ModelRef(run="bev-sindy"), out_root=tmp_path)
    with pytest.raises(ConfigError, match="has no model for configuration 'chiller'; it has: heat_pumping, radiator"):
        resolve_model(ModelRef(run="tiny-sindy", configuration="chiller"), out_root=root / "reports")
    with pytest.raises(ConfigError, match="set model.configuration to one of them"):
        resolve_model(ModelRef(run="tiny-sindy"), out_root=root / "reports")
    with pytest.raises(ValueError, match="exactly one of"):
        ModelRef(run="a", plant="bev")


def test_plant_reference_and_a_box_widened():
    res = resolve_model(ModelRef(plant="bev", params={"UA_cpl": 420.0}))
    assert res.source == "plant" and res.trusted is None and res.model.nx == 13
    assert res.model.p[list(res.model.params).index(next(s for s in res.model.params if s.name == "UA_cpl"))] == 420.0
    b = Box({"T": 10.0}, {"T": 30.0}).widened(0.05)
    assert b.get("T") == (9.0, 31.0) and b.get("nope") is None


def test_plant_options_reach_the_builder_and_apply_to_plants_only():
    from tmscal.models.reference import ModelRef, resolve_model

    r = resolve_model(ModelRef(plant="bev", options={"chiller_smoothing_W": 100.0}))
    assert r.model.meta["chiller_smoothing_W"] == 100.0 and r.provenance["options"] == {"chiller_smoothing_W": 100.0}
    with pytest.raises(ValueError, match="model.options applies to model.plant only"):
        ModelRef(run="bev-sindy", options={"chiller_smoothing_W": 100.0})
    from tmscal.errors import ConfigError

    with pytest.raises(ConfigError, match="does not take the options"):
        resolve_model(ModelRef(plant="bev", options={"smoothing": 1.0}))


def test_a_closed_loops_model_spec_shares_the_reference_rules_and_adds_step_tests():
    from tmscal.control.factory import ModelSpec

    refs = ModelSpec(run="bev-sindy", candidate="global", configuration=["chiller", "radiator"], commands=False).refs()
    assert [(r.run, r.candidate, r.configuration, r.commands) for r in refs] == \
        [("bev-sindy", "global", "chiller", False), ("bev-sindy", "global", "radiator", False)]
    assert ModelSpec(plant="bev", options={"chiller_smoothing_W": 100.0}).refs()[0].options == {"chiller_smoothing_W": 100.0}
    with pytest.raises(ValueError, match=r"exactly one of model.run, model.artifact, model.plant, model.step_test \(got none\)"):
        ModelSpec(u_bounds={"fan": (0.0, 1.0)})
    with pytest.raises(ValueError, match="model.options applies to model.plant only"):
        ModelSpec(run="bev-sindy", options={"chiller_smoothing_W": 100.0})
    assert ModelSpec(step_test={"states": ["T"], "u0": {"fan": 1.0}}).step_test is not None
