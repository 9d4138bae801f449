"""Variance-component estimation of the reading noise (redcal.estimation.noise): redundancy
numbers against an independent dense formulation (finite differences of the ml fit), their
sum, and Monte Carlo coverage of the intervals with the parameter NEES after estimation."""

import json
import warnings

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.linalg import whitener
from redcal.estimation.montecarlo import datasets
from redcal.estimation.noise import (
    ComponentFit,
    ComponentStatistics,
    NoiseEstimate,
    component_statistics,
    estimate_components,
    group_masks,
    pose_projectors,
)
from redcal.estimation.redundancy import redundancy
from redcal.estimation.results import CalibrationResult
from redcal.estimation.simulate import grid, simulate
from redcal.estimation.transforms import reading_covariance
from scipy import stats

from .conftest import FREE_TETRA, scenario


def _pieces(model, q, g, S, free, prior=None):
    red = redundancy(model, q, g, S)
    W = whitener(S)
    P = pose_projectors(model, red.p, red.q_a_fit, red.q_c, g, W)
    J = np.einsum("ij,kjl->kil", W, red.H[:, :, free])
    info = J.reshape(-1, len(free)).T @ J.reshape(-1, len(free))
    if prior is not None:
        info = info + prior
    return red, W, P, J, info


def test_projector_contains_the_redundancy_matrix_and_sums_to_the_redundancy(tetra):
    g, S, q_a, q0 = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=3)
    free = tetra.index(FREE_TETRA)
    red, W, P, J, info = _pieces(tetra, q, g, S, free)
    # P_k is a projector of rank = redundancy, and J_k = W H_k (eq. 20) lies in its range
    assert np.allclose(P @ P, P, atol=1e-10)
    assert np.allclose(np.trace(P, axis1=1, axis2=2), tetra.redundancy, atol=1e-10)
    assert np.max(np.abs(P @ J - J)) < 1e-8 * np.max(np.abs(J))
    E = group_masks(tetra, S)[1]
    e = red.delta_q @ W.T
    st = component_statistics(P, e, J, info, E)
    K, n = len(q), len(free)
    assert st.r.sum() == pytest.approx(K * tetra.redundancy - n, abs=1e-8)
    # with a prior: sum r_g = K r - n + tr(N^-1 prior)
    prior = np.diag(tetra.tolerances[free] ** -2.0)
    _, _, _, _, info_p = _pieces(tetra, q, g, S, free, prior)
    st_p = component_statistics(P, e, J, info_p, E)
    extra = np.trace(np.linalg.solve(info_p, prior))
    assert st_p.r.sum() == pytest.approx(K * tetra.redundancy - n + extra, abs=1e-8)


def test_redundancy_numbers_and_helmert_matrix_equal_the_dense_joint_problem(tetra):
    """Independent formulation: each pose's residual projector from central finite
    differences of the ml fit's residual by the readings (dDelta_q/dq = -W^-1 P W), the
    dense (K n_q)^2 projector R = blockdiag(P_k) - J N^-1 J^T, and its traces. At
    noise-free readings (at noisy ones the two differ by residual x curvature, ~1e-5 here)."""
    g, S, q_a, q0 = scenario(tetra)
    q = q0[::3]
    free = tetra.index(FREE_TETRA)
    red, W, P, J, info = _pieces(tetra, q, g, S, free)
    K, n_q = q.shape
    P_fd = np.zeros((K, n_q, n_q))
    Winv = np.linalg.inv(W)
    for j in range(n_q):
        h = 1e-3  # mm: above the Newton tolerance, below the curvature
        d = np.zeros(n_q)
        d[j] = h
        dp = redundancy(tetra, q + d, g, S, jacobians=False).delta_q
        dm = redundancy(tetra, q - d, g, S, jacobians=False).delta_q
        P_fd[:, :, j] = (dp - dm) / (2 * h)  # dDelta_q / dq_j
    P_fd = -np.einsum("ij,kjl,lm->kim", W, P_fd, Winv)
    assert np.max(np.abs(P_fd - P)) < 1e-6
    Jd = J.reshape(-1, len(free))
    R = np.zeros((K * n_q, K * n_q))
    for k in range(K):
        R[k * n_q : (k + 1) * n_q, k * n_q : (k + 1) * n_q] = P_fd[k]
    R -= Jd @ np.linalg.solve(info, Jd.T)
    E = group_masks(tetra, S)[1]
    Ed = [np.diag(np.tile(m, K).astype(float)) for m in E]
    st = component_statistics(P, red.delta_q @ W.T, J, info, E)
    r_dense = np.array([np.trace(Eg @ R) for Eg in Ed])
    S_dense = np.array([[np.trace(Eg @ R @ Eh @ R) for Eh in Ed] for Eg in Ed])
    assert np.allclose(st.r, r_dense, rtol=1e-5)
    assert np.allclose(st.S, S_dense, rtol=1e-5)


def _coverage(model, fix, q_a, scale, trials, seed, base=1.0):
    """Configured noise ``base`` x the scenario's, true noise ``scale`` x that per group."""
    sc = model.scenario
    g = model.true_geometry()
    sa, ss = base * sc["sigma_a"], base * sc["sigma_s"]
    true = np.array([scale[0] * sa, scale[1] * ss])
    S = reading_covariance(model, *true)
    cal = Calibrator(model, fix=fix, sigma_a=sa, sigma_s=ss, estimate_noise=True)
    cover, nees, sig = [], [], []
    for d in datasets(model, q_a, g, S, trials, seed):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = cal.fit(d)
        ci = r.noise.ci
        cover.append((ci[:, 0] <= true) & (true <= ci[:, 1]))
        sig.append(r.noise.sigma / true)
        e = r.g[r.free] - g[r.free]
        nees.append(e @ r.information @ e)
    return np.mean(cover, axis=0), np.mean(sig, axis=0), np.mean(nees), len(r.free)


def test_noise_recovered_and_intervals_cover_monte_carlo(tetra):
    """Truth 2x the configured actuator noise and 0.5x the probe noise; 60 trials on the
    5 x 5 grid at a tenth of the scenario's noise (where tetra2dof is linear: at the
    scenario's noise with actuators at 2x, even the known-noise NEES is ~15 for 10
    parameters; see the slow test). Coverage within the 99.9% binomial band of 60 trials
    around 95%, sigma unbiased to 5%, parameter NEES after estimation in its band."""
    T = 60
    cover, ratio, nees, n = _coverage(
        tetra, ["l_post"], grid(tetra, 5), (2.0, 0.5), T, seed=11, base=0.1
    )
    lo = stats.binom.ppf(0.0005, T, 0.95) / T
    assert np.all(cover >= lo) and np.all(cover <= 1.0), cover
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    band = stats.chi2.ppf([0.0005, 0.9995], T * n) / T
    assert band[0] <= nees <= band[1], (nees, band)


@pytest.mark.slow
@pytest.mark.parametrize("base", [0.1, 1.0])
def test_noise_interval_coverage_200_trials(tetra, base):
    """The issue's claim at 200 trials on the 5 x 5 grid (actuators 2x, probes 0.5x): 95%
    intervals cover the true sigma of each group in 90-98% of the trials; the NEES band is
    asserted where the model is linear (base 0.1) and printed at the scenario's noise."""
    T = 200
    cover, ratio, nees, n = _coverage(
        tetra, ["l_post"], grid(tetra, 5), (2.0, 0.5), T, seed=2026, base=base
    )
    print(f"base {base}: coverage {cover}, sigma ratio {ratio}, NEES {nees:.2f} (n {n})")
    assert np.all((cover >= 0.90) & (cover <= 0.98)), cover
    assert np.all(np.abs(ratio - 1) < 0.03), ratio
    if base < 1:
        band = stats.chi2.ppf([0.025, 0.975], T * n) / T
        assert band[0] <= nees <= band[1], (nees, band)


def test_inseparable_groups_warn(planar):
    """planar2r on a 3 x 3 grid: 12 redundant readings for 6 parameters and two groups whose
    estimates correlate about -0.6: a group is left with few effective dof, which is said."""
    g, S, _, _ = scenario(planar)
    q = simulate(planar, grid(planar, 3), g, S, seed=1)
    sc = planar.scenario
    cal = Calibrator(planar, sigma_a=sc["sigma_a"], sigma_s=sc["sigma_s"], estimate_noise=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = cal.fit(q)
    said = [str(w.message) for w in caught]
    assert any(m.startswith("noise estimation: group") for m in said), said
    assert r.noise.problems
    assert "warning:" in r.summary()


def test_noise_result_round_trip_and_errors(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=2)
    sc = tetra.scenario
    r = Calibrator(
        tetra, fix=["l_post"], sigma_a=sc["sigma_a"], sigma_s=sc["sigma_s"], estimate_noise=True
    ).fit(q)
    assert r.noise.converged and r.noise.groups == ("actuators", "probes")
    # REML: the fit's chi2 equals its dof at the estimated noise
    assert r.chi2 == pytest.approx(r.dof, rel=1e-4)
    back = CalibrationResult.from_dict(r.to_dict())
    assert np.allclose(back.noise.sigma, r.noise.sigma)
    assert np.allclose(back.noise.ci, r.noise.ci)
    assert r.to_dict()["noise"]["groups"]["probes"]["configured"] == pytest.approx(sc["sigma_s"])
    with pytest.raises(ValueError, match="ml form"):
        Calibrator(tetra, fix=["l_post"], form="paper", estimate_noise=True)
    full = reading_covariance(tetra, 1e-4, 1e-5)
    full[0, 3] = full[3, 0] = 1e-12
    with pytest.raises(ValueError, match="correlations between the reading groups"):
        Calibrator(tetra, fix=["l_post"], Sigma_as=full, estimate_noise=True)


def _fake_fit(true, r, S=None, calls=None):
    """A callback whose statistics are their expectations in a problem with Helmert matrix S
    (default diag(r)) and true factors ``true``: q = S (true / factor) at the current factors,
    r_g = sum_h S_gh (the projector is idempotent). The VCE's bookkeeping without a fit."""
    true = np.asarray(true, float)
    S = np.diag(np.asarray(r, float)) if S is None else np.asarray(S, float)

    def fit(factor, use):
        if calls is not None:
            calls.append(factor.copy())
        st = ComponentStatistics(S @ (true / factor), S.sum(axis=1), S, np.zeros((4, 2)))
        return ComponentFit(st, np.zeros((4, 2)))

    return fit


@pytest.mark.parametrize(
    "true, r, S, held, reason",
    [
        ([4.0, 9.0], [50.0, 0.5], None, 1, "effective dof"),
        ([1e-9, 1.0], [50.0, 50.0], None, 0, "lower bound"),
        ([4.0, 1.0], None, [[40.0, 20.0], [20.0, 10.0]], 1, "not positive definite"),
    ],
)
def test_undetermined_component_is_held_and_the_others_estimated(true, r, S, held, reason):
    """One group the data cannot determine (too few effective dof, a factor that runs to
    zero, a singular Helmert matrix): held at the configured value (factor 1) and flagged,
    no interval; the other group still estimated, inside its own finite interval; the JSON
    has no non-finite number."""
    Sigma = np.diag([1e-2, 1e-4])
    E = np.eye(2, dtype=bool)
    calls = []
    est = estimate_components(
        _fake_fit(true, r, S, calls), np.zeros((4, 2)), Sigma, E, ("a", "b"), 1
    )
    assert est.converged and est.held.sum() == 1
    h = held
    assert est.held[h] and reason in est.held_reason[h]
    k = 1 - h
    assert est.factor[h] == 1.0 and est.sigma[h] == pytest.approx(np.sqrt(Sigma[h, h]))
    assert est.factor[k] == pytest.approx(true[k], rel=1e-6)
    lo, hi = est.ci[k]
    assert 0 < lo < est.sigma[k] < hi < np.inf
    assert np.all(np.isnan(est.ci[h]))
    d = est.to_dict()
    assert d["groups"]["ab"[h]]["ci"] is None and d["groups"]["ab"[h]]["held"]
    json.dumps(d, allow_nan=False)  # raises on NaN or inf
    back = NoiseEstimate.from_dict(d)
    assert list(back.held) == list(est.held) and back.held_reason == est.held_reason
    assert any(p.startswith(f"group {'ab'[h]}: held at the configured sigma") for p in est.problems)
    assert len(calls) < 10  # holding does not stall the iteration


@pytest.mark.slow
def test_realdata_campaign_noise_intervals_cover_200_trials():
    """The realdata study's simulation (tetra2dof, actuators 2x and probes 0.5x the configured
    noise, 5% gross outliers, Huber + noise estimation): over 200 campaigns each group's 95%
    interval covers the true sigma at the nominal rate (99.9% binomial band), nothing is
    held, and the fits take tens of optimizer iterations. (300 campaigns, `redcal study
    realdata --coverage 300`: 0.957 and 0.953.)"""
    from redcal.estimation.parallel import trial_seeds
    from redcal.studies import realdata

    T = 200
    tasks = [dict(seed=s, poses=60, held_out=1) for s in trial_seeds(2026, T)]
    cov = realdata.coverage([realdata.noise_trial(t) for t in tasks])
    band = stats.binom.ppf([0.0005, 0.9995], T, 0.95) / T
    print(cov)
    for g in ("actuators", "probes"):
        assert band[0] <= cov["covered"][g] <= band[1], cov
        assert cov["held"][g] == 0.0 and abs(cov["ratio"][g] - 1) < 0.03, cov
    assert cov["median_iterations"] < 100, cov
