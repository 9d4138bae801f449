"""The full joint problem (every pose's own unknowns and g) against the redundancy-matrix
estimator: issue 3, item 6.

The joint solvers use only f_c, f_s and their Jacobians (eq. 1-2), never the transforms'
Jacobians or H, so agreement with the Calibrator checks the whole chain eq. 11-20.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.checks.joint import (
    JointProblem,
    _MultiplierMethod,
    solve_joint_gtsam,
    solve_joint_scipy,
)
from redcal.estimation.mechanisms import get
from redcal.estimation.simulate import grid, simulate, true_readings
from redcal.estimation.transforms import reading_covariance

FIX = {"tetra2dof": ["l_post"], "planar2r": []}  # tetra2dof: rank 10/11 unless l_post fixed
CASES = [(name, form) for name in FIX for form in ("ml", "paper")]


def scenario(name: str, noise: bool = True):
    """The mechanism's reference experiment: its grid, true geometry and reading noise."""
    m = get(name)
    sc = m.scenario
    Sigma = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
    q_a = grid(m, sc["grid"])
    g_true = m.true_geometry()
    if noise:
        q = simulate(m, q_a, g_true, Sigma, seed=sc["seed"])
    else:
        q = true_readings(m, q_a, g_true)
    free = [n for n in m.default_names if n not in FIX[name]]
    return m, q, Sigma, free, g_true


@cache
def estimates(name: str, form: str):
    m, q, Sigma, free, _ = scenario(name)
    cal = Calibrator(m, fix=FIX[name], Sigma_as=Sigma, form=form).fit(q)
    return (
        m,
        m.index(free),
        cal,
        solve_joint_gtsam(m, q, Sigma, free, form=form),
        solve_joint_scipy(m, q, Sigma, free, form=form),
    )


@pytest.mark.parametrize("name,form", CASES)
def test_joint_estimates_equal_the_redundancy_estimate(name, form):
    """Calibrator, GTSAM joint and scipy joint: the same g to 1e-9 relative and 1e-4 std."""
    m, idx, cal, jg, js = estimates(name, form)
    std = cal.bse.to_numpy()
    assert np.all(std > 0)
    for label_a, a, label_b, b in (
        ("calibrator", cal.g, "gtsam", jg.g),
        ("calibrator", cal.g, "scipy", js.g),
        ("gtsam", jg.g, "scipy", js.g),
    ):
        rel = np.abs(a - b).max() / max(np.abs(a).max(), 1.0)
        in_std = np.abs((a - b)[idx] / std).max()
        assert rel < 1e-9, f"{name}/{form}: {label_a} vs {label_b} differ by {rel:.2e} relative"
        assert in_std < 1e-4, f"{name}/{form}: {label_a} vs {label_b} differ by {in_std:.2e} std"
    # fixed parameters untouched, and the estimate really moved from nominal
    fixed = np.setdiff1d(np.arange(len(m.parameters)), idx)
    assert np.array_equal(jg.g[fixed], m.nominal[fixed])
    assert np.array_equal(js.g[fixed], m.nominal[fixed])
    assert np.abs((jg.g - m.nominal)[idx] / std).max() > 10


@pytest.mark.parametrize("name,form", CASES)
def test_joint_objective_is_the_profile_likelihood(name, form):
    """At the optimum, the joint weighted sum of squares equals the Calibrator's chi2 of the
    discrepancies Delta_q (the poses eliminated), and the loop closures hold."""
    _, _, cal, jg, js = estimates(name, form)
    assert jg.converged and jg.violation < 1e-12
    assert js.violation < 1e-9
    assert abs(jg.chi2 - cal.chi2) < 1e-8 * cal.chi2
    assert abs(js.chi2 - cal.chi2) < 1e-6 * cal.chi2


@pytest.mark.parametrize("name", list(FIX))
def test_joint_marginal_covariance_equals_inverse_information(name):
    """g's marginal covariance from the joint graph (poses marginalised by GTSAM) equals
    (sum_k H_k^T M_as H_k)^-1 of the redundancy estimator."""
    _, _, cal, jg, _ = estimates(name, "ml")
    C_joint, C_red = jg.covariance, cal.covariance
    s_joint, s_red = np.sqrt(np.diag(C_joint)), np.sqrt(np.diag(C_red))
    np.testing.assert_allclose(s_joint, s_red, rtol=1e-6)
    np.testing.assert_allclose(C_joint / np.outer(s_joint, s_joint),
                               C_red / np.outer(s_red, s_red), atol=1e-6)  # fmt: skip


@pytest.mark.parametrize("solver", [solve_joint_gtsam, solve_joint_scipy])
def test_noise_free_joint_recovers_the_true_geometry(solver):
    """Noise-free readings: the joint problem alone (no Calibrator) returns the truth."""
    m, q, Sigma, free, g_true = scenario("tetra2dof", noise=False)
    res = solver(m, q, Sigma, free)
    assert np.abs(res.g - g_true).max() / np.abs(g_true).max() < 1e-9
    assert res.chi2 < 1e-6  # whitened: residuals of a few thousandths of a sigma at most


def _central_difference(fun, z: np.ndarray, h: float) -> np.ndarray:
    cols = []
    for j in range(z.size):
        d = np.zeros_like(z)
        d[j] = h
        cols.append((fun(z + d) - fun(z - d)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("name,form", CASES)
def test_joint_jacobians_match_finite_differences(name, form):
    """The joint problem's Jacobians (model blocks placed per pose) against central
    differences of its residuals, at a perturbed, infeasible point with noisy readings."""
    m, q, Sigma, free, _ = scenario(name)
    problem = JointProblem(m, q[:3], Sigma, free, form=form)
    X, g_free = problem.start()
    rng = np.random.default_rng(5)
    X = X + 1e-3 * rng.standard_normal(X.shape)
    g_free = g_free + 1e-2 * rng.standard_normal(g_free.shape)
    lin = problem.linearise(X, g_free)
    n_x = problem.n_x
    for k in range(problem.K):

        def pose_k(z, k=k):
            Xk = X.copy()
            Xk[k] = z[:n_x]
            out = problem.linearise(Xk, z[n_x:])
            return np.concatenate([out.r[k], out.c[k]])

        fd = _central_difference(pose_k, np.concatenate([X[k], g_free]), 1e-6)
        analytic = np.concatenate([lin.R[k], lin.C[k]], axis=0)
        np.testing.assert_allclose(analytic, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


def test_sparse_jacobian_matches_finite_differences_of_the_residual():
    """The CSR Jacobian handed to least_squares (rows: all measurement, then all closure
    rows; columns: every x_k, then g; times the change of variables) against central
    differences of the residual vector it belongs to."""
    m, q, Sigma, free, _ = scenario("tetra2dof")
    problem = JointProblem(m, q[:4], Sigma, free)
    X, g_free = problem.start()
    al = _MultiplierMethod(problem, np.concatenate([X.reshape(-1), g_free]), penalty=100.0)
    al.nu = np.random.default_rng(2).standard_normal(al.nu.shape)
    y = 1e-3 * np.random.default_rng(3).standard_normal(al.n_z)
    J = al.jacobian(y).toarray()
    fd = _central_difference(al.residual, y, 1e-5)
    assert J.shape == (problem.K * (problem.n_r + m.n_fc), problem.K * problem.n_x + len(free))
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_bad_input_is_rejected_by_name():
    m, q, Sigma, free, _ = scenario("tetra2dof")
    with pytest.raises(ValueError, match="Sigma_as must be 5 x 5"):
        solve_joint_gtsam(m, q, np.eye(3), free)
    with pytest.raises(ValueError, match="readings must have shape"):
        solve_joint_scipy(m, q[:, :4], Sigma, free)
    with pytest.raises(KeyError, match="no_such_parameter"):
        solve_joint_gtsam(m, q, Sigma, ["no_such_parameter"])
    with pytest.raises(ValueError, match="unknown form"):
        solve_joint_scipy(m, q, Sigma, free, form="exact")
    with pytest.raises(ValueError, match="not positive definite"):
        solve_joint_gtsam(m, q, np.diag([1.0, 1.0, 1.0, 1.0, 0.0]), free)


def test_scaling_study_writes_its_outputs(tmp_path):
    """redcal.studies.scaling on tiny K: every case measured, joint answers equal to the batch
    answer, and its JSON, CSV and PNG written (no speed is asserted here)."""
    import json

    from redcal.studies import scaling

    sizes = dict(
        H=[30], batch=[30], joint_gtsam=[30], joint_scipy=[30], online=[30], online_drift=[30]
    )
    summary = scaling.run(sizes=sizes, repeats=1, log=lambda *a, **k: None)
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == set(sizes)
    assert all(r["median_s"] > 0 and r["K"] == 30 for r in rows.values())
    for method in ("joint_gtsam", "joint_scipy"):
        assert rows[method]["vs_batch_std"] < 1e-4
    # with drift, a new segment each DRIFT_SEGMENT poses: 30 + DRIFT_UPDATES poses in all
    n = 1 + (30 + scaling.DRIFT_UPDATES - 1) // scaling.DRIFT_SEGMENT
    assert rows["online_drift"]["segments"] == f"1-{n}"
    scaling.write_outputs(summary, tmp_path)
    saved = json.loads((tmp_path / "scaling.json").read_text())
    assert [r["method"] for r in saved["rows"]] == [r["method"] for r in summary["rows"]]
    assert len((tmp_path / "scaling.csv").read_text().splitlines()) == len(sizes) + 1
    assert (tmp_path / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = scaling.table(summary)
    assert all(method in text for method in sizes)
