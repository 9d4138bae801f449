"""redcal's batch LM/GN loop on one HessianFactor (``factors="hessian"``) against GTSAM's own
optimiser on the block factors: the same quadratic model, the same estimate, chi^2 and
iterations on tetra2dof (both forms, prior, pose weights, robust losses), the hexapod and a
URDF arm; an indeterminate system is the calibrator's clear error."""

import gtsam
import numpy as np
import pytest
from redcal.estimation import factors, solver
from redcal.estimation.calibrate import Calibrator, G
from redcal.estimation.errors import CalibrationError
from redcal.estimation.hexapod import GAUGE_FIX, workspace_settings
from redcal.estimation.models import load_model
from redcal.estimation.problem import Prior
from redcal.estimation.simulate import random_settings, simulate, true_readings
from redcal.estimation.transforms import reading_covariance

from .conftest import rel, scenario


def _std_diff(a, b) -> float:
    return float(np.abs((a.g - b.g)[a.free] / a.bse.to_numpy()).max())


def _layouts(model, q, weights=None, **options):
    """The block (GTSAM's optimiser, the layout before hessian) and hessian (redcal's loop)
    fits of the same problem, and how far today's own layouts (block factors of 7 poses,
    per-pose factors) are from the block fit, in std: the floor any two layouts can agree
    to. Rounding alone (the forward transforms converge to ~1e-10 of Delta_q, J^T J) moves
    the estimate by ~1e-10..1e-8 std, and where GTSAM takes a last tiny LM step or not on
    the cost's noise by 1e-5..1e-4 std (its relative error tolerance 1e-10)."""
    fit = {
        (layout, size): Calibrator(model, factors=layout, block_size=size, **options).fit(
            q, weights=weights
        )
        for layout, size in (("block", 256), ("hessian", 256), ("block", 7), ("pose", 256))
    }
    block = fit["block", 256]
    spread = max(_std_diff(block, fit["block", 7]), _std_diff(block, fit["pose", 256]))
    return block, fit["hessian", 256], spread


def _last_step(fit) -> float:
    """The largest step, in std of any parameter, that redcal's loop leaves out as converged
    (predicted decrease below REL_TOL of the cost 0.5 chi^2): |W H dx|^2 is twice the
    predicted decrease, and |dx_i| / std_i <= |W H dx| (Cauchy-Schwarz, std_i^2 the
    diagonal of (J^T J)^-1). GTSAM takes or refuses that step on the cost's noise."""
    return float(np.sqrt(solver.REL_TOL * fit.chi2))


def _assert_same(block, hessian, spread: float):
    """The same estimate as the block factors' to 1e-8 std, today's own spread or the last
    step GTSAM decides on noise, the same chi^2 and covariance, no more iterations."""
    assert block.converged and hessian.converged
    assert _std_diff(block, hessian) <= max(1e-8, 2.0 * spread, _last_step(block))
    assert abs(block.chi2 - hessian.chi2) < 1e-9 * block.chi2
    assert rel(block.covariance, hessian.covariance) < 1e-8
    assert hessian.iterations <= block.iterations


@pytest.fixture(scope="module")
def noisy(tetra):
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 120, seed=21), g, S, seed=22)
    return q, S


@pytest.mark.parametrize("correlated", [False, True], ids=["diagonal", "correlated"])
def test_quadratic_model_is_the_block_factors_linearisation(tetra, noisy, correlated):
    """Lambda, eta, f of the HessianFactor and the whitened prior factor equal GTSAM's
    linearisation of block factors plus prior factor; the cost equals graph.error. Both
    whitenings: diagonal W (uncorrelated readings) and a full one."""
    q, S = noisy
    if correlated:
        A = np.random.default_rng(3).standard_normal((5, 5)) * 1e-5
        S = A @ A.T + S
    cal = Calibrator(tetra, Sigma_as=S, prior="tolerances")
    w = np.random.default_rng(1).uniform(0.5, 2.0, len(q))
    ev = factors.PoseEvaluator(tetra, q, S, cal.free, tetra.nominal, weights=w)
    rows = np.arange(3, len(q))
    sqrt_w = np.sqrt(np.random.default_rng(2).uniform(0.1, 1.0, len(q)))
    parts = cal.problem.prior_parts()
    x = tetra.nominal[cal.free] + 1e-3
    graph = gtsam.NonlinearFactorGraph()
    for block in factors.blocks(len(rows), 50):
        graph.add(factors.block_factor(ev, rows[block], G, sqrt_w))
    graph.add(factors.prior_factor(G, *parts))
    values = gtsam.Values()
    values.insert(G, x)
    batch = solver.Batch(ev, rows, sqrt_w, parts)
    Lam_ref, eta_ref = graph.linearize(values).hessian()
    Lam, eta = batch.linearize(x).hessian()
    assert rel(Lam, Lam_ref) < 1e-10 and rel(eta, eta_ref) < 1e-10
    assert abs(batch.error(x) - graph.error(values)) < 1e-10 * graph.error(values)
    zero = gtsam.VectorValues()
    zero.insert(G, np.zeros(len(x)))
    assert abs(batch.linearize(x).error(zero) - graph.error(values)) < 1e-10 * batch.error(x)


@pytest.mark.parametrize(
    "options",
    [
        dict(),
        dict(optimizer="gn"),
        dict(form="paper"),
        dict(form="paper", optimizer="gn"),
        dict(prior=Prior(["l_post"], np.array([100.0]), np.array([[0.05**2]])), fix=[]),
        dict(g0="distant"),
    ],
    ids=["lm", "gn", "paper-lm", "paper-gn", "prior", "distant"],
)
@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
def test_tetra_same_as_block_factors(tetra, noisy, options, weighted):
    q, S = noisy
    options = {"fix": ["l_post"], "Sigma_as": S, **options}
    if options.get("g0") == "distant":
        far = tetra.nominal.copy()
        far[tetra.index(["a_base", "z_push_x", "off_qx"])] += [-5.0, 2.0, 1.0]
        options["g0"] = far
    w = np.random.default_rng(3).uniform(0.5, 2.0, len(q)) if weighted else None
    block, hessian, spread = _layouts(tetra, q, w, **options)
    _assert_same(block, hessian, spread)
    assert hessian.settings["factors"] == "hessian"


@pytest.mark.parametrize("loss", ["huber", "tukey"])
@pytest.mark.parametrize("weighted", [False, True], ids=["unweighted", "weighted"])
def test_tetra_robust_same_as_block_factors(tetra, noisy, loss, weighted):
    """Robust losses by IRLS in both layouts. The later IRLS rounds move x so little that
    their LM steps are accepted or not on the cost's rounding (~1e-12 of it), so iteration
    counts differ either way and the estimates agree to the last step the tolerance leaves
    out (``_last_step``: 8e-4 std at chi^2 6156) or today's own spread; every pose is weighted
    the same."""
    q, S = noisy
    bad = q.copy()
    rows = np.random.default_rng(4).choice(len(q), 12, replace=False)
    bad[rows] += 100 * np.sqrt(np.diag(S)) * np.random.default_rng(5).choice([-1, 1], (12, 5))
    w = np.random.default_rng(3).uniform(0.5, 2.0, len(q)) if weighted else None
    block, hessian, spread = _layouts(tetra, bad, w, fix=["l_post"], Sigma_as=S, robust=loss)
    assert block.converged and hessian.converged
    assert _std_diff(block, hessian) <= max(2.0 * spread, _last_step(block)), spread
    assert abs(block.chi2 - hessian.chi2) < 1e-6 * block.chi2
    assert np.abs(block.weights - hessian.weights).max() < 1e-4
    assert set(hessian.downweighted) == set(block.downweighted) >= set(map(str, rows))


def _hexapod_case():
    """The hexapod, noisy readings of 80 workspace settings, its gauge fixed."""
    hexa = load_model("hexapod")
    S = reading_covariance(hexa, hexa.scenario["sigma_a"], hexa.scenario["sigma_s"])
    g = hexa.true_geometry()
    q = true_readings(hexa, workspace_settings(hexa, 80, 3, g), g)
    q = q + np.random.default_rng(6).standard_normal(q.shape) @ np.linalg.cholesky(S).T
    return hexa, q, dict(fix=list(GAUGE_FIX), Sigma_as=S)


def _urdf_case(tmp_path):
    """A UR5 (joint offsets, a tracked point), 60 noisy readings, its dependent fixed."""
    from .test_urdf import chain, dependent_and_start, readings, truth

    arm = chain("ur5", "joint_offset", "point")
    g_true = truth(arm)
    S = reading_covariance(arm, 1e-4, 1e-4)
    q = readings(arm, g_true, 60, tmp_path)
    q = q + np.random.default_rng(7).standard_normal(q.shape) @ np.linalg.cholesky(S).T
    dependent, g0 = dependent_and_start(arm, q, g_true, S)
    return arm, q, dict(fix=dependent, Sigma_as=S, g0=g0)


def test_hexapod_same_as_block_factors():
    hexa, q, options = _hexapod_case()
    for more in (dict(), dict(optimizer="gn")):
        _assert_same(*_layouts(hexa, q, **options, **more))


def test_urdf_arm_same_as_block_factors(tmp_path):
    arm, q, options = _urdf_case(tmp_path)
    _assert_same(*_layouts(arm, q, **options))


def test_indeterminate_system_is_a_calibration_error(tetra, noisy):
    """l_post free without a prior and the rank check off: Gauss-Newton's undamped system is
    singular, GTSAM refuses it, and the calibrator says what to do; LM's damping solves it."""
    q, S = noisy
    with pytest.raises(CalibrationError, match="not identifiable.*fix some or give a prior"):
        Calibrator(tetra, Sigma_as=S, check_rank=False, optimizer="gn").fit(q)
    with pytest.raises(CalibrationError, match=r"\(Indeterminate linear system"):
        Calibrator(tetra, Sigma_as=S, check_rank=False, optimizer="gn").fit(q)


def test_lm_that_solves_no_damped_system_is_an_error_not_the_start():
    """A quadratic model GTSAM refuses at every damping: GTSAM's LM would return the start
    as converged; redcal's loop raises, and the calibrator turns it into its clear error."""

    class Singular:
        def error(self, x):
            return 1.0 + float(x @ x)

        def linearize(self, x):
            graph = gtsam.GaussianFactorGraph()
            Lam = 1e30 * np.ones((2, 2))  # singular beyond any damping up to lambda 1e5
            graph.add(gtsam.HessianFactor(solver.KEY, Lam, np.ones(2), 2.0))
            return graph

    with pytest.raises(RuntimeError, match="indeterminate linear system at every damping"):
        solver.levenberg_marquardt(Singular(), np.zeros(2), 10)


def test_unknown_layout_is_named():
    with pytest.raises(ValueError, match="unknown factor layout 'blocks'.*hessian, block, pose"):
        Calibrator(load_model("tetra2dof"), fix=["l_post"], factors="blocks")


@pytest.mark.parametrize("case", ["tetra", "prior", "huber", "hexapod", "urdf"])
def test_compiled_hessian_no_more_iterations_than_pose(tetra, noisy, tmp_path, case):
    """The hessian layout on the compiled kernel takes no more LM iterations than the pose
    layout (for a robust loss: than the block layout, the same IRLS rounds; per-pose factors
    run GTSAM's robust noise model, another algorithm: 9 against hessian's 10 here), and as
    many as on the numpy kernel (before a last step predicted below the tolerance ended
    the loop, 6 against 5 on 'prior'), with the same estimate to that step's size."""
    q, S = noisy
    weights = None
    options = dict(fix=["l_post"], Sigma_as=S)
    model = tetra
    if case == "prior":
        options = dict(Sigma_as=S, fix=[], prior=Prior(["l_post"], [100.0], [[0.05**2]]))
        weights = np.random.default_rng(3).uniform(0.5, 2.0, len(q))
    elif case == "huber":
        q = q.copy()
        q[::10] += 100 * np.sqrt(np.diag(S))
        options["robust"] = "huber"
    elif case == "hexapod":
        model, q, options = _hexapod_case()
    elif case == "urdf":
        model, q, options = _urdf_case(tmp_path)
    other = "block" if case == "huber" else "pose"
    fit = {
        (layout, k): Calibrator(model, factors=layout, kernel=k, **options).fit(q, weights=weights)
        for layout, k in (("hessian", "compiled"), ("hessian", "numpy"), (other, "compiled"))
    }
    compiled, oracle = fit["hessian", "compiled"], fit["hessian", "numpy"]
    reference = fit[other, "compiled"]
    assert compiled.converged and oracle.converged and reference.converged
    assert compiled.iterations <= reference.iterations
    assert compiled.iterations == oracle.iterations
    assert _std_diff(compiled, oracle) <= _last_step(oracle)
    assert abs(compiled.chi2 - oracle.chi2) < 1e-9 * oracle.chi2


@pytest.mark.parametrize("optimizer", ["lm", "gn"])
def test_one_kernel_pass_and_one_syrk_per_linearisation(tetra, noisy, monkeypatch, optimizer):
    """A hessian fit evaluates its poses once at the start and once per step taken (the
    trial's H is the next linearisation), and forms each linearisation's normal equations
    once: the rank check shares the first, the result's information the last."""
    q, S = noisy
    passes, syrks = [], []
    evaluate, normal = factors.redundancy, factors.PoseEvaluator._normal_equations
    monkeypatch.setattr(
        factors, "redundancy", lambda *a, **k: passes.append(1) or evaluate(*a, **k)
    )
    monkeypatch.setattr(
        factors.PoseEvaluator,
        "_normal_equations",
        lambda self, *a, **k: syrks.append(1) or normal(self, *a, **k),
    )
    fit = Calibrator(tetra, fix=["l_post"], Sigma_as=S, optimizer=optimizer).fit(q)
    assert fit.converged and fit.iterations >= 2
    assert len(passes) == fit.iterations + 1
    assert len(syrks) == fit.iterations + 1


def test_a_positive_definite_system_gtsam_refuses_is_solved(tetra):
    """tetra2dof's default set free, none fixed, under its tolerances prior, 300 poses: a well-posed
    fit (smallest eigenvalue of the information ~1e2, condition ~1e10) whose system GTSAM's
    Cholesky refuses at every damping (the last two pivots of its one variable 2^12 apart).
    The hessian layout solves it densely and stops where the cost's gradient is nil (the
    Newton step from the estimate below 1e-6 std, from a linearisation of its own); GTSAM's
    own LM on block factors, which returned the start as if converged, is a clear error."""
    g, S = tetra.true_geometry(), reading_covariance(tetra, 5e-5, 2e-5)
    q = simulate(tetra, random_settings(tetra, 300, seed=0), g, S, seed=1)
    cal = Calibrator(tetra, Sigma_as=S, prior="tolerances")
    assert len(cal.free) == len(tetra.default_names)
    fit = cal.fit(q)
    assert fit.converged and fit.iterations >= 1
    ev = factors.PoseEvaluator(tetra, q, S, cal.free, tetra.nominal)
    pos, mean, cov = cal.problem.prior_parts()
    x = fit.g[cal.free]
    e, J = ev.whitened(x, np.arange(len(q)))
    P = np.zeros((len(x), len(x)))
    P[np.ix_(pos, pos)] = np.linalg.inv(cov)
    grad = J.T @ e + P[:, pos] @ (x[pos] - mean)
    step = np.linalg.solve(J.T @ J + P, grad)
    assert np.abs(step / fit.bse.to_numpy()).max() < 1e-6
    with pytest.raises(CalibrationError, match="took no step"):
        Calibrator(tetra, Sigma_as=S, prior="tolerances", factors="block").fit(q)
