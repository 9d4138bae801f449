"""Monte Carlo check of the linearised covariance: noisy datasets simulated at a known
geometry, fitted by the calibrator (or by Gauss-Newton on all datasets at once), and their
spread compared with the predicted (Cramer-Rao) std.

It sits above both the calibrator and the identifiability analysis (it uses the one to check
the other), so that neither of those imports the other's caller.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from redcal.estimation.calibrate import CalibrationError, Calibrator
from redcal.estimation.checks.batched import batched_gauss_newton
from redcal.estimation.errors import InputError, NonlinearityWarning
from redcal.estimation.identifiability import noise_covariance, practical
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.problem import Prior, Problem
from redcal.estimation.simulate import true_readings


def datasets(
    model: Mechanism,
    q_a: np.ndarray,
    g_true: np.ndarray,
    Sigma_as: np.ndarray,
    trials: int,
    seed: int,
) -> np.ndarray:
    """``trials`` noisy reading sets (trials, K, n_q) at settings q_a, from one seeded stream."""
    q = true_readings(model, q_a, g_true)
    L = np.linalg.cholesky(np.asarray(Sigma_as, float))
    rng = np.random.default_rng(seed)
    return q[None] + rng.standard_normal((trials, *q.shape)) @ L.T


def monte_carlo(
    model: Mechanism,
    q_a: np.ndarray,
    g_true: np.ndarray,
    Sigma_as: np.ndarray,
    names: Sequence[str],
    trials: int = 50,
    seed: int = 0,
    prior: str | None = None,
    method: str = "batched",
) -> tuple[np.ndarray, np.ndarray]:
    """Estimates (trials, n) of the parameters ``names`` from simulated noisy readings.

    Fixed parameters are held at their true values and the free ones start at nominal, so
    that only the noise and the nonlinearity of the model separate the estimate from the
    truth. ``method``: ``calibrator`` fits each dataset with redcal.estimation.calibrate.Calibrator
    (GTSAM LM, the production estimator); ``batched`` runs Gauss-Newton on all datasets at
    once (same estimator, eq. 19; 8x faster for 50 fits on tetra2dof's 25-pose grid).
    ``prior``: None or ``"tolerances"``. With the prior, each dataset also draws the prior
    mean around the truth (the prior is a pseudo-measurement), so that in the linear regime
    the spread of the estimates is the posterior covariance (J^T J + P)^-1. Returns the
    estimates and a mask of the fits that converged.
    """
    idx = model.index(list(names))
    g_true = np.asarray(g_true, float)
    g0 = g_true.copy()
    g0[idx] = model.nominal[idx]
    data = datasets(model, q_a, g_true, Sigma_as, trials, seed)
    means = None
    if prior == "tolerances":
        tol = model.tolerances[idx]
        means = g_true[idx] + tol * np.random.default_rng([seed, 1]).standard_normal(
            (trials, len(idx))
        )
    elif prior is not None:
        raise InputError(f"unknown prior {prior!r} for the Monte Carlo; use None or 'tolerances'")
    if method == "batched":
        p = None if means is None else (np.diag(model.tolerances[idx] ** -2.0), means)
        return batched_gauss_newton(model, data, Sigma_as, idx, g0, p)
    if method != "calibrator":
        raise InputError(f"unknown Monte Carlo method {method!r}; choose batched or calibrator")
    est = np.full((trials, len(idx)), np.nan)
    ok = np.zeros(trials, bool)
    problem = Problem(model, tuple(names), Sigma_as, g0=g0)
    for t in range(trials):
        pr = (
            None
            if means is None
            else Prior(list(names), means[t], np.diag(model.tolerances[idx] ** 2))
        )
        cal = Calibrator(problem.replace(prior=pr), check_rank=False)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = cal.fit(data[t])
        except CalibrationError:
            continue
        est[t], ok[t] = r.g[idx], r.converged and not r.excluded
    return est, ok


@dataclass
class NonlinearityCheck:
    """Linearised (Cramer-Rao) std against the Monte Carlo spread of the estimates."""

    names: tuple[str, ...]
    std_linear: np.ndarray
    std_mc: np.ndarray
    bias: np.ndarray  # mean estimate - truth
    trials: int
    converged: int
    band: tuple[float, float]

    @property
    def ratio(self) -> np.ndarray:
        return self.std_mc / self.std_linear

    @property
    def disagree(self) -> list[str]:
        """Parameters whose std ratio leaves the band, or whose bias exceeds half a std."""
        lo, hi = self.band
        r, b = self.ratio, np.abs(self.bias) / self.std_linear
        return [
            n
            for n, ri, bi in zip(self.names, r, b, strict=True)
            if not (lo <= ri <= hi) or bi > 0.5 or not np.isfinite(ri)
        ]

    @property
    def ok(self) -> bool:
        return not self.disagree and self.converged == self.trials

    @property
    def message(self) -> str:
        if self.ok:
            return (
                f"linearised covariance confirmed by {self.trials} Monte Carlo fits: std ratios "
                f"{self.ratio.min():.2f}-{self.ratio.max():.2f} within {self.band}"
            )
        parts = [
            f"{n} (std ratio {self.ratio[self.names.index(n)]:.2f}, bias "
            f"{self.bias[self.names.index(n)] / self.std_linear[self.names.index(n)]:+.2f} std)"
            for n in self.disagree
        ]
        fails = self.trials - self.converged
        return (
            "the linearised covariance is not to be trusted: Monte Carlo disagrees on "
            + (", ".join(parts) if parts else "no parameter")
            + (f"; {fails} of {self.trials} fits failed" if fails else "")
        )

    def to_dict(self) -> dict:
        clean = lambda a: [float(v) if np.isfinite(v) else None for v in a]  # noqa: E731
        return dict(
            parameters=list(self.names),
            std_linear=clean(self.std_linear),
            std_mc=clean(self.std_mc),
            ratio=clean(self.ratio),
            bias=clean(self.bias),
            trials=self.trials,
            converged=self.converged,
            band=list(self.band),
            ok=self.ok,
            message=self.message,
        )


def nonlinearity_check(
    model: Mechanism,
    q_a: np.ndarray,
    names: Sequence[str],
    g_true: np.ndarray | None = None,
    Sigma_as: np.ndarray | None = None,
    prior: str | None = None,
    trials: int = 50,
    seed: int = 0,
    band: tuple[float, float] = (0.7, 1.4),
    method: str = "calibrator",
) -> NonlinearityCheck:
    """Compare the linearised covariance (J^T J + prior)^-1 at the truth with a quick Monte
    Carlo on the same design, and warn when they disagree.

    The band (0.7, 1.4) on the std ratio suits about 50 trials: when the linear covariance
    is right, the sample std of 50 Gaussian draws leaves it with probability 1.1e-3 per
    parameter (chi-square with 49 dof). A bias beyond half a predicted std also counts as
    disagreement (probability 4e-4 per parameter for 50 trials); with 10 parameters about
    1.5% of checks of a linear problem warn. ``g_true`` defaults to the model's reference
    true geometry.
    """
    g_true = model.true_geometry() if g_true is None else np.asarray(g_true, float)
    Sigma_as = noise_covariance(model, Sigma_as)
    idx = model.index(list(names))
    info = np.diag(model.tolerances[idx] ** -2.0) if prior == "tolerances" else None
    lin = practical(model, q_a, g_true, Sigma_as, names, prior_information=info)
    est, ok = monte_carlo(model, q_a, g_true, Sigma_as, names, trials, seed, prior, method)
    good = est[ok]
    std_mc = good.std(axis=0, ddof=1) if len(good) > 1 else np.full(len(idx), np.nan)
    bias = good.mean(axis=0) - g_true[idx] if len(good) else np.full(len(idx), np.nan)
    check = NonlinearityCheck(tuple(lin.names), lin.std, std_mc, bias, trials, int(ok.sum()), band)
    if not check.ok:
        warnings.warn(check.message, NonlinearityWarning, stacklevel=2)
    return check
