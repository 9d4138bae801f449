"""Identifiability: indices against hand-computed values, the tetra2dof null space against an
independent SVD of the stacked H, structural vs practical rank, the sensor-set study and the
Monte Carlo check of the linearised covariance."""

import dataclasses
import importlib.util
import json
import warnings

import numpy as np
import pytest
import scipy.linalg
from redcal.estimation import identifiability as ident
from redcal.estimation import montecarlo
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import grid, true_readings
from redcal.estimation.transforms import reading_covariance

from redcal.cli import main

from .conftest import FREE_TETRA as NAMES10  # free with l_post fixed


@pytest.fixture(scope="module")
def setup(tetra):
    sc = tetra.scenario
    S = reading_covariance(tetra, sc["sigma_a"], sc["sigma_s"])
    q_a = grid(tetra, 5)
    q = true_readings(tetra, q_a, tetra.nominal)
    H = redundancy(tetra, q, tetra.nominal, S).H
    return S, q_a, q, H


def independent_J(model, H, S, names):
    """Stacked whitened, tolerance-scaled J built with plain numpy, pose by pose."""
    idx = [model.parameter_names.index(n) for n in names]
    W = np.linalg.inv(np.linalg.cholesky(S))
    tol = model.tolerances[idx]
    return np.vstack([W @ H[k][:, idx] * tol for k in range(len(H))]), tol


# indices on small matrices -----------------------------------------------------------------
def test_indices_hand_computed():
    # s = (4, 2, 1), m = 4 poses: O1 = (4*2*1)^(1/3) / sqrt(4) = 2 / 2 = 1 (exponent 1/L, L = 3)
    o = ident.observability_indices(np.array([1.0, 4.0, 2.0]), 4)
    assert o["O1"] == pytest.approx(1.0)
    assert o["O2"] == pytest.approx(0.25)
    assert o["O3"] == pytest.approx(1.0)
    assert o["O4"] == pytest.approx(0.25)
    assert o["O5"] == pytest.approx(1.0 / (0.25 + 0.5 + 1.0))


def test_indices_use_singular_values_of_J_not_JTJ():
    rng = np.random.default_rng(1)
    Q1, _ = np.linalg.qr(rng.standard_normal((6, 3)))
    Q2, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    J = Q1 @ np.diag([5.0, 3.0, 0.5]) @ Q2.T
    res = ident.analyse_matrix(J, ["a", "b", "c"], np.ones(3), np.ones(3), n_poses=2)
    np.testing.assert_allclose(res.singular_values, [5.0, 3.0, 0.5], rtol=1e-12)
    assert res.indices["O3"] == pytest.approx(0.5)  # J^T J would give 0.25
    assert res.indices["O1"] == pytest.approx((5 * 3 * 0.5) ** (1 / 3) / np.sqrt(2))
    assert res.condition_number == pytest.approx(10.0)


def test_verdicts_identifiable_weak_not_identifiable():
    # scale = tolerance = (0.1, 0.2, 0.3); column j of J carries information s_j / tolerance_j
    tol = np.array([0.1, 0.2, 0.3])
    J = np.diag([10.0, 0.5, 0.0])  # std = tol / s: 0.01 (< tol), 0.4 (> tol), infinite
    res = ident.analyse_matrix(J, ["a", "b", "c"], tol, tol, n_poses=3)
    assert res.verdicts == {"a": "identifiable", "b": "weak", "c": "not identifiable"}
    np.testing.assert_allclose(res.std[:2], [0.01, 0.4])
    assert res.null_combinations() == ["1.00 c"]
    assert res.weak_combinations() == ["1.00 b"]
    assert res.dependent == ["c"] and res.base_parameters == ["a", "b"]
    assert res.rank == 2 and res.informative_rank == 1


def test_fewer_rows_than_parameters():
    res = ident.analyse_matrix(
        np.array([[1.0, 1.0, 0.0]]), ["a", "b", "c"], np.ones(3), np.ones(3), 1
    )
    assert res.rank == 1 and len(res.singular_values) == 3
    N = res.null_space
    assert N.shape == (3, 2)
    np.testing.assert_allclose(np.array([[1.0, 1.0, 0.0]]) @ N, 0, atol=1e-12)


def test_combination_text():
    assert (
        ident.combination(["x_apex", "y_push_x"], [-0.70710678, 0.70710678])
        == "0.71 x_apex - 0.71 y_push_x"
    )
    assert ident.combination(["a", "b", "c"], [0.1, -0.9, 0.001]) == "0.90 b - 0.10 a"


# tetra2dof on the paper's 25-pose grid ------------------------------------------------------
def test_null_space_is_the_svd_null_space_of_stacked_H(tetra, setup):
    S, _, _, H = setup
    names = list(tetra.default_names)
    res = ident.analyse(tetra, H, S)
    J, tol = independent_J(tetra, H, S, names)
    _, s, Vt = np.linalg.svd(J)
    assert s[-1] / s[0] < 1e-12 and s[-2] / s[0] > 1e-6  # rank 10 of 11, independently
    v = Vt[-1] * tol
    v /= np.linalg.norm(v)
    assert res.rank == 10 and not res.full_rank
    assert res.null_space.shape == (11, 1)
    assert abs(res.null_space[:, 0] @ v) == pytest.approx(1.0, abs=1e-10)
    np.testing.assert_allclose(res.singular_values, s, rtol=1e-9, atol=1e-9 * s[0])
    # the combination involves exactly l_post, h_apex and a_base
    members = {n for n, c in zip(names, v, strict=True) if abs(c) > 1e-6}
    assert members == {"l_post", "h_apex", "a_base"}
    assert res.null_combinations()[0].split()[1::3] == ["l_post", "h_apex", "a_base"]
    d = res.null_dicts()[0]
    assert set(d) == set(names)
    assert abs(np.array([d[n] for n in names]) @ v) == pytest.approx(1.0, abs=1e-10)


@pytest.mark.parametrize("fixed", ["l_post", "h_apex", "a_base"])
def test_fixing_one_member_restores_full_rank(tetra, setup, fixed):
    S, _, _, H = setup
    names = [n for n in tetra.default_names if n != fixed]
    res = ident.analyse(tetra, H, S, names)
    J, _ = independent_J(tetra, H, S, names)
    s = np.linalg.svd(J, compute_uv=False)
    assert res.full_rank and np.linalg.matrix_rank(J, tol=1e-8 * s[0]) == 10
    assert all(v != "not identifiable" for v in res.verdicts.values())


def test_fixing_a_non_member_does_not(tetra, setup):
    S, _, _, H = setup
    names = [n for n in tetra.default_names if n != "x_apex"]
    res = ident.analyse(tetra, H, S, names)
    assert res.rank == 9 and not res.full_rank


def test_null_direction_is_a_first_order_invariance(tetra, setup):
    """Moving g along the null direction leaves the discrepancies at noise-free readings
    ~unchanged (second order), unlike a random direction of the same size."""
    S, _, q, H = setup
    res = ident.analyse(tetra, H, S)
    W = np.linalg.inv(np.linalg.cholesky(S))
    v = np.zeros(len(tetra.nominal))
    v[: len(tetra.default_names)] = res.null_space[:, 0]
    u = np.zeros_like(v)
    u[: len(tetra.default_names)] = np.random.default_rng(0).standard_normal(
        len(tetra.default_names)
    )
    u /= np.linalg.norm(u)
    t = 1e-4  # mm
    along = np.linalg.norm(
        redundancy(tetra, q, tetra.nominal + t * v, S, jacobians=False).delta_q @ W.T
    )
    random = np.linalg.norm(
        redundancy(tetra, q, tetra.nominal + t * u, S, jacobians=False).delta_q @ W.T
    )
    assert along < 1e-4 * random


def test_base_parameters_and_regrouping(tetra, setup):
    S, _, _, H = setup
    res = ident.analyse(tetra, H, S)
    assert res.dependent == ["l_post"]
    assert res.base_parameters == [n for n in tetra.default_names if n != "l_post"]
    # regrouping: moving l_post by 1 and each base parameter by -G leaves J unchanged
    names = list(tetra.default_names)
    r = np.zeros(len(names))
    r[names.index("l_post")] = 1.0
    for b, terms in res.regrouping().items():
        r[names.index(b)] = -terms["l_post"]
    J, tol = independent_J(tetra, H, S, names)
    s = np.linalg.svd(J, compute_uv=False)
    assert np.linalg.norm(J @ (r / tol)) < 1e-12 * s[0] * np.linalg.norm(r / tol)


def test_qr_order_is_pivoted_qr_of_J(tetra, setup):
    S, _, _, H = setup
    res = ident.analyse(tetra, H, S)
    J, _ = independent_J(tetra, H, S, list(tetra.default_names))
    _, R, piv = scipy.linalg.qr(J, mode="economic", pivoting=True)
    order = res.qr_order()
    assert [n for n, _ in order] == [tetra.default_names[j] for j in piv]
    np.testing.assert_allclose(
        [r for _, r in order], np.abs(np.diag(R)), rtol=1e-6, atol=1e-9 * abs(R[0, 0])
    )
    assert order[-1][0] in {"l_post", "h_apex", "a_base"}


def test_prior_covers_the_null_space(tetra, setup):
    S, _, _, H = setup
    idx = tetra.index(list(tetra.default_names))
    P = np.diag(tetra.tolerances[idx] ** -2.0)
    res = ident.analyse(tetra, H, S, prior_information=P)
    assert res.rank == 10  # the SVD is of the data alone
    assert np.all(np.isfinite(res.std)) and np.all(res.std <= tetra.tolerances[idx] * (1 + 1e-9))
    J, tol = independent_J(tetra, H, S, list(tetra.default_names))
    C = np.linalg.inv(J.T @ J + np.eye(len(idx))) * np.outer(tol, tol)
    np.testing.assert_allclose(res.covariance(), C, rtol=1e-8, atol=1e-14)


# structural versus practical --------------------------------------------------------------
def test_structural_versus_practical(tetra):
    gen = ident.structural(tetra, K=60, seed=3)
    assert gen.rank == 10 and gen.extras["kind"] == "structural"
    assert gen.null_combinations()[0].split()[1::3] == ["l_post", "h_apex", "a_base"]
    one = np.repeat(grid(tetra, 5)[7:8], 25, axis=0)  # one pose, measured 25 times
    prac = ident.practical(tetra, one)
    H1, ok = ident.redundancy_at_settings(tetra, one, tetra.nominal, prac_noise(tetra))
    J, _ = independent_J(tetra, H1, prac_noise(tetra), list(tetra.default_names))
    s = np.linalg.svd(J, compute_uv=False)
    assert prac.rank == np.linalg.matrix_rank(J, tol=1e-8 * s[0]) == tetra.redundancy == 3
    cmp = ident.pose_set_losses(gen, prac)
    assert cmp["structural_rank"] == 10 and cmp["practical_rank"] == 3
    assert len(cmp["lost_directions"]) == 7
    assert "x_apex" in cmp["lost_parameters"] and "l_post" not in cmp["lost_parameters"]
    grid_cmp = ident.pose_set_losses(gen, ident.practical(tetra, grid(tetra, 5)))
    assert grid_cmp["lost_directions"] == [] and grid_cmp["lost_parameters"] == []


def prac_noise(model):
    sc = model.scenario
    return reading_covariance(model, sc["sigma_a"], sc["sigma_s"])


def test_practical_rejects_unreachable_settings(tetra):
    with pytest.raises(ValueError, match="row 2, column 'qy'"):
        ident.practical(tetra, np.array([[5.0, 5.0], [5.0, 40.0]]))


# sensor sets ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def subset_parts(tetra, setup):
    S, q_a, _, _ = setup
    sub = ident.sensor_subset(tetra, ["sz", "sx"])
    S_sub = ident.subset_covariance(tetra, S, sub)
    q = true_readings(sub, q_a, tetra.nominal)
    return sub, S_sub, q


def test_sensor_subset_view(tetra, subset_parts):
    sub, S_sub, q = subset_parts
    assert sub.sensor_names == ("sx", "sz") and sub.reading_names == ("qx", "qy", "sx", "sz")
    assert sub.n_q == 4 and sub.redundancy == 2
    assert S_sub.shape == (4, 4) and S_sub[3, 3] == prac_noise(tetra)[4, 4]
    full = true_readings(tetra, grid(tetra, 5), tetra.nominal)
    np.testing.assert_array_equal(q, full[:, [0, 1, 2, 4]])


def test_sensor_subset_equals_recompiled_mechanism(tetra, subset_parts):
    """The view (parent's compiled model, sliced rows) against a mechanism compiled anew
    with the reduced metrology."""
    sub, S_sub, q = subset_parts
    fresh = dataclasses.replace(
        tetra,
        name="fresh",
        f_s=tetra.f_s.extract([0, 2], [0]),
        sensor_names=("sx", "sz"),
        groups=sub.groups,
        reading_units=sub.reading_units,
        _compiled=None,
        _tool=None,
    )
    H_view = redundancy(sub, q, tetra.nominal, S_sub).H
    H_fresh = redundancy(fresh, q, tetra.nominal, S_sub).H
    np.testing.assert_allclose(H_view, H_fresh, rtol=0, atol=1e-10 * np.abs(H_fresh).max())


def test_sensor_subset_H_matches_finite_differences_not_rows_of_full_H(tetra, setup, subset_parts):
    sub, S_sub, q = subset_parts
    g0 = tetra.nominal
    H = redundancy(sub, q, g0, S_sub).H
    h = 1e-5
    for j in (0, 1, 2, 5, 9):  # l_post, a_base, h_apex, y_push_x, off_qx
        e = np.zeros_like(g0)
        e[j] = h
        dp = redundancy(sub, q, g0 + e, S_sub, jacobians=False).delta_q
        dm = redundancy(sub, q, g0 - e, S_sub, jacobians=False).delta_q
        fd = (dp - dm) / (2 * h)
        assert np.max(np.abs(H[:, :, j] - fd)) < 1e-6 * max(np.abs(fd).max(), 1e-3)
    # the rows of the full H for (qx, qy, sx, sz) are a different matrix: L^+ used sy too
    H_full_rows = setup[3][:, [0, 1, 2, 4], :]
    assert np.max(np.abs(H_full_rows - H)) > 1e-3 * np.abs(H).max()


def test_information_grows_with_sensors(tetra, setup):
    """Fisher information of a sensor superset dominates that of a subset (PSD difference)."""
    S, q_a, _, _ = setup
    names = list(tetra.default_names)

    def info(keep):
        sub = ident.sensor_subset(tetra, keep)
        Ss = ident.subset_covariance(tetra, S, sub)
        H, ok = ident.redundancy_at_settings(sub, q_a, tetra.nominal, Ss)
        assert ok.all()
        J = ident.stacked(H, Ss, tetra.index(names), tetra.tolerances[:11])
        return J.T @ J

    small, big, full = info(["sy"]), info(["sy", "sz"]), info(["sx", "sy", "sz"])
    for a, b in ((small, big), (big, full)):
        ev = np.linalg.eigvalsh(b - a)
        assert ev[0] > -1e-9 * np.abs(ev).max()
        assert ev[-1] > 1e-3 * np.abs(b).max()  # and strictly more information somewhere


def test_sensor_study(tetra, setup):
    S, q_a, _, H = setup
    names = list(tetra.default_names) + ["off_sx", "off_sy", "off_sz"]
    study = ident.sensor_study(tetra, q_a, names=names)
    assert [r["sensors"] for r in study][:3] == [["sx"], ["sy"], ["sz"]] and len(study) == 7
    one = study[0]
    assert one["absent"] == ["off_sy", "off_sz"] and one["n_parameters"] == 12
    assert one["redundancy"] == 1
    full = study[-1]
    ref = ident.analyse(
        tetra,
        redundancy(tetra, true_readings(tetra, q_a, tetra.nominal), tetra.nominal, S).H,
        S,
        names,
    )
    assert full["rank"] == ref.rank == 13 and full["absent"] == []
    np.testing.assert_allclose(full["singular_values"], ref.singular_values, rtol=1e-9, atol=1e-6)
    json.dumps(study, allow_nan=False)


def test_sensor_subset_errors(tetra):
    with pytest.raises(KeyError, match="unknown sensor"):
        ident.sensor_subset(tetra, ["sq"])
    with pytest.raises(ValueError, match="at least one sensor"):
        ident.sensor_subset(tetra, [])


# Monte Carlo check of the linearised covariance ---------------------------------------------
def test_batched_monte_carlo_equals_calibrator(tetra):
    g = tetra.true_geometry()
    S = prac_noise(tetra)
    q_a = grid(tetra, 5)
    a, oka = montecarlo.monte_carlo(tetra, q_a, g, S, NAMES10, trials=3, seed=5, method="batched")
    b, okb = montecarlo.monte_carlo(
        tetra, q_a, g, S, NAMES10, trials=3, seed=5, method="calibrator"
    )
    std = ident.practical(tetra, q_a, g, S, NAMES10).std
    assert oka.all() and okb.all()
    assert np.max(np.abs(a - b) / std) < 1e-4


def test_nonlinearity_check_confirms_the_paper_scenario(tetra):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning expected
        check = montecarlo.nonlinearity_check(
            tetra, grid(tetra, 5), NAMES10, trials=50, method="batched"
        )
    assert check.ok and check.converged == 50
    assert np.all((check.ratio > 0.7) & (check.ratio < 1.4))
    json.dumps(check.to_dict(), allow_nan=False)


def test_nonlinearity_check_warns_at_100x_noise(tetra):
    """At 100x the paper's noise, h_apex (linear std ~4e-4 mm) is pushed around by the
    second-order effect of the other parameters' spread: the check must say so."""
    S = reading_covariance(tetra, 5e-3, 2e-3)
    with pytest.warns(UserWarning, match="not to be trusted.*h_apex"):
        check = montecarlo.nonlinearity_check(
            tetra, grid(tetra, 5), NAMES10, Sigma_as=S, trials=50, method="batched"
        )
    assert not check.ok and "h_apex" in check.disagree


def test_monte_carlo_with_prior_matches_posterior_covariance(tetra):
    names = list(tetra.default_names)  # rank deficient: the prior covers l_post
    q_a = grid(tetra, 5)
    check = montecarlo.nonlinearity_check(
        tetra, q_a, names, prior="tolerances", trials=50, method="batched"
    )
    assert check.ok, check.message


# CLI -------------------------------------------------------------------------------------------
def test_cli_identify_json(tmp_path, tetra, setup, capsys):
    out = tmp_path / "id.json"
    assert main(["identify", "--grid", "5", "--structural", "40", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for key in ("singular_values", "rank", "null_space", "base_parameters", "indices", "verdicts"):
        assert key in data
    assert data["rank"] == 10 and set(data["indices"]) == {"O1", "O2", "O3", "O4", "O5"}
    S, _, _, H = setup
    J, tol = independent_J(tetra, H, S, list(tetra.default_names))
    v = np.linalg.svd(J)[2][-1] * tol
    coef = np.array([data["null_space"][0][n] for n in tetra.default_names])
    assert abs(coef @ v / np.linalg.norm(v)) == pytest.approx(1.0, abs=1e-9)
    assert (
        data["verdicts"]["l_post"] == "not identifiable" and "l_post" not in data["base_parameters"]
    )
    assert data["structural"]["structural_rank"] == 10
    assert "not identifiable: 0.62 l_post - 0.62 h_apex - 0.47 a_base" in capsys.readouterr().out


def test_cli_identify_fix_and_poses_file(tmp_path):
    poses = tmp_path / "poses.csv"
    poses.write_text(
        "pose,qx,qy\n"
        + "".join(
            f"{i},{a},{b}\n"
            for i, (a, b) in enumerate(
                [(1.5, 1.5), (17.5, 1.5), (1.5, 17.5), (17.5, 17.5), (9.5, 9.5), (5.5, 13.5)]
            )
        )
    )
    out = tmp_path / "id.json"
    assert (
        main(
            [
                "identify",
                "--poses",
                str(poses),
                "--fix",
                "l_post",
                "--structural",
                "0",
                "--sensors",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads(out.read_text())
    assert data["rank"] == 10 and data["null_space"] == [] and data["n_poses"] == 6
    assert len(data["sensor_study"]) == 7


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--fix", "l_pots"], "unknown parameter"),
        (["--grid", "0"], "--grid must be at least 1"),
        (["--poses", "missing.csv"], "no such file"),
        (["--model", "delta3"], "unknown model"),
    ],
)
def test_cli_identify_bad_input(tmp_path, capsys, argv, message):
    argv = [str(tmp_path / a) if a.endswith(".csv") else a for a in argv]
    assert main(["identify", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_identify_unreachable_poses(tmp_path, capsys):
    poses = tmp_path / "p.csv"
    poses.write_text("qx,qy\n5,5\n5,25\n")
    assert main(["identify", "--poses", str(poses)]) == 2
    assert "row 2, column 'qy'" in capsys.readouterr().err


@pytest.mark.skipif(
    importlib.util.find_spec("redcal.reports.html") is None, reason="redcal.reports.html not there"
)
def test_cli_identify_report(tmp_path):
    assert (
        main(
            [
                "identify",
                "--grid",
                "5",
                "--fix",
                "l_post",
                "--structural",
                "0",
                "--report",
                str(tmp_path / "rep"),
            ]
        )
        == 0
    )
    assert (tmp_path / "rep" / "report.html").exists()


@pytest.mark.slow
def test_identifiability_study_runs(tmp_path):
    from redcal.studies import identifiability as study

    assert (
        study.main(
            [
                "--random",
                "60",
                "--trials",
                "20",
                "--levels",
                "1",
                "100",
                "--quiet",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["models"]["tetra2dof"]["practical"]["rank"] == 10
    assert s["models"]["planar2r"]["structural"]["structural_rank"] == 6
    flagged = {r["parameter"] for r in s["nonlinearity"] if r["flagged"] and r["level"] == 100}
    assert "h_apex" in flagged
