"""Model selection: AIC/BIC against a hand computation from the Gaussian log-likelihood,
the selection of the true set on simulated data (the smaller set when the extras are zero,
the richer one when they are not), rank-deficient candidates reported, seeded and
reproducible folds by pose, and the candidate-set syntax."""

import warnings

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import InputError
from redcal.estimation.redundancy import redundancy
from redcal.estimation.selection import (
    candidate_sets,
    compare,
    cross_validate,
    folds,
    information_criteria,
    parse_set,
)
from redcal.estimation.simulate import random_settings, simulate
from redcal.estimation.transforms import reading_covariance
from redcal.estimation.validate import predict
from scipy import stats

OFFSETS = ["off_sx", "off_sy", "off_sz"]


@pytest.fixture(scope="module")
def S(tetra):
    return reading_covariance(tetra, 5e-5, 2e-5)


def _data(tetra, S, offsets=0.0, seed=0, K=30):
    g = tetra.true_geometry()
    g[tetra.index(OFFSETS)] = [offsets, -offsets, 0.5 * offsets]
    return simulate(tetra, random_settings(tetra, K, seed=seed), g, S, seed=seed + 1)


def test_criteria_are_the_gaussian_log_likelihood_by_hand(tetra, S):
    """-2 log L of the readings at the fitted poses, from scipy's multivariate normal, less
    its constant, is the fit's chi2; AIC and BIC add 2k and k ln K."""
    q = _data(tetra, S, seed=3)
    cands = candidate_sets(tetra, ["base", "base+sensor_offsets"])
    cmp = compare(tetra, q, cands, cv=None, Sigma_as=S)
    t = cmp.table()
    for c, (_, row) in zip(cmp.candidates, t.iterrows(), strict=True):
        res = c.result
        dq = redundancy(tetra, q, res.g, S, jacobians=False).delta_q
        logL = stats.multivariate_normal(np.zeros(tetra.n_q), S).logpdf(dq).sum()
        const = len(q) * (tetra.n_q * np.log(2 * np.pi) + np.linalg.slogdet(S)[1])
        m2logL = -2 * logL - const
        assert m2logL == pytest.approx(res.chi2, rel=1e-8)
        k = len(c.free)
        assert row["aic"] == pytest.approx(m2logL + 2 * k, rel=1e-8)
        assert row["bic"] == pytest.approx(m2logL + k * np.log(len(q)), rel=1e-8)
    assert information_criteria(10.0, 3, 20) == (16.0, pytest.approx(10 + 3 * np.log(20)))


def test_compare_picks_the_true_set(tetra, S):
    cands = candidate_sets(tetra, ["default", "base", "base+sensor_offsets"])
    zero = compare(tetra, _data(tetra, S, 0.0, seed=11), cands, cv=3, seed=1, Sigma_as=S)
    assert zero.choice.name == "base"
    rich = compare(tetra, _data(tetra, S, 0.002, seed=11), cands, cv=3, seed=1, Sigma_as=S)
    assert rich.choice.name == "base+sensor_offsets"
    t = rich.table().set_index("candidate")
    assert (
        t.loc["base", "d_bic"] > 100
        and t.loc["base", "cv_rmse"] > t.loc["base+sensor_offsets", "cv_rmse"]
    )
    # the rank-deficient default set is reported, not fitted, and not chosen
    bad = zero.candidates[0]
    assert bad.status == "rank deficient" and bad.rank == 10 and bad.result is None
    assert "l_post" in bad.message and "h_apex" in bad.message
    d = rich.to_dict()
    assert d["choice"] == "base+sensor_offsets" and d["candidates"][0]["aic"] is None
    assert "rank deficient" in rich.summary() and "very strong evidence" in rich.verdict()


def test_false_selection_rate_of_bic(tetra, S):
    """With zero extras, BIC keeps the 3 spurious offsets only when chi2(3) > 3 ln K
    (K = 30: p = 0.013); over 12 seeded datasets it may do so at most twice."""
    cands = candidate_sets(tetra, ["base", "base+sensor_offsets"])
    picks = [
        compare(tetra, _data(tetra, S, 0.0, seed=100 + i), cands, cv=None, Sigma_as=S).choice.name
        for i in range(12)
    ]
    assert picks.count("base") >= 10, picks


def test_folds_by_pose_are_seeded_and_balanced():
    a = folds(23, 5, seed=4)
    assert np.array_equal(a, folds(23, 5, seed=4))
    assert not np.array_equal(a, folds(23, 5, seed=5))
    assert sorted(np.bincount(a)) == [4, 4, 5, 5, 5]
    assert len(a) == 23 and set(a) == set(range(5))
    with pytest.raises(ValueError, match="at least 2 folds"):
        folds(10, 1)
    with pytest.raises(ValueError, match="3 folds for 2 poses"):
        folds(2, 3)


def test_cross_validation_predicts_each_fold_from_the_others(tetra, S):
    q = _data(tetra, S, seed=21, K=20)
    cal = Calibrator(tetra, fix=["l_post"], Sigma_as=S)
    cv = cross_validate(cal, q, 4, seed=7)
    again = cross_validate(cal, q, 4, seed=7)
    assert cv.rmse == again.rmse and np.array_equal(cv.fold, again.fold)
    # an independent recomputation of fold 2: fit without its poses, predict them
    test = cv.fold == 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = cal.fit(q[~test]).g
    want = q[test, tetra.n_a :] - predict(tetra, q[test, : tetra.n_a], g, jacobians=False).s
    assert np.allclose(cv.errors[test], want, rtol=0, atol=1e-12)
    # out-of-sample errors exceed the in-sample residual scale but stay at the noise level
    assert 1e-5 < cv.rmse < 2e-4
    assert cross_validate(cal, q, 4, seed=8).rmse != cv.rmse


def test_set_syntax(tetra):
    name, free = parse_set(tetra, "offs: default -l_post +off_sx off_sy")
    assert name == "offs" and free == [*tetra.parameter_sets["base"], "off_sx", "off_sy"]
    assert parse_set(tetra, "base") == ("base", list(tetra.parameter_sets["base"]))
    sets = candidate_sets(tetra, ["base", "more: base +off_sz"], fix=["off_qy"])
    assert "off_qy" not in sets["base"] and sets["more"][-1] == "off_sz"
    for spec, msg in (
        ("x: default +l_pots", "unknown parameter or set 'l_pots'"),
        ("empty: default -default", "leaves no free parameter"),
        (": a_base", "expected 'NAME: TERM"),
    ):
        with pytest.raises(InputError, match=msg):
            parse_set(tetra, spec)
    with pytest.raises(InputError, match="given twice"):
        candidate_sets(tetra, ["base", "base"])


def test_compare_at_the_estimated_noise(tetra, S):
    """True noise 2x (actuators) and 0.5x (probes) the configured one: compared at the
    configured noise the right set's chi2/dof is far from 1; with estimate_noise the noise
    comes out near the truth and the right set's chi2/dof near 1."""
    g = tetra.true_geometry()
    g[tetra.index(OFFSETS)] = [0.002, -0.002, 0.001]
    true = reading_covariance(tetra, 1e-4, 1e-5)
    q = simulate(tetra, random_settings(tetra, 60, seed=31), g, true, seed=32)
    cands = candidate_sets(tetra, ["base", "base+sensor_offsets"])
    plain = compare(tetra, q, cands, cv=None, Sigma_as=S)
    est = compare(tetra, q, cands, cv=None, Sigma_as=S, estimate_noise=True)
    assert est.choice.name == plain.choice.name == "base+sensor_offsets"
    rich = [c for c in est.candidates if c.name == "base+sensor_offsets"][0].result
    assert abs(rich.chi2 / rich.dof - 1) < 0.1
    rich0 = [c for c in plain.candidates if c.name == "base+sensor_offsets"][0].result
    assert rich0.chi2 / rich0.dof > 1.5
    groups = est.noise["groups"]
    assert est.noise["candidate"] == "base+sensor_offsets"
    assert groups["actuators"]["sigma"] == pytest.approx(1e-4, rel=0.25)
    assert groups["probes"]["sigma"] == pytest.approx(1e-5, rel=0.25)
    assert "compared at the noise estimated with" in est.summary()
