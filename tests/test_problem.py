"""The calibration Problem: validated once, passed whole, round-tripped through JSON; and
result files and online states written before it existed still load."""

import json
from pathlib import Path

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import RankDeficientError
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.problem import Prior, Problem
from redcal.estimation.redundancy import redundancy
from redcal.estimation.results import CalibrationResult
from redcal.estimation.simulate import grid, simulate

from .conftest import FIX, FREE_TETRA, scenario

OLD = Path(__file__).parent / "data_bf47649"


def _data(tetra, seed=3):
    g, S, q_a, _ = scenario(tetra)
    return S, simulate(tetra, grid(tetra, 5), g, S, seed=seed)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(fix=["l_pots"]), "l_pots"),
        (dict(free=[]), "no free parameters"),
        (dict(Sigma_as=np.eye(3)), "Sigma_as must be"),
        (dict(Sigma_as=-np.eye(5)), "not positive definite"),
        (dict(form="exact"), "unknown form"),
        (dict(prior="flat"), "unknown prior"),
        (dict(g0=np.zeros(2)), "g0 must be"),
        (dict(prior=Prior(["l_post"], np.array([1.0]), np.array([[-1.0]]))), "prior covariance"),
        (dict(prior=Prior(["l_post"], np.zeros(2), np.eye(2))), "prior of the wrong size"),
    ],
)
def test_bad_problems_are_refused_when_built(tetra, kw, match):
    with pytest.raises((ValueError, KeyError), match=match):  # KeyError: an unknown name
        Problem.build(tetra, **kw)


def test_keyword_form_is_a_problem(tetra):
    S, q = _data(tetra)
    p = Problem.build(tetra, fix=FIX["tetra2dof"], Sigma_as=S, prior="tolerances")
    assert list(p.names) == FREE_TETRA and p.prior.label == "tolerances" and not p.auto
    a = Calibrator(p).fit(q)
    b = Calibrator(tetra, fix=FIX["tetra2dof"], Sigma_as=S, prior="tolerances").fit(q)
    assert np.allclose(a.g, b.g, rtol=0, atol=1e-9) and a.names == b.names
    with pytest.raises(TypeError, match="fix"):
        Calibrator(p, fix=["l_post"])
    # the prior's information on the free parameters: the tolerances' inverse variances
    tol = tetra.tolerances[p.free]
    assert np.allclose(p.prior_information(), np.diag(tol**-2.0))
    pos, mean, cov = p.prior_parts()
    assert np.array_equal(pos, np.arange(len(p.names))) and np.allclose(mean, tetra.nominal[p.free])


def test_with_free_and_json_round_trip(tetra):
    S, _ = _data(tetra)
    p = Problem.build(tetra, fix=["auto"], Sigma_as=S, prior="tolerances", g0=tetra.nominal + 1e-3)
    q = p.with_free(["a_base", "h_apex"])
    assert q.names == ("a_base", "h_apex") and not q.auto and p.auto
    assert q.prior_information().shape == (2, 2)
    back = Problem.from_dict(tetra, json.loads(json.dumps(p.to_dict())))
    assert back.names == p.names and back.auto and back.form == p.form
    assert np.allclose(back.Sigma_as, p.Sigma_as, rtol=1e-12, atol=0)
    assert np.allclose(back.g0, p.g0)
    assert np.allclose(back.prior.cov, p.prior.cov, rtol=1e-12, atol=0)
    assert back.prior.label == "tolerances"


def test_check_identifiable_speaks_python_and_names_dependent(tetra):
    S, q = _data(tetra)
    p = Problem.build(tetra, Sigma_as=S)
    H = redundancy(tetra, q, tetra.nominal, S).H
    with pytest.raises(RankDeficientError) as err:
        p.check_identifiable(H)
    assert err.value.dependent == ["l_post"] and 'fix=["l_post"]' in str(err.value)
    assert "--" not in str(err.value)
    p.replace(prior=Prior.tolerances(tetra)).check_identifiable(H)  # the prior covers it
    p.with_free(FREE_TETRA).check_identifiable(H)


def test_fit_leaves_the_calibrator_as_it_was_and_auto_is_on_the_result(tetra):
    S, q = _data(tetra)
    cal = Calibrator(tetra, fix=["auto"], Sigma_as=S)
    before = list(cal.names)
    res = cal.fit(q)
    assert cal.names == before and "l_post" in before
    assert res.auto_fixed == ["l_post"] and "l_post" not in res.names
    assert res.problem.names == tuple(n for n in before if n != "l_post")
    assert not res.problem.auto and res.options["auto_fixed"] == ["l_post"]
    again = cal.fit(q[:20])  # a second fit chooses afresh, from the same candidates
    assert again.auto_fixed == ["l_post"]


def test_result_json_keeps_the_problem(tetra):
    S, q = _data(tetra)
    p = Problem.build(tetra, fix=FIX["tetra2dof"], Sigma_as=S, prior="tolerances")
    res = Calibrator(p, estimate_noise=True).fit(q)
    back = CalibrationResult.from_dict(json.loads(json.dumps(res.to_dict())))
    assert back.problem.names == p.names and back.prior == "tolerances"
    assert np.allclose(back.problem.Sigma_as, S, rtol=1e-12, atol=0)  # configured
    assert np.allclose(back.Sigma_as, res.Sigma_as, rtol=1e-12, atol=0)  # estimated
    assert not np.allclose(res.Sigma_as, S, rtol=0.01, atol=0)
    assert np.allclose(back.problem.prior.cov, p.prior.cov, rtol=1e-12, atol=0)


@pytest.mark.parametrize(
    "name", ["result_auto_prior_robust.json", "result_noise.json", "result_online.json"]
)
def test_result_files_of_bf47649_still_load(name):
    data = json.loads((OLD / name).read_text())
    assert "problem" not in data  # written before results had one
    res = CalibrationResult.from_dict(data, source=name)
    assert res.names == data["free"] and res.form == data["form"] and res.prior == data["prior"]
    assert np.allclose(res.Sigma_as, data["options"]["Sigma_as"], rtol=1e-12, atol=0)
    assert np.allclose(
        res.problem.Sigma_as,
        data["options"].get("configured_Sigma_as", data["options"]["Sigma_as"]),
        rtol=1e-12,
        atol=0,
    )
    assert res.auto_fixed == data["options"].get("auto_fixed", [])
    assert res.chi2 == pytest.approx(data["chi2"], rel=1e-9)
    again = res.to_dict()
    assert all(again[key] == data[key] for key in ("free", "form", "prior", "dof"))
    assert {k: v for k, v in again["options"].items() if k in data["options"]} == data["options"]


def test_online_state_of_bf47649_resumes(tetra, tmp_path):
    S, q = _data(tetra)
    expect = OnlineCalibrator(tetra, fix=FIX["tetra2dof"], Sigma_as=S)
    oc = OnlineCalibrator.load(OLD / "online_state.npz", tetra, expect=expect)
    assert len(oc.q) == 15 and oc.names == FREE_TETRA
    oc.replay(q[15:], [str(i) for i in range(15, len(q))])
    fin = oc.finalize()
    batch = Calibrator(tetra, fix=FIX["tetra2dof"], Sigma_as=S).fit(q)
    assert np.abs((fin.g - batch.g)[batch.free] / batch.bse.to_numpy()).max() < 1e-4
    # a state of other options is still refused, by name
    with pytest.raises(ValueError, match="form"):
        OnlineCalibrator.load(
            OLD / "online_state.npz",
            tetra,
            expect=OnlineCalibrator(tetra, fix=FIX["tetra2dof"], Sigma_as=S, form="paper"),
        )
    # a state written now holds the problem (and resumes as one)
    oc.save(tmp_path / "s.npz")
    header = OnlineCalibrator.read_header(tmp_path / "s.npz")
    assert Problem.from_dict(tetra, header["options"]).names == tuple(FREE_TETRA)
