"""The 6-6 Gough-Stewart platform (``hexapod``): Jacobians and H against finite differences,
closed-form inverse against the forward kinematics over the workspace, the platform-frame
gauge in the null space of H, noise-free recovery, model files, and Monte Carlo."""

import numpy as np
import pytest
from redcal.estimation.hexapod import (
    DEFAULT,
    GAUGE_FIX,
    from_config,
    leg_readings,
    workspace_poses,
    workspace_settings,
)
from redcal.estimation.identifiability import practical
from redcal.estimation.models import load_model
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import inverse, kinematics, reading_covariance
from scipy.linalg import subspace_angles

from .conftest import rel
from .families import (
    H_and_differences,
    check_bad_model_file,
    jacobian_and_differences,
    monte_carlo_nees,
    noise_free_fit,
    scaled_gauges,
    scenario_Sigma,
    truth_with_nominal,
    whitened_H,
)


@pytest.fixture(scope="module")
def hexa():
    return load_model("hexapod")


@pytest.fixture(scope="module")
def Sigma(hexa):
    return scenario_Sigma(hexa)


def test_sizes_groups_and_one_code_path(hexa, tmp_path):
    assert len(hexa.parameters) == 45 and hexa.spec == "hexapod"
    assert (hexa.n_p, hexa.n_a, hexa.n_c, hexa.n_s, hexa.dof, hexa.redundancy) == (6, 6, 0, 3, 6, 3)
    assert hexa.reading_groups == {
        "legs": ("leg1", "leg2", "leg3", "leg4", "leg5", "leg6"),
        "tracker": ("x", "y", "z"),
    }
    assert all(p.unit == "mm" for p in hexa.parameters) and hexa.length_unit == "mm"
    dev = np.abs(hexa.true_geometry() - hexa.nominal)
    assert 0.005 < dev.mean() < 0.05  # deviations of tens of micrometres
    # the built-in model is the default model file
    path = tmp_path / "hexapod.toml"
    path.write_text('kind = "hexapod"\n')
    assert load_model(str(path)).fingerprint == hexa.fingerprint
    assert from_config(DEFAULT, tmp_path).fingerprint == hexa.fingerprint


def _state(model, K=8, seed=4):
    p = workspace_poses(model, K, seed)
    q_a = leg_readings(model, p, model.true_geometry())
    rng = np.random.default_rng(seed)
    return p + 1e-3 * rng.standard_normal(p.shape), q_a, np.zeros((K, 0)), model.true_geometry()


@pytest.mark.parametrize(
    "block,value,arg",
    [("A_c", "f_c", 0), ("B_a", "f_c", 1), ("L_c", "f_c", 3), ("A_s", "f_s", 0), ("L_s", "f_s", 3)],
)
def test_jacobians_against_finite_differences(hexa, block, value, arg):
    args = list(_state(hexa))
    h = 1e-5 if arg == 3 else 1e-6 * max(1.0, float(np.abs(args[arg]).max()))
    J, fd = jacobian_and_differences(hexa, args, block, value, arg, h)
    assert rel(J, fd) < 1e-6


def test_H_against_finite_differences_of_delta_q(hexa, Sigma):
    """At noise-free readings H matches central differences of Delta_q(g) (architecture:
    about 1e-7 relative)."""
    g = hexa.true_geometry()
    q = true_readings(hexa, workspace_settings(hexa, 6, 7, g), g)
    H, fd = H_and_differences(hexa, q, g, Sigma, 1e-4)
    assert rel(H, fd) < 1e-6


def test_inverse_and_forward_kinematics_over_the_workspace(hexa):
    """Closed-form legs of the workspace box's corners, a 3^6 grid of its interior and
    random poses; Newton from home recovers every pose; the model's inverse transform gives
    the closed-form legs."""
    box = hexa.scenario["workspace"]
    axes = [np.linspace(lo, hi, 3) for lo, hi in box]
    inner = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 6)
    poses = np.concatenate([workspace_poses(hexa, 200, 5, corners=True), inner])
    g = hexa.true_geometry()
    q_a = leg_readings(hexa, poses, g)
    fk = kinematics(hexa, q_a, g)
    assert fk.converged.all() and len(poses) == 200 + 3**6
    assert np.abs(fk.p - poses).max() < 1e-9
    inv = inverse(hexa, poses, g, jacobians=True)
    assert inv.converged.all() and np.abs(inv.q_a - q_a).max() < 1e-9
    lo, hi = hexa.actuator_limits.T
    assert np.all((q_a > lo) & (q_a < hi))
    # the reference leg ranges (grids, random settings) are reachable at their corners
    assert kinematics(hexa, grid(hexa, 2), hexa.nominal).converged.all()


@pytest.mark.parametrize("seed", [0, 1])
def test_platform_frame_gauge_spans_the_null_space(hexa, Sigma, seed):
    g = hexa.true_geometry()
    J = whitened_H(hexa, workspace_settings(hexa, 40, seed, g), g, Sigma)
    _, s, Vt = np.linalg.svd(J)
    assert s[-6] < 1e-9 * s[0] < s[-7] * 1e-2  # rank n - 6, with a clear gap
    gauge = scaled_gauges(hexa, g, ["platform frame"])
    assert np.degrees(subspace_angles(Vt[-6:].T, gauge)).max() < 1e-6
    ident = practical(hexa, workspace_settings(hexa, 40, seed, g), g, Sigma)
    assert ident.rank == 39


def test_noise_free_recovery_with_a_minimal_gauge_fix(hexa, Sigma):
    """Truth with the six gauge-fixing coordinates at nominal: recovered to 1e-8."""
    g = truth_with_nominal(hexa, GAUGE_FIX)
    fit = noise_free_fit(hexa, workspace_settings(hexa, 60, 3, g), g, GAUGE_FIX, Sigma)
    assert fit.converged and rel(fit.g, g) < 1e-8
    # the full truth (gauge coordinates deviating too) is reproduced exactly in the gauge
    # fix's frame: same readings, no residual
    full = hexa.true_geometry()
    fit = noise_free_fit(hexa, workspace_settings(hexa, 60, 3, full), full, GAUGE_FIX, Sigma)
    assert fit.chi2 < 1e-12


@pytest.mark.parametrize("measure,n_s,n_gauge", [("points", 6, 6), ("pose", 6, 3)])
def test_other_measurements(tmp_path, measure, n_s, n_gauge):
    points = "[[0, 0, 60], [80, 0, 10]]" if measure == "points" else "[[0, 0, 60]]"
    path = tmp_path / "m.toml"
    path.write_text(f'kind = "hexapod"\nmeasure = "{measure}"\npoints = {points}\n')
    m = load_model(str(path))
    n_points = 2 if measure == "points" else 1
    assert m.n_s == n_s and len(m.parameters) == 42 + 3 * n_points
    g = m.true_geometry()
    S = reading_covariance(m, 1e-3, 1e-3)
    J = whitened_H(m, workspace_settings(m, 30, 2, g), g, S)
    _, s, Vt = np.linalg.svd(J)
    assert s[-n_gauge] < 1e-9 * s[0] < s[-n_gauge - 1] * 1e-2
    gauge = scaled_gauges(m, g, ["platform frame"])
    assert gauge.shape == (len(g), n_gauge)
    assert np.degrees(subspace_angles(Vt[-n_gauge:].T, gauge)).max() < 1e-6


@pytest.mark.parametrize(
    "text,expect",
    [
        ('kind = "hexapod"\nlegs = 6\n', r"unknown key 'legs'"),
        ('kind = "hexapod"\nbase = [[0, 0, 0]]\n', r"key 'base' must be an array of 6 x 3"),
        ('kind = "hexapod"\nmeasure = "angles"\n', r"key 'measure' must be 'points' or 'pose'"),
        ('kind = "hexapod"\n[tolerance]\nlegs = 0.1\n', r"\[tolerance\] unknown key 'legs'"),
        ('kind = "hexapod"\nsigma_legs = -1\n', r"key 'sigma_legs' must be a positive number"),
        ('kind = "hexapod"\ntravel = [-1, 1]\n', r"workspace needs leg readings outside"),
        ('kind = "hexapod"\nsensors = ["x"]\n', r"key 'sensors' must list 3 distinct"),
    ],
)
def test_bad_model_files_through_the_cli(tmp_path, monkeypatch, capsys, text, expect):
    check_bad_model_file(tmp_path / "hexapod.toml", text, expect, monkeypatch, capsys)


def _monte_carlo(model, K, trials, seed, prior=None):
    """NEES and std ratios of the 39 gauge-free parameters (gauge fix held at the truth)."""
    names = [n for n in model.parameter_names if n not in GAUGE_FIX]
    q_a = workspace_settings(model, K, seed, model.true_geometry())
    return monte_carlo_nees(model, names, q_a, trials, seed, prior)


def test_monte_carlo_in_the_reference_workspace(hexa):
    """60 random workspace poses, 1 um noise on legs and tracker, 100 trials: the linear
    covariance holds: NEES in its 95% band; the 39 std ratios within [0.8, 1.2] (with 100
    trials a ratio's own sampling std is 7%: [0.85, 1.15] is only 2 of them, so one of 39
    falls outside by chance; the slow test checks [0.85, 1.15] with 500 trials)."""
    nees, (lo, hi), ratio = _monte_carlo(hexa, K=60, trials=100, seed=31)
    assert lo <= nees <= hi, (nees, lo, hi)
    assert 0.8 <= ratio.min() and ratio.max() <= 1.2, ratio
    assert 0.95 <= np.median(ratio) <= 1.05, ratio


@pytest.mark.slow
def test_monte_carlo_small_workspace_is_nonlinear_and_the_prior_fixes_it():
    """A small workspace (±10 mm, ±4 deg) leaves directions barely identifiable (std up to
    2 mm at 1 um noise with 60 poses: joint coordinates along the nearly vertical legs with
    the zero lengths, platform joint heights with the tracked point): the estimate's
    second-order error then dominates the best-determined combinations (std 0.09 um) and
    the NEES is far above its band. The tolerance prior bounds those directions, and the
    linear covariance holds again; so does the default workspace with 120 poses."""
    small = from_config(
        dict(
            DEFAULT,
            workspace=[[-10, 10], [-10, 10], [-8, 8], [-4, 4], [-4, 4], [-6, 6]],
            name="hexapod_small",
        ),
        "small workspace",
    )
    nees, (lo, hi), _ = _monte_carlo(small, K=60, trials=200, seed=5)
    assert nees > 3 * hi
    nees, (lo, hi), ratio = _monte_carlo(small, K=60, trials=400, seed=6, prior="tolerances")
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)
    nees, (lo, hi), ratio = _monte_carlo(load_model("hexapod"), K=120, trials=500, seed=7)
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)


def test_design_refuses_a_six_dimensional_default_grid(hexa, monkeypatch, capsys, tmp_path):
    import warnings

    from redcal.cli import main

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    code = main(["design", "--model", "hexapod", "--n", "60", "--out", str(tmp_path / "d.csv")])
    err = capsys.readouterr().err
    assert code == 2 and "24,137,569 candidates" in err and "--candidates" in err, err
