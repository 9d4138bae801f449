"""Online calibration of a stream of measurement lines, as they arrive (see real-machines.md,
"Live streams and state"): the lines of a pipe or of a file another program appends to, each
validated alone by the rules of a measurement file (``io.check_rows``) and either folded into
the online calibrator or skipped with a reason (``io.RowProblem``); every update written out
as it is made (``Updates``); the state written when the checkpoint policy says
(``Checkpoints``).

Nothing here prints: a run yields its events (the updates, as the calibrator's history
records, and the skipped lines) and the caller shows them (the command ``redcal online``).
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import json
import math
import os
import select
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation.calibrate import CalibrationError
from redcal.estimation.errors import InputError
from redcal.estimation.io import Measurements, RowProblem, _columns, check_rows
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.online import OnlineCalibrator

MAX_BATCH = 256  # lines already waiting are folded in together (a fast stream keeps up)


class Checkpoints:
    """When to write the state: every ``every`` poses if given; by default whenever the
    input is idle (a slow stream: after every pose) and, while poses keep coming, at most
    every ``min_seconds`` and never more than 1/``share`` of the time spent writing (the
    state grows with K: a fast stream at large K is not slowed down by its checkpoints)."""

    def __init__(self, every: int | None = None, min_seconds: float = 1.0, share: float = 20.0):
        if every is not None and every < 1:
            raise ValueError(f"checkpoint every must be at least 1, got {every}")
        self.every, self.min_seconds, self.share = every, min_seconds, share
        self.pending = 0  # poses folded in since the last write
        self.last = time.monotonic()
        self.seconds = 0.0  # how long the last write took

    def due(self, idle: bool) -> bool:
        if self.pending == 0:
            return False
        if self.every is not None:
            return self.pending >= self.every
        waited = time.monotonic() - self.last
        return idle or waited >= max(self.min_seconds, self.share * self.seconds)

    def write(self, oc: OnlineCalibrator, path: str | Path, extra: dict | None = None) -> None:
        t0 = time.monotonic()
        oc.save(path, extra)
        self.last = time.monotonic()
        self.seconds, self.pending = self.last - t0, 0


# ---------------------------------------------------------------------------------
class Lines:
    """Complete lines from a file descriptor, as they arrive: ``os.read`` of what is there
    (select), never waiting for more than one line. ``follow``: a file being appended to,
    whose end is not the end of the stream (until ``idle_timeout`` passes)."""

    def __init__(self, fd: int, follow: bool = False, idle_timeout: float | None = None):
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


@contextlib.contextmanager
def open_lines(
    path: Path | None, follow: bool = False, idle_timeout: float | None = None
) -> Iterator[Lines]:
    """The lines of standard input (``path`` None) or of the file ``path`` (``follow``: as
    another program appends to it); the file is closed when the block ends."""
    if path is None:
        yield Lines(sys.stdin.fileno())
        return
    if not Path(path).exists():
        raise InputError(f"{path}: no such file")
    fd = os.open(path, os.O_RDONLY)
    try:
        yield Lines(fd, follow, idle_timeout)
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pose:
    """A valid data line: its line number, readings (n_q), pose id and time [s] (or None)."""

    line: int
    q: np.ndarray
    pose: str
    t: float | None


@dataclass(frozen=True)
class Skipped:
    """A line that is not folded in: its line number, what is wrong and the message."""

    line: int
    problem: RowProblem
    reason: str


class LineParser:
    """The lines of one CSV stream, one at a time: the header first (checked as a file's
    header is), then each data line validated alone by a file's rules: UTF-8, the header's
    number of fields, then ``check_rows`` (finite readings, pose ids present and unique,
    timestamps non-decreasing from ``t_last`` on, actuator readings within the travel).
    Without a pose column, a line's pose id is its data row number (from 0)."""

    def __init__(self, model: Mechanism, source: str, t_last: float = -np.inf):
        self.model, self.source, self.t_last = model, source, t_last
        self.columns: list[str] | None = None
        self.lineno = 0  # lines read, the header included
        self.data_rows = 0
        self.seen: dict[str, str] = {}  # pose id -> where it was first

    def parse(self, raw: bytes) -> Pose | Skipped | None:
        """The next line (bytes, without its newline): a Pose, a Skipped line, or None for
        the header and blank lines. A header that is not one raises InputError."""
        self.lineno += 1
        try:
            text = raw.decode("utf-8").rstrip("\r")
        except UnicodeDecodeError:
            text = None
        if self.columns is None:
            self._header(text)
            return None
        if text is not None and not text.strip():
            return None
        pose_id = str(self.data_rows)
        self.data_rows += 1
        if text is None:
            return Skipped(self.lineno, RowProblem.NOT_UTF8, "not UTF-8 text")
        cells = next(csv.reader([text], skipinitialspace=True), [])
        if len(cells) != len(self.columns):
            return Skipped(
                self.lineno,
                RowProblem.FIELD_COUNT,
                f"{len(cells)} fields, expected {len(self.columns)} ({', '.join(self.columns)})",
            )
        rows = check_rows(
            self.model,
            self.columns,
            [cells],
            pose=[pose_id],
            seen=self.seen,
            t_last=self.t_last,
            reachable=True,
        )
        if rows.problem[0] is not None:
            return Skipped(self.lineno, rows.problem[0], rows.reason[0])
        pid = rows.pose[0]
        self.seen[pid] = f"line {self.lineno}"
        t = None
        if rows.t is not None:
            t = self.t_last = float(rows.t[0])
        return Pose(self.lineno, rows.q[0], pid, t)

    def _header(self, text: str | None) -> None:
        import pandas as pd

        if text is None:
            raise InputError(f"{self.source}: line {self.lineno}: the header is not UTF-8 text")
        header = next(csv.reader([text], skipinitialspace=True), [])
        frame = pd.DataFrame(columns=header)
        _columns(Path(self.source), frame, self.model.reading_names)
        self.columns = list(frame.columns)


# ---------------------------------------------------------------------------------
def _flat(h: dict, names: list[str]) -> dict:
    row = dict(n=h["n"], pose=h["pose"], t=h["t"], segment=h["segment"])
    std = h["std"] if h["std"] is not None else [math.nan] * len(names)
    for name, e, s in zip(names, h["estimate"], std, strict=True):
        row[name], row[f"{name}_std"] = e, s
    return row


class Updates:
    """Where the updates go: CSV rows or JSON lines, flushed one by one, to a file (appended
    to on resume, after cutting it back to the ``keep`` bytes the state recorded) or to
    standard output (``path`` None)."""

    def __init__(self, path: Path | None, jsonl: bool, names: list[str], keep: int | None = None):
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
        """One update (a history record of OnlineCalibrator.update), flushed."""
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
            self.fh.write(json.dumps(rec) + "\n")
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


def resumed_output(state: Path | None, data: Path | None, out: Path | None) -> int | None:
    """Before resuming from ``state`` (if it exists) with input ``data`` and output ``out``:
    refuses a state that is the input or the output; returns the bytes of ``out`` the state
    promised when ``out`` is the output the state was written with (it is cut back to them
    and continued), None when ``out`` is a new output (or there is no state yet)."""
    if state is None or not state.exists():
        return None
    if data is not None and state.resolve() == Path(data).resolve():
        raise InputError(f"{state}: is the measurement input; give the state its own file")
    if out is None:
        return None
    if out.resolve() == state.resolve():
        raise InputError(
            f"{out}: is the state file too; give the output and the state each their own"
        )
    extra = OnlineCalibrator.read_header(state).get("extra", {})
    if extra.get("out") is None or Path(extra["out"]).resolve() != out.resolve():
        return None
    return extra.get("out_bytes")


# ---------------------------------------------------------------------------------
Event = dict | Skipped  # an update (OnlineCalibrator's history record) or a skipped line


class OnlineRun:
    """One run of the online calibrator ``oc`` over a finished file or a stream of lines:
    folds the poses in (the lines already waiting together), writes every update to
    ``updates``, counts the skipped lines by problem and the poses ``oc`` already has, and
    writes the state to ``state`` when the checkpoint policy says (and on ``checkpoint``).
    ``source`` names the input in messages."""

    def __init__(
        self,
        oc: OnlineCalibrator,
        updates: Updates,
        source: str,
        state: Path | None = None,
        checkpoint_every: int | None = None,
    ):
        self.oc, self.updates, self.source, self.state = oc, updates, source, state
        self.checkpoints = Checkpoints(checkpoint_every)
        self.skipped: Counter[RowProblem] = Counter()
        self.already = 0  # poses the state already had
        self.folded = 0
        self.parser: LineParser | None = None  # a stream's

    def fold(self, batch: list[Pose]) -> Iterator[Event]:
        """Fold in poses; a batch the transforms fail on is retried pose by pose, and the
        failing poses are skipped."""
        if not batch:
            return
        q = np.array([b.q for b in batch])
        t = None if batch[0].t is None else [b.t for b in batch]
        try:
            h = self.oc.update(q, [b.pose for b in batch], t)
        except CalibrationError as exc:
            if len(batch) == 1:
                reason = f"transforms do not converge ({exc})"
                yield self._skip(Skipped(batch[0].line, RowProblem.NO_CONVERGENCE, reason))
                return
            for b in batch:
                yield from self.fold([b])
            return
        self.folded += len(batch)
        self.checkpoints.pending += len(batch)
        self.updates.write(h)
        yield h

    def _skip(self, skipped: Skipped) -> Skipped:
        self.skipped[skipped.problem] += 1
        return skipped

    def measurements(self, meas: Measurements, stop: Callable[[], bool]) -> Iterator[Event]:
        """The poses of a finished file, one update each, until ``stop()``."""
        for i in range(len(meas.q)):
            if stop():
                break
            if self.oc.has(meas.pose[i]):
                self.already += 1
                continue
            t = None if meas.t is None else float(meas.t[i])
            yield from self.fold([Pose(i + 2, meas.q[i], str(meas.pose[i]), t)])
            if self.checkpoint_due(idle=False):
                self.checkpoint()

    def lines(self, lines: Lines, stop: Callable[[], bool]) -> Iterator[Event]:
        """The lines of a stream until it ends or ``stop()``: read, validated and folded in,
        the lines already waiting together (up to MAX_BATCH); the state is written when the
        input is idle or the policy says. A stream without a header raises InputError."""
        oc = self.oc
        parser = self.parser = LineParser(
            oc.model, self.source, max([x for x in oc.t if x == x], default=-np.inf)
        )
        batch: list[Pose] = []
        while not stop():
            try:
                raw = lines.get(0.2)
            except EOFError:
                break
            if raw is None:  # nothing came: fold in what is waiting, write the state if due
                yield from self.fold(batch)
                batch = []
                if self.checkpoint_due(idle=True):
                    self.checkpoint()
                continue
            item = parser.parse(raw)
            if isinstance(item, Skipped):
                yield self._skip(item)
                continue
            if item is None:
                continue
            if oc.has(item.pose):
                self.already += 1
                continue
            batch.append(item)
            if len(batch) < MAX_BATCH and lines.ready():
                continue  # more lines are waiting: fold them in together
            yield from self.fold(batch)
            batch = []
            if self.checkpoint_due(idle=not lines.ready()):
                self.checkpoint()
        yield from self.fold(batch)
        if parser.columns is None and not stop():
            raise InputError(
                f"{self.source}: no header line (expected {', '.join(oc.model.reading_names)})"
            )

    # state ------------------------------------------------------------------------
    def checkpoint_due(self, idle: bool) -> bool:
        return self.state is not None and self.checkpoints.due(idle)

    def checkpoint(self) -> None:
        """Write the state (with how far the output is written), if there is one."""
        if self.state is None:
            return
        size = self.updates.sync()  # the output on disk first: the state promises it
        out = None if self.updates.path is None else str(self.updates.path.resolve())
        self.checkpoints.write(self.oc, self.state, dict(out=out, out_bytes=size))

    def summary(self) -> str:
        """Lines read (of a stream), poses folded in, already in the state, lines skipped
        by problem."""
        read = "" if self.parser is None else f"{self.parser.lineno} lines read, "
        text = f"{self.source}: {read}{self.folded} poses folded in"
        if self.already:
            text += f", {self.already} already in the state"
        total = sum(self.skipped.values())
        text += f", {total} lines skipped"
        if total:
            text += " (" + ", ".join(f"{n} {k.value}" for k, n in self.skipped.most_common()) + ")"
        return text
