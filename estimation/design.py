"""Pose-set design: which actuator settings to measure, on the redundancy matrices H_x.

Each candidate pose x contributes U_x = W H_x[:, free] D (n_q, m): its redundancy matrix
(eq. 20) at noise-free readings, whitened (W^T W = M_as, eq. 17) and column-scaled (D, the
tolerances by default). A design X of n poses (a multiset of candidates) has the Fisher
information, in scaled units,

    M(X) = P + sum_{x in X} U_x^T U_x                (P: prior information, or 0)

Criteria, all as losses (smaller is better):

    D     -log det M        invariant under column scaling up to a constant, so the
                            D-optimal design does not depend on the scaling
    A     trace M^-1        sum_i var_i / tol_i^2 with tolerance scaling
    E     -lambda_min(M)    the worst-determined direction, in tolerance units
    task  trace(M^-1 T)     T = mean_w T_w^T T_w over the workspace poses w, T_w = dt/dg
                            of the task point t (the mechanism's tool point, e.g. the apex,
                            or any user function of p) at fixed actuator settings: the mean
                            squared predicted error of t [mm^2]

Algorithms: ``greedy`` (one pose at a time; D by the determinant lemma
det(M + U^T U) = det M det(I + U M^-1 U^T), A/task by Woodbury, E by batched eigenvalues),
``exchange`` (the modified Fedorov exchange of Cook & Nachtsheim 1980, with restarts) and
``multiplicative`` (the continuous D-optimal design, Silvey, Titterington & Torsney 1978).

Efficiency certificate (reported for every design). Let A(w) = n sum_x w_x U_x^T U_x + P
be the information of n poses spread with weights w over the candidates; every exact
design of n poses is such an A(w). For any reference weights w and any other w*, by the
AM-GM inequality on the eigenvalues of A(w)^-1/2 A(w*) A(w)^-1/2,

    log det A(w*) - log det A(w) <= m log( tr(A(w)^-1 A(w*)) / m )
                                 <= m log( (d_max(w) + tr(A(w)^-1 P)) / m ),

with d(x, w) = n tr(A(w)^-1 U_x^T U_x) and d_max its maximum over the candidates, since
tr(A^-1 A(w*)) = sum_x w*_x d(x, w) + tr(A^-1 P). With P = 0 this is Atwood's (1969) bound
eff_D(w) >= m / d_max(w); the Kiefer-Wolfowitz (1960) equivalence theorem says that
d_max = m exactly at the D-optimum, so the bound is tight there. The multiplicative
algorithm drives d_max towards m and so yields an upper bound ``log_det_upper`` on the
log det of any n-pose design; a design's D-efficiency, (det A_X / det A_opt)^(1/m), is then
at least exp((log det A_X - log_det_upper) / m). Arrays over poses have the pose axis first.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import scipy.linalg
from redcal.estimation import ALGORITHMS, CRITERIA, DEFAULT_GRID
from redcal.estimation.errors import DesignError, InputError, UnidentifiableDesignError, fix_hint
from redcal.estimation.identifiability import (
    H_PRECISION,
    Identifiability,
    analyse_matrix,
    column_scale,
    prior_covers,
    redundancy_at_settings,
)
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.problem import Problem
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import grid as settings_grid
from redcal.estimation.transforms import Forward, kinematics, reading_covariance

SINGULAR = 1e-5  # relative smallest singular value of the column-equilibrated Jacobians
RIDGE = 1e-10  # relative ridge that keeps the information invertible while it is singular
# losses within this relative distance are ties: the first candidate (or start) wins, so the
# design does not hang on rounding (mirror-symmetric candidates, e.g. the five-bar's, have
# equal losses that the compiled and numpy kernels round apart)
TIE = 1e-9
# While the information is singular, the ridge's eigenvalues (RIDGE of the scale) carry a
# rounding of eps / RIDGE relative each: the D-loss is then resolved only to about m times that
# (2e-5 for 10 parameters), and losses closer than that are ties too.
SINGULAR_TIE = np.finfo(float).eps / RIDGE


MAX_GRID = 200_000  # candidates of a default grid: 17^6 settings of a hexapod would be 24 million


# candidates ---------------------------------------------------------------------------
@dataclass
class Candidates:
    """The usable candidate poses and their whitened, scaled redundancy matrices U_x."""

    model: Mechanism
    q_a: np.ndarray  # (N, n_a) actuator settings
    U: np.ndarray  # (N, n_q, m)
    p: np.ndarray  # (N, n_p) poses reached
    names: tuple[str, ...]
    scale: np.ndarray  # (m,) column scales
    scaling: str
    g: np.ndarray
    Sigma_as: np.ndarray
    rows: np.ndarray  # (N,) row of each candidate in the input (0-based)
    n_input: int
    dropped: dict[str, list[int]] = field(default_factory=dict)  # reason -> input rows
    _info: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.q_a)

    @property
    def m(self) -> int:
        return len(self.names)

    @property
    def information(self) -> np.ndarray:
        """(N, m, m) per-pose information U_x^T U_x."""
        if self._info is None:
            self._info = self.U.transpose(0, 2, 1) @ self.U
        return self._info

    def total(self, indices: Sequence[int]) -> np.ndarray:
        """Sum of the per-pose information of ``indices`` (repeats count)."""
        idx = np.asarray(indices, int)
        U = self.U[idx].reshape(-1, self.m)
        return U.T @ U


def singularity(
    model: Mechanism, p: np.ndarray, q_a: np.ndarray, q_c: np.ndarray, g: np.ndarray
) -> np.ndarray:
    """(K,) nearness to a singularity: the smaller of the relative smallest singular values
    of [A_c B_c] (forward kinematics: pose and passive joints from q_a) and [B_a B_c]
    (inverse transform, eq. 6-9), each with unit-norm columns so that units do not matter."""
    b = model.evaluate(p, q_a, q_c, g)
    out = np.full(len(p), np.inf)
    for keys in (("A_c", "B_c"), ("B_a", "B_c")):
        A = np.concatenate([b[k] for k in keys], axis=2)
        if A.shape[2] == 0:
            continue
        norm = np.linalg.norm(A, axis=1, keepdims=True)
        A = np.where(norm > 0, A / np.where(norm > 0, norm, 1.0), 0.0)
        s = np.linalg.svd(A, compute_uv=False)
        out = np.minimum(out, s[:, -1] / np.maximum(s[:, 0], 1e-300))
    return out


def _rows_text(rows: Sequence[int]) -> str:
    rows = list(rows)
    text = ", ".join(str(r + 1) for r in rows[:8])
    return text + (f" and {len(rows) - 8} more" if len(rows) > 8 else "")


def candidate_set(
    model: Mechanism,
    q_a: np.ndarray,
    names: Sequence[str] | None = None,
    g: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
    scaling: str = "tolerance",
    singular_tol: float = SINGULAR,
    form: str = "ml",
    source: str = "candidates",
) -> Candidates:
    """Usable candidates among the actuator settings q_a (N, n_a), with their U_x.

    Dropped, with the reason and row recorded: settings that are not finite or outside
    the travel limits, poses where the kinematics or the transforms fail to converge, and
    near-singular poses (``singularity`` below ``singular_tol``). Raises DesignError,
    naming ``source``, when the set is empty or nothing usable remains.
    """
    g = model.nominal if g is None else np.asarray(g, float)
    if Sigma_as is None:
        sc = model.scenario or {}
        Sigma_as = reading_covariance(model, sc["sigma_a"], sc["sigma_s"])
    names = tuple(model.default_names if names is None else names)
    idx = model.index(list(names))
    q_a = np.asarray(q_a, float)
    if q_a.size == 0:
        raise DesignError(f"{source}: the candidate set is empty")
    if q_a.ndim != 2 or q_a.shape[1] != model.n_a:
        raise DesignError(
            f"{source}: candidates must have {model.n_a} actuator columns "
            f"({', '.join(model.actuator_names)}), got shape {q_a.shape}"
        )
    N = len(q_a)
    lo, hi = model.actuator_limits.T
    finite = np.all(np.isfinite(q_a), axis=1)
    inside = finite & np.all((q_a >= lo) & (q_a <= hi), axis=1)
    dropped: dict[str, list[int]] = {}
    if (~inside).any():
        dropped["outside the travel limits"] = np.flatnonzero(~inside).tolist()
    rows = np.flatnonzero(inside)
    if len(rows):
        fk = kinematics(model, q_a[rows], g)
        sing = np.where(fk.converged, singularity(model, fk.p, q_a[rows], fk.q_c, g), 0.0)
        bad_fk = ~fk.converged | ~np.isfinite(sing)
        near = ~bad_fk & (sing < singular_tol)
        keep = ~bad_fk & ~near
        if near.any():
            dropped["near singular"] = rows[near].tolist()
        sel = Forward(
            *(getattr(fk, f)[keep] for f in ("p", "q_c", "q_a", "converged", "iterations", "x"))
        )
        H, ok = redundancy_at_settings(model, q_a[rows[keep]], g, Sigma_as, form, sel)
        keep[np.flatnonzero(keep)[~ok]] = False
        bad = bad_fk | (~near & ~keep)
        if bad.any():
            dropped["forward transform failed"] = rows[bad].tolist()
        H = H[ok]
        p = fk.p[keep]
        rows = rows[keep]
    if len(rows) == 0:
        why = "; ".join(f"{len(r)} {k} (rows {_rows_text(r)})" for k, r in dropped.items())
        raise DesignError(f"{source}: none of the {N} candidates is usable: {why}")
    scale = column_scale(model, idx, scaling)
    U = left(whitener(Sigma_as, "Sigma_as"), H[:, :, idx]) * scale
    return Candidates(
        model, q_a[rows], U, p, names, scale, scaling, g, np.asarray(Sigma_as), rows, N, dropped
    )


def task_weight(
    model: Mechanism,
    q_a: np.ndarray,
    names: Sequence[str],
    scale: np.ndarray,
    g: np.ndarray | None = None,
    function: Callable[[np.ndarray], np.ndarray] | None = None,
    step: float = 1e-6,
) -> np.ndarray:
    """T = mean_w T_w^T T_w (m, m, scaled units) over the workspace settings q_a (K, n_a).

    T_w = dt/dg of the task point at fixed actuator settings: T_p L^+ + T_g, with L^+ = dp/dg
    of the forward kinematics (eq. 14 with the loop closure alone). The task point is the
    mechanism's tool point, or ``function(p) -> (K, n_t)`` of the pose, differentiated by
    central differences (step ``step`` (1 + |p|)). trace(C T) is then the workspace mean of
    the predicted squared task error for a parameter covariance C (scaled units).
    """
    g = model.nominal if g is None else np.asarray(g, float)
    idx = model.index(list(names))
    fk = kinematics(model, q_a, g, jacobians=True)
    if not fk.converged.all():
        raise DesignError(
            f"the kinematics fail at workspace rows {_rows_text(np.flatnonzero(~fk.converged))}"
        )
    if function is None:
        _, T_p, T_g = model.evaluate_tool(fk.p, g)
        T = T_p @ fk.L_plus + T_g
    else:
        cols = []
        for j in range(model.n_p):
            h = step * (1.0 + np.abs(fk.p[:, j]))
            up, dn = fk.p.copy(), fk.p.copy()
            up[:, j] += h
            dn[:, j] -= h
            fu, fd = np.atleast_2d(function(up)), np.atleast_2d(function(dn))
            cols.append((fu - fd) / (2 * h[:, None]))
        T = np.stack(cols, axis=2) @ fk.L_plus
    T = T[:, :, idx] * scale
    return np.einsum("kti,ktj->ij", T, T) / len(T)


# criteria -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Criterion:
    """A design criterion as a loss of the information M (scaled units); see the module
    docstring. ``weight`` is T for ``task`` (identity for ``A``)."""

    name: str
    weight: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.name not in CRITERIA:
            raise DesignError(
                f"unknown criterion {self.name!r}; choose one of {', '.join(CRITERIA)}"
            )
        if self.name == "task" and self.weight is None:
            raise DesignError("the task criterion needs its weight matrix (task_weight)")

    def _weight(self, m: int) -> np.ndarray:
        return np.eye(m) if self.weight is None else self.weight

    def loss(self, M: np.ndarray) -> float:
        if self.name == "E":
            return float(-np.linalg.eigvalsh(M)[0])
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return float("inf")
        if self.name == "D":
            return float(-2.0 * np.sum(np.log(np.diag(L))))
        Minv = scipy.linalg.cho_solve((L, True), np.eye(len(M)))
        return float(np.sum(Minv * self._weight(len(M))))

    def loss_added(
        self, M: np.ndarray, U: np.ndarray, info: np.ndarray | None = None
    ) -> np.ndarray:
        """(N,) loss of M + U_x^T U_x for every candidate U (N, n_q, m), vectorised;
        ``info`` (N, m, m) = U_x^T U_x when already at hand (criterion E)."""
        m = M.shape[0]
        if self.name == "E":
            info = U.transpose(0, 2, 1) @ U if info is None else info
            return -np.linalg.eigvalsh(M + info)[:, 0]
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            return np.full(len(U), np.inf)
        eye = np.eye(U.shape[1])
        if self.name == "D":
            # determinant lemma: det(M + U^T U) = det M det(I + U M^-1 U^T), M = L L^T
            G = U @ np.linalg.inv(L).T
            _, logdet = np.linalg.slogdet(eye + G @ G.transpose(0, 2, 1))
            return -(2.0 * np.sum(np.log(np.diag(L))) + logdet)
        # Woodbury: (M + U^T U)^-1 = M^-1 - B^T S^-1 B,  B = U M^-1,  S = I + U M^-1 U^T
        Minv = scipy.linalg.cho_solve((L, True), np.eye(m))
        Wt = self._weight(m)
        B = U @ Minv
        S = eye + B @ U.transpose(0, 2, 1)
        Q = B @ Wt @ B.transpose(0, 2, 1)
        return np.sum(Minv * Wt) - np.trace(np.linalg.solve(S, Q), axis1=1, axis2=2)

    def value(self, M: np.ndarray) -> float:
        """The criterion in its natural sign: log det M, trace M^-1, lambda_min, trace(M^-1 T)."""
        v = self.loss(M)
        return -v if self.name in ("D", "E") else v


def ridge(cands: Candidates) -> np.ndarray:
    """RIDGE * diag(mean per-pose information): keeps M invertible while it is singular, and
    scales with the columns, so that designs do not depend on the column scaling."""
    return np.diag(RIDGE * np.diag(cands.information.mean(axis=0)))


def _better(loss: float, than: float) -> bool:
    """Whether ``loss`` is smaller than ``than`` by more than a tie (TIE)."""
    return loss < than - TIE * max(abs(than), 1.0)


def _first_best(losses: np.ndarray, tie: float = 0.0) -> int:
    """The index of the smallest loss; among losses tied with it (within TIE relative, or
    ``tie`` absolute where larger), the first."""
    low = np.min(losses)
    if not np.isfinite(low):
        return int(np.argmin(losses))
    return int(np.flatnonzero(losses <= low + max(TIE * max(abs(low), 1.0), tie))[0])


def _singular(M: np.ndarray) -> bool:
    ev = np.linalg.eigvalsh(M)
    return bool(ev[0] <= 1e-12 * max(ev[-1], 1e-300))


def _prior(P: np.ndarray | None, m: int) -> np.ndarray:
    return np.zeros((m, m)) if P is None else np.asarray(P, float)


# algorithms ---------------------------------------------------------------------------
def greedy(
    cands: Candidates,
    n: int,
    criterion: Criterion,
    prior: np.ndarray | None = None,
    replicate: bool = False,
    start: Sequence[int] = (),
) -> np.ndarray:
    """n candidate indices chosen one at a time, each the best addition to ``start`` and the
    poses chosen before it. While the information (prior and poses) is singular, the A, E
    and task criteria are infinite whatever pose is added, so those steps use D."""
    P = _prior(prior, cands.m)
    M = P + (cands.total(start) if len(start) else 0.0)
    R = ridge(cands)
    chosen: list[int] = []
    D = Criterion("D")
    for _ in range(n):
        singular = _singular(M)
        crit = D if criterion.name != "D" and singular else criterion
        losses = crit.loss_added(M + R, cands.U, cands.information)
        if not replicate:
            losses[list(start) + chosen] = np.inf
        best = _first_best(losses, cands.m * SINGULAR_TIE if singular else 0.0)
        if not np.isfinite(losses[best]):
            raise DesignError("no candidate is left to add (all chosen already)")
        chosen.append(best)
        M = M + cands.information[best]
    return np.array(chosen, int)


def _local_search(cands, design, criterion, P, R, replicate, max_sweeps):
    design = np.array(design, int)
    M = P + cands.total(design)
    current = criterion.loss(M + R)
    for _ in range(max_sweeps):
        improved = False
        for pos in range(len(design)):
            M_minus = M - cands.information[design[pos]]
            losses = criterion.loss_added(M_minus + R, cands.U, cands.information)
            if not replicate:
                others = np.delete(design, pos)
                losses[others] = np.inf
            best = _first_best(losses)
            if _better(losses[best], current):
                design[pos], M, current = best, M_minus + cands.information[best], losses[best]
                improved = True
        if not improved:
            break
    return design, current


def exchange(
    cands: Candidates,
    n: int,
    criterion: Criterion,
    prior: np.ndarray | None = None,
    replicate: bool = False,
    restarts: int = 3,
    seed: int = 0,
    start: Sequence[int] | None = None,
    max_sweeps: int = 50,
) -> np.ndarray:
    """Modified Fedorov exchange (Cook & Nachtsheim 1980): sweep over the design's poses,
    replacing each by the candidate that improves the criterion most, until a sweep
    changes nothing. Starts from ``start`` (default: the greedy design) and from
    ``restarts`` random designs (seeded); returns the best local optimum."""
    P = _prior(prior, cands.m)
    R = ridge(cands) if _singular(P) else np.zeros_like(P)
    rng = np.random.default_rng(seed)
    starts = [
        np.asarray(start, int)
        if start is not None
        else greedy(cands, n, criterion, prior, replicate)
    ]
    for _ in range(restarts):
        starts.append(rng.choice(len(cands), n, replace=replicate))
    best, best_loss = None, np.inf
    for s in starts:
        design, loss = _local_search(cands, s, criterion, P, R, replicate, max_sweeps)
        if best is None or _better(loss, best_loss):
            best, best_loss = design, loss
    return best


@dataclass
class Certificate:
    """A continuous design w over the candidates for n poses and its Kiefer-Wolfowitz
    certificate: ``log_det_upper`` bounds log det A for every n-pose design."""

    weights: np.ndarray  # (N,) summing to 1
    n: int
    m: int
    log_det: float  # log det A(w), A(w) = n sum w_x U_x^T U_x + P
    max_variance: float  # d_max = max_x n tr(A^-1 U_x^T U_x)
    prior_term: float  # tr(A^-1 P)
    iterations: int

    @property
    def efficiency_bound(self) -> float:
        """Lower bound on this continuous design's own D-efficiency (Atwood's m / d_max
        when P = 0)."""
        return float(self.m / (self.max_variance + self.prior_term))

    @property
    def log_det_upper(self) -> float:
        return float(self.log_det + self.m * np.log((self.max_variance + self.prior_term) / self.m))

    def support(self, threshold: float = 1e-3) -> np.ndarray:
        """Candidates whose weight is at least ``threshold`` times the largest."""
        return np.flatnonzero(self.weights >= threshold * self.weights.max())

    def to_dict(self) -> dict:
        return dict(
            n=self.n,
            m=self.m,
            log_det=self.log_det,
            max_variance=self.max_variance,
            prior_term=self.prior_term,
            efficiency_bound=self.efficiency_bound,
            log_det_upper=self.log_det_upper,
            iterations=self.iterations,
            support_size=int(len(self.support())),
        )


def _certificate_terms(cands: Candidates, w: np.ndarray, n: int, P: np.ndarray):
    m = cands.m
    A = n * (w @ cands.information.reshape(len(cands), -1)).reshape(m, m) + P
    L = np.linalg.cholesky(A)
    Ainv = scipy.linalg.cho_solve((L, True), np.eye(m))
    d = n * (cands.information.reshape(len(cands), -1) @ Ainv.reshape(-1))
    return 2.0 * np.sum(np.log(np.diag(L))), d, float(np.sum(Ainv * P))


def multiplicative(
    cands: Candidates,
    n: int,
    prior: np.ndarray | None = None,
    tol: float = 1e-3,
    max_iter: int = 5000,
) -> Certificate:
    """The multiplicative algorithm for the continuous D-optimal design of n poses:
    w_x <- w_x d(x, w) / sum_y w_y d(y, w), from uniform weights, until the certificate's
    efficiency bound exceeds 1 - tol. Its fixed points satisfy the Kiefer-Wolfowitz
    conditions; with P = 0 each step increases det M (Titterington 1976)."""
    P = _prior(prior, cands.m)
    w = np.full(len(cands), 1.0 / len(cands))
    try:
        for it in range(1, max_iter + 1):
            log_det, d, pt = _certificate_terms(cands, w, n, P)
            if cands.m / (d.max() + pt) >= 1.0 - tol or it == max_iter:
                break
            w = w * d / (w @ d)
    except np.linalg.LinAlgError:
        raise DesignError(
            "the candidates together do not identify the parameters (singular information); "
            "fix some parameters or give a prior"
        ) from None
    return Certificate(w, n, cands.m, log_det, float(d.max()), pt, it)


def efficiency_bound(
    cands: Candidates, indices: Sequence[int], cert: Certificate, prior: np.ndarray | None = None
) -> dict:
    """Lower bound on the D-efficiency (det A_X / det A_opt)^(1/m) of the exact design X
    (n = len(indices) poses), from the certificate of ``cert`` and of X itself."""
    P = _prior(prior, cands.m)
    n = len(indices)
    if cert.n != n:
        raise InputError(f"the certificate is for {cert.n} poses, the design has {n}")
    sign, log_det = np.linalg.slogdet(P + cands.total(indices))
    if sign <= 0:
        return dict(
            d_efficiency_lower_bound=0.0,
            log_det_upper=cert.log_det_upper,
            own_max_variance=float("inf"),
        )
    w = np.bincount(np.asarray(indices, int), minlength=len(cands)) / n
    own_log_det, d, pt = _certificate_terms(cands, w, n, P)
    own = Certificate(w, n, cands.m, own_log_det, float(d.max()), pt, 0)
    upper = min(cert.log_det_upper, own.log_det_upper)
    return dict(
        d_efficiency_lower_bound=float(min(1.0, np.exp((log_det - upper) / cands.m))),
        log_det_upper=float(upper),
        own_max_variance=own.max_variance,
        own_bound=own.efficiency_bound,
    )


def next_pose(
    cands: Candidates,
    information: np.ndarray,
    criterion: Criterion,
    exclude: Sequence[int] = (),
) -> tuple[int, float]:
    """Sequential design: the candidate whose addition to ``information`` (the poses
    measured so far and the prior, scaled units) helps the criterion most, and its loss."""
    M = np.asarray(information, float)
    R = ridge(cands) if _singular(M) else 0.0
    crit = Criterion("D") if criterion.name != "D" and _singular(M) else criterion
    losses = crit.loss_added(M + R, cands.U, cands.information)
    losses[list(exclude)] = np.inf
    best = _first_best(losses)
    return best, float(losses[best])


# the design as a whole -----------------------------------------------------------------
@dataclass
class Design:
    """An exact design: the chosen candidates, the criteria and the D-efficiency bound."""

    candidates: Candidates
    indices: np.ndarray
    criterion: Criterion
    algorithm: str
    prior_information: np.ndarray | None  # scaled units
    certificate: Certificate
    bound: dict
    replicate: bool = False
    measured_information: np.ndarray | None = None  # poses measured before (scaled units)
    n_measured: int = 0

    @property
    def fixed_information(self) -> np.ndarray:
        """Information that the design does not choose: prior plus poses measured before."""
        M = _prior(self.prior_information, self.candidates.m)
        return M if self.measured_information is None else M + self.measured_information

    @property
    def n(self) -> int:
        return len(self.indices)

    @property
    def q_a(self) -> np.ndarray:
        return self.candidates.q_a[self.indices]

    @property
    def information(self) -> np.ndarray:
        return self.fixed_information + self.candidates.total(self.indices)

    @property
    def log_det(self) -> float:
        """log det of the information in scaled units (prior and measured poses included)."""
        sign, v = np.linalg.slogdet(self.information)
        return float(v) if sign > 0 else float("-inf")

    @property
    def log_det_unit(self) -> float:
        """log det in parameter units: comparable across scalings."""
        return self.log_det - 2.0 * float(np.sum(np.log(self.candidates.scale)))

    @property
    def value(self) -> float:
        return self.criterion.value(self.information)

    @property
    def d_efficiency_lower_bound(self) -> float:
        return self.bound["d_efficiency_lower_bound"]

    def identifiability(self) -> Identifiability:
        """Analysis of the chosen poses, with the prior and the poses measured before as
        prior information (the SVD, hence the rank and O1-O5, is of the chosen poses)."""
        c = self.candidates
        F = self.fixed_information
        prior = F / np.outer(c.scale, c.scale) if np.any(F) else None
        tol = c.model.tolerances[c.model.index(list(c.names))]
        return analyse_matrix(
            c.U[self.indices].reshape(-1, c.m), c.names, c.scale, tol, self.n, c.scaling, prior
        )

    @property
    def total_rank(self) -> int:
        """Rank of the whole information (chosen poses, prior, poses measured before)."""
        F = self.fixed_information
        ev, vec = np.linalg.eigh(F)
        rows = [self.candidates.U[self.indices].reshape(-1, self.candidates.m)]
        rows.append((vec * np.sqrt(np.clip(ev, 0.0, None))).T)
        J = np.vstack(rows)
        s = np.linalg.svd(J, compute_uv=False)
        return int(np.sum(s > H_PRECISION * s[0])) if len(s) and s[0] > 0 else 0

    def frame(self) -> pd.DataFrame:
        """The poses as a table with the actuator columns (readable by ``redcal simulate
        --poses``)."""
        f = pd.DataFrame(self.q_a, columns=list(self.candidates.model.actuator_names))
        f.insert(0, "pose", np.arange(1, self.n + 1))
        return f

    def to_dict(self) -> dict:
        c = self.candidates
        ident = self.identifiability()
        return dict(
            model=c.model.name,
            parameters=list(c.names),
            scaling=c.scaling,
            scale=c.scale.tolist(),
            n=self.n,
            criterion=self.criterion.name,
            criterion_value=self.value,
            algorithm=self.algorithm,
            replicate=self.replicate,
            prior=self.prior_information is not None,
            measured_poses=self.n_measured,
            log_det=self.log_det,
            log_det_unit=self.log_det_unit,
            d_efficiency_lower_bound=self.d_efficiency_lower_bound,
            efficiency=dict(self.bound, multiplicative=self.certificate.to_dict()),
            rank=ident.rank,
            total_rank=self.total_rank,
            indices=ident.indices,
            condition_number=ident.condition_number,
            std=[float(s) if np.isfinite(s) else None for s in ident.std],
            verdicts=ident.verdicts,
            poses=[
                dict(zip(c.model.actuator_names, map(float, q), strict=True))
                | {"candidate_row": int(r) + 1}
                for q, r in zip(self.q_a, c.rows[self.indices], strict=True)
            ],
            candidates=dict(
                total=c.n_input,
                usable=len(c),
                dropped={k: [r + 1 for r in v] for k, v in c.dropped.items()},
            ),
        )


def _check_identifiable(cands: Candidates, P: np.ndarray | None, n: int) -> None:
    """Clear errors when no design of n poses can identify the parameters."""
    tol = cands.model.tolerances[cands.model.index(list(cands.names))]
    ident = analyse_matrix(
        cands.U.reshape(-1, cands.m), cands.names, cands.scale, tol, len(cands), cands.scaling
    )
    if not ident.full_rank:
        if prior_covers(ident.null_space / cands.scale[:, None], P):
            return
        raise UnidentifiableDesignError(
            f"no pose set from these {len(cands)} candidates identifies the parameters: rank "
            f"{ident.rank} of {cands.m}; no information on {'; '.join(ident.null_combinations())}. "
            f"Fix {' and '.join(ident.dependent)} ({fix_hint(ident.dependent)}) or give a prior "
            '(prior="tolerances").',
            dependent=ident.dependent,
        )
    per_pose = cands.model.redundancy  # rank of W H_x <= n_q - DoF
    need = -(-cands.m // max(per_pose, 1))
    if P is None and n < need:
        raise DesignError(
            f"{n} poses cannot identify {cands.m} parameters: each pose adds at most "
            f"{per_pose} independent equations (its redundancy), so at least {need} are needed"
        )


def design(
    model: Mechanism | Problem,
    n: int,
    criterion: str = "D",
    candidates: np.ndarray | None = None,
    grid: int | None = None,
    names: Sequence[str] | None = None,
    prior: str | np.ndarray | None = None,
    g: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
    algorithm: str = "exchange",
    restarts: int = 3,
    seed: int = 0,
    replicate: bool = False,
    workspace: np.ndarray | None = None,
    task_function: Callable[[np.ndarray], np.ndarray] | None = None,
    scaling: str = "tolerance",
    singular_tol: float = SINGULAR,
    source: str | None = None,
    measured: np.ndarray | None = None,
) -> Design:
    """An n-pose design for the parameters ``names`` (default: the default set).

    ``model`` may be a calibration Problem (redcal.estimation.problem): its free names,
    prior (as information), start geometry and Sigma_as are then the design's ``names``,
    ``prior``, ``g`` and ``Sigma_as``, which are not given separately.

    Candidates: the settings ``candidates`` (N, n_a), or a ``grid`` x ``grid`` grid over the
    actuator ranges (default DEFAULT_GRID). ``prior``: None, ``"tolerances"`` or an
    information matrix (m, m) in parameter units. ``workspace``: settings over which the
    task criterion averages (default: the usable candidates); ``task_function(p)`` replaces
    the mechanism's tool point. Geometry ``g`` (default nominal) and noise ``Sigma_as``
    (default the reference scenario's) set the redundancy matrices.

    Sequential design: ``measured`` readings (K, n_q) of the poses measured so far, with
    ``g`` the current (online) estimate, add their information (H at the actual readings) to
    the prior; the n poses chosen are then the best next ones, and the efficiency bound is
    for those n given the measured ones.
    """
    if isinstance(model, Problem):
        given = [
            k
            for k, v in dict(names=names, prior=prior, g=g, Sigma_as=Sigma_as).items()
            if v is not None
        ]
        if given:
            raise InputError(f"design of a Problem: {', '.join(given)} come from the problem")
        problem = model
        model, names, prior = problem.model, list(problem.names), problem.prior_information()
        g, Sigma_as = problem.geometry, problem.Sigma_as
    if criterion not in CRITERIA:
        raise DesignError(f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}")
    if algorithm not in ALGORITHMS:
        raise DesignError(f"unknown algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise DesignError(f"the number of poses must be a positive integer, got {n!r}")
    if candidates is None:
        k = DEFAULT_GRID if grid is None else grid
        if k < 1:
            raise DesignError(f"the candidate grid size must be at least 1, got {k}")
        if k**model.n_a > MAX_GRID:
            raise DesignError(
                f"a {k}-point grid over the {model.n_a} actuators of model {model.name} has "
                f"{k**model.n_a:,} candidates (at most {MAX_GRID:,}); give candidate settings "
                "(candidates=) or a smaller grid="
            )
        candidates, source = settings_grid(model, k), source or f"{k} x {k} grid"
    cands = candidate_set(
        model, candidates, names, g, Sigma_as, scaling, singular_tol, source=source or "candidates"
    )
    if not replicate and n > len(cands):
        raise DesignError(
            f"{source or 'candidates'}: {n} poses requested but only {len(cands)} usable "
            f"candidates (of {cands.n_input}); lower n, give more candidates or allow "
            "repeated poses (replicate=True)"
        )
    P = None
    if isinstance(prior, str):
        if prior != "tolerances":
            raise DesignError(f"unknown prior {prior!r}; use 'tolerances' or an information matrix")
        P = np.diag(cands.scale**2 / _tol(cands) ** 2)  # N(nominal, tol^2), scaled
    elif prior is not None:
        P = np.asarray(prior, float) * np.outer(cands.scale, cands.scale)
        if P.shape != (cands.m, cands.m):
            raise DesignError(f"the prior information must be {cands.m} x {cands.m}, got {P.shape}")
    M0 = None if measured is None else measured_information(model, measured, cands.g, cands)
    fixed = P if M0 is None else (M0 if P is None else P + M0)
    _check_identifiable(cands, fixed, n)
    weight = None
    if criterion == "task":
        ws = cands.q_a if workspace is None else np.asarray(workspace, float)
        weight = task_weight(model, ws, cands.names, cands.scale, cands.g, task_function)
    crit = Criterion(criterion, weight)
    if algorithm == "greedy":
        idx = greedy(cands, n, crit, fixed, replicate)
    else:
        idx = exchange(cands, n, crit, fixed, replicate, restarts, seed)
    cert = multiplicative(cands, n, fixed)
    out = Design(
        cands,
        idx,
        crit,
        algorithm,
        P,
        cert,
        efficiency_bound(cands, idx, cert, fixed),
        replicate,
        M0,
        0 if measured is None else len(measured),
    )
    if not np.isfinite(out.log_det) or out.total_rank < cands.m:
        ident = out.identifiability()
        raise DesignError(
            f"the {n}-pose design found identifies only {out.total_rank} of {cands.m} parameter "
            f"directions (no information on {'; '.join(ident.null_combinations())}); use more poses"
        )
    return out


def _tol(cands: Candidates) -> np.ndarray:
    return cands.model.tolerances[cands.model.index(list(cands.names))]


def measured_information(
    model: Mechanism,
    q: np.ndarray,
    g: np.ndarray,
    cands: Candidates,
    form: str = "ml",
) -> np.ndarray:
    """Information (scaled as ``cands``) of measured readings q (K, n_q) at the estimate g:
    sum_k U_k^T U_k with H_k at the actual readings. Poses whose transforms fail add nothing."""
    idx = model.index(list(cands.names))
    red = redundancy(model, np.asarray(q, float).reshape(-1, model.n_q), g, cands.Sigma_as, form)
    U = left(whitener(cands.Sigma_as, "Sigma_as"), red.H[red.converged][:, :, idx]) * cands.scale
    U = U.reshape(-1, cands.m)
    return U.T @ U


def sequential(
    model: Mechanism,
    q_measured: np.ndarray,
    g_estimate: np.ndarray,
    candidates: np.ndarray,
    names: Sequence[str] | None = None,
    criterion: str = "D",
    prior: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
) -> dict:
    """The next best pose given the readings measured so far and the current (online)
    estimate of g: candidates and measured poses are both linearised at the estimate.
    ``prior``: information (m, m) in parameter units, or None."""
    cands = candidate_set(model, candidates, names, g_estimate, Sigma_as)
    M = measured_information(model, q_measured, np.asarray(g_estimate, float), cands)
    if prior is not None:
        M = M + np.asarray(prior, float) * np.outer(cands.scale, cands.scale)
    weight = None
    if criterion == "task":
        weight = task_weight(model, cands.q_a, cands.names, cands.scale, cands.g)
    best, loss = next_pose(cands, M, Criterion(criterion, weight))
    return dict(
        q_a=cands.q_a[best],
        candidate_row=int(cands.rows[best]),
        loss=loss,
        information=M,
        candidates=cands,
    )


__all__ = [
    "ALGORITHMS",
    "CRITERIA",
    "Candidates",
    "Certificate",
    "Criterion",
    "Design",
    "DesignError",
    "candidate_set",
    "design",
    "efficiency_bound",
    "exchange",
    "greedy",
    "multiplicative",
    "next_pose",
    "sequential",
    "singularity",
    "task_weight",
]
