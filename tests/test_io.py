"""Data I/O: the measurement loader validates everything and never crashes on damaged
files (fuzzed with hypothesis); Parquet and geometry files round-trip."""

import json
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from redcal.estimation.io import (
    InputError,
    geometry_dict,
    measurement_frame,
    read_geometry,
    read_measurements,
    write_json,
    write_table,
)
from redcal.estimation.mechanisms import get

from .conftest import scenario

GOOD = "pose,qx,qy,sx,sy,sz,t\n" + "".join(
    f"p{i},{1.5 + i},{2.5 + i},{0.1 * i},{-0.1 * i},{140 - 0.01 * i},{i}\n" for i in range(6)
)


def _mutate(text: str, data) -> bytes:
    raw = bytearray(text.encode())
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["delete", "insert", "replace", "truncate", "dup_line"]))
        i = data.draw(st.integers(0, max(len(raw) - 1, 0)))
        if op == "delete" and raw:
            del raw[i]
        elif op == "insert":
            raw[i:i] = data.draw(
                st.sampled_from(
                    [b",", b"\n", b'"', b"nan", b"inf", b"x", b"\x00", b"\xff", b";", b" "]
                )
            )
        elif op == "replace" and raw:
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "truncate":
            raw = raw[:i]
        elif op == "dup_line":
            lines = bytes(raw).split(b"\n")
            j = data.draw(st.integers(0, len(lines) - 1))
            lines.insert(j, lines[j])
            raw = bytearray(b"\n".join(lines))
    return bytes(raw)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_damaged_files_never_crash(tmp_path, data):
    model = get("tetra2dof")
    path = tmp_path / "fuzz.csv"
    path.write_bytes(_mutate(GOOD, data))
    try:
        meas = read_measurements(path, model)
    except InputError as exc:
        assert str(path) in str(exc)
    else:
        assert (
            meas.q.shape[1] == 5
            and np.all(np.isfinite(meas.q))
            and len(set(meas.pose)) == len(meas.pose)
        )


def test_valid_file_and_parquet_round_trip(tmp_path):
    m = get("tetra2dof")
    (tmp_path / "m.csv").write_text(GOOD)
    a = read_measurements(tmp_path / "m.csv", m)
    assert a.q.shape == (6, 5) and a.pose.tolist()[0] == "p0" and a.t.tolist() == list(range(6))
    write_table(measurement_frame(m, a.q, a.pose, a.t), tmp_path / "m.parquet")
    b = read_measurements(tmp_path / "m.parquet", m)
    assert np.array_equal(a.q, b.q) and a.pose.tolist() == b.pose.tolist()


def test_geometry_round_trip_and_errors(tmp_path):
    m = get("tetra2dof")
    g, *_ = scenario(m)
    write_json(geometry_dict(m, g), tmp_path / "g.json")
    assert np.array_equal(read_geometry(tmp_path / "g.json", m), g)
    for bad, msg in (
        ("{not json", "not valid JSON"),
        (json.dumps({"model": "planar2r", "parameters": {}}), "geometry of model 'planar2r'"),
        (json.dumps({"parameters": {"l_pots": 1.0}}), "unknown parameter 'l_pots'"),
        (json.dumps({"parameters": {"l_post": None}}), "is not a finite number"),
        (json.dumps([1, 2]), "expected a JSON object"),
    ):
        (tmp_path / "b.json").write_text(bad)
        with pytest.raises(InputError, match=msg):
            read_geometry(tmp_path / "b.json", m)


def test_shipped_demo_data_is_what_the_code_simulates():
    """The shipped demo data equal a fresh simulation to 1e-12 relative: far below the
    noise (2e-5 mm on 100 mm, 2e-7 relative) so a real change of the model, the seed or the
    noise is caught, but not bit for bit: another CPU or numpy rounds the last few ulps
    differently (4.9e-15 mm measured on one)."""
    from redcal.studies.paper import DATA, run_experiment

    m = get("tetra2dof")
    shipped = read_measurements(DATA / "tetra2dof_demo.csv", m)
    exp = run_experiment()
    scale = np.abs(exp.q).max()
    np.testing.assert_allclose(shipped.q, exp.q, rtol=1e-12, atol=1e-12 * scale)
    np.testing.assert_allclose(
        read_geometry(DATA / "tetra2dof_demo_truth.json", m), m.true_geometry(), rtol=1e-15
    )
    sigma = m.scenario["sigma_s"]
    assert np.abs(shipped.q - exp.q).max() < 1e-6 * sigma  # the noise draw itself is the same


def test_result_round_trip(tmp_path):
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.io import read_result
    from redcal.estimation.simulate import simulate

    m = get("tetra2dof")
    g, S, q_a, _ = scenario(m)
    fit = Calibrator(m, fix=["l_post"], Sigma_as=S, robust="huber").fit(
        simulate(m, q_a, g, S, seed=3)
    )
    write_json(fit.to_dict(), tmp_path / "r.json")
    back = read_result(tmp_path / "r.json")
    assert np.array_equal(back.g, fit.g) and back.names == fit.names
    assert np.allclose(back.covariance, fit.covariance, rtol=1e-6, atol=0)  # inverted twice
    assert back.chi2 == pytest.approx(fit.chi2, rel=1e-12) and back.dof == fit.dof
    assert back.summary() == fit.summary()
    assert np.allclose(
        read_geometry(tmp_path / "r.json", m), fit.g, rtol=1e-15, atol=0
    )  # JSON round trip
    (tmp_path / "x.json").write_text(json.dumps({"model": "tetra2dof", "parameters": []}))
    with pytest.raises(InputError, match="not a calibration result"):
        read_result(tmp_path / "x.json")


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_honour_the_umask(tmp_path, mask, mode):
    """Results are written as any file the user writes: the umask decides who can read them."""
    from redcal.estimation.io import write_json

    old = os.umask(mask)
    try:
        write_json({"a": 1}, tmp_path / "r.json")
    finally:
        os.umask(old)
    assert (tmp_path / "r.json").stat().st_mode & 0o777 == mode
