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
