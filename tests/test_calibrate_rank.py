"""The batch fit's rank check from the information matrix (identifiability.surely_full_rank)
against the SVD it replaces where it can, and the normal equations the evaluator keeps."""

import numpy as np
import pytest
from redcal.estimation import calibrate
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.identifiability import (
    CERTAIN,
    H_PRECISION,
    analyse_matrix,
    surely_full_rank,
)
from redcal.estimation.simulate import simulate

from .conftest import scenario


def _matrix(ratios: np.ndarray, rows: int = 400, seed: int = 0) -> np.ndarray:
    """A (rows, n) matrix with singular values 1, ratios... (orthonormal U, V)."""
    rng = np.random.default_rng(seed)
    s = np.concatenate([[1.0], ratios])
    U, _ = np.linalg.qr(rng.standard_normal((rows, len(s))))
    V, _ = np.linalg.qr(rng.standard_normal((len(s), len(s))))
    return (U * s) @ V.T


def _svd_full_rank(J: np.ndarray) -> bool:
    n = J.shape[1]
    return analyse_matrix(J, [f"p{i}" for i in range(n)], np.ones(n), np.ones(n), 1).full_rank


@pytest.mark.parametrize(
    "smallest, certain",
    [(1e-2, True), (3 * CERTAIN, True), (0.3 * CERTAIN, False), (1e-7, False), (0.0, False)],
)
def test_certificate_only_where_the_svd_finds_full_rank_with_margin(smallest, certain):
    J = _matrix(np.array([0.5, 0.1, smallest]))
    assert surely_full_rank(J.T @ J, np.ones(4), len(J)) is certain
    if certain:
        assert _svd_full_rank(J)
    # above H_PRECISION the SVD still finds full rank: those cases are left to it
    assert _svd_full_rank(J) is (smallest > H_PRECISION)


def test_certificate_scales_columns_and_refuses_nonfinite():
    J = _matrix(np.array([0.3, 0.01]))
    D = np.array([1e-3, 1.0, 1e4])
    # the information in parameter units of J D^-1, scaled back by D: the same J
    info = (J / D).T @ (J / D)
    assert surely_full_rank(info, D, len(J))
    assert not surely_full_rank(info, np.array([1.0, 1.0, 1e-9]), len(J))
    bad = info.copy()
    bad[0, 0] = np.nan
    assert not surely_full_rank(bad, D, len(J))
    assert surely_full_rank(np.zeros((0, 0)), np.zeros(0), 10)
    assert _svd_full_rank(np.zeros((10, 0)))


def test_certificate_accounts_for_the_spread_of_pose_weights():
    # a direction only a few rows see: weak in J (ratio 1e-7), strong once they weigh 1e12
    rng = np.random.default_rng(1)
    J = rng.standard_normal((300, 3))
    J[:, 2] = 1e-7 * rng.standard_normal(300)
    J[:3, 2] = 1.0 * rng.standard_normal(3)
    J[:3] *= 1e-7
    w = np.ones(300)
    w[:3] = 1e14
    Jw = J * np.sqrt(w)[:, None]
    assert surely_full_rank(Jw.T @ Jw, np.ones(3), 300)  # the weighted J looks fine
    ratio = np.linalg.svd(J, compute_uv=False)
    assert ratio[-1] / ratio[0] < CERTAIN  # but J itself is not certain
    assert not surely_full_rank(Jw.T @ Jw, np.ones(3), 300, spread=w.max() / w.min())


def test_fit_with_and_without_the_certificate_is_the_same(tetra, monkeypatch):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=31)
    w = np.linspace(0.5, 2.0, len(q))
    full_auto = calibrate.Problem.build(tetra, fix=["l_post"], Sigma_as=S).replace(auto=True)
    fits = {}
    for svd in (False, True):
        if svd:
            monkeypatch.setattr(calibrate, "_surely_full_rank", lambda *a: False)
        fits[svd] = [
            Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q, weights=w),
            Calibrator(tetra, fix="auto", Sigma_as=S).fit(q),
            Calibrator(full_auto).fit(q),  # auto on a full-rank set: nothing to fix
        ]
    for a, b in zip(fits[False], fits[True], strict=True):
        np.testing.assert_allclose(a.g, b.g, rtol=1e-12, atol=0)
        np.testing.assert_allclose(a.information, b.information, rtol=1e-12, atol=0)
        assert a.iterations == b.iterations and a.auto_fixed == b.auto_fixed
        assert a.problem.to_dict() == b.problem.to_dict()
    assert fits[False][1].auto_fixed == ["l_post"]
    assert fits[False][2].auto_fixed == [] and not fits[False][2].problem.auto
    fits[False][0].information[0, 0] += 0.0  # the result's own, writable copy


def test_rank_check_certified_on_a_full_rank_fit_without_the_svd(tetra, monkeypatch):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=32)

    def no_svd(*args, **kwargs):
        raise AssertionError("the SVD ran")

    monkeypatch.setattr(calibrate.Problem, "check_identifiable", no_svd)
    assert Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q).converged


def test_kept_normal_equations_follow_x_rows_weights_and_free(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=33)
    cal = Calibrator(tetra, fix=["l_post"], Sigma_as=S)
    ev = cal._evaluator(cal.problem, q, S, None, tetra.nominal)
    plain = calibrate.factors.PoseEvaluator(tetra, q, S, cal.free, tetra.nominal)
    x, rows = tetra.nominal[cal.free], np.arange(len(q))
    sqrt_w = np.ones(len(q))

    def agree(*args):
        mine, ref = ev.normal_equations(*args), plain._normal_equations(*args)
        for a, b in zip(mine, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-14, atol=0)
        return mine

    first = agree(x, rows)
    assert agree(x, rows) is first  # kept
    with pytest.raises(ValueError):
        first[0][0, 0] = 0.0  # read-only: a caller adding a prior copies
    agree(x + 1e-4, rows)
    agree(x + 1e-4, rows[1:])
    agree(x + 1e-4, rows[1:], sqrt_w)
    sqrt_w[5] = 0.5  # changed in place, as IRLS does
    agree(x + 1e-4, rows[1:], sqrt_w)
    free = cal.free[1:]
    ev.set_free(free)
    plain.set_free(free)
    assert agree((x + 1e-4)[1:], rows[1:], sqrt_w)[0].shape == (len(free), len(free))
