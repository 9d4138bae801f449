"""redundancy()'s compiled call path: the result's lazily built forward fields, the kernel's
one output buffer and its input checks (read-only and per-pose arrays, a plan passed in)."""

import numpy as np
import pytest
from redcal.estimation import kernel
from redcal.estimation.mechanisms import get
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import random_settings, simulate

from .conftest import scenario

needs_kernel = pytest.mark.skipif(
    not kernel.use_compiled(get("tetra2dof"), "auto"),
    reason="the compiled kernel is not built here",
)


def _readings(tetra, K=12, seed=3):
    g, S, _, _ = scenario(tetra)
    return simulate(tetra, random_settings(tetra, K, seed=seed), g, S, seed=seed + 1), g, S


@needs_kernel
@pytest.mark.parametrize("form", ["ml", "paper"])
def test_forward_fields_built_on_demand_are_the_numpy_paths(tetra, form):
    """p, q_c, q_a' and fwd (built when first read) are the numpy path's, and the paper
    form's q_a' is the readings' q_a as they were at the call (a copy, not a view)."""
    q, g, S = _readings(tetra)
    a = redundancy(tetra, q, g, S, form=form, kernel="numpy")
    b = redundancy(tetra, q.copy(), g, S, form=form, kernel="compiled")
    q_a = q[:, : tetra.n_a].copy()
    for name in ("p", "q_c", "q_a_fit"):
        scale = max(np.abs(getattr(a, name)).max(), 1.0)
        assert np.abs(getattr(a, name) - getattr(b, name)).max() <= 1e-9 * scale, name
    assert b.fwd is b.fwd  # built once
    np.testing.assert_array_equal(b.fwd.iterations, a.fwd.iterations)
    if form == "paper":
        c = redundancy(tetra, q, g, S, form=form, kernel="compiled")
        q[:, : tetra.n_a] += 1.0  # the caller reuses its array before reading c.fwd
        np.testing.assert_array_equal(c.q_a_fit, q_a)


@needs_kernel
def test_outputs_are_separate_per_call_and_inputs_may_be_read_only(tetra):
    """Two calls do not share their outputs; read-only inputs (no writable buffer to take
    the address from) give the same numbers; per-pose g; zero poses."""
    q, g, S = _readings(tetra)
    a = redundancy(tetra, q, g, S, kernel="compiled")
    dq, H = a.delta_q.copy(), a.H.copy()
    redundancy(tetra, q[::-1].copy(), g + 1e-3, S, kernel="compiled")
    np.testing.assert_array_equal(a.delta_q, dq)
    np.testing.assert_array_equal(a.H, H)
    q_ro, g_ro = q.copy(), g.copy()
    q_ro.flags.writeable = g_ro.flags.writeable = False
    b = redundancy(tetra, q_ro, g_ro, S, kernel="compiled")
    np.testing.assert_array_equal(b.delta_q, dq)
    np.testing.assert_array_equal(b.H, H)
    G = np.tile(g, (len(q), 1))
    G[1] += 1e-3  # pose 1 at another geometry
    c = redundancy(tetra, q, G, S, kernel="compiled")
    np.testing.assert_array_equal(c.delta_q[0], dq[0])
    assert np.abs(c.delta_q[1] - dq[1]).max() > 1e-6
    none = redundancy(tetra, q[:0], g, S, kernel="compiled")
    assert none.delta_q.shape == (0, tetra.n_q) and none.H.shape == (0, tetra.n_q, tetra.n_g)


@needs_kernel
def test_a_plan_passed_to_solve_is_the_plan_looked_up(tetra):
    """kernel.solve with the problem's plan (the online path) gives redundancy()'s numbers;
    without jacobians neither H nor dx/dg is made."""
    q, g, S = _readings(tetra)
    pl = kernel.plan(tetra, S, "ml", None, True)
    assert kernel.plan(tetra, S.copy(), "ml", None, True) is pl  # keyed by value
    res = kernel.solve(tetra, q, g, pl, "ml", None, None, True)
    red = redundancy(tetra, q, g, S, kernel="compiled")
    np.testing.assert_array_equal(res.delta_q, red.delta_q)
    np.testing.assert_array_equal(res.H, red.H)
    np.testing.assert_array_equal(res.converged, red.converged)
    lean = kernel.solve(tetra, q, g, S, "ml", None, None, False)
    assert lean.H is None and lean.dx_dg is None
    assert np.abs(lean.delta_q - red.delta_q).max() <= 1e-9 * np.abs(red.delta_q).max()
    with pytest.raises(ValueError, match="g has shape"):
        kernel.solve(tetra, q, g[:-1], pl, "ml", None, None, True)
