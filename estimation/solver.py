"""redcal's own nonlinear loop for batch calibration: Levenberg-Marquardt or Gauss-Newton on
one quadratic model of all poses, GTSAM solving the linear steps.

g (its free part x) is the only variable, so one linearisation of every pose is one
``HessianFactor``: Lambda = J^T J, eta = -J^T e, f = e^T e of the stacked whitened Jacobian J
(W H_k, eq. 20) and discrepancies e (W Delta_q_k, eq. 16), the IRLS and known per-pose
weights applied per pose. With the prior as a linear factor this is the Gauss-Newton model of
eq. 17-19. The loop follows GTSAM's LevenbergMarquardtOptimizer and GaussNewtonOptimizer step
for step (damping lambda I as a prior on the step, lambda times or divided by 10, fidelity
above 1e-3, the same relative and absolute error stopping rules), so that it takes the same
iterations as GTSAM did on the block factors, without a Python callback per block.

One rule is added, for the last step. The cost carries noise of ~5e-11 of itself: W Delta_q
cancels ~100 mm to leave ~1e-4 mm, and the forward transforms stop at a relative step of
1e-9 (or an estimated error of 1e-12), from warm starts that depend on the path, so the
same x evaluated twice differs in its last ~5 digits of the cost (tetra2dof, 120 poses:
5e-11 and 4e-11 relative on the compiled and numpy kernels). With GTSAM's relative
tolerance of 1e-10, the last step, whose decrease the quadratic model predicts at ~1e-11 of
the cost, was then accepted or refused on that noise: on the same fit the compiled kernel
measured a decrease (6 iterations) and numpy an increase (5). So a step whose predicted
decrease is below ``rel_tol`` of the cost is not judged by comparing costs: the loop has
converged (the test on the predicted reduction of MINPACK's ftol), the step is not taken
and not evaluated. It is below sqrt(2 rel_tol cost) std in every parameter (|W H dx|^2 is
twice the predicted decrease, and |dx_i| / std_i <= |W H dx|), what the tolerance accepts
anyway, and leaving it out saves the pass over the poses its evaluation cost (the hexapod,
1e4 poses: 3 passes, not 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from redcal.estimation.factors import PoseEvaluator
from redcal.estimation.linalg import whitener

KEY = gtsam.symbol("g", 0)

# GTSAM's LevenbergMarquardtParams defaults (lambdaInitial is the calibrator's 1e-6)
LAMBDA_FACTOR = 10.0
LAMBDA_UPPER = 1e5
MIN_MODEL_FIDELITY = 1e-3
REL_TOL = 1e-10  # the calibrator's relative error tolerance: chi^2 to 1e-10, steps ~1e-5 std


@dataclass
class Batch:
    """The poses ``rows`` of ``ev`` (per-pose IRLS factor ``sqrt_w`` on their whitened rows,
    None for least squares) and the prior ``(pos, mean, cov)`` on x[pos] (None: none)."""

    ev: PoseEvaluator
    rows: np.ndarray
    sqrt_w: np.ndarray | None = None
    prior: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __post_init__(self):
        if self.prior is not None:
            pos, mean, cov = self.prior
            self._pos, self._mean = np.asarray(pos, int), np.asarray(mean, float)
            self._W = whitener(cov, "prior covariance")

    def error(self, x: np.ndarray) -> float:
        """The cost 0.5 (sum_k w_k |W Delta_q_k|^2 + prior's Mahalanobis square) at x: what
        GTSAM's graph.error of the block factors and the prior factor is.

        The trial point is evaluated with H, not by a Delta_q-only pass: LM accepts nearly
        every trial and linearises there next, and a Delta_q-only pass followed by the full
        one costs 1.5 full passes (tetra2dof, 1e4 poses warm: full 0.42 s, Delta_q only
        0.20 s, full after it 0.43 s)."""
        e, _ = self.ev.whitened(x, self.rows, self.sqrt_w, jacobians=False)
        cost = e @ e
        if self.prior is not None:
            d = self._W @ (x[self._pos] - self._mean)
            cost += d @ d
        return 0.5 * float(cost)

    def linearize(self, x: np.ndarray) -> gtsam.GaussianFactorGraph:
        """The quadratic model at x in delta: one HessianFactor of all poses (Lambda one
        syrk) and the whitened prior as a JacobianFactor."""
        graph = gtsam.GaussianFactorGraph()
        graph.add(gtsam.HessianFactor(KEY, *self.ev.normal_equations(x, self.rows, self.sqrt_w)))
        if self.prior is not None:
            S = np.zeros((len(self._pos), len(x)))
            S[np.arange(len(self._pos)), self._pos] = 1.0
            b = self._W @ (self._mean - x[self._pos])
            unit = gtsam.noiseModel.Unit.Create(len(b))
            graph.add(gtsam.JacobianFactor(KEY, self._W @ S, b, unit))
        return graph


def solve(graph: gtsam.GaussianFactorGraph) -> np.ndarray:
    """The step minimising the quadratic model ``graph``: GTSAM's elimination, or the same
    system by a dense solve where GTSAM calls it indeterminate though it is positive definite
    (GTSAM's RuntimeError where it is not, to working precision).

    GTSAM's Cholesky refuses a variable whose last two diagonal entries of R are 2^12 or more
    apart (its test for an underconstrained variable), and g is one variable: a well-posed fit
    whose parameters are identified to very different degrees meets that test. tetra2dof's
    default set free (none fixed) under its tolerances prior, 300 poses: smallest eigenvalue
    ~1e2, condition ~1e10, refused at every damping."""
    try:
        return graph.optimize().at(KEY)
    except RuntimeError:  # IndeterminantLinearSystemException
        A, b = graph.hessian()
        ev = np.linalg.eigvalsh(A)
        if not np.all(np.isfinite(ev)) or ev[0] <= len(b) * np.finfo(float).eps * ev[-1]:
            raise
        return np.linalg.solve(A, b)


def _values(delta: np.ndarray) -> gtsam.VectorValues:
    v = gtsam.VectorValues()
    v.insert(KEY, delta)
    return v


def _damped(linear: gtsam.GaussianFactorGraph, n: int, lam: float) -> gtsam.GaussianFactorGraph:
    """GTSAM's LM damping: a prior N(0, I / lambda) on delta."""
    damped = gtsam.GaussianFactorGraph()
    for i in range(linear.size()):
        damped.add(linear.at(i))
    noise = gtsam.noiseModel.Isotropic.Sigma(n, 1.0 / np.sqrt(lam))
    damped.add(gtsam.JacobianFactor(KEY, np.eye(n), np.zeros(n), noise))
    return damped


def _predicted_decrease(
    linear: gtsam.GaussianFactorGraph, delta: np.ndarray
) -> tuple[float, float]:
    """(cost of the quadratic model at delta = 0, its decrease at delta): GTSAM's
    linearizedCostChange, from eq. 17-19."""
    old = linear.error(_values(np.zeros(len(delta))))
    return old, old - linear.error(_values(delta))


def converged(rel_tol: float, abs_tol: float, current: float, new: float) -> bool:
    """GTSAM's checkConvergence (error threshold 0)."""
    if new <= 0.0:
        return True
    decrease = current - new
    return bool((rel_tol and decrease / current <= rel_tol) or decrease <= abs_tol)


def levenberg_marquardt(
    batch: Batch,
    x0: np.ndarray,
    max_iter: int,
    lambda_initial: float = 1e-6,
    rel_tol: float = REL_TOL,
    abs_tol: float = 0.0,
) -> tuple[np.ndarray, int]:
    """GTSAM's Levenberg-Marquardt (fixed lambda factor, no diagonal damping) on ``batch``
    from x0: (estimate, accepted iterations). An indeterminate damped system raises lambda,
    as in GTSAM; lambda reaching 1e5 ends the search. Unlike GTSAM, which then returns the
    start as if converged, a search in which no damped system could be solved at all raises
    RuntimeError (the calibrator's clear error). A step predicted to decrease the cost by
    less than ``rel_tol`` of it ends the loop as the module says."""
    x = np.asarray(x0, float).copy()
    error, lam, it = batch.error(x), lambda_initial, 0
    if error <= 0.0 or max_iter <= 0:
        return x, it
    while True:
        current = error
        linear = batch.linearize(x)
        solved = False
        while True:  # GTSAM's tryLambda until a step is taken or the search stops
            success = stop = False
            try:
                delta = solve(_damped(linear, len(x), lam))
            except RuntimeError:  # not positive definite: more damping
                delta = None
            if delta is not None:
                solved = True
                old, lin_change = _predicted_decrease(linear, delta)
                if 0.0 <= lin_change < rel_tol * error:  # below the cost's noise
                    return x, it
                if lin_change >= 0.0:
                    x_new = x + delta
                    new_error = batch.error(x_new)
                    change = error - new_error
                    if lin_change > np.finfo(float).eps * old:
                        success = change / lin_change > MIN_MODEL_FIDELITY
                    stop = abs(change) < rel_tol * error
            if success:
                x, error, lam, it = x_new, new_error, lam / LAMBDA_FACTOR, it + 1
                break
            if stop:
                break
            lam *= LAMBDA_FACTOR
            if lam >= LAMBDA_UPPER:
                if not solved:
                    raise RuntimeError(
                        f"indeterminate linear system at every damping up to lambda {lam:g}"
                    )
                break
        if (
            it >= max_iter
            or converged(rel_tol, abs_tol, current, error)
            or not np.isfinite(current)
        ):
            return x, it


def gauss_newton(
    batch: Batch, x0: np.ndarray, max_iter: int, rel_tol: float = REL_TOL, abs_tol: float = 0.0
) -> tuple[np.ndarray, int]:
    """GTSAM's Gauss-Newton on ``batch`` from x0: (estimate, iterations). An indeterminate
    system (``solve``) raises GTSAM's RuntimeError. A step predicted to decrease the cost by
    less than ``rel_tol`` of it ends the loop, as the module says."""
    x = np.asarray(x0, float).copy()
    error, it = batch.error(x), 0
    if error <= 0.0 or max_iter <= 0:
        return x, it
    while True:
        current = error
        linear = batch.linearize(x)
        delta = solve(linear)
        if _predicted_decrease(linear, delta)[1] < rel_tol * error:
            return x, it
        x = x + delta
        error, it = batch.error(x), it + 1
        if (
            it >= max_iter
            or converged(rel_tol, abs_tol, current, error)
            or not np.isfinite(current)
        ):
            return x, it


def optimize(batch: Batch, x0: np.ndarray, optimizer: str, max_iter: int) -> tuple[np.ndarray, int]:
    """``lm`` or ``gn`` on ``batch``: (estimate, iterations)."""
    if optimizer == "lm":
        return levenberg_marquardt(batch, x0, max_iter)
    return gauss_newton(batch, x0, max_iter)
