"""redcal online: the iSAM2 online calibrator on a finished file, a live stream on standard
input (``-``) or a file another program appends to (``--follow``), with bad lines skipped
and reported, and a state file that survives restarts (``--state``)."""

from __future__ import annotations

import contextlib
import signal
import sys
from pathlib import Path

from redcal.commands.common import (
    _input_error,
    add_measurements,
    add_outputs,
    command,
    emit_result,
    guard_outputs,
    load_readings,
    model_of,
    problem_from_args,
)


def register(sub) -> None:
    p = command(
        sub,
        "online",
        "online calibration (iSAM2) of a measurement file, a live stream on standard input "
        "(-) or a file being appended to (--follow): the estimate and std after every update",
        "acquire | redcal online - --fix l_post --state run.state --jsonl --out updates.jsonl",
    )
    add_measurements(p, " in stream order, or - for CSV lines on standard input", optional=True)
    p.add_argument(
        "--follow",
        type=Path,
        metavar="FILE",
        help="read FILE as another program appends lines to it, like tail -F: a file cut back "
        "or replaced (rotated) is read from its start, a deleted one waited for",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="with --follow: stop after waiting S seconds without a new line, or for a "
        "deleted file to come back (default: never; SIGINT or SIGTERM stop cleanly)",
    )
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
        "--every",
        type=int,
        default=None,
        help="print every N-th update (default: every one on a stream, ~20 lines for a file)",
    )
    p.add_argument(
        "--out",
        type=Path,
        help="one row per update (CSV; JSON lines with --jsonl); appended to on resume",
    )
    p.add_argument(
        "--jsonl",
        action="store_true",
        help="one JSON object per update (pose, time, estimate, std, chi2, relinearised), "
        "flushed line by line, to --out or standard output",
    )
    p.add_argument(
        "--state",
        type=Path,
        metavar="FILE",
        help="state file (.npz): written atomically as poses come in and on SIGINT/SIGTERM; "
        "if it exists, the run resumes from it (poses already in it are not counted twice)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=None,
        metavar="N",
        help="write the state every N poses (default: whenever the input is idle, and at "
        "most every ~1 s while lines keep coming)",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="stop at the first bad line (exit 2) instead of skipping it",
    )
    add_outputs(p)
    p.set_defaults(run=run)


def _show(h: dict) -> str:
    if h["std"] is None:
        text = "(collecting poses until every free direction is identified)"
    else:
        text = "  ".join(
            f"{e:>11.6f} ±{s:>9.2e}" for e, s in zip(h["estimate"], h["std"], strict=True)
        )
    return f"{h['n']:>6} {h['pose']:>8}  {text}"


def run(args) -> int:
    from redcal.estimation import stream

    model = model_of(args)
    stdin = args.file is not None and str(args.file) == "-"
    if (args.file is None) == (args.follow is None):
        raise _input_error("give a measurement file, - for standard input, or --follow FILE")
    if args.idle_timeout is not None and args.follow is None:
        raise _input_error("--idle-timeout goes with --follow")
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise _input_error("--checkpoint-every must be at least 1")
    if args.idle_timeout is not None and not args.idle_timeout >= 0:
        raise _input_error(f"--idle-timeout must be 0 or more seconds, got {args.idle_timeout}")
    data = None if stdin else (args.file or args.follow)
    if args.follow is not None and not args.follow.exists():
        raise _input_error(f"{args.follow}: no such file")
    with stream.StateLock(args.state) if args.state else contextlib.nullcontext():
        return _run(args, model, stdin, data)


def _run(args, model, stdin: bool, data: Path | None) -> int:
    from redcal.estimation import stream
    from redcal.estimation.online import OnlineCalibrator

    resume = args.state is not None and args.state.exists()
    keep = stream.resumed_output(args.state, data, args.out)  # None: a new output
    guard_outputs(
        args,
        [data, args.geometry, args.prior],
        [args.json, None if keep is not None else args.out, None if resume else args.state],
        [args.report],
    )
    problem = problem_from_args(args, model)
    if args.drift is not None and args.segment_poses is None and args.segment_seconds is None:
        raise _input_error("--drift needs --segment-poses or --segment-seconds")
    meas = None if data is None or args.follow is not None else load_readings(data, model)
    if args.segment_seconds is not None and meas is not None and meas.t is None:
        raise _input_error(f"{args.file}: --segment-seconds needs a 't' column")
    oc = OnlineCalibrator(
        problem,
        relinearize=args.relinearize,
        drift=args.drift,
        segment_poses=args.segment_poses,
        segment_seconds=args.segment_seconds,
    )
    if resume:
        oc = OnlineCalibrator.load(args.state, model, expect=oc)
        print(f"resuming from {args.state}: {len(oc.q)} poses already in", file=sys.stderr)
    human = sys.stderr if args.jsonl and args.out is None else sys.stdout
    updates = stream.Updates(args.out, args.jsonl, oc.names, keep)
    source = "<stdin>" if stdin else str(data)
    every = args.every or (max(1, len(meas.q) // 20) if meas is not None else 1)
    print(f"{'n':>6} {'pose':>8}  " + "  ".join(f"{n:>22}" for n in oc.names), file=human)
    r = stream.OnlineRun(oc, updates, source, args.state, args.checkpoint_every)
    stopped = []
    previous = {
        s: signal.signal(s, lambda signum, frame: stopped.append(signum))
        for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        with contextlib.ExitStack() as stack:
            if meas is not None:
                events = r.measurements(meas, lambda: bool(stopped))
            else:
                path, follow = (None, False) if stdin else (args.follow, True)
                lines = stack.enter_context(stream.open_lines(path, follow, args.idle_timeout))
                events = r.lines(lines, lambda: bool(stopped))
            shown = 0
            for ev in events:
                if isinstance(ev, stream.Notice):
                    print(ev.text, file=sys.stderr)
                elif isinstance(ev, stream.Skipped):
                    if args.strict:
                        raise _input_error(f"{source}: line {ev.line}: {ev.reason} (--strict)")
                    print(f"{source}: line {ev.line}: skipped: {ev.reason}", file=sys.stderr)
                else:
                    shown += 1
                    if shown % every == 0:
                        print(_show(ev), file=human, flush=True)
    finally:
        r.checkpoint()  # also when stopped by a signal or a --strict error
        updates.close()
        for s, h in previous.items():
            signal.signal(s, h)
    if stopped:
        print(f"stopped by {signal.Signals(stopped[0]).name}", file=sys.stderr)
    print(r.summary(), file=sys.stderr)
    if args.state is not None:
        print(f"wrote {args.state}", file=sys.stderr)
    result = oc.finalize()
    print(file=human)
    print(result.summary(), file=human)
    if args.out is not None:
        print(f"wrote {args.out}", file=sys.stderr)
    # the file hashed into the provenance (none for a pipe, nor a followed file now gone)
    args.file = data if data is not None and Path(data).exists() else None
    emit_result(args, model, result)
    return 0
