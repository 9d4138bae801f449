"""URDF serial chains on real robot descriptions (UR5, Panda from example-robot-data), checked
against pinocchio: forward kinematics, Jacobians, gauges, noise-free recovery, Monte Carlo and
the mocap-like measurement frame far from the base."""

from pathlib import Path

import numpy as np
import pytest
from redcal.estimation import urdf
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.identifiability import practical
from redcal.estimation.linalg import whitener
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import random_settings
from redcal.estimation.transforms import reading_covariance
from scipy import stats

from tests.robots import ROBOTS, pin_points, pin_readings, robot_urdf, write_truth

TOOL = np.array([[0.01, 0.02, 0.08]])
MOCAP = dict(x=2.0, y=0.3, z=-0.4, roll=0.1, pitch=-0.2, yaw=np.pi / 2)  # 2 m, 90 deg away


def chain(name: str, level: str = "full", measure: str = "point", tool=TOOL, base=True):
    _, base_link, tip_link = ROBOTS[name]
    joints = urdf.read_chain(robot_urdf(name), base_link, tip_link)
    sensors = ["x", "y", "z", "rx", "ry", "rz"] if measure == "pose" else None
    return urdf.build_chain(
        joints,
        level=level,
        base=base,
        tool=tool,
        measure=measure,
        sensors=sensors,
        base_link=base_link,
        tip_link=tip_link,
        urdf=robot_urdf(name),
    )


@pytest.fixture(scope="module")
def panda_full():
    return chain("panda")


def truth(model, seed: int = 5, scale: float = 0.5) -> np.ndarray:
    """A true geometry: every parameter off by ``scale`` tolerances (seeded), the base of the
    measurement frame 2 m and 90 degrees away."""
    rng = np.random.default_rng(seed)
    g = model.nominal + scale * model.tolerances * rng.standard_normal(len(model.g))
    if "base.x" in model.parameter_names:
        g[model.index([f"base.{a}" for a in MOCAP])] = list(MOCAP.values())
    return g


def true_urdf(model, g, folder: Path) -> Path:
    """The URDF with the true joint origins (full level), for pinocchio."""
    if model.level != "full":
        return model.urdf
    return write_truth(model.urdf, folder / "truth.urdf", model, g)


def readings(model, g, K: int, folder: Path, seed: int = 3) -> np.ndarray:
    """Noise-free readings at K random settings, simulated by pinocchio at geometry g."""
    q_a = random_settings(model, K, seed)
    return pin_readings(true_urdf(model, g, folder), model, q_a, g)


# forward kinematics and Jacobians -----------------------------------------------------------
@pytest.mark.parametrize("name", ["ur5", "panda"])
@pytest.mark.parametrize("measure", ["point", "pose"])
def test_chain_matches_pinocchio(name, measure, tmp_path):
    """redcal's chain at a perturbed geometry equals pinocchio's FK of the URDF that carries
    that geometry (origins in the XML, offsets on the joints, base and tool around it)."""
    model = chain(name, measure=measure, tool=np.array([[0.01, 0.02, 0.08], [-0.05, 0.0, 0.1]]))
    g = truth(model, seed=1, scale=30.0)  # large deviations: every term shows
    q_a = random_settings(model, 20, seed=2)
    x_pin, R_pin = pin_points(true_urdf(model, g, tmp_path), model, q_a, g)
    np.testing.assert_allclose(model.points(q_a, g), x_pin, rtol=0, atol=1e-12)
    R, _ = model.tip_frame(q_a, g)
    np.testing.assert_allclose(R, R_pin, rtol=0, atol=1e-12)


def test_reading_jacobians_match_finite_differences(panda_full):
    """A_s = df_s/dp and L_s = df_s/dg of points and of the rotation vector (pose measure)
    against central differences."""
    for model in (panda_full, chain("panda", measure="pose")):
        g = truth(model, seed=3)
        q = random_settings(model, 6, seed=4)
        z = np.zeros((len(q), 0))
        b = model.evaluate(q, q, z, g)
        L = model.evaluate_param(q, q, z, g)["L_s"]
        h = 1e-6
        for i in range(model.n_a):
            d = np.zeros(model.n_a)
            d[i] = h
            fd = (model.evaluate(q + d, q, z, g)["f_s"] - model.evaluate(q - d, q, z, g)["f_s"]) / (
                2 * h
            )
            np.testing.assert_allclose(b["A_s"][:, :, i], fd, rtol=0, atol=1e-8)
        for i in range(len(g)):
            d = np.zeros(len(g))
            d[i] = h
            fd = (model.evaluate(q, q, z, g + d)["f_s"] - model.evaluate(q, q, z, g - d)["f_s"]) / (
                2 * h
            )
            np.testing.assert_allclose(L[:, :, i], fd, rtol=0, atol=1e-8)


def test_H_matches_finite_differences_of_delta_q(panda_full, tmp_path):
    """H = dDelta_q/dg (eq. 20) at noise-free readings, every parameter."""
    model = panda_full
    g = truth(model, seed=6)
    S = reading_covariance(model, 1e-4, 1e-4)
    q = readings(model, g, 5, tmp_path, seed=7)
    red = redundancy(model, q, g, S)
    h = 1e-7
    for i in range(len(g)):
        d = np.zeros(len(g))
        d[i] = h
        fd = (
            redundancy(model, q, g + d, S, jacobians=False).delta_q
            - redundancy(model, q, g - d, S, jacobians=False).delta_q
        ) / (2 * h)
        np.testing.assert_allclose(red.H[:, :, i], fd, rtol=0, atol=1e-6 * np.abs(red.H).max())


def test_declared_gauges_are_null_directions(panda_full, tmp_path):
    """Every declared gauge direction leaves every pose's readings unchanged: H N = 0."""
    for model in (panda_full, chain("ur5", level="joint_offset")):
        g = truth(model, seed=8)
        S = reading_covariance(model, 1e-4, 1e-4)
        assert set(model.gauges) == {"base frame / first joint", "tool / last joint"}
        J = whitener(S) @ redundancy(model, readings(model, g, 30, tmp_path), g, S).H
        for name, basis in model.gauges.items():
            N = basis(g)
            assert N.shape[1] >= 1, name
            assert np.abs(J @ N).max() < 1e-9 * np.abs(J).max(), name
    # at the joint_offset level: the first joint's offset and the base rotation about its axis
    model = chain("ur5", level="joint_offset")
    N = model.gauges["base frame / first joint"](model.nominal)
    assert N.shape[1] == 1
    names = {model.parameter_names[i] for i in np.flatnonzero(np.abs(N[:, 0]) > 1e-12)}
    assert {"shoulder_pan_joint.offset", "base.yaw"} <= names
    # a pose measurement sees the tool's rotation about the last axis: no tool gauge
    assert set(chain("ur5", measure="pose").gauges) == {"base frame / first joint"}


# calibration ----------------------------------------------------------------------------------
def dependent_and_start(model, q, g_true, S):
    """The parameters identify names as dependent (at nominal, from the settings), and a
    start with them at their true values and the base by registration."""
    dependent = practical(model, q[:, : model.n_a], model.nominal, S).dependent
    g0 = model.start(q)
    g0[model.index(dependent)] = g_true[model.index(dependent)]
    return dependent, g0


@pytest.mark.parametrize(
    "name, level, measure",
    [("ur5", "joint_offset", "point"), ("panda", "full", "point"), ("panda", "full", "pose")],
)
def test_truth_recovered_without_noise(name, level, measure, panda_full, tmp_path):
    """Noise-free pinocchio readings: the identifiable part (identify's dependent parameters
    held at their true values) is recovered to 1e-8 of the tolerances, from the base found
    by registration 2 m and 90 degrees away."""
    model = panda_full if (name, level, measure) == ("panda", "full", "point") else None
    model = model or chain(name, level, measure)
    g_true = truth(model)
    S = reading_covariance(model, 1e-4, 1e-4)
    q = readings(model, g_true, 80, tmp_path)
    dependent, g0 = dependent_and_start(model, q, g_true, S)
    assert dependent and len(dependent) < len(model.g)
    result = Calibrator(model, fix=dependent, Sigma_as=S, g0=g0).fit(q)
    assert result.converged
    free = result.free
    err = np.abs(result.g - g_true)[free] / model.tolerances[free]
    assert err.max() < 1e-8


def test_mocap_frame_far_away_converges_from_registration(tmp_path):
    """The measurement frame 2 m and 90 degrees from the base, no base guess: the automatic
    start (rigid registration) converges, the readings are explained exactly, and new poses
    are predicted to 1e-9 m."""
    model = chain("panda", level="joint_offset")
    g_true = truth(model)
    S = reading_covariance(model, 1e-4, 1e-4)
    q = readings(model, g_true, 40, tmp_path)
    dependent = practical(model, q[:, : model.n_a], model.nominal, S).dependent
    start = model.start(q)
    assert (
        np.abs(start[model.index(["base.x", "base.y", "base.z"])] - [2.0, 0.3, -0.4]).max() < 0.05
    )
    result = Calibrator(model, fix=dependent, Sigma_as=S).fit(q)  # no g0: the registration
    assert result.converged and result.chi2 < 1e-12
    q_new = random_settings(model, 20, seed=99)
    x_true, _ = pin_points(model.urdf, model, q_new, g_true)
    assert np.abs(model.points(q_new, result.g) - x_true).max() < 1e-9
    # from the identity base instead, most poses' transforms fail and the fit is wrong
    with pytest.warns(UserWarning, match="excluded"):
        bad = Calibrator(model, fix=dependent, Sigma_as=S, g0=model.nominal).fit(q)
    assert len(bad.excluded) > len(q) // 2 and bad.chi2 > 1e6


def monte_carlo(model, g_true, S, q0, dependent, trials, seed):
    """Seeded noisy copies of the readings q0, each fitted from the truth: NEES against the
    chi-square band and per-parameter std ratio (spread about the truth / predicted std)."""
    cal = Calibrator(model, fix=dependent, Sigma_as=S, g0=g_true, check_rank=False)
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(S)
    est, cov = [], []
    for _ in range(trials):
        r = cal.fit(q0 + rng.standard_normal(q0.shape) @ L.T)
        assert r.converged
        est.append(r.g[cal.free])
        cov.append(r.cov_params().to_numpy())
    d = np.array(est) - g_true[cal.free]
    C = np.mean(cov, axis=0)
    nees = np.einsum("ti,ij,tj->t", d, np.linalg.inv(C), d).mean()
    band = stats.chi2.ppf([0.025, 0.975], trials * len(cal.free)) / trials
    ratio = np.sqrt((d**2).mean(axis=0) / np.diag(C))
    return nees, band, ratio


def _check_monte_carlo(model, n_poses: int, trials: int, seed: int, tmp_path) -> None:
    """NEES inside its 95% band and every std ratio within [0.85, 1.15], the dependent
    parameters of the pose set fixed."""
    g_true = truth(model)
    S = reading_covariance(model, 1e-4, 1e-4)
    q0 = readings(model, g_true, n_poses, tmp_path)
    dependent = practical(model, q0[:, : model.n_a], model.nominal, S).dependent
    nees, band, ratio = monte_carlo(model, g_true, S, q0, dependent, trials, seed)
    assert band[0] <= nees <= band[1], (nees, band)
    assert 0.85 <= ratio.min() and ratio.max() <= 1.15, ratio


def test_monte_carlo_ur5(tmp_path):
    """UR5, joint offsets + base + tool, 40 poses, 300 seeded noise draws (seed 2026)."""
    _check_monte_carlo(chain("ur5", level="joint_offset"), 40, 300, 2026, tmp_path)


@pytest.mark.slow
def test_monte_carlo_panda_full(panda_full, tmp_path):
    """Panda at the full level (point measured), 60 poses, 300 seeded noise draws."""
    _check_monte_carlo(panda_full, 60, 300, 2027, tmp_path)


def test_identify_structural_and_practical_agree_on_the_gauges():
    """Both analyses find the two gauges; comparing them loses nothing (the null spaces are
    in parameter units, whose tolerances here span 1e-3 to 1: the projection must not assume
    an orthonormal basis)."""
    from redcal.estimation.identifiability import pose_set_losses, structural
    from redcal.estimation.simulate import grid

    model = chain("ur5", level="joint_offset")
    S = reading_covariance(model, 1e-4, 2e-4)
    p = practical(model, grid(model, 3), model.nominal, S)
    s = structural(model, None, 200, 0, model.nominal, S)
    out = pose_set_losses(s, p)
    assert out["structural_rank"] == out["practical_rank"] == len(model.g) - 2
    assert out["lost_directions"] == [] and out["lost_parameters"] == []


def test_scaling_study_urdf_case_runs():
    """The scaling study's URDF case on tiny K (no speed asserted here)."""
    from redcal.studies.scaling import bench_urdf

    rows = {r["method"]: r for r in bench_urdf(dict(urdf_H=[30], urdf_batch=[30]), 0, 1)}
    assert set(rows) == {"urdf_build", "urdf_H", "urdf_H_warm", "urdf_batch"}
    assert rows["urdf_batch"]["converged"] and rows["urdf_batch"]["n_free"] < 58
    assert all(r["median_s"] > 0 for r in rows.values())


def test_registration_finds_the_base_frame_exactly():
    """Noise-free points: the registration (scipy's ``align_vectors``) gives the true base
    frame."""
    model = chain("ur5", level="joint_offset")
    g = model.nominal.copy()
    idx = model.index([f"base.{a}" for a in MOCAP])
    g[idx] = list(MOCAP.values())
    q_a = random_settings(model, 12, seed=3)
    q = np.hstack([q_a, model.points(q_a, g).reshape(len(q_a), -1)])
    assert np.abs(model.start(q)[idx] - g[idx]).max() < 1e-12
