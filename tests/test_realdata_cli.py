"""redcal calibrate with real-data options (noise estimation, per-pose weights and stds,
units, uncertainty beyond the linear covariance): good runs and bad input (exit 2)."""

import json

import pytest

from .test_cli import meas, redcal  # noqa: F401 (meas is a fixture)


def test_estimate_noise_json_and_report(meas, tmp_path):  # noqa: F811
    out, rep = tmp_path / "r.json", tmp_path / "rep"
    r = redcal(
        "calibrate", meas, "--model", "tetra2dof", "--fix", "l_post", "--estimate-noise",
        "--json", out, "--report", rep,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "noise estimated per reading group" in r.stdout
    noise = json.loads(out.read_text())["noise"]
    assert set(noise["groups"]) == {"actuators", "probes"}
    for v in noise["groups"].values():
        assert v["ci"][0] < v["sigma"] < v["ci"][1] and v["redundancy"] > 5
    assert "Reading noise (variance components)" in (rep / "report.html").read_text()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--estimate-noise", "--method", "online"], "--estimate-noise needs --method batch"),
        (["--estimate-noise", "--form", "paper"], "--estimate-noise needs --form ml"),
    ],
)
def test_real_data_flag_misuse(meas, flags, message):  # noqa: F811
    r = redcal("calibrate", meas, "--model", "tetra2dof", "--fix", "l_post", *flags)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr


def test_uncertainty_bootstrap_and_profile_cli(meas, tmp_path):  # noqa: F811
    out = tmp_path / "b.json"
    r = redcal(
        "calibrate", meas, "--model", "tetra2dof", "--fix", "l_post", "--uncertainty",
        "bootstrap", "--n-boot", "20", "--json", out, "--report", tmp_path / "rep",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "uncertainty by bootstrap (20 replicates)" in r.stdout
    unc = json.loads(out.read_text())["uncertainty"]
    assert unc["method"] == "bootstrap" and len(unc["parameters"]) == 10
    assert all(p["std"] > 0 and p["lower"] < p["upper"] for p in unc["parameters"])
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "Uncertainty beyond the linear covariance (bootstrap)" in html
    r = redcal(
        "calibrate", meas, "--model", "tetra2dof", "--fix", "l_post", "--uncertainty", "profile"
    )
    assert r.returncode == 0, r.stderr
    assert "uncertainty by profile" in r.stdout


def test_weights_and_units_cli(meas, tmp_path):  # noqa: F811
    import pandas as pd

    frame = pd.read_csv(meas)
    ref = redcal("calibrate", meas, "--model", "tetra2dof", "--fix", "l_post", "--json",
                 tmp_path / "ref.json")  # fmt: skip
    assert ref.returncode == 0, ref.stderr
    m = frame.copy()
    for c in ("qx", "qy", "sx", "sy", "sz"):
        m[c] = m[c] / 1000.0
    m["w"] = 1.0
    m.to_csv(tmp_path / "m.csv", index=False, float_format="%.17g")
    r = redcal("calibrate", tmp_path / "m.csv", "--model", "tetra2dof", "--fix", "l_post",
               "--units", "m", "--json", tmp_path / "m.json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    a = json.loads((tmp_path / "ref.json").read_text())["parameters"]
    b = json.loads((tmp_path / "m.json").read_text())["parameters"]
    for pa, pb in zip(a, b, strict=True):
        assert pb["estimate"] == pytest.approx(pa["estimate"], rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(
    "edit, flags, message",
    [
        ({"w": "0"}, [], "column 'w': weight 0 is not positive"),
        ({"w": "x"}, [], "column 'w': value 'x' is not a finite number"),
        ({}, ["--uncertainty", "bootstrap", "--n-boot", "1"], "--n-boot must be at least 2"),
        ({}, ["--uncertainty", "profile", "--robust", "huber"], "with --robust use bootstrap"),
        ({}, ["--uncertainty", "bootstrap", "--method", "online"], "needs --method batch"),
        ({"w": "1e308"}, ["--method", "online"], "weight 1e+308 is above 1e+12"),
        ({}, ["--units", "inch"], "invalid choice"),
    ],
)
def test_real_data_bad_input(meas, tmp_path, edit, flags, message):  # noqa: F811
    import pandas as pd

    frame = pd.read_csv(meas, dtype=str)
    for col, value in edit.items():
        frame[col] = "1"
        frame.loc[4, col] = value
    path = tmp_path / "bad.csv"
    frame.to_csv(path, index=False)
    r = redcal("calibrate", path, "--model", "tetra2dof", "--fix", "l_post", *flags)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in r.stderr and "Traceback" not in r.stderr


def _readme_section():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    return re.search(r"### Unknown noise, weights, units and uncertainty\n(.*?)\n### ", text, re.S)[
        1
    ]


def test_readme_noise_commands_run(tmp_path):
    import re
    import shlex

    block = re.search(r"```sh\n(.*?)```", _readme_section(), re.S)[1]
    for line in block.strip().splitlines():
        argv = shlex.split(line)
        assert argv[0] == "redcal"
        r = redcal(*argv[1:], cwd=tmp_path)
        assert r.returncode == 0, (line, r.stderr)
    noise = json.loads((tmp_path / "noise.json").read_text())
    assert noise["noise"]["groups"]["actuators"]["ci"][0] < 1e-4
    assert noise["uncertainty"]["method"] == "bootstrap"


def test_readme_noise_python_example_runs(capsys):
    import re

    import numpy as np

    block = re.search(r"```python\n(.*?)```", _readme_section(), re.S)[1]
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # the project's own README, not data
    r, b = namespace["r"], namespace["b"]
    ci = r.noise.ci
    assert np.all((ci[:, 0] < [1e-4, 1e-5]) & ([1e-4, 1e-5] < ci[:, 1])), ci
    assert b.n + b.failed == 50
    assert "uncertainty by profile" in capsys.readouterr().out
