"""The SVM feedforward: heater-law thresholds, stored values, JSON round trip, scikit-learn rules."""

import json

import numpy as np
import pytest
from sklearn.svm import SVC
from sklearn.utils.estimator_checks import check_estimator

from tmscal.calibrate.feedforward import HeaterLaw, RBFClassifier, SVMFeedforward, fit_thresholds
from tmscal.errors import ArtifactError, DataError


def test_thresholds_on_a_hand_case():
    #        S0   S0   S0   S2   S0   S2   S2   S1   S2   S1   S1
    f = [-3.0, -2.0, -1.5, -1.0, -0.8, -0.2, 0.1, 0.3, 0.5, 1.0, 2.0]
    c = [0, 0, 0, 2, 0, 2, 2, 1, 2, 1, 1]
    f_lb, f_ub, n = fit_thresholds(f, c)
    # best: S0 below -0.9 (one S2 at -1.0 wrong) ... or below -0.5 (the S2 at -1.0 wrong, S0 at -0.8 right):
    # cuts f_lb = -0.5, f_ub in (0.1, 0.3) -> (-0.2, 0.1) S2 right, 0.3 S1 right, 0.5 S2 wrong: 2 errors;
    # f_ub in (0.5, 1.0) -> S1 at 0.3 wrong, S2 at 0.5 right: also 2. No pair does better.
    assert n == 2
    law = HeaterLaw(f_lb, f_ub, 0.0, 4.5)
    assert int(np.sum(law.classes(f) != np.array(c))) == 2
    assert f_lb == -0.5 and f_ub in (0.2, 0.75)


def test_thresholds_separable_and_law():
    f = np.array([-2.0, -1.0, 0.0, 0.5, 2.0, 3.0])
    c = np.array([0, 0, 2, 2, 1, 1])
    f_lb, f_ub, n = fit_thresholds(f, c)
    assert n == 0 and (f_lb, f_ub) == (-0.5, 1.25)
    law = HeaterLaw(f_lb, f_ub, 0.0, 4.5)
    np.testing.assert_allclose(law.command([-1.0, -0.5, 0.375, 1.25, 5.0]), [0.0, 0.0, 2.25, 4.5, 4.5])


def _data(n=300, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform([0, 0, 10, 0], [6000, 200, 30, 2], size=(n, 4))
    score = X[:, 0] / 6000 + X[:, 1] / 200 - 0.5 * X[:, 3] + 0.02 * (X[:, 2] - 20)
    classes = np.where(score < 0.6, 1, np.where(score > 0.8, 0, 2))
    return X, classes


def test_decision_function_equals_svc_and_round_trips_through_json():
    X, c = _data()
    two = c != 2
    clf = RBFClassifier(C=10.0, sigma=1.5).fit(X[two], c[two])
    Xs = (X - clf.offset_) / clf.scale_
    svc = SVC(C=10.0, gamma=1 / 1.5**2, tol=1e-6).fit(Xs[two], c[two])
    np.testing.assert_allclose(clf.decision_function(X), svc.decision_function(Xs), atol=1e-10)
    again = RBFClassifier.from_dict(json.loads(json.dumps(clf.to_dict())))
    np.testing.assert_array_equal(again.decision_function(X), clf.decision_function(X))


def test_feedforward_stored_values_and_round_trip():
    X, c = _data()
    ff = SVMFeedforward.fit(X, c, ["N", "L", "T_cw", "W_cw"], (0.0, 4.5), C=10.0, sigma=1.5)
    n_sv = ff.classifier.n_support_
    sv = ff.stored_values()
    # per support vector its 4 coordinates and weight; sigma, bias; 2 x 4 scaling; f_lb, f_ub
    assert sv["total"] == n_sv * 5 + 1 + 1 + 8 + 2
    assert sv["total"] == ff.classifier.stored_values() + 2
    again = SVMFeedforward.from_dict(json.loads(json.dumps(ff.to_dict())))
    np.testing.assert_array_equal(again.heater(X), ff.heater(X))
    np.testing.assert_array_equal(again.classes(X), ff.classes(X))
    assert np.mean(ff.classes(X) == c) > 0.9


def test_bad_inputs_are_clear():
    X, c = _data()
    with pytest.raises(DataError, match="S1"):
        SVMFeedforward.fit(X, np.zeros(len(X), dtype=int), ["a", "b", "c", "d"], (0, 1))
    d = SVMFeedforward.fit(X, c, ["a", "b", "c", "d"], (0, 1)).to_dict()
    d["features"] = d["features"][:3]
    with pytest.raises(ArtifactError, match="3 feature names"):
        SVMFeedforward.from_dict(d)
    with pytest.raises(ArtifactError, match="schema"):
        SVMFeedforward.from_dict({"schema": "x"})


def test_scikit_learn_estimator_checks():
    check_estimator(RBFClassifier())


def test_lookup_table_cells_and_stored_values():
    from tmscal.calibrate.tables import LookupTable

    ranges = np.array([[0, 6000], [0, 200], [10, 30], [0, 2]], dtype=float)
    counts = {}
    for n in (3, 6, 10):
        centres = LookupTable.centres(ranges, n)
        assert centres.shape == (n**4, 4)
        slow = np.where(centres[:, 0] > 3000, 0.0, 4.5)
        t = LookupTable(ranges, n, slow, np.full(n**4, 0.5), (0.0, 4.5))
        counts[n] = t.stored_values()
        np.testing.assert_array_equal(t.cell(centres), np.arange(n**4))  # each centre finds its own cell
    assert counts == {3: 170, 6: 2612, 10: 20036}  # Table III
    t = LookupTable(ranges, 3, np.array([0.0, 2.0, 4.5] * 27), np.zeros(81), (0.0, 4.5))
    # dimension 3 (W_cw) varies fastest: cells 0, 1, 2 at W_cw in [0, 2/3), [2/3, 4/3), [4/3, 2]; beyond clamps
    np.testing.assert_array_equal(t.classes([[100, 10, 11, 0.1], [100, 10, 11, 1.0], [100, 10, 11, 5.0]]), [0, 2, 1])


def _condition(F, best, side=""):
    from tmscal.calibrate.fitness import ConditionFitness

    F = np.asarray(F, dtype=float)
    nan = np.full(len(F), np.nan)
    return ConditionFitness(np.zeros(4), 90.0, np.linspace(0, 4.5, len(F)), nan, ~np.isnan(F), nan, nan, nan, nan,
                            nan, nan, F, best, side)


def test_tolerant_classes_and_validation_on_hand_cases():
    from tmscal.calibrate.design import tolerant_classes, validate_map
    from tmscal.calibrate.fitness import FitnessGrid

    # optimum S2 (level 2, F = 1.0); S0 at 0.995 is within 1 %, S1 at 0.9 is not
    a = _condition([0.995, 0.99, 1.0, 0.95, 0.9], 2)
    assert tolerant_classes(a, 0.01).tolist() == [True, False, True]
    assert tolerant_classes(a, 0.0).tolist() == [False, False, True]
    # optimum S1 by far; no other class close
    b = _condition([0.2, 0.5, 0.6, 0.8, 1.0], 4)
    assert tolerant_classes(b, 0.01).tolist() == [False, True, False]
    # no feasible candidate, setpoint above reach: only S1 (saturated heat) admitted
    c = _condition([np.nan] * 5, -1, "above")
    assert tolerant_classes(c, 0.5).tolist() == [False, True, False]
    grid = FitnessGrid(np.zeros((3, 4)), np.full(3, 90.0), [a, b, c])
    v = validate_map(lambda C, S: np.array([0, 2, 1]), grid, tolerance=0.01)  # a: S0 (near-tie), b: wrong, c: right
    assert v.accuracy == pytest.approx(1 / 3)
    assert v.accuracy_within_tolerance == pytest.approx(2 / 3)
    assert v.label_ambiguous == pytest.approx(1 / 3)
    assert v.confusion == [[0, 0, 0], [0, 1, 1], [1, 0, 0]]


def test_infinite_fitness_candidates_count_as_the_optimum():
    from tmscal.calibrate.design import tolerant_classes, validate_map
    from tmscal.calibrate.fitness import FitnessGrid

    # levels 3 and 4: no disturbance can push the output away (F = +inf); the optimum is there (S1 or S2)
    a = _condition([0.5, 0.8, 1.0, np.inf, np.inf], 4)
    assert tolerant_classes(a, 0.01).tolist() == [False, True, True]
    grid = FitnessGrid(np.zeros((1, 4)), np.full(1, 90.0), [a])
    v = validate_map(lambda C, S: np.array([1]), grid, lambda C, S: np.array([4.5]), tolerance=0.01)
    assert v.accuracy == 1.0 and v.label_ambiguous == 1.0
    assert np.isnan(v.fitness_loss_mean)  # no finite optimum to lose fitness against: not counted
