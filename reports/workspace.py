"""Quantities over the workspace for the reports: the tool-point path of a pose set and the
predicted standard deviation of the tool point (the apex of tetra2dof) after calibration.

Arrays over poses have the pose axis first: settings (K, n_a), tool points (K, n_t),
Jacobians (K, n_t, n_g).

At actuator settings q_a the tool point is t(p(q_a, g), g), with p the forward kinematics
(loop closure alone, eq. 11 without sensors). Its sensitivity to the geometry is

    D = dt/dg = T_p L^+ + T_g          (L^+ = dp/dg of the kinematics, eq. 14)

and, with C the covariance of the free parameters, the tool point's covariance is
D_f C D_f^T (D_f: the columns of the free parameters).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.transforms import kinematics


@dataclass
class ToolPoints:
    """Tool points t (K, n_t), dt/dg D (K, n_t, n_g) and kinematics convergence (K,)."""

    t: np.ndarray
    D: np.ndarray
    converged: np.ndarray


def tool_points(model: Mechanism, q_a: np.ndarray, g: np.ndarray) -> ToolPoints:
    """The tool point and its geometry Jacobian D = T_p L^+ + T_g at settings q_a.

    Poses where the kinematics do not converge get NaN."""
    q_a = np.asarray(q_a, float).reshape(-1, model.n_a)
    fk = kinematics(model, q_a, g, jacobians=True)
    t, T_p, T_g = model.evaluate_tool(fk.p, g)
    D = T_p @ fk.L_plus + T_g
    bad = ~fk.converged
    t, D = t.copy(), D.copy()
    t[bad] = np.nan
    D[bad] = np.nan
    return ToolPoints(t, D, fk.converged)


def tool_std(
    model: Mechanism, q_a: np.ndarray, g: np.ndarray, free: np.ndarray, cov: np.ndarray
) -> np.ndarray:
    """Predicted std of each tool-point coordinate (K, n_t): sqrt(diag(D_f C D_f^T)).

    ``free`` indexes the estimated parameters in g, ``cov`` is their covariance."""
    tp = tool_points(model, q_a, g)
    D = tp.D[:, :, np.asarray(free, int)]
    var = np.einsum("kij,jl,kil->ki", D, np.asarray(cov, float), D)
    return np.sqrt(np.maximum(var, 0.0))


@dataclass
class StdMap:
    """Predicted tool-point std norm over a grid of two actuator settings."""

    axes: tuple[np.ndarray, np.ndarray]  # settings of actuator 1 and 2, (n1,), (n2,)
    norm: np.ndarray  # (n2, n1): sqrt(trace(D_f C D_f^T)), NaN where unreachable

    @property
    def settings(self) -> np.ndarray:
        """The grid as settings (n1 n2, 2), actuator 1 varying fastest."""
        a, b = np.meshgrid(*self.axes)
        return np.column_stack([a.ravel(), b.ravel()])


def std_map(
    model: Mechanism,
    g: np.ndarray,
    free: np.ndarray,
    cov: np.ndarray,
    n: int = 41,
    ranges: np.ndarray | None = None,
) -> StdMap:
    """The norm of the predicted tool-point std on an n x n grid of the first two actuators
    (over ``ranges``, default the model's reference actuator ranges; others at mid-range)."""
    if model.n_a < 2:
        raise InputError(f"a workspace map needs two actuators; model {model.name} has {model.n_a}")
    ranges = model.actuator_ranges if ranges is None else np.asarray(ranges, float)
    axes = (np.linspace(*ranges[0], n), np.linspace(*ranges[1], n))
    a, b = np.meshgrid(*axes)
    q_a = np.tile(ranges.mean(axis=1), (a.size, 1))
    q_a[:, 0], q_a[:, 1] = a.ravel(), b.ravel()
    std = tool_std(model, q_a, g, free, cov)
    return StdMap(axes, np.sqrt(np.sum(std**2, axis=1)).reshape(a.shape))
