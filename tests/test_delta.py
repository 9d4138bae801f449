"""The Clavel delta robot (``delta``): Jacobians and H against finite differences, the
closed-form inverse against the numerical forward over the workspace, the gauges in the null
space of H, noise-free recovery, model files, and Monte Carlo."""

import numpy as np
import pytest
from redcal.estimation.delta import (
    DEFAULT,
    GAUGE_FIX,
    from_config,
    motor_angles,
    workspace_poses,
    workspace_settings,
)
from redcal.estimation.identifiability import practical
from redcal.estimation.models import load_model
from redcal.estimation.simulate import grid, random_settings, true_readings
from redcal.estimation.transforms import inverse, kinematics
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
def delta():
    return load_model("delta")


@pytest.fixture(scope="module")
def Sigma(delta):
    return scenario_Sigma(delta)


def test_sizes_groups_and_one_code_path(delta, tmp_path):
    assert len(delta.parameters) == 36 and delta.spec == "delta"
    assert (delta.n_p, delta.n_a, delta.n_c, delta.n_s, delta.dof, delta.redundancy) == (
        3,
        3,
        0,
        3,
        3,
        3,
    )
    assert delta.reading_groups == {
        "motors": ("motor1", "motor2", "motor3"),
        "tracker": ("x", "y", "z"),
    }
    assert delta.reading_units == ("rad",) * 3 + ("mm",) * 3
    dev = np.abs(delta.true_geometry() - delta.nominal)
    assert 0.0 < dev.max() < 0.2 and dev[delta.index(["theta0_1", "az_2"])].max() < 3e-3
    path = tmp_path / "delta.toml"
    path.write_text('kind = "delta"\n')
    assert load_model(str(path)).fingerprint == delta.fingerprint
    assert from_config(DEFAULT, tmp_path).fingerprint == delta.fingerprint


def _state(model, K=8, seed=4):
    p = workspace_poses(model, K, seed)
    q_a = motor_angles(model, p, model.true_geometry())
    rng = np.random.default_rng(seed)
    return p + 1e-3 * rng.standard_normal(p.shape), q_a, np.zeros((K, 0)), model.true_geometry()


@pytest.mark.parametrize(
    "block,value,arg",
    [("A_c", "f_c", 0), ("B_a", "f_c", 1), ("L_c", "f_c", 3), ("A_s", "f_s", 0), ("L_s", "f_s", 3)],
)
def test_jacobians_against_finite_differences(delta, block, value, arg):
    args = list(_state(delta))
    h = 1e-6 if arg in (1, 3) else 1e-4
    J, fd = jacobian_and_differences(delta, args, block, value, arg, h)
    assert rel(J, fd) < 1e-6


def test_H_against_finite_differences_of_delta_q(delta, Sigma):
    g = delta.true_geometry()
    q = true_readings(delta, workspace_settings(delta, 6, 7, g), g)
    H, fd = H_and_differences(delta, q, g, Sigma, 1e-6)
    assert rel(H, fd) < 1e-6


def test_closed_form_inverse_against_the_numerical_forward(delta):
    """The closed-form angles of the workspace box's corners, a 7^3 grid of its interior and
    200 random positions: Newton from home recovers every position; the model's inverse
    transform gives the closed-form angles; every point of the reference grid and 200
    random settings converge forward, and the closed form inverts them back."""
    box = delta.scenario["workspace"]
    axes = [np.linspace(lo, hi, 7) for lo, hi in box]
    inner = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    poses = np.concatenate([workspace_poses(delta, 200, 5, corners=True), inner])
    g = delta.true_geometry()
    q_a = motor_angles(delta, poses, g)
    lo, hi = delta.actuator_limits.T
    assert np.all((q_a > lo) & (q_a < hi))
    fk = kinematics(delta, q_a, g)
    assert fk.converged.all() and len(poses) == 200 + 7**3
    assert np.abs(fk.p - poses).max() < 1e-9
    inv = inverse(delta, poses, g)
    assert inv.converged.all() and np.abs(inv.q_a - q_a).max() < 1e-12
    settings = np.concatenate([grid(delta, delta.scenario["grid"]), random_settings(delta, 200, 3)])
    fk = kinematics(delta, settings, g)
    assert fk.converged.all()
    assert np.abs(motor_angles(delta, fk.p, g) - settings).max() < 1e-12
    # the closure itself: each elbow at its forearm's length from its platform joint
    assert np.abs(delta.evaluate(fk.p, settings, np.zeros((len(fk.p), 0)), g)["f_c"]).max() < 1e-9


@pytest.mark.parametrize("seed", [0, 1])
def test_gauges_span_the_null_space(delta, Sigma, seed):
    g = delta.true_geometry()
    J = whitened_H(delta, workspace_settings(delta, 40, seed, g), g, Sigma)
    _, s, Vt = np.linalg.svd(J)
    assert s[-12] < 1e-9 * s[0] < s[-13] * 1e-2  # rank n - 12, with a clear gap
    gauge = scaled_gauges(delta, g, ("platform joints", "platform frame"))
    assert gauge.shape == (36, 12)
    assert np.degrees(subspace_angles(Vt[-12:].T, gauge)).max() < 1e-6
    ident = practical(delta, workspace_settings(delta, 40, seed, g), g, Sigma)
    assert ident.rank == 24


def test_noise_free_recovery_with_the_gauge_fix(delta, Sigma):
    """Truth with the gauge-fixing coordinates at nominal: recovered to 1e-9; the full
    truth is reproduced without residual in the gauge fix's frame."""
    g = truth_with_nominal(delta, GAUGE_FIX)
    fit = noise_free_fit(delta, workspace_settings(delta, 40, 3, g), g, GAUGE_FIX, Sigma)
    assert fit.converged and rel(fit.g, g) < 1e-9
    full = delta.true_geometry()
    fit = noise_free_fit(delta, workspace_settings(delta, 40, 3, full), full, GAUGE_FIX, Sigma)
    assert fit.chi2 < 1e-12


@pytest.mark.parametrize(
    "text,expect",
    [
        ('kind = "delta"\nlegs = 6\n', r"unknown key 'legs'"),
        ('kind = "delta"\nbase = [[0, 0, 0]]\n', r"key 'base' must be an array of 3 x 3"),
        ('kind = "delta"\n[tolerance]\nlegs = 0.1\n', r"\[tolerance\] unknown key 'legs'"),
        ('kind = "delta"\nsigma_motors = -1\n', r"key 'sigma_motors' must be a positive number"),
        ('kind = "delta"\ntravel = [0, 30]\n', r"workspace needs actuator angles outside"),
        ('kind = "delta"\nforearms = [300, 300, 300]\n', r"forearms cannot reach"),
        ('kind = "delta"\narms = [250, 0, 250]\n', r"'arms' and 'forearms' must be positive"),
        ('kind = "delta"\nsensors = ["x"]\n', r"key 'sensors' must list 3 distinct"),
    ],
)
def test_bad_model_files_through_the_cli(tmp_path, monkeypatch, capsys, text, expect):
    check_bad_model_file(tmp_path / "delta.toml", text, expect, monkeypatch, capsys)


def _monte_carlo(model, K, trials, seed, prior=None):
    """NEES and std ratios of the 24 gauge-free parameters (gauge fix held at the truth)."""
    names = [n for n in model.parameter_names if n not in GAUGE_FIX]
    q_a = workspace_settings(model, K, seed, model.true_geometry())
    return monte_carlo_nees(model, names, q_a, trials, seed, prior)


def test_monte_carlo_in_the_reference_workspace(delta):
    """40 random workspace positions, 20 urad on the motors and 1 um on the tracker, 100
    trials: NEES in its 95% band, the 24 std ratios within [0.8, 1.2]."""
    nees, (lo, hi), ratio = _monte_carlo(delta, K=40, trials=100, seed=31)
    assert lo <= nees <= hi, (nees, lo, hi)
    assert 0.8 <= ratio.min() and ratio.max() <= 1.2, ratio


@pytest.mark.slow
def test_monte_carlo_long_and_a_small_workspace(delta):
    """The default workspace, 60 positions, 500 trials: NEES in its band, the std ratios
    within [0.85, 1.15]. A small workspace (±50 mm) leaves the base joints, axis azimuths and
    forearm lengths barely identifiable (std up to 50 tolerances with 40 positions); the
    second-order error of those directions then dominates
    the best-determined combinations and the NEES is far above its band, while the tolerance
    prior brings it back (as for the hexapod)."""
    nees, (lo, hi), ratio = _monte_carlo(delta, K=60, trials=500, seed=7)
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)
    small = from_config(dict(DEFAULT, workspace=[[-50, 50]] * 3, name="delta_small"), "small")
    nees, (lo, hi), _ = _monte_carlo(small, K=40, trials=200, seed=5)
    assert nees > 3 * hi, (nees, hi)
    nees, (lo, hi), ratio = _monte_carlo(small, K=40, trials=200, seed=5, prior="tolerances")
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)


def test_readme_model_file_is_the_built_in(delta, tmp_path):
    import re

    from .readme_examples import section

    toml = re.search(r"```toml\n(.*?)```", section("A model file: the delta robot"), re.S).group(1)
    (tmp_path / "delta.toml").write_text(toml)
    assert load_model(str(tmp_path / "delta.toml")).fingerprint == delta.fingerprint


def test_readme_worked_example(capsys, monkeypatch, tmp_path):
    from .readme_examples import run_worked_example

    run_worked_example("A model file: the delta robot", capsys, monkeypatch, tmp_path)
