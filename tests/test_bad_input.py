"""The bad-input table: every command, every kind of bad input (files, flags, model files,
priors, geometry files, result files, output paths).

Each row runs the command line in-process (``redcal.cli.main``) inside a scratch folder that
holds one good measurement file, one good result and whatever the row adds, and asserts:
exit status 2, no traceback, a message that names the culprit, and that not one file in the
folder was created, changed or removed. A few rows also run as a real subprocess, so the
installed entry point is held to the same rules.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from redcal.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "data" / "tetra2dof_demo.csv"
GOOD = DEMO.read_text()
HEADER, *ROWS = GOOD.splitlines()


def _csv(edit_row: int | None = None, column: str | None = None, value: str = "") -> str:
    """The demo file with one cell replaced (row 0 = first data row)."""
    cols = HEADER.split(",")
    rows = [r.split(",") for r in ROWS]
    if edit_row is not None:
        rows[edit_row][cols.index(column)] = value
    return "\n".join([HEADER, *(",".join(r) for r in rows)]) + "\n"


def _drop(column: str, rename: str | None = None) -> str:
    cols = HEADER.split(",")
    j = cols.index(column)
    keep = [i for i in range(len(cols)) if i != j or rename]
    head = [rename if i == j else c for i, c in enumerate(cols) if i in keep]
    body = [",".join(r.split(",")[i] for i in keep) for r in ROWS]
    return "\n".join([",".join(head), *body]) + "\n"


PRIOR_OK = {"names": ["a_base"], "mean": [30.0], "covariance": [[0.01]]}
ONLINE_STATE = ["online", "demo.csv", "--fix", "l_post", "--state", "s.npz"]
HELD = object()  # a lock file this process holds (as another run on the same state would)


class State(NamedTuple):
    """A good online state (``online demo.csv --fix l_post --state s.npz --jsonl --out``),
    and the output it promised."""

    npz: bytes
    out: bytes


def _edit_state(state: State, drop: str | None = None, out: Path | None = None) -> bytes:
    """The good state with one array dropped, or recorded as having written ``out``."""
    with np.load(io.BytesIO(state.npz)) as z:
        arrays = {k: z[k] for k in z.files if k != drop}
    if out is not None:
        header = json.loads(str(arrays["header"]))
        header["extra"]["out"] = str(out.resolve())
        arrays["header"] = np.array(json.dumps(header))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _weighted(row: int, value: str) -> str:
    """The demo file with a weight column, all 1 but ``value`` in data row ``row``."""
    body = [f"{r},{value if i == row else 1}" for i, r in enumerate(ROWS)]
    return "\n".join([HEADER + ",w", *body]) + "\n"


# a model whose loop closure leaves its pose undetermined: one f_c row, two pose unknowns
UNDERDETERMINED = """import sympy as sp
from redcal.estimation.mechanism import Mechanism, Parameter

def build():
    x, y, q, s = sp.symbols("x y q s")
    return Mechanism(
        name="under", p=(x, y), q_a=(q,), q_c=(), parameters=(Parameter("s", 1.0, "1", 1e-3),),
        g=(s,), f_c=sp.Matrix([x - s * q]), f_s=sp.Matrix([x, y]), actuator_names=("q",),
        sensor_names=("ux", "uy"), actuator_ranges=[[0.0, 1.0]], actuator_limits=[[0.0, 1.0]],
        p0=[0.0, 0.0], q_c0=[],
    )
"""


def _other_model_identify() -> str:
    """An identifiability analysis of planar2r (the table's result is of tetra2dof)."""
    from redcal.estimation.mechanisms import get

    m = get("planar2r")
    prov = {"model_spec": "planar2r", "model_hash": m.fingerprint}
    names = list(m.parameter_names)
    doc = dict(
        model="planar2r",
        parameters=names,
        singular_values=[1.0] * len(names),
        rank_threshold=1e-9,
        provenance=prov,
    )
    return json.dumps(doc)


def _result_naming_code(good: Path) -> str:
    """The good result with its recorded model replaced by a Python file."""
    data = json.loads(good.read_text())
    data["provenance"]["model_spec"] = "planted.py"
    return json.dumps(data)


# (id, files to create {name: text}, argv, what the message must name)
CASES = [
    # measurement files
    ("missing-file", {}, ["calibrate", "nope.csv"], "nope.csv"),
    ("empty-file", {"e.csv": ""}, ["calibrate", "e.csv"], "empty"),
    ("folder-as-file", {"d/x.txt": "x"}, ["calibrate", "d"], "directory"),
    ("missing-column", {"m.csv": _drop("sz")}, ["calibrate", "m.csv"], "sz"),
    ("misspelt-column", {"m.csv": _drop("sz", "s_z")}, ["calibrate", "m.csv"], "s_z"),
    ("non-numeric", {"m.csv": _csv(3, "sx", "abc")}, ["calibrate", "m.csv"], "sx"),
    (
        "nan-value",
        {"m.csv": _csv(4, "qy", "nan")},
        ["calibrate", "m.csv"],
        "column 'qy': value 'nan' is not a finite number",
    ),
    (
        "duplicate-column",
        {"m.csv": GOOD.replace("qy", "qx", 1)},
        ["calibrate", "m.csv"],
        "column 'qx' appears twice",
    ),
    ("weight-huge", {"w.csv": _weighted(3, "1e308")}, ["calibrate", "w.csv"], "above 1e+12"),
    ("weight-nan", {"w.csv": _weighted(2, "nan")}, ["calibrate", "w.csv"], "row 3"),
    (
        "simulate-grid-huge",
        {},
        ["simulate", "--model", "hexapod", "--grid", "40", "--out", "s.csv"],
        "4,096,000,000 settings",
    ),
    (
        "model-py-underdetermined",
        {"under.py": UNDERDETERMINED},
        ["identify", "--model", "under.py"],
        "1 loop-closure equation(s) for 2 unknowns",
    ),
    ("inf-value", {"m.csv": _csv(5, "sz", "inf")}, ["online", "m.csv"], "sz"),
    ("duplicate-pose", {"m.csv": _csv(1, "pose", "0")}, ["calibrate", "m.csv"], "pose"),
    ("unreachable", {"m.csv": _csv(2, "qx", "500")}, ["calibrate", "m.csv"], "m.csv"),
    ("binary-garbage", {"m.csv": "\x00\x01\xff\xfe" * 50}, ["calibrate", "m.csv"], "m.csv"),
    ("csv-named-parquet", {"m.parquet": GOOD}, ["calibrate", "m.parquet"], "m.parquet"),
    ("heldout-missing", {}, ["validate", "r.json", "gone.csv"], "gone.csv"),
    (
        "heldout-other-model",
        {"o.csv": "q1,q2,u,v\n0.1,0.2,1,2\n"},
        ["validate", "r.json", "o.csv"],
        "o.csv",
    ),
    ("poses-missing", {}, ["simulate", "--poses", "p.csv", "--out", "s.csv"], "p.csv"),
    (
        "candidates-bad",
        {"c.csv": "a,b\n1,2\n"},
        ["design", "--n", "5", "--candidates", "c.csv", "--out", "o.csv"],
        "c.csv",
    ),
    ("compare-missing", {}, ["compare", "nope.csv", "--sets", "default"], "nope.csv"),
    # flags
    ("sigma-negative", {}, ["calibrate", "demo.csv", "--sigma-a", "-1"], "--sigma-a"),
    ("sigma-zero", {}, ["online", "demo.csv", "--sigma-s", "0"], "--sigma-s"),
    ("fix-unknown", {}, ["calibrate", "demo.csv", "--fix", "l_pots"], "l_pots"),
    ("extra-unknown", {}, ["identify", "--extra-params", "off_zz"], "off_zz"),
    ("form-bogus", {}, ["calibrate", "demo.csv", "--form", "exact"], "--form"),
    ("robust-bogus", {}, ["calibrate", "demo.csv", "--robust", "l1"], "--robust"),
    ("model-unknown", {}, ["calibrate", "demo.csv", "--model", "tetra3dof"], "tetra3dof"),
    ("fix-auto-online", {}, ["online", "demo.csv", "--fix", "auto"], "--fix auto"),
    ("study-unknown", {}, ["study", "nosuchstudy"], "nosuchstudy"),
    ("design-n-zero", {}, ["design", "--n", "0", "--out", "o.csv"], "--n"),
    ("structural-negative", {}, ["identify", "--structural", "-3"], "--structural"),
    ("compare-unknown-set", {}, ["compare", "demo.csv", "--sets", "nosuchset"], "nosuchset"),
    ("no-command", {}, [], "give a command"),
    # model files
    ("model-py-missing", {}, ["identify", "--model", "mine.py"], "mine.py"),
    ("model-py-syntax", {"bad.py": "def build(:\n"}, ["identify", "--model", "bad.py"], "bad.py"),
    (
        "model-py-raises",
        {"boom.py": "raise RuntimeError('no')\n"},
        ["identify", "--model", "boom.py"],
        "boom.py",
    ),
    ("model-py-no-build", {"nob.py": "X = 1\n"}, ["identify", "--model", "nob.py"], "build"),
    (
        "model-toml-unknown-key",
        {"m.toml": 'kind = "hexapod"\ncolour = "red"\n'},
        ["identify", "--model", "m.toml"],
        "colour",
    ),
    (
        "model-toml-unknown-kind",
        {"m.toml": 'kind = "octopod"\n'},
        ["identify", "--model", "m.toml"],
        "octopod",
    ),
    ("model-toml-syntax", {"m.toml": "kind = \n"}, ["identify", "--model", "m.toml"], "m.toml"),
    ("model-module-missing", {}, ["identify", "--model", "nosuchpkg.mech:build"], "nosuchpkg"),
    # priors
    ("prior-missing", {}, ["calibrate", "demo.csv", "--prior", "p.json"], "p.json"),
    (
        "prior-not-json",
        {"p.json": "{names: 1"},
        ["calibrate", "demo.csv", "--prior", "p.json"],
        "p.json",
    ),
    (
        "prior-unknown-name",
        {"p.json": json.dumps(dict(PRIOR_OK, names=["a_bass"]))},
        ["calibrate", "demo.csv", "--prior", "p.json"],
        "a_bass",
    ),
    (
        "prior-not-pd",
        {"p.json": json.dumps(dict(PRIOR_OK, covariance=[[-1.0]]))},
        ["calibrate", "demo.csv", "--prior", "p.json"],
        "p.json",
    ),
    (
        "prior-shape",
        {"p.json": json.dumps(dict(PRIOR_OK, covariance=[[1.0, 0.0]]))},
        ["calibrate", "demo.csv", "--prior", "p.json"],
        "p.json",
    ),
    # geometry files
    ("geometry-missing", {}, ["calibrate", "demo.csv", "--geometry", "g.json"], "g.json"),
    (
        "geometry-unknown-name",
        {"g.json": json.dumps({"parameters": {"a_bass": 30.0}})},
        ["calibrate", "demo.csv", "--geometry", "g.json"],
        "a_bass",
    ),
    (
        "geometry-non-numeric",
        {"g.json": json.dumps({"parameters": {"a_base": "thirty"}})},
        ["identify", "--geometry", "g.json"],
        "a_base",
    ),
    # result files
    (
        "result-not-a-result",
        {"x.json": json.dumps(PRIOR_OK)},
        ["report", "x.json", "--out", "rep"],
        "x.json",
    ),
    ("result-not-json", {"x.json": "not json"}, ["report", "x.json", "--out", "rep"], "x.json"),
    ("result-for-validate-bad", {"x.json": "[1, 2]"}, ["validate", "x.json", "demo.csv"], "x.json"),
    # output paths
    ("json-onto-input", {}, ["calibrate", "demo.csv", "--json", "demo.csv"], "demo.csv"),
    (
        "json-exists",
        {"out.json": "{}"},
        ["calibrate", "demo.csv", "--json", "out.json"],
        "out.json",
    ),
    ("json-is-folder", {"od/x.txt": "x"}, ["identify", "--json", "od"], "od"),
    (
        "report-not-empty",
        {"rep/old.html": "<p>"},
        ["calibrate", "demo.csv", "--report", "rep"],
        "rep",
    ),
    (
        "report-holds-input",
        {"rep/demo2.csv": GOOD},
        ["calibrate", "rep/demo2.csv", "--report", "rep", "--force"],
        "rep",
    ),
    ("report-out-is-file", {"rep": "x"}, ["report", "r.json", "--out", "rep"], "rep"),
    ("simulate-out-exists", {"s.csv": "x"}, ["simulate", "--grid", "3", "--out", "s.csv"], "s.csv"),
    (
        "design-same-outputs",
        {},
        ["design", "--n", "5", "--out", "o.json", "--json", "o.json"],
        "same path",
    ),
    (
        "online-out-onto-input",
        {},
        ["online", "demo.csv", "--out", "demo.csv", "--force"],
        "demo.csv",
    ),
    (
        "validate-json-onto-input",
        {},
        ["validate", "r.json", "demo.csv", "--json", "r.json", "--force"],
        "r.json",
    ),
    ("demo-json-exists", {"d.json": "{}"}, ["demo", "--json", "d.json"], "d.json"),
    (
        "report-identify-other-model",
        {"oi.json": lambda folder, state: _other_model_identify().encode()},
        ["report", "r.json", "--identify", "oi.json", "--out", "rep"],
        "a report is of one model",
    ),
    (
        "result-names-python-code",
        {
            "planted.py": "raise SystemExit('ran')\n",
            "x.json": lambda folder, state: _result_naming_code(folder / "r.json").encode(),
        },
        ["report", "x.json", "--out", "rep"],
        "--model planted.py",
    ),
    # online: state files, output files, follow, flags
    ("online-state-empty", {"s.npz": ""}, ONLINE_STATE, "s.npz: not a redcal online state file"),
    (
        "online-state-truncated",
        {"s.npz": lambda folder, state: state.npz[: len(state.npz) // 2]},
        ONLINE_STATE,
        "s.npz: not a redcal online state file (empty, cut short",
    ),
    (
        "online-state-missing-array",
        {"s.npz": lambda folder, state: _edit_state(state, drop="q")},
        ONLINE_STATE,
        "s.npz: not a whole state file (array q missing)",
    ),
    (
        "online-state-folder-is-a-file",
        {},
        [*ONLINE_STATE[:-1], "demo.csv/s.npz"],
        "demo.csv/s.npz: the state cannot be written",
    ),
    (
        "online-state-locked",
        {"s.npz.lock": HELD},
        ONLINE_STATE,
        f"s.npz: in use by another run (process {os.getpid()}",
    ),
    (
        "online-out-replaced",
        {
            "s.npz": lambda folder, state: _edit_state(state, out=folder / "u.jsonl"),
            "u.jsonl": lambda folder, state: b"x" * len(state.out),
        },
        [*ONLINE_STATE, "--jsonl", "--out", "u.jsonl"],
        "u.jsonl: is not the output s.npz was written with",
    ),
    (
        "online-out-shorter",
        {
            "s.npz": lambda folder, state: _edit_state(state, out=folder / "u.jsonl"),
            "u.jsonl": lambda folder, state: state.out[:100],
        },
        [*ONLINE_STATE, "--jsonl", "--out", "u.jsonl"],
        "u.jsonl: is not the output",
    ),
    (
        "online-idle-timeout-negative",
        {},
        ["online", "--follow", "demo.csv", "--idle-timeout", "-1"],
        "--idle-timeout",
    ),
    (
        "online-follow-missing",
        {},
        ["online", "--follow", "gone.csv", "--fix", "l_post", "--state", "s.npz"],
        "gone.csv",
    ),
    # export
    ("export-not-urdf", {}, ["export", "r.json", "--urdf", "o.urdf"], "not of a URDF model"),
    ("export-missing-result", {}, ["export", "gone.json", "--urdf", "o.urdf"], "gone.json"),
    ("export-no-target", {}, ["export", "r.json"], "--urdf"),
    ("export-onto-input", {}, ["export", "r.json", "--urdf", "r.json", "--force"], "r.json"),
]


def _snapshot(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def good_result(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("result")
    out = folder / "r.json"
    assert main(["calibrate", str(DEMO), "--fix", "l_post", "--json", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def good_state(tmp_path_factory) -> State:
    folder = tmp_path_factory.mktemp("state")
    state, out = folder / "s.npz", folder / "u.jsonl"
    argv = ["online", str(DEMO), "--fix", "l_post", "--state", str(state), "--jsonl"]
    assert main([*argv, "--out", str(out)]) == 0
    return State(state.read_bytes(), out.read_bytes())


@pytest.fixture
def held():
    """Lock files held by this test (closed, hence released, at its end)."""
    fds: list[int] = []
    yield fds
    for fd in fds:
        os.close(fd)


def _setup(folder: Path, files: dict, good_result: Path, state=None, held=None) -> None:
    """The scratch folder: the demo file, a good result and the row's files (text, or
    bytes made from the folder and a good state, or a lock file held)."""
    shutil.copy(DEMO, folder / "demo.csv")
    shutil.copy(good_result, folder / "r.json")
    for name, text in files.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if text is HELD:
            fd = os.open(path, os.O_RDWR | os.O_CREAT)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.write(fd, f"{os.getpid()}\n".encode())
            held.append(fd)
        elif callable(text):
            path.write_bytes(text(folder, state))
        else:
            path.write_bytes(text.encode("latin-1") if "\x00" in text else text.encode())


def _run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse: usage errors exit 2 by itself
        code = exc.code
    return code, capsys.readouterr().err


def test_the_table_is_large_and_distinct():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 40
    commands = {c[2][0] for c in CASES if c[2]}
    assert commands >= {"calibrate", "online", "identify", "design", "simulate", "report"}
    assert commands >= {"validate", "compare", "study", "demo", "export"}


@pytest.mark.parametrize("name, files, argv, culprit", CASES, ids=[c[0] for c in CASES])
def test_bad_input(
    name, files, argv, culprit, tmp_path, monkeypatch, capsys, good_result, good_state, held
):
    _setup(tmp_path, files, good_result, good_state, held)
    monkeypatch.chdir(tmp_path)
    before = _snapshot(tmp_path)
    code, err = _run(argv, capsys)
    assert code == 2, f"{name}: exit {code}, stderr: {err}"
    assert "Traceback" not in err, err
    assert culprit in err, f"{name}: message does not name {culprit!r}: {err}"
    assert _snapshot(tmp_path) == before, f"{name}: files changed"


@pytest.mark.parametrize("name", ["missing-column", "model-py-raises", "json-exists"])
def test_bad_input_through_the_entry_point(name, tmp_path, good_result):
    """The same rows through a real process: exit 2, one clear line, no traceback."""
    _, files, argv, culprit = next(c for c in CASES if c[0] == name)
    _setup(tmp_path, files, good_result)
    before = _snapshot(tmp_path)
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", *argv],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and culprit in r.stderr, r.stderr
    assert _snapshot(tmp_path) == before
