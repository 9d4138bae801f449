"""Pose-set design: criteria against direct formulas, greedy and exchange against brute
force, the multiplicative algorithm against textbook optima, the efficiency bound's
validity, column-scaling invariance, the tetra2dof design against the 25-pose grid, the
task criterion against finite differences, candidate filtering and the CLI."""

import importlib.util
import itertools
import json

import numpy as np
import pandas as pd
import pytest
from redcal.estimation import design as D
from redcal.estimation.identifiability import practical
from redcal.estimation.io import read_settings
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import kinematics
from scipy.optimize import minimize
from scipy.special import softmax

from redcal.cli import main

from .conftest import FREE_TETRA as FREE  # free with l_post fixed


def logdet(M):
    sign, v = np.linalg.slogdet(M)
    return v if sign > 0 else -np.inf


def synthetic(f: np.ndarray) -> D.Candidates:
    """Candidates from regression rows f (N, m): one scalar observation per candidate."""
    N, m = f.shape
    return D.Candidates(
        None,
        np.arange(N, dtype=float)[:, None],
        f[:, None, :].astype(float),
        np.zeros((N, 1)),
        tuple(f"b{j}" for j in range(m)),
        np.ones(m),
        "unit",
        None,
        None,
        np.arange(N),
        N,
    )


@pytest.fixture(scope="module")
def cands(tetra):
    return D.candidate_set(tetra, grid(tetra, 7), FREE)


# criteria against direct formulas -----------------------------------------------------------
@pytest.mark.parametrize("name", ["D", "A", "E", "task"])
def test_loss_added_matches_direct_formula(name):
    rng = np.random.default_rng(2)
    m, k, N = 6, 3, 9
    A = rng.standard_normal((m, m))
    M = A @ A.T + 0.1 * np.eye(m)
    U = rng.standard_normal((N, k, m))
    B = rng.standard_normal((m, m))
    T = B @ B.T
    crit = D.Criterion(name, T if name == "task" else None)
    got = crit.loss_added(M, U)
    for x in range(N):
        Mx = M + U[x].T @ U[x]
        direct = {
            "D": -logdet(Mx),
            "A": np.trace(np.linalg.inv(Mx)),
            "E": -np.linalg.eigvalsh(Mx)[0],
            "task": np.trace(np.linalg.inv(Mx) @ T),
        }[name]
        assert got[x] == pytest.approx(direct, rel=1e-10)
        assert crit.loss(Mx) == pytest.approx(direct, rel=1e-10)


def test_unknown_criterion():
    with pytest.raises(D.DesignError, match="unknown criterion 'G'"):
        D.Criterion("G")


# algorithms against brute force ----------------------------------------------------------------
def test_greedy_steps_are_brute_force_best(cands):
    P = np.eye(cands.m)  # tolerance prior: no ridge needed
    chosen = D.greedy(cands, 6, D.Criterion("D"), P)
    M = P.copy()
    for pick in chosen:
        direct = [logdet(M + cands.U[x].T @ cands.U[x]) for x in range(len(cands))]
        for prev in chosen[: list(chosen).index(pick)]:
            direct[prev] = -np.inf
        assert pick == int(np.argmax(direct))
        M += cands.U[pick].T @ cands.U[pick]


def test_exchange_is_a_local_optimum_and_beats_greedy(cands):
    crit = D.Criterion("D")
    n = 8
    g = D.greedy(cands, n, crit)
    x = D.exchange(cands, n, crit, restarts=2, seed=1)
    assert len(set(x)) == n
    val = logdet(cands.total(x))
    assert val >= logdet(cands.total(g)) - 1e-9
    for pos, c in itertools.product(range(n), range(len(cands))):  # no single swap helps
        if c in x:
            continue
        y = x.copy()
        y[pos] = c
        assert logdet(cands.total(y)) <= val + 1e-8


@pytest.mark.parametrize("name", ["A", "E"])
def test_exchange_other_criteria_beat_greedy(cands, name):
    crit = D.Criterion(name)
    g = D.greedy(cands, 8, crit)
    x = D.exchange(cands, 8, crit, restarts=1)
    assert crit.loss(cands.total(x)) <= crit.loss(cands.total(g)) + 1e-12


def test_next_pose_is_the_greedy_step(cands):
    P = np.eye(cands.m)
    first = D.greedy(cands, 4, D.Criterion("D"), P)
    M = P + cands.total(first[:3])
    best, _ = D.next_pose(cands, M, D.Criterion("D"), exclude=first[:3])
    assert best == first[3]


def test_sequential_uses_measured_readings(tetra):
    g = tetra.true_geometry()
    measured = true_readings(tetra, grid(tetra, 3)[[0, 4, 8, 2]], g)
    cand_q = grid(tetra, 6)
    out = D.sequential(
        tetra, measured, g, cand_q, FREE, prior=np.diag(tetra.tolerances[1:11] ** -2.0)
    )
    c = out["candidates"]
    M = out["information"]
    direct = [logdet(M + c.U[x].T @ c.U[x]) for x in range(len(c))]
    assert np.array_equal(out["q_a"], cand_q[int(np.argmax(direct))])


# multiplicative algorithm and the efficiency certificate ----------------------------------------
def test_multiplicative_linear_regression_optimum():
    x = np.linspace(-1, 1, 11)
    c = synthetic(np.column_stack([np.ones_like(x), x]))
    cert = D.multiplicative(c, 10, tol=1e-6, max_iter=20000)
    np.testing.assert_allclose(cert.weights[[0, -1]], 0.5, atol=1e-3)
    assert cert.efficiency_bound >= 1 - 1e-6
    assert cert.max_variance == pytest.approx(2.0, rel=1e-5)  # Kiefer-Wolfowitz: max d = m


def test_multiplicative_quadratic_regression_optimum():
    x = np.linspace(-1, 1, 21)
    c = synthetic(np.column_stack([np.ones_like(x), x, x**2]))
    cert = D.multiplicative(c, 6, tol=1e-6, max_iter=50000)
    np.testing.assert_allclose(cert.weights[[0, 10, 20]], 1 / 3, atol=2e-3)  # Kiefer: -1, 0, 1
    assert cert.max_variance == pytest.approx(3.0, rel=1e-5)


def test_efficiency_bound_is_a_valid_lower_bound():
    """Exact designs of the quadratic regression: their true D-efficiency against the
    known optimum (1/3 at -1, 0, 1) is never below the reported bound."""
    x = np.linspace(-1, 1, 21)
    F = np.column_stack([np.ones_like(x), x, x**2])
    c = synthetic(F)
    n = 6
    opt = logdet(n * (F[[0, 10, 20]].T @ F[[0, 10, 20]]) / 3)
    cert = D.multiplicative(c, n, tol=1e-2)
    assert cert.log_det_upper >= opt - 1e-9
    rng = np.random.default_rng(0)
    for _ in range(200):
        idx = rng.choice(21, n, replace=True)
        b = D.efficiency_bound(c, idx, cert)["d_efficiency_lower_bound"]
        true = np.exp((logdet(c.total(idx)) - opt) / 3) if logdet(c.total(idx)) > -np.inf else 0.0
        assert b <= true + 1e-12 and b <= 1.0
    best = np.array([0, 0, 10, 10, 20, 20])
    assert D.efficiency_bound(c, best, cert)["d_efficiency_lower_bound"] >= 0.99


def test_efficiency_bound_with_prior_bounds_every_design():
    """With a prior the optimum is unknown; no continuous design may exceed the bound."""
    rng = np.random.default_rng(4)
    F = rng.standard_normal((30, 4))
    c = synthetic(F)
    P = 0.5 * np.eye(4)
    n = 5
    cert = D.multiplicative(c, n, P, tol=1e-4)
    assert cert.log_det_upper - cert.log_det < 4 * 1e-3
    for w in rng.dirichlet(np.full(30, 0.3), size=2000):
        assert logdet(n * (F.T * w) @ F + P) <= cert.log_det_upper + 1e-9
    # the optimum by a general-purpose optimiser (softmax weights) stays below the bound too
    res = minimize(lambda z: -logdet(n * (F.T * softmax(z)) @ F + P), np.zeros(30), method="BFGS")
    assert -res.fun <= cert.log_det_upper + 1e-9
    assert -res.fun >= cert.log_det - 1e-6  # and the multiplicative algorithm got there too


# invariance under column scaling --------------------------------------------------------------
def test_D_design_invariant_under_column_scaling(tetra):
    q = grid(tetra, 7)
    a = D.candidate_set(tetra, q, FREE, scaling="tolerance")
    b = D.candidate_set(tetra, q, FREE, scaling="unit")
    s = np.random.default_rng(3).uniform(0.01, 100.0, len(FREE))
    c = D.Candidates(
        tetra,
        a.q_a,
        a.U * s,
        a.p,
        a.names,
        a.scale * s,
        "random",
        a.g,
        a.Sigma_as,
        a.rows,
        a.n_input,
    )
    crit = D.Criterion("D")
    picks = [D.exchange(x, 9, crit, restarts=1, seed=2) for x in (a, b, c)]
    assert np.array_equal(picks[0], picks[1]) and np.array_equal(picks[0], picks[2])
    greedy = [D.greedy(x, 9, crit) for x in (a, b, c)]
    assert np.array_equal(greedy[0], greedy[1]) and np.array_equal(greedy[0], greedy[2])
    bounds = [
        D.efficiency_bound(x, picks[0], D.multiplicative(x, 9))["d_efficiency_lower_bound"]
        for x in (a, b, c)
    ]
    np.testing.assert_allclose(bounds, bounds[0], rtol=1e-3)
    # log det differences between two designs are scale free
    other = np.arange(9)
    diffs = [logdet(x.total(picks[0])) - logdet(x.total(other)) for x in (a, b, c)]
    np.testing.assert_allclose(diffs, diffs[0], rtol=1e-8)


def test_A_criterion_depends_on_the_scaling(tetra):
    q = grid(tetra, 7)
    a = D.exchange(
        D.candidate_set(tetra, q, FREE, scaling="tolerance"), 9, D.Criterion("A"), restarts=0
    )
    b = D.exchange(D.candidate_set(tetra, q, FREE, scaling="unit"), 9, D.Criterion("A"), restarts=0)
    assert not np.array_equal(np.sort(a), np.sort(b))


# tetra2dof against the paper's grid -----------------------------------------------------------
def test_D_optimal_design_beats_the_25_pose_grid(tetra):
    des = D.design(tetra, 25, "D", grid=17, names=FREE)
    grid25 = practical(tetra, grid(tetra, 5), names=FREE)
    assert des.log_det > grid25.log_det + 1.0  # det more than e times larger
    assert des.log_det == pytest.approx(practical(tetra, des.q_a, names=FREE).log_det, rel=1e-9)
    assert len({tuple(q) for q in des.q_a}) == 25
    # the grid is one of the candidate designs: its bound is lower than the design's
    idx = [int(np.flatnonzero(np.all(des.candidates.q_a == q, axis=1))[0]) for q in grid(tetra, 5)]
    grid_bound = D.efficiency_bound(des.candidates, idx, des.certificate)[
        "d_efficiency_lower_bound"
    ]
    assert 0 < grid_bound < des.d_efficiency_lower_bound <= 1.0
    d = des.to_dict()
    json.dumps(d, allow_nan=False)
    assert d["rank"] == 10 and d["n"] == 25 and d["d_efficiency_lower_bound"] > 0.8


def test_design_with_tolerance_prior_covers_rank_deficiency(tetra):
    names = list(tetra.default_names)
    with pytest.raises(D.DesignError, match=r'fix=\["l_post"\]'):
        D.design(tetra, 25, "D", grid=9, names=names)
    des = D.design(tetra, 25, "D", grid=9, names=names, prior="tolerances", restarts=0)
    P = np.diag(tetra.tolerances[:11] ** -2.0)
    grid25 = practical(tetra, grid(tetra, 5), names=names, prior_information=P)
    assert des.log_det > grid25.log_det
    assert des.d_efficiency_lower_bound > 0.5


def test_replicated_design_approaches_the_continuous_optimum(tetra, cands):
    des = D.design(
        tetra, 40, "D", candidates=grid(tetra, 7), names=FREE, replicate=True, restarts=0
    )
    assert des.d_efficiency_lower_bound > 0.97
    assert len({tuple(q) for q in des.q_a}) < 40


# task criterion -------------------------------------------------------------------------------
def apex_fd(model, q_a, g, idx, h=1e-6):
    """d apex / d g at fixed actuator settings by central differences of the kinematics."""

    def apex(gg):
        fk = kinematics(model, q_a, gg)
        return model.evaluate_tool(fk.p, gg)[0]

    cols = []
    for j in idx:
        e = np.zeros_like(g)
        e[j] = h
        cols.append((apex(g + e) - apex(g - e)) / (2 * h))
    return np.stack(cols, axis=2)


def test_task_weight_matches_finite_differences(tetra):
    q = grid(tetra, 3)
    idx = tetra.index(FREE)
    scale = tetra.tolerances[idx]
    T = apex_fd(tetra, q, tetra.nominal, idx) * scale
    ref = np.einsum("kti,ktj->ij", T, T) / len(q)
    got = D.task_weight(tetra, q, FREE, scale)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-8 * np.abs(ref).max())

    # a user function of p: the origin of E (first three pose coordinates)
    def origin(p):
        return p[:, :3]

    def origin_fd(gg):
        return kinematics(tetra, q, gg).p[:, :3]

    cols = []
    for j in idx:
        e = np.zeros_like(tetra.nominal)
        e[j] = 1e-6
        cols.append((origin_fd(tetra.nominal + e) - origin_fd(tetra.nominal - e)) / 2e-6)
    T2 = np.stack(cols, axis=2) * scale
    ref2 = np.einsum("kti,ktj->ij", T2, T2) / len(q)
    got2 = D.task_weight(tetra, q, FREE, scale, function=origin)
    np.testing.assert_allclose(got2, ref2, rtol=1e-5, atol=1e-8 * np.abs(ref2).max())


def test_task_design_value_is_mean_predicted_apex_variance(tetra):
    des = D.design(tetra, 12, "task", grid=7, names=FREE, restarts=0)
    c = des.candidates
    idx = tetra.index(FREE)
    T = apex_fd(tetra, c.q_a, tetra.nominal, idx)
    C = np.linalg.inv(des.information) * np.outer(c.scale, c.scale)  # parameter units
    mean_var = np.mean(np.einsum("kti,ij,ktj->k", T, C, T))
    assert des.value == pytest.approx(mean_var, rel=1e-5)


# candidates -----------------------------------------------------------------------------------
def test_candidate_filtering(tetra):
    q = np.array([[5.0, 5.0], [np.nan, 3.0], [5.0, 30.0], [-1.0, 2.0], [9.0, 9.0]])
    c = D.candidate_set(tetra, q, FREE)
    assert len(c) == 2 and list(c.rows) == [0, 4]
    assert c.dropped == {"outside the travel limits": [1, 2, 3]}
    with pytest.raises(D.DesignError, match="none of the 2 candidates is usable: 2 near singular"):
        D.candidate_set(tetra, q[[0, 4]], FREE, singular_tol=0.5)
    sing = D.singularity(
        tetra, c.p, c.q_a, kinematics(tetra, c.q_a, tetra.nominal).q_c, tetra.nominal
    )
    assert np.all((sing > D.SINGULAR) & (sing <= 1.0))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(candidates=np.zeros((0, 2))), "the candidate set is empty"),
        (
            dict(candidates=np.array([[30.0, 1.0], [1.0, -4.0]])),
            "none of the 2 candidates is usable",
        ),
        (dict(grid=3, n=10), "10 poses requested but only 9"),
        (dict(criterion="G"), "unknown criterion"),
        (dict(n=3), "at least 4 are needed"),
        (dict(n=0), "positive integer"),
    ],
)
def test_design_errors(tetra, kwargs, message):
    kw = dict(n=5, grid=5, names=FREE)
    kw.update(kwargs)
    n = kw.pop("n")
    with pytest.raises(D.DesignError, match=message):
        D.design(tetra, n, **kw)


# CLI -------------------------------------------------------------------------------------------
def test_cli_design_feeds_simulate(tmp_path, tetra, capsys):
    poses, out, meas = tmp_path / "poses.csv", tmp_path / "design.json", tmp_path / "meas.csv"
    argv = [
        "design",
        "--model",
        "tetra2dof",
        "--n",
        "12",
        "--criterion",
        "D",
        "--grid",
        "9",
        "--fix",
        "l_post",
        "--out",
        str(poses),
        "--json",
        str(out),
    ]
    assert main(argv) == 0
    assert "D-efficiency >=" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert (
        0 < data["d_efficiency_lower_bound"] <= 1 and data["n"] == 12 and data["criterion"] == "D"
    )
    assert data["parameters"] == FREE and data["rank"] == 10
    q_a = read_settings(poses, tetra)
    assert q_a.shape == (12, 2)
    assert main(["simulate", "--poses", str(poses), "--out", str(meas), "--seed", "3"]) == 0
    frame = pd.read_csv(meas)
    np.testing.assert_allclose(frame[["qx", "qy"]].to_numpy(), q_a, atol=1e-3)  # noise 50 nm


def test_cli_design_candidates_file_and_prior(tmp_path):
    cand = tmp_path / "cand.csv"
    pd.DataFrame(grid(get_tetra(), 6), columns=["qx", "qy"]).to_csv(cand, index=False)
    out = tmp_path / "d.json"
    argv = [
        "design",
        "--n",
        "10",
        "--criterion",
        "task",
        "--candidates",
        str(cand),
        "--prior",
        "tolerances",
        "--out",
        str(tmp_path / "p.csv"),
        "--json",
        str(out),
    ]
    assert main(argv) == 0
    data = json.loads(out.read_text())
    assert data["prior"] and len(data["parameters"]) == 11 and data["candidates"]["total"] == 36


def get_tetra():
    from redcal.estimation.mechanisms import get

    return get("tetra2dof")


@pytest.mark.parametrize(
    "content, extra, message",
    [
        ("qx,qy\n", [], "header but no data rows"),
        ("", [], "the file is empty"),
        (
            "qx,qy\n40,1\n1,-3\n",
            [],
            "none of the 2 candidates is usable: 2 outside the travel limits",
        ),
        ("qx,qy\n1,1\n5,5\n9,9\n", [], "12 poses requested but only 3"),
        ("qx,qy\n1,1\n", ["--fix", "nope"], "unknown parameter"),
    ],
)
def test_cli_design_bad_input(tmp_path, capsys, content, extra, message):
    cand = tmp_path / "cand.csv"
    cand.write_text(content)
    argv = [
        "design",
        "--n",
        "12",
        "--candidates",
        str(cand),
        "--fix",
        "l_post",
        *extra,
        "--out",
        str(tmp_path / "p.csv"),
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "p.csv").exists()


def test_cli_design_unknown_criterion_and_rank_deficiency(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["design", "--n", "5", "--criterion", "G", "--out", str(tmp_path / "p.csv")])
    assert exc.value.code == 2
    assert "invalid choice: 'G'" in capsys.readouterr().err
    assert main(["design", "--n", "5", "--grid", "5", "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "0.62 l_post - 0.62 h_apex - 0.47 a_base" in err and "--fix l_post" in err


@pytest.mark.skipif(
    importlib.util.find_spec("redcal.reports.html") is None, reason="redcal.reports.html not there"
)
def test_cli_design_report(tmp_path):
    argv = [
        "design",
        "--n",
        "8",
        "--grid",
        "6",
        "--fix",
        "l_post",
        "--restarts",
        "0",
        "--out",
        str(tmp_path / "p.csv"),
        "--report",
        str(tmp_path / "rep"),
    ]
    assert main(argv) == 0
    assert (tmp_path / "rep" / "report.html").exists()


@pytest.mark.slow
def test_design_study_runs(tmp_path):
    from redcal.studies import design as study

    assert (
        study.main(
            [
                "--sizes",
                "10",
                "25",
                "--trials",
                "20",
                "--random",
                "1",
                "--quiet",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["d_optimal_beats_grid_at_25"] is True
    assert 5 <= s["smallest_matching_n"]["A"] <= 25
    assert read_settings(tmp_path / "poses_D_N25.csv", get_tetra()).shape == (25, 2)


def test_design_given_measured_poses_is_the_sequential_next_pose(tetra):
    g = tetra.true_geometry()
    measured = true_readings(tetra, grid(tetra, 3)[[0, 4, 8, 2]], g)
    cand_q = grid(tetra, 6)
    nxt = D.design(
        tetra, 1, "D", candidates=cand_q, names=FREE, g=g, measured=measured, algorithm="greedy"
    )
    seq = D.sequential(tetra, measured, g, cand_q, FREE)
    assert np.array_equal(nxt.q_a[0], seq["q_a"]) and nxt.n_measured == 4
    assert nxt.total_rank == 10 and nxt.identifiability().rank == tetra.redundancy
    two = D.design(tetra, 3, "D", candidates=cand_q, names=FREE, g=g, measured=measured)
    M0 = seq["information"]
    assert two.log_det == pytest.approx(logdet(M0 + two.candidates.total(two.indices)), rel=1e-12)
    assert 0 < two.d_efficiency_lower_bound <= 1


def test_cli_design_next_poses_after_measured(tmp_path, capsys):
    meas, poses = tmp_path / "meas.csv", tmp_path / "next.csv"
    assert main(["simulate", "--grid", "3", "--out", str(meas)]) == 0
    argv = [
        "design",
        "--n",
        "2",
        "--grid",
        "9",
        "--fix",
        "l_post",
        "--measured",
        str(meas),
        "--out",
        str(poses),
        "--restarts",
        "0",
    ]
    assert main(argv) == 0
    assert "given the 9 poses measured so far" in capsys.readouterr().out
    assert read_settings(poses, get_tetra()).shape == (2, 2)


def test_losses_within_the_ridge_rounding_tie_while_singular():
    """While the information is singular the D-loss is resolved only to about m eps / RIDGE
    (mirrored five-bar poses round 4e-6 apart at a loss of 36): closer losses go to the first
    candidate, farther ones to the smaller; otherwise only the relative TIE applies."""
    losses = np.array([36.0 + 4e-6, 36.0, 40.0])
    assert D._first_best(losses) == 1
    assert D._first_best(losses, 10 * D.SINGULAR_TIE) == 0
    assert D._first_best(losses + [1e-3, 0.0, 0.0], 10 * D.SINGULAR_TIE) == 1
