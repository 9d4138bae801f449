"""The error the field reports: per tracked point the RMSE and max of its error norm, against
hand computations; the models' point declarations; the registration-only baseline of a model
with an estimated base frame; and the figures in validate, cross-validation, compare and
calibrate's training errors, in the library and through the command line (JSON)."""

import json
from pathlib import Path

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import InputError
from redcal.estimation.io import read_measurements
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.models import load_model
from redcal.estimation.pointerror import consecutive, point_figures, point_lines
from redcal.estimation.selection import compare, cross_validate, with_registration
from redcal.estimation.validate import baseline, register, validate

from .test_cli import redcal

TIAGO = Path(__file__).resolve().parents[1] / "data" / "tiago"
MODEL = TIAGO / "tiago.toml"
SHORT = TIAGO / "qualisys_2021-11-30_static_postures.csv"
LONG = TIAGO / "qualisys_2021-11-26_static_postures.csv"
IGNORE = ("x2", "y2", "z2", "x3", "y3", "z3", "x4", "y4", "z4")
IGNORE += ("shipped_row", "t_start_robot", "t_end_robot", "marker_std_mm")
FIGAROH_RMSE_37 = 2.897e-3  # NOTICE.md: FIGAROH 1.0.2's training RMSE of marker 1


@pytest.fixture(scope="module")
def tiago():
    m = load_model(str(MODEL))
    short = read_measurements(SHORT, m, ignore=IGNORE)
    long = read_measurements(LONG, m, ignore=IGNORE)
    sc = m.scenario
    cal = Calibrator(m, fix="auto", sigma_a=sc["sigma_a"], sigma_s=sc["sigma_s"])
    return m, short, long, cal, cal.fit(short.q, short.pose)


def test_point_figures_by_hand_in_the_plane():
    m = load_model("fivebar")
    assert m.tracked_points == {"P": ("u", "v")}
    e = np.array([[3.0, 4.0], [0.0, 1.0], [-1.0, 0.0]])  # norms 5, 1, 1
    f = point_figures(m, e)
    assert f["P"]["rmse"] == pytest.approx(np.sqrt((25 + 1 + 1) / 3), rel=1e-12)
    assert f["P"]["max"] == pytest.approx(5.0, rel=1e-12)
    assert point_lines(m, e, "held-out") == [
        f"held-out point P: RMSE {np.sqrt(9):.4e} mm, max {5:.4e} mm (error norm)"
    ]


def test_point_figures_by_hand_in_space():
    m = load_model("hexapod")
    assert m.tracked_points == {"c": ("x", "y", "z")}  # the tracked point c
    e = np.array([[1.0, 2.0, 2.0], [0.0, 0.0, -4.0]])  # norms 3, 4
    f = point_figures(m, e)
    assert f["c"] == pytest.approx(dict(rmse=np.sqrt((9 + 16) / 2), max=4.0), rel=1e-12)


def test_consecutive_blocks_make_the_points():
    names = ["x1", "y1", "z1", "x2", "y2", "z2", "extra"]
    assert consecutive(names, ["a", "b", "c"]) == {
        "a": ("x1", "y1", "z1"),
        "b": ("x2", "y2", "z2"),
    }  # no whole block left for c
    assert consecutive(["u", "v"], ["P"], size=2) == {"P": ("u", "v")}


def test_models_declare_their_tracked_points():
    assert load_model("tetra2dof").tracked_points is None  # three probes, no point
    m = load_model(str(MODEL))
    assert m.tracked_points == {"tool": ("x1", "y1", "z1")}
    assert m.parameter_sets["registration"] == (
        *(f"base.{a}" for a in ("x", "y", "z", "roll", "pitch", "yaw")),
        *(f"tool.{a}" for a in "xyz"),
    )


def test_a_point_must_name_sensor_readings():
    m = load_model("fivebar")
    fields = {k: getattr(m, k) for k in Mechanism.__dataclass_fields__ if not k.startswith("_")}
    with pytest.raises(InputError, match="point P must name 2 or 3 of the sensor readings"):
        Mechanism(**{**fields, "tracked_points": {"P": ("u", "q1")}})


def test_training_errors_are_the_marker_distances(tiago):
    m, short, _, _, r = tiago
    x = m.points(short.q[:, : m.n_a], r.g).reshape(len(short.q), 3)  # the chain's own FK
    d = np.linalg.norm(short.q[:, m.n_a :] - x, axis=1)
    t = r.training()
    assert t["points"]["tool"]["rmse"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-9)
    assert t["points"]["tool"]["max"] == pytest.approx(d.max(), rel=1e-9)
    assert 0.9 * FIGAROH_RMSE_37 < t["points"]["tool"]["rmse"] < FIGAROH_RMSE_37
    assert "training point tool: RMSE" in r.summary()


def test_registration_only_baseline(tiago):
    m, _, long, _, r = tiago
    label, g = baseline(r.problem, long.q)
    assert label == "registration only"
    reg = m.index(m.parameter_sets["registration"])
    rest = np.setdiff1d(np.arange(len(g)), reg)
    np.testing.assert_array_equal(g[rest], m.nominal[rest])  # the robot left nominal
    assert np.all(g[reg] != m.nominal[reg])
    x = m.points(long.q[:, : m.n_a], g).reshape(len(long.q), 3)
    d = np.linalg.norm(long.q[:, m.n_a :] - x, axis=1)
    bare = m.points(long.q[:, : m.n_a], m.nominal).reshape(len(long.q), 3)
    assert np.sqrt(np.mean(d**2)) < 0.05 * np.sqrt(np.mean((long.q[:, m.n_a :] - bare) ** 2))
    val = validate(r, long.q, long.pose)
    assert val.baseline == "registration only"
    assert val.nominal_points["tool"]["rmse"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-6)
    e = np.linalg.norm(val.errors, axis=1)
    assert val.points["tool"]["rmse"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
    assert val.points["tool"]["max"] == pytest.approx(e.max(), rel=1e-12)
    assert "  registration only" in val.summary() and "point tool" in val.summary()
    g_reg = register(r.problem, long.q, r.g)  # the calibration, its frame and tool refitted
    np.testing.assert_array_equal(g_reg[rest], r.g[rest])
    assert np.all(g_reg[reg] != r.g[reg])
    x = m.points(long.q[:, : m.n_a], g_reg).reshape(len(long.q), 3)
    d_reg = np.linalg.norm(long.q[:, m.n_a :] - x, axis=1)
    assert val.registered_points["tool"]["rmse"] == pytest.approx(
        np.sqrt(np.mean(d_reg**2)), rel=1e-6
    )
    assert val.registered_points["tool"]["rmse"] < val.points["tool"]["rmse"]
    assert "  calibrated, re-registered" in val.summary()


@pytest.mark.parametrize("name", ["tetra2dof", "tripod", "delta", "hexapod", "fivebar"])
def test_models_without_a_frame_keep_the_nominal_baseline(name):
    """The tracker (tripod, delta, hexapod), camera (five-bar without camera = true) and
    probes (tetra2dof: the machine's own planes, its probe zeros not a frame) read in the base
    frame: no registration set, and the baseline is the nominal geometry."""
    m = load_model(name)
    assert "registration" not in (m.parameter_sets or {})
    free = list((m.parameter_sets or {}).get("gauge fixed", m.parameter_sets.get("base", ())))
    label, g = baseline(Calibrator(m, free=free).problem, np.zeros((3, m.n_q)))
    assert label == "nominal"
    np.testing.assert_array_equal(g, m.nominal)


def test_compare_has_a_registration_row(tiago):
    """compare puts "registration only" (the registration set, the joints nominal) first for
    a model with a registration set, fitted like a candidate: its chi-square is that of the
    registration alone, its training point error the marker distances at its geometry; it is
    left out on request, when a candidate is that set, and for a model without the set."""
    m, short, _, cal, _ = tiago
    fix = {"torso_lift_joint.offset", "arm_1_joint.offset", "arm_7_joint.offset"}
    default = [n for n in m.default_names if n not in fix]
    cmp = compare(cal.problem, short.q, {"default": default}, cv=None)
    first, second = cmp.candidates
    assert (first.name, second.name) == ("registration only", "default")
    assert first.free == list(m.parameter_sets["registration"]) and first.ok
    g = first.result.g
    joints = np.setdiff1d(np.arange(len(g)), m.index(first.free))
    np.testing.assert_array_equal(g[joints], m.nominal[joints])
    x = m.points(short.q[:, : m.n_a], g).reshape(len(short.q), 3)
    d = np.linalg.norm(short.q[:, m.n_a :] - x, axis=1)
    rows = cmp.to_dict()["candidates"]
    assert rows[0]["training"]["points"]["tool"]["rmse"] == pytest.approx(
        np.sqrt(np.mean(d**2)), rel=1e-9
    )
    assert rows[0]["chi2"] > rows[1]["chi2"]
    assert "registration only      training point tool: RMSE" in cmp.summary()
    assert "default                training point tool: RMSE" in cmp.summary()
    assert [
        c.name
        for c in compare(
            cal.problem, short.q, {"d": default}, cv=None, registration=False
        ).candidates
    ] == ["d"]
    reg = list(m.parameter_sets["registration"])
    assert list(with_registration(m, {"mine": reg, "d": default})) == ["mine", "d"]
    tetra = load_model("tetra2dof")
    assert list(with_registration(tetra, {"base": tetra.parameter_sets["base"]})) == ["base"]


def test_cross_validation_points(tiago):
    m, short, _, cal, _ = tiago
    cv = cross_validate(cal, short.q, 5, 0, short.pose)
    d = np.linalg.norm(cv.errors, axis=1)
    assert cv.points["tool"]["rmse"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-12)
    assert cv.to_dict()["points"] == cv.points
    assert "cross-validated point tool: RMSE" in cv.summary()


def test_command_line_writes_the_point_figures(tmp_path):
    ign = ["--ignore-columns", *IGNORE]
    res, val, cmp = (tmp_path / f for f in ("r.json", "v.json", "c.json"))
    r = redcal(
        "calibrate", SHORT, "--model", MODEL, "--fix", "auto", "--cv", 3, *ign, "--json", res
    )
    assert r.returncode == 0, r.stderr
    written = json.loads(res.read_text())
    training = written["training"]
    assert 0.9 * FIGAROH_RMSE_37 < training["points"]["tool"]["rmse"] < FIGAROH_RMSE_37
    cv = written["cv"]["points"]["tool"]
    assert cv["max"] >= cv["rmse"] > training["points"]["tool"]["rmse"]
    assert (
        "training point tool: RMSE" in r.stdout and "cross-validated point tool: RMSE" in r.stdout
    )
    r = redcal("validate", res, LONG, *ign, "--json", val, "--report", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    table = (tmp_path / "rep" / "validation_points.csv").read_text()
    assert "registration only" in table and "re-registered" in table and "tool" in table
    v = json.loads(val.read_text())
    assert v["baseline"] == "registration only"
    assert set(v["points"]) == set(v["nominal_points"]) == {"tool"}
    assert v["points"]["tool"]["max"] >= v["points"]["tool"]["rmse"] > 0
    fix = ["--fix", "torso_lift_joint.offset", "arm_1_joint.offset", "arm_7_joint.offset"]
    args = ("compare", SHORT, "--model", MODEL, "--sets", "registration", "default", *fix)
    r = redcal(*args, "--cv", 3, *ign, "--json", cmp)
    assert r.returncode == 0, r.stderr
    rows = json.loads(cmp.read_text())["candidates"]
    assert [set(c["cv"]["points"]) for c in rows] == [{"tool"}, {"tool"}]
    assert [set(c["training"]["points"]) for c in rows] == [{"tool"}, {"tool"}]
    assert r.stdout.count("cv point tool: RMSE") == 2
    assert r.stdout.count("training point tool: RMSE") == 2
