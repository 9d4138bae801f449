"""Held-out validation: predict the sensor readings of poses the calibration did not see,
from their actuator readings alone, and compare them with what was measured.

The prediction of pose k is the forward kinematics at the measured actuators (loop closure
alone, eq. 1), mapped through the metrology:

    s_hat_k = f_s(p(q_a,k; g), g),   f_c(p, q_a,k, q_c, g) = 0.

Its derivatives follow from the implicit-function theorem on the loop closure: with the
state x = (p, q_c) and X = [A_c  B_c] (square where the actuators fix the pose),

    dx/dq_a = -X^-1 B_a,   dx/dg = -X^-1 L_c,
    S_k = ds_hat/dq_a = A_s dp/dq_a,   D_k = ds_hat/dg = A_s dp/dg + L_s.

To first order the held-out error e_k = q_s,k - s_hat_k = n_s - S_k n_a - D_k dg, with the
reading noise (n_a, n_s) ~ N(0, Sigma_as) of the held-out pose and the calibration's error
dg ~ N(0, Sigma_g), independent of it. Hence each pose's predicted error covariance

    C_k = D_k Sigma_g D_k^T + [-S_k  I] Sigma_as [-S_k  I]^T
        = D_k Sigma_g D_k^T + Sigma_s + S_k Sigma_a S_k^T   (independent q_a and q_s),

the coverage (fraction of e_k^T C_k^-1 e_k <= chi2_0.95(n_s)), and a chi-square of all
held-out residuals together, e^T C^-1 e with the joint covariance C = B + D Sigma_g D^T
(B = blockdiag of the reading terms): the poses share dg, so their errors are correlated,
and the sum of the per-pose terms is not chi-square distributed, while the joint form is
chi2(K n_s) exactly in the linear model. It is evaluated by the Woodbury identity, so it
costs O(K) (Harville, *Matrix Algebra from a Statistician's Perspective*, 1997, 18.2).

Arrays over poses have the pose axis first: (K, n) and (K, rows, cols).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from redcal.estimation.errors import CalibrationError, InputError
from redcal.estimation.linalg import whitener
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.pointerror import point_figures
from redcal.estimation.prediction import Prediction, predict  # noqa: F401 (re-exported)
from redcal.estimation.problem import Problem
from redcal.estimation.results import CalibrationResult
from redcal.estimation.simulate import UnreachableError, check_reachable
from scipy import stats

COVERAGE_LEVEL = 0.95
REGISTRATION = "registration"  # the parameter set of a model's base / measurement frame and tool


def register(problem: Problem, q: np.ndarray, g0: np.ndarray | None = None) -> np.ndarray | None:
    """The geometry with the model's ``registration`` parameter set (its estimated base or
    measurement frame and tool, ``Mechanism.parameter_sets``) fitted by least squares to the
    readings q (K, n_q) at the problem's noise, every other parameter held at g0 (None: the
    nominal geometry, the fit starting from the model's own start, e.g. a rigid registration).
    None when the model declares no such set or the poses cannot register it."""
    names = (problem.model.parameter_sets or {}).get(REGISTRATION)
    if not names:
        return None
    from redcal.estimation.calibrate import Calibrator

    start = None if g0 is None else np.asarray(g0, float).copy()
    fit = problem.replace(names=tuple(names), auto=True, g0=start, prior=None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its chi-square is the robot's error, not news
            return Calibrator(fit).fit(np.asarray(q, float)).g
    except (CalibrationError, InputError):  # too few poses to register
        return None


def baseline(problem: Problem, q: np.ndarray) -> tuple[str, np.ndarray]:
    """The geometry the uncalibrated machine is compared at, and its row's name: for a model
    with a registration set, "registration only" (``register`` from the nominal geometry:
    what the robot gives once registered to the measuring system; the identity frame of the
    bare nominal geometry is no robot's error), otherwise the nominal geometry, "nominal"."""
    g = register(problem, q)
    if g is None:
        return "nominal", problem.model.nominal.copy()
    return "registration only", g


def reading_terms(S: np.ndarray, Sigma_as: np.ndarray) -> np.ndarray:
    """[-S_k  I] Sigma_as [-S_k  I]^T for every pose (K, n_s, n_s): the reading noise of a
    held-out pose carried into its prediction error."""
    K, n_s, n_a = S.shape
    T = np.concatenate([-S, np.broadcast_to(np.eye(n_s), (K, n_s, n_s))], axis=2)
    return T @ Sigma_as @ T.mT


@dataclass
class Validation:
    """Held-out errors of a calibrated geometry, and of the baseline one (``baseline``: the
    nominal geometry, or registration only, see ``baseline()``; the ``nominal_*`` figures are
    its), with what the calibration predicted for them. Errors are measured minus predicted,
    in the units of the readings (``units``); ``C`` (K, n_s, n_s) is each pose's predicted
    error covariance. ``points`` / ``nominal_points``: per tracked point, the RMSE and max of
    the error norm (``redcal.estimation.pointerror``)."""

    model: Mechanism
    pose_ids: np.ndarray
    measured: np.ndarray  # (K, n_s)
    predicted: np.ndarray  # (K, n_s) at the calibrated geometry
    nominal_predicted: np.ndarray  # (K, n_s) at the nominal geometry
    C: np.ndarray  # (K, n_s, n_s)
    chi2: float  # joint chi-square of all errors (module docstring)
    n_free: int
    units: list[str]
    baseline: str = "nominal"
    # (K, n_s) at the calibrated geometry with its registration set refitted to these poses
    # (``register``): the calibration on a day the measuring frame moved; None without one
    registered_predicted: np.ndarray | None = None

    @property
    def errors(self) -> np.ndarray:
        return self.measured - self.predicted

    @property
    def nominal_errors(self) -> np.ndarray:
        return self.measured - self.nominal_predicted

    @property
    def n_poses(self) -> int:
        return len(self.measured)

    @property
    def dof(self) -> int:
        """K n_s: every held-out reading is an independent check (nothing is fitted to it)."""
        return int(self.measured.size)

    @property
    def rmse(self) -> float:
        """Root mean square over all held-out sensor readings (poses x sensors)."""
        return float(np.sqrt(np.mean(self.errors**2)))

    @property
    def max(self) -> float:
        """Largest absolute error of any held-out reading."""
        return float(np.max(np.abs(self.errors)))

    @property
    def nominal_rmse(self) -> float:
        return float(np.sqrt(np.mean(self.nominal_errors**2)))

    @property
    def nominal_max(self) -> float:
        return float(np.max(np.abs(self.nominal_errors)))

    @property
    def points(self) -> dict[str, dict[str, float]]:
        return point_figures(self.model, self.errors)

    @property
    def registered_errors(self) -> np.ndarray | None:
        if self.registered_predicted is None:
            return None
        return self.measured - self.registered_predicted

    @property
    def registered_points(self) -> dict[str, dict[str, float]] | None:
        e = self.registered_errors
        return None if e is None else point_figures(self.model, e)

    def _rows(self) -> list[tuple[str, np.ndarray]]:
        """(label, errors) of the geometries the summary compares."""
        rows = [("calibrated", self.errors)]
        if self.registered_errors is not None:
            rows.append(("calibrated, re-registered", self.registered_errors))
        return rows + [(self.baseline, self.nominal_errors)]

    @property
    def nominal_points(self) -> dict[str, dict[str, float]]:
        return point_figures(self.model, self.nominal_errors)

    @property
    def mahalanobis2(self) -> np.ndarray:
        """e_k^T C_k^-1 e_k per pose (K,)."""
        e = self.errors
        return np.einsum("ki,ki->k", e, np.linalg.solve(self.C, e[..., None])[..., 0])

    @property
    def threshold(self) -> float:
        return float(stats.chi2.ppf(COVERAGE_LEVEL, self.model.n_s))

    @property
    def inside(self) -> np.ndarray:
        return self.mahalanobis2 <= self.threshold

    @property
    def coverage_95(self) -> float:
        """Fraction of held-out poses inside their predicted 95% region (0.95 expected)."""
        return float(np.mean(self.inside))

    @property
    def pvalue(self) -> float:
        return float(stats.chi2.sf(self.chi2, self.dof))

    def per_axis(self) -> pd.DataFrame:
        e, n = self.errors, self.nominal_errors
        return pd.DataFrame(
            dict(
                sensor=list(self.model.sensor_names),
                unit=self.units,
                rmse=np.sqrt(np.mean(e**2, axis=0)),
                max=np.max(np.abs(e), axis=0),
                mean=np.mean(e, axis=0),
                predicted_std=np.sqrt(np.mean(np.diagonal(self.C, axis1=1, axis2=2), axis=0)),
                nominal_rmse=np.sqrt(np.mean(n**2, axis=0)),
                nominal_max=np.max(np.abs(n), axis=0),
            )
        )

    def per_pose(self) -> pd.DataFrame:
        frame = pd.DataFrame({"pose": [str(i) for i in self.pose_ids]})
        for j, name in enumerate(self.model.sensor_names):
            frame[f"e_{name}"] = self.errors[:, j]
        for j, name in enumerate(self.model.sensor_names):
            frame[f"std_{name}"] = np.sqrt(self.C[:, j, j])
        frame["error_norm"] = np.linalg.norm(self.errors, axis=1)
        frame["nominal_error_norm"] = np.linalg.norm(self.nominal_errors, axis=1)
        frame["mahalanobis2"] = self.mahalanobis2
        frame["inside_95"] = self.inside
        return frame

    def summary(self) -> str:
        unit = self.units[0] if len(set(self.units)) == 1 else "reading units"
        head = f"held-out validation of {self.model.name}: {self.n_poses} poses"
        lo, hi = stats.chi2.ppf([0.025, 0.975], self.dof)
        base = self.baseline
        rows = self._rows()
        w = max(12, *(len(label) + 3 for label, _ in rows))
        lines = [head, "=" * len(head), f"{'readings':<{w}} {'rmse':>12} {'max':>12}   [{unit}]"]
        for label, e in rows:
            rmse, top = np.sqrt(np.mean(e**2)), np.max(np.abs(e))
            lines.append(f"{label:<{w}} {rmse:>12.4e} {top:>12.4e}")
        figures = [(label, point_figures(self.model, e)) for label, e in rows]
        for name in self.model.point_columns:
            lines.append(f"{'point ' + name:<{w}} {'rmse':>12} {'max':>12}   [{unit}, error norm]")
            for label, f in figures:
                lines.append(
                    f"{'  ' + label:<{w}} {f[name]['rmse']:>12.4e} {f[name]['max']:>12.4e}"
                )
        lines.append(
            f"{'sensor':<{w}} {'rmse':>12} {'max':>12} {'pred. std':>12} {base + ' rmse':>13}"
        )
        for _, r in self.per_axis().iterrows():
            lines.append(
                f"{r['sensor']:<{w}} {r['rmse']:>12.4e} {r['max']:>12.4e} "
                f"{r['predicted_std']:>12.4e} {r['nominal_rmse']:>13.4e}"
            )
        lines.append(
            f"coverage of the predicted 95% regions: {self.coverage_95:.3f} "
            f"({int(self.inside.sum())} of {self.n_poses} poses inside)"
        )
        lines.append(
            f"chi2 of the held-out errors {self.chi2:.2f} on {self.dof} dof "
            f"(chi2/dof {self.chi2 / self.dof:.3f}, p = {self.pvalue:.3g}; "
            f"95% band [{lo:.1f}, {hi:.1f}])"
        )
        outside = [str(i) for i in self.pose_ids[~self.inside]]
        if outside:
            lines.append(
                f"poses outside their 95% region ({len(outside)}): "
                + ", ".join(outside[:20])
                + (" ..." if len(outside) > 20 else "")
            )
        return "\n".join(lines)

    def to_dict(self) -> dict:
        axis = self.per_axis()
        e_reg = self.registered_errors
        return dict(
            model=self.model.name,
            n_poses=self.n_poses,
            units=self.units,
            rmse=self.rmse,
            max=self.max,
            baseline=self.baseline,
            nominal_rmse=self.nominal_rmse,
            nominal_max=self.nominal_max,
            points=self.points,
            nominal_points=self.nominal_points,
            registered_rmse=None if e_reg is None else float(np.sqrt(np.mean(e_reg**2))),
            registered_max=None if e_reg is None else float(np.max(np.abs(e_reg))),
            registered_points=self.registered_points,
            per_axis={
                r["sensor"]: {k: (r[k] if k == "unit" else float(r[k])) for k in axis.columns[1:]}
                for _, r in axis.iterrows()
            },
            coverage_95=self.coverage_95,
            coverage_threshold=self.threshold,
            chi2=self.chi2,
            dof=self.dof,
            chi2_per_dof=self.chi2 / self.dof,
            pvalue=self.pvalue,
            n_free=self.n_free,
            outside_95=[str(i) for i in self.pose_ids[~self.inside]],
            per_pose=self.per_pose().to_dict(orient="list"),
        )


def joint_chi2(e: np.ndarray, B: np.ndarray, D: np.ndarray, information: np.ndarray) -> float:
    """e^T (B + D Sigma_g D^T)^-1 e for stacked per-pose errors e (K, n_s), block-diagonal
    reading terms B (K, n_s, n_s) and shared-parameter terms D (K, n_s, n_f), with
    Sigma_g = information^-1, by Woodbury: e^T B^-1 e - u^T (I_g + D^T B^-1 D)^-1 u,
    u = D^T B^-1 e."""
    Be = np.linalg.solve(B, e[..., None])[..., 0]
    BD = np.linalg.solve(B, D)
    u = np.einsum("kin,ki->n", D, Be)
    M = np.asarray(information, float) + np.einsum("kin,kim->nm", D, BD)
    return float(np.einsum("ki,ki->", e, Be) - u @ np.linalg.solve(M, u))


def validate(
    result: CalibrationResult,
    q: np.ndarray,
    pose_ids: Sequence | None = None,
    Sigma_as: np.ndarray | None = None,
    units: Sequence[str] | None = None,
    weights: np.ndarray | None = None,
) -> Validation:
    """Validate a calibration on held-out readings q (K, n_q) of the result's model.

    ``Sigma_as`` is the reading covariance of the held-out poses (default: the one the
    calibration used, ``result.Sigma_as``); ``weights`` (K,) known per-pose
    weights, pose k's reading covariance being Sigma_as / weights[k]. Settings outside the
    travel, or poses whose kinematics do not converge at the calibrated or the nominal
    geometry, raise InputError naming the poses (none is dropped)."""
    model = result.model
    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[1] != model.n_q or len(q) == 0:
        raise InputError(
            f"held-out readings must have shape (K, {model.n_q}) for model {model.name} "
            f"({', '.join(model.reading_names)}), got {q.shape}"
        )
    ids = np.asarray([str(i) for i in range(len(q))] if pose_ids is None else pose_ids, str)
    Sigma_as = result.Sigma_as if Sigma_as is None else np.asarray(Sigma_as, float)
    if Sigma_as.shape != (model.n_q, model.n_q):
        raise InputError(f"Sigma_as must be {model.n_q} x {model.n_q}, got {Sigma_as.shape}")
    whitener(Sigma_as, "Sigma_as")
    q_a, q_s = q[:, : model.n_a], q[:, model.n_a :]
    try:
        check_reachable(model, q_a)
    except UnreachableError as exc:
        raise InputError(f"held-out poses: {exc}") from None
    cal = predict(model, q_a, result.g)
    label, g_base = baseline(result.problem, q)
    nom = predict(model, q_a, g_base, jacobians=False)
    g_reg = register(result.problem, q, result.g)
    reg = None if g_reg is None else predict(model, q_a, g_reg, jacobians=False)
    checks = [("calibrated", cal), (label, nom)] + ([] if reg is None else [("re-registered", reg)])
    for what, pr in checks:
        bad = np.flatnonzero(~pr.converged)
        if len(bad):
            raise InputError(
                f"the kinematics of model {model.name} do not converge at the {what} geometry "
                f"for {len(bad)} held-out pose(s): "
                + ", ".join(f"'{ids[i]}' (row {i + 1})" for i in bad[:20])
            )
    D = cal.D[:, :, result.free]
    B = reading_terms(cal.S, Sigma_as)
    if weights is not None:
        weights = np.asarray(weights, float)
        if weights.shape != (len(q),) or not np.all(np.isfinite(weights) & (weights > 0)):
            raise InputError(f"pose weights must be {len(q)} positive finite numbers")
        B = B / weights[:, None, None]
    C = B + D @ result.covariance @ D.mT
    e = q_s - cal.s
    return Validation(
        model=model,
        pose_ids=ids,
        measured=q_s,
        predicted=cal.s,
        nominal_predicted=nom.s,
        C=C,
        chi2=joint_chi2(e, B, D, result.information),
        n_free=len(result.free),
        units=list(units) if units is not None else [model.length_unit] * model.n_s,
        baseline=label,
        registered_predicted=None if reg is None else reg.s,
    )
