"""Is the linear covariance of a hexapod calibration right, and is the bootstrap's?

The built-in hexapod (45 parameters; the platform frame's 6 gauge directions fixed by
``GAUGE_FIX`` at their true values, so that the estimate and the truth are in one frame),
``--poses`` random workspace poses (one pose set), ``--sigma`` mm on every leg and tracker
reading. ``--trials`` noisy datasets are fitted from the nominal geometry; their NEES
``(ĝ - g)^T C^-1 (ĝ - g)`` is taken with

  * the linear covariance of each fit (the information matrix's inverse), and
  * the parametric-bootstrap covariance (redcal.estimation.uncertainty.bootstrap, ``--boot``
    replicates) of the first dataset's fit: one bootstrap at one estimate stands for all,
    which is sound when the covariance changes little over the spread of the estimates
    (checked: a second dataset's bootstrap is compared with the first's).

A covariance estimated from B replicates is itself noisy: with n parameters the NEES of an
independent draw against it has mean n (B - 1) / (B - n - 2) (Hotelling), which the study
states beside the chi-square band of the mean over T trials, n +- 1.96 sqrt(2 n / T).

    python -m redcal.studies.uncertainty [--out DIR] [--seed N] [--trials N] [--boot N]
        [--poses N] [--sigma MM] [--workers N] [--quiet]
"""

from __future__ import annotations

import time
import warnings

import numpy as np
from redcal.estimation import records
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.models import load_model
from redcal.estimation.parallel import Runner, trial_seeds
from redcal.estimation.transforms import reading_covariance
from redcal.studies.runner import study_parser

MODEL = "hexapod"
TRIALS, BOOT, POSES, SIGMA = 100, 400, 60, 1e-3


def setup(seed: int, poses: int, sigma: float):
    from redcal.estimation.hexapod import GAUGE_FIX, workspace_settings

    model = load_model(MODEL)
    g = model.true_geometry()
    q_a = workspace_settings(model, poses, seed=seed)
    g0 = model.nominal.copy()
    fix = model.index(list(GAUGE_FIX))
    g0[fix] = g[fix]
    return model, g, q_a, g0, list(GAUGE_FIX), reading_covariance(model, sigma, sigma)


def fit_one(task: dict) -> dict:
    """One dataset: its estimate, its linear NEES and information (module level: pickled)."""
    from redcal.estimation.simulate import simulate

    model, g, q_a, g0, fix, S = setup(task["pose_seed"], task["poses"], task["sigma"])
    q = simulate(model, q_a, g, S, seed=task["seed"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = Calibrator(model, fix=fix, Sigma_as=S, g0=g0).fit(q)
    e = r.g[r.free] - g[r.free]
    return dict(
        error=e,
        nees=float(e @ r.information @ e),
        converged=bool(r.converged),
        chi2=r.chi2,
        dof=r.dof,
    )


def run(
    seed: int = 0,
    trials: int = TRIALS,
    boot: int = BOOT,
    poses: int = POSES,
    sigma: float = SIGMA,
    runner: Runner | None = None,
) -> dict:
    from redcal.estimation.simulate import simulate
    from redcal.estimation.uncertainty import bootstrap

    runner = Runner(workers=1) if runner is None else runner
    model, g, q_a, g0, fix, S = setup(seed, poses, sigma)
    t0 = time.perf_counter()
    seeds = trial_seeds(seed, trials + 1)
    fits = runner.map(
        fit_one,
        [dict(pose_seed=seed, poses=poses, sigma=sigma, seed=s) for s in seeds[:trials]],
        "fits",
    )
    t_fits = time.perf_counter() - t0
    ok = [f for f in fits if f["converged"]]
    E = np.array([f["error"] for f in ok])
    n = E.shape[1]
    boots = []
    t0 = time.perf_counter()
    for s in (seeds[0], seeds[trials]):  # the first dataset's fit, and a second, unused one
        cal = Calibrator(model, fix=fix, Sigma_as=S, g0=g0)
        r = cal.fit(simulate(model, q_a, g, S, seed=s))
        boots.append((r, bootstrap(cal, r, boot, seed=s % 2**31, runner=runner)))
    t_boot = time.perf_counter() - t0
    C_b = boots[0][1].cov
    nees_boot = np.einsum("ti,ij,tj->t", E, np.linalg.inv(C_b), E)
    nees_lin = np.array([f["nees"] for f in ok])
    T = len(ok)
    band = (n - 1.96 * np.sqrt(2 * n / T), n + 1.96 * np.sqrt(2 * n / T))
    hotelling = n * (boot - 1) / (boot - n - 2)
    C_b2 = boots[1][1].cov
    lin = boots[0][0].covariance
    emp = np.cov(E, rowvar=False)
    return dict(
        model=MODEL,
        poses=poses,
        sigma=sigma,
        n_free=n,
        trials=trials,
        converged=T,
        boot=boot,
        boot_failed=[int(b.failed) for _, b in boots],
        nees_linear_mean=float(nees_lin.mean()),
        nees_bootstrap_mean=float(nees_boot.mean()),
        band_95=list(band),
        hotelling_mean=hotelling,
        chi2_per_dof_mean=float(np.mean([f["chi2"] / f["dof"] for f in ok])),
        # how alike the covariances are: tr(A^-1 B) / n is 1 for equal ones
        trace_ratio_boot2_vs_boot1=float(np.trace(np.linalg.solve(C_b, C_b2)) / n),
        trace_ratio_boot_vs_linear=float(np.trace(np.linalg.solve(lin, C_b)) / n),
        trace_ratio_empirical_vs_linear=float(np.trace(np.linalg.solve(lin, emp)) / n),
        std_ratio_boot_vs_linear=dict(
            min=float(np.min(boots[0][1].ratio)), max=float(np.max(boots[0][1].ratio))
        ),
        std_ratio_empirical_vs_linear=dict(
            min=float(np.min(np.sqrt(np.diag(emp) / np.diag(lin)))),
            max=float(np.max(np.sqrt(np.diag(emp) / np.diag(lin)))),
        ),
        seconds=dict(fits=t_fits, bootstraps=t_boot),
        seed=seed,
    )


def text(s: dict) -> str:
    lo, hi = s["band_95"]
    return "\n".join(
        [
            f"hexapod, {s['poses']} random poses, sigma {s['sigma'] * 1e3:g} um, "
            f"{s['n_free']} free parameters, {s['converged']}/{s['trials']} fits converged",
            f"mean NEES, linear covariance     {s['nees_linear_mean']:.2f}"
            f"   (95% band of the mean {lo:.1f}-{hi:.1f})",
            f"mean NEES, bootstrap covariance  {s['nees_bootstrap_mean']:.2f}"
            f"   (expected {s['hotelling_mean']:.1f} with {s['boot']} replicates)",
            f"mean chi2/dof {s['chi2_per_dof_mean']:.3f}; tr(C_lin^-1 C) / n: bootstrap "
            f"{s['trace_ratio_boot_vs_linear']:.3f}, empirical "
            f"{s['trace_ratio_empirical_vs_linear']:.3f}; second bootstrap vs first "
            f"{s['trace_ratio_boot2_vs_boot1']:.3f}",
            f"std ratio bootstrap/linear {s['std_ratio_boot_vs_linear']['min']:.3f}-"
            f"{s['std_ratio_boot_vs_linear']['max']:.3f}, empirical/linear "
            f"{s['std_ratio_empirical_vs_linear']['min']:.3f}-"
            f"{s['std_ratio_empirical_vs_linear']['max']:.3f}",
            f"time: fits {s['seconds']['fits']:.0f} s, bootstraps "
            f"{s['seconds']['bootstraps']:.0f} s",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("python -m redcal.studies.uncertainty", __doc__, trials=TRIALS)
    ap.add_argument("--boot", type=int, default=BOOT, help="bootstrap replicates")
    ap.add_argument("--poses", type=int, default=POSES, help="random workspace poses")
    ap.add_argument("--sigma", type=float, default=SIGMA, help="reading std [mm]")
    args = ap.parse_args(argv)
    if args.trials < 2 or args.boot < 2 or args.poses < 10 or not args.sigma > 0:
        ap.error("need --trials >= 2, --boot >= 2, --poses >= 10 and --sigma > 0")
    s = run(
        args.seed,
        args.trials,
        args.boot,
        args.poses,
        args.sigma,
        Runner.from_args(args, warm=(MODEL,)),
    )
    if not args.quiet:
        print(text(s))
    if args.out is not None:
        records.write(args.out / "summary.json", "summary", s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
