"""redcal identify: which parameters a pose set (and its sensors) can identify, before measuring."""

from __future__ import annotations

import sys
from pathlib import Path

from redcal.commands.common import (
    add_model,
    add_noise,
    add_outputs,
    add_parameters,
    command,
    emit_json,
    guard_outputs,
    model_of,
    problem_from_args,
    provenance,
)


def register(sub) -> None:
    p = command(
        sub,
        "identify",
        "identifiability and observability of the geometry from a pose "
        "set: singular values, null space, base parameters, O1-O5, predicted std, verdicts",
        "redcal identify --model tetra2dof --grid 5 --fix l_post --json identify.json",
    )
    add_model(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--poses", type=Path, help="CSV with the actuator columns (e.g. from redcal design)"
    )
    src.add_argument(
        "--grid",
        type=int,
        default=None,
        help="N x N grid over the actuator ranges (default: the reference scenario's)",
    )
    add_parameters(p)
    add_noise(p)
    p.add_argument(
        "--scaling",
        choices=("tolerance", "unit"),
        default="tolerance",
        help="column scaling of the identification matrix",
    )
    p.add_argument(
        "--structural",
        type=int,
        default=200,
        metavar="K",
        help="random reachable poses for the structural rank (0: skip)",
    )
    p.add_argument("--sensors", action="store_true", help="also study every subset of the sensors")
    p.add_argument(
        "--monte-carlo",
        type=int,
        default=0,
        metavar="N",
        help="check the linearised covariance by N Monte Carlo fits (0: skip)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the random poses and the Monte Carlo"
    )
    add_outputs(p)
    p.set_defaults(run=run)


def settings(args, model):
    """Actuator settings from --poses or --grid, checked reachable; and their source."""
    from redcal.estimation.io import InputError, read_settings
    from redcal.estimation.simulate import UnreachableError, check_reachable, grid

    if args.poses is not None:
        q_a = read_settings(args.poses, model)
        try:
            check_reachable(model, q_a)
        except UnreachableError as exc:
            raise InputError(f"{args.poses}: {exc}") from None
        return q_a, str(args.poses)
    n = (model.scenario or {}).get("grid", 5) if args.grid is None else args.grid
    if n < 1:
        raise InputError(f"--grid must be at least 1, got {n}")
    return grid(model, n), f"{n} x {n} grid"


def run(args) -> int:
    from redcal.estimation import identifiability as ident
    from redcal.estimation import montecarlo
    from redcal.estimation.io import InputError

    model = model_of(args)
    guard_outputs(args, [args.poses, args.geometry, args.prior], [args.json], [args.report])
    if args.structural < 0 or args.monte_carlo < 0:
        raise InputError("--structural and --monte-carlo must not be negative")
    q_a, source = settings(args, model)
    problem = problem_from_args(args, model)
    g, Sigma, names = problem.geometry, problem.Sigma_as, list(problem.names)
    prior = problem.prior_information()
    result = ident.practical(model, q_a, g, Sigma, names, args.scaling, prior)
    print(f"poses: {source}")
    print(result.summary())
    data = dict(model=model.name, poses=source, **result.to_dict())
    if args.structural:
        gen = ident.structural(model, names, args.structural, args.seed, g, Sigma, args.scaling)
        cmp = ident.pose_set_losses(gen, result)
        data["structural"] = dict(
            cmp,
            random_poses=gen.extras["random_poses"],
            singular_values=gen.singular_values.tolist(),
        )
        print(
            f"\nstructural ({gen.extras['random_poses']} random poses): rank {gen.rank} of "
            f"{len(names)}; this pose set: rank {result.rank}"
        )
        for c in cmp["lost_directions"]:
            print(f"  lost by this pose set: {c}")
    if args.sensors:
        study = ident.sensor_study(model, q_a, g, Sigma, names, scaling=args.scaling)
        data["sensor_study"] = study
        print("\nsensor subsets (this pose set):")
        for row in study:
            missing = [n for n, v in row["verdicts"].items() if v == "not identifiable"]
            print(
                f"  {'+'.join(row['sensors']):<12} rank {row['rank']:>2} of "
                f"{row['n_parameters']:>2}  not identifiable: {', '.join(missing) or 'none'}"
            )
    if args.monte_carlo:
        if not result.full_rank and prior is None:
            print(
                "\nMonte Carlo check skipped: the parameters are not identifiable", file=sys.stderr
            )
        elif args.prior not in (None, "tolerances"):
            print(
                "\nMonte Carlo check skipped: it supports --prior tolerances only", file=sys.stderr
            )
        else:
            check = montecarlo.nonlinearity_check(
                model,
                q_a,
                names,
                g,
                Sigma,
                "tolerances" if args.prior == "tolerances" else None,
                args.monte_carlo,
                args.seed,
            )
            data["nonlinearity"] = check.to_dict()
            print(f"\n{check.message}")
    data["provenance"] = provenance(args, model, args.poses)
    emit_json(data, args.json, "identify")
    if args.report is not None:
        from redcal.reports.html import write_report

        print(f"wrote {write_report(args.report, identify=data)}", file=sys.stderr)
    return 0
