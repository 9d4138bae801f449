"""Chi-square and normal quantiles and tail probabilities, from the scipy.special functions that
scipy.stats evaluates them with (``chi2._ppf``, ``chi2._sf``), and the normal quantile from the
standard library: the same numbers without importing scipy.stats, which costs a command
~0.6-1 s of start-up (the normal quantile, which every result summary asks for, without
scipy.special's ~0.1 s either)."""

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
    ``scipy.stats.chi2.sf``."""
    from scipy import special  # imported where a quantile is asked for (~0.07 s)

    x, df = np.broadcast_arrays(np.asarray(x, float), np.asarray(df, float))
    with np.errstate(invalid="ignore"):
        out = special.chdtrc(df, np.maximum(x, 0.0))
    return np.where(df > 0, out, np.nan)[()]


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
