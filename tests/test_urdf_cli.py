"""URDF models through the command line (in-process, the console script's main()): the
README's example end to end, the exported URDF checked by pinocchio, and every bad input
(exit 2, one message naming the file, key, link or joint, no traceback)."""

import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from redcal.estimation.models import load_model
from redcal.estimation.simulate import random_settings
from redcal.estimation.urdf import build_chain, export_urdf, read_chain

from redcal.cli import main
from tests.robots import robot_urdf
from tests.test_urdf import truth

README = Path(__file__).resolve().parents[1] / "README.md"


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def section() -> str:
    return re.search(r"### A URDF robot\n(.*?)\n## ", README.read_text(), re.S).group(1)


def exported_points(path: Path, q_a: np.ndarray, names, tools=("redcal_tool",)) -> np.ndarray:
    """Pinocchio's positions of the tool links in the measurement frame (redcal_measurement)
    of an exported URDF, at joints q_a."""
    pm = pin.buildModelFromUrdf(str(path))
    data = pm.createData()
    w = pm.getFrameId("redcal_measurement")
    ids = [pm.getFrameId(t) for t in tools]
    out = []
    for row in q_a:
        q = pin.neutral(pm)
        for name, value in zip(names, row, strict=True):
            q[pm.joints[pm.getJointId(name)].idx_q] = value
        pin.framesForwardKinematics(pm, data, q)
        out.append([(data.oMf[w].inverse() * data.oMf[i]).translation for i in ids])
    return np.array(out)


def test_readme_urdf_example_runs(tmp_path, capsys, monkeypatch):
    """The README's model file and commands, on the UR5 of example-robot-data; the exported
    URDF's kinematics by pinocchio equal the calibrated model's to 1e-9 m."""
    shutil.copy(robot_urdf("ur5"), tmp_path / "ur5.urdf")
    toml = re.search(r"```toml\n(.*?)```", section(), re.S).group(1)
    (tmp_path / "ur5.toml").write_text(toml)
    monkeypatch.chdir(tmp_path)
    for line in re.search(r"```sh\n(.*?)```", section(), re.S).group(1).strip().splitlines():
        argv = shlex.split(line)
        assert argv[0] == "redcal"
        code, _, err = run(capsys, *argv[1:])
        assert code == 0, (line, err)
    result = json.loads((tmp_path / "result.json").read_text())
    model = load_model(str(tmp_path / "ur5.toml"))
    g = model.geometry({p["name"]: p["estimate"] for p in result["parameters"]})
    q_a = random_settings(model, 25, seed=5)
    x = model.points(q_a, g)
    # the calibration predicts new poses as the true geometry (what simulate used) does, to
    # within half the 0.2 mm sensor noise; the nominal geometry misses them by centimetres
    assert result["converged"]
    assert np.abs(x - model.points(q_a, model.true_geometry())).max() < 1e-4
    assert np.abs(x - model.points(q_a, model.nominal)).max() > 1e-2
    exported = exported_points(tmp_path / "ur5_calibrated.urdf", q_a, model.actuator_names)
    assert np.abs(exported - x).max() < 1e-9
    # everything but the chain's origins and the added links is as it was
    before = (tmp_path / "ur5.urdf").read_text()
    after = (tmp_path / "ur5_calibrated.urdf").read_text()
    assert after.count("<link ") == before.count("<link ") + 2
    assert after.count("<transmission") == before.count("<transmission")


def test_export_full_level_with_prismatic_joint_matches_pinocchio(tmp_path):
    """Panda down to a finger (7 revolute joints and a prismatic one), full level, base and
    two tool points, at a geometry far from nominal: the exported URDF's kinematics by
    pinocchio equal the model's to 1e-9 m."""
    joints = read_chain(robot_urdf("panda"), "panda_link0", "panda_leftfinger")
    assert [j.type for j in joints].count("prismatic") == 1
    model = build_chain(
        joints,
        level="full",
        base=True,
        tool=np.array([[0.01, 0.0, 0.02], [0.0, -0.03, 0.05]]),
        urdf=robot_urdf("panda"),
        base_link="panda_link0",
        tip_link="panda_leftfinger",
    )
    g = truth(model, seed=4, scale=20.0)
    out = export_urdf(model, g, tmp_path / "panda_calibrated.urdf")
    q_a = random_settings(model, 25, seed=6)
    x = exported_points(out, q_a, model.actuator_names, ("redcal_tool1", "redcal_tool2"))
    assert np.abs(x - model.points(q_a, g)).max() < 1e-9


# bad input ------------------------------------------------------------------------------------
GOOD = {
    "kind": '"urdf"',
    "urdf": '"robot.urdf"',
    "base_link": '"base_link"',
    "tip_link": '"tool0"',
    "base": "true",
}
FLOATING = """<?xml version="1.0"?>
<robot name="r">
  <link name="base_link"/><link name="a"/><link name="tool0"/>
  <joint name="free_joint" type="{type}"><parent link="base_link"/><child link="a"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="tool0"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>
"""


@pytest.fixture()
def folder(tmp_path):
    shutil.copy(robot_urdf("ur5"), tmp_path / "robot.urdf")
    return tmp_path


def model_file(folder: Path, **changes) -> Path:
    keys = dict(GOOD, **changes)
    text = "\n".join(f"{k} = {v}" for k, v in keys.items() if v is not None)
    path = folder / "model.toml"
    path.write_text(text + "\n")
    return path


@pytest.mark.parametrize(
    "changes, expect",
    [
        (dict(colour='"red"'), "unknown key 'colour'"),
        (dict(tip_link=None), "missing key 'tip_link'"),
        (dict(urdf='"missing.urdf"'), "missing.urdf: URDF file not found"),
        (dict(urdf='"broken.urdf"'), "broken.urdf: not a URDF that can be read"),
        (dict(tip_link='"nowhere"'), "tip_link 'nowhere' is not a link"),
        (dict(base_link='"tool0"', tip_link='"base_link"'), "do not connect"),
        (dict(urdf='"floating.urdf"'), "joint 'free_joint' is of type 'floating'"),
        (dict(urdf='"planar.urdf"'), "joint 'free_joint' is of type 'planar'"),
        (dict(level='"everything"'), "level 'everything' is not one of"),
        (dict(measure='"force"'), "measure 'force' is not one of"),
        (dict(sensors='["x", "y"]'), "sensors names 2 columns"),
        (dict(sigma_s="-1.0"), "sigma_s must be positive"),
        (dict(base="false", base_guess="[0, 0, 0, 0, 0, 0]"), "base_guess needs base = true"),
        (dict(base_guess="[0, 0, 0]"), "base_guess must be a list of 6 numbers"),
        (dict(tool='[0, "a", 0]'), "tool must be a number"),
        (dict(tolerances="{ spin = 1e-3 }"), "tolerances.spin names no parameter and no kind"),
        (dict(sensors='["x", "y", "wrist_1_joint"]'), "'wrist_1_joint' appears twice"),
        (dict(urdf='{ package = "no-such-dist", path = "r.urdf" }'), "'no-such-dist' is not"),
        (
            dict(urdf='{ package = "example-robot-data", path = "none.urdf" }'),
            "package 'example-robot-data' installs no file 'none.urdf'",
        ),
        (dict(urdf='{ package = "example-robot-data" }'), "[urdf] missing key 'path'"),
    ],
)
def test_bad_model_files_exit_2(folder, capsys, changes, expect):
    (folder / "broken.urdf").write_text("<robot name='r'><link name='base_link'>")
    for kind in ("floating", "planar"):
        (folder / f"{kind}.urdf").write_text(FLOATING.format(type=kind))
    path = model_file(folder, **changes)
    code, _, err = run(capsys, "identify", "--model", path, "--grid", "2")
    assert code == 2, err
    assert expect in err and "Traceback" not in err, err
    assert str(path) in err or "urdf" in err


@pytest.fixture()
def calibrated(folder, capsys):
    """A URDF model file, its simulated readings and a calibration result."""
    path = model_file(folder)
    meas, res = folder / "meas.csv", folder / "result.json"
    assert (
        run(capsys, "simulate", "--model", path, "--grid", "2", "--seed", "1", "--out", meas)[0]
        == 0
    )
    fix = ["base.yaw", "wrist_3_joint.offset"]
    code, _, err = run(capsys, "calibrate", meas, "--model", path, "--fix", *fix, "--json", res)
    assert code == 0, err
    return folder, res


def test_export_bad_input_exit_2(calibrated, capsys, tmp_path):
    folder, res = calibrated
    out = folder / "out.urdf"
    assert run(capsys, "export", res, "--urdf", out)[0] == 0
    # an existing output without --force; the input URDF as output
    code, _, err = run(capsys, "export", res, "--urdf", out)
    assert code == 2 and "exists" in err and "Traceback" not in err, err
    code, _, err = run(capsys, "export", res, "--urdf", folder / "robot.urdf", "--force")
    assert code == 2 and "robot.urdf" in err and "Traceback" not in err, err
    assert (folder / "robot.urdf").read_bytes() == robot_urdf("ur5").read_bytes()
    # a result of another kind of model
    other = tmp_path / "tetra.json"
    meas = tmp_path / "tetra.csv"
    assert run(capsys, "simulate", "--grid", "3", "--seed", "1", "--out", meas)[0] == 0
    assert run(capsys, "calibrate", meas, "--fix", "l_post", "--json", other)[0] == 0
    code, _, err = run(capsys, "export", other, "--urdf", tmp_path / "x.urdf")
    assert code == 2 and "not of a URDF model" in err and "Traceback" not in err, err
    # the URDF gone since the calibration; a missing result file
    (folder / "robot.urdf").rename(folder / "moved.urdf")
    code, _, err = run(capsys, "export", res, "--urdf", tmp_path / "y.urdf")
    assert code == 2 and "URDF file not found" in err and "Traceback" not in err, err
    code, _, err = run(capsys, "export", tmp_path / "none.json", "--urdf", tmp_path / "z.urdf")
    assert code == 2 and "none.json" in err and "Traceback" not in err, err
