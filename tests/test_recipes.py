"""Recipe loading: kinds, unknown keys, overrides, acceptance."""

import pytest

from tmscal.errors import ConfigError, NotFoundError
from tmscal.recipes import apply_overrides, check_acceptance, load_recipe, parse_value

GOOD = """
kind = "pi"
seed = 3
[plant]
name = "thermal_mass"
[cycle]
duration = 10
dt = 1
references = { T = [[0, 50.0]] }
disturbances = { Q = [[0, 1.0]], T_cool = [[0, 20.0]], T_amb = [[0, 20.0]] }
[controller]
output = "T"
input = "V"
kp = 0.1
ti = 50
[acceptance]
"controllers.pi.T.rmse" = "<= 0.5"
"""


def write(tmp_path, text, name="r.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_recipe_loads_with_name_and_fields(tmp_path):
    r = load_recipe(write(tmp_path, GOOD, "my-run.toml"), "validate")
    assert r.name == "my-run"
    assert r.seed == 3
    assert r.controller.kp == 0.1
    assert r.cycle.references == {"T": [(0.0, 50.0)]}


def test_unknown_key_names_key_and_file(tmp_path):
    p = write(tmp_path, GOOD.replace("kp = 0.1", "kp = 0.1\nkd = 2"))
    with pytest.raises(ConfigError, match=r"r\.toml: unknown key 'controller\.kd'"):
        load_recipe(p, "validate")


def test_unknown_top_level_key(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key 'colour'"):
        load_recipe(write(tmp_path, 'colour = "red"\n' + GOOD), "validate")


def test_kind_of_another_command_is_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"kind 'pi' is a recipe for `tmscal validate`, not `tmscal identify`"):
        load_recipe(write(tmp_path, GOOD), "identify")


def test_unknown_kind(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown kind 'magic'"):
        load_recipe(write(tmp_path, GOOD.replace('kind = "pi"', 'kind = "magic"')), "validate")


def test_missing_file():
    with pytest.raises(NotFoundError, match="does not exist"):
        load_recipe("/nonexistent/x.toml", "validate")


def test_bad_toml_names_file(tmp_path):
    with pytest.raises(ConfigError, match=r"r\.toml: not valid TOML"):
        load_recipe(write(tmp_path, "kind = = 1"), "validate")


def test_wrong_type_names_field(tmp_path):
    with pytest.raises(ConfigError, match=r"controller\.kp"):
        load_recipe(write(tmp_path, GOOD.replace("kp = 0.1", 'kp = "fast"')), "validate")


def test_set_overrides_parse_toml_literals(tmp_path):
    r = load_recipe(write(tmp_path, GOOD), "validate",
                    overrides=["controller.kp=0.25", "seed=9", "cycle.references.T=[[0, 40.0], [5, 45.0]]"],
                    dataset="other")
    assert r.controller.kp == 0.25 and r.seed == 9 and r.dataset == "other"
    assert r.cycle.references["T"] == [(0.0, 40.0), (5.0, 45.0)]


def test_set_value_fallback_and_errors():
    assert parse_value("bev2") == "bev2"
    assert parse_value("[1, 2]") == [1, 2]
    assert parse_value('"x"') == "x"
    with pytest.raises(ConfigError, match="expected key.path=value"):
        apply_overrides({}, ["nokey"])
    with pytest.raises(ConfigError, match="is a value, not a table"):
        apply_overrides({"seed": 1}, ["seed.x=2"])


def test_bad_threshold_rule(tmp_path):
    p = write(tmp_path, GOOD.replace('"<= 0.5"', '"about 0.5"'))
    with pytest.raises(ConfigError, match="expected an operator"):
        load_recipe(p, "validate")


def test_acceptance_passes_fails_and_missing_metric(tmp_path):
    r = load_recipe(write(tmp_path, GOOD), "validate")
    assert check_acceptance(r, {"controllers": {"pi": {"T": {"rmse": 0.4}}}})[0]["passed"] is True
    assert check_acceptance(r, {"controllers": {"pi": {"T": {"rmse": 0.6}}}})[0]["passed"] is False
    assert check_acceptance(r, {"controllers": {"pi": {"T": {"rmse": None}}}})[0]["passed"] is False
    with pytest.raises(ConfigError, match=r"names metric 'controllers\.pi\.T\.rmse', which this run does not produce"):
        check_acceptance(r, {"controllers": {"pi": {}}})
