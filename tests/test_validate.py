"""Held-out validation: the prediction's derivatives against finite differences, the joint
chi-square against its dense formula, noise-free truth, Monte Carlo coverage and chi-square
when the model is right, and detection when it is wrong; bad held-out input is named."""

import warnings

import numpy as np
import pytest
from redcal.estimation import prediction as P
from redcal.estimation import validate as V
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import InputError
from redcal.estimation.simulate import grid, random_settings, simulate, true_readings
from scipy import stats

from tests.conftest import FIX, scenario


def _fd(model, q_a, g, h=1e-6):
    """Central differences of the predicted readings by q_a and by g."""
    base = lambda qa, gg: V.predict(model, qa, gg, jacobians=False).s  # noqa: E731
    S = np.stack(
        [(base(q_a + h * e, g) - base(q_a - h * e, g)) / (2 * h) for e in np.eye(model.n_a)],
        axis=2,
    )
    D = np.stack(
        [(base(q_a, g + h * e) - base(q_a, g - h * e)) / (2 * h) for e in np.eye(len(g))],
        axis=2,
    )
    return S, D


def test_derivatives_match_finite_differences(model):
    g = model.true_geometry()
    q_a = random_settings(model, 7, seed=4)
    pr = V.predict(model, q_a, g)
    assert pr.converged.all() and pr.S.shape == (7, model.n_s, model.n_a)
    S, D = _fd(model, q_a, g)
    scale = max(1.0, np.abs(pr.D).max())
    assert np.abs(pr.S - S).max() < 1e-6 * scale
    assert np.abs(pr.D - D).max() < 1e-6 * scale
    # and the prediction is the simulator's noise-free reading (an independent path)
    assert np.allclose(pr.s, true_readings(model, q_a, g)[:, model.n_a :], rtol=0, atol=1e-10)


def test_joint_chi2_equals_the_dense_formula():
    rng = np.random.default_rng(0)
    K, n_s, n_f = 6, 3, 4
    A = rng.standard_normal((K, n_s, n_s))
    B = A @ A.mT + np.eye(n_s)
    D = rng.standard_normal((K, n_s, n_f))
    L = rng.standard_normal((n_f, n_f))
    info = L @ L.T + np.eye(n_f)
    e = rng.standard_normal((K, n_s))
    dense = np.zeros((K * n_s, K * n_s))
    for k in range(K):
        dense[k * n_s : (k + 1) * n_s, k * n_s : (k + 1) * n_s] = B[k]
    Dk = D.reshape(K * n_s, n_f)
    dense += Dk @ np.linalg.inv(info) @ Dk.T
    want = e.reshape(-1) @ np.linalg.solve(dense, e.reshape(-1))
    assert V.joint_chi2(e, B, D, info) == pytest.approx(want, rel=1e-10)


def _fit(model, q, fix=(), free=None, S=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Calibrator(model, fix=list(fix), free=free, Sigma_as=S).fit(q)


def test_noise_free_truth_is_predicted_exactly(model):
    g, S, q_a, q = scenario(model)
    res = _fit(model, q, FIX[model.name], S=S)
    held = true_readings(model, random_settings(model, 12, seed=9), g)
    val = V.validate(res, held)
    assert val.rmse < 1e-8 and val.max < 1e-7
    assert val.nominal_rmse > 1e3 * max(val.rmse, 1e-12)
    d = val.to_dict()
    for key in ("rmse", "max", "nominal_rmse", "nominal_max", "per_pose", "coverage_95", "chi2"):
        assert key in d
    assert d["dof"] == 12 * model.n_s and len(d["per_pose"]["pose"]) == 12
    assert set(d["per_axis"]) == set(model.sensor_names)


def _campaign(model, g, S, trials, seed, fix=(), free=None, K_held=30):
    """Per trial: calibrate on the grid, validate on fresh random poses (seeded)."""
    cover, chi2, dof, rmse, nominal = [], [], [], [], []
    rng = np.random.default_rng(seed)
    cal_a = grid(model, model.scenario["grid"])
    for _ in range(trials):
        s1, s2, s3 = rng.integers(0, 2**31, 3)
        res = _fit(model, simulate(model, cal_a, g, S, seed=int(s1)), fix, free, S)
        held = simulate(model, random_settings(model, K_held, seed=int(s2)), g, S, seed=int(s3))
        v = V.validate(res, held)
        cover.append(v.coverage_95)
        chi2.append(v.chi2)
        dof.append(v.dof)
        rmse.append(v.rmse)
        nominal.append(v.nominal_rmse)
    return (np.array(x) for x in (cover, chi2, dof, rmse, nominal))


def test_monte_carlo_coverage_and_chi2_when_the_model_is_right(model):
    """Seeded: 40 trials of 30 held-out poses. Each trial's joint chi-square is chi2(30 n_s)
    in the linear model and the trials are independent, so their sum is chi2(sum of dof):
    it must lie in that distribution's 99.9% band; the mean coverage within 0.02 of 0.95
    (1200 pose indicators, binomial std 0.006)."""
    g, S, _, _ = scenario(model)
    cover, chi2, dof, rmse, nominal = _campaign(model, g, S, 40, 2026, FIX[model.name])
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], dof.sum())
    assert lo < chi2.sum() < hi, (chi2.sum() / dof.sum(), lo / dof.sum(), hi / dof.sum())
    assert abs(cover.mean() - 0.95) < 0.02, cover.mean()
    assert np.all(rmse < nominal / 5)  # tetra2dof: 1000x; planar2r: about 10x


def test_wrong_models_are_detected(tetra):
    """Probe zero offsets of 2 um (100 sigma_s) that the candidate set leaves out, and a
    pusher height held at its nominal value while it is 0.2 mm off: the held-out chi-square
    is far outside its band and the coverage collapses."""
    g, S, _, _ = scenario(tetra)
    g_off = g.copy()
    g_off[tetra.index(["off_sx", "off_sy", "off_sz"])] = [0.002, -0.002, 0.002]
    for truth, fix in ((g_off, ["l_post"]), (g, ["l_post", "z_push_x"])):
        cover, chi2, dof, _, _ = _campaign(tetra, truth, S, 3, 5, fix)
        assert np.all(chi2 / dof > 5) and np.all(cover < 0.5), (chi2 / dof, cover)
    # the right set for the offset data passes
    free = [*tetra.parameter_sets["base+sensor_offsets"]]
    cover, chi2, dof, _, _ = _campaign(tetra, g_off, S, 3, 5, free=free)
    assert np.all(chi2 / dof < 2) and np.all(cover > 0.8)


def test_bad_held_out_input_is_named(tetra, monkeypatch):
    g, S, _, q = scenario(tetra)
    res = _fit(tetra, q, ["l_post"], S=S)
    with pytest.raises(InputError, match=r"shape \(K, 5\).*qx, qy, sx, sy, sz"):
        V.validate(res, q[:, :4])
    bad = q[:4].copy()
    bad[2, 1] = 25.0
    with pytest.raises(InputError, match=r"row 3, column 'qy': 25 is outside"):
        V.validate(res, bad)
    real = P.kinematics  # predict moved to estimation/prediction.py

    def failing(model, q_a, g, **kw):  # the solver gives up at the second and fourth poses
        fk = real(model, q_a, g, **kw)
        fk.converged[[1, 3]] = False
        return fk

    monkeypatch.setattr(P, "kinematics", failing)
    with pytest.raises(InputError, match=r"2 held-out pose\(s\): 'b' \(row 2\), 'd' \(row 4\)"):
        V.validate(res, q[:4], ["a", "b", "c", "d"])


def test_pose_weights_scale_the_reading_terms(tetra):
    """A pose of weight w has reading covariance Sigma_as / w: its C_k loses exactly the
    reading part's factor (the parameter part stays)."""
    g, S, _, q = scenario(tetra)
    res = _fit(tetra, q, ["l_post"], S=S)
    held = true_readings(tetra, random_settings(tetra, 4, seed=2), g)
    a = V.validate(res, held)
    b = V.validate(res, held, weights=np.array([1.0, 4.0, 1.0, 0.25]))
    pr = V.predict(tetra, held[:, :2], res.g)
    B = V.reading_terms(pr.S, S)
    assert np.allclose(b.C[1], a.C[1] - B[1] + B[1] / 4, rtol=1e-10)
    assert np.allclose(b.C[3], a.C[3] - B[3] + 4 * B[3], rtol=1e-10)
    with pytest.raises(InputError, match="pose weights must be 4 positive"):
        V.validate(res, held, weights=np.array([1.0, 0.0, 1.0, 1.0]))


@pytest.mark.slow
def test_monte_carlo_coverage_and_chi2_long(model):
    """200 trials of 30 held-out poses (6000 indicators, binomial std 0.003): coverage
    within 0.01 of 0.95; pooled chi-square inside the 99.9% band of chi2(sum of dof)."""
    g, S, _, _ = scenario(model)
    cover, chi2, dof, _, _ = _campaign(model, g, S, 200, 77, FIX[model.name])
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], dof.sum())
    assert lo < chi2.sum() < hi, chi2.sum() / dof.sum()
    assert abs(cover.mean() - 0.95) < 0.01, cover.mean()


def test_hexapod_derivatives_match_finite_differences():
    """The prediction and its derivatives on a mechanism of another kind (six legs, the
    platform pose from six actuators, a tracked platform point)."""
    from redcal.estimation.mechanisms import get

    hexa = get("hexapod")
    g = hexa.true_geometry()
    q_a = random_settings(hexa, 4, seed=1)
    pr = V.predict(hexa, q_a, g)
    S, D = _fd(hexa, q_a, g)
    assert pr.converged.all()
    assert np.abs(pr.S - S).max() < 1e-6 * max(1.0, np.abs(pr.S).max())
    assert np.abs(pr.D - D).max() < 1e-6 * max(1.0, np.abs(pr.D).max())
