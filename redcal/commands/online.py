"""redcal online: replay a measurement stream through the iSAM2 online calibrator."""

from __future__ import annotations

import sys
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


def register(sub) -> None:
    p = command(
        sub,
        "online",
        "replay a measurement stream pose by pose (iSAM2): the estimate and std after every update",
        "redcal online data/tetra2dof_demo.csv --fix l_post --out updates.csv",
    )
    add_measurements(p, ", in stream order")
    p.add_argument(
        "--relinearize",
        type=float,
        default=1.0,
        help="re-linearise a summary when the estimate moved this many predicted std",
    )
    p.add_argument(
        "--drift",
        type=float,
        default=None,
        help="random-walk std of every free parameter per segment [mm] (thermal drift)",
    )
    seg = p.add_mutually_exclusive_group()
    seg.add_argument("--segment-poses", type=int, help="with --drift: poses per segment")
    seg.add_argument(
        "--segment-seconds", type=float, help="with --drift: seconds per segment (column t)"
    )
    p.add_argument(
        "--every", type=int, default=None, help="print every N-th update (default: ~20 lines)"
    )
    p.add_argument(
        "--out",
        type=Path,
        help="CSV with one row per update (estimate and std of each free parameter)",
    )
    add_outputs(p)
    p.set_defaults(run=run)


def updates_frame(history: list[dict], names: list[str]):
    import numpy as np
    import pandas as pd

    rows = []
    for h in history:
        row = dict(n=h["n"], pose=h["pose"], t=h["t"], segment=h["segment"])
        std = h["std"] if h["std"] is not None else [np.nan] * len(names)
        for name, e, s in zip(names, h["estimate"], std, strict=True):
            row[name], row[f"{name}_std"] = e, s
        rows.append(row)
    return pd.DataFrame(rows)


def run(args) -> int:

    from redcal.estimation.io import write_table
    from redcal.estimation.online import OnlineCalibrator

    model = model_of(args)
    guard_outputs(
        args, [args.file, args.geometry, args.prior], [args.out, args.json], [args.report]
    )
    meas = load_readings(args.file, model)
    opts = calibrator_options(args, model)
    if args.drift is not None and args.segment_poses is None and args.segment_seconds is None:
        raise ValueError("--drift needs --segment-poses or --segment-seconds")
    if args.segment_seconds is not None and meas.t is None:
        raise ValueError(f"{args.file}: --segment-seconds needs a 't' column")
    oc = OnlineCalibrator(
        model,
        relinearize=args.relinearize,
        drift=args.drift,
        segment_poses=args.segment_poses,
        segment_seconds=args.segment_seconds,
        **opts,
    )
    names = oc.names
    every = args.every or max(1, len(meas.q) // 20)
    print(f"{'n':>6} {'pose':>8}  " + "  ".join(f"{n:>22}" for n in names))
    for i in range(len(meas.q)):
        h = oc.update(meas.q[i], [meas.pose[i]], None if meas.t is None else [meas.t[i]])
        if (i + 1) % every == 0 or i + 1 == len(meas.q):
            if h["std"] is None:
                print(
                    f"{h['n']:>6} {h['pose']:>8}  "
                    "(collecting poses until every free direction is identified)"
                )
                continue
            cells = "  ".join(
                f"{e:>11.6f} ±{s:>9.2e}" for e, s in zip(h["estimate"], h["std"], strict=True)
            )
            print(f"{h['n']:>6} {h['pose']:>8}  {cells}")
    result = oc.finalize()
    print()
    print(result.summary())
    if args.out is not None:
        write_table(updates_frame(oc.history, names), args.out)
        print(f"wrote {args.out}", file=sys.stderr)
    emit_result(args, model, result)
    return 0
