"""Serial arms from DH tables (``kind = "dh"``, built-in ``ur5dh``): the chain against the
DH product written out directly (standard and modified, revolute and prismatic), the
exported URDF read back by the URDF family and by pinocchio, the gauges in the null space,
noise-free recovery, model files, and Monte Carlo."""

import numpy as np
import pinocchio as pin
import pytest
from redcal.estimation import dh, urdf
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.identifiability import practical
from redcal.estimation.models import load_model
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import inverse, kinematics
from scipy.linalg import subspace_angles

from tests.families import (
    check_bad_model_file,
    scaled_gauges,
    scenario_Sigma,
    whitened_H,
)
from tests.robots import pin_points

# the PUMA 560 in the modified convention (Craig): a, alpha, d, theta offset, type
PUMA = """kind = "dh"
convention = "modified"
table = [
  [0.0, 0, 0.0, 0, "revolute"],
  [0.0, -90, 0.0, 0, "revolute"],
  [0.4318, 0, 0.15005, 0, "revolute"],
  [0.0203, -90, 0.4318, 0, "revolute"],
  [0.0, 90, 0.0, 0, "revolute"],
  [0.0, -90, 0.0, 0, "revolute"],
]
"""
# a table with prismatic joints and theta offsets (a cylindrical arm with a wrist)
CYLINDER = """kind = "dh"
convention = "{convention}"
table = [
  [0.05, 0, 0.3, 10, "revolute"],
  [0.0, -90, 0.2, 30, "prismatic"],
  [0.02, 90, 0.4, -20, "prismatic"],
  [0.0, 45, 0.1, 15, "revolute"],
]
limits = [[-170, 170], [0.0, 0.3], [-0.2, 0.2], [-120, 120]]
tool = [0.01, 0.02, 0.05]
base = true
level = "{level}"
"""


def _load(tmp_path, text, name="arm"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_model(str(path))


def _truth(model, seed=5, scale=0.5):
    rng = np.random.default_rng(seed)
    g = model.nominal + scale * np.minimum(model.tolerances, 1e-2) * rng.standard_normal(
        len(model.g)
    )
    if "base.x" in model.parameter_names:
        g[model.index(["base.x", "base.y", "base.z", "base.roll", "base.pitch", "base.yaw"])] = [
            1.5,
            -0.4,
            0.2,
            0.1,
            -0.2,
            np.pi / 3,
        ]
    return g


def _flange_points(model, table, kinds, convention, q, g):
    """The tool points by the DH product written out (``dh.dh_transforms``), with g's joint
    offsets added to the joint variables and g's base in front (scipy's xyz Euler angles)."""
    from scipy.spatial.transform import Rotation

    v = dict(zip(model.parameter_names, g, strict=True))
    offsets = np.array([v[f"{n}.offset"] for n in model.actuator_names])
    T = dh.dh_transforms(convention, table, kinds, q + offsets)
    if "base.x" in v:
        B = np.eye(4)
        B[:3, :3] = Rotation.from_euler(
            "xyz", [v[f"base.{a}"] for a in ("roll", "pitch", "yaw")]
        ).as_matrix()
        B[:3, 3] = [v[f"base.{a}"] for a in "xyz"]
        T = B @ T
    tool = np.array([v[f"tool.{a}"] for a in "xyz"])
    return np.einsum("kij,j->ki", T[:, :3, :3], tool) + T[:, :3, 3]


def _settings(model, seed=1):
    return np.concatenate([grid(model, 3), dh.workspace_settings(model, 200, seed)])


@pytest.fixture(scope="module")
def ur5():
    return load_model("ur5dh")


def test_sizes_and_one_code_path(ur5, tmp_path):
    assert ur5.spec == "ur5dh" and isinstance(ur5, urdf.SerialChain)
    assert ur5.actuator_names == tuple(f"joint{i}" for i in range(1, 7))
    assert ur5.parameter_names[:6] == (
        "base.x",
        "base.y",
        "base.z",
        "base.roll",
        "base.pitch",
        "base.yaw",
    )
    assert len(ur5.parameters) == 6 + 6 + 3 and ur5.length_unit == "m"
    assert ur5.base_link == "base_link" and ur5.tip_link == "flange"
    assert _load(tmp_path, 'kind = "dh"\n', "ur5dh").fingerprint == ur5.fingerprint
    assert dh.from_config(dh.DEFAULT, tmp_path).fingerprint == ur5.fingerprint


@pytest.mark.parametrize(
    "which,convention",
    [("ur5", "standard"), ("puma", "modified"), ("cyl", "standard"), ("cyl", "modified")],
)
def test_chain_against_the_dh_product(ur5, tmp_path, which, convention):
    """Every point of a 3^n grid and 200 random settings, at a true geometry (offsets, base
    1.5 m and 60 deg away, tool): the URDF chain built from the table equals the product of
    the DH matrices to 1e-12 m."""
    if which == "ur5":
        model, text = ur5, None
        table, kinds = dh.parse_table(dh.DEFAULT, "ur5")
    else:
        text = (
            PUMA
            if which == "puma"
            else CYLINDER.format(convention=convention, level="joint_offset")
        )
        model = _load(tmp_path, text)
        import tomllib

        table, kinds = dh.parse_table(tomllib.loads(text), "table")
    g = _truth(model)
    q = _settings(model)
    x = _flange_points(model, table, kinds, convention, q, g)
    assert np.abs(model.points(q, g)[:, 0] - x).max() < 1e-12


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_exported_urdf_reads_back_to_the_same_kinematics(tmp_path, convention):
    """The DH model at the full level exported to URDF at a true geometry (calibrated joint
    origins with the offsets folded in, base and tool links): pinocchio from
    ``redcal_measurement`` to ``redcal_tool`` at the readings, and the URDF family reading
    the nominal export back, give the model's points to 1e-12 m."""
    model = _load(tmp_path, CYLINDER.format(convention=convention, level="full"))
    g = _truth(model)
    q = _settings(model)
    out = urdf.export_urdf(model, g, tmp_path / "calibrated.urdf")
    pm = pin.buildModelFromUrdf(str(out))
    data = pm.createData()
    frames = pm.getFrameId("redcal_measurement"), pm.getFrameId("redcal_tool")
    points = []
    for row in q:
        conf = pin.neutral(pm)
        for name, value in zip(model.actuator_names, row, strict=True):
            conf[pm.joints[pm.getJointId(name)].idx_q] = value
        pin.framesForwardKinematics(pm, data, conf)
        points.append((data.oMf[frames[0]].inverse() * data.oMf[frames[1]]).translation)
    assert np.abs(np.array(points) - model.points(q, g)[:, 0]).max() < 1e-12
    # the nominal chain as URDF, read by the URDF family and by pinocchio
    nominal = tmp_path / "nominal.urdf"
    nominal.write_text(urdf.chain_urdf(model))
    joints = urdf.read_chain(nominal, "base_link", "flange")
    back = urdf.build_chain(joints, level="full", base=True, tool=[0.01, 0.02, 0.05])
    assert back.parameter_names == model.parameter_names
    assert np.abs(back.points(q, g) - model.points(q, g)).max() < 1e-12
    # pinocchio on the nominal file: the nominal joint origins, g's offsets, base and tool
    g_nom = model.nominal.copy()
    moved = [
        i
        for i, n in enumerate(model.parameter_names)
        if n.endswith(".offset") or n.startswith(("base.", "tool."))
    ]
    g_nom[moved] = g[moved]
    x_pin, _ = pin_points(nominal, model, q, g_nom)
    assert np.abs(x_pin - model.points(q, g_nom)).max() < 1e-12


def test_forward_and_inverse_over_the_workspace(ur5):
    g = ur5.true_geometry()
    q = _settings(ur5)
    fk = kinematics(ur5, q, g)
    assert fk.converged.all() and np.abs(fk.p - q).max() < 1e-12
    inv = inverse(ur5, q, g)
    assert inv.converged.all() and np.abs(inv.q_a - q).max() < 1e-12
    lo, hi = ur5.actuator_limits.T
    assert np.all((q > lo) & (q < hi))


@pytest.mark.parametrize("level", ["joint_offset", "full"])
def test_gauges_lie_in_the_null_space(ur5, tmp_path, level):
    model = ur5 if level == "joint_offset" else _load(tmp_path, 'kind = "dh"\nlevel = "full"\n')
    g = _truth(model)
    J = whitened_H(model, dh.workspace_settings(model, 60, 2), g, scenario_Sigma(model))
    gauge = scaled_gauges(model, g)
    assert np.abs(J @ gauge).max() < 1e-9 * np.abs(J).max()
    if level == "joint_offset":  # here the gauges are the whole null space
        _, s, Vt = np.linalg.svd(J)
        k = gauge.shape[1]
        assert k == 2 and s[-k] < 1e-9 * s[0] < s[-k - 1] * 1e-2
        assert np.degrees(subspace_angles(Vt[-k:].T, gauge)).max() < 1e-6


def test_noise_free_recovery(ur5):
    """Readings at the scenario's truth, identify's dependent parameters held at the truth,
    the base found by registration: the rest recovered to 1e-9 of the tolerances."""
    g = ur5.true_geometry()
    q = true_readings(ur5, dh.workspace_settings(ur5, 40, 3), g)
    S = scenario_Sigma(ur5)
    dependent = practical(ur5, q[:, : ur5.n_a], ur5.nominal, S).dependent
    assert len(dependent) == 2
    g0 = ur5.start(q)
    g0[ur5.index(dependent)] = g[ur5.index(dependent)]
    fit = Calibrator(ur5, fix=dependent, Sigma_as=S, g0=g0).fit(q)
    assert fit.converged
    err = np.abs(fit.g - g)[fit.free] / ur5.tolerances[fit.free]
    assert err.max() < 1e-9


@pytest.mark.parametrize(
    "text,expect",
    [
        ('kind = "dh"\nlinks = 6\n', r"unknown key 'links'"),
        (
            'kind = "dh"\nconvention = "craig"\n',
            r"key 'convention' must be one of standard, modified",
        ),
        (
            'kind = "dh"\ntable = [[0, 0, 0, "revolute"]]\n',
            r"key 'table', row 1: expected \[a, alpha",
        ),
        ('kind = "dh"\ntable = [[0, 0, 0, 0, "spherical"]]\n', r"key 'table', row 1"),
        ('kind = "dh"\nlimits = [[0, 1]]\n', r"key 'limits' must list \[low, high\] for 6 joints"),
        (
            'kind = "dh"\njoint_names = ["a", "a", "b", "c", "d", "e"]\n',
            r"'joint_names' must list 6",
        ),
        ('kind = "dh"\nlevel = "dh"\n', r"level 'dh' is not one of joint_offset, full"),
        ('kind = "dh"\nsensors = ["x"]\n', r"sensors names 1 columns"),
    ],
)
def test_bad_model_files_through_the_cli(tmp_path, monkeypatch, capsys, text, expect):
    check_bad_model_file(tmp_path / "arm.toml", text, expect, monkeypatch, capsys)


def _monte_carlo(model, K, trials, seed):
    """NEES and std ratios of the free parameters (identify's dependent ones fixed), each
    noisy copy of the readings at K random settings fitted by the Calibrator from the truth
    (the URDF family's Monte Carlo)."""
    from tests.test_urdf import monte_carlo

    S = scenario_Sigma(model)
    g = model.true_geometry()
    q0 = true_readings(model, dh.workspace_settings(model, K, seed), g)
    dependent = practical(model, q0[:, : model.n_a], g, S).dependent
    return monte_carlo(model, g, S, q0, dependent, trials, seed)


def test_monte_carlo_ur5(ur5):
    """40 random settings at the reference noise (20 urad, 20 um), 100 trials."""
    nees, (lo, hi), ratio = _monte_carlo(ur5, K=40, trials=100, seed=31)
    assert lo <= nees <= hi, (nees, lo, hi)
    assert 0.8 <= ratio.min() and ratio.max() <= 1.2, ratio


@pytest.mark.slow
def test_monte_carlo_ur5_long_and_full(ur5, tmp_path):
    """500 trials at the joint_offset level; 300 at the full level (60 settings)."""
    nees, (lo, hi), ratio = _monte_carlo(ur5, K=60, trials=500, seed=7)
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)
    full = _load(tmp_path, 'kind = "dh"\nname = "ur5dh_full"\nlevel = "full"\n')
    nees, (lo, hi), ratio = _monte_carlo(full, K=60, trials=300, seed=8)
    assert lo <= nees <= hi and 0.85 <= ratio.min() and ratio.max() <= 1.15, (nees, ratio)


def test_registration_only_baseline(ur5):
    """The DH arm's base and tool are its registration set: with the tracker 0.2 m and
    0.3 rad away from the nominal base, validate's baseline is "registration only" (base and
    tool fitted to the held-out readings, the joints nominal), far better than the bare
    nominal geometry, and the calibration better than both."""
    from redcal.estimation.prediction import predict
    from redcal.estimation.validate import validate

    S = scenario_Sigma(ur5)
    g = ur5.true_geometry()
    g[ur5.index(["base.x", "base.y", "base.yaw"])] += (0.2, -0.1, 0.3)
    rng = np.random.default_rng(5)
    train, held = (true_readings(ur5, dh.workspace_settings(ur5, 40, seed), g) for seed in (1, 2))
    train, held = (
        q + rng.standard_normal(q.shape) @ np.linalg.cholesky(S).T for q in (train, held)
    )
    result = Calibrator(ur5, fix="auto", Sigma_as=S).fit(train)
    val = validate(result, held)
    assert val.baseline == "registration only"
    bare = held[:, ur5.n_a :] - predict(ur5, held[:, : ur5.n_a], ur5.nominal, jacobians=False).s
    assert val.nominal_rmse < 0.05 * np.sqrt(np.mean(bare**2)), val.nominal_rmse
    assert val.rmse < val.nominal_rmse


def test_readme_model_file_is_the_built_in(ur5, tmp_path):
    import re

    from .readme_examples import section

    toml = re.search(r"```toml\n(.*?)```", section("A DH table"), re.S).group(1)
    assert _load(tmp_path, toml, "arm").fingerprint == ur5.fingerprint


def test_readme_worked_example(capsys, monkeypatch, tmp_path):
    from .readme_examples import run_worked_example

    run_worked_example("A DH table", capsys, monkeypatch, tmp_path)
