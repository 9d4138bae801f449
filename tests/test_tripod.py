"""The 3-PRS tripod (``tripod``): Jacobians and H against finite differences, forward
kinematics against the closed-form sliders over the workspace, parasitic motions, the gauges
in the null space of H for each sensor kind, noise-free recovery, model files, and Monte
Carlo."""

import numpy as np
import pytest
from redcal.estimation.identifiability import practical
from redcal.estimation.models import load_model
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import inverse, kinematics
from redcal.estimation.tripod import (
    DEFAULT,
    GAUGE_FIX,
    from_config,
    plane_residuals,
    settings,
    slider_readings,
    workspace_settings,
    workspace_states,
)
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
def tri():
    return load_model("tripod")


def _variant(tmp_path_factory, measure: str):
    path = tmp_path_factory.mktemp(measure) / f"tripod_{measure}.toml"
    path.write_text(f'kind = "tripod"\nname = "tripod_{measure}"\nmeasure = "{measure}"\n')
    return load_model(str(path))


@pytest.fixture(scope="module")
def probes(tmp_path_factory):
    return _variant(tmp_path_factory, "probes")


def test_sizes_groups_and_one_code_path(tri, probes, tmp_path):
    assert len(tri.parameters) == 36 and tri.spec == "tripod"
    # six pose unknowns and three sliders, six closures (two per leg): 3 DoF
    assert (tri.n_p, tri.n_a, tri.n_c, tri.n_fc, tri.n_s) == (6, 3, 0, 6, 3)
    assert (tri.dof, tri.redundancy) == (3, 3)
    assert tri.reading_groups == {
        "sliders": ("slider1", "slider2", "slider3"),
        "sensors": ("x", "y", "z"),
    }
    assert probes.sensor_names == ("probe1", "probe2", "probe3") and len(probes.parameters) == 42
    assert (probes.dof, probes.redundancy) == (3, 3)
    units = {p.name: p.unit for p in tri.parameters}
    assert units["L_1"] == "mm" and units["w2_az"] == "rad" and units["u3_x"] == "rad"
    dev = np.abs(tri.true_geometry() - tri.nominal) / tri.tolerances
    assert 0.1 < dev.mean() < 1.0  # deviations of half a tolerance
    path = tmp_path / "tripod.toml"
    path.write_text('kind = "tripod"\n')
    assert load_model(str(path)).fingerprint == tri.fingerprint
    assert from_config(DEFAULT, tmp_path).fingerprint == tri.fingerprint
    # readings are 0 at home, and home is the nominal pose without tilt
    q, p = settings(tri, [[300.0, 0.0, 0.0]])
    assert np.abs(q).max() < 1e-9 and np.abs(p - tri.p0).max() < 1e-9


def _state(model, K=8, seed=4):
    g = model.true_geometry()
    q_a, p = settings(model, workspace_states(model, K, seed), g)
    rng = np.random.default_rng(seed)
    return p + 1e-3 * rng.standard_normal(p.shape), q_a, np.zeros((K, 0)), g


@pytest.mark.parametrize("which", ["tri", "probes"])
@pytest.mark.parametrize(
    "block,value,arg",
    [("A_c", "f_c", 0), ("B_a", "f_c", 1), ("L_c", "f_c", 3), ("A_s", "f_s", 0), ("L_s", "f_s", 3)],
)
def test_jacobians_against_finite_differences(request, which, block, value, arg):
    model = request.getfixturevalue(which)
    args = list(_state(model))
    h = 1e-6 if arg == 3 else 1e-6 * max(1.0, float(np.abs(args[arg]).max()))
    J, fd = jacobian_and_differences(model, args, block, value, arg, h)
    assert rel(J, fd) < 1e-6


def test_H_against_finite_differences_of_delta_q(tri):
    g = tri.true_geometry()
    S = scenario_Sigma(tri)
    q = true_readings(tri, workspace_settings(tri, 6, 7, g), g)
    H, fd = H_and_differences(tri, q, g, S, 1e-5)
    assert rel(H, fd) < 1e-6


def test_forward_kinematics_against_the_closed_form_over_the_workspace(tri):
    """Every point of a 5^3 grid over the reference ranges, the box's corners and 200 random
    workspace states: the model's forward kinematics (Newton on f_c from the first-order
    start) converge, and the closed-form sliders of the pose reached give the settings back,
    with every spherical joint in its leg's plane; the model's inverse transform agrees."""
    g = tri.true_geometry()
    box = tri.scenario["workspace"]
    corners = np.stack(np.meshgrid(*box, indexing="ij"), -1).reshape(-1, 3)
    q_box, p_box = settings(tri, np.concatenate([corners, workspace_states(tri, 200, 5)]), g)
    q_a = np.concatenate([grid(tri, 5), q_box])
    fk = kinematics(tri, q_a, g)
    assert fk.converged.all() and len(q_a) == 125 + 8 + 200
    assert np.abs(slider_readings(tri, fk.p, g) - q_a).max() < 1e-9
    assert np.abs(plane_residuals(tri, fk.p, g)).max() < 1e-9
    assert np.abs(fk.p[125:] - p_box).max() < 1e-9  # the sampler's poses
    inv = inverse(tri, fk.p, g)
    assert inv.converged.all() and np.abs(inv.q_a - q_a).max() < 1e-9
    lo, hi = tri.actuator_limits.T
    assert np.all((q_a > lo) & (q_a < hi))
    # the state box is where the sampler put it
    assert np.all((fk.p[125:, 2:5] >= box[:, 0] - 1e-9) & (fk.p[125:, 2:5] <= box[:, 1] + 1e-9))


def test_parasitic_motions_follow_the_geometry(tri):
    """x, y and rz are not free: they are what the legs' planes impose; the geometry errors
    move them (tens of micrometres) and the sampler's poses carry that."""
    states = workspace_states(tri, 50, 9)
    _, nominal = settings(tri, states)
    _, true = settings(tri, states, tri.true_geometry())
    assert np.abs(nominal[:, :2]).max() > 0.1  # mm, from the tilts alone
    moved = np.abs(true - nominal)[:, [0, 1, 5]]
    assert 1e-3 < moved[:, :2].max() < 1.0 and moved[:, 2].max() > 1e-6
    assert np.abs(true[:, 2:5] - nominal[:, 2:5]).max() == 0.0  # the states themselves


@pytest.mark.parametrize("measure,k", [("points", 6), ("pose", 3), ("probes", 7)])
def test_gauges_span_the_null_space(tmp_path_factory, measure, k):
    model = _variant(tmp_path_factory, measure)
    g = model.true_geometry()
    J = whitened_H(model, workspace_settings(model, 40, 0, g), g)
    _, s, Vt = np.linalg.svd(J)
    # rank n - k, with a clear gap to the weakest identifiable direction
    assert s[-k] < 1e-10 * s[0] and s[-k] < 1e-3 * s[-k - 1]
    gauge = scaled_gauges(model, g)
    assert gauge.shape == (len(g), k)
    # in the null space (directly), and the null space (its SVD estimate is only as sharp
    # as the gap to the weak directions allows)
    unit = gauge / np.linalg.norm(gauge, axis=0)
    assert np.linalg.norm(J @ unit, axis=0).max() < 1e-10 * s[0]
    assert np.degrees(subspace_angles(Vt[-k:].T, gauge)).max() < 1e-3
    assert len(model.parameter_names) - len(model.parameter_sets["all, gauge fixed"]) == k
    fixed = model.index(GAUGE_FIX[measure])
    assert np.linalg.matrix_rank(gauge[fixed]) == k  # the fix removes every gauge direction


def test_weak_directions_are_the_optional_parameters(tri):
    """With every parameter free, six combinations beyond the gauge (of the rail feet, slider
    zeros, leg lengths and axes, seen only through the joints' small radial motion) are weak:
    singular values 1e-7 of the largest over the default workspace, growing with the fourth
    power of the tilt range (16-fold from ±8 to ±16 deg). The default set (the optional rail
    feet, leg lengths and axis azimuths held) has none: every std within 3 tolerances."""
    g = tri.true_geometry()
    q_a = workspace_settings(tri, 60, 1, g)
    ident = practical(tri, q_a, g, scenario_Sigma(tri), tri.parameter_names)
    assert ident.rank == 30
    s = ident.singular_values[:30]
    assert s[-6] < 1e-5 * s[0] < s[-7]
    wide = from_config(
        dict(DEFAULT, workspace=[[-20, 20], [-16, 16], [-16, 16]], name="tripod_wide"), "wide"
    )
    sw = practical(
        wide, workspace_settings(wide, 60, 1, g), g, scenario_Sigma(wide), wide.parameter_names
    ).singular_values
    assert 12 < sw[24] / s[24] < 20 and 12 < sw[29] / s[29] < 20
    names = list(tri.parameter_sets["gauge fixed"])
    J = whitened_H(tri, q_a, g)[:, tri.index(names)]
    assert np.sqrt(np.diag(np.linalg.inv(J.T @ J))).max() < 3


def test_noise_free_recovery_with_a_minimal_gauge_fix(tri):
    """Truth with the gauge fix and the optional parameters at nominal: recovered to 1e-8."""
    held = [p.name for p in tri.parameters if p.extra] + list(GAUGE_FIX["points"])
    g = truth_with_nominal(tri, held)
    fit = noise_free_fit(tri, workspace_settings(tri, 60, 3, g), g, GAUGE_FIX["points"])
    assert fit.converged and fit.chi2 < 1e-10
    assert rel(fit.g, g) < 1e-8, np.abs(fit.g - g).max()


@pytest.mark.parametrize(
    "text,expect",
    [
        ('kind = "tripod"\nlegs = 6\n', r"key 'legs' must be an array of 3"),
        ('kind = "tripod"\nrails = [[0, 0]]\n', r"key 'rails' must be an array of 3 x 2"),
        ('kind = "tripod"\nmeasure = "angles"\n', r"key 'measure' must be 'points', 'pose'"),
        ('kind = "tripod"\nlinks = 3\n', r"unknown key 'links'"),
        ('kind = "tripod"\n[tolerance]\nbase = 0.1\n', r"\[tolerance\] unknown key 'base'"),
        ('kind = "tripod"\nsigma_sliders = 0\n', r"key 'sigma_sliders' must be a positive"),
        ('kind = "tripod"\ntravel = [-10, 10]\n', r"workspace needs slider readings outside"),
        ('kind = "tripod"\nlegs = [50, 50, 50]\n', r"do not reach the home pose"),
        ('kind = "tripod"\nmeasure = "probes"\nprobe_zero = [1, 2]\n', r"'probe_zero' must be"),
        ('kind = "tripod"\naxes = [[0, 0, 1], [1, 0, 0], [1, 0, 0]]\n', r"across its rail"),
        ('kind = "tripod"\nsensors = ["x"]\n', r"key 'sensors' must list 3 distinct"),
        ('kind = "tripod"\nmeasure = "probes"\nprobes = []\n', r"'probes' must be an array"),
    ],
)
def test_bad_model_files_through_the_cli(tmp_path, monkeypatch, capsys, text, expect):
    check_bad_model_file(tmp_path / "tripod.toml", text, expect, monkeypatch, capsys)


def _monte_carlo(model, K, trials, seed, prior=None):
    """NEES and std ratios of the gauge-free default parameters (gauge fix and optional
    parameters held at the truth)."""
    names = list(model.parameter_sets["gauge fixed"])
    q_a = workspace_settings(model, K, seed, model.true_geometry())
    return monte_carlo_nees(model, names, q_a, trials, seed, prior)


def test_monte_carlo_in_the_default_workspace(tri):
    """60 random workspace states, 1 um noise on sliders and tracker, 60 trials: NEES of the
    18 free parameters in its 95% band, std ratios within [0.7, 1.3] (a ratio's sampling std
    is 9% with 60 trials; the slow test has 400)."""
    nees, (lo, hi), ratio = _monte_carlo(tri, K=60, trials=60, seed=31)
    assert lo <= nees <= hi, (nees, lo, hi)
    assert 0.7 <= ratio.min() and ratio.max() <= 1.3, ratio
    assert 0.9 <= np.median(ratio) <= 1.1, ratio


@pytest.mark.slow
def test_monte_carlo_slow_points_and_probes(tri, probes):
    """400 trials. Tracked point: NEES in its 95% band, every std ratio within [0.85, 1.15].
    Probes: weaker (the platform joints' in-plane positions have std up to 17 tolerances at
    60 poses), the NEES far above its band; with the tolerance prior, in it."""
    nees, (lo, hi), ratio = _monte_carlo(tri, K=60, trials=400, seed=7)
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)
    nees, (lo, hi), _ = _monte_carlo(probes, K=60, trials=200, seed=8)
    assert nees > 2 * hi, (nees, hi)
    nees, (lo, hi), ratio = _monte_carlo(probes, K=60, trials=400, seed=9, prior="tolerances")
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)


@pytest.mark.slow
def test_monte_carlo_small_workspace_needs_the_prior():
    """A small workspace (±5 mm, ±2 deg): the tracked point's NEES is far above its band
    (the weak directions couple in at second order, as in the hexapod's small workspace);
    the tolerance prior bounds them and the NEES is back in its band."""
    small = from_config(
        dict(DEFAULT, workspace=[[-5, 5], [-2, 2], [-2, 2]], name="tripod_small"), "small"
    )
    nees, (lo, hi), _ = _monte_carlo(small, K=60, trials=100, seed=5)
    assert nees > 10 * hi, (nees, hi)
    nees, (lo, hi), ratio = _monte_carlo(small, K=60, trials=400, seed=6, prior="tolerances")
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)


def test_readme_worked_example(capsys, monkeypatch, tmp_path):
    """The README's tripod example runs and prints what the README shows."""
    from .readme_examples import run_worked_example

    run_worked_example("A model file: the 3-PRS tripod", capsys, monkeypatch, tmp_path)
