"""Study infrastructure and the consistency study: seeded trials give the same results
serially, on local processes and on a Dask cluster; the consistency metrics are right on
synthetic Gaussian estimates; the Cramer-Rao bound matches the Fisher information of the
readings built independently by finite differences; the study runs end to end."""

from __future__ import annotations

import json
import sys

import numpy as np
import pandas as pd
import pytest
from redcal.estimation.io import InputError
from redcal.estimation.simulate import grid, true_readings
from redcal.studies import consistency
from redcal.studies.runner import Runner, TrialError, study_parser, trial_seeds
from scipy import stats


def _tasks(n=3, levels=(1.0, 100.0)):
    return [
        dict(model="tetra2dof", level=lv, seed=s, grid=5, fix=["l_post"])
        for lv in levels
        for s in trial_seeds(11, n)
    ]


def _fails_on_second(task):
    if task == 1:
        raise ValueError("boom")
    return task


def _same(a, b) -> None:
    """Equal results, numbers to 1e-9 relative: each trial draws from its own seed, so the
    worker count does not matter, but a worker's BLAS may run other kernels or threads than
    the main process and round the last bits differently, and an iterative fit that stops on
    a tolerance amplifies that (3.6e-11 measured once under load). Another seed moves the
    results by the noise, about 1e-2 relative."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, float | np.floating | np.ndarray):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-300, equal_nan=True)
    else:
        assert a == b


@pytest.fixture(scope="module")
def serial():
    return Runner(workers=1, quiet=True).map(consistency.trial, _tasks())


# runner ------------------------------------------------------------------------------
def test_trial_seeds_are_reproducible_and_distinct():
    a, b = trial_seeds(3, 50), trial_seeds(3, 50)
    assert a == b and len(set(a)) == 50
    assert trial_seeds(3, 10) == a[:10]  # more trials extend, never reshuffle, the sequence
    assert trial_seeds(4, 10) != a[:10]


def test_processes_give_the_serial_results(serial):
    parallel = Runner(workers=2, quiet=True, warm=("tetra2dof",)).map(consistency.trial, _tasks())
    _same(parallel, serial)


def test_dask_local_cluster_gives_the_serial_results(serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None
    ) as cluster:
        got = Runner(scheduler=cluster.scheduler_address, quiet=True).map(
            consistency.trial, _tasks()
        )
    _same(got, serial)


def test_missing_dask_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails as if not installed
    with pytest.raises(InputError, match=r"pip install 'redcal\[dask\]'"):
        Runner(scheduler="tcp://127.0.0.1:1").map(_fails_on_second, [0])


def test_failing_trial_is_named():
    with pytest.raises(TrialError, match=r"trial 1 \(1\) failed: ValueError: boom"):
        Runner(workers=1).map(_fails_on_second, [0, 1, 2])


def test_bad_worker_count():
    with pytest.raises(ValueError, match="workers must be at least 1"):
        Runner(workers=0).map(_fails_on_second, [0])


def test_study_parser_common_flags(tmp_path):
    args = study_parser("x", "d", trials=7).parse_args(["--out", str(tmp_path), "--quiet"])
    assert (args.out, args.seed, args.workers, args.scheduler, args.quiet, args.trials) == (
        tmp_path,
        0,
        None,
        None,
        True,
        7,
    )
    assert not hasattr(study_parser("x", "d").parse_args([]), "trials")


# consistency metrics -----------------------------------------------------------------
def _records(rng, truth, Sigma, N, dof, bias=None):
    L = np.linalg.cholesky(Sigma)
    z = rng.standard_normal((N, len(truth)))
    e = z @ L.T + (0 if bias is None else bias)
    recs = [
        dict(
            ok=True,
            estimate=(truth + e[k]).tolist(),
            cov=Sigma.tolist(),
            chi2=float(rng.chisquare(dof)),
            dof=dof,
        )
        for k in range(N)
    ]
    return recs, z, e


def test_summarise_on_synthetic_gaussian_estimates():
    rng = np.random.default_rng(1)
    n, N, dof = 4, 300, 20
    A = rng.standard_normal((n, n))
    Sigma = A @ A.T + n * np.eye(n)
    truth = rng.standard_normal(n)
    recs, z, e = _records(rng, truth, Sigma, N, dof)
    recs.append(dict(ok=False, error="did not converge"))
    m = consistency.summarise(recs, truth, Sigma)
    assert m["trials"] == N + 1 and m["failed"] == 1 and m["n"] == N
    np.testing.assert_allclose(m["nees"], np.sum(z**2, axis=1), rtol=1e-9)  # e^T S^-1 e = |z|^2
    np.testing.assert_allclose(m["std_ratio"], e.std(axis=0, ddof=1) / np.sqrt(np.diag(Sigma)))
    np.testing.assert_allclose(m["bias_std"], e.mean(axis=0) / np.sqrt(np.diag(Sigma)))
    assert m["nees_band"] == pytest.approx(tuple(stats.chi2.ppf([0.025, 0.975], N * n) / N))
    assert m["chi2_band"] == pytest.approx(tuple(stats.chi2.ppf([0.025, 0.975], N * dof) / N))
    np.testing.assert_allclose(m["predicted_vs_crb"], 1.0)
    # a known bias of 5 std in the first parameter shows as ~5 (spread 1/sqrt(N))
    bias = np.zeros(n)
    bias[0] = 5 * np.sqrt(Sigma[0, 0])
    mb = consistency.summarise(_records(rng, truth, Sigma, N, dof, bias)[0], truth, Sigma)
    assert abs(mb["bias_std"][0] - 5) < 4 / np.sqrt(N) and not mb["nees_ok"]


def test_efficiency_of_an_efficient_estimator_averages_one():
    """The Wishart correction: with N = 15 trials of 5 parameters the raw determinant ratio
    averages ~1.2; corrected, log efficiency averages 0 within its sampling error."""
    rng = np.random.default_rng(2)
    n, N, reps = 5, 15, 400
    Sigma = np.diag(np.arange(1.0, n + 1))
    logs = [
        np.log(
            consistency.summarise(_records(rng, np.zeros(n), Sigma, N, 3)[0], np.zeros(n), Sigma)[
                "efficiency_det"
            ]
        )
        for _ in range(reps)
    ]
    assert abs(np.mean(logs)) < 3 * np.std(logs) / np.sqrt(reps), np.mean(logs)


def test_cramer_rao_is_the_fisher_information_of_the_readings(tetra):
    """Independent CRB: readings q_k = (q_a*_k, s(q_a*_k, g)) + noise with unknowns all poses'
    true actuator values and the free g; J by central differences of the noise-free
    readings; the bound is the inverse of the Schur complement on g."""
    fix = ["l_post"]
    g = tetra.true_geometry()
    free = consistency._free(tetra, fix)
    S = consistency.noise("tetra2dof", 1.0)
    q_a = grid(tetra, 5)
    K, na, nq = len(q_a), tetra.n_a, tetra.n_q
    h = 1e-4
    dq_da = np.empty((K, nq, na))  # each pose's readings depend on its own q_a* only
    for j in range(na):
        up, dn = q_a.copy(), q_a.copy()
        up[:, j] += h
        dn[:, j] -= h
        dq_da[:, :, j] = (true_readings(tetra, up, g) - true_readings(tetra, dn, g)) / (2 * h)
    dq_dg = np.empty((K, nq, len(free)))
    for j, i in enumerate(free):
        up, dn = g.copy(), g.copy()
        up[i] += h
        dn[i] -= h
        dq_dg[:, :, j] = (true_readings(tetra, q_a, up) - true_readings(tetra, q_a, dn)) / (2 * h)
    M = np.linalg.inv(S)
    info = np.zeros((len(free), len(free)))
    for k in range(K):  # eliminate pose k's nuisance q_a*_k: Schur complement, pose by pose
        A, B = dq_da[k], dq_dg[k]
        Iaa, Iag, Igg = A.T @ M @ A, A.T @ M @ B, B.T @ M @ B
        info += Igg - Iag.T @ np.linalg.solve(Iaa, Iag)
    crb = np.linalg.inv(info)
    got = consistency.cramer_rao("tetra2dof", q_a, S, fix)
    np.testing.assert_allclose(np.sqrt(np.diag(got)), np.sqrt(np.diag(crb)), rtol=1e-4)
    np.testing.assert_allclose(
        got, crb, rtol=1e-3, atol=1e-4 * np.sqrt(np.outer(np.diag(crb), np.diag(crb))).max()
    )


# the study end to end ------------------------------------------------------------------
def test_consistency_study_end_to_end(tmp_path, capsys):
    out = tmp_path / "c"
    code = consistency.main(
        [
            "--trials",
            "3",
            "--levels",
            "1",
            "1000",
            "--workers",
            "1",
            "--seed",
            "5",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "ml    level      1: NEES" in printed and "paper level   1000" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["levels"] == [1.0, 1000.0] and summary["trials"] == 3
    assert set(summary["forms"]) == {"ml", "paper"} and summary["free"][0] == "a_base"
    m = summary["forms"]["ml"]["1.0"]
    assert m["trials"] == 3 and m["dof"] == 25 * 3 - 10 and len(m["std_ratio"]) == 10
    rows = pd.read_csv(out / "summary.csv")
    assert len(rows) == 4 and set(rows["form"]) == {"ml", "paper"}
    assert len(pd.read_csv(out / "parameters.csv")) == 2 * 2 * 10 - 10 * int(rows["n"].isna().sum())
    trials = pd.read_csv(out / "trials.csv")
    assert len(trials) == int(rows["n"].sum())
    page = (out / "report.html").read_text()
    assert "Verdicts" in page and page.count("data:image/png;base64,") == len(
        list(out.glob("*.png"))
    )
    assert (out / "consistency_vs_level.png").stat().st_size > 10000


def test_same_seed_same_study():
    a = consistency.run(2, [1.0], seed=9)
    b = consistency.run(2, [1.0], seed=9)
    c = consistency.run(2, [1.0], seed=10)
    assert a == b and a["forms"]["ml"]["1.0"]["nees"] != c["forms"]["ml"]["1.0"]["nees"]


def test_study_command(tmp_path):
    from redcal.cli import main

    assert (
        main(
            [
                "study",
                "consistency",
                "--trials",
                "2",
                "--levels",
                "1",
                "--workers",
                "1",
                "--quiet",
                "--out",
                str(tmp_path / "s"),
            ]
        )
        == 0
    )
    assert (tmp_path / "s" / "report.html").exists()
    assert main(["study", "consistency", "--trials", "1", "--quiet"]) == 2  # the study's own check


def test_study_command_bad_name_and_help(capsys):
    from redcal.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["study", "nosuch"])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err
    assert main(["study", "consistency", "--help"]) == 0
    assert "--trials" in capsys.readouterr().out


@pytest.mark.slow
def test_consistency_at_reference_noise_200_trials():
    """The study's headline at the reference noise: ml is consistent and efficient, the
    paper form's covariance is not to be trusted."""
    s = consistency.run(200, [1.0], seed=0, runner=Runner(quiet=True, warm=("tetra2dof",)))
    ml, paper = s["forms"]["ml"]["1.0"], s["forms"]["paper"]["1.0"]
    assert ml["failed"] == 0 and ml["nees_ok"] and ml["chi2_ok"]
    assert np.all(np.abs(np.array(ml["std_ratio"]) - 1) < 4 * ml["std_ratio_spread"])
    assert np.all(np.abs(ml["bias_std"]) < 4 * ml["bias_spread"])
    assert abs(ml["efficiency_det"] - 1) < 0.15
    assert not paper["nees_ok"] and not paper["chi2_ok"]


def test_scaling_hexapod_case_runs():
    from redcal.studies.scaling import run_hexapod

    out = run_hexapod(sizes=dict(H=[40], H_warm=[40], batch=[80]), repeats=1, log=lambda *a: None)
    assert [r["method"] for r in out["rows"]] == ["H", "H_warm", "batch"]
    assert out["rows"][-1]["converged"] and all(r["us_per_pose"] > 0 for r in out["rows"])
    for r in out["rows"][:2]:  # Delta_q + H on both kernels, side by side
        assert r["kernel"] == "compiled" and r["numpy_us_per_pose"] > 0
        assert r["kernel_speedup"] == pytest.approx(r["numpy_us_per_pose"] / r["us_per_pose"])


def test_scaling_layouts_row_compares_block_and_hessian():
    from redcal.studies.scaling import run_hexapod, table

    out = run_hexapod(sizes=dict(batch_block=[60]), repeats=1, log=lambda *a: None)
    (row,) = out["rows"]
    assert row["method"] == "batch_block" and row["converged"]
    assert row["speedup"] == pytest.approx(row["median_s"] / row["hessian_s"])
    assert row["vs_batch_std"] < 1e-3 and row["hessian_iterations"] <= row["iterations"]
    assert row["linearise_block_us"] > 0 and row["linearise_hessian_us"] > 0
    summary = dict(model="tetra2dof", total_s=1.0, rows=[], headline={}, hexapod=out)
    assert "hessian" in table(summary)
