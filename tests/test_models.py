"""A mechanism from anywhere (``redcal.estimation.models.load_model``): a built-in name, the
README's slide as the user's own Python file, ``module:function``, an installed plugin (entry
point) and model files; results re-opened with their model; every bad spec a clear exit 2."""

import json
import os
import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from redcal.estimation.config import check_keys
from redcal.estimation.errors import InputError
from redcal.estimation.mechanisms import get
from redcal.estimation.models import load_model

README = Path(__file__).resolve().parents[1] / "README.md"


def slide_code() -> str:
    """The README's worked mechanism, as the user would save it in slide.py."""
    return re.search(r"### A Python file.*?```python\n(.*?)```", README.read_text(), re.S)[1]


@pytest.fixture
def slide(tmp_path):
    path = tmp_path / "slide.py"
    path.write_text(slide_code())
    return path


def cli(monkeypatch, capsys, *args):
    """``redcal ARGS`` in this process: (exit status, stdout, stderr)."""
    from redcal.cli import main

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # main replaces it
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def run(*args, env=None, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "redcal.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=600,
    )


def test_builtin_name_is_the_registry_model():
    m = load_model("tetra2dof")
    assert m is get("tetra2dof") and m.spec == "tetra2dof"
    assert load_model(" planar2r ").spec == "planar2r"


def test_python_file_through_the_cli_and_back(slide, tmp_path):
    """The README's slide, saved by the user and named by --model, with no package edit: a
    result that records the file and the model's hash, and is re-opened with that model."""
    meas, out = tmp_path / "m.csv", tmp_path / "r.json"
    r = run("simulate", "--model", slide, "--grid", "7", "--seed", "2", "--out", meas)
    assert r.returncode == 0, r.stderr
    r = run("calibrate", meas, "--model", slide, "--json", out, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "redcal calibration of slide" in r.stdout
    data = json.loads(out.read_text())
    model = load_model(str(slide))
    assert data["provenance"]["model_spec"] == str(slide.resolve()) == model.spec
    assert data["provenance"]["model_hash"] == model.fingerprint
    from redcal.estimation.io import read_result

    with pytest.raises(InputError, match=r"r\.json: its model .*slide\.py is Python code.*--model"):
        read_result(out)  # a data file never runs the code it names
    res = read_result(out, model)
    assert res.model is model and res.names == ["scale", "yaw", "x_0", "y_0"]
    truth = model.true_geometry()
    assert np.all(np.abs((res.g - truth)[res.free] / res.bse.to_numpy()) < 4.5)


def test_a_file_is_built_once_and_again_when_it_changes(slide):
    first = load_model(str(slide))
    assert load_model(str(slide)) is first
    text = slide.read_text().replace('"encoder scale factor"', '"the encoder scale"')
    slide.write_text(text)
    os.utime(slide, ns=(time.time_ns(), first_mtime := slide.stat().st_mtime_ns + 10**9))
    assert slide.stat().st_mtime_ns == first_mtime
    again = load_model(str(slide))
    assert again is not first and again.spec == first.spec


def test_changed_model_file_is_refused(slide, tmp_path, monkeypatch, capsys):
    meas, out = tmp_path / "m.csv", tmp_path / "r.json"
    assert (
        cli(monkeypatch, capsys, "simulate", "--model", slide, "--grid", "5", "--out", meas)[0] == 0
    )
    assert cli(monkeypatch, capsys, "calibrate", meas, "--model", slide, "--json", out)[0] == 0
    # a changed tolerance changes the model's hash: the result no longer matches its model
    slide.write_text(
        slide_code().replace('Parameter("x_0", 0.0, "mm", 0.1', 'Parameter("x_0", 0.0, "mm", 0.2')
    )
    os.utime(slide, ns=(time.time_ns(), slide.stat().st_mtime_ns + 10**9))
    from redcal.estimation.io import read_result

    with pytest.raises(
        InputError, match=r"r\.json: made with another version of model .*slide\.py"
    ):
        read_result(out, load_model(str(slide)))
    code, _, err = cli(
        monkeypatch, capsys, "report", out, "--model", slide, "--out", tmp_path / "rep"
    )
    assert code == 2 and "r.json" in err and "model hash" in err
    code, _, err = cli(monkeypatch, capsys, "calibrate", meas, "--model", slide, "--geometry", out)
    assert code == 2 and "r.json: made with another model" in err
    slide.unlink()  # the model is gone: the result cannot be re-opened
    with pytest.raises(InputError, match=r"slide\.py: no such model file"):
        read_result(out, load_model(str(slide)))


def test_result_without_spec_falls_back_to_the_builtin_name(tmp_path, monkeypatch, capsys):
    from redcal.estimation.results import CalibrationResult

    meas, out = tmp_path / "m.csv", tmp_path / "r.json"
    args = ("--model", "planar2r")
    assert cli(monkeypatch, capsys, "simulate", *args, "--grid", "4", "--out", meas)[0] == 0
    assert cli(monkeypatch, capsys, "calibrate", meas, *args, "--json", out)[0] == 0
    data = json.loads(out.read_text())
    assert data["provenance"]["model_spec"] == "planar2r"
    del data["provenance"]  # as written before model specs were recorded
    res = CalibrationResult.from_dict(data)
    assert res.model is get("planar2r")
    assert np.allclose(res.g[res.free], [p["estimate"] for p in data["parameters"] if p["free"]])


def test_module_function(tmp_path, monkeypatch):
    m = load_model("redcal.estimation.mechanisms.planar2r:build")
    assert m.spec == "redcal.estimation.mechanisms.planar2r:build" and m.name == "planar2r"
    assert m.fingerprint == get("planar2r").fingerprint
    assert load_model("redcal.estimation.mechanisms.planar2r:build") is m
    (tmp_path / "usermech.py").write_text(slide_code())
    monkeypatch.syspath_prepend(str(tmp_path))
    assert load_model("usermech:build").name == "slide"


def test_installed_plugin_entry_point(tmp_path):
    """A plugin installed by pip is a dist-info folder with an entry point in the group
    redcal.mechanisms; here one made by hand on PYTHONPATH, in a fresh process."""
    (tmp_path / "slideplugin.py").write_text(slide_code())
    info = tmp_path / "slideplugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: slideplugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[redcal.mechanisms]\nslide = slideplugin:build\n")
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])
    )
    code = (
        "from redcal.estimation.models import load_model, known_models\n"
        "m = load_model('slide'); print(m.name, m.spec, m.n_q)\n"
        "print(load_model('entry-point:slide') is m, 'slide' in known_models())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["slide", "entry-point:slide", "3", "True", "True"]
    r = run("identify", "--model", "slide", "--grid", "6", env=env)
    assert r.returncode == 0, r.stderr
    assert "scale" in r.stdout


BAD_PY = {
    "syntax.py": ("def build(:\n", r"cannot import the model: SyntaxError: .*\(line 1\)"),
    "raises.py": (
        "import math\n\nX = math.sqrt(-1)\n",
        r"cannot import the model: ValueError: math domain error \(line 3: X = math.sqrt\(-1\)\)",
    ),
    "missing.py": ("import no_such_module_here\n", r"ModuleNotFoundError: No module named"),
    "nobuild.py": ("x = 1\n", r"defines no function build\(\)"),
    "notmech.py": ("def build():\n    return 42\n", r"returned int, not a Mechanism"),
    "buildfails.py": (
        "def build():\n    return {}['x']\n",
        r"building the model failed: KeyError: 'x' \(line 2: return \{\}\['x'\]\)",
    ),
}


@pytest.mark.parametrize("name", BAD_PY)
def test_bad_python_files_through_the_cli(tmp_path, monkeypatch, capsys, name):
    text, expect = BAD_PY[name]
    path = tmp_path / name
    path.write_text(text)
    code, _, err = cli(monkeypatch, capsys, "identify", "--model", path)
    assert code == 2 and "Traceback" not in err, err
    assert str(path) in err and re.search(expect, err), err


BAD_TOML = {
    "syntax.toml": ('kind = "hexapod"\nlegs = = 2\n', r"not valid TOML \(.*line \d+, column \d+"),
    "nokind.toml": (
        "x = 1\n",
        r"missing key 'kind' \(one of hexapod, tripod, fivebar, delta, dh, urdf\)",
    ),
    "kind.toml": (
        'kind = "octopod"\n',
        r"unknown kind 'octopod' \(known kinds: hexapod, tripod, fivebar, delta, dh, urdf\)",
    ),
}


@pytest.mark.parametrize("name", BAD_TOML)
def test_bad_model_files_through_the_cli(tmp_path, monkeypatch, capsys, name):
    text, expect = BAD_TOML[name]
    path = tmp_path / name
    path.write_text(text)
    code, _, err = cli(
        monkeypatch, capsys, "simulate", "--model", path, "--out", tmp_path / "o.csv"
    )
    assert code == 2 and "Traceback" not in err, err
    assert str(path) in err and re.search(expect, err), err
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize(
    "spec,expect",
    [
        ("no/such/mech.py", r"no/such/mech\.py: no such model file"),
        ("no_such.toml", r"no_such\.toml: no such model file"),
        ("nosuchmech", r"unknown model 'nosuchmech': not a built-in \(tetra2dof, planar2r"),
        (
            "no_such_pkg.mod:build",
            r"no_such_pkg\.mod:build: cannot import module 'no_such_pkg\.mod'",
        ),
        ("redcal.estimation.mechanisms.planar2r:nothing", r"has no function 'nothing'"),
        (
            "entry-point:nosuch",
            r"no installed plugin 'nosuch' in entry-point group redcal\.mechanisms",
        ),
    ],
)
@pytest.mark.parametrize("command", ["calibrate", "online", "identify", "design", "simulate"])
def test_bad_specs_on_every_command(tmp_path, monkeypatch, capsys, spec, expect, command):
    data = Path(__file__).resolve().parents[1] / "data" / "tetra2dof_demo.csv"
    args = {
        "calibrate": [data],
        "online": [data],
        "identify": [],
        "design": ["--n", "5", "--out", tmp_path / "d.csv"],
        "simulate": ["--out", tmp_path / "s.csv"],
    }[command]
    code, _, err = cli(monkeypatch, capsys, command, *args, "--model", spec)
    assert code == 2 and "Traceback" not in err and re.search(expect, err), err


def test_check_keys_names_the_file_and_the_key():
    check_keys({"kind": "x", "a": 1}, ["a"], ["b"], "m.toml")
    with pytest.raises(InputError, match=r"m\.toml: missing key 'a'"):
        check_keys({"b": 1}, ["a"], ["b"], "m.toml")
    with pytest.raises(InputError, match=r"m\.toml: unknown key 'c' \(known keys: a, b, kind\)"):
        check_keys({"a": 1, "c": 2}, ["a"], ["b"], "m.toml")
    with pytest.raises(InputError, match=r"m\.toml: \[measure\] unknown key 'kind'"):
        check_keys({"kind": 1}, [], [], "m.toml", section="measure")


# the README's "Your machine" section, executed -------------------------------------------
def readme_blocks(heading: str) -> dict[str, list[str]]:
    """The fenced code blocks of one README subsection, by language."""
    text = README.read_text()
    body = re.search(rf"### {re.escape(heading)}\n(.*?)(?=\n##)", text, re.S)[1]
    out: dict[str, list[str]] = {}
    for lang, code in re.findall(r"```(\w+)\n(.*?)```", body, re.S):
        out.setdefault(lang, []).append(code)
    return out


def commands(block: str) -> list[list[str]]:
    import shlex

    lines = [shlex.split(line) for line in block.splitlines() if line.strip()]
    assert all(line[0] == "redcal" for line in lines)
    return [line[1:] for line in lines]


def test_readme_python_file_example(tmp_path, monkeypatch, capsys):
    blocks = readme_blocks("A Python file")
    (tmp_path / "slide.py").write_text(blocks["python"][0])
    monkeypatch.chdir(tmp_path)
    for args in commands(blocks["sh"][0]):
        code, _, err = cli(monkeypatch, capsys, *args)
        assert code == 0, (args, err)
    assert (tmp_path / "slide-report" / "report.html").exists()
    assert json.loads((tmp_path / "slide.json").read_text())["model"] == "slide"


def test_readme_hexapod_model_file_example(tmp_path, monkeypatch, capsys):
    blocks = readme_blocks("A model file: the hexapod")
    (tmp_path / "hexapod.toml").write_text(blocks["toml"][0])
    monkeypatch.chdir(tmp_path)
    model = load_model("hexapod.toml")
    assert model.fingerprint == get("hexapod").fingerprint  # "the built-in is this file"
    exec(compile(blocks["python"][0], "README.md", "exec"), {})  # the project's own README
    for args in commands(blocks["sh"][0]):
        code, out, err = cli(monkeypatch, capsys, *args)
        assert code == 0, (args, err)
    res = json.loads((tmp_path / "hexapod.json").read_text())
    assert len(res["free"]) == 39 and res["provenance"]["model_spec"] == str(
        (tmp_path / "hexapod.toml").resolve()
    )
    from redcal.estimation.io import read_result

    assert read_result(tmp_path / "hexapod.json").model is model
    # neither the gauge fixed nor a prior: refused, naming the platform frame's parameters
    code, _, err = cli(monkeypatch, capsys, "calibrate", "hexapod.csv", "--model", "hexapod.toml")
    assert code == 1 and "not identifiable" in err, err


def test_readme_plugin_example(tmp_path):
    """The README's pyproject entry point, installed as pip would (a dist-info folder with
    entry_points.txt), the slide as mymachines/slide.py, the README's command run."""
    import tomllib

    blocks = readme_blocks("A plugin")
    points = tomllib.loads(blocks["toml"][0])["project"]["entry-points"]["redcal.mechanisms"]
    package = tmp_path / "mymachines"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "slide.py").write_text(slide_code())
    info = tmp_path / "mymachines-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mymachines\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in points.items())
    (info / "entry_points.txt").write_text("[redcal.mechanisms]\n" + lines)
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])
    )
    for args in commands(blocks["sh"][0]):
        r = run(*args, env=env, cwd=tmp_path)
        assert r.returncode == 0, (args, r.stderr)
        assert "scale" in r.stdout


def test_fingerprint_and_kernel_key_print_each_equation_once(monkeypatch):
    """The fingerprint (in result files) is the SHA-256 of the model's sympy text, as it was
    defined; f_c and f_s are printed once per object for it and the kernel's key together,
    and a replaced model prints its own."""
    import dataclasses
    import hashlib

    import sympy as sp
    from redcal.estimation.mechanisms import planar2r

    m = planar2r.build()
    symbols = (*m.p, *m.q_a, *m.q_c, *m.g)
    parts = [m.name, *(sp.srepr(s) for s in symbols), sp.srepr(m.f_c), sp.srepr(m.f_s)]
    parts += ["" if m.tool is None else sp.srepr(m.tool)]
    parts += [f"{q.name}|{q.nominal!r}|{q.unit}|{q.tolerance!r}|{q.extra}" for q in m.parameters]
    parts += list(m.reading_names)
    want = hashlib.sha256("\n".join(parts).encode()).hexdigest()
    printed = []
    srepr = sp.srepr
    monkeypatch.setattr(sp, "srepr", lambda e: printed.append(e) or srepr(e))
    assert m.fingerprint == want
    definition = m.block_definition()
    assert m.block_definition() == definition and f"|{srepr(m.f_s)}" in definition
    assert sum(e is m.f_c for e in printed) == 1 and sum(e is m.f_s for e in printed) == 1
    one = dict(sensor_names=m.sensor_names[:1], reading_units=None, groups=None)
    other = dataclasses.replace(m, f_s=m.f_s[:1, :], tracked_points=None, **one)
    assert other.block_definition() != definition
    assert other.block_definition().endswith(f"|{srepr(m.f_s[:1, :])}")
