"""Batch calibration on a GTSAM factor graph: maximum likelihood (or MAP with a prior) of the
free geometry parameters, with marginal covariance, robust losses and rank checks.

    cal = Calibrator(model, fix=["l_post"], sigma_a=5e-5, sigma_s=2e-5)
    result = cal.fit(q)          # q: (K, n_q) readings, q_a then q_s
    print(result.summary())

One variable g (its free part) and one factor per pose (or per block of poses): the
estimation problem of eq. 17-19 in a dozen lines of graph.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from redcal.estimation import OPTIMIZERS, ROBUST, factors
from redcal.estimation.errors import CalibrationError, RankDeficientError
from redcal.estimation.identifiability import analyse
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.noise import (
    FACTOR_RANGE,
    ComponentFit,
    NoiseEstimate,
    component_statistics,
    estimate_components,
    group_masks,
    pose_projectors,
    robust_scale,
    scaled,
)
from redcal.estimation.results import CalibrationResult
from redcal.estimation.transforms import FORMS, reading_covariance, whitener
from scipy import stats

G = gtsam.symbol("g", 0)


@dataclass
class Prior:
    """Gaussian prior on some parameters: names, mean and covariance (parameter units)."""

    names: Sequence[str]
    mean: np.ndarray
    cov: np.ndarray
    label: str = "user"

    @classmethod
    def tolerances(cls, model: Mechanism, names: Sequence[str] | None = None) -> Prior:
        """Independent priors N(nominal, tolerance^2) from the mechanism's tolerances."""
        idx = model.index(model.parameter_names if names is None else list(names))
        return cls(
            [model.parameter_names[i] for i in idx],
            model.nominal[idx],
            np.diag(model.tolerances[idx] ** 2),
            "tolerances",
        )


def robust_threshold(loss: str, redundancy_per_pose: int) -> float:
    """Default M-estimator threshold on the whitened residual norm of one pose: the 95%
    (Huber, Cauchy) or 99.9% (Tukey) point of the chi distribution with r dof."""
    p = 0.999 if loss == "tukey" else 0.95
    return float(np.sqrt(stats.chi2.ppf(p, redundancy_per_pose)))


def robust_weight(loss: str, k: float, r: np.ndarray) -> np.ndarray:
    """IRLS weight w(r) of GTSAM's M-estimators, vectorised over poses (r: whitened norms)."""
    r = np.abs(np.asarray(r, float))
    if loss == "huber":
        return np.where(r <= k, 1.0, k / np.maximum(r, 1e-300))
    if loss == "cauchy":
        return k**2 / (k**2 + r**2)
    if loss == "tukey":
        return np.where(r <= k, (1.0 - (r / k) ** 2) ** 2, 0.0)
    raise ValueError(f"unknown robust loss {loss!r}; choose one of {', '.join(ROBUST)}")


def m_estimator(loss: str, k: float) -> gtsam.noiseModel.mEstimator.Base:
    me = gtsam.noiseModel.mEstimator
    try:
        return {"huber": me.Huber, "cauchy": me.Cauchy, "tukey": me.Tukey}[loss].Create(k)
    except KeyError:
        raise ValueError(
            f"unknown robust loss {loss!r}; choose one of {', '.join(ROBUST)}"
        ) from None


class Calibrator:
    """Maximum-likelihood (or MAP) calibration of a mechanism's geometry from readings.

    Parameters
    ----------
    model: the mechanism.
    fix: parameters held at their values in ``g0`` (default: nominal); ``"auto"`` (alone or
        among names) also fixes, at each fit, the parameters the identifiability analysis of
        the fit's own poses names as dependent (null space, pivoted: ``dependent``).
    extra: optional extra parameters to estimate too (e.g. sensor offsets).
    free: the free parameters explicitly (overrides ``fix``/``extra``).
    sigma_a, sigma_s / Sigma_as: reading noise (mm, or rad for revolute joints); a full
        (n_q, n_q) Sigma_as may be given instead.
    form: forward transform, ``ml`` (default) or ``paper``.
    prior: None, ``"tolerances"`` or a Prior.
    robust: None or ``huber``, ``cauchy``, ``tukey`` (threshold ``robust_k``).
    optimizer: ``lm`` (Levenberg-Marquardt) or ``gn`` (Gauss-Newton).
    factors: ``block`` (vectorised, ``block_size`` poses each) or ``pose`` (one per pose).
    estimate_noise: estimate the reading noise per reading group (``model.reading_groups``)
        by iterative variance-component estimation (redcal.estimation.noise, Förstner 1979)
        and report the covariance under the estimated noise; ``sigma_a``/``sigma_s`` are then
        the starting values (and the configured noise the result compares with). With a
        robust loss the noise comes from the inliers (a chi-square cut on each pose's
        whitened residual at the current noise, whatever the loss); groups the data do not
        determine are held at the configured noise and flagged (``NoiseEstimate.held``).
    """

    def __init__(
        self,
        model: Mechanism,
        fix: Sequence[str] | str = (),
        extra: Sequence[str] = (),
        free: Sequence[str] | None = None,
        sigma_a: float = 5e-5,
        sigma_s: float = 2e-5,
        Sigma_as: np.ndarray | None = None,
        form: str = "ml",
        prior: str | Prior | None = None,
        robust: str | None = None,
        robust_k: float | None = None,
        optimizer: str = "lm",
        factors: str = "block",
        block_size: int = 256,
        M_c: np.ndarray | None = None,
        g0: np.ndarray | None = None,
        max_iter: int = 100,
        check_rank: bool = True,
        estimate_noise: bool = False,
        noise_tol: float = 1e-4,
        noise_max_iter: int = 50,
    ):
        if form not in FORMS:
            raise ValueError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
        if optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {optimizer!r}; choose one of {', '.join(OPTIMIZERS)}"
            )
        if factors not in ("block", "pose"):
            raise ValueError(f"unknown factor layout {factors!r}; choose block or pose")
        if robust is not None and robust not in ROBUST:
            raise ValueError(f"unknown robust loss {robust!r}; choose one of {', '.join(ROBUST)}")
        self.model = model
        fix = [fix] if isinstance(fix, str) else list(fix)
        self.fix_auto = "auto" in fix
        fix = [n for n in fix if n != "auto"]
        model.index(list(fix) + list(extra))  # unknown names raise here, by name
        if free is None:
            free = [n for n in model.default_names if n not in set(fix)] + [
                n for n in extra if n not in model.default_names
            ]
        self.free = self.candidates = model.index(list(free))
        if len(self.free) == 0:
            raise ValueError("no free parameters left to calibrate")
        self.Sigma_as = (
            reading_covariance(model, sigma_a, sigma_s)
            if Sigma_as is None
            else np.asarray(Sigma_as, float)
        )
        whitener(self.Sigma_as, "Sigma_as")  # singular or ill-formed: clear error now
        if self.Sigma_as.shape != (model.n_q, model.n_q):
            raise ValueError(
                f"Sigma_as must be {model.n_q} x {model.n_q}, got {self.Sigma_as.shape}"
            )
        self.form, self.optimizer, self.factors, self.block_size = (
            form,
            optimizer,
            factors,
            block_size,
        )
        self.M_c, self.max_iter, self.check_rank = M_c, max_iter, check_rank
        self.g0 = model.nominal.copy() if g0 is None else np.asarray(g0, float).copy()
        self.g0_given = g0 is not None
        self.prior = Prior.tolerances(model) if prior == "tolerances" else prior
        self.robust = robust
        self.estimate_noise, self.noise_tol, self.noise_max_iter = (
            estimate_noise,
            noise_tol,
            noise_max_iter,
        )
        if estimate_noise:
            if form != "ml":
                raise ValueError(
                    "noise estimation needs the ml form (the paper form treats the actuator "
                    "readings as exact, so their residuals carry no information on their noise)"
                )
            group_masks(model, self.Sigma_as)  # correlated groups: clear error now
        self.robust_k = (
            robust_threshold(robust, model.redundancy) if robust and robust_k is None else robust_k
        )

    # ------------------------------------------------------------------------------
    @property
    def names(self) -> list[str]:
        return [self.model.parameter_names[i] for i in self.free]

    def _prior_parts(self):
        """(positions in the free vector, mean, covariance) of the prior on free parameters."""
        if self.prior is None:
            return None
        names = list(self.prior.names)
        self.model.index(names)
        keep = [i for i, n in enumerate(names) if n in self.names]
        if not keep:
            return None
        pos = [self.names.index(names[i]) for i in keep]
        mean = np.asarray(self.prior.mean, float)[keep]
        cov = np.asarray(self.prior.cov, float)[np.ix_(keep, keep)]
        whitener(cov, "prior covariance")
        return np.array(pos), mean, cov

    def prior_information(self) -> np.ndarray | None:
        parts = self._prior_parts()
        if parts is None:
            return None
        pos, _, cov = parts
        info = np.zeros((len(self.free), len(self.free)))
        info[np.ix_(pos, pos)] = np.linalg.inv(cov)
        return info

    def auto_fixed(self, H: np.ndarray) -> list[str]:
        """The candidates' dependent parameters at these poses (``fix="auto"``): fixing them
        leaves a full-rank problem."""
        names = [self.model.parameter_names[i] for i in self.candidates]
        return analyse(self.model, H, self.Sigma_as, names, g=self.g0).dependent

    def check_identifiable(self, H: np.ndarray) -> None:
        """Raise RankDeficientError naming the unidentifiable combinations, unless a prior
        covers them."""
        ident = analyse(self.model, H, self.Sigma_as, self.names, g=self.g0)
        if ident.full_rank:
            return
        info = self.prior_information()
        if info is not None:
            N = ident.null_space
            if np.linalg.matrix_rank(N.T @ info @ N) == N.shape[1]:
                return
        combos = "; ".join(ident.null_statements())
        fix = " ".join(f"--fix {n}" for n in ident.dependent)
        raise RankDeficientError(
            f"the free parameters are not identifiable from these {H.shape[0]} poses: "
            f"rank {ident.rank} of {len(self.names)}; {combos}. "
            f"Fix {' and '.join(ident.dependent)} ({fix}, or --fix auto) or give a prior "
            "(--prior tolerances)."
        )

    # ------------------------------------------------------------------------------
    def _graph(self, ev: factors.PoseEvaluator, rows: np.ndarray, sqrt_w, loss: str | None):
        """The factor graph: one factor per pose (robust ``loss`` in the noise model) or per
        block of poses (per-pose weights sqrt_w), plus the prior."""
        graph = gtsam.NonlinearFactorGraph()
        if self.factors == "pose":
            robust = m_estimator(loss, self.robust_k) if loss else None
            for k in rows:
                graph.add(factors.pose_factor(ev, int(k), G, robust))
        else:
            for block in factors.blocks(len(rows), self.block_size):
                graph.add(factors.block_factor(ev, rows[block], G, sqrt_w))
        parts = self._prior_parts()
        if parts is not None:
            graph.add(factors.prior_factor(G, *parts))
        return graph

    def _optimize(
        self, graph: gtsam.NonlinearFactorGraph, x0: np.ndarray
    ) -> tuple[np.ndarray, int, bool]:
        values = gtsam.Values()
        values.insert(G, x0)
        if self.optimizer == "lm":
            params = gtsam.LevenbergMarquardtParams()
            params.setlambdaInitial(1e-6)
            make = gtsam.LevenbergMarquardtOptimizer
        else:
            params = gtsam.GaussNewtonParams()
            make = gtsam.GaussNewtonOptimizer
        params.setMaxIterations(self.max_iter)
        params.setRelativeErrorTol(1e-10)  # chi2 to 1e-10: the step is then ~1e-5 std
        params.setAbsoluteErrorTol(0.0)
        opt = make(graph, values, params)
        try:
            result = opt.optimize()
        except RuntimeError as exc:  # IndeterminantLinearSystemException and kin
            raise CalibrationError(
                f"GTSAM could not solve the linear system ({str(exc).splitlines()[0]}); "
                "the free parameters are not identifiable from these poses: "
                "fix some or give a prior"
            ) from None
        it = opt.iterations()
        return result.atVector(G), it, it < self.max_iter

    def _weights(self, ev: factors.PoseEvaluator, x: np.ndarray, rows: np.ndarray, loss: str):
        """Per-pose IRLS weights of a robust loss at the estimate x."""
        r = np.linalg.norm(ev.residuals(x, rows), axis=1)
        return robust_weight(loss, self.robust_k, r)

    def _robust_fit(
        self, ev: factors.PoseEvaluator, x: np.ndarray, rows: np.ndarray, warm: bool = False
    ):
        """Least squares (unless ``warm``: x is already a least-squares fit or one of the
        inliers), then Huber, then the chosen loss: redescending losses (Tukey) need a good
        start. Per-pose factors use GTSAM's robust noise model; block factors reweight
        their poses from inside (IRLS) until the weights settle."""
        sqrt_w = np.zeros(len(ev.q))
        sqrt_w[rows] = 1.0
        total, ok = 0, True
        if not warm:
            x, total, ok = self._optimize(self._graph(ev, rows, sqrt_w, None), x)
        for loss in dict.fromkeys(["huber", self.robust]):
            if self.factors == "pose":
                x, it, ok = self._optimize(self._graph(ev, rows, None, loss), x)
                total += it
                continue
            for _ in range(50):
                w = self._weights(ev, x, rows, loss)
                sqrt_w[rows] = np.sqrt(w)
                x, it, ok = self._optimize(self._graph(ev, rows, sqrt_w, None), x)
                total += it
                if np.max(np.abs(self._weights(ev, x, rows, loss) - w)) < 1e-6:
                    break
        return x, total, ok

    def start_geometry(self, q: np.ndarray) -> np.ndarray:
        """The geometry a fit starts from (and holds the fixed parameters at): ``g0`` when
        given, else the model's data-driven start (``Mechanism.start``, e.g. a URDF robot's
        base frame by rigid registration of the readings), else the nominal geometry."""
        if self.g0_given or self.model.start is None:
            return self.g0
        return np.asarray(self.model.start(np.asarray(q, float)), float)

    def fit(
        self,
        q: np.ndarray,
        pose_ids: Sequence | None = None,
        weights: np.ndarray | None = None,
    ) -> CalibrationResult:
        """Calibrate from readings q (K, n_q); returns a CalibrationResult.

        ``weights`` (K,): known per-pose weights, pose k's reading covariance being
        Sigma_as / weights[k] (e.g. a measurement file's ``w`` column)."""
        q = np.asarray(q, float)
        if q.ndim != 2 or q.shape[1] != self.model.n_q or len(q) == 0:
            raise ValueError(f"readings must have shape (K, {self.model.n_q}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("readings contain NaN or inf")
        if weights is not None:
            weights = np.asarray(weights, float)
            if weights.shape != (len(q),) or not np.all(np.isfinite(weights) & (weights > 0)):
                raise ValueError(f"pose weights must be {len(q)} positive finite numbers")
        ids = np.asarray([str(i) for i in range(len(q))] if pose_ids is None else pose_ids, str)
        g0 = self.start_geometry(q)
        if self.estimate_noise:
            return self._fit_noise(q, ids, weights, g0)
        fit = self._solve(q, ids, self.Sigma_as, weights, g0[self.free], g0, check=True)
        return self._result(*fit, ids)

    def _evaluator(self, q, Sigma_as, weights, g0) -> factors.PoseEvaluator:
        return factors.PoseEvaluator(
            self.model, q, Sigma_as, self.free, g0, self.form, self.M_c, weights
        )

    def _solve(
        self,
        q,
        ids,
        Sigma_as,
        weights,
        x0,
        g0,
        check: bool = False,
        quiet: bool = False,
        plain: bool = False,
    ):
        """One fit at the reading covariance Sigma_as from x0, the fixed parameters held
        at g0 (least squares when ``plain``, even with a robust loss): (ev, x, rows,
        excluded, iterations, converged)."""
        ev = self._evaluator(q, Sigma_as, weights, g0)
        red0 = ev(x0)
        rows = np.flatnonzero(red0.converged)
        excluded = [ids[i] for i in np.flatnonzero(~red0.converged)]
        if excluded and not quiet:
            warnings.warn(
                f"{len(excluded)} pose(s) excluded, their transforms did not converge: "
                f"{', '.join(excluded[:20])}",
                stacklevel=3,
            )
        if len(rows) == 0:
            raise CalibrationError("no pose's transforms converged at the starting geometry")
        if check:
            self.free = self.candidates
            if self.fix_auto:
                dep = set(self.auto_fixed(red0.H[rows]))
                self.free = np.array(
                    [i for i in self.candidates if self.model.parameter_names[i] not in dep], int
                )
                if len(self.free) == 0:
                    raise CalibrationError("--fix auto leaves no free parameter")
                ev.set_free(self.free)
                x0 = g0[self.free]
        if check and self.check_rank:
            self.check_identifiable(red0.H[rows])
        if self.robust and not plain:
            x, iterations, ok = self._robust_fit(ev, x0, rows)
        else:
            x, iterations, ok = self._optimize(self._graph(ev, rows, None, None), x0)
        return ev, x, rows, excluded, iterations, ok

    def _fit_noise(self, q, ids, weights, g0) -> CalibrationResult:
        """Iterative variance-component estimation (``noise.estimate_components``): a
        least-squares start at the configured noise (with the rank checks; with a robust
        loss then the robust fit at the residuals' median scale), least-squares fits of the
        inliers at each noise iterate, warm-started; the result is the fit (robust when
        asked) of all poses at the estimated noise."""
        groups, E = group_masks(self.model, self.Sigma_as)
        ev, x, rows, excluded, its, ok = self._solve(
            q, ids, self.Sigma_as, weights, g0[self.free], g0, check=True, plain=True
        )
        e0 = ev.residuals(x, rows)
        if self.robust:  # robust start at the robust scale of the configured noise (a noise
            # configured 10x off down-weights every pose: IRLS then crawls for hundreds of steps)
            s = np.clip(robust_scale(e0, self.model.redundancy), *FACTOR_RANGE)
            ev = self._evaluator(q, s * self.Sigma_as, weights, g0)
            x, it_r, _ = self._robust_fit(ev, x, rows, warm=True)
            its += it_r
            e0 = ev.residuals(x, rows) * np.sqrt(s)  # whitened at the configured noise
        state = dict(x=x, iterations=its)

        def fit(factor: np.ndarray, use: np.ndarray | None) -> ComponentFit:
            ev = self._evaluator(q, scaled(self.Sigma_as, E, factor), weights, g0)
            used = rows if use is None else rows[use]
            x, its, _ = self._optimize(self._graph(ev, used, None, None), state["x"])
            state.update(x=x, iterations=state["iterations"] + its)
            return ComponentFit(self._component_statistics(ev, x, used), ev.residuals(x, rows))

        noise = estimate_components(
            fit,
            e0,
            self.Sigma_as,
            E,
            groups,
            self.model.redundancy,
            robust=bool(self.robust),
            pose_ids=ids[rows],
            tol=self.noise_tol,
            max_iter=self.noise_max_iter,
        )
        noise.warn()
        # the result: all poses at the estimated noise, from the last (inliers') fit
        ev = self._evaluator(q, scaled(self.Sigma_as, E, noise.factor), weights, g0)
        if self.robust:  # warm: no least-squares stage through the outliers
            x, its, ok = self._robust_fit(ev, state["x"], rows, warm=True)
        else:
            x, its, ok = self._optimize(self._graph(ev, rows, None, None), state["x"])
        return self._result(ev, x, rows, excluded, state["iterations"] + its, ok, ids, noise)

    def _component_statistics(self, ev, x, rows):
        """The variance-component statistics of a least-squares fit of ``rows`` at x."""
        red = ev(x)
        P = pose_projectors(
            self.model, red.p[rows], red.q_a_fit[rows], red.q_c[rows], ev.g(x), ev.W
        )
        _, J = ev.whitened(x, rows)
        info = J.T @ J
        prior = self.prior_information()
        if prior is not None:
            info = info + prior
        J = J.reshape(len(rows), self.model.n_q, len(self.free))
        E = group_masks(self.model, ev.Sigma_as)[1]
        return component_statistics(P, ev.residuals(x, rows), J, info, E)

    def _result(
        self, ev, x, rows, excluded, iterations, ok, ids, noise: NoiseEstimate | None = None
    ) -> CalibrationResult:
        failed_late = sorted(ev.failed - set(np.flatnonzero(np.isin(ids, excluded))))
        if failed_late:
            raise CalibrationError(
                f"transforms stopped converging during the calibration at poses "
                f"{', '.join(ids[i] for i in failed_late[:20])}; the geometry moved too far"
            )
        e = ev.residuals(x, rows)
        weights = sqrt_w = None
        if self.robust:
            weights = self._weights(ev, x, rows, self.robust)
            sqrt_w = np.zeros(len(ev.q))
            sqrt_w[rows] = np.sqrt(weights)
        _, J = ev.whitened(x, rows, sqrt_w)
        R = np.linalg.qr(J, mode="r")
        info = R.T @ R
        prior_chi2, n_prior = 0.0, 0
        parts = self._prior_parts()
        if parts is not None:
            pos, mean, cov = parts
            info[np.ix_(pos, pos)] += np.linalg.inv(cov)
            d = x[pos] - mean
            prior_chi2, n_prior = float(d @ np.linalg.solve(cov, d)), len(pos)
        dof = len(rows) * self.model.redundancy + n_prior - len(self.free)
        return CalibrationResult(
            model=self.model,
            g=ev.g(x),
            free=self.free,
            information=info,
            residuals=e,
            dof=dof,
            iterations=iterations,
            converged=ok,
            form=self.form,
            method=f"batch ({'Levenberg-Marquardt' if self.optimizer == 'lm' else 'Gauss-Newton'})",
            weights=weights,
            excluded=excluded,
            pose_ids=ids[rows],
            prior=None if self.prior is None else self.prior.label,
            prior_chi2=prior_chi2,
            q=ev.q[rows],
            noise=noise,
            pose_weights=None if ev.weights is None else ev.weights[rows],
            options=dict(
                auto_fixed=[
                    self.model.parameter_names[i] for i in self.candidates if i not in self.free
                ]
                if self.fix_auto
                else [],
                robust=self.robust,
                robust_k=self.robust_k,
                factors=self.factors,
                block_size=self.block_size,
                optimizer=self.optimizer,
                Sigma_as=ev.Sigma_as.tolist(),
                configured_Sigma_as=self.Sigma_as.tolist(),
                estimate_noise=self.estimate_noise,
            ),
        )


def calibrate(model: Mechanism, q: np.ndarray, **options) -> CalibrationResult:
    """Shortcut: ``Calibrator(model, **options).fit(q)``."""
    return Calibrator(model, **options).fit(q)


__all__ = [
    "Calibrator",
    "CalibrationError",
    "RankDeficientError",
    "Prior",
    "calibrate",
]
