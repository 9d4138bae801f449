"""Monte Carlo consistency of both forward-transform forms (``ml`` and ``paper``) on tetra2dof's
reference grid with l_post fixed, versus noise level (the onset of nonlinearity).

    python -m redcal.studies.consistency [--trials 200] [--levels 1 10 100 1000] [--out DIR]
                                  [--seed 0] [--workers N] [--scheduler ADDRESS] [--quiet]

Each trial simulates the reference grid at the true geometry with both reading sigmas
multiplied by the noise level, and calibrates the same readings in both forms. Per form and
level, over the N trials whose calibration succeeded:

- NEES  e^T P^-1 e of the free parameters (e: estimate - truth, P: that trial's predicted
  covariance (sum H^T M_as H)^-1, eq. 19); consistent when its mean lies in the 95% band of
  chi-square(N n) / N;
- the fit's chi-square (eq. 17) against its degrees of freedom, band chi-square(N dof) / N;
- per parameter: empirical / predicted std (sampling spread about 1 / sqrt(2 (N - 1))),
  bias in predicted-std units (sampling spread about 1 / sqrt(N));
- efficiency against the Cramer-Rao bound, CRB = the ml form's predicted covariance at the
  true geometry and noise-free readings (the profile Fisher information of the readings):
  per parameter CRB_ii / var_ii, overall (det CRB / det C_emp)^(1/n), with C_emp the
  empirical covariance about the mean (its log-det bias for N trials removed).

All levels share the trials' standardised noise draws (common random numbers), so the curves
against level are smooth. Writes summary.json, summary.csv, parameters.csv, trials.csv and
report.html (with its figures) to --out.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
from redcal.estimation import records
from redcal.estimation.calibrate import CalibrationError, Calibrator
from redcal.estimation.linalg import left, whitener
from redcal.estimation.mechanisms import get
from redcal.estimation.redundancy import redundancy
from redcal.estimation.simulate import grid, simulate, true_readings
from redcal.estimation.transforms import FORMS, reading_covariance
from redcal.studies.runner import Runner, study_parser, trial_seeds
from scipy import special, stats

MODEL = "tetra2dof"
FIX = ("l_post",)
LEVELS = (1.0, 10.0, 100.0, 1000.0)
TRIALS = 200


def noise(model_name: str, level: float) -> np.ndarray:
    """Sigma_as of the reference scenario with both sigmas multiplied by ``level``."""
    model = get(model_name)
    sc = model.scenario
    return reading_covariance(model, sc["sigma_a"] * level, sc["sigma_s"] * level)


def _fit(model, q: np.ndarray, Sigma: np.ndarray, form: str, fix: Sequence[str]) -> dict:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            r = Calibrator(model, fix=list(fix), Sigma_as=Sigma, form=form).fit(q)
        except CalibrationError as exc:
            return dict(ok=False, error=str(exc))
    return dict(
        ok=bool(r.converged),
        estimate=r.g[r.free].tolist(),
        cov=r.covariance.tolist(),
        chi2=r.chi2,
        dof=r.dof,
        iterations=int(r.iterations),
        excluded=len(r.excluded),
        warnings=len(caught),
    )


def trial(task: dict) -> dict:
    """One Monte Carlo trial: simulate the grid at one noise level, calibrate in both forms.

    ``task``: model (name), level, seed, grid, fix. Runs in a worker: builds the model by name."""
    model = get(task["model"])
    Sigma = noise(task["model"], task["level"])
    q = simulate(model, grid(model, task["grid"]), model.true_geometry(), Sigma, task["seed"])
    out = dict(level=task["level"], seed=task["seed"])
    for form in FORMS:
        out[form] = _fit(model, q, Sigma, form, task["fix"])
    return out


def cramer_rao(
    model_name: str, q_a: np.ndarray, Sigma: np.ndarray, fix: Sequence[str]
) -> np.ndarray:
    """The Cramer-Rao bound of the free parameters: the ml form's (sum H^T M_as H)^-1 at the
    true geometry and the noise-free readings of the settings q_a."""
    model = get(model_name)
    g = model.true_geometry()
    free = _free(model, fix)
    q0 = true_readings(model, q_a, g)
    H = redundancy(model, q0, g, Sigma, form="ml").H[:, :, free]
    J = left(whitener(Sigma), H).reshape(-1, len(free))
    return np.linalg.inv(J.T @ J)


def _free(model, fix: Sequence[str]) -> np.ndarray:
    return model.index([n for n in model.default_names if n not in set(fix)])


def band(N: int, k: int, p: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean of N independent chi-square(k) variables."""
    a = (1 - p) / 2
    lo, hi = stats.chi2.ppf([a, 1 - a], N * k)
    return float(lo / N), float(hi / N)


def summarise(records: Sequence[dict], truth: np.ndarray, crb: np.ndarray) -> dict:
    """Consistency metrics of one form at one level from its trials' fit records."""
    ok = [r for r in records if r.get("ok")]
    n = len(truth)
    reasons = [
        r.get("error", "the optimizer hit its iteration limit") for r in records if not r.get("ok")
    ]
    out: dict = dict(
        trials=len(records), failed=len(records) - len(ok), failures=sorted(set(reasons))[:5]
    )
    if len(ok) < 2:
        return out
    E = np.array([r["estimate"] for r in ok]) - truth
    P = np.array([r["cov"] for r in ok])
    N = len(E)
    nees = np.einsum("ki,ki->k", E, np.linalg.solve(P, E[..., None])[..., 0])
    chi2 = np.array([r["chi2"] for r in ok])
    dof = int(ok[0]["dof"])
    pred = np.sqrt(np.mean(np.diagonal(P, axis1=1, axis2=2), axis=0))
    emp = np.cov(E.T, ddof=1)
    emp_std = np.sqrt(np.diag(emp))
    crb_std = np.sqrt(np.diag(crb))
    nb, cb = band(N, n), band(N, dof)
    # E[log det S] of a sample covariance (Wishart, N - 1 dof) falls short of log det by
    # sum_i psi((N - 1 - i) / 2) + n log(2 / (N - 1)): removed, so an efficient estimator
    # scores 1 on average whatever N
    # (needs N > n: with fewer trials the sample covariance is singular)
    efficiency_det = None
    if N > n:
        wishart = np.sum(special.digamma((N - 1 - np.arange(n)) / 2)) + n * np.log(2 / (N - 1))
        det_ratio = np.linalg.slogdet(crb)[1] - np.linalg.slogdet(emp)[1] + wishart
        efficiency_det = float(np.exp(det_ratio / n))
    out.update(
        n=N,
        n_params=n,
        nees_mean=float(nees.mean()),
        nees_band=nb,
        nees_ok=bool(nb[0] <= nees.mean() <= nb[1]),
        chi2_mean=float(chi2.mean()),
        dof=dof,
        chi2_band=cb,
        chi2_ok=bool(cb[0] <= chi2.mean() <= cb[1]),
        std_ratio=(emp_std / pred).tolist(),
        std_ratio_spread=float(1 / np.sqrt(2 * (N - 1))),
        bias_std=(E.mean(axis=0) / pred).tolist(),
        bias_spread=float(1 / np.sqrt(N)),
        efficiency=(crb_std**2 / emp_std**2).tolist(),
        efficiency_det=efficiency_det,
        predicted_vs_crb=(pred / crb_std).tolist(),
        nees=nees.tolist(),
        chi2=chi2.tolist(),
    )
    return out


def run(
    trials: int = TRIALS,
    levels: Sequence[float] = LEVELS,
    seed: int = 0,
    runner: Runner | None = None,
    model_name: str = MODEL,
    fix: Sequence[str] = FIX,
    grid_n: int | None = None,
) -> dict:
    """The whole study: trials at every level, then the metrics per form and level."""
    model = get(model_name)
    runner = runner or Runner(workers=1)
    n_grid = model.scenario["grid"] if grid_n is None else grid_n
    seeds = trial_seeds(seed, trials)
    tasks = [
        dict(model=model_name, level=float(lv), seed=s, grid=n_grid, fix=list(fix))
        for lv in levels
        for s in seeds
    ]
    records = runner.map(trial, tasks, desc="consistency trials")
    free = _free(model, fix)
    truth = model.true_geometry()[free]
    q_a = grid(model, n_grid)
    out: dict = dict(
        model=model_name,
        fixed=list(fix),
        free=[model.parameter_names[i] for i in free],
        grid=n_grid,
        trials=trials,
        seed=seed,
        levels=[float(lv) for lv in levels],
        sigma_a=model.scenario["sigma_a"],
        sigma_s=model.scenario["sigma_s"],
        crb_std={},
        forms={form: {} for form in FORMS},
    )
    for lv in levels:
        crb = cramer_rao(model_name, q_a, noise(model_name, lv), fix)
        out["crb_std"][str(float(lv))] = np.sqrt(np.diag(crb)).tolist()
        recs = [r for r in records if r["level"] == float(lv)]
        for form in FORMS:
            m = summarise([r[form] for r in recs], truth, crb)
            m["seeds"] = [r["seed"] for r in recs if r[form].get("ok")]
            out["forms"][form][str(float(lv))] = m
    return out


# outputs ----------------------------------------------------------------------------
METRICS = ("nees_mean", "nees_ok", "chi2_mean", "dof", "chi2_ok", "efficiency_det")
SHOW = (
    "form",
    "level",
    "n",
    "failed",
    "nees_mean",
    "nees_ok",
    "chi2_per_dof",
    "chi2_ok",
    "std_ratio_min",
    "std_ratio_max",
    "max_abs_bias_std",
    "efficiency_det",
)


def tables(summary: dict) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(summary per form and level, per-parameter metrics, per-trial NEES and chi-square)."""
    rows, params, per_trial = [], [], []
    names = summary["free"]
    for form, by_level in summary["forms"].items():
        for lv, m in by_level.items():
            row = dict(form=form, level=float(lv), trials=m["trials"], failed=m["failed"])
            if "n" in m:
                row["n"] = m["n"]
                n = m["n_params"]
                row.update({k: m[k] for k in METRICS})
                row.update(
                    nees_per_param=m["nees_mean"] / n,
                    nees_band_lo=m["nees_band"][0] / n,
                    nees_band_hi=m["nees_band"][1] / n,
                    chi2_per_dof=m["chi2_mean"] / m["dof"],
                    chi2_band_lo=m["chi2_band"][0] / m["dof"],
                    chi2_band_hi=m["chi2_band"][1] / m["dof"],
                    std_ratio_min=min(m["std_ratio"]),
                    std_ratio_max=max(m["std_ratio"]),
                    max_abs_bias_std=max(abs(b) for b in m["bias_std"]),
                )
                for j, name in enumerate(names):
                    params.append(
                        dict(
                            form=form,
                            level=float(lv),
                            parameter=name,
                            std_ratio=m["std_ratio"][j],
                            bias_std=m["bias_std"][j],
                            efficiency=m["efficiency"][j],
                            predicted_vs_crb=m["predicted_vs_crb"][j],
                            crb_std=summary["crb_std"][lv][j],
                        )
                    )
                for s, e, c in zip(m["seeds"], m["nees"], m["chi2"], strict=True):
                    per_trial.append(dict(form=form, level=float(lv), seed=s, nees=e, chi2=c))
            rows.append(row)
    return pd.DataFrame(rows), pd.DataFrame(params), pd.DataFrame(per_trial)


def verdicts(summary: dict) -> list[str]:
    lines = []
    for form, by_level in summary["forms"].items():
        for lv, m in by_level.items():
            if "n" not in m:
                good = m["trials"] - m["failed"]
                lines.append(f"{form} at level {float(lv):g}: too few successful trials ({good})")
                continue
            ratio = np.asarray(m["std_ratio"])
            nb, eff = m["nees_band"], m["efficiency_det"]
            lines.append(
                f"{form:<5} level {float(lv):>6g}: NEES {m['nees_mean']:.2f} "
                f"(band {nb[0]:.2f}-{nb[1]:.2f}: {'ok' if m['nees_ok'] else 'OUT'}), "
                f"chi2 {m['chi2_mean']:.1f} on {m['dof']} dof ({'ok' if m['chi2_ok'] else 'OUT'}), "
                f"std ratio {ratio.min():.2f}-{ratio.max():.2f}, efficiency "
                + ("n/a (trials <= parameters)" if eff is None else f"{eff:.3f}")
                + (f", {m['failed']} failed" if m["failed"] else "")
            )
    return lines


def write_outputs(summary: dict, out) -> None:
    from redcal.reports import figures
    from redcal.reports.html import Report

    out.mkdir(parents=True, exist_ok=True)
    main, params, per_trial = tables(summary)
    compact = {k: v for k, v in summary.items() if k != "forms"}
    compact["forms"] = {
        f: {
            lv: {k: v for k, v in m.items() if k not in ("nees", "chi2", "seeds")}
            for lv, m in by.items()
        }
        for f, by in summary["forms"].items()
    }
    records.write(out / "summary.json", "summary", compact)
    per_trial.to_csv(out / "trials.csv", index=False)

    rep = Report(
        out,
        f"Consistency study: {summary['model']}, forms ml and paper",
        f"{summary['trials']} trials per level, seed {summary['seed']}, "
        f"{summary['grid']}x{summary['grid']} grid, fixed: {', '.join(summary['fixed'])}",
    )
    rep.section("Setup")
    rep.text(
        f"Readings simulated at the true geometry of {summary['model']} with sigma_a = "
        f"{summary['sigma_a']:g} mm and sigma_s = {summary['sigma_s']:g} mm times the noise level "
        f"({', '.join(f'{lv:g}' for lv in summary['levels'])}); every trial calibrates the same "
        "readings in both forms. CRB: the ml form's predicted covariance at the true geometry and "
        "noise-free readings. Efficiency: CRB / empirical variance (1 = efficient)."
    )
    rep.section("Verdicts")
    rep.items(verdicts(summary))
    ok = main.dropna(subset=["nees_mean"]) if "nees_mean" in main else main
    rep.table(
        "summary",
        main,
        formats={
            "nees_mean": ".3f",
            "chi2_mean": ".2f",
            "efficiency_det": ".3f",
            "nees_per_param": ".3f",
            "chi2_per_dof": ".3f",
            "std_ratio_min": ".2f",
            "std_ratio_max": ".2f",
            "max_abs_bias_std": ".2f",
        },
        show=[c for c in SHOW if c in main],
    )
    if len(ok) and "nees_per_param" in ok:
        levels = np.array(summary["levels"])
        series = {}
        for form in summary["forms"]:
            f = ok[ok["form"] == form].set_index("level").reindex(levels)
            series[form] = {
                c: pd.to_numeric(f[c], errors="coerce").to_numpy(float) for c in f if c != "form"
            }
        f0 = ok[ok["form"] == next(iter(summary["forms"]))].set_index("level").reindex(levels)
        panels = [
            (
                "nees_per_param",
                "mean NEES / n [-]",
                (f0["nees_band_lo"].to_numpy(float), f0["nees_band_hi"].to_numpy(float)),
            ),
            (
                "chi2_per_dof",
                "mean chi-square / dof [-]",
                (f0["chi2_band_lo"].to_numpy(float), f0["chi2_band_hi"].to_numpy(float)),
            ),
            ("std_ratio_max", "largest empirical / predicted std [-]", 1.0),
            ("std_ratio_min", "smallest empirical / predicted std [-]", 1.0),
            ("max_abs_bias_std", "largest |bias| [predicted std]", None),
            ("efficiency_det", "efficiency vs Cramer-Rao (det) [-]", 1.0),
        ]
        rep.section("Against noise level")
        rep.figure(
            "consistency_vs_level",
            figures.versus_level(
                levels, series, panels, "Consistency of the two forms against noise level"
            ),
            "Grey bands: 95% range of the mean of N chi-square variables (consistent).",
        )
    if len(params):
        names = summary["free"]
        rep.section("Per parameter")
        keys = params[["form", "level"]].drop_duplicates().itertuples(index=False)
        groups = {
            f"{f} × {lv:g}": params[(params["form"] == f) & (params["level"] == lv)]
            .set_index("parameter")
            .reindex(names)
            for f, lv in keys
        }
        n_min = int(ok["n"].min()) if "n" in ok else 2
        spread = {"std_ratio": 1 / np.sqrt(2 * max(n_min - 1, 1)), "bias_std": 1 / np.sqrt(n_min)}
        for metric, label, ref in (
            ("std_ratio", "empirical / predicted std [-]", 1.0),
            ("bias_std", "bias [predicted std]", 0.0),
            ("efficiency", "CRB / empirical variance [-]", 1.0),
        ):
            values = {k: g[metric].to_numpy(float) for k, g in groups.items()}
            title = f"{label.split(' [')[0]} per parameter, by form × noise level"
            rep.figure(
                f"per_parameter_{metric}",
                figures.per_parameter(names, values, label, ref, title, spread.get(metric)),
                "One marker per form and noise level; grey: ± the sampling spread of N trials.",
            )
        rep.table(
            "parameters",
            params,
            formats={c: ".3f" for c in ("std_ratio", "bias_std", "efficiency", "predicted_vs_crb")}
            | {"crb_std": ".3e"},
        )
    lv0 = str(float(summary["levels"][0]))
    hist = {f: np.asarray(by[lv0].get("nees", []), float) for f, by in summary["forms"].items()}
    if all(len(h) for h in hist.values()):
        rep.section("NEES distribution")
        rep.figure(
            "nees_histogram",
            figures.histogram_vs_chi2(
                hist,
                len(summary["free"]),
                "NEES of the free parameters [-]",
                f"NEES at noise level {float(lv0):g}",
            ),
            "Consistent estimators give NEES ~ chi-square(n).",
        )
    rep.write()


def main(argv: list[str] | None = None) -> int:
    ap = study_parser("python -m redcal.studies.consistency", __doc__, trials=TRIALS)
    ap.add_argument(
        "--levels",
        type=float,
        nargs="+",
        default=list(LEVELS),
        help="noise levels: multiples of the reference sigma_a and sigma_s",
    )
    ap.add_argument(
        "--grid", type=int, default=None, help="N x N grid (default: the model's reference)"
    )
    args = ap.parse_args(argv)
    if args.trials < 2:
        ap.error("--trials must be at least 2")
    if any(lv <= 0 for lv in args.levels):
        ap.error("--levels must be positive")
    summary = run(
        args.trials, args.levels, args.seed, Runner.from_args(args, warm=(MODEL,)), grid_n=args.grid
    )
    if not args.quiet:
        print("\n".join(verdicts(summary)))
    if args.out is not None:
        write_outputs(summary, args.out)
        if not args.quiet:
            print(f"wrote {args.out / 'report.html'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
