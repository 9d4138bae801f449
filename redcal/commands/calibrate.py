"""redcal calibrate: maximum-likelihood (or MAP) calibration of a measurement file."""

from __future__ import annotations

from pathlib import Path

from redcal.commands.common import (
    add_measurements,
    add_outputs,
    calibrator_options,
    command,
    emit_result,
    guard_outputs,
    load_readings,
    model_of,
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


def real_data_options(args) -> dict:
    from redcal.estimation.io import InputError

    if args.estimate_noise and args.method == "online":
        raise InputError("--estimate-noise needs --method batch")
    if args.estimate_noise and args.form != "ml":
        raise InputError(
            "--estimate-noise needs --form ml (the paper form treats actuator readings as exact)"
        )
    return dict(estimate_noise=True) if args.estimate_noise else {}


def run(args) -> int:
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.io import InputError, read_geometry

    model = model_of(args)
    guard_outputs(
        args, [args.file, args.geometry, args.truth, args.prior], [args.json], [args.report]
    )
    meas = load_readings(args.file, model)
    opts = dict(calibrator_options(args, model), **real_data_options(args))
    truth = None if args.truth is None else read_geometry(args.truth, model)
    if args.cv and (args.cv < 2 or args.cv > len(meas.q)):
        raise InputError(f"--cv must be between 2 and the {len(meas.q)} poses, got {args.cv}")
    if args.cv and args.method == "online":
        raise InputError("--cv cross-validates the batch calibration; drop --method online")
    if args.method == "online":
        from redcal.estimation.online import OnlineCalibrator

        result = OnlineCalibrator(model, **opts).replay(meas.q, meas.pose, meas.t).finalize()
    else:
        result = Calibrator(model, **opts).fit(meas.q, meas.pose)
    print(result.summary(truth))
    auto = (result.options or {}).get("auto_fixed")
    if auto:
        print(f"fixed automatically (not identifiable from these poses): {', '.join(auto)}")
    extra = {}
    if args.cv:
        from redcal.estimation.selection import cross_validate

        cv = cross_validate(Calibrator(model, **opts), meas.q, args.cv, args.cv_seed, meas.pose)
        print(cv.summary())
        extra["cv"] = cv.to_dict()
    emit_result(args, model, result, extra)
    return 0 if result.converged else 1
