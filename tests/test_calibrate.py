"""The GTSAM estimator: noise-free truth, the reference Gauss-Newton, per-pose versus block
factors, priors, rank deficiency, robust losses, and bad input."""

import gtsam
import numpy as np
import pytest
from redcal.estimation import factors
from redcal.estimation.calibrate import Calibrator, Prior, RankDeficientError, robust_weight
from redcal.estimation.checks.reference import gauss_newton
from redcal.estimation.simulate import random_settings, simulate

from .conftest import FIX, rel, scenario


def test_noise_free_truth_recovered_and_equal_to_reference(model):
    g, S, q_a, q0 = scenario(model)
    fix = FIX[model.name]
    fit = Calibrator(model, fix=fix, Sigma_as=S).fit(q0)
    assert fit.converged
    assert rel(fit.g, g) < 1e-8
    ref = gauss_newton(model, q0, S, free=[n for n in model.default_names if n not in fix])
    assert rel(fit.g, ref.g) < 1e-8
    assert fit.chi2 < 1e-6


def test_noisy_estimate_equals_reference_gauss_newton(model):
    g, S, q_a, _ = scenario(model)
    q = simulate(model, q_a, g, S, seed=11)
    fix = FIX[model.name]
    fit = Calibrator(model, fix=fix, Sigma_as=S, optimizer="gn").fit(q)
    ref = gauss_newton(model, q, S, free=fit.names)
    assert np.abs((fit.g - ref.g)[fit.free] / fit.bse.to_numpy()).max() < 1e-5
    assert rel(fit.covariance, ref.covariance) < 1e-6
    assert abs(fit.chi2 - ref.chi2) < 1e-6 * ref.chi2
    assert np.all(np.abs((fit.g - g)[fit.free]) / fit.bse.to_numpy() < 4.5)


def test_block_factor_is_the_sum_of_its_pose_factors(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=12)
    cal = Calibrator(tetra, fix=["l_post"], Sigma_as=S)
    ev = factors.PoseEvaluator(tetra, q, S, cal.free, tetra.nominal)
    key = gtsam.symbol("g", 0)
    x = tetra.nominal[cal.free] + 1e-3
    values = gtsam.Values()
    values.insert(key, x)
    per_pose, block = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    for k in range(len(q)):
        per_pose.add(factors.pose_factor(ev, k, key))
    block.add(factors.block_factor(ev, np.arange(len(q)), key))
    assert abs(per_pose.error(values) - block.error(values)) < 1e-10 * block.error(values)
    Ja, ba = per_pose.linearize(values).jacobian()
    Jb, bb = block.linearize(values).jacobian()
    assert rel(Ja.T @ Ja, Jb.T @ Jb) < 1e-10 and rel(Ja.T @ ba, Jb.T @ bb) < 1e-10
    a = Calibrator(tetra, fix=["l_post"], Sigma_as=S, factors="pose").fit(q)
    b = Calibrator(tetra, fix=["l_post"], Sigma_as=S, factors="block", block_size=7).fit(q)
    assert np.abs((a.g - b.g)[a.free] / a.bse.to_numpy()).max() < 1e-6
    assert rel(a.covariance, b.covariance) < 1e-8


def test_full_covariance_noise_model(tetra):
    g, _, q_a, q0 = scenario(tetra)
    A = np.random.default_rng(3).standard_normal((5, 5)) * 1e-5
    S = A @ A.T + np.diag([5e-5**2] * 2 + [2e-5**2] * 3)  # correlated readings
    q = simulate(tetra, q_a, g, S, seed=13)
    a = Calibrator(tetra, fix=["l_post"], Sigma_as=S, factors="pose").fit(q)
    b = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    assert np.abs((a.g - b.g)[a.free] / a.bse.to_numpy()).max() < 1e-6
    assert rel(a.covariance, b.covariance) < 1e-8


def test_rank_deficiency_named_and_prior_covers_it(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=14)
    with pytest.raises(RankDeficientError) as err:
        Calibrator(tetra, Sigma_as=S).fit(q)
    msg = str(err.value)
    assert "l_post" in msg and "h_apex" in msg and "a_base" in msg and 'fix=["l_post"]' in msg
    assert err.value.dependent == ["l_post"] and "--fix" not in msg  # Python terms, not flags
    assert "Indeterminant" not in msg
    # a tolerance prior: every parameter free, l_post pulled to nominal, its std shows it
    fit = Calibrator(tetra, Sigma_as=S, prior="tolerances").fit(q)
    std = fit.bse
    tol = tetra.tolerances[tetra.index(["l_post", "h_apex", "a_base"])]
    assert 0.3 * tol[0] < std["l_post"] <= tol[0]
    assert std["x_apex"] < 0.2 * tetra.tolerances[3]  # identifiable ones are not prior-limited
    # without a prior on the null direction it fails; a prior on l_post alone suffices
    p = Prior(["l_post"], np.array([100.0]), np.array([[0.1**2]]))
    assert Calibrator(tetra, Sigma_as=S, prior=p).fit(q).converged


def test_prior_of_wrong_size_and_bad_covariances_are_clear_errors(tetra):
    with pytest.raises(ValueError, match="positive definite"):
        Calibrator(tetra, Sigma_as=np.zeros((5, 5)))
    with pytest.raises(ValueError, match="sigma_a must be a positive"):
        Calibrator(tetra, sigma_a=0.0)
    with pytest.raises(ValueError, match="sigma_s must be a positive"):
        Calibrator(tetra, sigma_s=-1e-5)
    with pytest.raises(ValueError, match="must be 5 x 5"):
        Calibrator(tetra, Sigma_as=np.eye(4))
    from redcal.estimation.io import InputError, read_prior

    bad = {"names": ["l_post", "a_base"], "mean": [100.0], "covariance": [[1.0]]}
    import json
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(bad, f)
    with pytest.raises(InputError, match="wrong size"):
        read_prior(f.name, tetra)


def test_non_converging_pose_excluded_with_a_warning(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=15)
    q[7, 2:] += [400.0, -300.0, 900.0]
    with pytest.warns(UserWarning, match=r"excluded.*: p7"):
        fit = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q, [f"p{i}" for i in range(len(q))])
    assert fit.excluded == ["p7"] and len(fit.residuals) == len(q) - 1
    clean = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(np.delete(q, 7, axis=0))
    assert rel(fit.g, clean.g) < 1e-12


def test_robust_weights_match_gtsam_m_estimators():
    r = np.array([0.0, 0.5, 1.0, 2.0, 3.5, 10.0])
    me = gtsam.noiseModel.mEstimator
    for loss, make in (("huber", me.Huber), ("cauchy", me.Cauchy), ("tukey", me.Tukey)):
        ref = [make.Create(2.5).weight(v) for v in r]
        assert np.allclose(robust_weight(loss, 2.5, r), ref, rtol=1e-12, atol=1e-15), loss


@pytest.mark.parametrize("loss", ["huber", "cauchy", "tukey"])
def test_robust_estimate_survives_gross_errors(tetra, loss):
    g, S, _, _ = scenario(tetra)
    q_a = random_settings(tetra, 60, seed=4)
    q = simulate(tetra, q_a, g, S, seed=16)
    clean = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    bad = q.copy()
    rng = np.random.default_rng(5)
    rows = rng.choice(len(q), size=6, replace=False)  # 10% of the poses
    sigma = np.sqrt(np.diag(S))
    bad[rows] += 100 * sigma * rng.choice([-1, 1], size=(6, 5))
    plain = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(bad)
    z_plain = np.abs((plain.g - clean.g)[clean.free]) / clean.bse.to_numpy()
    assert z_plain.max() > 3
    for layout in ("block", "pose"):
        fit = Calibrator(tetra, fix=["l_post"], Sigma_as=S, robust=loss, factors=layout).fit(bad)
        z = np.abs((fit.g - clean.g)[clean.free]) / clean.bse.to_numpy()
        assert z.max() < 3, (layout, z.max())
        assert set(map(int, fit.downweighted)) >= set(rows.tolist()), layout


def test_converges_from_a_distant_start(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=17)
    near = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    far = tetra.nominal.copy()
    far[tetra.index(["a_base", "z_push_x", "off_qx"])] += [-5.0, 2.0, 1.0]
    fit = Calibrator(tetra, fix=["l_post"], Sigma_as=S, g0=far).fit(q)
    assert np.abs((fit.g - near.g)[near.free] / near.bse.to_numpy()).max() < 1e-4


def test_a_non_finite_fit_is_no_result(tetra):
    """An estimate, std or chi-square that is not finite is refused (CalibrationError: exit 1
    on the command line), never printed as a converged fit."""
    import dataclasses

    from redcal.estimation.errors import CalibrationError
    from redcal.estimation.transforms import reading_covariance

    S = reading_covariance(tetra, 5e-5, 2e-5)
    q = simulate(tetra, random_settings(tetra, 30, seed=3), tetra.true_geometry(), S, seed=4)
    fit = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    assert fit.check_finite() is fit
    info = fit.information.copy()
    info[0, 0] = np.inf
    for bad in (
        dataclasses.replace(fit, information=info),
        dataclasses.replace(fit, g=np.where(np.arange(len(fit.g)) == 1, np.nan, fit.g)),
        dataclasses.replace(fit, residuals=fit.residuals * 1e200),
    ):
        with pytest.raises(CalibrationError, match="not finite"):
            bad.check_finite()
