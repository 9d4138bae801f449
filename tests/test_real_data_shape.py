"""Real-data shape: per-pose weights, files in another length unit, robust losses with noise
estimation."""

import numpy as np
import pytest
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.errors import InputError
from redcal.estimation.io import measurement_frame, read_measurements
from redcal.estimation.results import CalibrationResult
from redcal.estimation.simulate import grid, simulate

from .conftest import scenario


def test_pose_weight_equals_repeating_the_pose(tetra):
    """Independent formulation: weight 2 on a pose is the pose measured twice (same readings)
    for the estimate and the information; block and per-pose factors agree."""
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=1)
    w = np.ones(len(q))
    w[[3, 7]] = [2.0, 3.0]
    r = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q, weights=w)
    rd = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(np.vstack([q, q[[3, 7, 7]]]))
    assert np.max(np.abs(r.g - rd.g)) < 1e-9
    assert np.allclose(r.information, rd.information, rtol=1e-9)
    assert r.chi2 == pytest.approx(rd.chi2, rel=1e-8)
    rp = Calibrator(tetra, fix=["l_post"], Sigma_as=S, factors="pose").fit(q, weights=w)
    assert np.max(np.abs(r.g - rp.g)) < 1e-9
    back = CalibrationResult.from_dict(r.to_dict())
    assert np.allclose(back.pose_weights, w)
    with pytest.raises(ValueError, match="pose weights"):
        Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q, weights=-w)


def _write(tmp_path, model, q, **cols):
    frame = measurement_frame(model, q)
    for k, v in cols.items():
        frame[k] = v
    path = tmp_path / "m.csv"
    frame.to_csv(path, index=False)
    return path


@pytest.mark.parametrize(
    "value, message",
    [("0", "weight 0 is not positive"), ("-1", "weight -1 is not positive"), ("", "is empty")],
)
def test_bad_weight_column_named(tetra, tmp_path, value, message):
    g, S, q_a, q0 = scenario(tetra)
    w = np.ones(len(q0)).astype(str).astype(object)
    w[5] = value
    path = _write(tmp_path, tetra, q0, w=w)
    with pytest.raises(InputError, match=rf"row 6 \(line 7\), column 'w': .*{message}"):
        read_measurements(path, tetra)


def test_file_in_another_length_unit_is_converted_when_told(tetra, planar, tmp_path):
    g, S, q_a, q0 = scenario(planar)
    q_m = q0.copy()
    q_m[:, 2:] /= 1000.0  # u, v in m; q1, q2 stay rad
    path = _write(tmp_path, planar, q_m)
    got = read_measurements(path, planar, length_unit="m").q
    assert np.allclose(got, q0, rtol=1e-15, atol=0)
    assert np.allclose(read_measurements(path, planar).q, q_m)  # never guessed
    _, _, _, t0 = scenario(tetra)
    path = _write(tmp_path, tetra, t0 * 1000.0)
    assert np.allclose(read_measurements(path, tetra, length_unit="um").q, t0)
    with pytest.raises(InputError, match="unknown length unit"):
        read_measurements(path, tetra, length_unit="inch")


def test_robust_then_noise_from_the_inliers(tetra):
    """Gross errors on 3 of 49 poses; the noise is 2x / 0.5x the configured: the robust fit
    down-weights the bad poses and the noise estimated from the inliers covers the truth."""
    sc = tetra.scenario
    g = tetra.true_geometry()
    true = np.array([2 * sc["sigma_a"], 0.5 * sc["sigma_s"]])
    from redcal.estimation.transforms import reading_covariance

    q = simulate(tetra, grid(tetra, 7), g, reading_covariance(tetra, *true), seed=1)
    bad = [4, 17, 30]
    q[bad, 3] += 0.01
    r = Calibrator(
        tetra,
        fix=["l_post"],
        sigma_a=sc["sigma_a"],
        sigma_s=sc["sigma_s"],
        estimate_noise=True,
        robust="huber",
    ).fit(q)
    assert set(r.downweighted) == {str(i) for i in bad}
    assert all(w < 0.1 for w in r.downweighted.values())
    assert r.noise.inliers_only and r.noise.n_poses == 46
    ci = r.noise.ci
    assert np.all((ci[:, 0] <= true) & (true <= ci[:, 1])), (ci, true)
    d = r.to_dict()
    assert d["downweighted"] == {str(i): pytest.approx(r.weights[i]) for i in bad}
    assert d["noise"]["inliers_only"]
