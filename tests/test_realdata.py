"""The realdata study end to end at small size: a campaign with misconfigured noise and a
gross outlier is calibrated robustly with noise estimation, the right parameter set is
chosen, and the chosen fit is validated on held-out poses; its outputs are written."""

import json
import math

from redcal.studies import realdata


def test_realdata_study_smoke(tmp_path):
    out = tmp_path / "rd"
    args = ["--trials", "1", "--workers", "1", "--poses", "24", "--held-out", "8", "--cv", "2"]
    args += ["--coverage", "2"]
    assert realdata.main([*args, "--quiet", "--out", str(out)]) == 0
    for name in ("result.json", "compare.json", "validation.json", "summary.json"):
        assert (out / name).exists(), name
    assert "Held-out validation" in (out / "report" / "report.html").read_text()
    s = json.loads((out / "summary.json").read_text())
    first = s["campaign"]
    assert first["outliers"]["found"] == len(first["outliers"]["injected"]) == 1
    assert first["outliers"]["false_alarms"] == 0
    assert first["comparison"]["correct"] and first["comparison"]["d_bic_small"] > 10
    for group, d in first["noise"].items():  # true noise 2x / 0.5x the configured one
        assert 0.6 < d["ratio"] < 1.6, (group, d)
        assert abs(math.log2(d["configured"] / d["true"])) > 0.9  # configured 2x off
    assert first["naive"]["chi2_per_dof"] > 10
    v = first["validation"]
    assert v["rmse"] < v["nominal_rmse"] / 100 and v["coverage_95"] > 0.5
    assert s["campaigns"]["trials"] == 1
    assert s["noise_coverage"]["trials"] == 2
    real = s["real_sessions"]
    assert len(real) == 2
    for session in real.values():
        assert set(session) == {"least squares", "huber"}
        for fit in session.values():
            assert fit["converged"] and fit["iterations"] < 100
            for group, d in fit["noise"].items():
                assert math.isfinite(d["estimate"]) and d["estimate"] > 0, (group, d)
                if d["held"]:
                    assert d["ci"] is None and d["held_reason"], (group, d)
                else:
                    assert d["ci"][0] < d["estimate"] < d["ci"][1] < math.inf, (group, d)
            assert not fit["noise"]["tool"]["held"]  # the marker noise is determined
