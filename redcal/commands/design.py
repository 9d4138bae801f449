"""redcal design: choose the poses to measure (D-, A-, E- or task-optimal), with the
D-efficiency bound of the Kiefer-Wolfowitz certificate."""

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
    load_readings,
    model_of,
    problem_from_args,
    provenance,
)


def register(sub) -> None:
    from redcal.estimation import ALGORITHMS, CRITERIA, DEFAULT_GRID

    p = command(
        sub,
        "design",
        "choose the poses to measure: an optimal design of N poses from "
        "candidate actuator settings, written as a pose file for redcal simulate --poses",
        "redcal design --model tetra2dof --n 25 --criterion D --fix l_post --out poses.csv",
    )
    add_model(p)
    p.add_argument("--n", type=int, required=True, help="number of poses to choose")
    p.add_argument(
        "--criterion",
        choices=CRITERIA,
        default="D",
        help="D: log det information, A: trace covariance, E: smallest eigenvalue, "
        "task: mean predicted covariance of the tool point (apex) over the workspace",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--candidates", type=Path, help="CSV with the actuator columns: candidate settings"
    )
    src.add_argument(
        "--grid",
        type=int,
        default=None,
        help=f"candidates on an N x N grid over the actuator ranges (default {DEFAULT_GRID})",
    )
    add_parameters(p)
    add_noise(p)
    p.add_argument(
        "--algorithm",
        choices=ALGORITHMS,
        default="exchange",
        help="exchange (modified Fedorov, from the greedy design and random restarts) or greedy",
    )
    p.add_argument("--restarts", type=int, default=3, help="random restarts of the exchange")
    p.add_argument("--seed", type=int, default=0, help="seed of the random restarts")
    p.add_argument(
        "--measured",
        type=Path,
        metavar="FILE",
        help="measurement file of the poses measured so far: choose the next --n poses given "
        "them (linearised at --geometry, e.g. the current estimate from calibrate --json)",
    )
    p.add_argument(
        "--replicate", action="store_true", help="allow a candidate to be chosen more than once"
    )
    p.add_argument(
        "--out", type=Path, required=True, metavar="POSES.csv", help="pose file to write"
    )
    add_outputs(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.estimation.design import design
    from redcal.estimation.errors import InputError
    from redcal.estimation.io import read_settings, write_table

    model = model_of(args)
    inputs = [args.candidates, args.geometry, args.prior, args.measured]
    guard_outputs(args, inputs, [args.out, args.json], [args.report])
    if args.restarts < 0:
        raise InputError(f"--restarts must not be negative, got {args.restarts}")
    if args.n < 1:
        raise InputError(f"--n: the number of poses must be a positive integer, got {args.n}")
    problem = problem_from_args(args, model)
    candidates = None if args.candidates is None else read_settings(args.candidates, model)
    measured = None if args.measured is None else load_readings(args.measured, model).q
    result = design(
        problem,
        args.n,
        args.criterion,
        candidates,
        args.grid,
        algorithm=args.algorithm,
        restarts=args.restarts,
        seed=args.seed,
        replicate=args.replicate,
        source=None if args.candidates is None else str(args.candidates),
        measured=measured,
    )
    data = dict(result.to_dict(), provenance=provenance(args, model, args.candidates))
    c = data["candidates"]
    print(
        f"{args.criterion}-optimal design of {result.n} poses for {len(problem.names)} "
        f"parameters of {model.name} ({args.algorithm}; {c['usable']} usable candidates "
        f"of {c['total']})"
    )
    if measured is not None:
        print(f"  given the {len(measured)} poses measured so far ({args.measured})")
    for reason, rows in c["dropped"].items():
        print(f"  dropped {len(rows)} candidates: {reason}")
    print(
        f"criterion {args.criterion}: {result.value:.6g}; log det information {result.log_det:.6g} "
        f"(tolerance units); rank {data['rank']} of {len(problem.names)}"
    )
    print(
        f"D-efficiency >= {result.d_efficiency_lower_bound:.4f} against the best {result.n}-pose "
        f"design (Kiefer-Wolfowitz certificate of the multiplicative algorithm, "
        f"{result.certificate.iterations} iterations)"
    )
    print("indices: " + ", ".join(f"{k} {v:.4g}" for k, v in data["indices"].items()))
    write_table(result.frame(), args.out)
    print(f"wrote {result.n} poses to {args.out}", file=sys.stderr)
    emit_json(data, args.json, "design")
    if args.report is not None:
        from redcal.reports.html import write_report

        print(f"wrote {write_report(args.report, design=data)}", file=sys.stderr)
    return 0
