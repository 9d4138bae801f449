"""A result, identifiability or design file is data: redcal re-opens built-in names, model
files and installed plugins from it, and runs the Python code it names (a .py file,
``module:function``) only when the user names the same model with --model."""

import json
import subprocess
import sys

import pytest


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "redcal.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=600,
    )


@pytest.fixture(scope="module")
def planar(tmp_path_factory):
    """A planar2r result and identifiability analysis, and the measurements they came from."""
    d = tmp_path_factory.mktemp("planar")
    model = ("--model", "planar2r")
    r = run("simulate", *model, "--grid", "5", "--seed", "3", "--out", d / "m.csv")
    assert r.returncode == 0, r.stderr
    r = run("calibrate", d / "m.csv", *model, "--json", d / "r.json")
    assert r.returncode == 0, r.stderr
    r = run("identify", *model, "--poses", d / "m.csv", "--json", d / "i.json")
    assert r.returncode == 0, r.stderr
    return d


def planted(planar, tmp_path, spec: str) -> tuple:
    """The result file with its recorded model replaced by ``spec``; the marker file that the
    planted code would create if it were run."""
    marker = tmp_path / "ran"
    (tmp_path / "evil.py").write_text(  # importing it, or calling build(), leaves the marker
        f"from pathlib import Path\nPath({str(marker)!r}).write_text('x')\nbuild = print\n"
    )
    data = json.loads((planar / "r.json").read_text())
    data["provenance"]["model_spec"] = spec
    path = tmp_path / "r.json"
    path.write_text(json.dumps(data))
    return path, marker


def snapshot(folder):
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("how", ["file", "module"])
def test_a_result_naming_python_code_never_runs_it(planar, tmp_path, how):
    spec = str(tmp_path / "evil.py") if how == "file" else "evil:build"
    result, marker = planted(planar, tmp_path, spec)
    before = snapshot(tmp_path)
    for args in (
        ("report", result, "--out", tmp_path / "rep"),
        ("validate", result, planar / "m.csv"),
        ("export", result, "--urdf", tmp_path / "x.urdf"),
    ):
        r = run(*args, cwd=tmp_path)  # cwd: evil.py would be importable as module evil
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr
        assert f"its model {spec} is Python code" in r.stderr and f"--model {spec}" in r.stderr
        assert not marker.exists()
        assert snapshot(tmp_path) == before


def test_the_users_own_model_reopens_it_when_its_hash_matches(planar, tmp_path):
    """The same spec named by the user is used; the recorded hash still has to match."""
    slide = tmp_path / "p2r.py"
    slide.write_text("from redcal.estimation.mechanisms.planar2r import build\n")
    data = json.loads((planar / "r.json").read_text())
    data["provenance"]["model_spec"] = str(slide.resolve())
    result = tmp_path / "r.json"
    result.write_text(json.dumps(data))
    r = run("validate", result, planar / "m.csv", "--model", slide)
    assert r.returncode == 0, r.stderr
    assert "rmse" in r.stdout.lower()
    data["provenance"]["model_hash"] = "0" * 64
    result.write_text(json.dumps(data))
    r = run("validate", result, planar / "m.csv", "--model", slide)
    assert r.returncode == 2 and "made with another version of model" in r.stderr


def test_report_refuses_documents_of_two_models(planar, tmp_path):
    t = tmp_path / "t.csv"
    assert run("simulate", "--grid", "5", "--seed", "1", "--out", t).returncode == 0
    r = run("identify", "--fix", "l_post", "--poses", t, "--json", tmp_path / "ti.json")
    assert r.returncode == 0, r.stderr
    before = snapshot(tmp_path)
    other = tmp_path / "ti.json"
    r = run("report", planar / "r.json", "--identify", other, "--out", tmp_path / "o")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "a report is of one model" in r.stderr and "ti.json" in r.stderr
    assert snapshot(tmp_path) == before and not (tmp_path / "o").exists()
    r = run("report", planar / "r.json", "--identify", planar / "i.json", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
