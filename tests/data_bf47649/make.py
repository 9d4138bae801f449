# ruff: noqa: E402
"""How these fixtures were written: by redcal at bf47649 (before the Problem), with
``git archive bf47649 redcal estimation`` laid out as the installed package in /tmp/oldpkg
and this file run with that first on sys.path. The tests read them to check that result
files and online states of that version still load and resume."""

import redcal.estimation.calibrate as C

assert "/tmp/oldpkg" in C.__file__, C.__file__
from redcal.estimation.io import write_json
from redcal.estimation.mechanisms import get
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.simulate import grid, simulate
from redcal.estimation.transforms import reading_covariance

m = get("tetra2dof")
sc = m.scenario
S = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
q = simulate(m, grid(m, 5), m.true_geometry(), S, seed=3)
r = C.Calibrator(m, fix=["auto"], Sigma_as=S, prior="tolerances", robust="huber").fit(q)
write_json(r.to_dict(), "/tmp/oldfix/result_auto_prior_robust.json")
r = C.Calibrator(m, fix=["l_post"], Sigma_as=S, estimate_noise=True).fit(q)
write_json(r.to_dict(), "/tmp/oldfix/result_noise.json")
oc = OnlineCalibrator(m, fix=["l_post"], Sigma_as=S)
oc.replay(q[:15])
oc.save("/tmp/oldfix/online_state.npz")
write_json(oc.finalize().to_dict(), "/tmp/oldfix/result_online.json")
