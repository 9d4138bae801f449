"""Gauss-Newton by eq. 19 on many simulated data sets at once: the Monte Carlo's fast
estimator (``montecarlo.monte_carlo(method="batched")``), the same estimator as the
calibrator's, checked against it in the tests.

Each trial's g_{i+1} = g_i - (sum_k H^T M_as H)^-1 sum_k H^T M_as Delta_q_k (eq. 17-19,
with H of eq. 20 from one vectorised redundancy evaluation of all trials' poses), solved as
the whitened stacked least-squares problem by QR, with a Gaussian prior as extra rows.
"""

from __future__ import annotations

import numpy as np
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.redundancy import redundancy


def batched_gauss_newton(
    model: Mechanism,
    data: np.ndarray,
    Sigma_as: np.ndarray,
    idx: np.ndarray,
    g0: np.ndarray,
    prior: tuple[np.ndarray, np.ndarray] | None,
    max_iter: int = 20,
    tol: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton (eq. 19) on every trial at once: all trials' poses in one vectorised
    redundancy evaluation with per-pose g, on the parameters ``idx`` of g (the others at g0).
    ``prior``: None or (information (n, n), means (T, n)), one mean per trial. Returns
    estimates (T, n) and a converged mask."""
    T, K, n_q = data.shape
    W = whitener(Sigma_as, "Sigma_as")
    X = np.repeat(np.asarray(g0, float)[None], T, axis=0)
    R_p = mean = None
    if prior is not None:
        info, mean = prior
        R_p = np.linalg.cholesky(info).T  # R_p^T R_p = prior information
    red = None
    done = np.zeros(T, bool)
    ok = np.ones(T, bool)
    for _ in range(max_iter):
        red = redundancy(model, data.reshape(-1, n_q), np.repeat(X, K, axis=0), Sigma_as, warm=red)
        ok &= red.converged.reshape(T, K).all(axis=1)
        J = left(W, red.H[:, :, idx]).reshape(T, K * n_q, len(idx))
        e = (red.delta_q @ W.T).reshape(T, K * n_q)
        if R_p is not None:
            J = np.concatenate([J, np.broadcast_to(R_p, (T, *R_p.shape))], axis=1)
            e = np.concatenate([e, (X[:, idx] - mean) @ R_p.T], axis=1)
        Q, R = np.linalg.qr(np.where(ok[:, None, None], J, np.eye(*J.shape[1:])))
        Qe = np.einsum("tij,ti->tj", Q, np.where(ok[:, None], e, 0.0))
        step = -np.linalg.solve(R, Qe[..., None])[..., 0]
        step[done | ~ok] = 0.0
        X[:, idx] += step
        done |= np.max(np.abs(Qe), axis=1) < tol  # gradient in units of predicted std
        if (done | ~ok).all():
            break
    return X[:, idx], ok & done
