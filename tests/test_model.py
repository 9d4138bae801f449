"""Mechanism API: compiled Jacobians (eq. 2) against central finite differences, the
tetra2dof spec's numbers, and a user-defined mechanism from the README."""

import re
from pathlib import Path

import numpy as np
import pytest
from redcal.estimation.mechanisms import get
from redcal.estimation.simulate import random_settings
from redcal.estimation.transforms import kinematics

from .conftest import central_differences, rel


def _state(model, K=6, seed=3):
    """Reachable poses (with their joints) plus a small random perturbation."""
    q_a = random_settings(model, K, seed)
    fk = kinematics(model, q_a, model.true_geometry())
    rng = np.random.default_rng(seed)
    return (fk.p + 1e-3 * rng.standard_normal(fk.p.shape), q_a, fk.q_c, model.true_geometry())


@pytest.mark.parametrize(
    "block,value,arg",
    [
        ("A_c", "f_c", 0),
        ("B_a", "f_c", 1),
        ("B_c", "f_c", 2),
        ("L_c", "f_c", 3),
        ("A_s", "f_s", 0),
        ("L_s", "f_s", 3),
    ],
)
def test_jacobians_against_finite_differences(model, block, value, arg):
    args = list(_state(model))
    b = model.evaluate(*args)
    b.update(model.evaluate_param(*args))
    if args[arg].shape[-1] == 0:  # planar2r has no q_c: the block must be empty, not missing
        assert b[block].shape == (len(args[0]), b[value].shape[1], 0)
        return

    def fun(x):
        a = list(args)
        a[arg] = x
        return model.evaluate(*a)[value]

    h = 1e-6 * max(1.0, float(np.abs(args[arg]).max()))
    fd = (
        central_differences(fun, np.asarray(args[arg], float), h)
        if arg != 3
        else central_differences(fun, args[3], 1e-5)
    )
    assert rel(b[block], fd) < 1e-6


def test_compiled_once_per_process():
    m = get("tetra2dof")
    first = m.compiled
    assert get("tetra2dof") is m and m.compiled is first


def test_tetra2dof_matches_the_spec(tetra):
    assert tetra.parameter_names[:11] == (
        "l_post",
        "a_base",
        "h_apex",
        "x_apex",
        "y_apex",
        "y_push_x",
        "z_push_x",
        "x_push_y",
        "z_push_y",
        "off_qx",
        "off_qy",
    )
    assert tetra.nominal[:11].tolist() == [100, 30, 40, 0, 0, -4, 113, -4, 113, 0, 0]
    assert (tetra.n_fc, tetra.n_s, tetra.dof, tetra.redundancy) == (8, 3, 2, 3)
    # the spec: upright at q = (9.41, 9.41), tilts of up to about 5.7 deg over the grid
    g = tetra.nominal
    up = kinematics(tetra, [[9.41, 9.41]], g)
    assert np.degrees(np.abs(up.q_c)).max() < 0.05
    corners = kinematics(tetra, [[1.5, 1.5], [17.5, 17.5], [1.5, 17.5], [17.5, 1.5]], g)
    assert 5.0 < np.degrees(np.abs(corners.q_c)).max() < 6.5
    b = tetra.evaluate(up.p, up.q_a, up.q_c, g)
    # the apex reading at the upright pose is (x_apex, y_apex, l_post + h_apex) up to the tilt
    assert np.allclose(b["f_s"][0], [0, 0, 140], atol=0.05)


def _readme_mechanism():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"### A Python file.*?```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # the project's own README, not data
    return namespace["build"]()


def test_readme_example_mechanism_works():
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.redundancy import redundancy
    from redcal.estimation.simulate import grid, simulate, true_readings
    from redcal.estimation.transforms import reading_covariance

    m = _readme_mechanism()
    g = m.true_geometry()
    S = reading_covariance(m, m.scenario["sigma_a"], m.scenario["sigma_s"])
    q0 = true_readings(m, grid(m, 7), g)
    red = redundancy(m, q0, g, S)
    assert np.abs(red.delta_q).max() < 1e-9
    fit = Calibrator(m, Sigma_as=S).fit(q0)
    assert rel(fit.g, g) < 1e-8
    q = simulate(m, grid(m, 7), g, S, seed=1)
    fit = Calibrator(m, Sigma_as=S).fit(q)
    assert np.all(np.abs((fit.g - g)[fit.free] / fit.bse.to_numpy()) < 4.5)


def test_readme_shows_the_current_demo_output():
    from redcal.studies.paper import run_experiment, text

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert text(run_experiment()) in readme


def test_fingerprint_is_stable_across_processes_and_tells_models_apart():
    """The model hash in result and state files: the same in a fresh process with another
    hash seed, different for a changed nominal value."""
    import dataclasses
    import os
    import subprocess
    import sys

    from redcal.estimation.mechanisms import get

    m = get("tetra2dof")
    code = "from redcal.estimation.mechanisms import get; print(get('tetra2dof').fingerprint)"
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.strip() == m.fingerprint
    pars = list(m.parameters)
    pars[0] = dataclasses.replace(pars[0], nominal=pars[0].nominal + 1e-9)
    changed = dataclasses.replace(m, parameters=tuple(pars), _compiled=None, _fingerprint=None)
    assert changed.fingerprint != m.fingerprint
    assert get("planar2r").fingerprint != m.fingerprint


def test_symengine_jacobian_is_sympys():
    """Model blocks are differentiated by symengine, given back as sympy: the same
    derivatives as sympy's (exactly, after expansion), and sympy's own where symengine
    leaves a derivative unevaluated (an undefined function)."""
    import sympy as sp
    from redcal.estimation.mechanism import _jacobian

    x, y, a = sp.symbols("x y a")
    f = sp.Matrix([sp.sin(a * x) * sp.sqrt(x**2 + y**2), sp.atan2(y, x) + sp.exp(a * y)])
    J = _jacobian(f, (x, y, a))
    assert sp.simplify(J - f.jacobian(sp.Matrix([x, y, a]))) == sp.zeros(2, 3)
    u = sp.Matrix([sp.Function("fk")(x, y) * a])
    assert _jacobian(u, (x, a)) == u.jacobian(sp.Matrix([x, a]))
