"""redcal calibrate: maximum-likelihood (or MAP) calibration of a measurement file."""

from __future__ import annotations

from pathlib import Path

from redcal.commands.common import (
    add_ignore_columns,
    add_measurements,
    add_outputs,
    command,
    emit_result,
    guard_outputs,
    load_readings,
    model_of,
    problem_from_args,
)
from redcal.estimation import OPTIMIZERS, ROBUST


def register(sub) -> None:
    p = command(
        sub,
        "calibrate",
        "calibrate the geometry from a measurement file",
        "redcal calibrate data/tetra2dof_demo.csv --model tetra2dof --fix l_post "
        "--json result.json",
    )
    add_measurements(p, "")
    p.add_argument("--robust", choices=ROBUST, default=None, help="robust loss per pose")
    p.add_argument(
        "--method",
        choices=("batch", "online"),
        default="batch",
        help="batch (GTSAM LM/GN) or online (iSAM2, pose by pose, final re-linearisation)",
    )
    p.add_argument("--optimizer", choices=OPTIMIZERS, default="lm", help="batch optimizer")
    p.add_argument("--truth", type=Path, help="true geometry (JSON) to print errors against")
    p.add_argument(
        "--cv",
        type=int,
        default=0,
        metavar="K",
        help="also K-fold cross-validate the sensor predictions (folds by pose; 0: no)",
    )
    p.add_argument("--cv-seed", type=int, default=0, help="seed of the --cv fold assignment")
    add_real_data(p)
    add_outputs(p)
    p.set_defaults(run=run)


# real measurements: noise estimation, uncertainty beyond the linear covariance ---------
def add_real_data(p) -> None:
    p.add_argument(
        "--estimate-noise",
        action="store_true",
        help="estimate the reading noise per reading group (variance components); "
        "--sigma-a/--sigma-s are then the starting values",
    )

    p.add_argument(
        "--units",
        choices=("m", "mm", "um"),
        default=None,
        help="length unit of the measurement file when it is not the model's (converted on "
        "load; angles stay rad)",
    )
    add_ignore_columns(p)
    p.add_argument(
        "--uncertainty",
        choices=("linear", "bootstrap", "profile"),
        default="linear",
        help="uncertainty beyond the linear covariance: parametric bootstrap at the estimate, "
        "or profile-likelihood intervals per parameter, shown next to the linear std",
    )
    p.add_argument(
        "--n-boot", type=int, default=200, metavar="N", help="bootstrap replicates (>= 2)"
    )
    p.add_argument("--boot-seed", type=int, default=0, help="seed of the bootstrap noise")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="local processes for the bootstrap replicates (1: in this process)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the bootstrap replicates on this dask.distributed scheduler (redcal[dask])",
    )


def uncertainty(args, cal, result, meas) -> None:
    """--uncertainty bootstrap|profile: stored in the result, printed, warned about."""
    import sys

    from redcal.estimation.parallel import Runner
    from redcal.estimation.uncertainty import bootstrap, profile

    if args.uncertainty == "bootstrap":
        runner = Runner(workers=args.workers, scheduler=args.scheduler, warm=[result.model.spec])
        unc = bootstrap(cal, result, args.n_boot, args.boot_seed, runner)
    else:
        used = _used(result, meas)
        unc = profile(cal, result, meas.q[used], None if meas.w is None else meas.w[used])
    result.uncertainty = unc.to_dict()
    print("\n".join(unc.summary_lines()))
    if unc.disagree:
        print(
            f"warning: the linear covariance is not to be trusted for {', '.join(unc.disagree)} "
            f"({unc.method} std differs by more than 20%)",
            file=sys.stderr,
        )


def _used(result, meas):
    """Rows of the measurements the calibration used (poses not excluded)."""
    import numpy as np

    return np.isin(meas.pose, result.pose_ids)


def solver_settings(args, meas) -> dict:
    """The Calibrator's settings from the flags, checked against the measurements."""
    from redcal.estimation.io import InputError

    if args.uncertainty != "linear" and args.method == "online":
        raise InputError("--uncertainty bootstrap|profile needs --method batch")
    if args.uncertainty == "bootstrap" and args.n_boot < 2:
        raise InputError(f"--n-boot must be at least 2, got {args.n_boot}")
    if args.uncertainty == "profile" and args.robust:
        raise InputError(
            "--uncertainty profile needs a least-squares fit; with --robust use bootstrap"
        )
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")

    if args.estimate_noise and args.method == "online":
        raise InputError("--estimate-noise needs --method batch")
    if args.estimate_noise and args.form != "ml":
        raise InputError(
            "--estimate-noise needs --form ml (the paper form treats actuator readings as exact)"
        )
    settings = dict(robust=args.robust, optimizer=args.optimizer)
    return dict(settings, estimate_noise=True) if args.estimate_noise else settings


def run(args) -> int:
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.io import InputError, read_geometry

    model = model_of(args)
    guard_outputs(
        args, [args.file, args.geometry, args.truth, args.prior], [args.json], [args.report]
    )
    meas = load_readings(args.file, model, args.units, args.ignore_columns)
    problem = problem_from_args(args, model)
    settings = solver_settings(args, meas)
    truth = None if args.truth is None else read_geometry(args.truth, model)
    if args.cv and (args.cv < 2 or args.cv > len(meas.q)):
        raise InputError(f"--cv must be between 2 and the {len(meas.q)} poses, got {args.cv}")
    if args.cv and args.method == "online":
        raise InputError("--cv cross-validates the batch calibration; drop --method online")
    if args.method == "online":
        from redcal.estimation.online import OnlineCalibrator

        if settings["robust"]:
            raise InputError("robust losses are available in batch calibration only")
        result = OnlineCalibrator(problem).replay(meas.q, meas.pose, meas.t, meas.w).finalize()
    else:
        cal = Calibrator(problem, **settings)
        result = cal.fit(meas.q, meas.pose, weights=meas.w)
    print(result.summary(truth))
    if args.uncertainty != "linear":
        uncertainty(args, cal, result, meas)
    if result.auto_fixed:
        print(
            "fixed automatically (not identifiable from these poses): "
            + ", ".join(result.auto_fixed)
        )
    extra = {}
    if args.cv:
        from redcal.estimation.selection import cross_validate

        cv = cross_validate(
            Calibrator(problem, **settings), meas.q, args.cv, args.cv_seed, meas.pose
        )
        print(cv.summary())
        extra["cv"] = cv.to_dict()
    emit_result(args, model, result, extra)
    return 0 if result.converged else 1
