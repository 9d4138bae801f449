"""Identifiability study: which parameters the built-in mechanisms' pose sets and sensor sets
identify, structurally (random reachable poses) and practically (the reference grid), and
whether the linearised covariance can be trusted (Monte Carlo check versus noise level).

    python -m redcal.studies.identifiability [--random 500] [--trials 50] [--levels 1 10 100]
                                      [--out DIR] [--seed 0] [--quiet]

Per model: the reference grid's singular values, rank, null space in names, base set and
regrouping; the structural rank from ``--random`` random reachable poses; for tetra2dof
also which single fixed parameter restores full rank, the default set with the optional
sensor offsets, every sensor subset (practical and structural, offsets included), and the
nonlinearity check (``--trials`` Monte Carlo fits at each noise level, l_post fixed; at
level 1 with the GTSAM Calibrator, above with the vectorised Gauss-Newton). Writes
summary.json, sensors.csv, singular_values.csv and nonlinearity.csv to --out.
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import pandas as pd
from redcal.estimation import identifiability as ident
from redcal.estimation import montecarlo, records
from redcal.estimation.io import write_table
from redcal.estimation.mechanisms import BUILTIN, get
from redcal.estimation.simulate import grid
from redcal.estimation.transforms import reading_covariance

RANDOM = 500
TRIALS = 50
LEVELS = (1.0, 10.0, 100.0)
OFFSETS = ("off_sx", "off_sy", "off_sz")


def model_part(name: str, K: int, seed: int) -> dict:
    """Practical (reference grid) against structural identifiability of one model."""
    model = get(name)
    sc = model.scenario
    S = reading_covariance(model, sc["sigma_a"], sc["sigma_s"])
    q_a = grid(model, sc["grid"])
    prac = ident.practical(model, q_a, model.nominal, S)
    truth = ident.practical(model, q_a, model.true_geometry(), S)
    gen = ident.structural(model, K=K, seed=seed, Sigma_as=S)
    out = dict(
        grid=f"{sc['grid']} x {sc['grid']}",
        practical=prac.to_dict(),
        at_true_geometry=dict(
            rank=truth.rank,
            singular_values=truth.singular_values.tolist(),
            null_combinations=truth.null_combinations(),
            weak_combinations=truth.weak_combinations(),
        ),
        structural=dict(
            ident.pose_set_losses(gen, prac), singular_values=gen.singular_values.tolist()
        ),
    )
    if prac.null_space.shape[1]:
        members = [
            n for n, c in zip(prac.names, prac.null_space[:, 0], strict=True) if abs(c) > 1e-6
        ]
        out["fix_one"] = {
            f: ident.practical(model, q_a, model.nominal, S, [n for n in prac.names if n != f]).rank
            == len(prac.names) - 1
            for f in prac.names
        }
        out["null_members"] = members
    return out


def sensor_part(K: int, seed: int) -> list[dict]:
    model = get("tetra2dof")
    names = list(model.default_names) + list(OFFSETS)
    rows = []
    for kind, q_a in (("practical", grid(model, 5)), ("structural", None)):
        for r in ident.sensor_study(model, q_a, names=names, K=K, seed=seed):
            v = r["verdicts"]
            rows.append(
                dict(
                    kind=kind,
                    sensors="+".join(r["sensors"]),
                    redundancy=r["redundancy"],
                    rank=r["rank"],
                    parameters=r["n_parameters"],
                    absent=" ".join(r["absent"]),
                    not_identifiable=" ".join(n for n in v if v[n] == "not identifiable"),
                    weak=" ".join(n for n in v if v[n] == "weak"),
                    null=" | ".join(r["null_combinations"]),
                    smallest_nonzero_sv=min(
                        (s for s in r["singular_values"] if s > 1e-8 * r["singular_values"][0]),
                        default=0.0,
                    ),
                )
            )
    return rows


def nonlinearity_part(levels, trials: int, seed: int) -> list[dict]:
    model = get("tetra2dof")
    sc = model.scenario
    names = [n for n in model.default_names if n != "l_post"]
    rows = []
    for level in levels:
        S = reading_covariance(model, sc["sigma_a"] * level, sc["sigma_s"] * level)
        method = "calibrator" if level == 1 else "batched"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the verdict is recorded below
            check = montecarlo.nonlinearity_check(
                model, grid(model, 5), names, Sigma_as=S, trials=trials, seed=seed, method=method
            )
        for i, n in enumerate(names):
            rows.append(
                dict(
                    level=level,
                    method=method,
                    parameter=n,
                    std_linear_mm=check.std_linear[i],
                    std_mc_mm=check.std_mc[i],
                    ratio=check.ratio[i],
                    bias_in_std=check.bias[i] / check.std_linear[i],
                    flagged=n in check.disagree,
                    ok=check.ok,
                    converged=check.converged,
                    trials=check.trials,
                )
            )
    return rows


def run(K: int = RANDOM, trials: int = TRIALS, levels=LEVELS, seed: int = 0) -> dict:
    models = {name: model_part(name, K, seed) for name in BUILTIN}
    tetra = get("tetra2dof")
    S = reading_covariance(tetra, tetra.scenario["sigma_a"], tetra.scenario["sigma_s"])
    extras = ident.practical(
        tetra, grid(tetra, 5), None, S, list(tetra.default_names) + list(OFFSETS)
    )
    return dict(
        seed=seed,
        random_poses=K,
        models=models,
        with_sensor_offsets=extras.to_dict(),
        sensors=sensor_part(K, seed),
        nonlinearity=nonlinearity_part(levels, trials, seed),
    )


def text(res: dict) -> str:
    lines = []
    for name, part in res["models"].items():
        p, s = part["practical"], part["structural"]
        lines.append(
            f"{name}: {part['grid']} grid rank {p['rank']} of {len(p['parameters'])}, structural "
            f"rank {s['structural_rank']} ({res['random_poses']} random poses)"
        )
        for c in p["null_combinations"]:
            lines.append(f"  not identifiable: {c}")
        if p["dependent_parameters"]:
            restore = [f for f, ok in part["fix_one"].items() if ok]
            lines.append(
                f"  base set: fix {', '.join(p['dependent_parameters'])}; fixing any one of "
                f"{', '.join(restore)} restores full rank"
            )
        t = part["at_true_geometry"]
        lines.append(
            f"  at the true geometry: rank {t['rank']}, smallest singular value "
            f"{t['singular_values'][-1]:.3g} (tolerance units)"
        )
    e = res["with_sensor_offsets"]
    lines.append(
        f"tetra2dof with sensor offsets: rank {e['rank']} of {len(e['parameters'])}; not "
        f"identifiable: {'; '.join(e['null_combinations']) or 'none'}"
    )
    lines.append("sensor subsets (with their offsets):")
    for r in res["sensors"]:
        lines.append(
            f"  {r['kind']:<10} {r['sensors']:<9} rank {r['rank']:>2} of {r['parameters']:>2}  "
            f"weak: {r['weak'] or '-'}"
        )
    lines.append("nonlinearity check (l_post fixed, paper grid):")
    frame = pd.DataFrame(res["nonlinearity"])
    for level, f in frame.groupby("level"):
        flagged = ", ".join(f.loc[f["flagged"], "parameter"]) or "none"
        lines.append(
            f"  noise x{level:g}: std ratios {f['ratio'].min():.2f}-{f['ratio'].max():.2f}, "
            f"|bias| <= {f['bias_in_std'].abs().max():.2f} std, linear covariance "
            f"{'trusted' if f['ok'].iloc[0] else 'NOT trusted'} (flagged: {flagged})"
        )
    return "\n".join(lines)


def write(out: Path, res: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    records.write(out / "summary.json", "summary", res)
    write_table(pd.DataFrame(res["sensors"]), out / "sensors.csv")
    write_table(pd.DataFrame(res["nonlinearity"]), out / "nonlinearity.csv")
    sv = []
    for name, part in res["models"].items():
        for kind, values in (
            ("practical", part["practical"]["singular_values"]),
            ("structural", part["structural"]["singular_values"]),
        ):
            sv += [
                dict(model=name, kind=kind, index=i + 1, singular_value=v)
                for i, v in enumerate(values)
            ]
    write_table(pd.DataFrame(sv), out / "singular_values.csv")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m redcal.studies.identifiability",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--random", type=int, default=RANDOM, help="random poses of the structural rank"
    )
    ap.add_argument("--trials", type=int, default=TRIALS, help="Monte Carlo fits per noise level")
    ap.add_argument(
        "--levels",
        type=float,
        nargs="+",
        default=list(LEVELS),
        help="noise levels (multiples of the reference sigmas)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, help="folder for summary.json and the CSV files")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.random < 1 or args.trials < 2 or min(args.levels) <= 0:
        ap.error("--random must be positive, --trials at least 2, --levels positive")
    res = run(args.random, args.trials, args.levels, args.seed)
    if not args.quiet:
        print(text(res))
    if args.out:
        write(args.out, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
