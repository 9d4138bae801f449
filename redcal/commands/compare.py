"""redcal compare: fit candidate free-parameter sets to one measurement file and say which
the data support (chi-square, AIC, BIC, cross-validated RMSE, rank and conditioning); a model
with a registration set also gets the row "registration only" (``selection.with_registration``)."""

from __future__ import annotations

import sys
from pathlib import Path

from redcal.commands.common import (
    add_ignore_columns,
    add_model,
    add_noise,
    add_outputs,
    check_names,
    command,
    emit_json,
    guard_outputs,
    load_readings,
    model_of,
    provenance,
    sigmas,
)


def register(sub) -> None:
    from redcal.estimation import FORMS, ROBUST

    p = command(
        sub,
        "compare",
        "model selection: fit candidate parameter sets and tabulate chi2, dof, AIC, BIC, "
        "cross-validated RMSE, rank and conditioning; say which set the data support "
        "(smallest BIC)",
        "redcal compare data/tetra2dof_demo.csv --sets base base+sensor_offsets "
        '--set "mine: base -off_qy" --json compare.json',
    )
    p.add_argument("file", type=Path, help="measurement file (.csv or .parquet)")
    add_model(p)
    p.add_argument(
        "--sets",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="named candidate sets: 'default' (the model's default free set), 'all', or one of "
        "the model's parameter_sets",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        dest="specs",
        metavar='"NAME: TERM ..."',
        help="a candidate given by terms: a set name or parameter (added), +NAME (added), "
        '-NAME (removed), e.g. "offsets: default -l_post +off_sx +off_sy +off_sz"',
    )
    p.add_argument(
        "--fix",
        nargs="+",
        action="extend",
        default=[],
        metavar="NAME",
        help="parameters held at nominal (or --geometry) values in every candidate",
    )
    p.add_argument("--geometry", type=Path, help="geometry file (JSON) to start from")
    p.add_argument("--form", choices=FORMS, default="ml", help="forward-transform form")
    p.add_argument("--robust", choices=ROBUST, default=None, help="robust loss per pose")
    add_noise(p)
    p.add_argument(
        "--estimate-noise",
        action="store_true",
        help="estimate the reading noise (variance components) with the largest identifiable "
        "candidate and compare all at it; --sigma-a/--sigma-s are then starting values",
    )
    p.add_argument(
        "--cv", type=int, default=5, metavar="K", help="folds of the cross-validation (0: none)"
    )
    p.add_argument("--cv-seed", type=int, default=0, help="seed of the fold assignment")
    p.add_argument(
        "--no-registration",
        action="store_true",
        help="no 'registration only' row (by default a model with a registration set, e.g. a "
        "URDF or DH arm's base and tool, gets it first: the frame fitted, the rest nominal)",
    )
    add_ignore_columns(p)
    add_outputs(p)
    p.set_defaults(run=run)


def run(args) -> int:
    from redcal.estimation.io import InputError, read_geometry
    from redcal.estimation.problem import Problem
    from redcal.estimation.selection import candidate_sets, compare, with_registration
    from redcal.estimation.transforms import reading_covariance

    model = model_of(args)
    guard_outputs(args, [args.file, args.geometry], [args.json], [args.report])
    check_names(model, args.fix, "--fix")
    if not args.sets and not args.specs:
        raise InputError("give the candidate parameter sets: --sets NAME ... and/or --set SPEC")
    if args.cv == 1 or args.cv < 0:
        raise InputError(f"--cv must be 0 (none) or at least 2 folds, got {args.cv}")
    given = candidate_sets(model, [*args.sets, *args.specs], args.fix)
    cands = given if args.no_registration else with_registration(model, given, args.fix)
    meas = load_readings(args.file, model, ignore=args.ignore_columns)
    if args.cv > len(meas.q):
        raise InputError(f"--cv {args.cv}: more folds than the {len(meas.q)} poses of {args.file}")
    S = reading_covariance(model, *sigmas(args, model))
    g0 = None if args.geometry is None else read_geometry(args.geometry, model)
    problem = Problem.build(
        model, free=next(iter(given.values())), Sigma_as=S, form=args.form, g0=g0
    )
    cmp = compare(
        problem,
        meas.q,
        cands,
        cv=args.cv or None,
        seed=args.cv_seed,
        pose_ids=meas.pose,
        estimate_noise=args.estimate_noise,
        robust=args.robust,
        registration=False,  # added above, less --fix
    )
    print(cmp.summary())
    data = dict(cmp.to_dict(), provenance=provenance(args, model, args.file))
    emit_json(data, args.json, "comparison")
    if args.report is not None:
        from redcal.reports.html import write_report

        print(f"wrote {write_report(args.report, comparison=data)}", file=sys.stderr)
    return 0 if cmp.choice is not None else 1
