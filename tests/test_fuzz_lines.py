"""Fuzzing the two readers of measurement lines, the CSV file reader (io.read_measurements)
and the stream's (stream.Lines and LineParser, then OnlineRun folding in), with generated
lines: random bytes, numbers at and beyond the float limits, wrong numbers of fields, byte
order marks, CRLF endings, quotes, NUL. Never a traceback: a file is either read or refused
with an InputError naming it; every line of a stream is either folded in or skipped with a
reason (a RowProblem and a message), the header and blank lines aside. Over 10,000 lines in
the default run, in batches of 100 per example."""

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from redcal.estimation.io import InputError, RowProblem, read_measurements
from redcal.estimation.mechanisms import get
from redcal.estimation.online import OnlineCalibrator
from redcal.estimation.stream import LineParser, Lines, OnlineRun, Pose, Skipped, Updates

HEADER = "pose,qx,qy,sx,sy,sz,t"
BOM = "\ufeff"
LIMITS = [
    "1.7976931348623157e308",
    "-1.7976931348623157e308",
    "1.7976931348623159e308",  # rounds to inf
    "2.2250738585072014e-308",
    "5e-324",
    "-0.0",
    "1e309",
    "-1e400",
    "1e-400",
    "nan",
    "NaN",
    "inf",
    "-Infinity",
    "0x1p3",
    "1_000",
    "",
    " ",
    '"9.5"',
    '"',
    "\x00",
]
PER_EXAMPLE = 100

_number = st.one_of(
    st.floats().map(repr),
    st.floats(min_value=-20.0, max_value=20.0).map(lambda x: f"{x:.17g}"),
    st.sampled_from(LIMITS),
    st.text(max_size=6),
)


@st.composite
def _plausible(draw) -> str:
    """A line near the workspace (qx, qy within the travel, sensors near the nominal), so
    that some lines are valid and folded in; one cell may be replaced by a limit."""
    pose = draw(st.sampled_from(["p", "q", ""])) + str(draw(st.integers(0, 400)))
    cells = [
        pose,
        *(f"{draw(st.floats(-4.0, 20.0)):.17g}" for _ in range(2)),
        *(f"{draw(st.floats(-2.0, 2.0)):.17g}" for _ in range(2)),
        f"{draw(st.floats(135.0, 145.0)):.17g}",
        "0",  # equal times: non-decreasing unless a limit replaces one
    ]
    if draw(st.booleans()):
        cells[draw(st.integers(0, 6))] = draw(st.sampled_from(LIMITS))
    return ",".join(cells)


_fields = st.lists(_number, max_size=10).map(",".join)


@st.composite
def _line(draw) -> bytes:
    kind = draw(st.sampled_from(["bytes", "fields", "plausible", "plausible", "blank"]))
    if kind == "bytes":
        raw = draw(st.binary(max_size=60)).replace(b"\n", b"")
    else:
        text = {"fields": _fields, "plausible": _plausible(), "blank": st.just(" ")}[kind]
        text = draw(text).replace("\n", " ")
        if draw(st.integers(0, 9)) == 0:
            text = BOM + text
        raw = text.encode("utf-8", "surrogatepass")
    return raw + draw(st.sampled_from([b"\n", b"\r\n"]))


_lines = st.lists(_line(), min_size=PER_EXAMPLE, max_size=PER_EXAMPLE)
_header = st.sampled_from([HEADER, BOM + HEADER, " pose, qx, qy, sx, sy, sz, t"]).map(
    lambda h: h.encode()
) | st.just(b"qx,qy,sx,sy,sz")
_end = st.sampled_from([b"\n", b"\r\n"])
FUZZ = settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.fixture(scope="module")
def tetra():
    return get("tetra2dof")


@FUZZ
@given(header=_header, end=_end, lines=_lines)
def test_the_file_reader_reads_or_refuses_naming_the_file(tmp_path, tetra, header, end, lines):
    path = tmp_path / "fuzz.csv"
    path.write_bytes(header + end + b"".join(lines))
    try:
        meas = read_measurements(path, tetra, reachable=True)
    except InputError as exc:
        assert str(path) in str(exc)
    else:
        assert meas.q.shape[1] == tetra.n_q and np.all(np.isfinite(meas.q))
        assert len(set(meas.pose)) == len(meas.pose) > 0


@FUZZ
@given(header=_header, end=_end, lines=_lines)
def test_every_stream_line_is_read_or_skipped_with_a_reason(tmp_path, tetra, header, end, lines):
    """Lines over a file (as from a pipe), then LineParser: each data line a Pose or a
    Skipped with its RowProblem; the lines come out as they went in."""
    path = tmp_path / "fuzz.csv"
    path.write_bytes(header + end + b"".join(lines))
    fd = os.open(path, os.O_RDONLY)
    try:
        reader, got = Lines(fd), []
        while True:
            try:
                raw = reader.get(1.0)
            except EOFError:
                break
            assert raw is not None  # a file is always ready
            got.append(raw)
    finally:
        os.close(fd)
    assert got == [header + end.rstrip(b"\n")] + [x[:-1] for x in lines]
    parser = LineParser(tetra, str(path))
    items = [parser.parse(raw) for raw in got]
    assert items[0] is None and parser.columns is not None
    for raw, item in zip(got[1:], items[1:], strict=True):
        if item is None:
            assert not raw.decode("utf-8", "replace").strip()
        elif isinstance(item, Skipped):
            assert isinstance(item.problem, RowProblem) and item.reason
        else:
            assert isinstance(item, Pose) and np.all(np.isfinite(item.q))


@settings(
    max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(lines=_lines)
def test_a_fuzzed_stream_is_folded_in_or_skipped_line_by_line(tmp_path, tetra, lines):
    """The whole engine on a fuzzed stream: folding in valid lines with extreme values does
    not raise either; lines read = header + blank + folded + already + skipped."""
    path = tmp_path / "fuzz.csv"
    path.write_bytes(HEADER.encode() + b"\n" + b"".join(lines))
    sc = tetra.scenario
    oc = OnlineCalibrator(tetra, fix=["l_post"], sigma_a=sc["sigma_a"], sigma_s=sc["sigma_s"])
    updates = Updates(None, True, oc.names)
    run = OnlineRun(oc, updates, str(path))
    fd = os.open(path, os.O_RDONLY)
    try:
        events = list(run.lines(Lines(fd), lambda: False))
    finally:
        os.close(fd)
    skipped = [e for e in events if isinstance(e, Skipped)]
    assert all(isinstance(s.problem, RowProblem) and s.reason for s in skipped)
    blank = sum(not x.decode("utf-8", "replace").strip() for x in lines)
    assert run.parser.read == 1 + len(lines)
    assert 1 + blank + run.folded + run.already + len(skipped) == run.parser.read
    assert run.folded == len(oc.q) and np.all(np.isfinite(oc.estimate))
