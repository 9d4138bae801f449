"""Start-up (issue 17, item 4): what a command imports, read from ``python -X importtime`` in
fresh interpreters (module names, never timings): no sympy on a second run of a URDF chain
or of a cached built-in; the URDF chain's symbols made only where asked for; the CSV reader
without pandas reading what pandas reads."""

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from redcal.estimation.errors import InputError
from redcal.estimation.io import read_measurements
from redcal.estimation.models import load_model
from redcal.studies.realdata import IGNORED_COLUMNS, TIAGO
from redcal.studies.startup import Case, imported, run_once

from .test_bad_input import DEMO

CSV = TIAGO / "qualisys_2021-11-30_static_postures.csv"
MODEL = TIAGO / "tiago.toml"


def modules(stderr: str) -> set[str]:
    """Every module ``-X importtime`` lists."""
    return {
        line.rsplit("|", 1)[1].strip()
        for line in stderr.splitlines()
        if line.startswith("import time:") and "|" in line
    }


def python(args: list[str], env: dict, importtime: bool = False) -> subprocess.CompletedProcess:
    argv = [sys.executable, *(["-X", "importtime"] if importtime else []), *args]
    r = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture
def env(tmp_path):
    return dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"))


def test_importing_calibrate_imports_no_sympy_pandas_or_scipy(env):
    seen = modules(python(["-c", "import redcal.estimation.calibrate"], env, True).stderr)
    assert "redcal.estimation.calibrate" in seen  # the listing is read
    assert not {"sympy", "pandas", "scipy", "symengine", "matplotlib", "yourdfpy"} & seen
    assert "importlib.metadata" not in seen  # redcal.__version__ is read where asked for


def test_second_tiago_calibration_does_not_import_sympy_or_pandas(tmp_path, env):
    argv = ["-m", "redcal.cli", "calibrate", str(CSV), "--model", str(MODEL), "--fix", "auto"]
    argv += ["--ignore-columns", *IGNORED_COLUMNS, "--force", "--json"]
    python([*argv, str(tmp_path / "a.json")], env)
    second = python([*argv, str(tmp_path / "b.json")], env, importtime=True)
    seen = modules(second.stderr)
    assert "redcal.estimation.urdf.chain" in seen
    assert not {"sympy", "pandas", "symengine"} & seen
    a, b = (json.loads((tmp_path / f).read_text())["parameters"] for f in ("a.json", "b.json"))
    free = [p["name"] for p in a if p["free"]]
    assert [p["name"] for p in b if p["free"]] == free and len(free) > 5
    for x, y in zip(a, b, strict=True):  # the cached chain gives the first run's numbers
        assert y["estimate"] == pytest.approx(x["estimate"], rel=1e-12, abs=1e-15)
        if x["free"]:
            assert y["std"] == pytest.approx(x["std"], rel=1e-12)


def test_second_calibration_of_a_builtin_does_not_import_sympy(tmp_path, env):
    argv = ["-m", "redcal.cli", "calibrate", str(DEMO), "--model", "tetra2dof"]
    argv += ["--fix", "l_post", "--force", "--json"]
    first = python([*argv, str(tmp_path / "a.json")], env, importtime=True)
    assert "sympy" in modules(first.stderr)  # built, and its entry written
    second = python([*argv, str(tmp_path / "b.json")], env, importtime=True)
    assert "redcal.estimation.mechanism" in modules(second.stderr)
    seen = modules(second.stderr)
    assert "sympy" not in seen and "scipy.linalg" not in seen  # the start map is cached too
    assert "redcal.estimation.urdf" not in modules(second.stderr)  # the kernel's chain check
    assert second.stdout.replace("b.json", "a.json") == first.stdout
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert b["provenance"]["model_hash"] == a["provenance"]["model_hash"]
    for x, y in zip(a["parameters"], b["parameters"], strict=True):
        assert y["estimate"] == pytest.approx(x["estimate"], rel=1e-12, abs=1e-12)
    assert b["chi2"] == pytest.approx(a["chi2"], rel=1e-12)


def test_chain_symbols_are_made_where_first_asked_for():
    import sympy as sp
    from redcal.estimation.models import _from_toml

    model = load_model(str(MODEL))
    fresh = _from_toml(MODEL.resolve())  # built anew: its symbols are not made yet
    assert not {"p", "q_a", "g", "f_c", "f_s"} & set(vars(fresh))
    q = read_measurements(CSV, fresh, ignore=IGNORED_COLUMNS).q[:5]
    n_a = fresh.n_a
    before = fresh.evaluate_all(q[:, :n_a], q[:, :n_a], np.zeros((5, 0)), fresh.nominal)
    assert not {"p", "q_a", "g", "f_c", "f_s"} & set(vars(fresh))  # evaluated numerically
    joints = fresh.actuator_names
    assert [str(s) for s in fresh.p] == [f"theta_{j}" for j in joints]
    assert [str(s) for s in fresh.q_a] == [f"q_{j}" for j in joints]
    assert [str(s) for s in fresh.g] == list(fresh.parameter_names) and fresh.q_c == ()
    assert fresh.f_c == sp.Matrix(fresh.p) - sp.Matrix(fresh.q_a)
    assert [str(f.func) for f in fresh.f_s] == [f"fk_{s}" for s in fresh.sensor_names]
    assert fresh.f_s[0].args == (*fresh.p, *fresh.g)
    sizes = (fresh.n_p, fresh.n_a, fresh.n_c, fresh.n_s, fresh.n_fc, fresh.n_g)
    assert sizes == (len(fresh.p), 8, 0, fresh.f_s.shape[0], fresh.f_c.shape[0], len(fresh.g))
    after = fresh.evaluate_all(q[:, :n_a], q[:, :n_a], np.zeros((5, 0)), fresh.nominal)
    for k, v in before.items():
        np.testing.assert_array_equal(after[k], v)
    assert fresh.fingerprint == model.fingerprint


@pytest.mark.parametrize("path", [DEMO, CSV], ids=["tetra2dof", "tiago"])
def test_csv_reader_reads_what_pandas_reads(path):
    model = load_model("tetra2dof" if path == DEMO else str(MODEL))
    ignore = () if path == DEMO else IGNORED_COLUMNS
    m = read_measurements(path, model, ignore=ignore)
    frame = pd.read_csv(path)
    np.testing.assert_array_equal(m.q, frame[list(model.reading_names)].to_numpy(float))
    if "pose" in frame:
        assert list(m.pose) == [str(p) for p in frame["pose"]]


def test_csv_with_a_byte_order_mark_blank_lines_and_spaces(tmp_path):
    text = DEMO.read_text().splitlines()
    spaced = [", ".join(line.split(",")) for line in text]
    path = tmp_path / "m.csv"
    path.write_text("\ufeff" + "\n\n".join(spaced) + "\n\n", encoding="utf-8")
    model = load_model("tetra2dof")
    np.testing.assert_array_equal(
        read_measurements(path, model).q, read_measurements(DEMO, model).q
    )


def test_csv_rows_of_the_wrong_length_are_refused(tmp_path):
    lines = DEMO.read_text().splitlines()
    model = load_model("tetra2dof")
    (tmp_path / "long.csv").write_text("\n".join([*lines[:3], lines[3] + ",7", *lines[4:]]))
    with pytest.raises(InputError, match="long.csv: not a readable table .*data row 3"):
        read_measurements(tmp_path / "long.csv", model)
    short = lines[3].rsplit(",", 1)[0]
    (tmp_path / "short.csv").write_text("\n".join([*lines[:3], short, *lines[4:]]))
    with pytest.raises(InputError, match=r"short.csv: row 3 .*column 'sz': value is empty"):
        read_measurements(tmp_path / "short.csv", model)


def test_startup_study_times_to_exit_and_to_the_first_line():
    echo = "import sys; print(sys.stdin.readline().strip(), flush=True); import json"
    seconds, cpu, err = run_once(
        Case("echo", (sys.executable, "-c", echo), stream="x\n"), dict(os.environ)
    )
    assert seconds > 0 and cpu > 0 and err == ""
    burn = "import time; t = time.process_time()\nwhile time.process_time() - t < 0.3: pass"
    _, cpu, _ = run_once(Case("burn", (sys.executable, "-c", burn)), dict(os.environ))
    assert cpu >= 0.3  # the child's own CPU time, not this process's
    _, _, err = run_once(
        Case("json", (sys.executable, "-c", "import json")), dict(os.environ), True
    )
    assert "json" in modules(err) and imported(err) == []
    with pytest.raises(RuntimeError, match="exit 3"):
        run_once(Case("fails", (sys.executable, "-c", "raise SystemExit(3)")), dict(os.environ))
