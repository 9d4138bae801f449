"""Uncertainty of a calibration beyond its linearised covariance.

Parametric bootstrap (B. Efron and R. Tibshirani, *An Introduction to the Bootstrap*,
Chapman & Hall 1993, ch. 6): readings resimulated at the estimate ĝ from the measured
actuator settings with the fit's (estimated) reading covariance, refitted from ĝ, B times;
the spread of the refits is the bootstrap covariance, their mean less ĝ the bias, their
percentiles the intervals. The replicates are independent seeded trials mapped over local
processes or a Dask cluster (redcal.estimation.parallel): the figures do not depend on where
they ran.

Profile likelihood (D. J. Venzon and S. H. Moolgavkar, "A method for computing
profile-likelihood-based confidence intervals", Applied Statistics 37, 1988): for each
parameter j, chi2_p(theta) = min over the others of chi2(g_j = theta, .); the interval is
{theta : chi2_p(theta) - chi2_min <= chi2_1(level)}, whose ends are found by Brent's method
on warm-started fits. It stays valid where the model is nonlinear in g. A prior enters with
its per-parameter (marginal) terms: exact for independent priors such as the tolerances.

Both compare their std with the linear one and flag parameters where the two disagree by
more than ``DISAGREE`` (20%).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import CalibrationError, InputError
from redcal.estimation.parallel import Runner, trial_seeds
from redcal.estimation.problem import Prior, Problem
from redcal.estimation.results import CalibrationResult
from redcal.estimation.simulate import true_readings
from scipy import optimize, stats

METHODS = ("linear", "bootstrap", "profile")
DISAGREE = 0.2  # relative std difference above which linear and the other method disagree


@dataclass
class Uncertainty:
    """Per-parameter std and intervals of one method next to the linear std."""

    method: str
    names: tuple[str, ...]
    estimate: np.ndarray
    std_linear: np.ndarray
    std: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    level: float
    n: int  # bootstrap replicates used, or profile fits
    failed: int = 0  # bootstrap replicates whose fit failed
    bias: np.ndarray | None = None
    cov: np.ndarray | None = None

    @property
    def ratio(self) -> np.ndarray:
        return self.std / self.std_linear

    @property
    def disagree(self) -> list[str]:
        r = self.ratio
        return [n for n, ri in zip(self.names, r, strict=True) if not abs(ri - 1) <= DISAGREE]

    def summary_lines(self) -> list[str]:
        unit = "replicates" if self.method == "bootstrap" else "fits"
        lines = [
            f"uncertainty by {self.method} ({self.n} {unit}"
            + (f", {self.failed} failed" if self.failed else "")
            + f"): {self.level:.0%} intervals",
            "parameter      std linear   std " + f"{self.method:<10}  ratio  interval",
        ]
        for i, n in enumerate(self.names):
            flag = "  <- disagree" if n in self.disagree else ""
            lines.append(
                f"{n:<14} {self.std_linear[i]:>10.3e}   {self.std[i]:>10.3e}  "
                f"{self.ratio[i]:>5.2f}  [{self.lower[i]:.10g}, {self.upper[i]:.10g}]{flag}"
            )
        if self.disagree:
            lines.append(
                f"warning: linear and {self.method} std disagree by more than "
                f"{DISAGREE:.0%} on {', '.join(self.disagree)}"
            )
        return lines

    def to_dict(self) -> dict:
        rows = []
        for i, n in enumerate(self.names):
            row = dict(
                parameter=n,
                estimate=float(self.estimate[i]),
                std_linear=float(self.std_linear[i]),
                std=float(self.std[i]),
                ratio=float(self.ratio[i]),
                lower=float(self.lower[i]),
                upper=float(self.upper[i]),
            )
            if self.bias is not None:
                row["bias"] = float(self.bias[i])
            rows.append(row)
        return dict(
            method=self.method,
            level=self.level,
            n=int(self.n),
            failed=int(self.failed),
            parameters=rows,
            disagree=self.disagree,
            covariance=None if self.cov is None else self.cov.tolist(),
        )


# bootstrap ---------------------------------------------------------------------------
def _bootstrap_trial(task: dict) -> np.ndarray | None:
    """One replicate: noise drawn from its seed onto the noise-free readings at ĝ, refit
    from ĝ; the free parameters' estimate, or None when the fit fails."""
    from redcal.estimation.models import load_model

    model = load_model(task["model"])
    rng = np.random.default_rng(task["seed"])
    q0, L, w = task["q0"], task["L"], task["weights"]
    noise = rng.standard_normal(q0.shape) @ L.T
    if w is not None:
        noise = noise / np.sqrt(w)[:, None]
    problem = Problem.from_dict(model, task["problem"])
    prior = problem.prior
    if prior is not None:  # the prior is a pseudo-measurement: its mean is redrawn too
        z = rng.standard_normal(len(prior.mean))
        mean = task["prior_center"] + np.linalg.cholesky(prior.cov) @ z
        problem = problem.replace(prior=Prior(list(prior.names), mean, prior.cov, prior.label))
    cal = Calibrator(problem, check_rank=False, **task["settings"])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = cal.fit(q0 + noise, weights=w)
    except (CalibrationError, ValueError):
        return None
    if not r.converged or r.excluded:
        return None
    return r.g[r.free]


def _refit(cal: Calibrator, result: CalibrationResult) -> tuple[Problem, dict]:
    """The problem that refits ``result``'s free parameters at its reading covariance (the
    estimated one after noise estimation), from its estimate; and ``cal``'s solver
    settings for it (no rank check, no noise estimation)."""
    problem = result.problem.replace(Sigma_as=result.Sigma_as, g0=result.g.copy())
    settings = {k: v for k, v in cal.settings.items() if k != "estimate_noise"}
    return problem, settings


def bootstrap(
    cal: Calibrator,
    result: CalibrationResult,
    n_boot: int = 200,
    seed: int = 0,
    runner: Runner | None = None,
    level: float = 0.95,
) -> Uncertainty:
    """Parametric bootstrap of ``result`` (fitted by ``cal``): ``n_boot`` replicates at ĝ
    from the result's actuator readings, with its reading covariance and pose weights."""
    if n_boot < 2:
        raise InputError(f"the bootstrap needs at least 2 replicates, got {n_boot}")
    if result.q is None:
        raise InputError("the bootstrap needs the result's readings (result.q)")
    model = result.model
    if model.spec is None:
        raise InputError(f"model {model.name} has no spec to rebuild it in worker processes")
    runner = Runner(workers=1) if runner is None else runner
    problem, settings = _refit(cal, result)
    q0 = true_readings(model, result.q[:, : model.n_a], result.g)
    prior_center = None
    if problem.prior is not None:
        prior_center = result.g[model.index(list(problem.prior.names))]
    base = dict(
        model=model.spec,
        q0=q0,
        L=np.linalg.cholesky(problem.Sigma_as),
        weights=result.pose_weights,
        problem=problem.to_dict(),
        settings=settings,
        prior_center=prior_center,
    )
    tasks = [dict(base, seed=s) for s in trial_seeds(seed, n_boot)]
    out = runner.map(_bootstrap_trial, tasks, desc="bootstrap")
    good = np.array([o for o in out if o is not None])
    est = result.g[result.free]
    if len(good) < 2:
        raise CalibrationError(f"only {len(good)} of {n_boot} bootstrap refits converged")
    a = 1 - level
    lo, hi = np.percentile(good, [100 * a / 2, 100 * (1 - a / 2)], axis=0)
    cov = np.cov(good, rowvar=False).reshape(len(est), len(est))
    return Uncertainty(
        method="bootstrap",
        names=tuple(result.names),
        estimate=est,
        std_linear=result.bse.to_numpy(),
        std=np.sqrt(np.diag(cov)),
        lower=lo,
        upper=hi,
        level=level,
        n=len(good),
        failed=n_boot - len(good),
        bias=good.mean(axis=0) - est,
        cov=cov,
    )


# profile likelihood ------------------------------------------------------------------
class _Profile:
    """chi2_p(theta) of one parameter, each fit warm-started from the nearest one done."""

    def __init__(self, problem, settings, result, q, weights, j):
        self.model, self.q, self.weights = result.model, q, weights
        self.j = int(result.free[j])
        self.problem = problem.with_free([n for i, n in enumerate(result.names) if i != j])
        self.settings = settings
        self.prior = problem.prior
        self.done: dict[float, np.ndarray] = {float(result.g[self.j]): result.g.copy()}
        self.fits = 0

    def prior_term(self, g: np.ndarray) -> float:
        """The prior's (marginal) term of the held parameter; the others' are in the fit."""
        if self.prior is None:
            return 0.0
        pn = list(self.prior.names)
        name = self.model.parameter_names[self.j]
        if name not in pn:
            return 0.0
        i = pn.index(name)
        return float((g[self.j] - self.prior.mean[i]) ** 2 / self.prior.cov[i, i])

    def __call__(self, theta: float) -> float:
        start = self.done[min(self.done, key=lambda t: abs(t - theta))].copy()
        start[self.j] = theta
        problem = self.problem.replace(g0=start)
        r = Calibrator(problem, check_rank=False, **self.settings).fit(self.q, weights=self.weights)
        self.fits += 1
        if not r.converged or r.excluded:
            raise CalibrationError(
                f"profile fit of {self.model.parameter_names[self.j]} at {theta:.9g} failed"
            )
        self.done[float(theta)] = r.g.copy()
        return r.chi2 + self.prior_term(r.g)


def profile(
    cal: Calibrator,
    result: CalibrationResult,
    q: np.ndarray,
    weights: np.ndarray | None = None,
    level: float = 0.95,
    max_expand: int = 8,
) -> Uncertainty:
    """Profile-likelihood intervals of every free parameter of ``result`` (fitted by ``cal``
    from readings q), at the result's reading covariance; std = interval width / (2 z)."""
    if cal.robust:
        raise InputError(
            "the profile likelihood needs a least-squares fit; with a robust loss use the bootstrap"
        )
    problem, settings = _refit(cal, result)
    q = np.asarray(q, float)
    base = Calibrator(problem, check_rank=False, **settings).fit(q, weights=weights)
    names = result.names
    chi2_min = base.chi2
    crit = stats.chi2.ppf(level, 1)
    est, std_lin = base.g[base.free], base.bse.to_numpy()
    lower, upper = np.empty(len(names)), np.empty(len(names))
    fits = 0
    for j in range(len(names)):
        prof = _Profile(problem, settings, base, q, weights, j)

        def f(theta, prof=prof):
            return prof(theta) - chi2_min - crit

        for side, out in ((+1, upper), (-1, lower)):
            step, a = 2.0 * std_lin[j], est[j]
            for _ in range(max_expand):
                b = est[j] + side * step
                if f(b) > 0:
                    break
                a, step = b, 2 * step
            else:
                raise CalibrationError(
                    f"profile of {names[j]}: chi2 did not rise by {crit:.2f} within "
                    f"{step / std_lin[j]:.0f} linear std"
                )
            out[j] = optimize.brentq(f, *sorted((a, b)), xtol=1e-4 * std_lin[j])
        fits += prof.fits
    z = stats.norm.ppf(1 - (1 - level) / 2)
    return Uncertainty(
        method="profile",
        names=tuple(names),
        estimate=est,
        std_linear=std_lin,
        std=(upper - lower) / (2 * z),
        lower=lower,
        upper=upper,
        level=level,
        n=fits,
    )
