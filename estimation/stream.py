"""Online calibration of a stream of measurement lines, as they arrive (see real-machines.md,
"Live streams and state"): the lines of a pipe or of a file another program appends to, each
validated alone by the rules of a measurement file (``io.check_rows``) and either folded into
the online calibrator or skipped with a reason (``io.RowProblem``); every update written out
as it is made (``Updates``); the state written when the checkpoint policy says
(``Checkpoints``).

Nothing here prints: a run yields its events (the updates, as the calibrator's history
records; the skipped lines; notices about a followed file) and the caller shows them (the
command ``redcal online``). A state is written by one run at a time (``StateLock``), and
its output is continued only while it is the file the state saw (``resumed_output``).
"""

from __future__ import annotations

import contextlib
import csv
import datetime
import fcntl
import hashlib
import io
import json
import math
import os
import select
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation import records
from redcal.estimation.calibrate import CalibrationError
from redcal.estimation.errors import InputError
from redcal.estimation.io import Measurements, RowProblem, _columns, check_rows
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.online import OnlineCalibrator

MAX_BATCH = 256  # lines already waiting are folded in together (a fast stream keeps up)


class Checkpoints:
    """When to write the state: every ``every`` poses if given; by default whenever the
    input is idle and, while poses keep coming, at most every ``min_seconds``; either way
    never more than 1/``share`` of the time spent writing. The state holds every reading,
    so a write costs O(K) (measured, tetra2dof: 6 ms at K = 2e3, 22 ms at 1e4, 50-60 ms at
    1e5): a slow stream, idle after every pose, once wrote it after every pose, which at
    K = 1e4 made a pose cost 24 ms instead of 1 ms. Now the poses of the last
    ``share`` x (one write's time) are what a crash can lose; they are folded in again
    when the stream is fed again (``has``)."""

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
        budget = self.share * self.seconds
        return waited >= (budget if idle else max(self.min_seconds, budget))

    def write(self, oc: OnlineCalibrator, path: str | Path, extra: dict | None = None) -> None:
        t0 = time.monotonic()
        oc.save(path, extra)
        self.last = time.monotonic()
        self.seconds, self.pending = self.last - t0, 0


# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Notice:
    """What the user is told about the input itself (a followed file truncated, replaced,
    deleted); ``restart``: the lines after it are those of a new file, from its start."""

    text: str
    restart: bool = False


class Lines:
    """Complete lines from a pipe or a file, as they arrive: ``os.read`` of what is there
    (select), never waiting for more than one line.

    ``follow`` (the file's path): a file another program appends to, whose end is not the
    end of the stream, followed as ``tail -F`` does. When it shrinks (truncated) it is read
    again from its start; when another file takes its name (rotated: the inode changes) the
    old one is read to its end, then the new one from its start; when it is deleted, it is
    waited for. Each of these comes as a Notice among the lines. The stream ends after
    ``idle_timeout`` seconds of waiting without a new line (default: never; the time the
    caller spends on the lines it has does not count)."""

    def __init__(self, fd: int, follow: Path | None = None, idle_timeout: float | None = None):
        self.fd, self.path, self.idle_timeout = fd, follow, idle_timeout
        self.buf = b""
        self.eof = False
        self.waited = 0.0  # seconds spent waiting since the last new bytes (not processing)
        self.notices: list[Notice] = []
        self.gone = False  # the followed file is deleted and not back yet

    def _fill(self, timeout: float) -> None:
        if self.path is None:
            ready, _, _ = select.select([self.fd], [], [], timeout)
            if ready:
                chunk = os.read(self.fd, 1 << 16)
                self.eof = not chunk
                self.buf += chunk
            return
        chunk = os.read(self.fd, 1 << 16)
        if chunk:
            self.buf += chunk
            self.waited = 0.0
            return
        if timeout > 0:  # at the end for now: is it still the same file?
            t0 = time.monotonic()
            self._check()
            if not self.notices:
                time.sleep(min(timeout, 0.05))
            self.waited += time.monotonic() - t0
        if self.idle_timeout is not None and not self.notices:
            self.eof = self.waited >= self.idle_timeout
            if self.eof and self.gone:
                self.notices.append(
                    Notice(
                        f"{self.path}: deleted and not back after {self.idle_timeout:g} s "
                        "of waiting; stopping"
                    )
                )

    def _check(self) -> None:
        """The followed file, once its lines so far are read: truncated, replaced or gone."""
        try:
            st = os.stat(self.path)
            here = os.fstat(self.fd)
            if self.gone or (st.st_ino, st.st_dev) != (here.st_ino, here.st_dev):
                fd = os.open(self.path, os.O_RDONLY)
                os.close(self.fd)
                self.fd = fd
                what = "back" if self.gone else "replaced by another file (rotated)"
                self.gone = False
                self._restart(f"{self.path}: {what}; reading it from its start")
            elif st.st_size < os.lseek(self.fd, 0, os.SEEK_CUR):
                os.lseek(self.fd, 0, os.SEEK_SET)
                self._restart(f"{self.path}: truncated; reading it again from its start")
        except FileNotFoundError:
            if not self.gone:
                self.gone = True
                wait = "" if self.idle_timeout is None else f" (up to {self.idle_timeout:g} s)"
                self.notices.append(Notice(f"{self.path}: deleted; waiting for it{wait}"))

    def _restart(self, text: str) -> None:
        if self.buf:  # the old file's last line, without its newline: a line of its own
            self.buf += b"\n"
        self.notices.append(Notice(text, restart=True))

    def ready(self) -> bool:
        """A line (or a notice) is waiting (reads what there is, without blocking)."""
        if b"\n" not in self.buf and not self.eof and not self.notices:
            self._fill(0.0)
        return b"\n" in self.buf or bool(self.notices) or (self.eof and bool(self.buf))

    def get(self, timeout: float) -> bytes | Notice | None:
        """The next line (without its newline) or notice; None if none came within
        ``timeout``; raises EOFError at the end of the stream."""
        if b"\n" not in self.buf and not self.eof and not self.notices:
            self._fill(timeout)
        if b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            return line
        if self.notices:
            return self.notices.pop(0)
        if self.eof:
            if self.buf:
                line, self.buf = self.buf, b""
                return line
            raise EOFError
        return None

    def close(self) -> None:
        os.close(self.fd)


@contextlib.contextmanager
def open_lines(
    path: Path | None, follow: bool = False, idle_timeout: float | None = None
) -> Iterator[Lines]:
    """The lines of standard input (``path`` None) or of the file ``path`` (``follow``: as
    another program appends to it, see Lines); the file is closed when the block ends."""
    if path is None:
        yield Lines(sys.stdin.fileno())
        return
    if not Path(path).exists():
        raise InputError(f"{path}: no such file")
    lines = Lines(os.open(path, os.O_RDONLY), Path(path) if follow else None, idle_timeout)
    try:
        yield lines
    finally:
        lines.close()


# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pose:
    """A valid data line: its line number, readings (n_q), pose id, time [s] (or None) and
    weight (1 without a ``w`` column)."""

    line: int
    q: np.ndarray
    pose: str
    t: float | None
    w: float = 1.0


@dataclass(frozen=True)
class Skipped:
    """A line that is not folded in: its line number, what is wrong and the message."""

    line: int
    problem: RowProblem
    reason: str


class LineParser:
    """The lines of a CSV stream, one at a time: the header first (checked as a file's
    header is; a UTF-8 byte-order mark before it is dropped), then each data line validated
    alone by a file's rules: UTF-8, CSV, the header's number of fields, then ``check_rows``
    (finite readings, pose ids present and unique, timestamps non-decreasing from ``t_last``
    on, actuator readings within the travel). Without a pose column, a line's pose id is
    its data row number (from 0). ``known(pose id)``: poses already folded in, whose lines
    are let through whatever their time (a stream fed again from its start)."""

    def __init__(
        self,
        model: Mechanism,
        source: str,
        t_last: float = -np.inf,
        known: Callable[[str], bool] | None = None,
    ):
        self.model, self.source, self.t_last, self.known = model, source, t_last, known
        self.read = 0  # lines read, headers included, over every file
        self.restart()

    def restart(self) -> None:
        """A new file from its start (after a truncation or rotation): its header first,
        line and data row numbers from the start, its pose ids its own."""
        self.columns: list[str] | None = None
        self.lineno = 0
        self.data_rows = 0
        self.seen: dict[str, str] = {}  # pose id -> where it was first

    def parse(self, raw: bytes) -> Pose | Skipped | None:
        """The next line (bytes, without its newline): a Pose, a Skipped line, or None for
        the header and blank lines. A header that is not one raises InputError."""
        self.lineno += 1
        self.read += 1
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
        try:
            cells = next(csv.reader([text], skipinitialspace=True), [])
        except csv.Error as exc:
            return Skipped(self.lineno, RowProblem.NOT_CSV, f"not a CSV line ({exc})")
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
        pid, problem = rows.pose[0], rows.problem[0]
        late = problem is RowProblem.TIME_DECREASES and self.known is not None and self.known(pid)
        if problem is not None and not late:
            return Skipped(self.lineno, problem, rows.reason[0])
        self.seen[pid] = f"line {self.lineno}"
        t = None if rows.t is None else float(rows.t[0])
        if t is not None and not late:
            self.t_last = t
        return Pose(self.lineno, rows.q[0], pid, t, 1.0 if rows.w is None else float(rows.w[0]))

    def _header(self, text: str | None) -> None:
        where = f"{self.source}: line {self.lineno}"
        if text is None:
            raise InputError(f"{where}: the header is not UTF-8 text")
        try:
            header = next(csv.reader([text.removeprefix("\ufeff")], skipinitialspace=True), [])
        except csv.Error as exc:
            raise InputError(f"{where}: the header is not a CSV line ({exc})") from None
        header = [c.strip() for c in header]
        _columns(Path(self.source), header, self.model.reading_names)
        self.columns = header


# ---------------------------------------------------------------------------------
def _flat(h: dict, names: list[str]) -> dict:
    row = dict(n=h["n"], pose=h["pose"], t=h["t"], segment=h["segment"])
    std = h["std"] if h["std"] is not None else [math.nan] * len(names)
    for name, e, s in zip(names, h["estimate"], std, strict=True):
        row[name], row[f"{name}_std"] = e, s
    return row


def _prefix_hash(path: Path, size: int) -> hashlib._Hash:
    """sha256 of the first ``size`` bytes of ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while size > 0 and (chunk := fh.read(min(size, 1 << 20))):
            h.update(chunk)
            size -= len(chunk)
    return h


class Updates:
    """Where the updates go: CSV rows or JSON lines, flushed one by one, to a file (appended
    to on resume, after cutting it back to the ``keep`` bytes the state recorded) or to
    standard output (``path`` None). The sha256 of what the file holds is kept as it is
    written (``sync``), so that a state can tell its output from any other file."""

    def __init__(self, path: Path | None, jsonl: bool, names: list[str], keep: int | None = None):
        self.path, self.jsonl, self.names = path, jsonl, names
        self.sha256 = hashlib.sha256()
        if path is None:
            self.fh = sys.stdout
        elif keep is not None and path.exists():
            self.fh = open(path, "r+b")  # noqa: SIM115 (open for the whole run)
            self.fh.truncate(min(keep, path.stat().st_size))
            self.fh.seek(0, os.SEEK_END)
            self.sha256 = _prefix_hash(path, self.fh.tell())
        else:
            self.fh = open(path, "wb")  # noqa: SIM115
        self._row = io.StringIO()
        self._csv = None
        if not jsonl:
            self._csv = csv.DictWriter(
                self._row,
                ["n", "pose", "t", "segment"] + [c for n in names for c in (n, f"{n}_std")],
                lineterminator="\n",
            )
            if path is None or self.fh.tell() == 0:
                self._csv.writeheader()
                self._emit()

    def _emit(self, text: str | None = None) -> None:
        if text is None:
            text = self._row.getvalue()
            self._row.seek(0)
            self._row.truncate()
        if self.path is None:
            self.fh.write(text)
        else:
            data = text.encode()
            self.fh.write(data)
            self.sha256.update(data)
        self.fh.flush()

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
            self._emit(json.dumps(records.dump("update", rec)) + "\n")
        else:
            row = _flat(h, self.names)
            self._csv.writerow({k: ("" if v is None else v) for k, v in row.items()})
            self._emit()

    def sync(self) -> dict:
        """Flush to disk; what a state may promise of the file: its path, the size written
        so far and the sha256 of those bytes (all None for standard output)."""
        if self.path is None:
            return dict(out=None, out_bytes=None, out_sha256=None)
        self.fh.flush()
        os.fsync(self.fh.fileno())
        return dict(
            out=str(self.path.resolve()),
            out_bytes=self.fh.tell(),
            out_sha256=self.sha256.hexdigest(),
        )

    def close(self) -> None:
        if self.path is not None:
            self.fh.close()


def resumed_output(state: Path | None, data: Path | None, out: Path | None) -> int | None:
    """Before resuming from ``state`` (if it exists) with input ``data`` and output ``out``:
    refuses a state that is the input or the output; returns the bytes of ``out`` the state
    promised when ``out`` is the output the state was written with (it is cut back to them
    and continued), None when ``out`` is a new output (or there is no state yet). That
    output must still be the file the state saw: at least as long, and the same bytes up to
    the promise (its sha256), else it is refused and left alone."""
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
    keep, digest = extra.get("out_bytes"), extra.get("out_sha256")
    if keep is None or not out.exists():
        return keep
    size = out.stat().st_size
    if size < keep or (digest is not None and _prefix_hash(out, keep).hexdigest() != digest):
        what = f"{size} bytes" if size < keep else "other content"
        raise InputError(
            f"{out}: is not the output {state} was written with (the state saw {keep} bytes, "
            f"the file has {what}); refusing to cut it back and append to it: move it away "
            "or give another --out"
        )
    return keep


def check_writable(state: Path) -> None:
    """Refuse a state whose folder cannot be written, before any pose is read (a file is
    created there and gone at once: not even a name appears)."""
    folder = state.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent  # atomic_write creates the missing folders
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise InputError(
            f"{state}: the state cannot be written in {folder} ({exc.strerror or exc})"
        ) from None


class StateLock:
    """One writer per state: an exclusive ``flock`` on ``S.lock`` beside the state ``S``,
    holding the process id, for as long as the block runs (the OS releases it when the
    process dies); the lock file is removed at the end. A second run on the same state is
    refused, naming the process that holds it; so is a state that cannot be written
    (check_writable), before anything is read."""

    def __init__(self, state: Path):
        self.state = state
        self.path = state.with_name(state.name + ".lock")
        self.fd: int | None = None

    def __enter__(self) -> StateLock:
        check_writable(self.state)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise InputError(
                    f"{self.state}: in use by another run (process {pid}, lock {self.path}); "
                    "one run per state at a time"
                ) from None
            try:  # the holder may have removed the file as we locked it: lock the new one
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)  # while still held: no other run has it yet
        os.close(self.fd)


# ---------------------------------------------------------------------------------
Event = dict | Skipped | Notice  # an update (a history record), a skipped line, a notice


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
            h = self.oc.update(q, [b.pose for b in batch], t, [b.w for b in batch])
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
            w = 1.0 if meas.w is None else float(meas.w[i])
            yield from self.fold([Pose(i + 2, meas.q[i], str(meas.pose[i]), t, w)])
            if self.checkpoint_due(idle=False):
                self.checkpoint()

    def lines(self, lines: Lines, stop: Callable[[], bool]) -> Iterator[Event]:
        """The lines of a stream until it ends or ``stop()``: read, validated and folded in,
        the lines already waiting together (up to MAX_BATCH); the state is written when the
        input is idle or the policy says. A stream without a header raises InputError."""
        oc = self.oc
        t_last = max([x for x in oc.t if x == x], default=-np.inf)
        parser = self.parser = LineParser(oc.model, self.source, t_last, oc.has)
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
            if isinstance(raw, Notice):  # the lines so far are folded in first
                yield from self.fold(batch)
                batch = []
                if raw.restart:
                    parser.restart()
                yield raw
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
        promise = self.updates.sync()  # the output on disk first: the state promises it
        try:
            self.checkpoints.write(self.oc, self.state, promise)
        except OSError as exc:
            raise InputError(
                f"{self.state}: the state could not be written ({exc.strerror or exc})"
            ) from None

    def summary(self) -> str:
        """Lines read (of a stream), poses folded in, already in the state, lines skipped
        by problem."""
        read = "" if self.parser is None else f"{self.parser.read} lines read, "
        text = f"{self.source}: {read}{self.folded} poses folded in"
        if self.already:
            text += f", {self.already} already in the state"
        total = sum(self.skipped.values())
        text += f", {total} lines skipped"
        if total:
            text += " (" + ", ".join(f"{n} {k.value}" for k, n in self.skipped.most_common()) + ")"
        return text
