"""Artifacts: round trips, and each schema error names what is wrong."""

from __future__ import annotations

import hashlib
import json

import casadi as ca
import numpy as np
import pytest

from tmscal.errors import ArtifactError, NotFoundError
from tmscal.models import Model, artifacts, signals
from tmscal.models.artifacts import (
    ArraySpec,
    ArtifactSpec,
    ModelRecord,
    load_artifact,
    load_model,
    register_model_kind,
    save_artifact,
    save_model,
)
from tmscal.models.simulate import simulate

SPEC = ArtifactSpec(
    schema="tmscal.test-calibration",
    version=2,
    keys={"engine": str, "gains.kp": float, "gains.ti": float, "states": list},
    optional={"note": (str, type(None))},
    arrays={"A": ArraySpec(("n_x", "n_x")), "table": ArraySpec(("n_rows", 3), allow_nan=True)},
    dims={"n_x": "states"},
)
PAYLOAD = {"engine": "E1", "gains": {"kp": 1.5, "ti": 30}, "states": ["T_1", "T_2"], "note": None}


def arrays():
    table = np.arange(12.0).reshape(4, 3)
    table[1, 2] = np.nan
    return {"A": np.array([[1.0, 2.0], [3.0, 4.0]]), "table": table}


def test_round_trip_json_and_npz(tmp_path):
    path = save_artifact(tmp_path / "cal", SPEC, {**PAYLOAD, "gains": {"kp": np.float64(1.5), "ti": np.int64(30)}}, arrays())
    assert path == tmp_path / "cal.json" and (tmp_path / "cal.npz").is_file()
    doc = json.loads(path.read_text())
    assert doc["schema"] == "tmscal.test-calibration" and doc["schema_version"] == 2
    assert doc["arrays"]["shapes"] == {"A": [2, 2], "table": [4, 3]}
    art = load_artifact(path, SPEC)
    assert art.payload == PAYLOAD and art.version == 2
    np.testing.assert_array_equal(art.arrays["A"], arrays()["A"])
    np.testing.assert_array_equal(art.arrays["table"], arrays()["table"])  # NaN kept where allowed
    assert art.dims == {"n_x": 2, "n_rows": 4}


def test_no_arrays_means_no_npz(tmp_path):
    spec = ArtifactSpec("tmscal.test-result", 1, keys={"rmse": float})
    path = save_artifact(tmp_path / "r.json", spec, {"rmse": 0.25})
    assert not (tmp_path / "r.npz").exists()
    assert load_artifact(path, spec).payload == {"rmse": 0.25}


def write_doc(tmp_path, mutate):
    path = save_artifact(tmp_path / "cal.json", SPEC, dict(PAYLOAD), arrays())
    doc = json.loads(path.read_text())
    mutate(doc)
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["payload"].pop("engine"), "missing key 'engine'"),
        (lambda d: d["payload"]["gains"].pop("ti"), "missing key 'gains.ti'"),
        (lambda d: d["payload"]["gains"].update(kp="fast"), "key 'gains.kp' is str 'fast', expected a number"),
        (lambda d: d["payload"].update(engine=True), "key 'engine' is bool True, expected a string"),
        (lambda d: d["payload"].update(colour="red"), "unexpected key 'colour'"),
        (lambda d: d.update(schema="tmscal.model"), "schema is 'tmscal.model', expected 'tmscal.test-calibration'"),
        (lambda d: d.update(schema_version=3), "written by a newer tmscal"),
        (lambda d: d.update(schema_version="2"), "key 'schema_version' is '2', expected an integer"),
        (lambda d: d["arrays"].update(sha256="0" * 64), "cal.npz does not match the sha256"),
        (lambda d: d.pop("payload"), "missing key 'payload'"),
    ],
)
def test_schema_errors_name_the_key(tmp_path, mutate, message):
    path = write_doc(tmp_path, mutate)
    with pytest.raises(ArtifactError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_artifact(path, SPEC)


def test_newer_version_message_says_upgrade(tmp_path):
    path = write_doc(tmp_path, lambda d: d.update(schema_version=7))
    with pytest.raises(ArtifactError) as info:
        load_artifact(path, SPEC)
    assert "schema_version 7" in str(info.value) and "reads up to version 2" in str(info.value)
    assert "upgrade tmscal" in str(info.value)


def test_older_than_supported_version(tmp_path):
    path = write_doc(tmp_path, lambda d: d.update(schema_version=1))
    old_ok = load_artifact(path, SPEC)
    assert old_ok.version == 1
    strict = ArtifactSpec(**{**SPEC.__dict__, "min_version": 2})
    with pytest.raises(ArtifactError, match="older than this tmscal reads"):
        load_artifact(path, strict)


def test_wrong_shape_missing_and_nan_arrays_name_the_array(tmp_path):
    bad_shape = {**arrays(), "A": np.zeros((3, 3))}
    with pytest.raises(ArtifactError, match=r"array 'A' has shape \(3, 3\), expected \(n_x, n_x\) with n_x = 2"):
        save_artifact(tmp_path / "a", SPEC, PAYLOAD, bad_shape)
    with pytest.raises(ArtifactError, match=r"array 'table' has shape \(4, 2\), expected \(n_rows, 3\)"):
        save_artifact(tmp_path / "a", SPEC, PAYLOAD, {**arrays(), "table": np.zeros((4, 2))})
    with pytest.raises(ArtifactError, match="missing array 'table'"):
        save_artifact(tmp_path / "a", SPEC, PAYLOAD, {"A": arrays()["A"]})
    nan_A = arrays()["A"].copy()
    nan_A[1, 0] = np.nan
    with pytest.raises(ArtifactError, match=r"array 'A' has nan at index \(1, 0\), where NaN/inf is not allowed"):
        save_artifact(tmp_path / "a", SPEC, PAYLOAD, {**arrays(), "A": nan_A})
    with pytest.raises(ArtifactError, match="unexpected array 'B'"):
        save_artifact(tmp_path / "a", SPEC, PAYLOAD, {**arrays(), "B": np.zeros(2)})
    assert list(tmp_path.iterdir()) == []  # nothing written for invalid input


def test_nan_array_written_by_someone_else_is_refused_on_load(tmp_path):
    path = save_artifact(tmp_path / "cal", SPEC, PAYLOAD, arrays())
    bad = arrays()
    bad["A"][0, 1] = np.inf
    np.savez_compressed(tmp_path / "cal.npz", **bad)
    doc = json.loads(path.read_text())
    doc["arrays"]["sha256"] = hashlib.sha256((tmp_path / "cal.npz").read_bytes()).hexdigest()
    path.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match=r"array 'A' has inf at index \(0, 1\)"):
        load_artifact(path, SPEC)


def test_pickled_object_arrays_are_never_loaded(tmp_path):
    spec = ArtifactSpec("tmscal.test-x", 1, keys={}, extra_arrays=True)
    with pytest.raises(ArtifactError, match="array 'obj' has dtype object"):
        save_artifact(tmp_path / "x", spec, {}, {"obj": np.array([{"a": 1}], dtype=object)})
    path = save_artifact(tmp_path / "x", spec, {}, {"ok": np.zeros(1)})
    np.savez(tmp_path / "x.npz", obj=np.array([{"a": 1}], dtype=object))  # pickles inside
    doc = json.loads(path.read_text())
    doc["arrays"]["sha256"] = hashlib.sha256((tmp_path / "x.npz").read_bytes()).hexdigest()
    path.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match="cannot be read without pickle"):
        load_artifact(path, spec)


def test_non_json_payload_values_are_refused(tmp_path):
    with pytest.raises(ArtifactError, match=r"key 'payload.gains.kp' is nan"):
        save_artifact(tmp_path / "a", SPEC, {**PAYLOAD, "gains": {"kp": float("nan"), "ti": 1.0}}, arrays())
    with pytest.raises(ArtifactError, match=r"key 'payload.engine' is a set"):
        save_artifact(tmp_path / "a", SPEC, {**PAYLOAD, "engine": {"E1"}}, arrays())
    (tmp_path / "b.json").write_text('{"schema": "tmscal.test-calibration", "schema_version": 2, "payload": {"x": NaN}}')
    with pytest.raises(ArtifactError, match="not a valid JSON artifact"):
        load_artifact(tmp_path / "b.json", SPEC)


def test_missing_file_and_missing_npz(tmp_path):
    with pytest.raises(NotFoundError):
        load_artifact(tmp_path / "nope.json", SPEC)
    path = save_artifact(tmp_path / "cal", SPEC, PAYLOAD, arrays())
    (tmp_path / "cal.npz").unlink()
    with pytest.raises(ArtifactError, match="its arrays file cal.npz is missing"):
        load_artifact(path, SPEC)


# --- models -------------------------------------------------------------------------------------
def build_linear(rec: ModelRecord) -> Model:
    """A registered kind: dx/dt = A x + B u + k d, y = x, with A, B from the artifact's arrays."""
    nx, nu = rec.arrays["B"].shape
    x, u, d, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("d", len(rec.disturbances)), ca.SX.sym("p", 1)
    xdot = ca.mtimes(ca.DM(rec.arrays["A"]), x) + ca.mtimes(ca.DM(rec.arrays["B"]), u) + p[0] * d[0]
    return Model.from_expressions(
        rec.name, x=x, u=u, d=d, p=p, xdot=xdot, y=x[: rec.build["n_out"]], states=rec.states, inputs=rec.inputs,
        disturbances=rec.disturbances, outputs=rec.outputs, params=rec.params, p_value=rec.p, meta=rec.meta,
    )


A_LIN, B_LIN = np.array([[-0.1, 0.02], [0.0, -0.5]]), np.array([[0.0], [0.3]])


def linear_record(n_out=1) -> ModelRecord:
    return ModelRecord(
        name="lin", kind="test-linear",
        states=signals(["T_1", "T_2"], ["degC", "degC"], [-40, -40], [150, 150]),
        inputs=signals(["V1"]), disturbances=signals(["T_amb"], ["degC"]),
        outputs=signals(["T_1", "T_2"][:n_out], ["degC"] * n_out), params=signals(["k_amb"]),
        p=np.array([0.05]), build={"n_out": n_out}, arrays={"A": A_LIN, "B": B_LIN}, meta={"fitted_on": "bev"},
    )


@pytest.fixture
def kinds(monkeypatch):
    """An empty model-kind registry for the test, so test kinds do not leak."""
    monkeypatch.setattr(artifacts, "_MODEL_KINDS", {})


def test_model_round_trip_rebuilds_and_simulates_identically(tmp_path, kinds):
    register_model_kind("test-linear", build_linear)
    model = build_linear(linear_record())
    model.p = np.array([0.07])
    path = save_model(tmp_path / "model", model, "test-linear", {"n_out": 1}, {"A": A_LIN, "B": B_LIN})
    loaded = load_model(path)
    assert loaded.states == model.states and loaded.params == model.params
    assert loaded.states[0].lower == -40 and loaded.inputs[0].upper == np.inf  # infinite bound stored as null
    assert loaded.meta == {"fitted_on": "bev"}
    np.testing.assert_array_equal(loaded.p, [0.07])
    t = np.arange(0.0, 50.0)
    u, d = np.ones((50, 1)), np.full((50, 1), 35.0)
    a, b = simulate(model, t, [20.0, 20.0], u, d), simulate(loaded, t, [20.0, 20.0], u, d)
    np.testing.assert_array_equal(a.x, b.x)


def test_model_errors(tmp_path, kinds):
    register_model_kind("test-linear", build_linear)
    model = build_linear(linear_record())
    path = save_model(tmp_path / "m", model, "test-unknown", {"n_out": 1}, {"A": A_LIN, "B": B_LIN})
    with pytest.raises(ArtifactError, match="'test-unknown', not a registered model kind"):
        load_model(path)
    path = save_model(tmp_path / "m2", model, "test-linear", {"n_out": 2}, {"A": A_LIN, "B": B_LIN})
    with pytest.raises(ArtifactError, match="'test-linear' builder could not rebuild the model .*returns size 2"):
        load_model(path)
    # a builder that declares its own signals must agree with the stored ones
    register_model_kind("test-fixed", lambda rec: build_linear(linear_record()))
    kelvin = build_linear(linear_record())
    kelvin.states = signals(["T_1", "T_2"], ["K", "K"], [-40, -40], [150, 150])
    with pytest.raises(ArtifactError, match="differ from the stored key 'states'"):
        load_model(save_model(tmp_path / "m4", kelvin, "test-fixed", {}, {"A": A_LIN, "B": B_LIN}))
    with pytest.raises(ArtifactError, match="'p' is reserved"):
        save_model(tmp_path / "m3", model, "test-linear", {}, {"p": np.zeros(1)})
    doc = json.loads((tmp_path / "m.json").read_text())
    doc["payload"]["states"][0]["lower"] = "cold"
    (tmp_path / "m.json").write_text(json.dumps(doc))
    register_model_kind("test-unknown", build_linear)
    with pytest.raises(ArtifactError, match=r"key 'states\[0\].lower' is str 'cold', expected a number"):
        load_model(tmp_path / "m.json")
