"""The real TIAGo sessions of data/tiago/ (NOTICE.md) through the command line: the model
file's URDF comes from the installed example-robot-data, the sessions load with their
other columns ignored, the plain calibration matches FIGAROH's independent figures, and
noise estimation (least squares and Huber) finishes with every sigma finite, every estimated
sigma inside its own interval and the undetermined groups held and flagged."""

import importlib.metadata
import json
import math
from pathlib import Path

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import InputError
from redcal.estimation.io import read_measurements
from redcal.estimation.models import load_model
from redcal.studies.realdata import IGNORED_COLUMNS, SESSIONS, TIAGO

from .test_cli import redcal

MODEL = TIAGO / "tiago.toml"
SHORT, LONG = (TIAGO / f for f in SESSIONS.values())
# FIGAROH 1.0.2's training RMSE of marker 1 on these files (NOTICE.md): an independent
# implementation of the same calibration; redcal's ML fit must not do worse
FIGAROH_RMSE = {SHORT: 2.897e-3, LONG: 3.546e-3}


def _no_constant(name):
    raise ValueError(f"non-finite number {name} in the JSON")


def test_model_file_takes_the_urdf_from_the_installed_package():
    m = load_model(str(MODEL))
    installed = {
        Path(f.locate()).resolve()
        for f in importlib.metadata.files("example-robot-data")
        if str(f).endswith("tiago_description/robots/tiago.urdf")
    }
    assert {Path(m.urdf).resolve()} == installed
    assert not any(p.suffix == ".urdf" for p in TIAGO.iterdir())  # CC BY-NC-ND: never copied
    joints = ["torso_lift_joint"] + [f"arm_{i}_joint" for i in range(1, 8)]
    assert m.reading_names == (*joints, "x1", "y1", "z1")
    assert len(m.parameter_names) == 6 + 8 + 3


def test_sessions_load_only_with_their_extra_columns_named(tmp_path):
    m = load_model(str(MODEL))
    with pytest.raises(InputError, match="unexpected column 'x2'"):
        read_measurements(SHORT, m)
    meas = read_measurements(SHORT, m, ignore=IGNORED_COLUMNS)
    assert meas.q.shape == (37, 11)
    with pytest.raises(InputError, match="cannot ignore column.*x1: the model reads them"):
        read_measurements(SHORT, m, ignore=["x1"])


@pytest.mark.parametrize("path", [SHORT, LONG], ids=["37", "62"])
def test_plain_calibration_matches_figaroh(path):
    m = load_model(str(MODEL))
    meas = read_measurements(path, m, ignore=IGNORED_COLUMNS)
    sc = m.scenario
    r = Calibrator(m, fix="auto", sigma_a=sc["sigma_a"], sigma_s=sc["sigma_s"]).fit(meas.q)
    assert len(r.free) == 14  # NOTICE.md: 14 identifiable parameters
    x = m.points(meas.q[:, : m.n_a], r.g).reshape(len(meas.q), 3)
    rmse = np.sqrt(np.mean(np.sum((x - meas.q[:, m.n_a :]) ** 2, axis=1)))
    assert 0.9 * FIGAROH_RMSE[path] < rmse < FIGAROH_RMSE[path], rmse


@pytest.mark.parametrize("path", [SHORT, LONG], ids=["37", "62"])
@pytest.mark.parametrize("robust", [[], ["--robust", "huber"]], ids=["ls", "huber"])
def test_noise_estimation_on_the_real_sessions(path, robust, tmp_path):
    out = tmp_path / "r.json"
    r = redcal(
        "calibrate", path, "--model", MODEL, "--fix", "auto", "--estimate-noise", *robust,
        "--ignore-columns", *IGNORED_COLUMNS, "--json", out, "--report", tmp_path / "rep",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    result = json.loads(out.read_text(), parse_constant=_no_constant)
    noise = result["noise"]
    assert noise["converged"] and noise["inliers_only"] == bool(robust)
    for g, v in noise["groups"].items():
        assert math.isfinite(v["sigma"]) and v["sigma"] > 0, (g, v)
        if v["held"]:  # flagged, said why, at the configured value, no interval
            assert v["held_reason"] and v["ci"] is None and v["dof"] is None, (g, v)
            assert v["sigma"] == pytest.approx(v["configured"], rel=1e-12)
            assert f"group {g}: held at the configured sigma" in r.stdout
        else:
            lo, hi = v["ci"]
            assert 0 < lo < v["sigma"] < hi < math.inf and v["dof"] >= 3, (g, v)
    # NOTICE.md: the marker noise is about 1.5-2 mm per axis on these sessions, far above the
    # configured 0.2 mm; the joint readings' share of the redundancy is far below 1 per pose
    tool = noise["groups"]["tool"]
    assert not tool["held"] and 1.2e-3 < tool["sigma"] < 2.5e-3, tool
    assert noise["groups"]["joints"]["redundancy"] < 0.05 * result["n_poses"]
    assert result["iterations"] < 100  # robust + noise: tens of optimizer iterations
    assert "held" in (tmp_path / "rep" / "report.html").read_text()


def test_readme_tiago_command_runs(tmp_path):
    import re
    import shlex

    text = (TIAGO.parents[1] / "README.md").read_text()
    section = re.search(r"### Real data: a TIAGo arm\n(.*?)\n## ", text, re.S)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S)[1].replace("\\\n", " ")
    argv = shlex.split(block.replace("data/tiago/", f"{TIAGO}/"))
    assert argv[0] == "redcal"
    r = redcal(*argv[1:], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    noise = json.loads((tmp_path / "tiago.json").read_text())["noise"]["groups"]
    assert noise["joints"]["held"] and not noise["tool"]["held"]
