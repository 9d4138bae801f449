"""Transforms and the redundancy matrix: H against finite differences of Delta_q(g)
(eq. 20), round trips of the forward and inverse transforms, hard loop closure, the
batched linear algebra against independent solvers, and per-pose convergence flags."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from redcal.estimation.linalg import constrained_lstsq, lstsq
from redcal.estimation.mechanisms import get
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import random_settings, true_readings
from redcal.estimation.transforms import forward, inverse, kinematics, start

from .conftest import rel, scenario


def _fd_H(model, q, g, S, form, h=1e-5):
    cols = []
    for j in range(len(g)):
        e = np.zeros(len(g))
        e[j] = h * max(1.0, abs(g[j])) if model.parameters[j].unit != "rad" else 1e-7
        cols.append(
            (
                redundancy(model, q, g + e, S, form).delta_q
                - redundancy(model, q, g - e, S, form).delta_q
            )
            / (2 * e[j])
        )
    return np.stack(cols, axis=-1)


def test_H_against_finite_differences_at_noise_free_readings(model):
    g, S, _, _ = scenario(model)
    q = true_readings(model, random_settings(model, 12, seed=5), g)
    for form in ("ml", "paper"):
        red = redundancy(model, q, g, S, form)
        assert red.converged.all()
        assert np.abs(red.delta_q).max() < 1e-10
        assert rel(red.H, _fd_H(model, q, g, S, form)) < 1e-6, form


def test_H_at_noisy_readings_differs_only_at_second_order(tetra):
    """Formulas (9)/(14) drop terms proportional to the residual: documented, and small."""
    g, S, q_a, q0 = scenario(tetra)
    rng = np.random.default_rng(0)
    q = q0 + rng.standard_normal(q0.shape) * np.sqrt(np.diag(S))
    red = redundancy(tetra, q, g, S)
    assert rel(red.H, _fd_H(tetra, q, g, S, "ml")) < 1e-4


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_round_trips_tetra(u, v):
    from redcal.estimation.mechanisms import get

    m = get("tetra2dof")
    g = m.true_geometry()
    lo, hi = m.actuator_ranges.T
    q_a = (lo + (hi - lo) * np.array([u, v]))[None, :]
    fk = kinematics(m, q_a, g)
    # inverse(forward(q)) = q
    inv = inverse(m, fk.p, g)
    assert inv.converged.all() and np.allclose(inv.q_a, q_a, atol=1e-10, rtol=0)
    # forward(inverse(p)) = p, from the readings p implies, in both forms
    q_s = m.evaluate(fk.p, q_a, fk.q_c, g)["f_s"]
    S = np.diag([5e-5**2] * 2 + [2e-5**2] * 3)
    for form in ("ml", "paper"):
        fw = forward(m, inv.q_a, q_s, g, S, form=form)
        assert fw.converged.all() and np.allclose(fw.p, fk.p, atol=1e-10, rtol=0)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_round_trips_planar(u, v):
    from redcal.estimation.mechanisms import get

    m = get("planar2r")
    g = m.true_geometry()
    lo, hi = m.actuator_ranges.T
    q_a = (lo + (hi - lo) * np.array([u, v]))[None, :]
    fk = kinematics(m, q_a, g)
    inv = inverse(m, fk.p, g, q_a0=q_a + 0.05)
    assert inv.converged.all() and np.allclose(inv.q_a, q_a, atol=1e-10, rtol=0)
    fw = forward(m, q_a, fk.p, g, np.eye(4) * 1e-6)
    assert np.allclose(fw.p, fk.p, atol=1e-9, rtol=0)


def test_loop_closure_held_exactly_and_paper_form_ignores_nothing_it_should_not(tetra):
    g, S, q_a, q0 = scenario(tetra)
    rng = np.random.default_rng(1)
    q = q0 + rng.standard_normal(q0.shape) * np.sqrt(np.diag(S))
    for form in ("ml", "paper"):
        red = redundancy(tetra, q, g, S, form)
        f_c = tetra.evaluate(red.p, red.q_a_fit, red.q_c, g)["f_c"]
        assert np.abs(f_c).max() < 1e-11, form
    paper = redundancy(tetra, q, g, S, "paper")
    assert np.abs(paper.delta_q[:, :2]).max() < 1e-11  # eq. 12: q_a exact, so Delta q_a = 0
    ml = redundancy(tetra, q, g, S, "ml")
    assert np.abs(ml.delta_q[:, :2]).max() > 1e-7  # the ml form moves the actuator readings too


def test_finite_M_c_tends_to_the_hard_constraint(tetra):
    g, S, q_a, q0 = scenario(tetra)
    q = q0 + np.random.default_rng(2).standard_normal(q0.shape) * np.sqrt(np.diag(S))
    hard = redundancy(tetra, q, g, S, "paper").delta_q
    gaps = [
        np.abs(redundancy(tetra, q, g, S, "paper", M_c=np.eye(8) * w).delta_q - hard).max()
        for w in (1e12, 1e14, 1e16)
    ]  # M_s is 2.5e9 here
    assert gaps[0] > 10 * gaps[1] > 100 * gaps[2] and gaps[2] < 1e-7


def test_forms_agree_when_actuator_noise_is_negligible(tetra):
    g, _, q_a, q0 = scenario(tetra)
    S = np.diag([(2e-5 * 1e-6) ** 2] * 2 + [2e-5**2] * 3)
    q = q0 + np.random.default_rng(3).standard_normal(q0.shape) * np.sqrt(np.diag(S))
    a, b = redundancy(tetra, q, g, S, "ml"), redundancy(tetra, q, g, S, "paper")
    assert np.abs(a.delta_q - b.delta_q).max() < 1e-8 * 2e-5 * 10
    assert rel(a.H, b.H) < 1e-8


def test_vectorised_equals_pose_by_pose(tetra):
    g, S, q_a, q0 = scenario(tetra)
    q = q0 + np.random.default_rng(4).standard_normal(q0.shape) * np.sqrt(np.diag(S))
    batch = redundancy(tetra, q[:6], g, S)
    for k in range(6):
        one = redundancy(tetra, q[k : k + 1], g, S)
        assert np.abs(one.delta_q[0] - batch.delta_q[k]).max() < 1e-14
        assert rel(one.H[0], batch.H[k]) < 1e-11


def test_non_converging_pose_is_flagged_by_index(tetra):
    g, S, q_a, q0 = scenario(tetra)
    q = q0[:5].copy()
    q[3, 2:] += [400.0, -300.0, 900.0]  # the probes read a point the apex cannot reach
    red = redundancy(tetra, q, g, S)
    assert red.failed.tolist() == [3]
    assert red.converged[[0, 1, 2, 4]].all()


def test_batched_lstsq_against_numpy():
    rng = np.random.default_rng(5)
    for K in (3, 50):  # LAPACK path and vectorised Householder path
        A = rng.standard_normal((K, 9, 4)) * np.array([1, 1e3, 1e-3, 1])
        b = rng.standard_normal((K, 9, 2))
        x, ok = lstsq(A, b)
        ref = np.stack([np.linalg.lstsq(A[k], b[k], rcond=None)[0] for k in range(K)])
        assert ok.all() and rel(x, ref) < 1e-10


def test_constrained_lstsq_against_the_kkt_system():
    rng = np.random.default_rng(6)
    K, n, m_c, m_r = 20, 7, 4, 6
    C, J = rng.standard_normal((K, m_c, n)), rng.standard_normal((K, m_r, n))
    c, r = rng.standard_normal((K, m_c, 1)), rng.standard_normal((K, m_r, 1))
    dx, ok = constrained_lstsq(c, C, r, J)
    for k in range(K):
        kkt = np.block([[J[k].T @ J[k], C[k].T], [C[k], np.zeros((m_c, m_c))]])
        sol = np.linalg.solve(kkt, np.concatenate([-J[k].T @ r[k], -c[k]]))
        assert np.allclose(dx[k], sol[:n], atol=1e-10)
    assert ok.all()
    bad = C.copy()
    bad[2, :, :m_c] = 0.0  # eliminated block singular at pose 2 only
    _, ok = constrained_lstsq(c, bad, r, J)
    assert not ok[2] and ok[[0, 1, 3]].all()


def test_one_pose_path_and_many_right_hand_sides_give_the_batched_solution():
    """One pose calls LAPACK directly (online updates); more right-hand sides than residuals
    go through the operator R^-1 Q^T (eq. 14's sensitivity). Both give the batched answer
    and flag a singular or non-finite pose alike; column by column is the reference."""
    rng = np.random.default_rng(7)
    K, n, m_c, m_r = 6, 9, 4, 7
    C = rng.standard_normal((K, m_c, n))
    J = rng.standard_normal((K, m_r, n)) * np.logspace(-3, 3, n)
    C[2, :, :m_c] = 0.0  # eliminated block singular
    J[4, 0, 0] = np.nan
    expect = [True, True, False, True, False, True]
    for k in (1, 3 * m_r):
        c, r = rng.standard_normal((K, m_c, k)), rng.standard_normal((K, m_r, k))
        dx, ok = constrained_lstsq(c, C, r, J)
        assert ok.tolist() == expect and not dx[~ok].any()
        by_column = np.concatenate(
            [constrained_lstsq(c[..., j : j + 1], C, r[..., j : j + 1], J)[0] for j in range(k)],
            axis=2,
        )
        assert rel(dx, by_column) < 1e-12
        for i in range(K):
            one, ok1 = constrained_lstsq(c[i : i + 1], C[i : i + 1], r[i : i + 1], J[i : i + 1])
            assert ok1.tolist() == [expect[i]] and rel(one[0], dx[i]) < 1e-12
    A, b = J[:, :, :5].copy(), rng.standard_normal((K, m_r, 2))
    A[1, :, 3] = A[1, :, 0]  # rank deficient
    x, ok = lstsq(A, b)
    assert ok.tolist() == [True, False, True, True, False, True]
    for i in range(K):
        one, ok1 = lstsq(A[i : i + 1], b[i : i + 1])
        assert ok1[0] == ok[i] and rel(one[0], x[i]) < 1e-12


def test_a_pose_solves_the_same_alone_or_in_a_batch(model):
    """Newton iterations work on the poses still moving, and one pose takes the LAPACK path:
    neither may change a pose's Delta_q or H (cold start at the nominal geometry)."""
    g, S, _, q0 = scenario(model)
    q = q0 + np.random.default_rng(3).standard_normal(q0.shape) * np.sqrt(np.diag(S))
    batch = redundancy(model, q, model.nominal, S)
    assert batch.converged.all()
    its = batch.fwd.iterations
    for i in (0, int(np.argmin(its)), int(np.argmax(its))):
        one = redundancy(model, q[i : i + 1], model.nominal, S)
        assert one.converged[0]
        assert rel(one.delta_q[0], batch.delta_q[i]) < 1e-9
        assert rel(one.H[0], batch.H[i]) < 1e-9


@pytest.mark.parametrize("name", ["tetra2dof", "hexapod"])
def test_default_start_is_the_first_order_prediction_from_p0(name):
    """The forward transform's default start expands the loop closure about p0: at the
    actuator readings of p0 it is p0, and a move dq_a leaves f_c of second order in dq_a."""
    model = get(name)
    inv = inverse(model, model.p0[None], model.nominal)
    p, _ = start(model, inv.q_a)
    assert rel(p, model.p0[None]) < 1e-12
    width = np.ptp(model.actuator_ranges, axis=1)
    direction = np.random.default_rng(4).standard_normal(model.n_a)
    left = []
    for h in (1e-2, 1e-3):
        q_a = inv.q_a + h * width * direction
        p, q_c = start(model, q_a)
        left.append(np.abs(model.evaluate(p, q_a, q_c, model.nominal)["f_c"]).max())
    assert 50 < left[0] / left[1] < 200, left


def test_newton_converges_from_nominal_over_the_whole_workspace(model):
    from redcal.estimation.simulate import grid

    g, S, _, _ = scenario(model)
    q = true_readings(model, grid(model, 21), g)  # 441 settings over the reference ranges
    noisy = q + np.random.default_rng(8).standard_normal(q.shape) * np.sqrt(np.diag(S))
    for form in ("ml", "paper"):
        red = redundancy(model, noisy, model.nominal, S, form)  # default start, nominal g
        assert red.converged.all(), (form, red.failed)
        assert red.fwd.iterations.max() <= 10
