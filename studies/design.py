"""Pose-set design study on tetra2dof: optimised versus grid versus random pose sets at equal
pose count N, with l_post fixed (the full set is rank deficient on every pose set).

    python -m redcal.studies.design [--sizes 10 15 25 40] [--trials 100] [--random 5]
                             [--criteria D A] [--out DIR] [--seed 0] [--quiet]

For each N: the D-optimal (and A-optimal) design (modified Fedorov exchange from the greedy
design and random restarts; candidates: the 17 x 17 grid, which contains the paper's 5 x 5),
the N x N grid where N is a square (25: the paper's grid), and ``--random`` designs drawn
uniformly over the actuator ranges. Per design: log det of the information (tolerance
units), O1-O5, the D-efficiency lower bound of the Kiefer-Wolfowitz certificate (for designs
on the candidate grid; random poses are off it), the D-efficiency relative to the best
design of that N, the predicted accuracy, and a Monte Carlo at the reference true geometry
and noise (``--trials`` datasets, all designs of one N on the same noise stream; vectorised
Gauss-Newton, the estimator the Calibrator runs, see redcal.estimation.montecarlo.monte_carlo).

Accuracy is the scaled RMSE sqrt(mean_i (error_i / tolerance_i)^2) over the parameters and
trials (predicted: sqrt(trace(C_scaled) / m)); also per-parameter RMSE [mm] and the predicted
RMS apex error over the workspace [mm]. Per criterion, the smallest N whose optimised design
predicts the 25-grid's accuracy is searched over every N from the minimum up to 25 and
checked by Monte Carlo. Writes summary.json, designs.csv, parameters.csv and
poses_<criterion>_N<n>.csv to --out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from redcal.estimation import design as D
from redcal.estimation import records
from redcal.estimation.identifiability import analyse_matrix
from redcal.estimation.io import write_table
from redcal.estimation.mechanisms import get
from redcal.estimation.montecarlo import monte_carlo
from redcal.estimation.simulate import grid, random_settings
from redcal.estimation.transforms import reading_covariance

MODEL = "tetra2dof"
FIX = ("l_post",)
SIZES = (10, 15, 25, 40)
TRIALS = 100
RANDOM = 5
CRITERIA = ("D", "A")


def evaluate(cands: D.Candidates, q_a: np.ndarray, task: np.ndarray, cert=None) -> dict:
    """Design metrics of the settings q_a: log det, O1-O5, predicted accuracy, and the D
    bound when every pose is a candidate of the certificate (random poses are not)."""
    model = cands.model
    sub = D.candidate_set(model, q_a, cands.names, cands.g, cands.Sigma_as)
    if len(sub) != len(q_a):
        raise RuntimeError(f"{len(q_a) - len(sub)} poses of the design are not usable")
    tol = model.tolerances[model.index(list(cands.names))]
    ident = analyse_matrix(sub.U.reshape(-1, sub.m), sub.names, sub.scale, tol, len(q_a))
    C = np.linalg.inv(ident.information)  # scaled (tolerance) units
    row = dict(
        n=len(q_a),
        log_det=ident.log_det,
        rank=ident.rank,
        **ident.indices,
        condition_number=ident.condition_number,
        predicted_scaled_rmse=float(np.sqrt(np.trace(C) / sub.m)),
        predicted_apex_rms_mm=float(np.sqrt(np.sum(C * task))),
        predicted_std=(np.sqrt(np.diag(C)) * sub.scale).tolist(),
    )
    row["d_efficiency_lower_bound"] = None
    inside = [np.flatnonzero(np.all(cands.q_a == q, axis=1)) for q in q_a]
    if cert is not None and all(len(i) for i in inside):  # the certificate covers candidates only
        idx = [int(i[0]) for i in inside]
        bound = D.efficiency_bound(cands, idx, cert)
        row["d_efficiency_lower_bound"] = bound["d_efficiency_lower_bound"]
    return row


def accuracy(model, q_a, names, Sigma, trials, seed) -> dict:
    """Monte Carlo RMSE of the estimates from ``trials`` noisy datasets on settings q_a."""
    g = model.true_geometry()
    idx = model.index(list(names))
    est, ok = monte_carlo(model, q_a, g, Sigma, names, trials, seed, method="batched")
    err = est[ok] - g[idx]
    tol = model.tolerances[idx]
    return dict(
        mc_trials=int(ok.sum()),
        mc_scaled_rmse=float(np.sqrt(np.mean((err / tol) ** 2))),
        mc_rmse=np.sqrt(np.mean(err**2, axis=0)).tolist(),
    )


def run(
    sizes=SIZES, trials=TRIALS, n_random=RANDOM, seed=0, quiet=False, criteria=CRITERIA
) -> dict:
    model = get(MODEL)
    sc = model.scenario
    Sigma = reading_covariance(model, sc["sigma_a"], sc["sigma_s"])
    names = [n for n in model.default_names if n not in FIX]
    cands = D.candidate_set(model, grid(model, D.DEFAULT_GRID), names, model.nominal, Sigma)
    task = D.task_weight(model, cands.q_a, names, cands.scale)
    rows, designs = [], {}
    rng = np.random.default_rng(seed)

    def record(kind, n, q_a, cert, mc_seed, replica=0):
        row = dict(design=kind, replica=replica, **evaluate(cands, q_a, task, cert))
        row.update(accuracy(model, q_a, names, Sigma, trials, mc_seed))
        rows.append(row)
        if not quiet:
            print(f"  N={n:>3} {kind:<10} log det {row['log_det']:8.3f}", file=sys.stderr)
        return row

    for n in sizes:
        mc_seed = int(rng.integers(2**31))  # equal N: every design sees the same noise stream
        cert = D.multiplicative(cands, n)
        for crit in criteria:
            opt = D.design(
                model, n, crit, candidates=cands.q_a, names=names, Sigma_as=Sigma, seed=seed
            )
            designs[(crit, n)] = opt
            record(f"{crit}-optimal", n, opt.q_a, cert, mc_seed)
        k = int(round(np.sqrt(n)))
        if k * k == n:
            record("grid", n, grid(model, k), cert, mc_seed)
        for r in range(n_random):
            q = random_settings(model, n, int(rng.integers(2**31)))
            record("random", n, q, cert, mc_seed, r)

    for r in rows:  # D-efficiency relative to the D-optimal design of the same N
        best = max(o["log_det"] for o in rows if o["n"] == r["n"])
        r["relative_d_efficiency"] = float(np.exp((r["log_det"] - best) / len(names)))

    # per criterion: the smallest N whose optimised design predicts the 25-grid's accuracy
    grid25 = evaluate(cands, grid(model, 5), task)
    need = -(-len(names) // model.redundancy)
    mc_seed = int(rng.integers(2**31))
    grid_mc = accuracy(model, grid(model, 5), names, Sigma, trials, mc_seed)
    matching = {}
    for crit in criteria:
        search, match = [], None
        for n in range(need, 26):
            try:
                opt = designs.get((crit, n)) or D.design(
                    model, n, crit, candidates=cands.q_a, names=names, Sigma_as=Sigma, seed=seed
                )
            except D.DesignError:  # too few poses for these parameters (rank deficient)
                search.append(dict(n=n, predicted_scaled_rmse=None, log_det=None))
                continue
            C = np.linalg.inv(opt.information)
            search.append(
                dict(
                    n=n,
                    predicted_scaled_rmse=float(np.sqrt(np.trace(C) / len(names))),
                    log_det=opt.log_det,
                )
            )
            if search[-1]["predicted_scaled_rmse"] <= grid25["predicted_scaled_rmse"]:
                match = opt
                designs.setdefault((crit, n), opt)
                break
        matching[crit] = dict(
            n=None if match is None else match.n,
            search=search,
            mc=None if match is None else accuracy(model, match.q_a, names, Sigma, trials, mc_seed),
        )
    at25 = {r["design"]: r for r in rows if r["n"] == 25 and r["replica"] == 0}
    summary = dict(
        model=MODEL,
        fixed=list(FIX),
        parameters=names,
        candidates=f"{D.DEFAULT_GRID} x {D.DEFAULT_GRID} grid",
        criteria=list(criteria),
        trials=trials,
        random_designs=n_random,
        seed=seed,
        sizes=list(sizes),
        d_optimal_beats_grid_at_25=(
            at25["D-optimal"]["log_det"] > at25["grid"]["log_det"]
            if "grid" in at25 and "D-optimal" in at25
            else None
        ),
        grid25=dict(grid25, mc=grid_mc),
        smallest_matching_n={c: m["n"] for c, m in matching.items()},
        matching=matching,
        designs=rows,
    )
    return dict(summary=summary, designs=designs, rows=rows, names=names)


def write(out: Path, res: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    records.write(out / "summary.json", "summary", res["summary"])
    flat = [{k: v for k, v in r.items() if not isinstance(v, list)} for r in res["rows"]]
    write_table(pd.DataFrame(flat), out / "designs.csv")
    par = []
    for r in res["rows"]:
        for name, sd, rm in zip(res["names"], r["predicted_std"], r["mc_rmse"], strict=True):
            par.append(
                dict(
                    design=r["design"],
                    replica=r["replica"],
                    n=r["n"],
                    parameter=name,
                    predicted_std_mm=sd,
                    mc_rmse_mm=rm,
                )
            )
    write_table(pd.DataFrame(par), out / "parameters.csv")
    for (crit, n), d in res["designs"].items():
        write_table(d.frame(), out / f"poses_{crit}_N{n}.csv")


def text(summary: dict) -> str:
    lines = [
        f"pose design on {summary['model']} ({', '.join(summary['fixed'])} fixed), "
        f"{summary['trials']} Monte Carlo trials per design"
    ]
    lines.append(
        f"{'N':>3} {'design':<11} {'log det':>9} {'D-eff >=':>9} {'O1':>8} {'O3':>7} "
        f"{'pred RMSE':>10} {'MC RMSE':>9} {'apex rms [mm]':>14}"
    )
    for r in summary["designs"]:
        if r["design"] == "random" and r["replica"]:
            continue
        eff = r["d_efficiency_lower_bound"]
        lines.append(
            f"{r['n']:>3} {r['design'] + (' #0' if r['design'] == 'random' else ''):<11} "
            f"{r['log_det']:9.3f} {'' if eff is None else f'{eff:.3f}':>9} {r['O1']:8.2f} "
            f"{r['O3']:7.3f} {r['predicted_scaled_rmse']:10.4f} {r['mc_scaled_rmse']:9.4f} "
            f"{r['predicted_apex_rms_mm']:14.3e}"
        )
    for n in summary["sizes"]:
        rr = [r for r in summary["designs"] if r["n"] == n and r["design"] == "random"]
        if rr:
            lines.append(
                f"{n:>3} random: median log det {np.median([r['log_det'] for r in rr]):.3f}, "
                f"median MC scaled RMSE {np.median([r['mc_scaled_rmse'] for r in rr]):.4f} "
                f"over {len(rr)} designs"
            )
    g = summary["grid25"]
    for crit, m in summary["matching"].items():
        if m["n"] is None:
            lines.append(
                f"no {crit}-optimal design of at most 25 poses predicts the 25-grid's accuracy"
            )
            continue
        lines.append(
            f"smallest N whose {crit}-optimal design predicts the 25-grid's accuracy: N = {m['n']} "
            f"(Monte Carlo scaled RMSE {m['mc']['mc_scaled_rmse']:.4f}, grid "
            f"{g['mc']['mc_scaled_rmse']:.4f}, same noise stream)"
        )
    beats = summary["d_optimal_beats_grid_at_25"]
    lines.append(f"D-optimal beats the 25-grid's D-criterion at N = 25: {beats}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m redcal.studies.design",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES), help="pose counts N")
    ap.add_argument("--trials", type=int, default=TRIALS, help="Monte Carlo datasets per design")
    ap.add_argument("--random", type=int, default=RANDOM, help="random designs per N")
    ap.add_argument(
        "--criteria",
        nargs="+",
        choices=D.CRITERIA,
        default=list(CRITERIA),
        help="optimised designs to compare",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="folder for summary.json and the CSV files")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.trials < 2 or args.random < 0 or min(args.sizes) < 1:
        ap.error("--trials must be at least 2, --random not negative, --sizes positive")
    res = run(args.sizes, args.trials, args.random, args.seed, args.quiet, args.criteria)
    if not args.quiet:
        print(text(res["summary"]))
    if args.out:
        write(args.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
