"""Readable null spaces: reduced form by pivoting, declared gauges named, and --fix auto."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.identifiability import analyse, practical
from redcal.estimation.mechanism import Mechanism, Parameter
from redcal.estimation.mechanisms import get
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import grid, random_settings, simulate, true_readings
from redcal.estimation.transforms import reading_covariance

NAMES = ("l", "scale", "theta_0", "off", "x_0", "y_0")


def arm(gauge: np.ndarray | None = None) -> Mechanism:
    """A one-joint rotary arm tracked in a camera frame, with two deliberate degeneracies:
    the base rotation theta_0 and the joint offset add up (a frame choice, declared as a
    gauge), and the length is l * scale (a product, not a frame)."""
    x, y, q = sp.symbols("x y q")
    g = sp.symbols(NAMES)
    l, scale, theta_0, off, x_0, y_0 = g
    a = theta_0 + q + off
    pars = tuple(
        Parameter(n, v, u, t)
        for n, v, u, t in zip(
            NAMES,
            (100.0, 1.0, 0.0, 0.0, 0.0, 0.0),
            ("mm", "1", "rad", "rad", "mm", "mm"),
            (0.1, 1e-3, 1e-3, 1e-3, 0.1, 0.1),
            strict=True,
        )
    )
    basis = np.array([[0.0, 0.0, 1.0, -1.0, 0.0, 0.0]]).T if gauge is None else gauge
    return Mechanism(
        name="arm",
        p=(x, y),
        q_a=(q,),
        q_c=(),
        parameters=pars,
        g=tuple(g),
        f_c=sp.Matrix([x - x_0 - l * scale * sp.cos(a), y - y_0 - l * scale * sp.sin(a)]),
        f_s=sp.Matrix([x, y]),
        actuator_names=("q",),
        sensor_names=("u", "v"),
        actuator_ranges=[[-1.0, 1.0]],
        actuator_limits=[[-3.0, 3.0]],
        p0=[100.0, 0.0],
        q_c0=[],
        gauges={"camera frame / first joint": lambda g_: basis},
    )


@pytest.fixture(scope="module")
def analysis():
    m = arm()
    S = reading_covariance(m, 1e-4, 1e-3)
    return m, S, practical(m, grid(m, 9), m.nominal, S, names=list(NAMES))


def test_gauge_is_named_and_the_rest_in_reduced_form(analysis):
    _, _, ident = analysis
    assert ident.rank == 4
    parts = ident.reduced_null()
    assert [p["kind"] for p in parts] == ["gauge", "dependent"]
    gauge, dep = parts
    assert gauge["name"] == "camera frame / first joint" and gauge["directions"] == 1
    assert len(gauge["fix"]) == 1 and gauge["fix"][0] in ("theta_0", "off")
    # l * scale: d(l scale) = scale dl + l dscale, so dl = 1 looks like dscale = scale / l
    # = 0.01, and dscale = 1 like dl = l / scale = 100 (parameter units)
    (other, coef), *rest = dep["equivalent"].items()
    assert not rest and {dep["name"], other} == {"l", "scale"}
    expected = 1 / 100.0 if dep["name"] == "l" else 100.0
    assert coef == pytest.approx(expected, rel=1e-6)
    text = ident.null_statements()
    assert text[0].startswith("camera frame / first joint (1 direction): a choice of frame")
    assert text[1] == f"{dep['name']} is not identifiable apart from {coef:.2f} {other}"


def test_reduced_form_spans_the_null_space(analysis):
    """Each reduced direction (dependent 1, others -equivalent) is a null direction of the
    stacked H: the readings do not change along it."""
    m, S, ident = analysis
    q = true_readings(m, grid(m, 9), m.nominal)
    H = redundancy(m, q, m.nominal, S).H
    for part in ident.reduced_null():
        if part["kind"] != "dependent":
            continue
        v = np.zeros(len(NAMES))
        v[NAMES.index(part["name"])] = 1.0
        for n, c in part["equivalent"].items():
            v[NAMES.index(n)] = -c
        assert np.abs(H @ v).max() < 1e-8 * np.abs(H).max()


def test_a_declared_gauge_that_is_not_null_is_not_claimed():
    m = arm(gauge=np.array([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0]]).T)  # x_0 is seen by u
    S = reading_covariance(m, 1e-4, 1e-3)
    ident = practical(m, grid(m, 9), m.nominal, S, names=list(NAMES))
    assert [p["kind"] for p in ident.reduced_null()] == ["dependent", "dependent"]


def test_small_terms_are_dropped_and_counted():
    m = get("tetra2dof")
    S = reading_covariance(m, 5e-5, 2e-5)
    ident = practical(m, grid(m, 5), m.nominal, S, names=list(m.parameter_names))
    (part,) = ident.reduced_null(cutoff=0.8)  # only h_apex (1.00) is at least 0.8
    assert list(part["shown"]) == ["h_apex"] and part["smaller"] == 1
    assert ident.null_statements(cutoff=0.8) == [
        "l_post is not identifiable apart from 1.00 h_apex (+ 1 smaller terms)"
    ]
    assert ident.null_statements() == [
        "l_post is not identifiable apart from 1.00 h_apex + 0.75 a_base"
    ]


def test_json_keeps_the_full_vectors(analysis):
    _, _, ident = analysis
    d = ident.to_dict()
    assert len(d["null_space"]) == 2 and set(d["null_space"][0]) == set(NAMES)
    assert [p["kind"] for p in d["null_reduced"]] == ["gauge", "dependent"]
    assert d["null_statements"] == ident.null_statements()


def test_fix_auto_calibrates_what_the_poses_identify():
    m = arm()
    S = reading_covariance(m, 1e-4, 1e-3)
    g_true = m.nominal + np.array([0.05, 0.0, 0.0, 2e-3, 0.03, -0.02])
    q = simulate(m, random_settings(m, 40, seed=1), g_true, S, seed=2)
    with pytest.raises(Exception, match="camera frame / first joint"):
        Calibrator(m, Sigma_as=S).fit(q)
    res = Calibrator(m, fix="auto", Sigma_as=S).fit(q)
    fixed = res.options["auto_fixed"]
    assert len(fixed) == 2 and len(res.free) == 4 and res.converged
    # what is identified: l*scale and theta_0+off, whichever ones were kept free
    g = res.g
    assert g[0] * g[1] == pytest.approx(g_true[0] * g_true[1], abs=4 * 1e-3)
    assert g[2] + g[3] == pytest.approx(g_true[2] + g_true[3], abs=1e-4)


def test_fix_auto_on_tetra2dof_fixes_l_post_like_the_demo():
    m = get("tetra2dof")
    g = m.true_geometry()
    S = reading_covariance(m, 5e-5, 2e-5)
    q = simulate(m, grid(m, 5), g, S, seed=7)
    auto = Calibrator(m, fix="auto", Sigma_as=S).fit(q)
    named = Calibrator(m, fix=["l_post"], Sigma_as=S).fit(q)
    assert auto.options["auto_fixed"] == ["l_post"]
    np.testing.assert_allclose(auto.g, named.g, rtol=1e-10, atol=1e-12)


def test_analyse_uses_the_geometry_for_gauges():
    seen = []
    m = arm()
    m.gauges = {"frame": lambda g_: seen.append(np.array(g_)) or np.zeros((6, 1))}
    S = reading_covariance(m, 1e-4, 1e-3)
    g = m.nominal + 0.01
    q = true_readings(m, grid(m, 5), g)
    analyse(m, redundancy(m, q, g, S).H, S, list(NAMES), g=g)
    np.testing.assert_allclose(seen[-1], g)


def test_hexapod_null_space_is_named_as_the_platform_frame_and_fix_auto_solves_it():
    from redcal.estimation.errors import RankDeficientError
    from redcal.estimation.hexapod import workspace_settings

    m = get("hexapod")
    g = m.true_geometry()
    S = reading_covariance(m, m.scenario["sigma_a"], m.scenario["sigma_s"])
    q_a = workspace_settings(m, 60, 11, g)
    ident = practical(m, q_a, g, S)
    (part,) = ident.reduced_null()
    assert part["kind"] == "gauge" and part["directions"] == 6
    assert part["fix"] == ident.dependent and len(ident.dependent) == 6
    assert ident.null_statements()[0].startswith("platform frame (6 directions)")
    q = simulate(m, q_a, g, S, seed=12)
    with pytest.raises(RankDeficientError, match=r"platform frame \(6 directions\)"):
        Calibrator(m, Sigma_as=S).fit(q)
    res = Calibrator(m, fix="auto", Sigma_as=S).fit(q)
    assert len(res.options["auto_fixed"]) == 6 and len(res.free) == 39 and res.converged
    assert res.dof == 60 * m.redundancy - 39
