"""The families study (redcal.studies.families): a short run per family is consistent, its
figures are the hand computation's from the trials' errors, it writes its summary, and its
flags are checked. The long runs are the slow family tests (they call the same code)."""

import json

import numpy as np
import pytest
from redcal.estimation.errors import InputError
from redcal.estimation.models import load_model
from redcal.studies import families
from scipy import stats


@pytest.mark.parametrize("name", ["fivebar", "tetra2dof"])
def test_short_run_is_consistent(name):
    s = families.run_family(name, trials=60, seed=3)
    assert s["failed"] == 0 and s["n"] == 60 and s["nees_ok"] and s["chi2_ok"], s
    assert s["nees_band"][0] < s["n_params"] < s["nees_band"][1]
    assert 0.7 < min(s["std_ratio"]) and max(s["std_ratio"]) < 1.3


def test_figures_are_the_hand_computation():
    """NEES, band and std ratios from one chunk's errors, against the linear information
    computed here from H at the truth."""
    model = load_model("fivebar")
    q_a = families.settings(model, 40, 0)
    names = families.free_names(model, q_a)
    assert names == list(model.parameter_sets["gauge fixed"])
    c = families.chunk(model, names, q_a, 30, 5, False)
    s = families.summarise(model, names, q_a, [c], False)
    E = np.asarray(c["errors"])
    info = families.information(model, q_a, names, False)
    nees = np.einsum("ti,ij,tj->t", E, info, E)
    assert s["nees_mean"] == pytest.approx(nees.mean(), rel=1e-12)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 30 * len(names)) / 30
    assert s["nees_band"] == pytest.approx((lo, hi), rel=1e-12)
    pred = np.sqrt(np.diag(np.linalg.inv(info)))
    np.testing.assert_allclose(s["std_ratio"], E.std(axis=0, ddof=1) / pred, rtol=1e-12)
    assert s["dof"] == 40 * model.redundancy - len(names)


def test_chunks_and_seeds():
    """Two chunks come from two seeds (figures independent of the workers); a rerun repeats."""
    a = families.run_family("fivebar", trials=2 * families.CHUNK, seed=1)
    b = families.run_family("fivebar", trials=2 * families.CHUNK, seed=1)
    assert a["nees_mean"] == pytest.approx(b["nees_mean"], rel=1e-12)
    assert a["n"] == 2 * families.CHUNK
    assert families.run_family("fivebar", trials=10, seed=2)["nees_mean"] != a["nees_mean"]


def test_main_writes_and_checks_its_flags(tmp_path, capsys):
    assert (
        families.main(["--model", "fivebar", "--trials", "4", "--params", "--out", str(tmp_path)])
        == 0
    )
    out = capsys.readouterr().out
    assert out.startswith("fivebar   10 free, 40 poses, 4 trials: NEES ") and "l_d2" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [f["model"] for f in summary["families"]] == ["fivebar"]
    assert (tmp_path / "parameters.csv").read_text().count("fivebar,") == 10
    with pytest.raises(InputError, match="4 poses give 8 redundant readings for 10 parameters"):
        families.run_family("fivebar", trials=2, poses=4)
    for bad in (["--trials", "1"], ["--poses", "0"], ["--model", "nosuch"]):
        with pytest.raises(SystemExit) as exc:
            families.main(bad)
        assert exc.value.code == 2
