"""A simulated measurement campaign, calibrated the way real measurements have to be.

tetra2dof with the spec's true geometry plus probe zero offsets (so that of the two
candidate parameter sets, ``base`` and ``base+sensor_offsets``, the richer one is right).
The readings' true noise is not what the user configures: the actuators are 2x noisier
than the spec's 50 nm, the probes 2x quieter than its 20 nm. A calibration run of
``--poses`` random settings carries 5% gross outliers (one reading of a pose off by 50-200
of its std); a held-out run of ``--held-out`` other random settings is kept apart.

The workflow, on every campaign:
  1. naive: least squares, configured noise, the smaller set (what one would do first);
  2. robust fit (Huber) of the richer set with noise estimation (variance components from
     the inliers: poses whose whitened residual at the current noise passes a chi-square
     cut, redcal.estimation.noise): the outliers and the true noise are found;
  3. ``compare`` of the two candidate sets on the inliers, at the estimated noise;
  4. the chosen set, fitted robustly with noise estimation on all calibration poses;
  5. ``validate`` of that fit on the held-out run (and, for contrast, of the naive fit and of
     the chosen set at the configured noise).
The inlier rule does not depend on the loss (it used to be a robust weight >= 0.5, which
with Tukey's loss dropped good poses beyond 2.2 std and shrank the noise every pass);
``--tukey`` reruns step 2 with Tukey's loss to show that it now finds the same noise.

The real sessions. The study also runs the noise estimation on the two real TIAGo sessions
shipped in ``data/tiago/`` (model file ``tiago.toml``, marker 1, ``--fix auto``), least
squares and Huber, and reports per reading group the sigma, its interval and whether it was
held (the joint readings' noise is not determined by these sessions: held at the configured
value).

The first campaign (seed ``--seed``) writes its result, comparison, validation and report;
``--trials`` campaigns with derived seeds give the rates (correct choice, outliers found,
noise intervals covering the truth, held-out coverage and chi2/dof).

    python -m redcal.studies.realdata [--out DIR] [--seed N] [--trials N] [--poses N]
        [--held-out N] [--workers N] [--coverage N] [--no-real] [--quiet]
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation import records
from redcal.estimation.calibrate import Calibrator
from redcal.estimation.io import measurement_frame, write_table
from redcal.estimation.mechanisms import get
from redcal.estimation.results import CalibrationResult
from redcal.estimation.selection import Comparison, compare
from redcal.estimation.simulate import random_settings, true_readings
from redcal.estimation.transforms import reading_covariance
from redcal.estimation.validate import Validation, validate
from redcal.studies.runner import Runner, study_parser, trial_seeds

MODEL = "tetra2dof"
OFFSETS = {"off_sx": 0.002, "off_sy": -0.0015, "off_sz": 0.001}  # probe zeros [mm]
NOISE_FACTOR = {"actuators": 2.0, "probes": 0.5}  # true sigma / configured sigma
OUTLIER_FRACTION = 0.05
OUTLIER_RANGE = (50.0, 200.0)  # gross errors in multiples of the reading's true std
LOSS = "huber"
SMALL, RICH = "base", "base+sensor_offsets"
TRIALS = 20
TIAGO = Path(__file__).resolve().parents[1] / "data" / "tiago"
SESSIONS = {  # name -> measurement file of the real TIAGo sessions (NOTICE.md)
    "2021-11-30 (37 postures)": "qualisys_2021-11-30_static_postures.csv",
    "2021-11-26 (62 postures)": "qualisys_2021-11-26_static_postures.csv",
}
# the sessions' columns tiago.toml does not read: the other markers and the bookkeeping
IGNORED_COLUMNS = (
    *(f"{a}{i}" for i in (2, 3, 4) for a in "xyz"),
    "shipped_row",
    "t_start_robot",
    "t_end_robot",
    "marker_std_mm",
)


@dataclass
class Campaign:
    """One simulated campaign: readings, the truth behind them, the injected outliers."""

    q: np.ndarray  # calibration run (K, n_q)
    held: np.ndarray  # held-out run
    g_true: np.ndarray
    Sigma_true: np.ndarray
    Sigma_configured: np.ndarray
    outliers: np.ndarray  # calibration pose indices with a gross error
    pose_ids: np.ndarray


def campaign(seed: int, poses: int = 60, held_out: int = 40) -> Campaign:
    """Draw a campaign (seeded): calibration and held-out settings from separate streams."""
    m = get(MODEL)
    sc = m.scenario
    configured = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
    true = reading_covariance(
        m, sc["sigma_a"] * NOISE_FACTOR["actuators"], sc["sigma_s"] * NOISE_FACTOR["probes"]
    )
    g = m.true_geometry()
    g[m.index(list(OFFSETS))] = list(OFFSETS.values())
    s_cal, s_held, s_noise, s_out = np.random.SeedSequence(seed).spawn(4)
    rng = np.random.default_rng(s_noise)
    L = np.linalg.cholesky(true)
    q = true_readings(m, random_settings(m, poses, np.random.default_rng(s_cal)), g)
    held = true_readings(m, random_settings(m, held_out, np.random.default_rng(s_held)), g)
    q = q + rng.standard_normal(q.shape) @ L.T
    held = held + rng.standard_normal(held.shape) @ L.T
    ro = np.random.default_rng(s_out)
    n_out = max(1, round(OUTLIER_FRACTION * poses))
    rows = np.sort(ro.choice(poses, n_out, replace=False))
    cols = ro.integers(0, m.n_q, n_out)
    size = ro.uniform(*OUTLIER_RANGE, n_out) * ro.choice([-1.0, 1.0], n_out)
    q[rows, cols] += size * np.sqrt(np.diag(true))[cols]
    ids = np.array([f"c{i:03d}" for i in range(poses)])
    return Campaign(q, held, g, true, configured, rows, ids)


@dataclass
class Workflow:
    naive: CalibrationResult
    robust: CalibrationResult
    comparison: Comparison
    final: CalibrationResult
    validation: Validation
    naive_validation: Validation
    configured_validation: Validation  # the chosen set, robust, at the configured noise
    inliers: np.ndarray
    seconds: dict
    tukey: CalibrationResult | None = None  # step 2 with Tukey's loss (--tukey)


def _fit(**kw) -> CalibrationResult:
    q, ids = kw.pop("q"), kw.pop("ids")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return Calibrator(get(MODEL), **kw).fit(q, ids)


def workflow(c: Campaign, cv: int = 5, cv_seed: int = 0, tukey: bool = False) -> Workflow:
    m = get(MODEL)
    sets = m.parameter_sets
    t = {}
    t0 = time.perf_counter()
    naive = _fit(q=c.q, ids=c.pose_ids, free=list(sets[SMALL]), Sigma_as=c.Sigma_configured)
    t["naive"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    robust = _fit(
        q=c.q,
        ids=c.pose_ids,
        free=list(sets[RICH]),
        Sigma_as=c.Sigma_configured,
        robust=LOSS,
        estimate_noise=True,
    )
    t["robust_noise"] = time.perf_counter() - t0
    inliers = np.flatnonzero(~np.isin(c.pose_ids, robust.noise.outliers))
    Sigma_hat = robust.Sigma_as
    t0 = time.perf_counter()
    cmp = compare(
        m,
        c.q[inliers],
        {SMALL: list(sets[SMALL]), RICH: list(sets[RICH])},
        cv=cv,
        seed=cv_seed,
        pose_ids=c.pose_ids[inliers],
        Sigma_as=Sigma_hat,
    )
    t["compare"] = time.perf_counter() - t0
    chosen = cmp.choice.free if cmp.choice is not None else list(sets[RICH])
    t0 = time.perf_counter()
    final = _fit(
        q=c.q,
        ids=c.pose_ids,
        free=chosen,
        Sigma_as=c.Sigma_configured,
        robust=LOSS,
        estimate_noise=True,
    )
    t["final"] = time.perf_counter() - t0
    configured = _fit(q=c.q, ids=c.pose_ids, free=chosen, Sigma_as=c.Sigma_configured, robust=LOSS)
    t0 = time.perf_counter()
    held_ids = [f"h{i:03d}" for i in range(len(c.held))]
    val = validate(final, c.held, held_ids)  # at the noise the final fit estimated
    t["validate"] = time.perf_counter() - t0
    naive_val = validate(naive, c.held, held_ids)
    conf_val = validate(configured, c.held, held_ids)
    tk = None
    if tukey:
        tk = _fit(
            q=c.q,
            ids=c.pose_ids,
            free=list(sets[RICH]),
            Sigma_as=c.Sigma_configured,
            robust="tukey",
            estimate_noise=True,
        )
    return Workflow(naive, robust, cmp, final, val, naive_val, conf_val, inliers, t, tk)


def _noise(result: CalibrationResult, Sigma_true: np.ndarray | None = None) -> dict:
    """Estimated (against true, when known) sigma of every group, its interval (None where
    the group was held at the configured value) and whether that covers the truth."""
    m = result.model
    est = result.noise
    out = {}
    for i, group in enumerate(est.groups):
        held = bool(est.held[i])
        ci = None if held else [float(v) for v in est.ci[i]]
        d = dict(
            configured=float(est.configured[i]),
            estimate=float(est.sigma[i]),
            ci=ci,
            held=held,
            held_reason=est.held_reason[i] or None,
        )
        if Sigma_true is not None:
            cols = [m.reading_names.index(r) for r in m.reading_groups[group]]
            true = float(np.sqrt(np.mean(np.diag(Sigma_true)[cols])))
            d.update(
                true=true,
                ratio=float(est.sigma[i] / true),
                covered=None if held else bool(ci[0] <= true <= ci[1]),
            )
        out[group] = d
    return out


def real_sessions() -> dict:
    """Noise estimation on the real TIAGo sessions (least squares and Huber): per session
    and fit, each group's sigma, interval and held flag, the outliers and the iterations."""
    from redcal.estimation.io import read_measurements
    from redcal.estimation.models import load_model

    m = load_model(str(TIAGO / "tiago.toml"))
    out = {}
    for name, file in SESSIONS.items():
        meas = read_measurements(TIAGO / file, m, ignore=IGNORED_COLUMNS)
        out[name] = {}
        for fit, robust in (("least squares", None), (LOSS, LOSS)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = Calibrator(
                    m,
                    fix="auto",
                    sigma_a=m.scenario["sigma_a"],  # the model file's configured noise
                    sigma_s=m.scenario["sigma_s"],
                    robust=robust,
                    estimate_noise=True,
                ).fit(meas.q, meas.pose)
            out[name][fit] = dict(
                poses=len(meas.q),
                noise=_noise(r),
                outliers=list(r.noise.outliers),
                iterations=int(r.iterations),
                noise_iterations=int(r.noise.iterations),
                converged=bool(r.noise.converged),
            )
    return out


def summarise(c: Campaign, w: Workflow) -> dict:
    """The campaign's figures as plain numbers (JSON)."""
    flagged = set(np.setdiff1d(np.arange(len(c.q)), w.inliers).tolist())
    injected = set(c.outliers.tolist())
    choice = w.comparison.choice
    table = w.comparison.table().set_index("candidate")

    def val(v: Validation) -> dict:
        return dict(
            rmse=v.rmse,
            max=v.max,
            nominal_rmse=v.nominal_rmse,
            coverage_95=v.coverage_95,
            chi2_per_dof=v.chi2 / v.dof,
            dof=v.dof,
        )

    free = w.final.free
    err = (w.final.g - c.g_true)[free] / w.final.bse.to_numpy()
    return dict(
        poses=len(c.q),
        held_out=len(c.held),
        outliers=dict(
            injected=sorted(c.pose_ids[list(injected)].tolist()),
            flagged=sorted(c.pose_ids[list(flagged)].tolist()),
            found=len(injected & flagged),
            false_alarms=len(flagged - injected),
        ),
        naive=dict(chi2_per_dof=w.naive.chi2 / w.naive.dof),
        noise=_noise(w.robust, c.Sigma_true),
        final_noise=_noise(w.final, c.Sigma_true),
        comparison=dict(
            choice=None if choice is None else choice.name,
            correct=choice is not None and choice.name == RICH,
            d_bic_small=float(table.loc[SMALL, "d_bic"]),
            cv_rmse={k: float(table.loc[k, "cv_rmse"]) for k in (SMALL, RICH)},
        ),
        final=dict(
            chi2_per_dof=w.final.chi2 / w.final.dof,
            nees=float(np.sum(err**2)),
            n_free=len(free),
            max_abs_error_over_std=float(np.max(np.abs(err))),
        ),
        validation=val(w.validation),
        naive_validation=val(w.naive_validation),
        configured_noise_validation=val(w.configured_validation),
        seconds=w.seconds,
        tukey=None
        if w.tukey is None
        else dict(flagged=len(w.tukey.noise.outliers), noise=_noise(w.tukey, c.Sigma_true)),
    )


def noise_trial(task: dict) -> dict:
    """Step 2 alone on one campaign (robust fit of the richer set with noise estimation):
    each group's estimate against the truth, for the coverage of the intervals."""
    c = campaign(task["seed"], task["poses"], task["held_out"])
    r = _fit(
        q=c.q,
        ids=c.pose_ids,
        free=list(get(MODEL).parameter_sets[RICH]),
        Sigma_as=c.Sigma_configured,
        robust=LOSS,
        estimate_noise=True,
    )
    return dict(noise=_noise(r, c.Sigma_true), iterations=int(r.iterations))


def coverage(trials: list[dict]) -> dict:
    """Coverage of the noise intervals (held groups count as not covering), mean ratio to the
    truth and the median optimizer iterations, over ``noise_trial`` results."""
    groups = list(trials[0]["noise"])
    return dict(
        trials=len(trials),
        covered={
            g: float(np.mean([t["noise"][g]["covered"] is True for t in trials])) for g in groups
        },
        held={g: float(np.mean([t["noise"][g]["held"] for t in trials])) for g in groups},
        ratio={g: float(np.mean([t["noise"][g]["ratio"] for t in trials])) for g in groups},
        median_iterations=float(np.median([t["iterations"] for t in trials])),
    )


def trial(task: dict) -> dict:
    c = campaign(task["seed"], task["poses"], task["held_out"])
    return summarise(c, workflow(c, task["cv"], task["seed"] % 1000))


def rates(trials: list[dict]) -> dict:
    """What the campaigns show together."""

    def mean(path):
        vals = []
        for t in trials:
            v = t
            for key in path:
                v = v[key]
            vals.append(float(v))
        return float(np.mean(vals))

    groups = list(trials[0]["noise"])
    return dict(
        trials=len(trials),
        correct_choice=mean(["comparison", "correct"]),
        outliers_found=float(
            np.sum([t["outliers"]["found"] for t in trials])
            / np.sum([len(t["outliers"]["injected"]) for t in trials])
        ),
        false_alarms_per_campaign=mean(["outliers", "false_alarms"]),
        noise_ratio={g: mean(["noise", g, "ratio"]) for g in groups},
        noise_ci_covers={
            g: float(np.mean([t["noise"][g]["covered"] is True for t in trials])) for g in groups
        },
        noise_held={g: mean(["noise", g, "held"]) for g in groups},
        heldout_coverage_95=mean(["validation", "coverage_95"]),
        heldout_chi2_per_dof=mean(["validation", "chi2_per_dof"]),
        heldout_rmse=mean(["validation", "rmse"]),
        nominal_rmse=mean(["validation", "nominal_rmse"]),
        naive_heldout_coverage_95=mean(["naive_validation", "coverage_95"]),
        naive_heldout_chi2_per_dof=mean(["naive_validation", "chi2_per_dof"]),
        configured_noise_coverage_95=mean(["configured_noise_validation", "coverage_95"]),
        configured_noise_chi2_per_dof=mean(["configured_noise_validation", "chi2_per_dof"]),
        final_nees=mean(["final", "nees"]),
        final_n_free=mean(["final", "n_free"]),
    )


def _interval(d: dict) -> str:
    return "(held: not determined)" if d["held"] else f"[{d['ci'][0]:.3g}, {d['ci'][1]:.3g}]"


def real_text(real: dict) -> str:
    lines = ["real TIAGo sessions (marker 1, --fix auto, --estimate-noise):"]
    for name, fits in real.items():
        for fit, d in fits.items():
            groups = ", ".join(
                f"{g} {v['estimate']:.3g} {_interval(v)}" for g, v in d["noise"].items()
            )
            lines.append(
                f"  {name}, {fit}: {groups}; {len(d['outliers'])} outliers, "
                f"{d['iterations']} iterations"
            )
    return "\n".join(lines)


def text(first: dict, together: dict | None) -> str:
    n, v, nv = first["noise"], first["validation"], first["naive_validation"]
    lines = [
        f"realdata: tetra2dof, {first['poses']} calibration poses with "
        f"{len(first['outliers']['injected'])} gross outliers, {first['held_out']} held-out poses",
        f"  naive fit (least squares, configured noise, '{SMALL}'): chi2/dof "
        f"{first['naive']['chi2_per_dof']:.1f}",
        f"  outliers flagged {len(first['outliers']['flagged'])}: found "
        f"{first['outliers']['found']} of {len(first['outliers']['injected'])}, "
        f"false alarms {first['outliers']['false_alarms']}",
    ]
    for g, d in n.items():
        lines.append(
            f"  noise {g}: configured {d['configured']:.3g}, true {d['true']:.3g}, estimated "
            f"{d['estimate']:.3g} {_interval(d)}"
        )
    cmp = first["comparison"]
    lines.append(
        f"  compare: chose '{cmp['choice']}' ({'right' if cmp['correct'] else 'WRONG'}); "
        f"'{SMALL}' BIC +{cmp['d_bic_small']:.1f}"
    )
    lines.append(
        f"  held-out: rmse {v['rmse']:.3e} mm (nominal {v['nominal_rmse']:.3e}), coverage "
        f"{v['coverage_95']:.3f}, chi2/dof {v['chi2_per_dof']:.3f}; naive fit: rmse "
        f"{nv['rmse']:.3e}, coverage {nv['coverage_95']:.3f}, chi2/dof {nv['chi2_per_dof']:.1f}"
    )
    if first.get("tukey"):
        tk = first["tukey"]
        lines.append(
            f"  the same step with Tukey's loss: {tk['flagged']} poses flagged; noise "
            + ", ".join(
                f"{g} {d['estimate']:.3g} (true {d['true']:.3g})" for g, d in tk["noise"].items()
            )
        )
    if together:
        t = together
        lines.append(
            f"over {t['trials']} campaigns: right set chosen {t['correct_choice']:.2f}, "
            f"outliers found {t['outliers_found']:.2f} (false alarms "
            f"{t['false_alarms_per_campaign']:.2f} per campaign), noise intervals covering "
            + ", ".join(f"{g} {v:.2f}" for g, v in t["noise_ci_covers"].items())
            + f"; held-out coverage {t['heldout_coverage_95']:.3f}, chi2/dof "
            f"{t['heldout_chi2_per_dof']:.3f} (at the configured noise: coverage "
            f"{t['configured_noise_coverage_95']:.3f}, chi2/dof "
            f"{t['configured_noise_chi2_per_dof']:.3f}; naive: coverage "
            f"{t['naive_heldout_coverage_95']:.3f})"
        )
    return "\n".join(lines)


def write_outputs(out: Path, c: Campaign, w: Workflow, summary: dict) -> Path:
    from redcal.reports.html import write_report

    m = get(MODEL)
    out.mkdir(parents=True, exist_ok=True)
    write_table(measurement_frame(m, c.q, c.pose_ids), out / "calibration.csv")
    write_table(
        measurement_frame(m, c.held, [f"h{i:03d}" for i in range(len(c.held))]),
        out / "heldout.csv",
    )
    result = w.final.to_dict()
    cmp = w.comparison.to_dict()
    val = w.validation.to_dict()
    records.write(out / "result.json", "result", result)
    records.write(out / "compare.json", "comparison", cmp)
    records.write(out / "validation.json", "validation", val)
    records.write(out / "summary.json", "summary", summary)
    return write_report(out / "report", result=result, validation=val, comparison=cmp)


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("python -m redcal.studies.realdata", __doc__, trials=TRIALS)
    ap.add_argument("--poses", type=int, default=60, help="calibration poses")
    ap.add_argument("--held-out", type=int, default=40, help="held-out poses")
    ap.add_argument("--cv", type=int, default=5, help="folds of the cross-validation")
    ap.add_argument(
        "--tukey",
        action="store_true",
        help="also run the robust noise step with Tukey's loss on the first campaign",
    )
    ap.add_argument(
        "--coverage",
        type=int,
        default=0,
        metavar="N",
        help="also N campaigns of step 2 alone: coverage of the noise intervals",
    )
    ap.add_argument(
        "--no-real", action="store_true", help="skip the real TIAGo sessions of data/tiago/"
    )
    args = ap.parse_args(argv)
    if args.poses < 20 or args.held_out < 1 or args.trials < 0 or args.cv < 2:
        ap.error("need --poses >= 20, --held-out >= 1, --trials >= 0 and --cv >= 2")
    c = campaign(args.seed, args.poses, args.held_out)
    w = workflow(c, args.cv, args.seed % 1000, args.tukey)
    first = summarise(c, w)
    together = None
    if args.trials:
        tasks = [
            dict(seed=s, poses=args.poses, held_out=args.held_out, cv=args.cv)
            for s in trial_seeds(args.seed, args.trials)
        ]
        together = rates(Runner.from_args(args, warm=(MODEL,)).map(trial, tasks, "campaigns"))
    cov = None
    if args.coverage:
        tasks = [
            dict(seed=s, poses=args.poses, held_out=args.held_out)
            for s in trial_seeds(args.seed, args.coverage)
        ]
        runner = Runner.from_args(args, warm=(MODEL,))
        cov = coverage(runner.map(noise_trial, tasks, "noise campaigns"))
    real = None if args.no_real else real_sessions()
    summary = dict(
        seed=args.seed, campaign=first, campaigns=together, noise_coverage=cov, real_sessions=real
    )
    if not args.quiet:
        print(text(first, together))
        if cov is not None:
            print(
                f"noise intervals over {cov['trials']} campaigns (step 2): covering "
                + ", ".join(f"{g} {v:.3f}" for g, v in cov["covered"].items())
                + "; sigma / true "
                + ", ".join(f"{g} {v:.3f}" for g, v in cov["ratio"].items())
                + f"; median {cov['median_iterations']:.0f} iterations"
            )
        if real is not None:
            print(real_text(real))
    if args.out is not None:
        html = write_outputs(args.out, c, w, summary)
        if not args.quiet:
            print(f"wrote {html}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
