"""redcal online: the iSAM2 online calibrator on a finished file, a live stream on standard
input (``-``) or a file another program appends to (``--follow``), with bad lines skipped
and reported, and a state file that survives restarts (``--state``)."""

from __future__ import annotations

import csv
import datetime
import json
import math
import os
import select
import signal
import sys
import time
from collections import Counter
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
from redcal.estimation import records

MAX_BATCH = 256  # lines already waiting are folded in together (a fast stream keeps up)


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
        help="read FILE as another program appends lines to it (like tail -f)",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="with --follow: stop after S seconds without a new line (default: never; "
        "SIGINT or SIGTERM stop cleanly)",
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


def updates_frame(history: list[dict], names: list[str]):
    import pandas as pd

    return pd.DataFrame([_flat(h, names) for h in history])


def _flat(h: dict, names: list[str]) -> dict:
    row = dict(n=h["n"], pose=h["pose"], t=h["t"], segment=h["segment"])
    std = h["std"] if h["std"] is not None else [math.nan] * len(names)
    for name, e, s in zip(names, h["estimate"], std, strict=True):
        row[name], row[f"{name}_std"] = e, s
    return row


# ---------------------------------------------------------------------------------
class Updates:
    """Where the updates go: CSV rows or JSON lines, flushed one by one, to a file (appended
    to on resume, after cutting it back to the size the state recorded) or standard output."""

    def __init__(self, path: Path | None, jsonl: bool, names: list[str], keep: int | None):
        self.path, self.jsonl, self.names = path, jsonl, names
        if path is None:
            self.fh = sys.stdout
        else:
            mode = "r+" if keep is not None and path.exists() else "w"
            self.fh = open(path, mode, newline="")  # noqa: SIM115 (open for the whole run)
            if keep is not None and path.exists():
                self.fh.truncate(min(keep, path.stat().st_size))
                self.fh.seek(0, os.SEEK_END)
        self._csv = None
        if not jsonl:
            self._csv = csv.DictWriter(
                self.fh,
                ["n", "pose", "t", "segment"] + [c for n in names for c in (n, f"{n}_std")],
                lineterminator="\n",
            )
            if path is None or self.fh.tell() == 0:
                self._csv.writeheader()

    def write(self, h: dict) -> None:
        if self.jsonl:
            std = None if h["std"] is None else dict(zip(self.names, h["std"], strict=True))
            rec = dict(
                n=h["n"],
                pose=h["pose"],
                poses=h["poses"],
                t=h["t"],
                time=datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds"),
                segment=h["segment"],
                estimate=dict(zip(self.names, h["estimate"], strict=True)),
                std=std,
                chi2=h["chi2"],
                relinearised=h["relinearised"],
            )
            self.fh.write(json.dumps(records.dump("update", rec)) + "\n")
        else:
            row = _flat(h, self.names)
            self._csv.writerow({k: ("" if v is None else v) for k, v in row.items()})
        self.fh.flush()

    def sync(self) -> int | None:
        """Flush to disk; the size written so far (what a state may promise)."""
        if self.path is None:
            return None
        self.fh.flush()
        os.fsync(self.fh.fileno())
        return self.fh.tell()

    def close(self) -> None:
        if self.path is not None:
            self.fh.close()


class Lines:
    """Complete lines from a file descriptor, as they arrive: ``os.read`` of what is there
    (select), never waiting for more than one line. ``follow``: a file being appended to,
    whose end is not the end of the stream (until ``idle_timeout`` passes)."""

    def __init__(self, fd: int, follow: bool, idle_timeout: float | None):
        self.fd, self.follow, self.idle_timeout = fd, follow, idle_timeout
        self.buf = b""
        self.eof = False
        self.last = time.monotonic()

    def _fill(self, timeout: float) -> None:
        if self.follow:
            chunk = os.read(self.fd, 1 << 16)
            if not chunk:
                time.sleep(min(timeout, 0.05))
        else:
            ready, _, _ = select.select([self.fd], [], [], timeout)
            if not ready:
                return
            chunk = os.read(self.fd, 1 << 16)
            if not chunk:
                self.eof = True
        if chunk:
            self.buf += chunk
            self.last = time.monotonic()
        elif self.follow and self.idle_timeout is not None:
            self.eof = time.monotonic() - self.last >= self.idle_timeout

    def ready(self) -> bool:
        """A complete line is waiting (reads what the descriptor has, without blocking)."""
        if b"\n" not in self.buf and not self.eof:
            self._fill(0.0)
        return b"\n" in self.buf or (self.eof and bool(self.buf))

    def get(self, timeout: float) -> bytes | None:
        """The next line (without its newline); None if none came within ``timeout``;
        raises EOFError at the end of the stream."""
        if b"\n" not in self.buf and not self.eof:
            self._fill(timeout)
        if b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            return line
        if self.eof:
            if self.buf:
                line, self.buf = self.buf, b""
                return line
            raise EOFError
        return None


def _category(reason: str) -> str:
    for key, name in (
        ("reachable", "unreachable"),
        ("duplicate pose id", "duplicate pose id"),
        ("earlier than", "timestamp decreases"),
        ("finite number", "not a finite number"),
        ("is empty", "empty value"),
        ("fields", "wrong number of fields"),
        ("UTF-8", "not UTF-8 text"),
        ("converge", "transforms do not converge"),
        ("'pose': empty", "empty pose id"),
    ):
        if key in reason:
            return name
    return "other"


class Run:
    """One online run: folds poses in, prints and writes the updates, counts the bad lines
    and writes the state when it is due."""

    def __init__(self, args, model, oc, updates: Updates, source: str, human, every: int):
        from redcal.estimation.online import Checkpoints

        self.args, self.model, self.oc, self.updates = args, model, oc, updates
        self.source, self.human, self.every = source, human, every
        self.skipped: Counter = Counter()
        self.already = 0
        self.folded = 0
        self.checkpoints = Checkpoints(args.checkpoint_every)
        self.updates_done = 0

    # poses ------------------------------------------------------------------------
    def bad(self, line: int, reason: str) -> None:
        if self.args.strict:
            raise _input_error(f"{self.source}: line {line}: {reason} (--strict)")
        self.skipped[_category(reason)] += 1
        print(f"{self.source}: line {line}: skipped: {reason}", file=sys.stderr, flush=True)

    def fold(self, batch: list[tuple]) -> None:
        """Fold in poses (line, q, id, t); a batch the transforms fail on is retried pose by
        pose, and the failing poses are skipped as bad lines."""
        from redcal.estimation.calibrate import CalibrationError

        if not batch:
            return
        import numpy as np

        q = np.array([b[1] for b in batch])
        t = None if batch[0][3] is None else [b[3] for b in batch]
        try:
            h = self.oc.update(q, [b[2] for b in batch], t)
        except CalibrationError as exc:
            if len(batch) == 1:
                self.bad(batch[0][0], f"transforms do not converge ({exc})")
                return
            for b in batch:
                self.fold([b])
            return
        self.folded += len(batch)
        self.checkpoints.pending += len(batch)
        self.updates_done += 1
        self.updates.write(h)
        if self.updates_done % self.every == 0:
            self.show(h)

    def show(self, h: dict) -> None:
        if h["std"] is None:
            text = "(collecting poses until every free direction is identified)"
        else:
            text = "  ".join(
                f"{e:>11.6f} ±{s:>9.2e}" for e, s in zip(h["estimate"], h["std"], strict=True)
            )
        print(f"{h['n']:>6} {h['pose']:>8}  {text}", file=self.human, flush=True)

    # state ------------------------------------------------------------------------
    def checkpoint_due(self, idle: bool) -> bool:
        return self.args.state is not None and self.checkpoints.due(idle)

    def checkpoint(self) -> None:
        if self.args.state is None:
            return
        size = self.updates.sync()  # the output on disk first: the state promises it
        self.checkpoints.write(
            self.oc,
            self.args.state,
            dict(
                out=None if self.args.out is None else str(self.args.out.resolve()), out_bytes=size
            ),
        )

    def summary(self, lines: int | None) -> str:
        read = "" if lines is None else f"{lines} lines read, "
        text = f"{self.source}: {read}{self.folded} poses folded in"
        if self.already:
            text += f", {self.already} already in the state"
        total = sum(self.skipped.values())
        text += f", {total} lines skipped"
        if total:
            text += " (" + ", ".join(f"{n} {k}" for k, n in self.skipped.most_common()) + ")"
        return text


# ---------------------------------------------------------------------------------
def _stream(run: Run, lines: Lines, stop) -> int:
    """Read, validate and fold in the lines of a stream; returns the number of lines."""
    import numpy as np

    from redcal.estimation.io import _columns, check_rows

    model, oc = run.model, run.oc
    columns = None
    lineno = data_rows = 0
    seen: dict[str, str] = {}
    t_last = max([x for x in oc.t if x == x], default=-np.inf)
    batch: list[tuple] = []
    while not stop():
        try:
            raw = lines.get(0.2)
        except EOFError:
            break
        if raw is None:  # nothing came: fold in what is waiting, write the state if due
            run.fold(batch)
            batch = []
            if run.checkpoint_due(idle=True):
                run.checkpoint()
            continue
        lineno += 1
        try:
            text = raw.decode("utf-8").rstrip("\r")
        except UnicodeDecodeError:
            text = None
        if columns is None:
            if text is None:
                raise _input_error(f"{run.source}: line 1: the header is not UTF-8 text")
            header = next(csv.reader([text], skipinitialspace=True), [])
            import pandas as pd

            frame = pd.DataFrame(columns=header)
            _columns(Path(run.source), frame, model.reading_names)
            columns = list(frame.columns)
            continue
        if text is not None and not text.strip():
            continue  # blank line
        pose_id = str(data_rows)
        data_rows += 1
        if text is None:
            run.bad(lineno, "not UTF-8 text")
            continue
        cells = next(csv.reader([text], skipinitialspace=True), [])
        if len(cells) != len(columns):
            run.bad(lineno, f"{len(cells)} fields, expected {len(columns)} ({', '.join(columns)})")
            continue
        rows = check_rows(
            model, columns, [cells], pose=[pose_id], seen=seen, t_last=t_last, reachable=True
        )
        if rows.reason[0] is not None:
            run.bad(lineno, rows.reason[0])
            continue
        pid = rows.pose[0]
        seen[pid] = f"line {lineno}"
        if rows.t is not None:
            t_last = rows.t[0]
        if oc.has(pid):
            run.already += 1
            continue
        batch.append((lineno, rows.q[0], pid, None if rows.t is None else float(rows.t[0])))
        if len(batch) < MAX_BATCH and lines.ready():
            continue  # more lines are waiting: fold them in together
        run.fold(batch)
        batch = []
        if run.checkpoint_due(idle=not lines.ready()):
            run.checkpoint()
    run.fold(batch)
    if columns is None and not stop():
        raise _input_error(
            f"{run.source}: no header line (expected {', '.join(model.reading_names)})"
        )
    return lineno


def run(args) -> int:
    from redcal.estimation.online import OnlineCalibrator

    model = model_of(args)
    stdin = args.file is not None and str(args.file) == "-"
    if (args.file is None) == (args.follow is None):
        raise _input_error("give a measurement file, - for standard input, or --follow FILE")
    if args.idle_timeout is not None and args.follow is None:
        raise _input_error("--idle-timeout goes with --follow")
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise _input_error("--checkpoint-every must be at least 1")
    data = None if stdin else (args.file or args.follow)
    inputs = [data, args.geometry, args.prior]
    resume = args.state is not None and args.state.exists()
    if resume and data is not None and args.state.resolve() == Path(data).resolve():
        raise _input_error(f"{args.state}: is the measurement input; give the state its own file")
    if resume and args.out is not None and args.out.resolve() == args.state.resolve():
        raise _input_error("--out and --state are the same path; give each its own")
    # on resume, the output the state was written with is continued (cut back to what the
    # state promised, then appended to); any other output is a new one
    extra = OnlineCalibrator.read_header(args.state).get("extra", {}) if resume else {}
    recorded = extra.get("out")
    continued = (
        resume
        and args.out is not None
        and recorded is not None
        and Path(recorded).resolve() == args.out.resolve()
    )
    guard_outputs(
        args,
        inputs,
        [args.json, None if continued else args.out, None if resume else args.state],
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
    names = oc.names
    to_stdout = args.jsonl and args.out is None
    human = sys.stderr if to_stdout else sys.stdout
    updates = Updates(args.out, args.jsonl, names, extra.get("out_bytes") if continued else None)
    source = "<stdin>" if stdin else str(data)
    every = args.every or (max(1, len(meas.q) // 20) if meas is not None else 1)
    print(f"{'n':>6} {'pose':>8}  " + "  ".join(f"{n:>22}" for n in names), file=human)
    r = Run(args, model, oc, updates, source, human, every)

    stopped = []

    def on_signal(signum, frame):
        stopped.append(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    lines = None
    try:
        if meas is not None:
            for i in range(len(meas.q)):
                if stopped:
                    break
                if oc.has(meas.pose[i]):
                    r.already += 1
                    continue
                t = None if meas.t is None else float(meas.t[i])
                r.fold([(i + 2, meas.q[i], str(meas.pose[i]), t)])
                if r.checkpoint_due(idle=False):
                    r.checkpoint()
        else:
            if stdin:
                fd, close = sys.stdin.fileno(), False
            else:
                if not args.follow.exists():
                    raise _input_error(f"{args.follow}: no such file")
                fd, close = os.open(args.follow, os.O_RDONLY), True
            try:
                lines = _stream(
                    r, Lines(fd, args.follow is not None, args.idle_timeout), lambda: bool(stopped)
                )
            finally:
                if close:
                    os.close(fd)
    finally:
        r.checkpoint()  # also when stopped by a signal or a --strict error
        updates.close()
        for s, h in previous.items():
            signal.signal(s, h)
    if stopped:
        print(f"stopped by {signal.Signals(stopped[0]).name}", file=sys.stderr)
    print(r.summary(lines), file=sys.stderr)
    if args.state is not None:
        print(f"wrote {args.state}", file=sys.stderr)
    result = oc.finalize()
    print(file=human)
    print(result.summary(), file=human)
    if args.out is not None:
        print(f"wrote {args.out}", file=sys.stderr)
    if data is None:
        args.file = None  # no file to hash into the provenance
    elif args.follow is not None:
        args.file = args.follow
    emit_result(args, model, result)
    return 0
