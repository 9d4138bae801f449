"""Online calibration (iSAM2): equal to batch after the final re-linearisation, honest
about warm-up, constant-size state, and tracking a drifting geometry within its std."""

import numpy as np
import pytest
from redcal.estimation.calibrate import CalibrationError, Calibrator
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.simulate import random_settings, simulate, true_readings

from .conftest import scenario


def test_online_equals_batch_after_finalize(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 120, seed=1), g, S, seed=21)
    batch = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S).replay(q)
    # before the final re-linearisation: already within a small fraction of a std
    z = np.abs((oc.estimate - batch.g)[batch.free]) / batch.bse.to_numpy()
    assert z.max() < 0.05
    fin = oc.finalize()
    assert np.max(np.abs(fin.g - batch.g) / np.maximum(np.abs(batch.g), 1.0)) < 1e-6
    assert np.abs((fin.g - batch.g)[batch.free] / batch.bse.to_numpy()).max() < 1e-4
    assert np.allclose(fin.bse, batch.bse, rtol=1e-6)
    assert abs(fin.chi2 - batch.chi2) < 1e-6 * batch.chi2 and fin.dof == batch.dof


def test_warm_up_reports_no_std_until_identified(tetra):
    g, S, q_a, _ = scenario(tetra)
    q = simulate(tetra, q_a, g, S, seed=22)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S)
    first = oc.update(q[0])
    assert first["std"] is None and np.allclose(first["estimate"], tetra.nominal[oc.free])
    with pytest.raises(CalibrationError, match="do not identify"):
        oc.finalize()
    oc.replay(q[1:])
    stds = [h["std"] for h in oc.history]
    k = next(i for i, s in enumerate(stds) if s is not None)
    assert all(s is not None for s in stds[k:]) and 5 <= k < 25
    # with a prior, the first pose already gives an estimate and a std
    oc = OnlineCalibrator(tetra, Sigma_as=S, prior="tolerances")
    assert oc.update(q[0])["std"] is not None


def test_state_does_not_grow_with_poses(tetra):
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 400, seed=2), g, S, seed=23)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S).replay(q[:100])
    n_factors = oc.isam.getFactorsUnsafe().nrFactors()
    relins = oc.relinearizations
    oc.replay(q[100:])
    assert oc.isam.getFactorsUnsafe().nrFactors() == n_factors  # one summary, swapped
    # in a reused slot (findUnusedFactorSlots; the new factor goes in before the old one
    # leaves, so two slots alternate): GTSAM's default appends the new factor and leaves the
    # old one's slot empty, a graph (and an update cost) growing by one slot per pose
    assert oc.isam.getFactorsUnsafe().size() <= n_factors + 1
    assert oc.relinearizations - relins <= 4  # about once each time K doubles: O(1) per pose


def test_drift_is_tracked_within_the_predicted_std(tetra):
    g0, S, _, _ = scenario(tetra)
    rng = np.random.default_rng(7)
    seg, n_seg, step = 40, 10, 2e-3
    drifting = tetra.index(["z_push_x", "z_push_y", "off_qx", "off_qy"])  # thermal expansion
    truths, blocks = [], []
    g = g0.copy()
    for j in range(n_seg):
        if j:
            g = g.copy()
            g[drifting] += step * rng.standard_normal(len(drifting))
        truths.append(g)
        q0 = true_readings(tetra, random_settings(tetra, seg, seed=100 + j), g)
        blocks.append(q0 + rng.standard_normal(q0.shape) @ np.linalg.cholesky(S).T)
    q = np.vstack(blocks)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S, drift=step, segment_poses=seg)
    oc.replay(q)
    free = oc.free
    z = []
    for j in range(1, n_seg):  # the filtered estimate at the end of each segment
        h = oc.history[(j + 1) * seg - 1]
        assert h["segment"] == j
        z.append((np.array(h["estimate"]) - truths[j][free]) / np.array(h["std"]))
    z = np.array(z)
    assert np.mean(np.abs(z) < 3) >= 0.95 and np.mean(z**2) < 2.0, z
    fin = oc.finalize()  # smoothed: every segment re-linearised, every pose's residual kept
    assert len(fin.residuals) == len(q) and fin.dof == len(q) * 3 - len(free)
    assert 0.001 < fin.pvalue < 0.999
    # a model without drift cannot follow: its final errors are many std
    still = Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    z_still = (still.g - truths[-1])[free] / still.bse.to_numpy()
    assert np.abs(z_still).max() > 5


def test_bad_online_options(tetra):
    with pytest.raises(ValueError, match="segment"):
        OnlineCalibrator(tetra, fix=["l_post"], drift=1e-3)
    with pytest.raises(ValueError, match="drift std must be positive"):
        OnlineCalibrator(tetra, fix=["l_post"], drift=-1.0, segment_poses=5)


def test_online_study_end_to_end(tmp_path):
    import json

    from redcal.studies import online

    assert online.main(["--poses", "60", "--segment", "20", "--out", str(tmp_path), "--quiet"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["constant"]["final_vs_batch_max_std"] < 1e-3
    assert summary["constant"]["resumed_vs_uninterrupted_rel"] < 1e-9
    # both covariances are iSAM2's marginal, in coordinates chosen at different K: they
    # agree to its rounding (measured 1.4e-10 to 1.1e-9 over seeds 0-3 at 60 poses), where
    # a summary restored wrongly moves them by 1e-3 and more
    assert summary["constant"]["resumed_cov_vs_uninterrupted_rel"] < 1e-8
    assert (tmp_path / "drift_tracking.png").stat().st_size > 10_000
    assert (tmp_path / "report" / "report.html").exists()


def test_robust_loss_is_refused_not_ignored(tetra):
    with pytest.raises(ValueError, match="batch calibration only"):
        OnlineCalibrator(tetra, fix=["l_post"], robust="huber")


def _raster(tetra, n: int = 80, K: int = 400):
    """The first K poses of an n x n grid in file order: a machine's raster scan, one
    actuator held while the other steps (here 5 of qx's 80 steps)."""
    from redcal.estimation.simulate import grid
    from redcal.estimation.transforms import reading_covariance

    S = reading_covariance(tetra, 5e-5, 2e-5)
    return simulate(tetra, grid(tetra, n)[:K], tetra.true_geometry(), S, seed=1)


def test_a_raster_scan_starts_and_ends_at_the_batch_estimate(tetra, tmp_path):
    """A raster scan identifies g with strongly correlated parameters (GTSAM's equilibrated
    reciprocal condition ~1e-10, under its sqrt(eps) limit: it raised
    IndeterminateSystemException at the start). Online starts, a state written on the way
    resumes, and finalize() equals batch calibration on the same rows."""
    q = _raster(tetra)
    oc = OnlineCalibrator(tetra, fix=["l_post"])
    for k in range(300):
        oc.update(q[k], [str(k)])
    assert oc.isam is not None
    oc.save(tmp_path / "s.npz")
    resumed = OnlineCalibrator.load(tmp_path / "s.npz", tetra, expect=oc)
    for c in (oc, resumed):
        c.replay(q[300:], [str(k) for k in range(300, len(q))])
    batch = Calibrator(tetra, fix=["l_post"]).fit(q)
    for c in (oc, resumed):
        res = c.finalize()
        std = batch.bse.to_numpy()
        assert np.max(np.abs(res.g - batch.g)[batch.free] / std) < 1e-6
        assert np.allclose(res.bse.to_numpy(), std, rtol=1e-6)
        assert res.chi2 == pytest.approx(batch.chi2, rel=1e-9)


def test_pose_weights_online_as_in_batch(tetra):
    """The w column online: pose k's covariance Sigma_as / w_k, as batch takes it; bad
    weights are refused, not ignored."""
    from redcal.estimation.transforms import reading_covariance

    S = reading_covariance(tetra, 5e-5, 2e-5)
    q = simulate(tetra, random_settings(tetra, 60, seed=4), tetra.true_geometry(), S, seed=5)
    w = np.random.default_rng(6).uniform(0.2, 5.0, len(q))
    oc = OnlineCalibrator(tetra, fix=["l_post"]).replay(q, weights=w)
    res = oc.finalize()
    batch = Calibrator(tetra, fix=["l_post"]).fit(q, weights=w)
    unweighted = Calibrator(tetra, fix=["l_post"]).fit(q)
    assert res.chi2 == pytest.approx(batch.chi2, rel=1e-9)
    assert abs(res.chi2 - unweighted.chi2) > 1e-3 * unweighted.chi2
    assert np.allclose(res.bse.to_numpy(), batch.bse.to_numpy(), rtol=1e-6)
    for bad in (0.0, -1.0, np.nan, np.inf, 1e308):
        with pytest.raises(ValueError, match="pose weight"):
            OnlineCalibrator(tetra, fix=["l_post"]).update(q[0], weights=[bad])


def test_poses_one_at_a_time_end_where_one_batch_of_them_ends(tetra):
    """300 one-pose updates (the readings' buffer grown by doubling, the summary swapped
    in iSAM2 each time) hold every reading in order and finalize to the estimate of the
    same poses folded in as one batch."""
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 300, seed=21), g, S, seed=22)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S)
    for row in q:
        oc.update(row)
    assert len(oc._q) >= 300 and len(oc._q) < 2 * 300 + 64
    np.testing.assert_array_equal(oc.q, q)
    batch = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S)
    batch.update(q)
    a, b = oc.finalize(), batch.finalize()
    assert np.abs((a.g - b.g)[b.free] / b.bse.to_numpy()).max() < 1e-6


@pytest.mark.parametrize("options", [dict(fix=["l_post"]), dict(prior="tolerances")])
def test_the_dense_update_is_what_isam2_gives_from_the_same_summary(tetra, options):
    """Without drift an update solves the estimate and covariance densely, leaving iSAM2's
    summary factor as it was; swapping the summary into iSAM2 then gives the same estimate
    and covariance (the prior included), and the reported std is the covariance's."""
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 150, seed=8), g, S, seed=9)
    oc = OnlineCalibrator(tetra, Sigma_as=S, **options).replay(q)
    assert oc._F is not None  # the last update was solved densely
    x, C = oc.estimate_free.copy(), oc.covariance()
    std = np.sqrt(np.diag(C))
    np.testing.assert_allclose(oc.history[-1]["std"], std, rtol=1e-12)
    np.testing.assert_allclose(oc.history[-1]["estimate"], x, rtol=1e-14)
    oc._swap(oc.segments[0])  # iSAM2 brought up to date: its estimate and marginal
    assert oc._F is None
    # to the rounding of T'Lambda T, which both solve: Lambda reaches 4e11 (cond 6e11) with
    # the l_post direction free, and T'Lambda T is then 2e-8 from symmetric (measured: 5e-9
    # std apart; leaving the prior term out moves the estimate by 2 std). The compiled
    # kernel's dense solve forms T'Lambda T in another order than the summary factor's numpy
    # product: the covariances then differ by up to 3.7e-8 of sqrt(C_ii C_jj) (measured;
    # 4e-16 on the numpy kernel, the same product on both sides)
    assert np.abs((oc.estimate_free - x) / std).max() < 1e-7
    assert (np.abs(oc.covariance() - C) / np.outer(std, std)).max() < 1e-6
    # and the next pose is solved densely again, from the swapped-in summary
    oc.update(simulate(tetra, random_settings(tetra, 1, seed=10), g, S, seed=11)[0])
    assert oc._F is not None


def test_weights_of_one_are_no_weights(tetra):
    """Poses given weight 1 end exactly where unweighted poses do (the weighting is skipped
    only while every weight is 1); one weight of 2 moves the estimate."""
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 40, seed=12), g, S, seed=13)
    plain = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S).replay(q)
    ones = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S).replay(q, weights=np.ones(40))
    np.testing.assert_allclose(ones.estimate, plain.estimate, rtol=1e-14, atol=0)
    w = np.ones(40)
    w[30] = 2.0
    two = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S).replay(q, weights=w)
    assert np.abs(two.estimate - plain.estimate).max() > 1e-9
    np.testing.assert_array_equal(two.weights, w)


@pytest.mark.parametrize("kernel", ["numpy", "compiled"])
def test_a_pose_the_transforms_do_not_fit_is_named_and_not_kept(tetra, kernel):
    """A reading whose transforms do not converge (ten times a real one) in a batch of
    three, before and after the estimate starts: the error names the batch and the pose,
    and the calibrator goes on as if the batch had never come (the compiled kernel's normal
    equations report the failure, numpy's rows say which pose)."""
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 60, seed=5), g, S, seed=25)
    bad = np.vstack((q[40], 10 * q[41], q[42]))
    ref = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S, kernel=kernel).replay(q[:40])
    want = ref.update(q[40], pose_ids=["a"])
    for n in (2, 40):  # in warm-up (no estimate yet) and once the estimate runs
        oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S, kernel=kernel).replay(q[:n])
        with pytest.raises(CalibrationError, match=r"pose\(s\) a, b, c not added: .* at poses b$"):
            oc.update(bad, pose_ids=["a", "b", "c"])
        assert len(oc.ids) == n and not oc.has("a")
        rec = oc.replay(q[n:40]).update(q[40], pose_ids=["a"])
        np.testing.assert_allclose(rec["estimate"], want["estimate"], rtol=1e-12)
        np.testing.assert_allclose(rec["std"], want["std"], rtol=1e-12)


def test_a_drifting_stream_resumes_and_reads_every_segment_as_a_loop_would(tetra, tmp_path):
    """With drift (14 segments of 20 poses): a state saved mid-segment resumes to the
    uninterrupted stream's updates and final result; and what is read of all segments at
    once (their distances from the linearisation points, the chi-square, the estimates
    from iSAM2) is what a loop over the segments and GTSAM's own values give."""
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 280, seed=8), g, S, seed=28)
    opts = dict(fix=["l_post"], Sigma_as=S, drift=2e-3, segment_poses=20)
    a = OnlineCalibrator(tetra, **opts).replay(q[:150])
    a.save(tmp_path / "s.npz")
    b = OnlineCalibrator.load(tmp_path / "s.npz", tetra, expect=OnlineCalibrator(tetra, **opts))
    for c in (a, b):
        c.replay(q[150:])
    assert len(a.segments) == len(b.segments) == 14
    n = len(a.free)
    for c in (a, b):  # the stacked reads against a loop over the segments
        est = c.isam.calculateEstimate()
        X = np.array([c._c + c._T @ est.atVector(seg.key) for seg in c.segments])
        np.testing.assert_allclose(c._estimates(), X, rtol=1e-12, atol=1e-12)
        s, dist, chi2 = c._sum, [], 0.0
        for j in range(len(c.segments)):
            u = X[j] - s.g_lin[j]
            dist.append(np.sqrt(max(u @ s.Lam[j] @ u, 0.0) / n))
            chi2 += s.f[j] + u @ s.Lam[j] @ u - 2 * u @ s.eta[j]
        j, d, worst, total = c._terms()
        np.testing.assert_array_equal(j, np.arange(14))
        np.testing.assert_allclose(d, dist, rtol=1e-9, atol=1e-12)
        assert worst == pytest.approx(max(dist), rel=1e-9)
        assert total == pytest.approx(chi2, rel=1e-12) and c.chi2() == total
    std = np.array(a.history[-1]["std"])
    for ha, hb in zip(a.history[150:], b.history, strict=True):  # b records from its resume
        assert np.abs((np.array(ha["estimate"]) - hb["estimate"]) / std).max() < 1e-6
        np.testing.assert_allclose(ha["std"], hb["std"], rtol=1e-6)
        # the summaries' quadratic model: a summary re-linearised on one path a pose before
        # the other moves it at second order (measured 1.3e-6 relative, 3e-9 std apart)
        assert ha["chi2"] == pytest.approx(hb["chi2"], rel=1e-5)
    ra, rb = a.finalize(), b.finalize()
    assert np.abs((ra.g - rb.g)[ra.free] / ra.bse.to_numpy()).max() < 1e-6
    np.testing.assert_allclose(rb.bse.to_numpy(), ra.bse.to_numpy(), rtol=1e-6)
    assert rb.chi2 == pytest.approx(ra.chi2, rel=1e-9)


def test_a_pose_refused_as_it_opens_a_drift_segment_leaves_a_stream_that_finalizes(tetra):
    """With drift, a refused pose that was to open a new segment leaves that segment empty
    (its variable is in iSAM2, linked by the random walk): finalize() still gives the
    result of the poses kept, the latest segment's estimate that of the one before, widened
    by the walk's step."""
    g, S, _, _ = scenario(tetra)
    q = simulate(tetra, random_settings(tetra, 40, seed=9), g, S, seed=29)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S, drift=2e-3, segment_poses=20)
    oc.replay(q)
    with pytest.raises(CalibrationError, match="not added"):
        oc.update(10 * q[0])
    assert [len(s.rows) for s in oc.segments] == [20, 20, 0]
    res = oc.finalize()
    assert len(res.residuals) == 40 and res.dof == 40 * tetra.redundancy - len(oc.free)
    np.testing.assert_allclose(res.g, oc._g(oc._estimate(1)), rtol=1e-12)
    before = np.sqrt(np.diag(oc.covariance(1)))
    np.testing.assert_allclose(res.bse.to_numpy() ** 2, before**2 + 2e-3**2, rtol=1e-6)
