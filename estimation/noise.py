"""Variance-component estimation of the reading noise per reading group.

The reading covariance is a sum of group components, ``Sigma_as = sum_g lambda_g Q_g``,
where ``Q_g`` is the configured covariance of group g's readings (``model.reading_groups``,
e.g. tetra2dof's actuators and probes) and ``lambda_g`` an unknown factor. Förstner's
iterative estimator (W. Förstner, "Ein Verfahren zur Schätzung von Varianz- und
Kovarianzkomponenten", Allgemeine Vermessungs-Nachrichten 86, 1979; K.-R. Koch, *Parameter
Estimation and Hypothesis Testing in Linear Models*, 2nd ed., Springer 1999, sec. 3.6.4)
alternates a fit with

    lambda_g  <-  lambda_g * q_g / r_g,   q_g = v_g^T W_g v_g,   r_g = tr(E_g R),

v the residuals whitened with the current Sigma_as, E_g the selector of group g and R the
residual projector of the full joint problem (readings q; unknowns p_k, q_c,k and g). Its
fixed point is the REML estimate, whose covariance is ``2 S^-1`` with Helmert's matrix
``S_gh = tr(E_g R E_h R)`` (Koch sec. 3.6.3; the REML Fisher information is S / 2).

The projector, with the pose unknowns eliminated. The readings of pose k lie (at g) on a
manifold of dimension ``dof``; in whitened coordinates its tangent is ``T_k = W Jx_k N_k``
(Jx the readings' derivative by the pose state, N_k the null space of the loop-closure
Jacobian). The pose-level residual projector is ``P_k = I - T_k T_k^+`` (rank = the
model's redundancy), and the whitened redundancy matrix ``J_k = W H_k`` lies in its range
(checked in the tests). The design of the joint problem spans ``blockdiag(T_k) (+) J``, so

    R = blockdiag(P_k) - U U^T,   U = J L^-T,   N = L L^T = J^T J + prior information,

and every quantity above is a sum over poses of small (n_q, n_q) products: vectorised, never
the (K n_q)^2 matrix. ``sum_g r_g = K * redundancy - n_free + tr(N^-1 prior)``.

Per-pose weights (the calibrator's sqrt-weights: a per-pose weight column, or 0/1 for the
poses left out) scale each pose's whitened rows; the pose-level projector does not change
with a scalar factor.

Components the data cannot determine (``estimate_components``). A group whose effective dof
``1 / (S_ff^-1)_gg`` (the REML information of its factor, the other free groups estimated
alongside) falls below HOLD_DOF, whose factor runs out of FACTOR_RANGE, or whose rows make
Helmert's matrix S_ff indefinite is held at its configured value, as a geodesist's VCE does
with an undetermined component (a variance component is estimable only where its
information is positive): its factor is no longer estimated, the others' scoring
step solves ``S_ff step_f = q_f - S_fh 1``, and the group reports no interval (its sigma
is an assumption, not an estimate). Every estimated group of a converged estimate thus has
>= HOLD_DOF dof and a finite chi-square interval that contains it.

With a robust loss the components come from the inliers: the poses whose squared whitened
residual norm at the current noise lies below chi2(r)'s upper INLIER_TAIL point (r the
redundancy per pose). At the right noise a good pose's norm^2 is chi2(r)-distributed
whatever loss the fit used, so the rule is the same for every loss, against the robust
weight >= 0.5 it replaces (Tukey's weight is 0.5 at 2.2 std: 19% of good poses dropped and
the noise shrank every pass). The cut is far out (30.7 for r = 3, where Huber's weight was
0.5, at 31.3) because it is applied at the estimated noise, itself 10-20% off in std on a
few dozen poses, and every good pose dropped biases the noise low (with a 1e-4 tail the
realdata study's 20 campaigns lost 2 good poses and 0.5% of their mean noise ratio; at 1e-6
its figures are those of the old rule with Huber); gross errors (tens of std) lie far
beyond it. The first cut is at a robust common scale of
the configured noise, the median of the norms^2 over chi2(r)'s median, so that a noise
configured 10x too small does not make every pose an outlier.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from redcal.estimation.distributions import chi2_isf, chi2_ppf
from redcal.estimation.errors import ConvergenceWarning, InputError, NoiseEstimateWarning
from redcal.estimation.mechanism import Mechanism

SEPARABLE_CORRELATION = 0.9  # |corr| of two groups' estimates above which they are confounded
SEPARABLE_DOF = 5.0  # effective dof below which a group's sigma is barely determined
# below 3 dof the 95% interval of a sigma spans more than 6.6x (and the chi-square
# approximation of the REML estimate's law fails first for the smallest dof): not determined
HOLD_DOF = 3.0
FACTOR_RANGE = (1e-6, 1e6)  # variance factor on the configured noise (sigma 1e-3x .. 1e3x)
INLIER_TAIL = 1e-6  # chi-square tail probability beyond the inlier cut (robust fits)


def group_masks(model: Mechanism, Sigma_as: np.ndarray) -> tuple[tuple[str, ...], np.ndarray]:
    """Group names and a (G, n_q) boolean selector; Sigma_as must not correlate groups."""
    groups = model.reading_groups
    index = {n: i for i, n in enumerate(model.reading_names)}
    E = np.zeros((len(groups), model.n_q), bool)
    for g, names in enumerate(groups.values()):
        E[g, [index[n] for n in names]] = True
    Sigma_as = np.asarray(Sigma_as, float)
    cross = Sigma_as[~(E.T.astype(int) @ E.astype(int)).astype(bool)]
    if np.any(cross != 0.0):
        raise InputError(
            "noise estimation needs a reading covariance without correlations between the "
            f"reading groups ({', '.join(groups)})"
        )
    return tuple(groups), E


def pose_projectors(
    model: Mechanism,
    p: np.ndarray,
    q_a: np.ndarray,
    q_c: np.ndarray,
    g: np.ndarray,
    W: np.ndarray,
) -> np.ndarray:
    """P_k = I - T_k T_k^+ (K, n_q, n_q): the whitened residual projector of each pose with
    its pose unknowns (p, q_c, q_a') eliminated, at the ml forward transform's solution
    (p, q_a', q_c of ``Redundancy``)."""
    n_p, n_c, n_a = model.n_p, model.n_c, model.n_a
    b = model.evaluate(p, q_a, q_c, g)
    C = np.concatenate([b["A_c"], b["B_c"], b["B_a"]], axis=2)  # state (p, q_c, q_a')
    K, n_fc, n_x = C.shape
    Jx = np.zeros((K, model.n_q, n_x))
    Jx[:, :n_a, n_p + n_c :] = np.eye(n_a)
    Jx[:, n_a:, :n_p] = b["A_s"]
    if n_fc:
        _, _, Vt = np.linalg.svd(C)
        Jx = Jx @ Vt[:, n_fc:, :].transpose(0, 2, 1)  # tangent of the loop closure
    Q, _ = np.linalg.qr(np.einsum("ij,kjl->kil", W, Jx))
    return np.eye(model.n_q) - Q @ Q.transpose(0, 2, 1)


@dataclass
class ComponentStatistics:
    """One VCE step at a fit: q_g, r_g, Helmert's S (G, G) and the per-reading redundancy
    numbers (K, n_q) of the poses used."""

    q: np.ndarray
    r: np.ndarray
    S: np.ndarray
    numbers: np.ndarray

    @property
    def factors(self) -> np.ndarray:
        """Förstner's update lambda_g = q_g / r_g of the current noise scale."""
        return self.q / self.r

    @property
    def scoring(self) -> np.ndarray:
        """Helmert's update S^-1 q (REML Fisher scoring; same fixed point as Förstner's)."""
        return np.linalg.solve(self.S, self.q)


def component_statistics(
    P: np.ndarray,
    e: np.ndarray,
    J: np.ndarray,
    info: np.ndarray,
    E: np.ndarray,
    sqrt_w: np.ndarray | None = None,
) -> ComponentStatistics:
    """q_g, r_g and S of the whitened residuals e (K, n_q), pose projectors P (K, n_q, n_q),
    whitened redundancy matrices J (K, n_q, n) and information N (n, n, prior included), for
    the poses with non-zero sqrt-weight (default all, weight 1)."""
    sw = np.ones(len(e)) if sqrt_w is None else np.asarray(sqrt_w, float)
    use = sw > 0
    P, e, J, sw = P[use], e[use] * sw[use, None], J[use] * sw[use, None, None], sw[use]
    # U = J N^-1/2 by eigen-decomposition: N^-1 restricted to its range (a pseudo-inverse)
    # where a collapsed noise factor makes N numerically singular; U U^T = J N^-1 J^T else
    d, V = np.linalg.eigh(info)
    keep = d > d.max() * 1e-12
    U = (J.reshape(-1, J.shape[2]) @ (V[:, keep] / np.sqrt(d[keep]))).reshape(
        (*J.shape[:2], int(keep.sum()))
    )
    UU = U @ U.transpose(0, 2, 1)
    numbers = np.diagonal(P, axis1=1, axis2=2) - np.diagonal(UU, axis1=1, axis2=2)
    Ef = E.astype(float)
    q = np.einsum("gi,ki->g", Ef, e**2)
    r = np.einsum("gi,ki->g", Ef, numbers)
    A = np.einsum("kia,gi,kib->gab", U, Ef, U)  # U^T E_g U
    S = (
        np.einsum("gi,kij,hj->gh", Ef, P**2, Ef)
        - 2.0 * np.einsum("gi,kij,kji,hj->gh", Ef, P, UU, Ef)
        + np.einsum("gab,hba->gh", A, A)
    )
    return ComponentStatistics(q, r, S, numbers)


@dataclass
class NoiseEstimate:
    """Reading noise per group from variance-component estimation.

    ``sigma``: estimated std of each group (root mean square of its readings' std, in the
    readings' units); ``configured``: the same of the configured noise; ``factor``: the
    estimated variance factor lambda_g = (sigma / configured)^2 on the configured
    covariance; ``redundancy``: r_g; ``cov_factor``: the REML covariance 2 S_ff^-1 of the
    estimated factors (zero rows and columns for the held groups); ``dof``: Satterthwaite's
    effective dof 2 lambda^2 / var(lambda) behind the interval nu lambda_hat / lambda ~
    chi2(nu) (equal to r_g when the groups separate and the group's projector block is
    idempotent). ``held``: the groups held at their configured value because the data do
    not determine them, ``held_reason`` why ('' where estimated); a held group has no dof
    and no interval (NaN here, null in JSON). ``outliers``: the poses the inlier cut left
    out (robust fits).
    """

    groups: tuple[str, ...]
    sigma: np.ndarray
    configured: np.ndarray
    factor: np.ndarray
    redundancy: np.ndarray
    cov_factor: np.ndarray
    iterations: int
    converged: bool
    n_poses: int
    level: float = 0.95
    inliers_only: bool = False
    held: np.ndarray | None = None  # (G,) bool
    held_reason: tuple[str, ...] = ()
    outliers: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        G = len(self.groups)
        self.held = np.zeros(G, bool) if self.held is None else np.asarray(self.held, bool)
        if len(self.held_reason) != G:
            self.held_reason = tuple("" for _ in range(G))

    @property
    def estimated(self) -> np.ndarray:
        return ~self.held

    @property
    def dof(self) -> np.ndarray:
        var = np.diag(self.cov_factor)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.held, np.nan, 2.0 * self.factor**2 / var)

    @property
    def ci(self) -> np.ndarray:
        """(G, 2) confidence interval of each group's sigma at ``level`` (NaN where held)."""
        a = 1.0 - self.level
        nu = np.where(self.held, 1.0, self.dof)
        lo = nu * self.factor / chi2_ppf(1 - a / 2, nu)
        hi = nu * self.factor / chi2_ppf(a / 2, nu)
        base = (self.sigma / np.sqrt(self.factor))[:, None]
        ci = base * np.sqrt(np.column_stack([lo, hi]))
        ci[self.held] = np.nan
        return ci

    @property
    def correlation(self) -> np.ndarray:
        d = np.sqrt(np.diag(self.cov_factor))
        d = np.where(d > 0, d, 1.0)  # held groups: no variance, correlation 0
        C = self.cov_factor / np.outer(d, d)
        np.fill_diagonal(C, 1.0)
        return C

    @property
    def problems(self) -> list[str]:
        """Why some groups' sigmas cannot be told apart (empty when they can)."""
        return self._separation() + ([] if self.converged else [self._unsettled()])

    def _unsettled(self) -> str:
        return f"variance components did not settle in {self.iterations} iterations"

    def _separation(self) -> list[str]:
        out = [
            f"group {g}: held at the configured sigma {c:.4g}, not estimated: {why}"
            for g, c, h, why in zip(
                self.groups, self.configured, self.held, self.held_reason, strict=True
            )
            if h
        ]
        C = self.correlation
        free = np.flatnonzero(self.estimated)
        for n, i in enumerate(free):
            if self.dof[i] < SEPARABLE_DOF:
                out.append(
                    f"group {self.groups[i]}: only {self.dof[i]:.1f} effective dof "
                    f"(redundancy {self.redundancy[i]:.1f}); its sigma is barely determined"
                )
            for j in free[n + 1 :]:
                if abs(C[i, j]) > SEPARABLE_CORRELATION:
                    out.append(
                        f"groups {self.groups[i]} and {self.groups[j]} are not separable: "
                        f"their variance estimates correlate {C[i, j]:+.2f}"
                    )
        return out

    def summary_lines(self) -> list[str]:
        lines = [
            f"noise estimated per reading group (variance components, {self.iterations} "
            f"iterations{', inliers only' if self.inliers_only else ''}):"
        ]
        ci = self.ci
        for i, g in enumerate(self.groups):
            interval = (
                "held (not determined)    "
                if self.held[i]
                else f"{self.level:.0%} CI [{ci[i, 0]:.4g}, {ci[i, 1]:.4g}]"
            )
            lines.append(
                f"  {g:<10} sigma {self.sigma[i]:.4g}  {interval}  configured "
                f"{self.configured[i]:.4g}  redundancy {self.redundancy[i]:.1f}"
            )
        if self.outliers:
            lines.append(
                f"  outliers left out of the noise estimate ({len(self.outliers)}): "
                + ", ".join(self.outliers[:20])
                + (" ..." if len(self.outliers) > 20 else "")
            )
        lines += [f"  warning: {p}" for p in self.problems]
        return lines

    def to_dict(self) -> dict:
        ci, dof = self.ci, self.dof

        def num(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return dict(
            groups={
                g: dict(
                    sigma=float(self.sigma[i]),
                    ci=None if self.held[i] else [float(ci[i, 0]), float(ci[i, 1])],
                    redundancy=float(self.redundancy[i]),
                    dof=num(dof[i]),
                    configured=float(self.configured[i]),
                    factor=float(self.factor[i]),
                    held=bool(self.held[i]),
                    held_reason=self.held_reason[i] or None,
                )
                for i, g in enumerate(self.groups)
            },
            cov_factor=self.cov_factor.tolist(),
            correlation=self.correlation.tolist(),
            iterations=int(self.iterations),
            converged=bool(self.converged),
            n_poses=int(self.n_poses),
            level=self.level,
            inliers_only=self.inliers_only,
            outliers=list(self.outliers),
            problems=self.problems,
        )

    @classmethod
    def from_dict(cls, data: dict) -> NoiseEstimate:
        groups = tuple(data["groups"])
        col = lambda key: np.array([data["groups"][g][key] for g in groups], float)  # noqa: E731
        held = np.array([bool(data["groups"][g].get("held", False)) for g in groups])
        return cls(
            groups=groups,
            sigma=col("sigma"),
            configured=col("configured"),
            factor=col("factor"),
            redundancy=col("redundancy"),
            cov_factor=np.asarray(data["cov_factor"], float),
            iterations=int(data["iterations"]),
            converged=bool(data["converged"]),
            n_poses=int(data["n_poses"]),
            level=float(data.get("level", 0.95)),
            inliers_only=bool(data.get("inliers_only", False)),
            held=held,
            held_reason=tuple(data["groups"][g].get("held_reason") or "" for g in groups),
            outliers=tuple(data.get("outliers", ())),
        )

    def warn(self) -> None:
        for p in self._separation():
            warnings.warn(f"noise estimation: {p}", NoiseEstimateWarning, stacklevel=3)
        if not self.converged:
            warnings.warn(
                f"noise estimation: {self._unsettled()}", ConvergenceWarning, stacklevel=3
            )


@dataclass
class ComponentFit:
    """What the VCE needs of one fit (``estimate_components``' callback): the component
    statistics of the poses used and the whitened residuals (K, n_q) of every pose."""

    stats: ComponentStatistics
    e: np.ndarray


def robust_scale(e: np.ndarray, redundancy_per_pose: int) -> float:
    """Common variance factor that makes the median squared whitened norm of the poses
    chi2(r)'s median: a start that outliers (under half the poses) do not move."""
    return float(np.median(np.sum(e**2, axis=1)) / chi2_ppf(0.5, redundancy_per_pose))


def inlier_cut(e: np.ndarray, redundancy_per_pose: int) -> np.ndarray:
    """(K,) poses whose squared whitened norm is below chi2(r)'s upper INLIER_TAIL point."""
    return np.sum(e**2, axis=1) <= chi2_isf(INLIER_TAIL, redundancy_per_pose)


def _hold_candidate(st: ComponentStatistics, free: np.ndarray) -> tuple[int, str] | None:
    """The free group (index, reason) the data do not determine, or None: Helmert's S_ff not
    positive definite (the group of least information), or the least effective dof below
    HOLD_DOF, at the current iterate (factor 1 in its units)."""
    idx = np.flatnonzero(free)
    S_ff = st.S[np.ix_(idx, idx)]
    w, V = np.linalg.eigh(S_ff)
    if w[0] <= 1e-12 * max(w[-1], 1e-300):
        g = idx[np.argmax(np.abs(V[:, 0]))]
        return int(g), "Helmert's matrix of the components is not positive definite"
    dof = 1.0 / np.diag(np.linalg.inv(S_ff))
    i = int(np.argmin(dof))
    if dof[i] < HOLD_DOF:
        return int(idx[i]), (
            f"only {dof[i]:.2g} effective dof (redundancy {st.r[idx[i]]:.2g} at the noise of "
            f"that iteration), below {HOLD_DOF:g}"
        )
    return None


def estimate_components(
    fit: Callable[[np.ndarray, np.ndarray | None], ComponentFit],
    e0: np.ndarray,
    Sigma_as: np.ndarray,
    E: np.ndarray,
    groups: Sequence[str],
    redundancy_per_pose: int,
    robust: bool = False,
    pose_ids: Sequence[str] | None = None,
    tol: float = 1e-4,
    max_iter: int = 50,
    level: float = 0.95,
) -> NoiseEstimate:
    """Iterative variance-component estimation (module docstring).

    ``fit(factor, use)``: a least-squares fit of the poses ``use`` ((K,) bool, None: all)
    at the reading covariance ``scaled(Sigma_as, E, factor)``, from the last fit's estimate;
    ``e0``: the whitened residuals (K, n_q) of the start fit at Sigma_as (robust, when
    ``robust``: its residuals give the robust scale and the first inliers). The step is
    Helmert's (S_ff^-1 (q_f - S_fh 1): REML's Fisher scoring, a few iterations), or
    Förstner's q_g / r_g where that would turn a factor negative; groups the data do not
    determine are held at the configured value (factor 1). Stops when the step and the
    inliers settle and the last fit, at the returned factors, holds no further group;
    ``iterations`` counts the refits."""
    G = len(groups)
    factor, held, reason = np.ones(G), np.zeros(G, bool), [""] * G
    use = None
    if robust:
        factor *= np.clip(robust_scale(e0, redundancy_per_pose), *FACTOR_RANGE)
        use = inlier_cut(e0 / np.sqrt(factor[0]), redundancy_per_pose)
    f, settled, done, passes = fit(factor, use), False, False, 0
    for _ in range(max_iter):
        st = f.stats
        hold = _hold_candidate(st, ~held) if np.any(~held) else None
        if hold is not None:
            g, why = hold
            held[g], reason[g], factor[g] = True, why, 1.0
            f, done, passes = fit(factor, use), False, passes + 1
            continue
        if done or np.all(held):  # the last fit is at the settled factors and passes the checks
            settled = True
            break
        idx = np.flatnonzero(~held)
        step = np.ones(G)
        rhs = st.q[idx] - st.S[np.ix_(idx, np.flatnonzero(held))].sum(axis=1)
        step[idx] = np.linalg.solve(st.S[np.ix_(idx, idx)], rhs)
        if np.any(step[idx] <= 0):  # Fisher scoring overshoots to <= 0: Förstner's step
            step[idx] = st.factors[idx]
        new = factor * step
        out = ~held & ((new < FACTOR_RANGE[0]) | (new > FACTOR_RANGE[1]))
        if out.any():
            g = int(np.flatnonzero(out)[0])
            bound = "lower" if new[g] < FACTOR_RANGE[0] else "upper"
            held[g], factor[g] = True, 1.0
            limit = FACTOR_RANGE[bound == "upper"]
            reason[g] = f"its variance factor ran to the {bound} bound {limit:g}"
            f, passes = fit(factor, use), passes + 1
            continue
        factor = new
        new_use = use
        if robust:
            scale = np.sqrt(step @ E.astype(float))  # each reading's std grows by this
            new_use = inlier_cut(f.e / scale, redundancy_per_pose)
        done = np.max(np.abs(step - 1.0)) < tol and (use is None or np.array_equal(new_use, use))
        use = new_use
        f, passes = fit(factor, use), passes + 1
    st = f.stats
    idx = np.flatnonzero(~held)
    cov = np.zeros((G, G))
    if len(idx):
        cov[np.ix_(idx, idx)] = (
            2.0 * np.linalg.inv(st.S[np.ix_(idx, idx)]) * np.outer(factor[idx], factor[idx])
        )
    n = len(f.e) if use is None else int(use.sum())
    ids = np.asarray(range(len(f.e)) if pose_ids is None else pose_ids).astype(str)
    return NoiseEstimate(
        groups=tuple(groups),
        sigma=group_sigma(scaled(Sigma_as, E, factor), E),
        configured=group_sigma(Sigma_as, E),
        factor=factor,
        redundancy=st.r,
        cov_factor=cov,
        iterations=passes,
        converged=settled,
        n_poses=n,
        level=level,
        inliers_only=robust,
        held=held,
        held_reason=tuple(reason),
        outliers=() if use is None else tuple(ids[~use]),
    )


def group_sigma(Sigma_as: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Root mean square std of each group's readings."""
    d = np.diag(np.asarray(Sigma_as, float))
    return np.sqrt(np.array([d[m].mean() for m in E]))


def scaled(Sigma_as: np.ndarray, E: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """sum_g factor_g Q_g: each group's block of Sigma_as times its factor."""
    s = np.sqrt(np.asarray(factor, float) @ E.astype(float))
    return np.asarray(Sigma_as, float) * np.outer(s, s)
