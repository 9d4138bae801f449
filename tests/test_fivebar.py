"""The planar 5R five-bar (``fivebar``): Jacobians and H against finite differences, the
model's forward kinematics against the closed forms over the workspace, the camera's
base-frame gauge in the null space, noise-free recovery, model files, and Monte Carlo."""

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.fivebar import (
    DEFAULT,
    GAUGE_FIX,
    forward_points,
    from_config,
    inverse_angles,
    workspace_points,
    workspace_settings,
)
from redcal.estimation.models import load_model
from redcal.estimation.simulate import grid, true_readings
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
def five():
    return load_model("fivebar")


@pytest.fixture(scope="module")
def camera(tmp_path_factory):
    path = tmp_path_factory.mktemp("camera") / "fivebar_camera.toml"
    path.write_text('kind = "fivebar"\nname = "fivebar_camera"\ncamera = true\n')
    return load_model(str(path))


def test_sizes_groups_and_one_code_path(five, camera, tmp_path):
    assert len(five.parameters) == 10 and len(camera.parameters) == 13 and five.spec == "fivebar"
    # pose (x, y), two encoders, two passive distal angles, four closures: 2 DoF
    assert (five.n_p, five.n_a, five.n_c, five.n_fc, five.n_s) == (2, 2, 2, 4, 2)
    assert (five.dof, five.redundancy) == (2, 2)
    assert five.reading_groups == {"encoders": ("q1", "q2"), "camera": ("u", "v")}
    assert five.reading_units == ("rad", "rad", "mm", "mm")
    assert five.gauges is None and set(camera.gauges) == {"base frame"}
    path = tmp_path / "fivebar.toml"
    path.write_text('kind = "fivebar"\n')
    assert load_model(str(path)).fingerprint == five.fingerprint
    assert from_config(DEFAULT, tmp_path).fingerprint == five.fingerprint
    # readings 0 at home
    assert np.abs(inverse_angles(five, [DEFAULT["home"]])).max() < 1e-12


def _state(model, K=8, seed=4):
    g = model.true_geometry()
    P = workspace_points(model, K, seed)
    q_a = inverse_angles(model, P, g)
    fk = kinematics(model, q_a, g)
    rng = np.random.default_rng(seed)
    return P + 1e-3 * rng.standard_normal(P.shape), q_a, fk.q_c + 1e-4, g


@pytest.mark.parametrize("which", ["five", "camera"])
@pytest.mark.parametrize(
    "block,value,arg",
    [
        ("A_c", "f_c", 0),
        ("B_a", "f_c", 1),
        ("B_c", "f_c", 2),
        ("L_c", "f_c", 3),
        ("A_s", "f_s", 0),
        ("L_s", "f_s", 3),
    ],
)
def test_jacobians_against_finite_differences(request, which, block, value, arg):
    model = request.getfixturevalue(which)
    args = list(_state(model))
    h = 1e-6 * max(1.0, float(np.abs(args[arg]).max()))
    J, fd = jacobian_and_differences(model, args, block, value, arg, h)
    assert rel(J, fd) < 1e-6


def test_H_against_finite_differences_of_delta_q(five):
    g = five.true_geometry()
    S = scenario_Sigma(five)
    q = true_readings(five, workspace_settings(five, 6, 7, g), g)
    H, fd = H_and_differences(five, q, g, S, 1e-6)
    assert rel(H, fd) < 1e-6


def test_forward_and_inverse_against_the_closed_forms(five):
    """Every point of a 9 x 9 grid over the reference ranges and the settings of 200 random
    end-joint positions: the model's forward kinematics (Newton on f_c with the passive
    angles) converge to the circles' intersection, the closed-form inverse gives the
    settings back, and the model's inverse transform agrees."""
    g = five.true_geometry()
    P = workspace_points(five, 200, 5)
    q_a = np.concatenate([grid(five, 9), inverse_angles(five, P, g)])
    fk = kinematics(five, q_a, g)
    assert fk.converged.all() and len(q_a) == 81 + 200
    assert np.abs(fk.p - forward_points(five, q_a, g)).max() < 1e-9
    assert np.abs(fk.p[81:] - P).max() < 1e-9
    assert np.abs(inverse_angles(five, fk.p, g) - q_a).max() < 1e-12
    inv = inverse(five, fk.p, g, q_c0=fk.q_c)
    assert inv.converged.all() and np.abs(inv.q_a - q_a).max() < 1e-9
    # the passive angles are the distal links' directions
    A, off, l_p = g[:4].reshape(2, 2), g[4:6], g[6:8]
    B = A + l_p[:, None] * np.stack([np.cos(q_a + off), np.sin(q_a + off)], -1)
    d = fk.p[:, None] - B
    assert np.abs(np.arctan2(d[..., 1], d[..., 0]) - fk.q_c).max() < 1e-9
    lo, hi = five.actuator_limits.T
    assert np.all((q_a > lo) & (q_a < hi))


def test_camera_frame_gauge_spans_the_null_space(five, camera):
    g = camera.true_geometry()
    J = whitened_H(camera, workspace_settings(camera, 40, 0, g), g)
    _, s, Vt = np.linalg.svd(J)
    assert s[-3] < 1e-9 * s[0] and s[-3] < 1e-5 * s[-4]  # rank 10 of 13, a clear gap
    gauge = scaled_gauges(camera, g, ["base frame"])
    unit = gauge / np.linalg.norm(gauge, axis=0)
    assert np.linalg.norm(J @ unit, axis=0).max() < 1e-10 * s[0]
    assert np.degrees(subspace_angles(Vt[-3:].T, gauge)).max() < 1e-4
    assert np.linalg.matrix_rank(gauge[camera.index(GAUGE_FIX)]) == 3
    # without the camera frame every parameter is identifiable
    g5 = five.true_geometry()
    s5 = np.linalg.svd(whitened_H(five, workspace_settings(five, 40, 0, g5), g5), compute_uv=False)
    assert s5[-1] > 1e-3 * s5[0]


def test_noise_free_recovery(five, camera):
    g = five.true_geometry()
    q = true_readings(five, workspace_settings(five, 30, 3, g), g)
    fit = Calibrator(five, Sigma_as=scenario_Sigma(five)).fit(q)
    assert fit.converged and rel(fit.g, g) < 1e-10, np.abs(fit.g - g).max()
    # with the camera: truth in the camera-fixed frame, recovered with the gauge fix
    gc = truth_with_nominal(camera, GAUGE_FIX)
    fit = noise_free_fit(camera, workspace_settings(camera, 30, 3, gc), gc, GAUGE_FIX)
    assert fit.converged and rel(fit.g, gc) < 1e-10, np.abs(fit.g - gc).max()


def test_compare_registers_the_camera(tmp_path, capsys):
    """redcal compare on a camera five-bar: the row "registration only" (the camera's pose,
    less --fix) comes first, with its training point error in text and JSON; --no-registration
    leaves it out."""
    import json

    import pandas as pd

    from redcal.cli import main

    path = tmp_path / "camera.toml"
    path.write_text('kind = "fivebar"\nname = "fivebar_camera"\ncamera = true\n')
    model = load_model(str(path))
    g = model.true_geometry()
    g[model.index(list(GAUGE_FIX))] += (3.0, -2.0, 0.02)
    q = true_readings(model, workspace_settings(model, 30, 1, g), g)
    pd.DataFrame(q, columns=model.reading_names).to_csv(tmp_path / "cam.csv", index=False)
    mech = "mechanism: default -cam_x -cam_y -cam_rz"  # the camera held: its gauge fixed
    args = ["compare", str(tmp_path / "cam.csv"), "--model", str(path), "--set", mech]
    out = tmp_path / "c.json"
    assert main([*args, "--cv", "0", "--fix", "cam_rz", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    rows = json.loads(out.read_text())["candidates"]
    assert [r["candidate"] for r in rows] == ["registration only", "mechanism"]
    assert rows[0]["free"] == ["cam_x", "cam_y"]
    assert set(rows[0]["training"]["points"]) == {"P"}
    assert "registration only      training point P: RMSE" in text
    assert main([*args, "--cv", "0", "--no-registration", "--json", str(out), "--force"]) == 0
    capsys.readouterr()
    assert [r["candidate"] for r in json.loads(out.read_text())["candidates"]] == ["mechanism"]


def test_design_does_not_hang_on_rounding(monkeypatch, capsys, tmp_path):
    """The five-bar is mirror-symmetric: mirrored poses have D-losses equal to rounding,
    which the compiled and numpy kernels round apart. Ties go to the first candidate (and
    the first start), so the README's 12-pose D-optimal design is the same on both."""
    from redcal.cli import main

    designs = []
    for kernel in ("compiled", "numpy"):
        monkeypatch.setenv("REDCAL_KERNEL", kernel)
        out = tmp_path / f"{kernel}.csv"
        assert main(["design", "--model", "fivebar", "--n", "12", "--out", str(out)]) == 0
        designs.append(out.read_text())
    capsys.readouterr()
    assert designs[0] == designs[1]


def test_camera_pose_is_the_registration_baseline(five, camera):
    """With camera = true the camera's pose is the registration set: validate's baseline is
    "registration only" (the camera fitted to the held-out readings, the mechanism nominal),
    and on readings whose camera sits 3 mm and 20 mrad off its nominal pose it predicts
    better than the nominal geometry; without the camera the baseline stays "nominal"."""
    from redcal.estimation.prediction import predict
    from redcal.estimation.validate import validate

    assert camera.parameter_sets["registration"] == GAUGE_FIX
    assert "registration" not in five.parameter_sets
    g = camera.true_geometry()
    g[camera.index(list(GAUGE_FIX))] += (3.0, -2.0, 0.02)
    S = scenario_Sigma(camera)
    rng = np.random.default_rng(4)
    train, held = (
        true_readings(camera, workspace_settings(camera, 30, seed, g), g) for seed in (1, 2)
    )
    train, held = (
        q + rng.standard_normal(q.shape) @ np.linalg.cholesky(S).T for q in (train, held)
    )
    result = Calibrator(camera, fix=list(GAUGE_FIX), Sigma_as=S).fit(train)
    val = validate(result, held)
    assert val.baseline == "registration only"
    bare = held[:, 2:] - predict(camera, held[:, :2], camera.nominal, jacobians=False).s
    nominal_rmse = np.sqrt(np.mean(bare**2))
    assert val.nominal_rmse < 0.2 * nominal_rmse, (val.nominal_rmse, nominal_rmse)
    assert "  registration only" in val.summary()


@pytest.mark.parametrize(
    "text,expect",
    [
        ('kind = "fivebar"\nlinks = 6\n', r"unknown key 'links'"),
        ('kind = "fivebar"\nbase = [[0, 0]]\n', r"key 'base' must be an array of 2 x 2"),
        ('kind = "fivebar"\ndistal = [200, -1]\n', r"'distal' must hold positive lengths"),
        ('kind = "fivebar"\ncamera = 1\n', r"key 'camera' must be true or false"),
        ('kind = "fivebar"\nhome = [0, 600]\n', r"do not reach the home point"),
        ('kind = "fivebar"\nworkspace = [[-60, 60], [-50, 150]]\n', r"do not reach the whole"),
        ('kind = "fivebar"\ntravel = [-10, 10]\n', r"encoder readings outside the 'travel'"),
        ('kind = "fivebar"\n[tolerance]\nbase = -1\n', r"\[tolerance\]: key 'base' must be"),
        ('kind = "fivebar"\nsensors = ["u", "u"]\n', r"key 'sensors' must list 2 distinct"),
    ],
)
def test_bad_model_files_through_the_cli(tmp_path, monkeypatch, capsys, text, expect):
    check_bad_model_file(tmp_path / "fivebar.toml", text, expect, monkeypatch, capsys)


def _monte_carlo(model, K, trials, seed):
    """NEES and std ratios of the gauge-free parameters (the camera's pose at the truth)."""
    names = list(model.parameter_sets["gauge fixed"])
    q_a = workspace_settings(model, K, seed, model.true_geometry())
    return monte_carlo_nees(model, names, q_a, trials, seed)


def test_monte_carlo_in_the_default_workspace(five):
    """40 random workspace points, the reference noise (2e-5 rad, 5 um), 100 trials: NEES of
    the 10 parameters in its 95% band, std ratios within [0.8, 1.2]."""
    nees, (lo, hi), ratio = _monte_carlo(five, K=40, trials=100, seed=21)
    assert lo <= nees <= hi, (nees, lo, hi)
    assert 0.8 <= ratio.min() and ratio.max() <= 1.2, ratio


@pytest.mark.slow
def test_monte_carlo_slow(five, camera):
    """1000 trials, 40 points, with and without the camera frame (fixed at the truth): NEES
    in its 95% band, std ratios within [0.9, 1.1]."""
    for model in (five, camera):
        nees, (lo, hi), ratio = _monte_carlo(model, K=40, trials=1000, seed=3)
        assert lo <= nees <= hi and 0.9 <= ratio.min() and ratio.max() <= 1.1, (nees, ratio)


@pytest.mark.slow
def test_monte_carlo_small_workspace():
    """A small workspace (±10 mm): the linear covariance still holds (NEES in its band)."""
    small = from_config(dict(DEFAULT, workspace=[[-10, 10], [-10, 10]], name="small"), "small")
    nees, (lo, hi), ratio = _monte_carlo(small, K=40, trials=400, seed=4)
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)


def test_readme_worked_example(capsys, monkeypatch, tmp_path):
    """The README's five-bar example runs and prints what the README shows."""
    from .readme_examples import run_worked_example

    run_worked_example("A model file: the 5R five-bar", capsys, monkeypatch, tmp_path)
