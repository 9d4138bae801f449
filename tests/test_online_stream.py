"""Live online calibration through the command line: a stream on a pipe that survives
SIGKILL (state file, resume by pose id, output appended exactly once), garbled lines skipped
and named, --follow on a file written in bursts and stopped by SIGTERM, the first estimate
out before the input ends; and the state file's checks (model, options, format)."""

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from redcal.estimation.io import measurement_frame
from redcal.estimation.mechanisms import get
from redcal.estimation.online import OnlineCalibrator, StateError
from redcal.estimation.simulate import random_settings, simulate
from redcal.estimation.transforms import reading_covariance

K = 90
FIX = ["--fix", "l_post"]


@pytest.fixture(scope="module")
def stream():
    m = get("tetra2dof")
    sc = m.scenario
    S = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
    q = simulate(m, random_settings(m, K, seed=11), m.true_geometry(), S, seed=12)
    frame = measurement_frame(m, q, [f"p{i}" for i in range(K)])
    lines = frame.to_csv(index=False, float_format="%.17g").splitlines(keepends=True)
    return m, S, q, lines  # lines[0] is the header


def start(*args, cwd=None, quiet=False):
    """``redcal online ARGS`` fed through a pipe; ``quiet``: what it prints goes nowhere (a
    long stream's table would fill an unread pipe and block it)."""
    sink = subprocess.DEVNULL if quiet else subprocess.PIPE
    return subprocess.Popen(
        [sys.executable, "-m", "redcal.cli", "online", *map(str, args)],
        stdin=subprocess.PIPE,
        stdout=sink,
        stderr=sink,
        cwd=cwd,
    )


def reference(m, S, q, ids):
    oc = OnlineCalibrator(m, fix=["l_post"], Sigma_as=S)
    for i in range(len(q)):
        oc.update(q[i], [ids[i]])
    return oc.finalize()


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def agree(cov, ref, floor: float = 1.0):
    """Covariances of two runs that took different paths to the same estimate: std to 1e-9
    relative, every entry to 3e-9 of the largest. That is the floor, not slack: two in-process
    runs of the same poses in different batches differ by 2-7e-10 (the Newton solves converge
    to ~3e-9 std of h_apex, whose std is 1e-6 mm, and the correlation matrix's condition
    number is ~6e6)."""
    assert rel(np.sqrt(np.diag(cov)), np.sqrt(np.diag(ref))) < 1e-9 * floor
    assert rel(cov, ref) < 3e-9 * floor


def result_of(path):
    data = json.loads(Path(path).read_text())
    est = np.array([p["estimate"] for p in data["parameters"]])
    return data, est, np.array(data["covariance"])


@pytest.fixture(scope="module")
def uninterrupted(stream):
    m, S, q, lines = stream
    return reference(m, S, q, [f"p{i}" for i in range(K)])


def records(out: Path) -> int:
    """Poses folded in, by the last complete line of a JSON-lines output."""
    done = out.read_text().splitlines(keepends=True) if out.exists() else []
    done = [x for x in done if x.endswith("\n")]
    return json.loads(done[-1])["n"] if done else 0


def check_resumed(r, before, n, ref, js, out, floor: float = 1.0):
    """A resumed run: exit 0, the poses the state had not counted again, final estimate
    and covariance as uninterrupted, every pose once in the output (cut back to the
    state's promise, then appended to)."""
    err = r.stderr.decode()
    assert r.returncode == 0, err
    assert f"{n - before} poses folded in" in err
    data, est, cov = result_of(js)
    assert sorted(data["residuals"]["pose"]) == sorted(ref.pose_ids)
    assert rel(est, ref.g) < 1e-9 * floor
    agree(cov, ref.cov_params().to_numpy(), floor)
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert sum(x["poses"] for x in recs) == n and recs[-1]["n"] == n
    assert all(b["n"] - a["n"] == b["poses"] for a, b in zip(recs, recs[1:], strict=False))


def kill_and_resume(lines, ref, tmp_path, seed, floor: float = 1.0):
    """SIGKILL at a random point (seeded) of a stream on a pipe, restart with the same
    state and the stream from its start: as if uninterrupted (check_resumed)."""
    n = len(lines) - 1
    rng = np.random.default_rng(seed)
    state, out, js = (
        tmp_path / f"s{seed}.npz",
        tmp_path / f"u{seed}.jsonl",
        tmp_path / f"r{seed}.json",
    )
    kill_after = int(rng.integers(5, n - 20))  # poses seen folded in on the output
    p = start("-", *FIX, "--state", state, "--jsonl", "--out", out, quiet=True)
    p.stdin.write("".join(lines[:3]).encode())  # header and two poses: wait for start-up
    p.stdin.flush()
    deadline = time.monotonic() + 60
    while records(out) == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    for line in lines[3:]:
        p.stdin.write(line.encode())
        p.stdin.flush()
        time.sleep(0.002 + 0.006 * rng.random())
        if records(out) >= kill_after:
            break
    while records(out) < kill_after and time.monotonic() < deadline + 60:
        time.sleep(0.01)
    assert records(out) >= kill_after
    p.kill()  # SIGKILL: no handler runs
    p.wait(timeout=60)
    assert p.returncode == -signal.SIGKILL
    assert state.exists()
    before = OnlineCalibrator.read_header(state)["poses"]
    assert 0 < before <= n
    # restart with the whole stream again: the poses in the state are recognised by id
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", "-", *FIX]
        + ["--state", str(state), "--jsonl", "--out", str(out), "--json", str(js)],
        input="".join(lines).encode(),
        capture_output=True,
        timeout=600,
    )
    assert f"{before} already in the state" in r.stderr.decode()
    check_resumed(r, before, n, ref, js, out, floor)


@pytest.mark.parametrize(
    "seed", [1, 2, *(pytest.param(s, marks=pytest.mark.slow) for s in (3, 4, 5))]
)
def test_killed_stream_resumes_to_the_uninterrupted_result(stream, uninterrupted, tmp_path, seed):
    """SIGKILL at a random point (seeded), restart with the same state and the stream from
    its start: every pose counted once, final estimate and covariance as uninterrupted."""
    m, S, q, lines = stream
    kill_and_resume(lines, uninterrupted, tmp_path, seed)


def test_killed_raster_stream_resumes_to_the_uninterrupted_result(tmp_path):
    """As above on a raster-ordered stream (redcal simulate --grid 100 --seed 1, its first
    2000 rows in file order: the poses sweep one row of the grid after another)."""
    from redcal.cli import main

    m = get("tetra2dof")
    sc = m.scenario
    S = reading_covariance(m, sc["sigma_a"], sc["sigma_s"])
    assert main(["simulate", "--grid", "100", "--seed", "1", "--out", str(tmp_path / "g.csv")]) == 0
    lines = (tmp_path / "g.csv").read_text().splitlines(keepends=True)[:2001]
    frame = pd.read_csv(io.StringIO("".join(lines)))
    q = frame[list(m.reading_names)].to_numpy()
    ref = reference(m, S, q, frame["pose"].astype(str).tolist())
    # the raster's correlated parameters (equilibrated condition ~1e10) raise the rounding floor
    # of two paths to one estimate: the information's rounding (eps of its largest entries)
    # moves its weakest direction's variance by up to eps times the condition number. In
    # process, resumed at 10 random poses of these 2000, the std were up to 3.8e-9 apart
    # before the update's solve was compiled and 4.1e-9 after (medians 1.6e-9, 8e-10),
    # against the random stream's 2-7e-10; 6.0e-9 was seen here once in five runs
    kill_and_resume(lines, ref, tmp_path, seed=1, floor=20.0)


def test_first_estimate_before_the_input_ends(stream):
    """A slow feeder: an update with a std is on stdout while the feeder still has lines."""
    m, S, q, lines = stream
    p = start("-", *FIX, "--jsonl")
    os.set_blocking(p.stdout.fileno(), False)
    got, buf = None, b""
    for i, line in enumerate(lines):
        p.stdin.write(line.encode())
        p.stdin.flush()
        wait = time.monotonic() + (60 if i == 1 else 0.03)  # the first pose: start-up
        while time.monotonic() < wait:
            time.sleep(0.01)
            buf += p.stdout.read() or b""
            if buf:
                break
        recs = [json.loads(x) for x in buf.decode().splitlines()]
        if any(r["std"] is not None for r in recs):
            got = i
            break
    p.stdin.close()
    os.set_blocking(p.stdout.fileno(), True)
    p.stdout.read()
    p.stderr.read()
    p.wait(timeout=120)
    assert got is not None and got < K - 10, got  # identified after ~15 poses, well before the end
    assert p.returncode == 0


def _garble(lines, rng):
    """5% of the data lines garbled, each kind at least once; returns (text, bad line numbers)."""
    kinds = ["bytes", "nan", "columns", "unreachable", "inf", "text"]
    data = lines[1:]
    bad_idx = sorted(rng.choice(len(data), size=max(len(kinds), len(data) // 20), replace=False))
    out, bad = [lines[0].encode()], {}
    j = 0
    for i, line in enumerate(data):
        if j < len(bad_idx) and bad_idx[j] == i:
            kind = kinds[j % len(kinds)]
            cells = line.strip().split(",")
            cells[0] = f"x{i}"  # garbled lines carry their own ids
            if kind == "bytes":
                raw = bytes(rng.integers(0, 256, 30, dtype=np.uint8)).replace(b"\n", b"?")
                out.append(raw + b"\n")
            else:
                if kind == "nan":
                    cells[3] = "nan"
                elif kind == "inf":
                    cells[4] = "-inf"
                elif kind == "columns":
                    cells = cells[:-2]
                elif kind == "unreachable":
                    cells[1] = "25.0"  # qx beyond its travel
                elif kind == "text":
                    cells[2] = "12.3.4"
                out.append((",".join(cells) + "\n").encode())
            bad[len(out)] = kind  # line number (header is line 1)
            j += 1
        out.append(line.encode())
    return b"".join(out), bad


def test_garbled_lines_are_skipped_named_and_counted(stream, uninterrupted, tmp_path):
    m, S, q, lines = stream
    text, bad = _garble(lines, np.random.default_rng(5))
    assert len(bad) >= 0.05 * (K + len(bad)) - 1
    js = tmp_path / "r.json"
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", "-", *FIX, "--json", str(js)],
        input=text,
        capture_output=True,
        timeout=300,
    )
    err = r.stderr.decode(errors="replace")
    assert r.returncode == 0, err
    for line in bad:  # every garbled line named with its number, and nothing else skipped
        assert f"line {line}: skipped:" in err, (line, bad[line], err)
    assert err.count("skipped:") == len(bad)
    assert f"{K} poses folded in, {len(bad)} lines skipped" in err
    assert "unreachable" in err and "not a finite number" in err and "fields" in err
    ref = uninterrupted
    data, est, cov = result_of(js)
    assert len(data["residuals"]["pose"]) == K
    assert rel(est, ref.g) < 1e-9
    agree(cov, ref.cov_params().to_numpy())
    # --strict stops at the first bad line, exit 2, naming it
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", "-", *FIX, "--strict"],
        input=text,
        capture_output=True,
        timeout=300,
    )
    first = min(bad)
    assert r.returncode == 2 and f"line {first}:" in r.stderr.decode(errors="replace")
    assert "Traceback" not in r.stderr.decode(errors="replace")


def test_follow_a_file_written_in_bursts_until_sigterm(stream, tmp_path):
    m, S, q, lines = stream
    data, state, out = tmp_path / "live.csv", tmp_path / "live.npz", tmp_path / "u.jsonl"
    data.write_text(lines[0])
    writer = subprocess.Popen(  # another process appends bursts of lines
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "lines = open(sys.argv[2]).read().splitlines(True)[1:]\n"
            "for i in range(0, len(lines), 15):\n"
            "    with open(sys.argv[1], 'a') as f:\n"
            "        f.write(''.join(lines[i:i + 15]))\n"
            "    time.sleep(0.3)\n",
            str(data),
            str(tmp_path / "all.csv"),
        ]
    )
    (tmp_path / "all.csv").write_text("".join(lines))
    p = subprocess.Popen(
        [sys.executable, "-m", "redcal.cli", "online", *FIX]
        + ["--follow", str(data), "--state", str(state), "--jsonl", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 120
    n = 0
    while time.monotonic() < deadline and n < K:
        time.sleep(0.2)
        recs = out.read_text().splitlines() if out.exists() else []
        n = json.loads(recs[-1])["n"] if recs else 0
    assert writer.wait(timeout=60) == 0
    assert n == K  # every burst folded in while the file grew
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    err = err.decode()
    assert p.returncode == 0, err
    assert "stopped by SIGTERM" in err and f"{K} poses folded in" in err
    oc = OnlineCalibrator.load(state, m)
    assert len(oc.q) == K and oc.has("p0") and oc.has(f"p{K - 1}")


def test_state_round_trip_and_refusals(stream, tmp_path):
    m, S, q, lines = stream
    a = OnlineCalibrator(m, fix=["l_post"], Sigma_as=S)
    a.replay(q[:40], [f"p{i}" for i in range(40)])
    a.save(tmp_path / "s.npz")
    b = OnlineCalibrator.load(
        tmp_path / "s.npz", m, expect=OnlineCalibrator(m, fix=["l_post"], Sigma_as=S)
    )
    assert np.allclose(b.estimate, a.estimate, rtol=1e-12) and b.has("p39") and not b.has("p40")
    assert np.allclose(b.covariance(), a.covariance(), rtol=1e-9)
    with pytest.raises(ValueError, match="already folded in"):
        b.update(q[0], ["p0"])
    with pytest.raises(StateError, match="other options.*free"):
        OnlineCalibrator.load(
            tmp_path / "s.npz", m, expect=OnlineCalibrator(m, Sigma_as=S, prior="tolerances")
        )
    with pytest.raises(StateError, match="not of 'planar2r'"):
        OnlineCalibrator.load(tmp_path / "s.npz", get("planar2r"))
    # a newer format, and a file that is not a state at all
    with np.load(tmp_path / "s.npz") as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["header"]))
    header["format_version"] += 1
    arrays["header"] = np.array(json.dumps(header))
    np.savez(tmp_path / "new.npz", **arrays)
    with pytest.raises(StateError, match="newer redcal"):
        OnlineCalibrator.load(tmp_path / "new.npz", m)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(StateError, match="not a redcal online state"):
        OnlineCalibrator.load(tmp_path / "junk.npz", m)
    # the command line: exit 2, one line, no traceback
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", "-", "--state", str(tmp_path / "s.npz")]
        + ["--fix", "l_post", "a_base"],
        input="".join(lines).encode(),
        capture_output=True,
        timeout=120,
    )
    err = r.stderr.decode()
    assert r.returncode == 2 and "other options (free differ" in err and "Traceback" not in err


def test_readme_connecting_a_machine_runs(tmp_path):
    import re

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"## Connecting a machine.*?```sh\n(.*?)```", text, re.S).group(1)
    env = dict(os.environ, PATH=str(Path(sys.executable).parent) + os.pathsep + os.environ["PATH"])
    r = subprocess.run(
        ["bash", "-e", "-o", "pipefail", "-c", block],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    recs = [json.loads(x) for x in (tmp_path / "updates.jsonl").read_text().splitlines()]
    assert recs[-1]["n"] == 25 and recs[-1]["std"] is not None
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["n_poses"] == 25
    assert OnlineCalibrator.read_header(tmp_path / "pipe.npz")["poses"] == 25


def test_an_output_the_state_did_not_write_is_not_touched(stream, tmp_path):
    """Resuming with an --out other than the state's own is a new output: an existing file
    is refused (not cut back, not appended to) unless --force."""
    m, S, q, lines = stream
    a = OnlineCalibrator(m, fix=["l_post"], Sigma_as=S)
    a.replay(q[:30], [f"p{i}" for i in range(30)])
    a.save(tmp_path / "s.npz")  # a state that promised no output
    other = tmp_path / "other.jsonl"
    other.write_text("precious\n")
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", "-", *FIX, "--jsonl"]
        + ["--state", str(tmp_path / "s.npz"), "--out", str(other)],
        input="".join(lines).encode(),
        capture_output=True,
        timeout=120,
    )
    assert r.returncode == 2 and "exists; refusing to overwrite" in r.stderr.decode()
    assert other.read_text() == "precious\n"


def follow(data, state, out, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "redcal.cli", "online", *FIX, "--follow", str(data)]
        + ["--state", str(state), "--jsonl", "--out", str(out), *map(str, extra)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def stderr_until(p, text, timeout=120) -> str:
    """A running process's standard error, read until it holds ``text``."""
    os.set_blocking(p.stderr.fileno(), False)
    buf, deadline = b"", time.monotonic() + timeout
    while text.encode() not in buf and time.monotonic() < deadline:
        buf += p.stderr.read() or b""
        time.sleep(0.05)
    os.set_blocking(p.stderr.fileno(), True)
    return buf.decode()


def wait_for(out, n, timeout=120):
    """Until the output shows n poses folded in; returns how many it shows."""
    deadline = time.monotonic() + timeout
    while records(out) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    return records(out)


@pytest.mark.parametrize("how", ["truncate", "rotate", "recreate"])
def test_follow_reads_a_truncated_rotated_or_recreated_file_from_its_start(
    stream, uninterrupted, tmp_path, how
):
    """Like tail -F: the followed file cut back and written again, another file renamed over
    it (holding five poses already read and the rest), or deleted and written again: said
    on stderr, the new content read from its start, no pose counted twice."""
    m, S, q, lines = stream
    data, state, out, js = (tmp_path / n for n in ("live.csv", "s.npz", "u.jsonl", "r.json"))
    half = K // 2
    data.write_text("".join(lines[: half + 1]))  # the header and the first half
    p = follow(data, state, out, "--json", js, "--idle-timeout", 4)
    assert wait_for(out, half) == half
    early = ""
    if how == "rotate":
        new = tmp_path / "live.new"
        new.write_text(lines[0] + "".join(lines[half - 4 :]))
        os.replace(new, data)
    else:
        if how == "truncate":
            os.truncate(data, 0)
            early = stderr_until(p, "live.csv: truncated")  # seen before it grows again
        else:
            data.unlink()
            early = stderr_until(p, "live.csv: deleted; waiting for it (up to 4 s)")
        data.write_text("".join(lines))
    _, err = p.communicate(timeout=300)
    err = early + err.decode()
    assert p.returncode == 0, err
    notice = {
        "truncate": "live.csv: truncated; reading it again from its start",
        "rotate": "live.csv: replaced by another file (rotated); reading it from its start",
        "recreate": "live.csv: back; reading it from its start",
    }[how]
    assert notice in err and "Traceback" not in err
    assert f"{K} poses folded in" in err and "lines skipped" in err
    overlap = 5 if how == "rotate" else half
    assert f"{overlap} already in the state" in err
    data_, est, cov = result_of(js)
    assert rel(est, uninterrupted.g) < 1e-9
    agree(cov, uninterrupted.cov_params().to_numpy())


def test_follow_a_deleted_file_ends_with_the_state_written(stream, tmp_path):
    m, S, q, lines = stream
    data, state, out, js = (tmp_path / n for n in ("live.csv", "s.npz", "u.jsonl", "r.json"))
    data.write_text("".join(lines[:31]))
    p = follow(data, state, out, "--json", js, "--idle-timeout", 2)
    assert wait_for(out, 30) == 30
    data.unlink()
    _, err = p.communicate(timeout=120)
    err = err.decode()
    assert p.returncode == 0, err
    assert "live.csv: deleted; waiting for it (up to 2 s)" in err
    assert "live.csv: deleted and not back after 2 s of waiting; stopping" in err
    assert "Traceback" not in err and "Errno" not in err
    assert OnlineCalibrator.read_header(state)["poses"] == 30
    assert json.loads(js.read_text())["n_poses"] == 30


@pytest.mark.parametrize("seed", [1, 2])
def test_killed_after_a_rotation_resumes_to_the_uninterrupted_result(
    stream, uninterrupted, tmp_path, seed
):
    """SIGKILL at a random point (seeded) after the followed file was rotated; the run
    started again on the new file, which the writer goes on appending to: as if
    uninterrupted."""
    m, S, q, lines = stream
    rng = np.random.default_rng(seed)
    data, state, out, js = (tmp_path / n for n in ("live.csv", "s.npz", "u.jsonl", "r.json"))
    half = K // 2
    data.write_text("".join(lines[: half + 1]))
    p = follow(data, state, out)  # no idle timeout: runs until killed
    assert wait_for(out, half) == half
    new = tmp_path / "live.new"
    new.write_text(lines[0] + "".join(lines[half - 4 : half + 11]))  # 5 poses again, 10 new
    os.replace(new, data)
    kill_after = int(rng.integers(half + 1, half + 10))
    assert wait_for(out, kill_after) >= kill_after
    p.kill()
    _, err = p.communicate(timeout=60)
    assert p.returncode == -signal.SIGKILL
    assert "live.csv: replaced by another file (rotated)" in err.decode()
    before = OnlineCalibrator.read_header(state)["poses"]
    assert half <= before <= half + 10
    with open(data, "a") as f:  # the writer goes on with the new file
        f.write("".join(lines[half + 11 :]))
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", *FIX, "--follow", str(data)]
        + ["--state", str(state), "--jsonl", "--out", str(out), "--json", str(js)]
        + ["--idle-timeout", "1"],
        capture_output=True,
        timeout=300,
    )
    check_resumed(r, before, K, uninterrupted, js, out)


def test_one_run_per_state(stream, tmp_path):
    """A second run on a state in use exits 2 naming the state and the holder's process id;
    the first one goes on and loses nothing."""
    m, S, q, lines = stream
    state = tmp_path / "s.npz"
    p = start("-", *FIX, "--state", state)
    p.stdin.write("".join(lines[:11]).encode())
    p.stdin.flush()
    lock = tmp_path / "s.npz.lock"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (
        lock.exists() and lock.read_text().strip() == str(p.pid)
    ):
        time.sleep(0.05)
    r = subprocess.run(
        [sys.executable, "-m", "redcal.cli", "online", "-", *FIX, "--state", str(state)],
        input="".join(lines).encode(),
        capture_output=True,
        timeout=120,
    )
    err = r.stderr.decode()
    assert r.returncode == 2 and "Traceback" not in err
    assert f"{state}: in use by another run (process {p.pid}" in err
    _, err = p.communicate("".join(lines[11:]).encode(), timeout=300)
    assert p.returncode == 0, err.decode()
    assert OnlineCalibrator.read_header(state)["poses"] == K and not lock.exists()


def test_a_weighted_stream_gives_the_weighted_batch_fit(stream, tmp_path):
    """The w column online, from a stream: the same estimate and chi-square as calibrate on
    the same rows (not the unweighted fit it gave when w was ignored)."""
    from redcal.cli import main

    m, S, q, lines = stream
    w = np.random.default_rng(3).uniform(0.25, 4.0, len(lines) - 1)
    text = (
        lines[0].rstrip("\n")
        + ",w\n"
        + "".join(line.rstrip("\n") + f",{wk:.6g}\n" for line, wk in zip(lines[1:], w, strict=True))
    )
    data = tmp_path / "w.csv"
    data.write_text(text)
    sig = ["--sigma-a", str(np.sqrt(S[0, 0])), "--sigma-s", str(np.sqrt(S[-1, -1]))]
    p = start("-", *FIX, *sig, "--json", tmp_path / "o.json", cwd=tmp_path)
    _, err = p.communicate(text.encode(), timeout=600)
    assert p.returncode == 0, err.decode()
    assert main(["calibrate", str(data), *FIX, *sig, "--json", str(tmp_path / "b.json")]) == 0
    on, est_on, _ = result_of(tmp_path / "o.json")
    ba, est_ba, _ = result_of(tmp_path / "b.json")
    assert rel(est_on, est_ba) < 1e-9
    assert on["chi2"] == pytest.approx(ba["chi2"], rel=1e-6)
