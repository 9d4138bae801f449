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
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from redcal.estimation.errors import ConvergenceWarning, InputError, NoiseEstimateWarning
from redcal.estimation.mechanism import Mechanism

SEPARABLE_CORRELATION = 0.9  # |corr| of two groups' estimates above which they are confounded
SEPARABLE_DOF = 5.0  # effective dof below which a group's sigma is barely determined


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
    L = np.linalg.cholesky(info)
    U = np.linalg.solve(L, J.reshape(-1, J.shape[2]).T).T.reshape(J.shape)  # J L^-T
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
    covariance; ``redundancy``: r_g; ``cov_factor``: the REML covariance 2 S^-1 of the
    factors; ``dof``: Satterthwaite's effective dof 2 lambda^2 / var(lambda) behind the
    interval nu lambda_hat / lambda ~ chi2(nu) (equal to r_g when the groups separate and
    the group's projector block is idempotent).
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
    at_bound: np.ndarray | None = None  # (G,) factor stuck at the calibrator's floor

    @property
    def dof(self) -> np.ndarray:
        return 2.0 * self.factor**2 / np.diag(self.cov_factor)

    @property
    def ci(self) -> np.ndarray:
        """(G, 2) confidence interval of each group's sigma at ``level``."""
        from redcal.estimation.distributions import chi2_ppf

        a = 1.0 - self.level
        nu = self.dof
        with np.errstate(divide="ignore", invalid="ignore"):  # nu -> 0: [0, inf]
            lo = nu * self.factor / chi2_ppf(1 - a / 2, nu)
            hi = np.where(nu > 0, nu * self.factor / chi2_ppf(a / 2, nu), np.inf)
        lo = np.nan_to_num(lo, nan=0.0)
        base = (self.sigma / np.sqrt(self.factor))[:, None]
        return base * np.sqrt(np.column_stack([lo, hi]))

    @property
    def correlation(self) -> np.ndarray:
        d = np.sqrt(np.diag(self.cov_factor))
        return self.cov_factor / np.outer(d, d)

    @property
    def problems(self) -> list[str]:
        """Why some groups' sigmas cannot be told apart (empty when they can)."""
        return self._separation() + ([] if self.converged else [self._unsettled()])

    def _unsettled(self) -> str:
        return f"variance components did not settle in {self.iterations} iterations"

    def _separation(self) -> list[str]:
        out = []
        C = self.correlation
        bound = np.zeros(len(self.groups), bool) if self.at_bound is None else self.at_bound
        out += [
            f"group {g}: the estimate fell to the lower bound (the data put the maximum of "
            "the likelihood at zero noise); its sigma is not determined"
            for g, b in zip(self.groups, bound, strict=True)
            if b
        ]
        for i in range(len(self.groups)):
            if self.dof[i] < SEPARABLE_DOF:
                out.append(
                    f"group {self.groups[i]}: only {self.dof[i]:.1f} effective dof "
                    f"(redundancy {self.redundancy[i]:.1f}); its sigma is barely determined"
                )
            for j in range(i + 1, len(self.groups)):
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
            lines.append(
                f"  {g:<10} sigma {self.sigma[i]:.4g}  {self.level:.0%} CI "
                f"[{ci[i, 0]:.4g}, {ci[i, 1]:.4g}]  configured {self.configured[i]:.4g}  "
                f"redundancy {self.redundancy[i]:.1f}"
            )
        lines += [f"  warning: {p}" for p in self.problems]
        return lines

    def to_dict(self) -> dict:
        ci = self.ci
        return dict(
            groups={
                g: dict(
                    sigma=float(self.sigma[i]),
                    ci=[float(ci[i, 0]), float(ci[i, 1])],
                    redundancy=float(self.redundancy[i]),
                    dof=float(self.dof[i]),
                    configured=float(self.configured[i]),
                    factor=float(self.factor[i]),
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
            at_bound=None if self.at_bound is None else [bool(b) for b in self.at_bound],
            problems=self.problems,
        )

    @classmethod
    def from_dict(cls, data: dict) -> NoiseEstimate:
        groups = tuple(data["groups"])
        col = lambda key: np.array([data["groups"][g][key] for g in groups], float)  # noqa: E731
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
            at_bound=None if data.get("at_bound") is None else np.asarray(data["at_bound"], bool),
        )

    def warn(self) -> None:
        for p in self._separation():
            warnings.warn(f"noise estimation: {p}", NoiseEstimateWarning, stacklevel=3)
        if not self.converged:
            warnings.warn(
                f"noise estimation: {self._unsettled()}", ConvergenceWarning, stacklevel=3
            )


def group_sigma(Sigma_as: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Root mean square std of each group's readings."""
    d = np.diag(np.asarray(Sigma_as, float))
    return np.sqrt(np.array([d[m].mean() for m in E]))


def scaled(Sigma_as: np.ndarray, E: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """sum_g factor_g Q_g: each group's block of Sigma_as times its factor."""
    s = np.sqrt(np.asarray(factor, float) @ E.astype(float))
    return np.asarray(Sigma_as, float) * np.outer(s, s)
