"""Reference calibration: plain Gauss-Newton on g by eq. 19.

Kept deliberately simple: it is the yardstick the GTSAM estimator is checked against.
The normal equations (sum H^T M_as H) dg = -sum H^T M_as Delta_q are solved as the
whitened stacked least-squares problem, by QR.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from redcal.estimation.errors import CalibrationError
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.redundancy import Redundancy, redundancy


@dataclass
class ReferenceFit:
    g: np.ndarray  # full parameter vector
    free: np.ndarray  # indices of the free parameters in g
    covariance: np.ndarray  # (n_free, n_free): (sum H^T M_as H)^-1
    chi2: float
    dof: int
    iterations: int
    converged: bool
    last: Redundancy


def whitened_system(
    red: Redundancy, W: np.ndarray, free: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Stacked whitened Jacobian (K n_q, n_free) and residual (K n_q,) of eq. 17-19."""
    J = left(W, red.H[:, :, free]).reshape(-1, len(free))
    e = (red.delta_q @ W.T).reshape(-1)
    return J, e


def free_indices(model: Mechanism, free: Sequence[str] | None) -> np.ndarray:
    return model.index(model.default_names if free is None else list(free))


def gauss_newton(
    model: Mechanism,
    q: np.ndarray,
    Sigma_as: np.ndarray,
    g0: np.ndarray | None = None,
    free: Sequence[str] | None = None,
    form: str = "ml",
    max_iter: int = 30,
    tol: float = 1e-8,
) -> ReferenceFit:
    """Gauss-Newton on the free parameters (eq. 19); the others stay at their g0 values.

    Stops when the step is below ``tol`` predicted standard deviations in every free
    parameter. Raises CalibrationError if a pose's transforms fail to converge.
    """
    idx = free_indices(model, free)
    g = (model.nominal if g0 is None else np.asarray(g0, float)).copy()
    W = whitener(Sigma_as, "Sigma_as")
    red, converged, it = None, False, 0
    while it < max_iter:
        it += 1
        red = redundancy(model, q, g, Sigma_as, form, warm=red)
        if not red.converged.all():
            raise CalibrationError(f"transforms did not converge at poses {red.failed.tolist()}")
        J, e = whitened_system(red, W, idx)
        step = np.linalg.lstsq(J, -e, rcond=None)[0]
        g[idx] += step
        R = np.linalg.qr(J, mode="r")
        if np.max(np.abs(R @ step)) < tol:  # step in units of predicted std
            converged = True
            break
    red = redundancy(model, q, g, Sigma_as, form, warm=red)
    J, e = whitened_system(red, W, idx)
    Rinv = np.linalg.inv(np.linalg.qr(J, mode="r"))
    dof = red.delta_q.shape[0] * model.redundancy - len(idx)
    return ReferenceFit(g, idx, Rinv @ Rinv.T, float(e @ e), dof, it, converged, red)
