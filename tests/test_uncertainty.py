"""Uncertainty beyond the linear covariance: parametric bootstrap and profile likelihood
against the linear std, the profile ends against their definition, and the bootstrap the
same on processes as in this one."""

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.parallel import Runner
from redcal.estimation.simulate import simulate
from redcal.estimation.uncertainty import bootstrap, profile
from scipy import stats

from .conftest import scenario


@pytest.fixture(scope="module")
def fitted(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=1)
    cal = Calibrator(tetra, fix=["l_post"], Sigma_as=S)
    return cal, cal.fit(q), q


def test_linear_bootstrap_and_profile_agree_on_tetra2dof(fitted):
    """The issue's claim at the spec's noise, l_post fixed: within 10%. 400 replicates: the
    sampling error of a bootstrap std is then 1/sqrt(2 * 399) = 3.5%."""
    cal, r, q = fitted
    b = bootstrap(cal, r, n_boot=400, seed=3)
    p = profile(cal, r, q)
    assert b.failed == 0 and b.n == 400
    assert np.all(np.abs(b.ratio - 1) < 0.10), b.ratio
    assert np.all(np.abs(p.ratio - 1) < 0.10), p.ratio
    assert not b.disagree and not p.disagree
    # bias small against the std, percentile intervals around the estimate
    assert np.all(np.abs(b.bias) < 0.2 * b.std)
    assert np.all((b.lower < b.estimate) & (b.estimate < b.upper))
    d = b.to_dict()
    assert d["method"] == "bootstrap" and len(d["parameters"]) == len(r.names)


def test_profile_ends_are_where_the_profile_chi2_rises_by_the_quantile(fitted, tetra):
    cal, r, q = fitted
    p = profile(cal, r, q)
    crit = stats.chi2.ppf(0.95, 1)
    j = r.names.index("off_qx")
    others = [n for n in r.names if n != "off_qx"]
    for end in (p.lower[j], p.upper[j]):
        g0 = r.g.copy()
        g0[tetra.index(["off_qx"])] = end
        fit = Calibrator(tetra, free=others, Sigma_as=cal.Sigma_as, g0=g0).fit(q)
        assert fit.chi2 - r.chi2 == pytest.approx(crit, abs=1e-3)


def test_bootstrap_on_processes_equals_serial(fitted):
    cal, r, _ = fitted
    a = bootstrap(cal, r, n_boot=4, seed=5)
    b = bootstrap(cal, r, n_boot=4, seed=5, runner=Runner(workers=2, warm=["tetra2dof"]))
    assert np.allclose(a.cov, b.cov, rtol=1e-12, atol=0)
    assert np.allclose(a.bias, b.bias, rtol=1e-12, atol=1e-300)


def test_bad_uncertainty_requests(fitted, tetra):
    cal, r, q = fitted
    with pytest.raises(ValueError, match="at least 2 replicates"):
        bootstrap(cal, r, n_boot=1)
    robust = Calibrator(tetra, fix=["l_post"], Sigma_as=cal.Sigma_as, robust="huber")
    with pytest.raises(ValueError, match="least-squares fit"):
        profile(robust, robust.fit(q), q)


def test_uncertainty_round_trips_in_the_result(fitted):
    from redcal.estimation.results import CalibrationResult

    cal, r, q = fitted
    b = bootstrap(cal, r, n_boot=3, seed=1)
    r.uncertainty = b.to_dict()
    back = CalibrationResult.from_dict(r.to_dict())
    assert back.uncertainty["parameters"][0]["std"] == pytest.approx(b.std[0])
    r.uncertainty = None


@pytest.mark.slow
def test_hexapod_uncertainty_study_smoke(tmp_path):
    from redcal.studies import uncertainty

    out = tmp_path / "u"
    assert uncertainty.main(["--trials", "3", "--boot", "45", "--workers", "1", "--quiet",
                             "--out", str(out)]) == 0  # fmt: skip
    s = __import__("json").loads((out / "summary.json").read_text())
    assert s["n_free"] == 39 and s["converged"] == 3
