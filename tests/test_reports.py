"""Reports: the HTML, every PNG and every CSV are produced and non-trivial, the numbers in
them are the inputs' (checked against the library objects and independent computations),
sections without input are left out, the page renders in headless Chromium, and
``redcal report`` handles good and bad input through the CLI."""

from __future__ import annotations

import base64
import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.identifiability import analyse
from redcal.estimation.io import InputError, read_measurements
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import random_settings, simulate
from redcal.reports.html import write_report
from redcal.reports.screenshot import chromium, screenshot
from redcal.reports.workspace import std_map, tool_points, tool_std
from scipy import stats

from .conftest import scenario

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "data" / "tetra2dof_demo.csv"


# inputs: real results of the library --------------------------------------------------
@pytest.fixture(scope="module")
def demo(tetra):
    meas = read_measurements(DEMO, tetra)
    g, S, _, _ = scenario(tetra)
    fit = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(meas.q, meas.pose)
    ident = analyse(tetra, redundancy(tetra, meas.q, tetra.nominal, S).H, S)
    return meas, S, fit, ident


@pytest.fixture(scope="module")
def online_like(tetra, demo):
    """A history from batch fits on growing prefixes of the demo poses (the format the
    online calibrator writes: n, estimate and std of the free parameters)."""
    meas, S, fit, _ = demo
    history = []
    for n in (10, 15, 20, 25):
        f = Calibrator(tetra, fix=["l_post"], Sigma_as=S, prior="tolerances").fit(meas.q[:n])
        history.append(dict(n=n, estimate=f.g[f.free].tolist(), std=f.bse.tolist()))
    return history


@pytest.fixture(scope="module")
def robust_fit(tetra, demo):
    meas, S, _, _ = demo
    q = meas.q.copy()
    q[7, 3] += 40 * np.sqrt(S[3, 3])  # one gross sensor outlier
    return Calibrator(tetra, fix=["l_post"], Sigma_as=S, robust="huber").fit(q, meas.pose)


@pytest.fixture(scope="module")
def design(tetra):
    q_a = random_settings(tetra, 12, seed=3)
    return dict(
        model="tetra2dof",
        criterion="D",
        n_poses=12,
        poses=q_a.tolist(),
        weights=np.linspace(0.5, 1.5, 12).tolist(),
        criteria=dict(logdet=12.5, trace=3.1e-6),
        parameters=["a_base", "h_apex"],
        std=[0.01, 2e-5],
        verdicts=dict(a_base="identifiable", h_apex="weak"),
        efficiency=dict(bound=0.95, multiplicative=dict(iterations=416)),
        comparison=[dict(design="grid", logdet=10.1), dict(design="optimised", logdet=12.5)],
    )


@pytest.fixture(scope="module")
def full(tmp_path_factory, demo, online_like, robust_fit, design):
    _, _, fit, ident = demo
    result = dict(
        robust_fit.to_dict(),
        history=online_like,
        provenance=dict(redcal_version="test", mechanism="tetra2dof"),
    )
    out = tmp_path_factory.mktemp("full")
    path = write_report(out, result=result, identify=ident.to_dict(), design=design)
    return out, path, result


# what a person would check: pictures and tables --------------------------------------
def _png_ok(data: bytes, name: str) -> None:
    img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), float) / 255
    h, w, _ = img.shape
    assert w >= 400 and h >= 250, (name, w, h)
    assert len(data) > 8000, (name, len(data))
    assert img.std() > 0.05, (name, img.std())  # not blank
    rgb = (img * 255).astype(np.int32).reshape(-1, 3)
    colours = np.unique((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2])
    assert len(colours) > 40, (name, len(colours))


def test_html_embeds_every_png_written(full):
    out, path, _ = full
    page = path.read_text()
    assert path.name == "report.html" and page.startswith("<!DOCTYPE html>")
    pngs = sorted(p.name for p in out.glob("*.png"))
    expected = {
        "estimates",
        "correlation",
        "singular_values",
        "residuals",
        "weights",
        "poses",
        "tool_std_map",
        "history",
        "design_poses",
    }
    assert expected <= {p[:-4] for p in pngs}, pngs
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(embedded) == len(pngs)
    files = {p: (out / p).read_bytes() for p in pngs}
    for blob in embedded:
        data = base64.b64decode(blob)
        assert data in files.values()
    for name, data in files.items():
        _png_ok(data, name)


def test_html_is_self_contained(full):
    page = full[1].read_text()
    assert not re.search(r'(src|href)="(?!data:|#)', page), "external resource referenced"
    assert "<script" not in page


def test_every_csv_parses(full):
    out = full[0]
    csvs = sorted(out.glob("*.csv"))
    assert {
        "calibration.csv",
        "correlation.csv",
        "singular_values.csv",
        "indices.csv",
        "residuals.csv",
        "poses.csv",
        "tool_std_map.csv",
        "history.csv",
        "design_poses.csv",
    } <= {p.name for p in csvs}
    for p in csvs:
        frame = pd.read_csv(p)
        assert len(frame) > 0 and frame.shape[1] >= 2, p.name


def test_calibration_table_is_the_result(full, robust_fit):
    cal = pd.read_csv(full[0] / "calibration.csv").set_index("parameter")
    est, std = robust_fit.params, robust_fit.bse
    z = stats.norm.ppf(0.975)
    np.testing.assert_allclose(cal.loc[est.index, "estimate"], est, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cal.loc[est.index, "std"], std, rtol=1e-12)
    np.testing.assert_allclose(cal.loc[est.index, "ci95 lower"], est - z * std, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cal.loc[est.index, "ci95 upper"], est + z * std, rtol=0, atol=1e-12)
    assert cal.loc["l_post", "status"] == "fixed" and np.isnan(cal.loc["l_post", "std"])


def test_residuals_and_weights_are_the_result(full, robust_fit):
    res = pd.read_csv(full[0] / "residuals.csv")
    cols = [f"{c} [std]" for c in robust_fit.model.reading_names]
    np.testing.assert_allclose(res[cols].to_numpy(), robust_fit.residuals, atol=1e-12)
    np.testing.assert_allclose(res["chi2"], np.sum(robust_fit.residuals**2, axis=1), rtol=1e-10)
    np.testing.assert_allclose(res["weight"], robust_fit.weights, atol=1e-12)
    assert res["weight"][7] < 0.5 and "Robust weights" in full[1].read_text()  # the outlier


def test_identifiability_section(full, demo):
    page, ident = full[1].read_text(), demo[3]
    assert ident.rank == 10  # at nominal the grid misses one direction (the project's finding)
    for combo in ident.null_combinations():
        assert combo in page
    sv = pd.read_csv(full[0] / "singular_values.csv")
    np.testing.assert_allclose(sv["singular value"], ident.singular_values, rtol=1e-12)
    assert list(sv["class"]).count("not identifiable") == 1
    idx = pd.read_csv(full[0] / "indices.csv").set_index("index")["value"]
    s, m = ident.singular_values, ident.n_poses
    assert idx["O2"] == pytest.approx(s[-1] / s[0], rel=1e-10)
    assert idx["O1"] == pytest.approx(np.prod(s) ** (1 / len(s)) / np.sqrt(m), rel=1e-8)


def test_poses_and_tool_path(full, demo, tetra):
    meas = demo[0]
    poses = pd.read_csv(full[0] / "poses.csv")
    np.testing.assert_allclose(poses[["qx [mm]", "qy [mm]"]], meas.q[:, :2], atol=1e-12)
    # the tool point of tetra2dof is the apex the sensors read (no sensor offsets here):
    # the model's path at the estimate agrees with the readings to the noise level
    apex = poses[[f"tool point {c} [mm]" for c in "xyz"]].to_numpy()
    assert np.max(np.abs(apex - meas.q[:, 2:])) < 1e-3


def test_history_csv_is_the_history(full, online_like):
    hist = pd.read_csv(full[0] / "history.csv")
    assert sorted(hist["n"].unique()) == [10, 15, 20, 25]
    last = hist[hist["n"] == 25]["estimate"].to_numpy()
    np.testing.assert_allclose(last, online_like[-1]["estimate"], rtol=0, atol=1e-12)


def test_design_section_tolerates_its_input(full, design):
    page = full[1].read_text()
    got = pd.read_csv(full[0] / "design_poses.csv")
    np.testing.assert_allclose(got[["qx [mm]", "qy [mm]"]], np.array(design["poses"]), atol=1e-12)
    assert "Pose design" in page and "comparison" in page and "optimised" in page
    per = pd.read_csv(full[0] / "design_parameters.csv")  # per-parameter lists, one table
    assert list(per.columns) == ["parameter", "std", "verdicts"] and per["verdicts"][1] == "weak"
    eff = pd.read_csv(full[0] / "design_efficiency.csv").set_index("field")["value"]
    assert float(eff["multiplicative.iterations"]) == 416  # nested objects flattened


def test_history_before_the_first_covariance(tmp_path, demo, online_like):
    """The online calibrator writes std None until it has a covariance: left blank."""
    history = [dict(online_like[0], std=None)] + online_like[1:]
    out = tmp_path / "h"
    write_report(out, result=dict(demo[2].to_dict(), history=history))
    hist = pd.read_csv(out / "history.csv")
    assert hist[hist["n"] == 10]["std"].isna().all() and hist[hist["n"] > 10]["std"].notna().all()
    assert (out / "history.png").exists()


# the workspace map against finite differences ------------------------------------------
@pytest.mark.parametrize("name", ["tetra2dof", "planar2r"])
def test_tool_std_against_finite_differences(name, tetra, planar):
    model = tetra if name == "tetra2dof" else planar
    g = model.true_geometry()
    free = model.index(list(model.default_names[1:]))
    rng = np.random.default_rng(5)
    A = rng.standard_normal((len(free), len(free)))
    cov = (A @ A.T + np.eye(len(free))) * 1e-8
    q_a = random_settings(model, 6, seed=8)
    D = np.empty((6, model.tool.shape[0], len(free)))
    for j, i in enumerate(free):
        h = 1e-5
        gp, gm = g.copy(), g.copy()
        gp[i] += h
        gm[i] -= h
        D[:, :, j] = (tool_points(model, q_a, gp).t - tool_points(model, q_a, gm).t) / (2 * h)
    expected = np.sqrt(np.einsum("kij,jl,kil->ki", D, cov, D))
    np.testing.assert_allclose(tool_std(model, q_a, g, free, cov), expected, rtol=1e-6)


def test_std_map_grid_is_tool_std(tetra, demo):
    fit = demo[2]
    smap = std_map(tetra, fit.g, fit.free, fit.covariance, n=7)
    settings = smap.settings
    direct = np.linalg.norm(tool_std(tetra, settings, fit.g, fit.free, fit.covariance), axis=1)
    np.testing.assert_allclose(smap.norm.ravel(), direct, rtol=1e-12)
    assert smap.norm[0, 0] == pytest.approx(direct[0])  # (qx, qy) = lower-left corner
    np.testing.assert_allclose(settings[0], tetra.actuator_ranges[:, 0])


# sections without input ---------------------------------------------------------------
def test_sections_without_input_are_left_out(tmp_path, demo):
    _, _, fit, ident = demo
    out = tmp_path / "result_only"
    page = write_report(out, result=fit.to_dict()).read_text()
    names = {p.stem for p in out.glob("*.png")}
    assert {"estimates", "correlation", "residuals", "poses", "tool_std_map"} <= names
    assert not names & {"singular_values", "weights", "history", "design_poses"}
    assert "Not shown" in page and "no identifiability analysis given" in page
    assert "not an online run" in page and "no robust loss was used" in page

    out = tmp_path / "identify_only"
    page = write_report(out, identify=ident.to_dict()).read_text()
    names = {p.stem for p in out.glob("*.png")}
    assert names == {"singular_values", "correlation"}
    assert not (out / "calibration.csv").exists() and "no calibration result given" in page


def test_second_mechanism_report(tmp_path, planar):
    g, S, q_a, _ = scenario(planar)
    fit = Calibrator(planar, Sigma_as=S).fit(simulate(planar, q_a, g, S, seed=4))
    out = tmp_path / "planar"
    write_report(out, result=fit.to_dict())
    poses = pd.read_csv(out / "poses.csv")
    assert "q1 [rad]" in poses.columns and "tool point y [mm]" in poses.columns
    for p in out.glob("*.png"):
        _png_ok(p.read_bytes(), p.name)


def test_wrong_input_kinds_are_refused(tmp_path, demo):
    _, _, fit, ident = demo
    with pytest.raises(InputError, match="not a calibration result"):
        write_report(tmp_path, result=ident.to_dict())
    with pytest.raises(InputError, match="not an identifiability analysis"):
        write_report(tmp_path, identify=fit.to_dict())
    bad = fit.to_dict()
    bad["covariance"] = bad["covariance"][:-1]
    with pytest.raises(InputError, match="covariance"):
        write_report(tmp_path, result=bad)
    with pytest.raises(ValueError, match="needs a result"):
        write_report(tmp_path)


# the page in a browser ----------------------------------------------------------------
@pytest.mark.skipif(chromium() is None, reason="headless Chromium not installed")
def test_renders_in_headless_chromium(full, tmp_path):
    shot = tmp_path / "shot.png"
    screenshot(full[1], shot, 1200, 3000)
    img = np.asarray(Image.open(shot).convert("RGB"), float) / 255
    assert img.shape[:2] == (3000, 1200)
    assert img.std() > 0.05  # not a blank page
    top, bottom = img[:1500], img[1500:]
    assert top.std() > 0.05 and bottom.std() > 0.05  # content (figures) all the way down


# through the CLI ----------------------------------------------------------------------
def _redcal(*args, cwd=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "redcal.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env=env,
    )


def test_cli_report_end_to_end(tmp_path, demo):
    result = dict(
        demo[2].to_dict(), provenance=dict(redcal_version="0.1.0", data_hash="sha256:abc")
    )
    (tmp_path / "result.json").write_text(json.dumps(result))
    ident = tmp_path / "identify.json"
    ident.write_text(json.dumps(demo[3].to_dict()))
    r = _redcal("report", tmp_path / "result.json", "--identify", ident, "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    assert "report.html" in r.stderr
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "Provenance" in page and "sha256:abc" in page
    assert "Identifiability and observability" in page and "Residuals" in page


def test_cli_report_bad_json_subprocess(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"model": "tetra2dof", ')
    r = _redcal("report", bad, "--out", tmp_path / "rep")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "bad.json" in r.stderr and "not valid JSON" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize(
    "case, message, named",
    [
        ("missing", "no such file", "nope.json"),
        ("identify as result", "not a calibration result", "identify.json"),
        ("result as identify", "not an identifiability analysis", "result.json"),
        ("list", "expected a JSON object", "bad.json"),
        ("design is identify", "not a design", "identify.json"),
        ("no input", "RESULT.json", None),
    ],
)
def test_cli_report_bad_input(tmp_path, demo, capsys, case, message, named):
    """The same command in-process (cli.main, the code the console script runs)."""
    from redcal.cli import main

    good = tmp_path / "result.json"
    good.write_text(json.dumps(demo[2].to_dict()))
    ident = tmp_path / "identify.json"
    ident.write_text(json.dumps(demo[3].to_dict()))
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    args = {
        "missing": [tmp_path / "nope.json"],
        "identify as result": [ident],
        "result as identify": [good, "--identify", good],
        "list": [bad],
        "design is identify": [good, "--design", ident],
        "no input": [],
    }[case]
    assert main(["report", *map(str, args), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err
    assert message in err and (named is None or named in err), err
    assert not (tmp_path / "rep" / "report.html").exists()


def test_cli_report_help_has_an_example(capsys):
    from redcal.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["report", "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and "example:" in out and "redcal report" in out
