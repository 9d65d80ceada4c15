"""A fitted GRNN with its channels: saved as arrays and parameters (JSON + npz), never pickled.

:class:`GRNNModel` wraps a fitted :class:`~tmscal.identify.grnn.estimator.GRNNRegressor` with
the names and units of its inputs and outputs. :meth:`GRNNModel.save` writes a
``tmscal.grnn`` artifact (:mod:`tmscal.models.artifacts`): the standardisation, the centres,
the targets and σ as arrays, the settings as JSON; :func:`load_grnn` rebuilds the regressor
from them, so predictions after a round trip are bit-for-bit the same.
:meth:`GRNNModel.casadi_function` gives outputs as a CasADi function of their inputs, so a
plant can use the GRNN in its right-hand side.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from tmscal.identify.grnn.estimator import GRNNRegressor
from tmscal.models.artifacts import ArraySpec, ArtifactSpec, load_artifact, save_artifact

SPEC = ArtifactSpec(
    schema="tmscal.grnn",
    version=1,
    keys={"input_names": list, "output_names": list, "input_units": list, "output_units": list,
          "select": str, "per_output": bool, "sigma_bounds": list},
    optional={"meta": dict},
    arrays={
        "mean": ArraySpec(("n_in",)),
        "scale": ArraySpec(("n_in",)),
        "centres": ArraySpec(("n", "n_in")),
        "targets": ArraySpec(("n", "n_out")),
        "sigma": ArraySpec(("n_sigma", "n_in")),
    },
    dims={"n_in": "input_names", "n_out": "output_names"},
)


@dataclass
class GRNNModel:
    """A fitted GRNN and what its columns are.

    Attributes
    ----------
    input_names, output_names : list of str
    input_units, output_units : list of str
    estimator : GRNNRegressor
        Fitted (``sigma_`` set).
    meta : dict
        Free-form facts (the dataset, the split, the search).
    """

    input_names: list
    output_names: list
    input_units: list
    output_units: list
    estimator: GRNNRegressor
    meta: dict = field(default_factory=dict)

    def predict(self, E) -> np.ndarray:
        """Outputs at inputs ``E`` (m, n_in), shape (m, n_out)."""
        out = self.estimator.predict(np.asarray(E, dtype=float))
        return out.reshape(-1, 1) if out.ndim == 1 else out

    def save(self, path) -> Path:
        """Write the artifact ``path`` (``.json`` + ``.npz``); returns the JSON path."""
        est = self.estimator
        payload = {
            "input_names": list(self.input_names), "output_names": list(self.output_names),
            "input_units": list(self.input_units), "output_units": list(self.output_units),
            "select": est.select, "per_output": bool(est.per_output), "sigma_bounds": [float(v) for v in est.sigma_bounds],
            "meta": self.meta,
        }
        arrays = {"mean": est.mean_, "scale": est.scale_, "centres": est.centres_, "targets": est.targets_, "sigma": est.sigma_}
        return save_artifact(path, SPEC, payload, arrays)

    def casadi_function(self, names) -> ca.Function:
        """An MX Function ``E[n_in, m] -> q[m]``: output ``names[j]`` at input column ``j``.

        Written with matrix operations over the centres (MX), which evaluate several times
        faster than the same sum expanded into scalars (SX); a model that calls it should say
        ``meta["symbolic"] = "MX"`` (:func:`tmscal.models.casadi_tools.symbols`).
        """
        est = self.estimator
        n_in = len(self.input_names)
        E = ca.MX.sym("E", n_in, len(names))
        C = ca.DM(est.centres_)
        n = est.centres_.shape[0]
        out = []
        for j, name in enumerate(names):
            k = self.output_names.index(name)
            sigma = est.sigma_[k if est.sigma_.shape[0] > 1 else 0]
            z = (E[:, j] - ca.DM(est.mean_)) / ca.DM(est.scale_)
            D = C - ca.repmat(z.T, n, 1)
            A = ca.mtimes(D * D, ca.DM(0.5 / sigma**2))
            w = ca.exp(-(A - ca.mmin(A)))
            out.append(ca.dot(w, ca.DM(est.targets_[:, k])) / ca.sum1(w))
        return ca.Function("grnn", [E], [ca.vertcat(*out)], ["E"], ["q"])


def load_grnn(path) -> GRNNModel:
    """Read a ``tmscal.grnn`` artifact written by :meth:`GRNNModel.save`."""
    art = load_artifact(path, SPEC)
    pl, a = art.payload, art.arrays
    est = GRNNRegressor(select=pl["select"], per_output=pl["per_output"], sigma_bounds=tuple(pl["sigma_bounds"]))
    est.mean_, est.scale_ = a["mean"].astype(float), a["scale"].astype(float)
    est.centres_, est.targets_, est.sigma_ = a["centres"].astype(float), a["targets"].astype(float), a["sigma"].astype(float)
    est.n_features_in_ = est.centres_.shape[1]
    est._y_ndim = 2
    est.selection_, est.n_iter_, est.select_s_, est.n_loo_ = [], 0, 0.0, 0
    return GRNNModel(pl["input_names"], pl["output_names"], pl["input_units"], pl["output_units"], est, pl.get("meta", {}))
