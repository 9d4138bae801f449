"""The stream engine in the library (estimation/stream.py): each kind of bad line skipped
with its RowProblem (produced where the row is validated, not read back from the message),
a header that is not one refused, and a stream folded in process with the counts of the
command line's summary."""

import os
from pathlib import Path

import numpy as np
import pytest
from redcal.estimation.errors import InputError
from redcal.estimation.io import RowProblem, check_rows
from redcal.estimation.mechanisms import get
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.stream import LineParser, Lines, Notice, OnlineRun, Pose, Skipped, Updates

GOOD = "9.5,9.5,0.0,0.0,140.0"


@pytest.fixture(scope="module")
def tetra():
    return get("tetra2dof")


@pytest.mark.parametrize(
    "line, problem",
    [
        (b"p1,9.5,9.5,0.0,0.0,nan,2.5", RowProblem.NOT_FINITE),  # nan is a value, not an empty cell
        (b"p1,9.5,9.5,0.0,0.0,,2.5", RowProblem.EMPTY_VALUE),
        (b"p1,9.5,9.5,0.0,abc,140.0,2.5", RowProblem.NOT_FINITE),
        (b"p1,9.5,9.5,0.0,0.0,-inf,2.5", RowProblem.NOT_FINITE),
        (b"p1,9.5,9.5,0.0,0.0,140.0,x", RowProblem.NOT_FINITE),
        (b",9.5,9.5,0.0,0.0,140.0,2.5", RowProblem.EMPTY_POSE),
        (b"p0,9.5,9.5,0.0,0.0,140.0,2.5", RowProblem.DUPLICATE_POSE),
        (b"p1,9.5,9.5,0.0,0.0,140.0,0.5", RowProblem.TIME_DECREASES),
        (b"p1,500,9.5,0.0,0.0,140.0,2.5", RowProblem.UNREACHABLE),
        (b"p1,9.5,9.5,0.0,0.0,140.0", RowProblem.FIELD_COUNT),
        (b"p1,9.5,\xff\xfe,0.0,0.0,140.0,2.5", RowProblem.NOT_UTF8),
    ],
)
def test_each_bad_line_is_skipped_with_its_problem(tetra, line, problem):
    parser = LineParser(tetra, "s.csv")
    assert parser.parse(b"pose,qx,qy,sx,sy,sz,t") is None
    first = parser.parse(f"p0,{GOOD},2".encode())
    assert isinstance(first, Pose) and first.pose == "p0" and first.t == 2.0
    got = parser.parse(line)
    assert isinstance(got, Skipped) and got.problem is problem and got.line == 3
    # the line after a bad one is read as usual
    nxt = parser.parse(f"p2,{GOOD},3\r".encode())
    assert isinstance(nxt, Pose) and nxt.pose == "p2" and nxt.line == 4


@pytest.mark.parametrize("w", ["0", "-1", "nan", "abc", "1e308", ""])
def test_a_stream_weight_is_read_and_checked_as_a_file_weight(tetra, w):
    """The w column of a stream: a pose's weight, refused where calibrate refuses it."""
    parser = LineParser(tetra, "s.csv")
    assert parser.parse(b"pose,qx,qy,sx,sy,sz,w") is None
    first = parser.parse(f"p0,{GOOD},2.5".encode())
    assert isinstance(first, Pose) and first.w == 2.5
    got = parser.parse(f"p1,{GOOD},{w}".encode())
    assert isinstance(got, Skipped) and "column 'w'" in got.reason
    assert got.problem in (RowProblem.BAD_WEIGHT, RowProblem.NOT_FINITE, RowProblem.EMPTY_VALUE)


def test_file_rows_carry_the_same_problems(tetra):
    cols = ["pose", "qx", "qy", "sx", "sy", "sz"]
    cells = [["a", *GOOD.split(",")], ["a", *GOOD.split(",")], ["b", "1e9", *GOOD.split(",")[1:]]]
    rows = check_rows(tetra, cols, cells, reachable=True)
    assert rows.problem.tolist() == [None, RowProblem.DUPLICATE_POSE, RowProblem.UNREACHABLE]
    assert rows.reason[0] is None and "duplicate pose id 'a'" in rows.reason[1]


def test_blank_lines_and_pose_ids_by_row(tetra):
    parser = LineParser(tetra, "s.csv")
    assert parser.parse(b" qx, qy, sx, sy, sz") is None  # spaces after commas, as in a file
    assert parser.parse(b"") is None and parser.parse(b"  \r") is None
    got = [parser.parse(x) for x in (GOOD.encode(), b"1,2", GOOD.encode())]
    assert isinstance(got[1], Skipped) and got[1].problem is RowProblem.FIELD_COUNT
    assert [g.pose for g in (got[0], got[2])] == ["0", "2"]  # bad lines take their row number


@pytest.mark.parametrize(
    "header, match",
    [(b"qx,qy,sx,sy", "missing column 'sz'"), (b"\xff\xfe", "header is not UTF-8")],
)
def test_a_bad_header_is_refused(tetra, header, match):
    with pytest.raises(InputError, match=match):
        LineParser(tetra, "s.csv").parse(header)


def test_a_stream_folded_in_process(tetra, tmp_path):
    from redcal.estimation.simulate import random_settings, simulate
    from redcal.estimation.transforms import reading_covariance

    sc = tetra.scenario
    S = reading_covariance(tetra, sc["sigma_a"], sc["sigma_s"])
    q = simulate(tetra, random_settings(tetra, 30, seed=3), tetra.true_geometry(), S, seed=4)
    text = "pose,qx,qy,sx,sy,sz\n" + "".join(
        f"p{i}," + ",".join(f"{v:.17g}" for v in row) + "\n" for i, row in enumerate(q)
    )
    lines = text.splitlines(keepends=True)
    lines.insert(5, "p99,1,2\n")  # wrong number of fields
    lines.insert(9, "p3," + GOOD + "\n")  # a repeated id
    r, w = os.pipe()
    os.write(w, "".join(lines).encode())
    os.close(w)
    oc = OnlineCalibrator(tetra, fix=["l_post"], Sigma_as=S)
    oc.update(q[:4], ["p0", "p1", "p2", "p3"])  # already in, as after a resume
    updates = Updates(tmp_path / "u.csv", False, oc.names)
    run = OnlineRun(oc, updates, "<pipe>", tmp_path / "s.npz", checkpoint_every=10)
    try:
        events = list(run.lines(Lines(r), lambda: False))
        run.checkpoint()
    finally:
        os.close(r)
        updates.close()
    skipped = [e for e in events if isinstance(e, Skipped)]
    assert [(s.line, s.problem) for s in skipped] == [
        (6, RowProblem.FIELD_COUNT),
        (10, RowProblem.DUPLICATE_POSE),
    ]
    assert run.folded == 26 and run.already == 4 and len(oc.q) == 30
    assert sum(e["poses"] for e in events if isinstance(e, dict)) == 26
    assert run.summary() == (
        "<pipe>: 33 lines read, 26 poses folded in, 4 already in the state, 2 lines skipped "
        "(1 wrong number of fields, 1 duplicate pose id)"
    )
    back = OnlineCalibrator.load(tmp_path / "s.npz", tetra)
    assert len(back.q) == 30 and np.allclose(back.estimate, oc.estimate, rtol=1e-12)
    header = OnlineCalibrator.read_header(tmp_path / "s.npz")
    assert header["extra"]["out_bytes"] == (tmp_path / "u.csv").stat().st_size


def test_a_byte_order_mark_before_the_header_is_dropped(tetra, tmp_path):
    from redcal.estimation.io import read_measurements

    parser = LineParser(tetra, "s.csv")
    assert parser.parse("\ufeffpose,qx,qy,sx,sy,sz".encode()) is None
    assert parser.columns == ["pose", "qx", "qy", "sx", "sy", "sz"]
    assert isinstance(parser.parse(f"p0,{GOOD}".encode()), Pose)
    (tmp_path / "b.csv").write_bytes(
        "\ufeffpose,qx,qy,sx,sy,sz\n".encode() + f"p0,{GOOD}\n".encode()
    )
    assert read_measurements(tmp_path / "b.csv", tetra).pose.tolist() == ["p0"]  # as a file


def test_known_poses_pass_whatever_their_time(tetra):
    """A stream fed again from its start after a resume: the lines of poses already folded
    in are let through (to be counted as already in), though their times are earlier."""
    parser = LineParser(tetra, "s.csv", t_last=10.0, known={"p0"}.__contains__)
    parser.parse(b"pose,qx,qy,sx,sy,sz,t")
    old = parser.parse(f"p0,{GOOD},1".encode())
    assert isinstance(old, Pose) and old.pose == "p0" and parser.t_last == 10.0
    new = parser.parse(f"p1,{GOOD},2".encode())
    assert isinstance(new, Skipped) and new.problem is RowProblem.TIME_DECREASES


def _drain(lines, n=50):
    """What a followed file's Lines gives over n polls (lines and notices; None dropped)."""
    got = []
    for _ in range(n):
        try:
            x = lines.get(0.01)
        except EOFError:
            got.append(EOFError)
            break
        if x is not None:
            got.append(x)
    return got


def _texts(got):
    return [x.text if isinstance(x, Notice) else x for x in got]


def test_follow_sees_a_rotation_after_the_old_file_ends(tmp_path):
    path = tmp_path / "live.csv"
    path.write_bytes(b"h\na\nb")  # 'b' not yet ended by a newline
    lines = Lines(os.open(path, os.O_RDONLY), path)
    try:
        assert _drain(lines, 5) == [b"h", b"a"]
        (tmp_path / "new").write_bytes(b"h\nc\n")
        os.replace(tmp_path / "new", path)
        got = _drain(lines, 10)
        assert _texts(got) == [
            b"b",  # the old file's last line, ended by the rotation
            f"{path}: replaced by another file (rotated); reading it from its start",
            b"h",
            b"c",
        ]
        assert got[1].restart
    finally:
        lines.close()


def test_follow_sees_a_truncation(tmp_path):
    path = tmp_path / "live.csv"
    path.write_bytes(b"h\na\nb\n")
    lines = Lines(os.open(path, os.O_RDONLY), path)
    try:
        assert _drain(lines, 5) == [b"h", b"a", b"b"]
        os.truncate(path, 0)
        assert _texts(_drain(lines, 5)) == [f"{path}: truncated; reading it again from its start"]
        path.write_bytes(b"h\nc\n")
        assert _drain(lines, 5) == [b"h", b"c"]
    finally:
        lines.close()


def test_follow_waits_for_a_deleted_file_up_to_the_idle_timeout(tmp_path):
    path = tmp_path / "live.csv"
    path.write_bytes(b"h\na\n")
    lines = Lines(os.open(path, os.O_RDONLY), path, idle_timeout=0.3)
    try:
        assert _drain(lines, 3) == [b"h", b"a"]
        path.unlink()
        assert _texts(_drain(lines, 200)) == [
            f"{path}: deleted; waiting for it (up to 0.3 s)",
            f"{path}: deleted and not back after 0.3 s of waiting; stopping",
            EOFError,
        ]
    finally:
        lines.close()
    # back in time: read from its start
    path.write_bytes(b"h\na\n")
    lines = Lines(os.open(path, os.O_RDONLY), path, idle_timeout=5)
    try:
        assert _drain(lines, 3) == [b"h", b"a"]
        path.unlink()
        assert _texts(_drain(lines, 3)) == [f"{path}: deleted; waiting for it (up to 5 s)"]
        path.write_bytes(b"h\nb\n")
        got = _texts(_drain(lines, 5))
        assert got == [f"{path}: back; reading it from its start", b"h", b"b"]
    finally:
        lines.close()


def test_an_absurd_reading_after_the_start_is_skipped(tetra, tmp_path):
    from redcal.estimation.io import read_measurements

    demo = read_measurements(Path(__file__).parents[1] / "data" / "tetra2dof_demo.csv", tetra)
    sc = tetra.scenario
    oc = OnlineCalibrator(tetra, fix=["l_post"], sigma_a=sc["sigma_a"], sigma_s=sc["sigma_s"])
    oc.update(demo.q[:20], demo.pose[:20])
    assert oc.isam is not None  # started
    last = ",".join(f"{v:.17g}" for v in demo.q[20])
    r, w = os.pipe()
    os.write(w, f"pose,qx,qy,sx,sy,sz\nx,9.5,9.5,1e300,0.0,140.0\nlast,{last}\n".encode())
    os.close(w)
    run = OnlineRun(oc, Updates(tmp_path / "u.csv", False, oc.names), "<pipe>")
    try:
        events = list(run.lines(Lines(r), lambda: False))
    finally:
        os.close(r)
        run.updates.close()
    skipped = [e for e in events if isinstance(e, Skipped)]
    assert [(s.line, s.problem) for s in skipped] == [(2, RowProblem.NO_CONVERGENCE)]
    assert run.folded == 1 and oc.has("last") and not oc.has("x")


class _Clock:
    """A monotonic clock the test moves by hand (no timing in a unit test)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class _SlowSave:
    """Stands for an OnlineCalibrator whose state write takes ``cost`` seconds."""

    def __init__(self, clock: _Clock, cost: float) -> None:
        self.clock, self.cost, self.writes = clock, cost, 0

    def save(self, path, extra=None) -> None:
        self.clock.now += self.cost
        self.writes += 1


def test_checkpoints_take_at_most_a_share_of_the_time_even_when_idle(monkeypatch):
    """A write costs O(K): an idle input (a slow stream, idle after every pose) no longer
    writes after every pose once a write takes long, but within share x its time; while
    poses keep coming, at most every min_seconds as well."""
    import redcal.estimation.stream as stream_module
    from redcal.estimation.stream import Checkpoints

    clock = _Clock()
    monkeypatch.setattr(stream_module.time, "monotonic", clock)
    policy = Checkpoints()  # share 20, min_seconds 1
    assert not policy.due(idle=True)  # nothing folded in yet
    policy.pending = 1
    assert policy.due(idle=True)  # the first write: nothing known of its cost
    oc = _SlowSave(clock, cost=0.05)
    policy.write(oc, "s.npz")
    assert policy.pending == 0 and policy.seconds == pytest.approx(0.05)
    policy.pending = 1
    clock.now += 0.5
    assert not policy.due(idle=True)  # 0.5 s < 20 x 0.05 s
    clock.now += 0.6
    assert policy.due(idle=True) and policy.due(idle=False)  # 1.1 s > 1 s
    fast = _SlowSave(clock, cost=0.001)
    policy.write(fast, "s.npz")
    policy.pending = 1
    clock.now += 0.03
    assert policy.due(idle=True)  # a cheap write: idle means written (0.03 s > 0.02 s)
    assert not policy.due(idle=False)  # poses coming: at most every second
    every = Checkpoints(every=3)
    every.pending = 2
    assert not every.due(idle=True)
    every.pending = 3
    assert every.due(idle=False)
