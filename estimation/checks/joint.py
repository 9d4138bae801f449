"""The full joint problem: every pose's own unknowns and the shared geometry, solved at once.

The independent cross-check of the redundancy-matrix estimator (issue 3, item 6). Pose k has
its own unknowns x_k = (p_k, q_c,k, q_a'_k) (form ``ml``) or x_k = (p_k, q_c,k) (form
``paper``: q_a' = q_a exactly), and all poses share the free part of g:

    ml:     minimise  sum_k || W (q_a'_k - q_a,k ; f_s(p_k, g) - q_s,k) ||^2
    paper:  minimise  sum_k || W_s (f_s(p_k, g) - q_s,k) ||^2
    subject to  f_c(p_k, q_a'_k, q_c,k, g) = 0  for every k,

with W^T W = Sigma_as^-1 and W_s^T W_s = (Sigma_as^-1)_ss.

This is the maximum-likelihood problem of eq. 12 and 17 with the poses kept as unknowns.
The redundancy-matrix estimator eliminates x_k inside each factor (eq. 15-20), so at the
optimum both give the same g. Nothing here uses the transforms or H: only the model's f_c,
f_s and their Jacobians A_c, B_a, B_c, A_s, L_c, L_s (eq. 1-2), evaluated for all poses at
once. Arrays over poses have the pose axis first. (In the ``paper`` form the weight of the
sensor residual is (Sigma_as^-1)_ss, the one the redundancy estimator applies to Delta_q_s;
for uncorrelated actuator and sensor noise it is Sigma_s^-1, the weight of eq. 12.)

Two solvers share the problem's evaluation (JointProblem):

``solve_joint_gtsam``: a factor graph with one Vector variable per pose and one for g; per
pose a measurement factor (noise Sigma_as) and a loop-closure factor with the hard noise
model ``noiseModel.Constrained.All``. GTSAM eliminates constrained rows exactly (QR), so
its linear step is the exact constrained Gauss-Newton step. Its optimizers cannot be used
as they are (GTSAM 4.3.0, measured here):

- they judge progress by the nonlinear error, in which a Constrained model counts
  0.5 mu ||f_c||^2 (mu = 1000), a penalty the linear step knows nothing about: on a small
  example LevenbergMarquardtOptimizer stops after two iterations at an infeasible point
  (|f_c| = 0.07), and GaussNewtonOptimizer.optimize() stops after its first step whenever
  that error rises;
- inside their ``iterate()`` every CustomFactor callback receives a copy of all the values,
  O(K) per factor and O(K^2) per iteration: 0.08 / 0.99 / 5.2 s per iteration at
  K = 250 / 1000 / 2000 poses of tetra2dof, against 0.03 / 0.10 / 0.19 s for the same
  linearisation, elimination and error called on a Values owned by Python;
- GTSAM 4.3's AugmentedLagrangianOptimizer has no Python constructor for its
  ConstrainedOptProblem that takes constraints.

So the Gauss-Newton loop is ours, a few lines: linearise, eliminate
(``GaussianFactorGraph.optimize``), retract, stop when no unknown moves by more than xtol
relative. Its fixed point satisfies the KKT conditions exactly (f_c = 0 and the gradient in
the range of the constraint Jacobian); the neglected curvature of the constraints only
slows the rate, and little, as the residuals are small. The marginal covariance of g from
the joint graph (``gtsam.Marginals``) is a second, independent check of the information
matrix sum_k H_k^T M_as H_k of the redundancy estimator.

``solve_joint_scipy``: scipy.optimize.least_squares on all unknowns with a sparse Jacobian
(assembled vectorised, in CSR form of fixed structure). least_squares has no equality
constraints, and a huge penalty weight would lose the digits the cross-check needs, so the
constraints are held by the method of multipliers (augmented Lagrangian): each outer
iteration minimises ||W r||^2 + ||sqrt(mu) f_c + nu||^2 with a moderate mu (its rows
weighted ``penalty`` times the whitened measurement rows), then updates nu += sqrt(mu) f_c.
The multipliers converge linearly (two to five outer iterations here with penalty = 100; a
row weight 100 times the measurement rows costs about two digits of conditioning, nothing
like the 1e12 of a pure penalty), and at the limit f_c = 0 and the stationarity of the
Lagrangian hold exactly: the constrained optimum itself, not a penalised approximation.
The sparse trust-region solver works with LSMR, which stalls on the raw unknowns (mm and
rad mixed, g weakly identified: a condition number of about 4e10 on tetra2dof); a fixed
linear change of variables (_ChangeOfVariables), rebuilt at the start of each outer
iteration, makes the Jacobian's columns orthonormal there. It changes the path, not the
minimiser. What remains is a floor: the trust region compares costs, and the roundoff in
the readings' residuals (poses of 100-500 mm resolved in units of 20 nm - 5 um) hides
violations below about 1e-13 - 3e-10 mm; the g it leaves differs from the GTSAM joint
estimate by at most about 1e-6 of its std (1.3e-6 the largest over 16 simulated data sets of
both models and forms, 1e-7 typical).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np
from redcal.estimation.errors import CalibrationError, InputError
from redcal.estimation.factors import gaussian
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.transforms import FORMS, forward
from scipy import sparse
from scipy.optimize import least_squares

G = gtsam.symbol("g", 0)
POSE_CHAR = "x"


def pose_key(k: int) -> int:
    """GTSAM key of pose k's unknowns x_k."""
    return gtsam.symbol(POSE_CHAR, k)


@dataclass
class JointLinearisation:
    """The joint problem at (X, g_free), for all poses: measurement residual r (K, n_r) and
    its Jacobian R (K, n_r, n_x + n_free), loop closure c = f_c (K, n_fc) and its Jacobian
    C (K, n_fc, n_x + n_free). Jacobian columns: pose k's own x_k, then the free g."""

    r: np.ndarray
    R: np.ndarray
    c: np.ndarray
    C: np.ndarray


@dataclass
class JointResult:
    """Estimate of the joint problem: full g, every pose's unknowns x (K, n_x), the
    weighted sum of squares chi2, the largest |f_c|, iterations (Gauss-Newton steps or
    least-squares function evaluations; ``outer``: multiplier updates) and wall time [s]."""

    g: np.ndarray
    x: np.ndarray
    chi2: float
    violation: float
    iterations: int
    converged: bool
    time: float
    method: str
    outer: int = 0
    covariance: np.ndarray | None = None  # (n_free, n_free), marginal of g (GTSAM only)


class JointProblem:
    """The joint problem's data and its vectorised evaluation (shared by both solvers).

    ``free_names`` are the parameters estimated; the others stay at their ``g0`` values
    (default: nominal), which is also where the free ones start.
    """

    def __init__(
        self,
        model: Mechanism,
        q: np.ndarray,
        Sigma_as: np.ndarray,
        free_names: Sequence[str],
        g0: np.ndarray | None = None,
        form: str = "ml",
    ):
        if form not in FORMS:
            raise InputError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
        q = np.asarray(q, float)
        if q.ndim != 2 or q.shape[1] != model.n_q or len(q) == 0:
            raise InputError(f"readings must have shape (K, {model.n_q}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise InputError("readings contain NaN or inf")
        Sigma_as = np.asarray(Sigma_as, float)
        if Sigma_as.shape != (model.n_q, model.n_q):
            raise InputError(f"Sigma_as must be {model.n_q} x {model.n_q}, got {Sigma_as.shape}")
        whitener(Sigma_as, "Sigma_as")
        self.model, self.form, self.Sigma_as = model, form, Sigma_as
        self.q_a, self.q_s = q[:, : model.n_a], q[:, model.n_a :]
        self.free = model.index(list(free_names))
        if len(self.free) == 0:
            raise InputError("no free parameters to estimate")
        self.g_base = (model.nominal if g0 is None else np.asarray(g0, float)).copy()
        if self.g_base.shape != (len(model.parameters),):
            raise InputError(
                f"g0 must have {len(model.parameters)} entries, got {self.g_base.shape}"
            )
        if form == "ml":
            self.Sigma_r = Sigma_as
        else:
            self.Sigma_r = np.linalg.inv(np.linalg.inv(Sigma_as)[model.n_a :, model.n_a :])
        self.W = whitener(self.Sigma_r, "measurement covariance")

    @property
    def K(self) -> int:
        return len(self.q_a)

    @property
    def n_x(self) -> int:
        """Unknowns per pose: n_p + n_c (+ n_a in the ml form)."""
        m = self.model
        return m.n_p + m.n_c + (m.n_a if self.form == "ml" else 0)

    @property
    def n_r(self) -> int:
        """Measurement residuals per pose."""
        return self.model.n_q if self.form == "ml" else self.model.n_s

    @property
    def n_free(self) -> int:
        return len(self.free)

    def g(self, g_free: np.ndarray) -> np.ndarray:
        g = self.g_base.copy()
        g[self.free] = g_free
        return g

    def start(self) -> tuple[np.ndarray, np.ndarray]:
        """Initial (X, g_free): the forward transform (eq. 11-13) of every pose at g0."""
        fwd = forward(self.model, self.q_a, self.q_s, self.g_base, self.Sigma_as, form=self.form)
        if not fwd.converged.all():
            bad = np.flatnonzero(~fwd.converged)
            raise CalibrationError(
                f"the forward transform does not converge at g0 for poses "
                f"{', '.join(str(k) for k in bad[:20])}"
            )
        return fwd.x.copy(), self.g_base[self.free].copy()

    def split(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, q_a', q_c) of the pose states X (K, n_x); layout (p, q_c, q_a') as forward."""
        n_p, n_c = self.model.n_p, self.model.n_c
        q_a = X[:, n_p + n_c :] if self.form == "ml" else self.q_a
        return X[:, :n_p], q_a, X[:, n_p : n_p + n_c]

    def linearise(self, X: np.ndarray, g_free: np.ndarray) -> JointLinearisation:
        """Residuals and Jacobians of every pose at (X, g_free), in one model evaluation."""
        m, K, n_x = self.model, len(X), self.n_x
        p, q_a, q_c = self.split(X)
        g = self.g(g_free)
        b = m.evaluate(p, q_a, q_c, g)
        bp = m.evaluate_param(p, q_a, q_c, g)
        L_c, L_s = bp["L_c"][:, :, self.free], bp["L_s"][:, :, self.free]
        R = np.zeros((K, self.n_r, n_x + self.n_free))
        s = slice(m.n_a, None) if self.form == "ml" else slice(None)  # sensor rows
        R[:, s, : m.n_p] = b["A_s"]
        R[:, s, n_x:] = L_s
        if self.form == "ml":
            r = np.hstack([q_a - self.q_a, b["f_s"] - self.q_s])
            R[:, : m.n_a, m.n_p + m.n_c : n_x] = np.eye(m.n_a)
            C = np.concatenate([b["A_c"], b["B_c"], b["B_a"], L_c], axis=2)
        else:
            r = b["f_s"] - self.q_s
            C = np.concatenate([b["A_c"], b["B_c"], L_c], axis=2)
        return JointLinearisation(r, R, b["f_c"], C)

    def result(
        self, X, g_free, iterations, converged, t0, method, outer=0, covariance=None
    ) -> JointResult:
        lin = self.linearise(X, g_free)
        e = lin.r @ self.W.T
        return JointResult(
            g=self.g(g_free), x=X, chi2=float(np.sum(e**2)), violation=float(np.abs(lin.c).max()),
            iterations=int(iterations), converged=bool(converged), time=time.perf_counter() - t0,
            method=method, outer=outer, covariance=covariance,
        )  # fmt: skip


def _small_step(X, X_new, g_free, g_new, xtol: float) -> bool:
    return bool(
        np.all(np.abs(X_new - X) <= xtol * (1.0 + np.abs(X_new)))
        and np.all(np.abs(g_new - g_free) <= xtol * (1.0 + np.abs(g_new)))
    )


# GTSAM ------------------------------------------------------------------------------
class _GraphEvaluator:
    """One vectorised linearisation of all poses per set of values GTSAM asks about.

    A factor's callback reads its own x_k and g; if they equal the cached ones, its rows of
    the cached linearisation are exactly its own, otherwise every pose is re-evaluated at
    the new values (read in one call). So each factor's answer depends only on its values.
    """

    def __init__(self, problem: JointProblem):
        self.problem = problem
        self.X: np.ndarray | None = None
        self.g_free: np.ndarray | None = None
        self.lin: JointLinearisation | None = None
        self.evaluations = 0

    def at(self, values: gtsam.Values, k: int) -> JointLinearisation:
        x, g_free = values.atVector(pose_key(k)), values.atVector(G)
        fresh = self.lin is not None and np.array_equal(g_free, self.g_free)
        if not (fresh and np.array_equal(x, self.X[k])):
            X = gtsam.utilities.extractVectors(values, POSE_CHAR)
            if X.shape != (self.problem.K, self.problem.n_x):
                raise RuntimeError(
                    f"expected {self.problem.K} pose variables, GTSAM gave {X.shape}"
                )
            self.X, self.g_free = X, g_free
            self.lin = self.problem.linearise(X, g_free)
            self.evaluations += 1
        return self.lin


def _factor_error(ev: _GraphEvaluator, k: int, part: str, this, values, H):
    lin = ev.at(values, k)
    e, J = (lin.r, lin.R) if part == "measurement" else (lin.c, lin.C)
    if H is not None:
        n_x = ev.problem.n_x
        H[0] = J[k][:, :n_x]
        H[1] = J[k][:, n_x:]
    return e[k]


def joint_graph(problem: JointProblem) -> tuple[gtsam.NonlinearFactorGraph, _GraphEvaluator]:
    """Per pose k: a measurement factor on (x_k, g) with noise Sigma_as (Sigma_s in the paper
    form) and a loop-closure factor f_c(x_k, g) = 0 with a Constrained (hard) noise model."""
    ev = _GraphEvaluator(problem)
    graph = gtsam.NonlinearFactorGraph()
    measurement = gaussian(problem.Sigma_r)
    closure = gtsam.noiseModel.Constrained.All(problem.model.n_fc)
    for k in range(problem.K):
        keys = [pose_key(k), G]
        graph.add(
            gtsam.CustomFactor(measurement, keys, partial(_factor_error, ev, k, "measurement"))
        )
        graph.add(gtsam.CustomFactor(closure, keys, partial(_factor_error, ev, k, "closure")))
    return graph, ev


def solve_joint_gtsam(
    model: Mechanism,
    q: np.ndarray,
    Sigma_as: np.ndarray,
    free_names: Sequence[str],
    g0: np.ndarray | None = None,
    form: str = "ml",
    max_iter: int = 50,
    xtol: float = 1e-12,
    covariance: bool = True,
) -> JointResult:
    """The joint problem on a GTSAM graph with per-pose variables, by constrained Gauss-Newton
    (GTSAM's linearisation and elimination; stops when every unknown's step is below xtol
    relative). With ``covariance`` the result carries g's marginal covariance from the
    joint graph at the estimate."""
    t0 = time.perf_counter()
    problem = JointProblem(model, q, Sigma_as, free_names, g0, form)
    X, g_free = problem.start()
    graph, _ = joint_graph(problem)
    values = gtsam.Values()
    for k in range(problem.K):
        values.insert(pose_key(k), X[k])
    values.insert(G, g_free)
    converged, iterations = False, 0
    while not converged and iterations < max_iter:
        # linearise, eliminate (constrained rows by QR), retract: one Gauss-Newton step
        try:
            values = values.retract(graph.linearize(values).optimize())
        except RuntimeError as exc:  # IndeterminantLinearSystemException
            raise CalibrationError(
                "the joint problem's linear system is singular: the free parameters are not "
                f"identifiable from these poses ({str(exc).splitlines()[0]})"
            ) from None
        X_new, g_new = gtsam.utilities.extractVectors(values, POSE_CHAR), values.atVector(G)
        converged = _small_step(X, X_new, g_free, g_new, xtol)
        X, g_free, iterations = X_new, g_new, iterations + 1
    cov = gtsam.Marginals(graph, values).marginalCovariance(G) if covariance else None
    method = "joint GTSAM (constrained Gauss-Newton)"
    return problem.result(X, g_free, iterations, converged, t0, method, covariance=cov)


# scipy ------------------------------------------------------------------------------
def _csr_structure(K: int, n_x: int, n_free: int, rows_per_pose: int) -> np.ndarray:
    """Column indices, row by row, of rows that each touch pose k's x_k and the free g."""
    own = np.arange(K)[:, None] * n_x + np.arange(n_x)[None, :]
    shared = np.broadcast_to(K * n_x + np.arange(n_free), (K, n_free))
    cols = np.concatenate([own, shared], axis=1)
    return np.repeat(cols[:, None, :], rows_per_pose, axis=1).reshape(-1)


@dataclass
class _ChangeOfVariables:
    """z = z0 + T y, fixed: x_k = x0_k + T_x,k y_k + U_k y_g and g = g0 + T_g y_g.

    Built from the augmented Jacobian A = [W R; sqrt(mu) C] at z0 so that A T has
    orthonormal columns there: T_x,k = R_k^-1 from the QR of pose k's own columns, U_k
    removes the part of the g columns those explain, and T_g whitens what is left (the
    Schur complement of the poses). A right preconditioner only: the minimiser is the same,
    but LSMR, which the sparse trust-region solver uses, converges in a few iterations
    instead of stalling on the ill-conditioned raw unknowns (mm, rad, weakly identified g).
    """

    T_x: np.ndarray  # (K, n_x, n_x)
    U: np.ndarray  # (K, n_x, n_free)
    T_g: np.ndarray  # (n_free, n_free)

    @classmethod
    def orthonormalising(cls, A: np.ndarray, n_x: int) -> _ChangeOfVariables:
        A_x, A_g = A[:, :, :n_x], A[:, :, n_x:]
        Q, R = np.linalg.qr(A_x)
        if not np.all(np.abs(np.diagonal(R, axis1=1, axis2=2)) > 1e-12 * np.abs(R).max()):
            raise CalibrationError(
                "a pose's unknowns are not determined by its readings and loop closure"
            )
        T_x = np.linalg.inv(R)
        QA = np.swapaxes(Q, 1, 2) @ A_g
        A_perp = A_g - Q @ QA
        S = np.einsum("kri,krj->ij", A_perp, A_perp)
        try:
            T_g = np.linalg.inv(np.linalg.cholesky(S).T)
        except np.linalg.LinAlgError:
            raise CalibrationError(
                "the free parameters are not identifiable from these poses"
            ) from None
        return cls(T_x, -T_x @ QA @ T_g, T_g)

    def z(self, z0: np.ndarray, y: np.ndarray, K: int, n_x: int) -> np.ndarray:
        y_x, y_g = y[: K * n_x].reshape(K, n_x), y[K * n_x :]
        dx = (self.T_x @ y_x[..., None])[..., 0] + self.U @ y_g
        return z0 + np.concatenate([dx.reshape(-1), self.T_g @ y_g])

    def jacobian(self, A: np.ndarray, n_x: int) -> np.ndarray:
        """dA/dy rows per pose (K, rows, n_x + n_free) from dA/dz rows of the same poses."""
        A_x, A_g = A[:, :, :n_x], A[:, :, n_x:]
        return np.concatenate([A_x @ self.T_x, A_x @ self.U + A_g @ self.T_g], axis=2)


class _MultiplierMethod:
    """The augmented-Lagrangian least-squares problem of one outer iteration, in the
    variables y of a change of variables centred at the current point z0.

    Residual: (W r ; sqrt_mu * f_c + nu), pose after pose as in the CSR structure (all
    measurement rows, then all loop-closure rows). sqrt_mu is fixed per constraint row at
    the start (``penalty`` times the largest whitened measurement row of the same pose over
    the row's own norm, norms over x_k's columns), so that every constraint costs about
    penalty^2 times what the readings can pay for violating it, whatever its unit.
    """

    def __init__(self, problem: JointProblem, z: np.ndarray, penalty: float):
        self.problem = problem
        K, n_x, n_f, n_r = problem.K, problem.n_x, problem.n_free, problem.n_r
        n_fc = problem.model.n_fc
        self.n_rows, self.n_z = K * (n_r + n_fc), K * n_x + n_f
        self.indices = np.concatenate(
            [_csr_structure(K, n_x, n_f, n_r), _csr_structure(K, n_x, n_f, n_fc)]
        )
        self.indptr = np.arange(0, self.n_rows * (n_x + n_f) + 1, n_x + n_f)
        lin = self._linearise(z)
        meas = np.linalg.norm(left(problem.W, lin.R)[:, :, :n_x], axis=2).max(axis=1)
        rows = np.linalg.norm(lin.C[:, :, :n_x], axis=2)
        self.sqrt_mu = penalty * meas[:, None] / np.maximum(rows, 1e-300)
        self.nu = np.zeros((K, n_fc))
        self.recentre(z)

    def _linearise(self, z: np.ndarray) -> JointLinearisation:
        K, n_x = self.problem.K, self.problem.n_x
        return self.problem.linearise(z[: K * n_x].reshape(K, n_x), z[K * n_x :])

    def _augmented(self, lin: JointLinearisation) -> np.ndarray:
        return np.concatenate(
            [left(self.problem.W, lin.R), self.sqrt_mu[..., None] * lin.C], axis=1
        )

    def recentre(self, z: np.ndarray) -> None:
        """Centre the change of variables at z and rebuild it from the Jacobian there."""
        self.z0 = z
        self.cov = _ChangeOfVariables.orthonormalising(
            self._augmented(self._linearise(z)), self.problem.n_x
        )
        self._y: np.ndarray | None = None

    def z(self, y: np.ndarray) -> np.ndarray:
        return self.cov.z(self.z0, y, self.problem.K, self.problem.n_x)

    def at(self, y: np.ndarray) -> JointLinearisation:
        """The linearisation at y (cached: least_squares asks residual and Jacobian there)."""
        if self._y is None or not np.array_equal(self._y, y):
            self._y, self._lin = y.copy(), self._linearise(self.z(y))
        return self._lin

    def residual(self, y: np.ndarray) -> np.ndarray:
        lin = self.at(y)
        e = (lin.r @ self.problem.W.T).reshape(-1)
        return np.concatenate([e, (self.sqrt_mu * lin.c + self.nu).reshape(-1)])

    def jacobian(self, y: np.ndarray) -> sparse.csr_matrix:
        A = self.cov.jacobian(self._augmented(self.at(y)), self.problem.n_x)
        n_r = self.problem.n_r  # A's rows: pose k's measurement rows, then its closure rows
        data = np.concatenate([A[:, :n_r].reshape(-1), A[:, n_r:].reshape(-1)])
        return sparse.csr_matrix((data, self.indices, self.indptr), shape=(self.n_rows, self.n_z))


def solve_joint_scipy(
    model: Mechanism,
    q: np.ndarray,
    Sigma_as: np.ndarray,
    free_names: Sequence[str],
    g0: np.ndarray | None = None,
    form: str = "ml",
    penalty: float = 100.0,
    ctol: float = 1e-10,
    max_outer: int = 20,
    max_nfev: int = 100,
    lsmr_tol: float = 1e-14,
) -> JointResult:
    """The joint problem by scipy least_squares (trust region, sparse Jacobian, LSMR) inside
    the method of multipliers: stops when max |f_c| < ctol (mm, rad), when three outer
    iterations in a row fail to halve the violation (the floor below which the trust
    region's cost comparisons resolve nothing; measured 1e-13 - 6e-12 mm on tetra2dof and
    up to 3e-10 mm on planar2r), or after ``max_outer`` multiplier updates; converged means
    max |f_c| < ctol."""
    t0 = time.perf_counter()
    problem = JointProblem(model, q, Sigma_as, free_names, g0, form)
    X0, g0_free = problem.start()
    z = np.concatenate([X0.reshape(-1), g0_free])
    al = _MultiplierMethod(problem, z, penalty)
    nfev, converged, outer, best, stalled = 0, False, 0, np.inf, 0
    for outer in range(1, max_outer + 1):
        if outer > 1:
            al.recentre(z)  # so the trust region's relative step test resolves small steps
        sol = least_squares(
            al.residual, np.zeros(al.n_z), jac=al.jacobian, method="trf", tr_solver="lsmr",
            x_scale=1.0, ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=max_nfev,
            tr_options=dict(atol=lsmr_tol, btol=lsmr_tol, regularize=False),
        )  # fmt: skip
        c, z, nfev = al.at(sol.x).c, al.z(sol.x), nfev + sol.nfev
        al.nu = al.nu + al.sqrt_mu * c
        violation = np.abs(c).max()
        converged = violation < ctol
        stalled = stalled + 1 if violation > 0.5 * best else 0
        best = min(best, violation)
        if converged or stalled == 3:
            break
    K, n_x = problem.K, problem.n_x
    X, g_free = z[: K * n_x].reshape(K, n_x), z[K * n_x :]
    return problem.result(
        X, g_free, nfev, converged, t0, "joint scipy (augmented Lagrangian)", outer
    )
