"""Chi-square and normal quantiles and tail probabilities without scipy.stats, which costs a
command ~0.6-1 s of start-up: the quantiles from the scipy.special functions that scipy.stats
evaluates them with (``chi2._ppf``, ``chi2._isf``), the normal quantile from the standard
library and the chi-square tail by hand, so that a result's summary (its p-value and
intervals) imports no scipy at all (scipy.special and the array-API layer it loads: ~0.2 s)."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np


def chi2_ppf(q: float | np.ndarray, df: float | np.ndarray) -> np.ndarray:
    """Quantile of the chi-square distribution with ``df`` degrees of freedom (nan where
    df <= 0 or q is outside [0, 1]), as ``scipy.stats.chi2.ppf``."""
    from scipy import special  # imported where a quantile is asked for (~0.07 s)

    q, df = np.broadcast_arrays(np.asarray(q, float), np.asarray(df, float))
    with np.errstate(invalid="ignore"):
        out = 2.0 * special.gammaincinv(df / 2.0, q)
    return np.where((df > 0) & (q >= 0) & (q <= 1), out, np.nan)[()]


def chi2_isf(q: float | np.ndarray, df: float | np.ndarray) -> np.ndarray:
    """The x with P(X > x) = q (nan where df <= 0 or q is outside [0, 1]), as
    ``scipy.stats.chi2.isf``: accurate for small tails, where 1 - q would lose digits."""
    from scipy import special  # imported where a quantile is asked for (~0.07 s)

    q, df = np.broadcast_arrays(np.asarray(q, float), np.asarray(df, float))
    with np.errstate(invalid="ignore"):
        out = 2.0 * special.gammainccinv(df / 2.0, q)
    return np.where((df > 0) & (q >= 0) & (q <= 1), out, np.nan)[()]


def chi2_sf(x: float | np.ndarray, df: float | np.ndarray) -> np.ndarray:
    """Upper tail P(X > x) of the chi-square distribution (nan where df <= 0), as
    ``scipy.stats.chi2.sf``: Q(df/2, x/2), the regularised upper incomplete gamma function
    (``_gamma_q``), by hand, so that a result's p-value imports no scipy.special (~0.2 s of a
    command's start-up with the array-API layer it loads)."""
    x, df = np.broadcast_arrays(np.asarray(x, float), np.asarray(df, float))
    pairs = zip(x.ravel().tolist(), df.ravel().tolist(), strict=True)
    out = [_gamma_q(d / 2.0, max(v, 0.0) / 2.0) if d > 0 else math.nan for v, d in pairs]
    return np.array(out, float).reshape(x.shape)[()]


def _gamma_q(a: float, x: float) -> float:
    """Q(a, x) = Gamma(a, x) / Gamma(a) for a > 0, x >= 0 (nan for a nan x): the series of
    P = 1 - Q below x = a + 1, the continued fraction of Q (modified Lentz) above (Numerical
    Recipes, 3rd ed., 6.2). Both scale by D = x^a e^-x / Gamma(a), from lgamma for a < 10
    and for larger a as sqrt(a / 2 pi) exp(-a phi(x / a) - S(a)), phi(t) = t - 1 - log t by
    log1p and S the Stirling series of lgamma: no cancellation of terms ~a log x, so that a
    large a keeps ~1e-14 relative. Against mpmath (40 digits) on 2700 points, a from 3e-4
    to 3e4: within 1.4e-12 relative (scipy's ``gammaincc``: 8.8e-12), the worst where a is
    below 0.01 and Q small (1 - P cancels); chi-square tests have a = dof / 2 >= 1/2."""
    if math.isnan(x):
        return math.nan
    if x == 0.0:
        return 1.0
    if math.isinf(x) or math.isinf(a):
        return 0.0 if math.isinf(x) else 1.0
    if a < 10.0:
        log_d = a * math.log(x) - x - math.lgamma(a)
    else:
        t1 = x / a - 1.0
        inv2 = 1.0 / (a * a)  # S(a) = 1/12a - 1/360a^3 + 1/1260a^5 - 1/1680a^7 + 1/1188a^9
        stirling = (
            1 / 12 - inv2 * (1 / 360 - inv2 * (1 / 1260 - inv2 * (1 / 1680 - inv2 / 1188)))
        ) / a
        log_d = -a * (t1 - math.log1p(t1)) - stirling + 0.5 * math.log(a / (2.0 * math.pi))
    if log_d < -745.0:  # D underflows: Q is 0 or 1 to double precision
        return 1.0 if x < a else 0.0
    d = math.exp(log_d)
    eps = 1e-16
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        while abs(term) > abs(total) * eps:
            n += 1.0
            term *= x / n
            total += term
        return 1.0 - d * total
    tiny = 1e-300
    b = x + 1.0 - a
    c, dd = 1.0 / tiny, 1.0 / b
    h = dd
    i = 0
    while True:
        i += 1
        an = -i * (i - a)
        b += 2.0
        dd = an * dd + b
        dd = tiny if abs(dd) < tiny else dd
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        dd = 1.0 / dd
        step = dd * c
        h *= step
        if abs(step - 1.0) <= eps:
            return d * h


def norm_ppf(q: float | np.ndarray) -> np.ndarray:
    """Quantile of the standard normal distribution, as ``scipy.stats.norm.ppf`` (-inf at 0,
    inf at 1, nan outside [0, 1]): the standard library's ``NormalDist.inv_cdf`` (Wichura's
    AS241, ~1e-16 relative), so that a result's confidence intervals import no scipy."""
    inv = NormalDist().inv_cdf

    def one(p: float) -> float:
        if 0.0 < p < 1.0:
            return inv(p)
        return -math.inf if p == 0.0 else math.inf if p == 1.0 else math.nan

    q = np.asarray(q, float)
    return np.array([one(p) for p in q.ravel().tolist()]).reshape(q.shape)[()]
