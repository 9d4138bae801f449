"""Batch calibration on a GTSAM factor graph: maximum likelihood (or MAP with a prior) of the
free geometry parameters, with marginal covariance, robust losses and rank checks.

    cal = Calibrator(model, fix=["l_post"], sigma_a=5e-5, sigma_s=2e-5)  # Problem.build's keywords
    result = cal.fit(q)          # q: (K, n_q) readings, q_a then q_s
    print(result.summary())

One variable g (its free part): by default every linearisation of all poses is one
HessianFactor and redcal runs the nonlinear loop (redcal.estimation.solver), GTSAM the linear
steps; or a GTSAM graph of one factor per pose (or per block of poses): the estimation
problem of eq. 17-19.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import gtsam
import numpy as np
from redcal.estimation import OPTIMIZERS, ROBUST, factors, solver
from redcal.estimation import kernel as compiled_kernel
from redcal.estimation.errors import (
    CalibrationError,
    ExcludedPosesWarning,
    InputError,
    RankDeficientError,
)
from redcal.estimation.identifiability import column_scale, surely_full_rank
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
from redcal.estimation.problem import Prior, Problem, pose_weights
from redcal.estimation.results import CalibrationResult

G = solver.KEY
LAYOUTS = ("hessian", "block", "pose")


def robust_threshold(loss: str, redundancy_per_pose: int) -> float:
    """Default M-estimator threshold on the whitened residual norm of one pose: the 95%
    (Huber, Cauchy) or 99.9% (Tukey) point of the chi distribution with r dof."""
    from redcal.estimation.distributions import chi2_ppf

    p = 0.999 if loss == "tukey" else 0.95
    return float(np.sqrt(chi2_ppf(p, redundancy_per_pose)))


def robust_weight(loss: str, k: float, r: np.ndarray) -> np.ndarray:
    """IRLS weight w(r) of GTSAM's M-estimators, vectorised over poses (r: whitened norms)."""
    r = np.abs(np.asarray(r, float))
    if loss == "huber":
        return np.where(r <= k, 1.0, k / np.maximum(r, 1e-300))
    if loss == "cauchy":
        return k**2 / (k**2 + r**2)
    if loss == "tukey":
        return np.where(r <= k, (1.0 - (r / k) ** 2) ** 2, 0.0)
    raise InputError(f"unknown robust loss {loss!r}; choose one of {', '.join(ROBUST)}")


def m_estimator(loss: str, k: float) -> gtsam.noiseModel.mEstimator.Base:
    me = gtsam.noiseModel.mEstimator
    try:
        return {"huber": me.Huber, "cauchy": me.Cauchy, "tukey": me.Tukey}[loss].Create(k)
    except KeyError:
        raise InputError(
            f"unknown robust loss {loss!r}; choose one of {', '.join(ROBUST)}"
        ) from None


def _surely_full_rank(
    problem: Problem, ev: factors.PoseEvaluator, x: np.ndarray, rows: np.ndarray
) -> bool:
    """Whether the poses ``rows`` at x certainly identify ``problem``'s free parameters
    (the rank check's SVD of their H would find full rank:
    ``identifiability.surely_full_rank``), from the information of eq. 19 that the first
    linearisation at x uses anyway. False where ev whitens by another Sigma_as than the
    check's: its information is then of another J."""
    if not np.array_equal(ev.Sigma_as, problem.Sigma_as):
        return False
    info = ev.normal_equations(x, rows)[0]
    w = None if ev.weights is None else ev.weights[rows]
    spread = 1.0 if w is None else float(w.max() / w.min())
    scale = column_scale(problem.model, problem.free)
    return surely_full_rank(info, scale, len(rows) * problem.model.n_q, spread)


class Calibrator:
    """Maximum-likelihood (or MAP) calibration of a mechanism's geometry from readings.

    ``problem``: the calibration problem (redcal.estimation.problem.Problem: free
    parameters, start geometry, Sigma_as, form, M_c, prior). The keyword form
    ``Calibrator(model, fix=[...], sigma_a=..., prior="tolerances")`` builds it with
    ``Problem.build(model, ...)``. The constructor only keeps its arguments; ``fit`` leaves
    the calibrator as it was (what ``fix="auto"`` fixed is the result's ``auto_fixed``).

    Solver settings:
    robust: None or ``huber``, ``cauchy``, ``tukey`` (threshold ``robust_k``).
    optimizer: ``lm`` (Levenberg-Marquardt) or ``gn`` (Gauss-Newton).
    factors: ``hessian`` (one HessianFactor of all poses per linearisation, redcal's own
        LM/GN loop matching GTSAM's), ``block`` (GTSAM graph of vectorised factors of
        ``block_size`` poses each) or ``pose`` (one per pose, GTSAM's robust noise models).
    max_iter: optimizer iterations; check_rank: refuse unidentifiable free sets.
    kernel: the per-pose kernel of every evaluation of eq. 15-20, ``auto``, ``compiled``
        or ``numpy`` (None: REDCAL_KERNEL, else ``auto``; see redcal.estimation.kernel). A
        computing choice, not part of the problem: both give the same fit. ``compiled``
        where it cannot be had raises InputError with the reason (at construction).
    estimate_noise: estimate the reading noise per reading group (``model.reading_groups``)
        by iterative variance-component estimation (redcal.estimation.noise, Förstner 1979)
        and report the covariance under the estimated noise; the problem's Sigma_as is then
        the starting value (and the configured noise the result compares with). With a
        robust loss the noise comes from the inliers (a chi-square cut on each pose's
        whitened residual at the current noise, whatever the loss); groups the data do not
        determine are held at the configured noise and flagged (``NoiseEstimate.held``).
    """

    def __init__(
        self,
        problem: Problem | Mechanism,
        *,
        robust: str | None = None,
        robust_k: float | None = None,
        optimizer: str = "lm",
        factors: str = "hessian",
        block_size: int = 256,
        max_iter: int = 100,
        check_rank: bool = True,
        estimate_noise: bool = False,
        noise_tol: float = 1e-4,
        noise_max_iter: int = 50,
        kernel: str | None = None,
        **problem_options,
    ):
        problem = Problem.of(problem, "Calibrator", **problem_options)
        if kernel is not None:
            compiled_kernel.use_compiled(problem.model, kernel)  # a bad choice: InputError now
        if optimizer not in OPTIMIZERS:
            raise InputError(
                f"unknown optimizer {optimizer!r}; choose one of {', '.join(OPTIMIZERS)}"
            )
        if factors not in LAYOUTS:
            raise InputError(
                f"unknown factor layout {factors!r}; choose one of {', '.join(LAYOUTS)}"
            )
        if robust is not None and robust not in ROBUST:
            raise InputError(f"unknown robust loss {robust!r}; choose one of {', '.join(ROBUST)}")
        if estimate_noise:
            if problem.form != "ml":
                raise InputError(
                    "noise estimation needs the ml form (the paper form treats the actuator "
                    "readings as exact, so their residuals carry no information on their noise)"
                )
            group_masks(problem.model, problem.Sigma_as)  # correlated groups: clear error now
        self.problem = problem
        self.optimizer, self.factors, self.block_size = optimizer, factors, block_size
        self.max_iter, self.check_rank, self.kernel = max_iter, check_rank, kernel
        self.robust = robust
        self.robust_k = (
            robust_threshold(robust, problem.model.redundancy)
            if robust and robust_k is None
            else robust_k
        )
        self.estimate_noise, self.noise_tol, self.noise_max_iter = (
            estimate_noise,
            noise_tol,
            noise_max_iter,
        )

    @property
    def model(self) -> Mechanism:
        return self.problem.model

    @property
    def names(self) -> list[str]:
        """The free parameters' names (before ``fix="auto"``)."""
        return list(self.problem.names)

    @property
    def free(self) -> np.ndarray:
        """The free parameters' indices in ``model.parameters`` (before ``fix="auto"``)."""
        return self.problem.free

    @property
    def Sigma_as(self) -> np.ndarray:
        return self.problem.Sigma_as

    @property
    def settings(self) -> dict:
        """The solver settings (JSON), as a result records them."""
        return dict(
            robust=self.robust,
            robust_k=self.robust_k,
            factors=self.factors,
            block_size=self.block_size,
            optimizer=self.optimizer,
            max_iter=self.max_iter,
            estimate_noise=self.estimate_noise,
            kernel=self.kernel,
        )

    # ------------------------------------------------------------------------------
    def _graph(
        self, problem: Problem, ev: factors.PoseEvaluator, rows: np.ndarray, sqrt_w, loss
    ) -> gtsam.NonlinearFactorGraph | solver.Batch:
        """The factor graph: one factor per pose (robust ``loss`` in the noise model) or per
        block of poses (per-pose weights sqrt_w), plus the problem's prior; for the hessian
        layout the poses and prior that redcal's loop linearises (weights sqrt_w)."""
        if self.factors == "hessian":
            return solver.Batch(ev, rows, sqrt_w, problem.prior_parts())
        graph = gtsam.NonlinearFactorGraph()
        if self.factors == "pose":
            robust = m_estimator(loss, self.robust_k) if loss else None
            for k in rows:
                graph.add(factors.pose_factor(ev, int(k), G, robust))
        else:
            for block in factors.blocks(len(rows), self.block_size):
                graph.add(factors.block_factor(ev, rows[block], G, sqrt_w))
        parts = problem.prior_parts()
        if parts is not None:
            graph.add(factors.prior_factor(G, *parts))
        return graph

    def _optimize(
        self, graph: gtsam.NonlinearFactorGraph | solver.Batch, x0: np.ndarray
    ) -> tuple[np.ndarray, int, bool]:
        try:
            if isinstance(graph, solver.Batch):
                x, it = solver.optimize(graph, x0, self.optimizer, self.max_iter)
            else:
                x, it = self._optimize_graph(graph, x0)
        except CalibrationError:
            raise
        except RuntimeError as exc:  # IndeterminantLinearSystemException and kin
            reason = next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
            raise CalibrationError(
                f"GTSAM could not solve the linear system ({reason}); "
                "the free parameters are not identifiable from these poses: "
                "fix some or give a prior"
            ) from None
        return x, it, it < self.max_iter

    def _optimize_graph(self, graph: gtsam.NonlinearFactorGraph, x0: np.ndarray):
        """GTSAM's own LM or GN on a nonlinear graph: (estimate, iterations)."""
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
        params.setRelativeErrorTol(solver.REL_TOL)
        params.setAbsoluteErrorTol(0.0)
        opt = make(graph, values, params)
        result = opt.optimize()
        if (
            self.optimizer == "lm"
            and opt.iterations() == 0
            and opt.lambda_() >= params.getlambdaUpperBound()
        ):
            # GTSAM then returns the start as if converged (its Cholesky also refuses
            # well-posed systems whose pivots span 2^12, solver.solve)
            raise CalibrationError(
                f"GTSAM's Levenberg-Marquardt on the {self.factors} factors took no step: "
                f"it could solve no damped system up to lambda {params.getlambdaUpperBound():g}; "
                'factors="hessian" (the default) solves such systems'
            )
        return result.atVector(G), opt.iterations()

    def _weights(self, ev: factors.PoseEvaluator, x: np.ndarray, rows: np.ndarray, loss: str):
        """Per-pose IRLS weights of a robust loss at the estimate x."""
        r = np.linalg.norm(ev.residuals(x, rows), axis=1)
        return robust_weight(loss, self.robust_k, r)

    def _robust_fit(
        self,
        problem,
        ev: factors.PoseEvaluator,
        x: np.ndarray,
        rows: np.ndarray,
        warm: bool = False,
    ):
        """Least squares (unless ``warm``: x is already a least-squares fit or one of the
        inliers), then Huber, then the chosen loss: redescending losses (Tukey) need a good
        start. Per-pose factors use GTSAM's robust noise model; the block and hessian
        layouts reweight their poses (IRLS) until the weights settle."""
        sqrt_w = np.zeros(len(ev.q))
        total, ok = 0, True
        if not warm:  # unit weights as None: the rank check's normal equations serve
            x, total, ok = self._optimize(self._graph(problem, ev, rows, None, None), x)
        for loss in dict.fromkeys(["huber", self.robust]):
            if self.factors == "pose":
                x, it, ok = self._optimize(self._graph(problem, ev, rows, None, loss), x)
                total += it
                continue
            for _ in range(50):
                w = self._weights(ev, x, rows, loss)
                sqrt_w[rows] = np.sqrt(w)
                x, it, ok = self._optimize(self._graph(problem, ev, rows, sqrt_w, None), x)
                total += it
                if np.max(np.abs(self._weights(ev, x, rows, loss) - w)) < 1e-6:
                    break
        return x, total, ok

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
            raise InputError(f"readings must have shape (K, {self.model.n_q}), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise InputError("readings contain NaN or inf")
        weights = pose_weights(weights, len(q))
        ids = np.asarray([str(i) for i in range(len(q))] if pose_ids is None else pose_ids, str)
        g0 = self.problem.start_geometry(q)
        if self.estimate_noise:
            return self._fit_noise(q, ids, weights, g0).check_finite()
        p = self.problem
        fit = self._solve(p, q, ids, p.Sigma_as, weights, g0[p.free], g0, check=True)
        return self._result(*fit, ids).check_finite()

    def _evaluator(self, problem, q, Sigma_as, weights, g0) -> factors.PoseEvaluator:
        """All poses' evaluation for ``problem`` at the reading covariance Sigma_as."""
        return factors.PoseEvaluator(
            problem.model,
            q,
            Sigma_as,
            problem.free,
            g0,
            problem.form,
            problem.M_c,
            weights,
            kernel=self.kernel,
        )

    def _solve(
        self,
        problem,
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
        """One fit of ``problem`` at the reading covariance Sigma_as from x0, the fixed
        parameters held at g0 (least squares when ``plain``, even with a robust loss):
        (problem fitted, ev, x, rows, excluded, iterations, converged). With ``check``,
        ``fix="auto"`` chooses the problem fitted and its rank is checked."""
        ev = self._evaluator(problem, q, Sigma_as, weights, g0)
        red0 = ev(x0)
        rows = np.flatnonzero(red0.converged)
        excluded = [ids[i] for i in np.flatnonzero(~red0.converged)]
        if excluded and not quiet:
            warnings.warn(
                f"{len(excluded)} pose(s) excluded, their transforms did not converge: "
                f"{', '.join(excluded[:20])}",
                ExcludedPosesWarning,
                stacklevel=3,
            )
        if len(rows) == 0:
            raise CalibrationError("no pose's transforms converged at the starting geometry")
        if check and (problem.auto or self.check_rank):
            # the SVD of the poses' H only where their information does not settle it
            certain = _surely_full_rank(problem, ev, x0, rows)
            H = None if certain else red0.H if len(rows) == len(q) else red0.H[rows]
            if problem.auto:
                dep = set() if certain else set(problem.dependent(H))
                kept = [n for n in problem.names if n not in dep]
                if not kept:
                    raise CalibrationError('fix="auto" leaves no free parameter')
                problem = problem.with_free(kept)
                ev.set_free(problem.free)
                x0 = g0[problem.free]
            if self.check_rank and not certain:
                problem.check_identifiable(H)
        if self.robust and not plain:
            x, iterations, ok = self._robust_fit(problem, ev, x0, rows)
        else:
            x, iterations, ok = self._optimize(self._graph(problem, ev, rows, None, None), x0)
        return problem, ev, x, rows, excluded, iterations, ok

    def _fit_noise(self, q, ids, weights, g0) -> CalibrationResult:
        """Iterative variance-component estimation (``noise.estimate_components``): a
        least-squares start at the configured noise (with the rank checks; with a robust
        loss then the robust fit at the residuals' median scale), least-squares fits of the
        inliers at each noise iterate, warm-started; the result is the fit (robust when
        asked) of all poses at the estimated noise."""
        problem = self.problem
        S0 = problem.Sigma_as
        groups, E = group_masks(problem.model, S0)
        problem, ev, x, rows, excluded, its, ok = self._solve(
            problem, q, ids, S0, weights, g0[problem.free], g0, check=True, plain=True
        )
        e0 = ev.residuals(x, rows)
        if self.robust:  # robust start at the robust scale of the configured noise (a noise
            # configured 10x off down-weights every pose: IRLS then crawls for hundreds of steps)
            s = np.clip(robust_scale(e0, problem.model.redundancy), *FACTOR_RANGE)
            ev = self._evaluator(problem, q, s * S0, weights, g0)
            x, it_r, _ = self._robust_fit(problem, ev, x, rows, warm=True)
            its += it_r
            e0 = ev.residuals(x, rows) * np.sqrt(s)  # whitened at the configured noise
        state = dict(x=x, iterations=its)

        def fit(factor: np.ndarray, use: np.ndarray | None) -> ComponentFit:
            ev = self._evaluator(problem, q, scaled(S0, E, factor), weights, g0)
            used = rows if use is None else rows[use]
            x, its, _ = self._optimize(self._graph(problem, ev, used, None, None), state["x"])
            state.update(x=x, iterations=state["iterations"] + its)
            stats = self._component_statistics(problem, ev, x, used)
            return ComponentFit(stats, ev.residuals(x, rows))

        noise = estimate_components(
            fit,
            e0,
            S0,
            E,
            groups,
            problem.model.redundancy,
            robust=bool(self.robust),
            pose_ids=ids[rows],
            tol=self.noise_tol,
            max_iter=self.noise_max_iter,
        )
        noise.warn()
        # the result: all poses at the estimated noise, from the last (inliers') fit
        ev = self._evaluator(problem, q, scaled(S0, E, noise.factor), weights, g0)
        if self.robust:  # warm: no least-squares stage through the outliers
            x, its, ok = self._robust_fit(problem, ev, state["x"], rows, warm=True)
        else:
            x, its, ok = self._optimize(self._graph(problem, ev, rows, None, None), state["x"])
        iterations = state["iterations"] + its
        return self._result(problem, ev, x, rows, excluded, iterations, ok, ids, noise=noise)

    def _component_statistics(self, problem, ev, x, rows):
        """The variance-component statistics of a least-squares fit of ``rows`` at x."""
        m = problem.model
        red = ev(x)
        P = pose_projectors(m, red.p[rows], red.q_a_fit[rows], red.q_c[rows], ev.g(x), ev.W)
        _, J = ev.whitened(x, rows)
        info = J.T @ J
        prior = problem.prior_information()
        if prior is not None:
            info = info + prior
        J = J.reshape(len(rows), m.n_q, len(problem.names))
        E = group_masks(m, ev.Sigma_as)[1]
        return component_statistics(P, ev.residuals(x, rows), J, info, E)

    def _result(
        self,
        problem,
        ev,
        x,
        rows,
        excluded,
        iterations,
        ok,
        ids,
        noise: NoiseEstimate | None = None,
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
        # the information sum_k H^T M_as H of eq. 19 (IRLS weights in), one syrk: as accurate
        # as R^T R from a QR of the stacked J and 6-7x cheaper (hexapod 1e4: 0.019 / 0.136 s)
        info = ev.normal_equations(x, rows, sqrt_w)[0].copy()  # the kept one is read-only
        prior_chi2, n_prior = 0.0, 0
        parts = problem.prior_parts()
        if parts is not None:
            pos, mean, cov = parts
            info[np.ix_(pos, pos)] += np.linalg.inv(cov)
            d = x[pos] - mean
            prior_chi2, n_prior = float(d @ np.linalg.solve(cov, d)), len(pos)
        dof = len(rows) * problem.model.redundancy + n_prior - len(problem.names)
        return CalibrationResult(
            problem=problem,
            g=ev.g(x),
            information=info,
            residuals=e,
            dof=dof,
            iterations=iterations,
            converged=ok,
            method=f"batch ({'Levenberg-Marquardt' if self.optimizer == 'lm' else 'Gauss-Newton'})",
            weights=weights,
            excluded=excluded,
            pose_ids=ids[rows],
            prior_chi2=prior_chi2,
            q=ev.q[rows],
            noise=noise,
            pose_weights=None if ev.weights is None else ev.weights[rows],
            auto_fixed=[n for n in self.problem.names if n not in problem.names],
            Sigma_as=ev.Sigma_as,
            settings=self.settings,
        )


def calibrate(model: Mechanism | Problem, q: np.ndarray, **options) -> CalibrationResult:
    """Shortcut: ``Calibrator(model, **options).fit(q)``."""
    return Calibrator(model, **options).fit(q)


__all__ = [
    "Calibrator",
    "CalibrationError",
    "RankDeficientError",
    "Prior",
    "Problem",
    "calibrate",
]
