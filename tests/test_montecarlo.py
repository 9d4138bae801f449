"""Monte Carlo on tetra2dof at the spec's noise (25-pose grid, l_post fixed): is the
predicted covariance the real one? For the ml form it must be; the paper form's is not."""

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.simulate import simulate
from scipy import stats

from .conftest import scenario

TRIALS = 250


def _monte_carlo(model, form, trials=TRIALS, seed=20000):
    g, S, q_a, _ = scenario(model)
    cal = Calibrator(model, fix=["l_post"], Sigma_as=S, form=form, g0=g)
    err, nees, chi2, std = [], [], [], []
    for t in range(trials):
        fit = cal.fit(simulate(model, q_a, g, S, seed=seed + t))
        d = (fit.g - g)[fit.free]
        err.append(d)
        nees.append(d @ fit.information @ d)
        chi2.append(fit.chi2)
        std.append(fit.bse.to_numpy())
    err = np.array(err)
    ratio = err.std(axis=0, ddof=1) / np.mean(std, axis=0)
    return np.mean(nees), np.mean(chi2), ratio, fit.dof, len(fit.free)


@pytest.fixture(scope="module")
def ml(tetra):
    return _monte_carlo(tetra, "ml")


def test_ml_nees_in_its_95_percent_band(ml):
    nees, _, _, _, n = ml
    lo, hi = stats.chi2.ppf([0.025, 0.975], TRIALS * n) / TRIALS
    assert lo <= nees <= hi, (nees, lo, hi)


def test_ml_std_ratios_near_one(ml):
    ratio = ml[2]
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio


def test_ml_chi2_matches_dof(ml):
    _, chi2, _, dof, _ = ml
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], TRIALS * dof) / TRIALS  # 99.9% band of the mean
    assert dof == 25 * 3 - 10 and lo <= chi2 <= hi, (chi2, dof)


def test_paper_form_covariance_is_too_small(tetra):
    """Eq. 12 takes q_a as exact: with 50 nm actuator noise its predicted std misses the
    actuator noise propagated through the kinematics, and its chi-square is inflated."""
    nees, chi2, ratio, dof, n = _monte_carlo(tetra, "paper", trials=60)
    assert nees > 3 * n and chi2 > 3 * dof
    assert np.median(ratio) > 2.0
