"""The command line end to end (subprocess): good runs and every kind of bad input.
Bad input exits with status 2, one clear message, no traceback, nothing overwritten."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"


def redcal(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "redcal.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
    )


def digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def meas(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "meas.csv"
    r = redcal("simulate", "--model", "tetra2dof", "--grid", "5", "--seed", "3", "--out", out)
    assert r.returncode == 0, r.stderr
    return out


def test_version_and_help():
    r = redcal("--version")
    assert r.returncode == 0 and r.stdout.startswith("redcal ")
    from redcal.commands import NAMES

    for cmd in NAMES:
        h = redcal(cmd, "--help")
        assert h.returncode == 0 and "example:" in h.stdout, cmd
    top = redcal("--help")
    # argparse %-formats each sub-command's one-line help: a bare % once printed a dict here
    assert top.returncode == 0 and "option_strings" not in top.stdout
    assert "predicted 95% regions" in " ".join(top.stdout.split())


def test_demo(tmp_path):
    r = redcal("demo", "--json", tmp_path / "demo.json", "--report", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    demo = json.loads((tmp_path / "demo.json").read_text())
    assert demo["claim_holds"] is False and "l_post" not in demo["free"]
    assert (tmp_path / "rep" / "report.html").stat().st_size > 50_000
    assert "REFUTED" in r.stdout and "0.62 l_post - 0.62 h_apex - 0.47 a_base" in r.stdout
    assert "Fixed at nominal: l_post" in r.stdout


def test_simulate_then_calibrate_json(meas, tmp_path):
    out = tmp_path / "r.json"
    before = digest(meas)
    r = redcal(
        "calibrate",
        meas,
        "--fix",
        "l_post",
        "--json",
        out,
        "--truth",
        DATA / "tetra2dof_demo_truth.json",
    )
    assert r.returncode == 0, r.stderr
    assert digest(meas) == before
    res = json.loads(out.read_text())
    for key in (
        "parameters",
        "free",
        "covariance",
        "chi2",
        "dof",
        "iterations",
        "converged",
        "form",
        "provenance",
    ):
        assert key in res, key
    assert res["form"] == "ml" and res["converged"] and res["dof"] == 65
    assert len(res["covariance"]) == len(res["free"]) == 10 and "l_post" not in res["free"]
    p = {d["name"]: d for d in res["parameters"]}
    assert p["l_post"]["free"] is False and p["a_base"]["std"] > 0
    assert (
        res["provenance"]["data_hash"] == "sha256:" + before
        and res["provenance"]["mechanism"] == "tetra2dof"
    )
    # the result is accepted as a geometry file
    r = redcal("calibrate", meas, "--fix", "l_post", "--geometry", out, "--form", "paper")
    assert r.returncode == 0 and "form paper" in r.stdout


def test_calibrate_options(meas, tmp_path):
    r = redcal("calibrate", meas)
    assert r.returncode == 1 and "--fix l_post" in r.stderr and "Traceback" not in r.stderr
    r = redcal("calibrate", meas, "--prior", "tolerances")
    assert r.returncode == 0 and "prior tolerances" in r.stdout
    r = redcal("calibrate", meas, "--fix", "l_post", "--robust", "huber")
    assert r.returncode == 0 and "down-weighted poses" in r.stdout
    r = redcal(
        "calibrate", meas, "--fix", "l_post", "--method", "online", "--json", tmp_path / "o.json"
    )
    assert r.returncode == 0 and "online (iSAM2)" in r.stdout
    assert json.loads((tmp_path / "o.json").read_text())["free"][0] == "a_base"
    r = redcal("calibrate", meas, "--fix", "l_post", "--extra-params", "off_sx", "off_sy", "off_sz")
    assert r.returncode == 0 and "off_sz" in r.stdout


def test_online_stream(meas, tmp_path):
    out, js = tmp_path / "u.csv", tmp_path / "o.json"
    r = redcal("online", meas, "--fix", "l_post", "--out", out, "--json", js)
    assert r.returncode == 0, r.stderr
    import pandas as pd

    rows = pd.read_csv(out)
    assert len(rows) == 25 and rows["n"].tolist() == list(range(1, 26))
    assert rows["a_base_std"].isna().iloc[0] and np.isfinite(rows["a_base_std"].iloc[-1])
    batch = redcal("calibrate", meas, "--fix", "l_post", "--json", tmp_path / "b.json")
    assert batch.returncode == 0
    a, b = (json.loads(p.read_text()) for p in (js, tmp_path / "b.json"))
    for pa, pb in zip(a["parameters"], b["parameters"], strict=True):
        assert abs(pa["estimate"] - pb["estimate"]) <= 1e-6 * max(1.0, abs(pb["estimate"]))


def _bad(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


HEADER = "qx,qy,sx,sy,sz\n"
ROW = "9.5,9.5,0.0,0.0,140.0\n"


@pytest.mark.parametrize(
    "text,expect",
    [
        ("", "empty"),
        (HEADER, "no data rows"),
        ("qx,qy,sx,sy\n9.5,9.5,0,0\n", "missing column 'sz'"),
        ("qx,qy,sx,sy,zs\n9.5,9.5,0,0,140\n", "missing column 'sz' (found 'zs': misspelt?)"),
        (
            HEADER + ROW + "9.5,abc,0,0,140\n",
            "row 2 (line 3), column 'qy': value 'abc' is not a finite number",
        ),
        (HEADER + "9.5,9.5,nan,0,140\n", "row 1 (line 2), column 'sx'"),
        (HEADER + "9.5,9.5,0,inf,140\n", "row 1 (line 2), column 'sy'"),
        (
            HEADER + "25.0,9.5,0,0,140\n",
            "row 1 (line 2), column 'qx': 25 is outside the reachable range",
        ),
        ("pose," + HEADER.strip() + "\na," + ROW + "a," + ROW, "duplicate pose id 'a'"),
        (
            HEADER.strip() + ",t\n" + ROW.strip() + ",2\n" + ROW.strip() + ",1\n",
            "column 't': timestamp 1 is earlier",
        ),
        (HEADER.strip() + ",extra\n" + ROW.strip() + ",1\n", "unexpected column 'extra'"),
    ],
)
def test_bad_measurement_files(tmp_path, text, expect):
    path = _bad(tmp_path, text)
    before = digest(path)
    r = redcal("calibrate", path, "--fix", "l_post")
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert expect in r.stderr and str(path) in r.stderr
    assert "Traceback" not in r.stderr and digest(path) == before


@pytest.mark.parametrize(
    "args,expect",
    [
        (["--model", "tetra3dof"], "unknown model 'tetra3dof'"),
        (["--fix", "l_pots"], "unknown parameter(s) l_pots"),
        (["--sigma-a", "-1"], "--sigma-a must be a positive number"),
        (["--sigma-s", "0"], "--sigma-s must be a positive number"),
        (["--prior", "nofile.json"], "nofile.json: no such file"),
        (["--form", "exact"], "invalid choice"),
    ],
)
def test_bad_options(meas, args, expect):
    r = redcal("calibrate", meas, *args)
    assert r.returncode == 2 and expect in r.stderr and "Traceback" not in r.stderr


def test_simulate_bad_input_and_no_overwrite(tmp_path):
    poses = _bad(tmp_path, "qx,qy\n1.5,1.5\n9,30\n", "poses.csv")
    before = digest(poses)
    r = redcal("simulate", "--poses", poses, "--out", tmp_path / "m.csv")
    assert (
        r.returncode == 2
        and "row 2, column 'qy': 30 is outside" in r.stderr
        and str(poses) in r.stderr
    )
    r = redcal("simulate", "--poses", poses, "--out", poses)
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr and digest(poses) == before
    good = _bad(tmp_path, "qx,qy\n1.5,1.5\n9,10\n", "good.csv")
    r = redcal("simulate", "--poses", good, "--seed", "1", "--out", tmp_path / "m.parquet")
    assert r.returncode == 0, r.stderr
    r = redcal("calibrate", tmp_path / "m.parquet", "--fix", "l_post")
    assert r.returncode == 1 and "not identifiable" in r.stderr  # two poses are not enough


def test_bad_truth_file(tmp_path):
    truth = _bad(tmp_path, json.dumps({"parameters": {"l_post": "long"}}), "t.json")
    r = redcal("simulate", "--truth", truth, "--out", tmp_path / "m.csv")
    assert r.returncode == 2 and "parameter 'l_post': 'long' is not a finite number" in r.stderr
