"""redcal simulate: readings at given actuator settings, true geometry and seeded noise."""

from __future__ import annotations

import sys
from pathlib import Path

from redcal.commands.common import (
    add_force,
    add_model,
    add_noise,
    command,
    guard_outputs,
    model_of,
    sigmas,
)


def register(sub) -> None:
    p = command(
        sub,
        "simulate",
        "simulate a measurement file (readings with Gaussian noise)",
        "redcal simulate --model tetra2dof --grid 5 --seed 1 --out meas.csv",
    )
    add_model(p)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--grid", type=int, default=None, help="N x N grid over the actuator ranges")
    src.add_argument(
        "--poses", type=Path, help="CSV with the actuator columns (e.g. from redcal design)"
    )
    add_noise(p)
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument(
        "--truth", type=Path, help="true geometry (JSON); default: the reference scenario's"
    )
    p.add_argument(
        "--dt", type=float, default=None, help="add a timestamp column t with this step [s]"
    )
    p.add_argument(
        "--out", type=Path, required=True, help="measurement file to write (.csv or .parquet)"
    )
    add_force(p)
    p.set_defaults(run=run)


def run(args) -> int:
    import numpy as np

    from redcal.estimation.io import (
        InputError,
        measurement_frame,
        read_geometry,
        read_settings,
        write_table,
    )
    from redcal.estimation.simulate import UnreachableError, grid, simulate
    from redcal.estimation.transforms import reading_covariance

    model = model_of(args)
    guard_outputs(args, [args.poses, args.truth], [args.out])
    sigma_a, sigma_s = sigmas(args, model)
    g = model.true_geometry() if args.truth is None else read_geometry(args.truth, model)
    if args.poses is not None:
        q_a, source = read_settings(args.poses, model), str(args.poses)
    else:
        n = (model.scenario or {}).get("grid", 5) if args.grid is None else args.grid
        if n < 1:
            raise InputError(f"--grid must be at least 1, got {n}")
        q_a, source = grid(model, n), "--grid"
    try:
        q = simulate(model, q_a, g, reading_covariance(model, sigma_a, sigma_s), args.seed)
    except UnreachableError as exc:
        raise InputError(f"{source}: {exc}") from None
    t = None if args.dt is None else args.dt * (1 + np.arange(len(q)))
    write_table(measurement_frame(model, q, t=t), args.out)
    print(f"wrote {len(q)} poses of {model.name} to {args.out}", file=sys.stderr)
    return 0
