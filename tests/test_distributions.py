"""The scipy.special quantiles agree with scipy.stats, edges included."""

import numpy as np
import pytest
from redcal.estimation.distributions import chi2_ppf, chi2_sf, norm_ppf
from scipy import stats

Q = np.array([0.0, 1e-12, 0.025, 0.05, 0.5, 0.95, 0.975, 0.999, 1 - 1e-12, 1.0, -0.1, 1.1, np.nan])
DF = np.array([0.0, 1e-3, 0.5, 1, 2, 3, 7, 97, 1e4, -1.0, np.nan])
X = np.array([-1.0, 0.0, 1e-9, 0.5, 3.84, 100.0, 1e5, np.inf, np.nan])


def test_chi2_ppf_is_scipy_stats():
    q, df = np.meshgrid(Q, DF)
    np.testing.assert_allclose(chi2_ppf(q, df), stats.chi2.ppf(q, df), rtol=1e-12, atol=0)


def test_chi2_sf_is_scipy_stats():
    x, df = np.meshgrid(X, DF)
    np.testing.assert_allclose(chi2_sf(x, df), stats.chi2.sf(x, df), rtol=1e-12, atol=0)


def test_norm_ppf_is_scipy_stats():
    np.testing.assert_allclose(norm_ppf(Q), stats.norm.ppf(Q), rtol=1e-12, atol=0)


def test_scalars_in_scalars_out():
    assert chi2_ppf(0.95, 3) == pytest.approx(7.814727903251178)
    assert isinstance(float(chi2_sf(3.0, 2)), float) and np.ndim(chi2_sf(3.0, 2)) == 0
