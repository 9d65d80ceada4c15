"""The feedforward map stored as a support-vector classifier (Vermillion et al., eqs. 36-39).

Conditions whose optimal heater setting is off (S0) or fully on (S1) train an RBF support-vector
classifier ``f(d0) = Σ_i w_i exp(-|s(d0) - s(d_i)|² / σ²) + b`` (37, 38), with ``s`` the input
scaling; the heater law (39) then maps ``f`` to a heater command::

    u_ht = 0                                  f < f_lb
    u_ht = u_max                              f > f_ub
    u_ht = u_max (f - f_lb) / (f_ub - f_lb)   otherwise (class S2)

with ``f_lb``, ``f_ub`` minimising the misclassified training points of all three classes. The
fast input (bypass ratio) is then trimmed to the setpoint by the model.

:class:`RBFClassifier` is a scikit-learn estimator (it passes ``check_estimator`` as a binary
classifier) that fits with :class:`sklearn.svm.SVC` and keeps only plain numbers: it saves to
JSON and evaluates its decision function itself, so a reloaded map predicts exactly what was
fitted, without pickle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.svm import SVC
from sklearn.utils.multiclass import type_of_target
from sklearn.utils.validation import check_is_fitted, validate_data

from tmscal.calibrate.fitness import CLASS_BETWEEN, CLASS_NAMES, CLASS_OFF, CLASS_ON
from tmscal.errors import ArtifactError, ConfigError, DataError

SCHEMA = "tmscal.svm-feedforward"


class RBFClassifier(ClassifierMixin, BaseEstimator):
    """Binary RBF support-vector classifier with a JSON-able fitted state.

    Parameters
    ----------
    C : float
        Soft-margin penalty of :class:`sklearn.svm.SVC`.
    sigma : float or None
        Kernel width in scaled units, ``K = exp(-|a - b|² / σ²)`` (37); None: ``σ² = n_features``
        (scikit-learn's ``gamma="scale"`` on standardised inputs).
    tol : float
        SVC's stopping tolerance.

    Attributes
    ----------
    classes_ : ndarray, shape (2,)
    offset_, scale_ : ndarray, shape (n_features,)
        Standardisation ``s(x) = (x - offset_) / scale_``.
    support_vectors_ : ndarray, shape (n_sv, n_features)
        In scaled units.
    dual_coef_ : ndarray, shape (n_sv,)
        The weights ``w_i`` (their sign is the class: positive for ``classes_[1]``).
    intercept_ : float
    sigma_ : float
    n_features_in_ : int
    """

    def __init__(self, C=1.0, sigma=None, tol=1e-6):
        self.C = C
        self.sigma = sigma
        self.tol = tol

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.classifier_tags.multi_class = False
        return tags

    def fit(self, X, y):
        X, y = validate_data(self, X, y)
        kind = type_of_target(y, input_name="y", raise_unknown=True)
        if kind != "binary":
            raise ValueError(f"Only binary classification is supported. The type of the target is {kind}.")
        self.classes_ = np.unique(y)
        if len(self.classes_) != 2:
            raise ValueError(f"Only binary classification is supported; y has {len(self.classes_)} class(es)")
        self.offset_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 0, scale, 1.0)
        Xs = (X - self.offset_) / self.scale_
        self.sigma_ = float(self.sigma) if self.sigma is not None else float(np.sqrt(X.shape[1]))
        svc = SVC(C=self.C, kernel="rbf", gamma=1.0 / self.sigma_**2, tol=self.tol).fit(Xs, y)
        self.support_vectors_ = np.asarray(svc.support_vectors_, dtype=float)
        self.dual_coef_ = np.asarray(svc.dual_coef_, dtype=float).reshape(-1)
        self.intercept_ = float(svc.intercept_[0])
        return self

    def decision_function(self, X) -> np.ndarray:
        """``f(x)`` (38) plus the bias, shape (n_samples,); positive means ``classes_[1]``."""
        check_is_fitted(self, "support_vectors_")
        X = validate_data(self, X, reset=False)
        Xs = (X - self.offset_) / self.scale_
        d2 = (Xs**2).sum(axis=1)[:, None] - 2.0 * Xs @ self.support_vectors_.T + (self.support_vectors_**2).sum(axis=1)[None, :]
        return np.exp(-np.maximum(d2, 0.0) / self.sigma_**2) @ self.dual_coef_ + self.intercept_

    def predict(self, X) -> np.ndarray:
        check_is_fitted(self, "support_vectors_")
        return self.classes_[(self.decision_function(X) > 0).astype(int)]

    @property
    def n_support_(self) -> int:
        return len(self.dual_coef_)

    def to_dict(self) -> dict:
        """The fitted parameters as plain JSON types."""
        check_is_fitted(self, "support_vectors_")
        return {
            "C": float(self.C), "sigma": self.sigma_, "tol": float(self.tol), "classes": self.classes_.tolist(),
            "offset": self.offset_.tolist(), "scale": self.scale_.tolist(),
            "support_vectors": self.support_vectors_.tolist(), "dual_coef": self.dual_coef_.tolist(),
            "intercept": self.intercept_,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "RBFClassifier":
        try:
            clf = cls(C=d["C"], sigma=d["sigma"], tol=d["tol"])
            clf.classes_ = np.asarray(d["classes"])
            clf.offset_ = np.asarray(d["offset"], dtype=float)
            clf.scale_ = np.asarray(d["scale"], dtype=float)
            clf.support_vectors_ = np.asarray(d["support_vectors"], dtype=float).reshape(len(d["dual_coef"]), -1)
            clf.dual_coef_ = np.asarray(d["dual_coef"], dtype=float)
            clf.intercept_ = float(d["intercept"])
            clf.sigma_ = float(d["sigma"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"RBF classifier parameters: {exc!r}") from None
        clf.n_features_in_ = clf.offset_.shape[0]
        if clf.support_vectors_.shape[1] != clf.n_features_in_ or clf.scale_.shape != clf.offset_.shape:
            raise ArtifactError(
                f"RBF classifier parameters: support vectors of {clf.support_vectors_.shape[1]} features, "
                f"scaling of {clf.n_features_in_}"
            )
        return clf

    def stored_values(self) -> int:
        """Scalars the classifier needs online: per support vector its coordinates and weight,
        the kernel width, the bias and the input scaling (offset and scale per feature)."""
        n_sv, n_f = self.support_vectors_.shape
        return n_sv * (n_f + 1) + 1 + 1 + 2 * n_f


@dataclass(frozen=True)
class HeaterLaw:
    """Eq. (39): heater command from the classifier output ``f``."""

    f_lb: float
    f_ub: float
    u_min: float
    u_max: float

    def command(self, f) -> np.ndarray:
        f = np.asarray(f, dtype=float)
        frac = np.clip((f - self.f_lb) / (self.f_ub - self.f_lb), 0.0, 1.0) if self.f_ub > self.f_lb else (f > self.f_ub) * 1.0
        return self.u_min + (self.u_max - self.u_min) * frac

    def classes(self, f) -> np.ndarray:
        """The class of the command: S0 below ``f_lb``, S1 above ``f_ub``, S2 between."""
        f = np.asarray(f, dtype=float)
        return np.where(f < self.f_lb, CLASS_OFF, np.where(f > self.f_ub, CLASS_ON, CLASS_BETWEEN))


def fit_thresholds(f, classes) -> tuple[float, float, int]:
    """``(f_lb, f_ub, n_misclassified)`` minimising the training points the law (39) puts in the
    wrong class: S0 at ``f >= f_lb``, S1 at ``f <= f_ub``, S2 outside ``[f_lb, f_ub]``.

    Thresholds are midpoints between consecutive sorted ``f`` (or one unit beyond the ends);
    among equal counts the pair nearest the middle of the tied range is taken.

    Parameters
    ----------
    f : array_like, shape (n,)
    classes : array_like of int, shape (n,)
    """
    f = np.asarray(f, dtype=float)
    c = np.asarray(classes, dtype=int)
    order = np.argsort(f, kind="stable")
    fs, cs = f[order], c[order]
    n = len(fs)
    cuts = np.r_[fs[0] - 1.0, 0.5 * (fs[1:] + fs[:-1]), fs[-1] + 1.0] if n else np.array([-1.0, 1.0])
    # position i: the cut below point i (points < i are under it)
    below = {k: np.r_[0, np.cumsum(cs == k)] for k in (CLASS_OFF, CLASS_ON, CLASS_BETWEEN)}
    tot = {k: below[k][-1] for k in below}
    i = np.arange(n + 1)[:, None]
    j = np.arange(n + 1)[None, :]
    errors = (tot[CLASS_OFF] - below[CLASS_OFF][i]) + below[CLASS_ON][j] + below[CLASS_BETWEEN][i] + (
        tot[CLASS_BETWEEN] - below[CLASS_BETWEEN][j])
    errors = np.where(j >= i, errors, np.iinfo(np.int64).max)
    best = errors.min()
    ii, jj = np.nonzero(errors == best)
    k = len(ii) // 2
    return float(cuts[ii[k]]), float(cuts[jj[k]]), int(best)


def _check_classes(classes) -> None:
    counts = {CLASS_NAMES[k]: int(np.sum(classes == k)) for k in CLASS_NAMES}
    if counts["S0"] < 2 or counts["S1"] < 2:
        raise DataError(
            f"the SVM feedforward needs training conditions where the heater is optimally off (S0) and on (S1); "
            f"got {counts}: widen the condition ranges"
        )


def _fold_labels(n: int, folds: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).permutation(n) % folds


def out_of_fold_decision(X, classes, C, sigma, folds: int, seed: int = 0) -> np.ndarray:
    """Each point's classifier output from a classifier trained on the other folds' S0/S1 points."""
    X = np.asarray(X, dtype=float)
    classes = np.asarray(classes, dtype=int)
    fold = _fold_labels(len(X), folds, seed)
    f = np.empty(len(X))
    for k in range(folds):
        train = (fold != k) & (classes != CLASS_BETWEEN)
        if len(np.unique(classes[train])) < 2:
            raise DataError(f"fold {k} of {folds} has training conditions of one class only: fewer folds or more conditions")
        f[fold == k] = RBFClassifier(C=C, sigma=sigma).fit(X[train], classes[train]).decision_function(X[fold == k])
    return f


@dataclass
class Candidate:
    """One hyper-parameter pair of the selection, with its cross-validated accuracy."""

    C: float
    sigma: float
    cv_accuracy: float
    stored_values: int
    n_support: int


def select_feedforward(X, classes, features, u_range, Cs, sigmas, folds: int = 5, seed: int = 0,
                       max_stored_values: int | None = None) -> tuple["SVMFeedforward", list[Candidate], bool]:
    """The (C, σ) pair of best cross-validated three-class accuracy among those within the budget
    of stored values (fewest stored values on a tie); when none fits the budget, the fewest
    stored values. Returns the fitted feedforward, every candidate, and whether the budget held.

    Cross-validated accuracy: out-of-fold outputs (:func:`out_of_fold_decision`), thresholds
    fitted on them, and the share of training points the law then classifies right (the
    thresholds see every fold, so this is slightly optimistic; the validation set is the honest
    figure)."""
    X = np.asarray(X, dtype=float)
    classes = np.asarray(classes, dtype=int)
    _check_classes(classes)
    two = classes != CLASS_BETWEEN
    cands = []
    for C in Cs:
        for sigma in sigmas:
            f = out_of_fold_decision(X, classes, C, sigma, folds, seed)
            f_lb, f_ub, miss = fit_thresholds(f, classes)
            clf = RBFClassifier(C=C, sigma=sigma).fit(X[two], classes[two])
            cands.append(Candidate(float(C), float(sigma), 1.0 - miss / len(X), clf.stored_values() + 2, clf.n_support_))
    within = [c for c in cands if max_stored_values is None or c.stored_values <= max_stored_values]
    pool = within or cands
    best = max(pool, key=lambda c: (c.cv_accuracy, -c.stored_values)) if within else min(pool, key=lambda c: c.stored_values)
    ff = SVMFeedforward.fit(X, classes, features, u_range, C=best.C, sigma=best.sigma, folds=folds, seed=seed)
    return ff, cands, bool(within)


@dataclass
class SVMFeedforward:
    """The stored feedforward: classifier, heater law and the names of its features."""

    features: list[str]
    classifier: RBFClassifier
    law: HeaterLaw

    @classmethod
    def fit(cls, X, classes, features, u_range, C=1.0, sigma=None, folds: int | None = None, seed: int = 0) -> "SVMFeedforward":
        """Train on conditions ``X`` (n, n_features) with optimal classes (S0/S1/S2 as 0/1/2).

        The classifier sees the S0 and S1 points; the thresholds ``f_lb``, ``f_ub`` minimise the
        misclassified training points of all three classes, with each point's ``f`` taken
        out of fold when ``folds`` is given (from a classifier not trained on it). In-sample, the
        S0 and S1 points all sit outside the margin (``|f| >= 1`` for a hard margin), so the
        thresholds would open the S2 band to the whole margin; out of fold they see where
        unseen points fall."""
        X = np.asarray(X, dtype=float)
        classes = np.asarray(classes, dtype=int)
        _check_classes(classes)
        two = classes != CLASS_BETWEEN
        clf = RBFClassifier(C=C, sigma=sigma).fit(X[two], classes[two])
        f = out_of_fold_decision(X, classes, C, sigma, folds, seed) if folds else clf.decision_function(X)
        f_lb, f_ub, _ = fit_thresholds(f, classes)
        return cls(list(features), clf, HeaterLaw(f_lb, f_ub, float(u_range[0]), float(u_range[1])))

    def decision(self, X) -> np.ndarray:
        return self.classifier.decision_function(np.atleast_2d(np.asarray(X, dtype=float)))

    def heater(self, X) -> np.ndarray:
        """Heater command per condition, shape (n,)."""
        return self.law.command(self.decision(X))

    def classes(self, X) -> np.ndarray:
        """Class of the command per condition (S0/S1/S2 as 0/1/2), shape (n,)."""
        return self.law.classes(self.decision(X))

    def stored_values(self) -> dict[str, int]:
        """Table III's count: the classifier's scalars plus ``f_lb`` and ``f_ub``."""
        clf = self.classifier
        n_sv, n_f = clf.support_vectors_.shape
        parts = {"support_vectors": n_sv * n_f, "weights": n_sv, "sigma": 1, "bias": 1, "scaling": 2 * n_f, "thresholds": 2}
        return {**parts, "total": sum(parts.values())}

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, "features": list(self.features), "classifier": self.classifier.to_dict(),
                "law": {"f_lb": self.law.f_lb, "f_ub": self.law.f_ub, "u_min": self.law.u_min, "u_max": self.law.u_max}}

    @classmethod
    def from_dict(cls, d: dict) -> "SVMFeedforward":
        if d.get("schema") != SCHEMA:
            raise ArtifactError(f"feedforward: schema {d.get('schema')!r}, expected {SCHEMA!r}")
        try:
            law = HeaterLaw(float(d["law"]["f_lb"]), float(d["law"]["f_ub"]), float(d["law"]["u_min"]), float(d["law"]["u_max"]))
            features = [str(f) for f in d["features"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"feedforward: {exc!r}") from None
        clf = RBFClassifier.from_dict(d["classifier"])
        if len(features) != clf.n_features_in_:
            raise ArtifactError(f"feedforward: {len(features)} feature names for a classifier of {clf.n_features_in_} features")
        return cls(features, clf, law)


@dataclass(frozen=True)
class Feature:
    """One input of the feedforward map, from the disturbances ``d`` and the setpoint.

    ``kind``: ``"disturbance"`` (``d[i]``), ``"setpoint"``, ``"margin"`` (``setpoint - d[i]``),
    or ``"bilinear"`` (``c[0] + c[1] d[i] + c[2] d[j] + c[3] d[i] d[j]``: a heat-rejection law
    (13) in speed and load, or a flow proportional to speed).
    """

    name: str
    kind: str
    i: int = -1
    j: int = -1
    c: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def value(self, d, setpoint) -> float:
        if self.kind == "disturbance":
            return float(d[self.i])
        if self.kind == "setpoint":
            return float(setpoint)
        if self.kind == "margin":
            return float(setpoint) - float(d[self.i])
        if self.kind == "bilinear":
            a, b = float(d[self.i]), float(d[self.j])
            return self.c[0] + self.c[1] * a + self.c[2] * b + self.c[3] * a * b
        raise ConfigError(f"feature {self.name!r}: unknown kind {self.kind!r}")

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "i": self.i, "j": self.j, "c": list(self.c)}

    @classmethod
    def from_dict(cls, d: dict) -> "Feature":
        try:
            return cls(str(d["name"]), str(d["kind"]), int(d["i"]), int(d["j"]), tuple(float(v) for v in d["c"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"feedforward feature: {exc!r}") from None


@dataclass(frozen=True)
class FeatureMap:
    """The feedforward's inputs, in order: ``FeatureMap(features)(d, setpoint) -> (1, n)``."""

    features: tuple[Feature, ...]

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.features]

    def __call__(self, d, setpoint) -> np.ndarray:
        return np.array([[f.value(d, setpoint) for f in self.features]])

    def many(self, D, setpoints) -> np.ndarray:
        """Features of many conditions: ``D`` (n, n_d), ``setpoints`` (n,) -> (n, n_features)."""
        return np.array([[f.value(d, s) for f in self.features] for d, s in zip(D, setpoints)])

    @classmethod
    def of(cls, disturbance_names, names) -> "FeatureMap":
        """Plain features: each name a disturbance or ``"setpoint"``."""
        out = []
        for n in names:
            if n == "setpoint":
                out.append(Feature(n, "setpoint"))
            elif n in disturbance_names:
                out.append(Feature(n, "disturbance", list(disturbance_names).index(n)))
            else:
                raise ConfigError(f"feedforward feature {n!r} is neither 'setpoint' nor a disturbance ({list(disturbance_names)})")
        return cls(tuple(out))

    def to_dict(self) -> list:
        return [f.to_dict() for f in self.features]

    @classmethod
    def from_dict(cls, d) -> "FeatureMap":
        return cls(tuple(Feature.from_dict(f) for f in d))
