"""Prediction of sensor readings from actuator readings alone: the forward kinematics at
the measured actuators (loop closure alone, eq. 1), mapped through the metrology,

    s_hat_k = f_s(p(q_a,k; g), g),   f_c(p, q_a,k, q_c, g) = 0,

with the implicit-function derivatives S_k = ds_hat/dq_a and D_k = ds_hat/dg (see
``validate``'s docstring). Held-out validation, cross-validation and a result's training
errors predict with it; it sits apart from ``validate`` so that results need not import
the validation that imports them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from redcal.estimation.errors import InputError
from redcal.estimation.linalg import lstsq
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.transforms import kinematics


@dataclass
class Prediction:
    """Predicted sensor readings s (K, n_s) at actuator settings, with the pose, a mask of
    the poses whose kinematics converged and, when asked, S = ds/dq_a (K, n_s, n_a) and
    D = ds/dg (K, n_s, n_g, every parameter of the model)."""

    s: np.ndarray
    p: np.ndarray
    q_c: np.ndarray
    converged: np.ndarray
    S: np.ndarray | None = None
    D: np.ndarray | None = None


def predict(model: Mechanism, q_a: np.ndarray, g: np.ndarray, jacobians: bool = True) -> Prediction:
    """Sensor readings predicted from actuator settings q_a (K, n_a) at geometry g, by the
    forward kinematics; with their implicit-function derivatives (module docstring)."""
    if model.dof != model.n_a:
        raise InputError(
            f"model {model.name}: the actuators ({model.n_a}) do not fix the pose "
            f"({model.dof} degrees of freedom), so sensor readings cannot be predicted from them"
        )
    q_a = np.asarray(q_a, float).reshape(-1, model.n_a)
    g = np.asarray(g, float)
    fk = kinematics(model, q_a, g)
    b = model.evaluate(fk.p, q_a, fk.q_c, g)
    scale = 1.0 + np.abs(fk.x).max(axis=1, initial=0.0)
    closed = np.all(np.abs(b["f_c"]) <= 1e-8 * scale[:, None], axis=1)
    ok = fk.converged & closed & np.all(np.isfinite(b["f_s"]), axis=1)
    out = Prediction(b["f_s"], fk.p, fk.q_c, ok)
    if not jacobians:
        return out
    bp = model.evaluate_param(fk.p, q_a, fk.q_c, g)
    X = np.concatenate([b["A_c"], b["B_c"]], axis=2)
    d, regular = lstsq(X, -np.concatenate([b["B_a"], bp["L_c"]], axis=2))
    dp = d[:, : model.n_p]
    out.S = b["A_s"] @ dp[:, :, : model.n_a]
    out.D = b["A_s"] @ dp[:, :, model.n_a :] + bp["L_s"]
    out.converged = ok & regular
    return out
