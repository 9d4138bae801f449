"""validate, compare and calibrate --cv on the command line (in-process, through the same
main() as the console script): good runs write the documented JSON keys; bad input exits
with status 2 and one message naming the culprit, no traceback, no file overwritten."""

import json
import re

import numpy as np
import pandas as pd
import pytest

from redcal.cli import main


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("val")
    assert main(["simulate", "--grid", "5", "--seed", "3", "--out", str(d / "cal.csv")]) == 0
    assert main(["simulate", "--grid", "4", "--seed", "4", "--out", str(d / "held.csv")]) == 0
    args = ["calibrate", d / "cal.csv", "--fix", "l_post", "--cv", "5", "--json", d / "r.json"]
    assert main([str(a) for a in args]) == 0
    return d


def test_calibrate_cv_json(files):
    cv = json.loads((files / "r.json").read_text())["cv"]
    assert cv["folds"] == 5 and cv["seed"] == 0 and len(cv["fold"]) == 25
    assert 1e-5 < cv["rmse"] < 2e-4 and set(cv["per_axis"]) == {"sx", "sy", "sz"}


def test_validate_json_and_report(files, capsys):
    out = files / "v.json"
    code, text, err = run(
        capsys,
        "validate",
        files / "r.json",
        files / "held.csv",
        "--json",
        out,
        "--report",
        files / "rep",
    )
    assert code == 0, err
    v = json.loads(out.read_text())
    for key in (
        "rmse",
        "max",
        "nominal_rmse",
        "nominal_max",
        "per_pose",
        "coverage_95",
        "chi2",
        "dof",
        "per_axis",
    ):
        assert key in v
    assert v["dof"] == 16 * 3 and v["rmse"] < v["nominal_rmse"] / 100
    assert "coverage of the predicted 95% regions" in text
    html = (files / "rep" / "report.html").read_text()
    assert "Held-out validation" in html and "Calibration" in html
    code, _, err = run(capsys, "validate", files / "r.json", files / "held.csv", "--json", out)
    assert code == 2 and "exists; refusing to overwrite" in err


def test_validate_bad_input(files, capsys, tmp_path):
    planar = tmp_path / "planar.csv"
    assert main(["simulate", "--model", "planar2r", "--grid", "3", "--out", str(planar)]) == 0
    code, _, err = run(capsys, "validate", files / "r.json", planar)
    assert code == 2 and str(planar) in err and "missing column 'qx'" in err
    far = tmp_path / "far.csv"
    frame = pd.read_csv(files / "held.csv")
    frame.loc[5, "qy"] = 30.0
    frame.to_csv(far, index=False)
    code, _, err = run(capsys, "validate", files / "r.json", far)
    assert code == 2 and str(far) in err and "row 6, column 'qy': 30 is outside" in err
    code, _, err = run(capsys, "validate", files / "held.csv", far)
    assert code == 2 and "held.csv: not valid JSON" in err
    notres = tmp_path / "x.json"
    notres.write_text(json.dumps({"model": "tetra2dof"}))
    code, _, err = run(capsys, "validate", notres, files / "held.csv")
    assert code == 2 and "not a calibration result" in err


def test_compare_table_json_and_report(files, capsys):
    out = files / "c.json"
    code, text, err = run(
        capsys,
        "compare",
        files / "cal.csv",
        "--sets",
        "default",
        "base",
        "--set",
        "offsets: base +off_sx +off_sy +off_sz",
        "--cv",
        "3",
        "--json",
        out,
        "--report",
        files / "crep",
    )
    assert code == 0, err
    c = json.loads(out.read_text())
    assert [r["candidate"] for r in c["candidates"]] == ["default", "base", "offsets"]
    assert c["candidates"][0]["status"] == "rank deficient" and c["choice"] == "base"
    for r in c["candidates"][1:]:
        for key in ("chi2", "dof", "aic", "bic", "cv_rmse", "rank", "condition"):
            assert np.isfinite(r[key])
    assert "The data support 'base'" in text
    assert "Model selection" in (files / "crep" / "report.html").read_text()


@pytest.mark.parametrize(
    "args,expect",
    [
        (["--sets", "base", "fancy"], "unknown parameter or set 'fancy'"),
        (["--set", "x: base +off_sq"], "parameter set 'x': unknown parameter or set 'off_sq'"),
        ([], "give the candidate parameter sets"),
        (["--sets", "base", "--cv", "1"], "--cv must be 0 (none) or at least 2"),
        (["--sets", "base", "--cv", "40"], "--cv 40: more folds than the 25 poses"),
        (["--sets", "base", "--fix", "l_pots"], "--fix: unknown parameter(s) l_pots"),
        (["--sets", "base", "--model", "tetra3dof"], "unknown model 'tetra3dof'"),
    ],
)
def test_compare_bad_input(files, capsys, args, expect):
    code, _, err = run(capsys, "compare", files / "cal.csv", *args)
    assert code == 2 and expect in err and "Traceback" not in err, err


def _readme_section():
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    return re.search(r"### Held-out validation and model selection\n(.*?)\n## ", text, re.S).group(
        1
    )


def test_readme_commands_run(tmp_path, capsys, monkeypatch):
    import re
    import shlex

    block = re.search(r"```sh\n(.*?)```", _readme_section(), re.S).group(1)
    monkeypatch.chdir(tmp_path)
    for line in block.strip().splitlines():
        argv = shlex.split(line)
        assert argv[0] == "redcal"
        code, _, err = run(capsys, *argv[1:])
        assert code == 0, (line, err)
    c = json.loads((tmp_path / "compare.json").read_text())
    assert c["choice"] == "base"  # the demo truth has no probe offsets
    assert (tmp_path / "validation" / "report.html").exists()


def test_readme_python_example_runs(capsys):
    import re

    block = re.search(r"```python\n(.*?)```", _readme_section(), re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # the project's own README, not data
    v, cmp = namespace["v"], namespace["cmp"]
    assert cmp.choice.name == "base" and v.rmse < v.nominal_rmse / 100
    assert "coverage of the predicted 95% regions" in capsys.readouterr().out


def test_compare_estimate_noise(files, capsys):
    code, text, err = run(
        capsys, "compare", files / "cal.csv", "--sets", "base", "base+sensor_offsets",
        "--estimate-noise", "--cv", "0", "--sigma-a", "1e-4", "--sigma-s", "1e-4",
    )  # fmt: skip
    assert code == 0, err
    assert "compared at the noise estimated with 'base+sensor_offsets'" in text
    sig = dict(re.findall(r"(actuators|probes) sigma ([0-9.e-]+)", text))
    # the demo noise (50 nm, 20 nm) is found from starting values of 100 nm
    assert 2.5e-5 < float(sig["actuators"]) < 1e-4 and 1e-5 < float(sig["probes"]) < 4e-5
