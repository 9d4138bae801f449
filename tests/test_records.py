"""Versioned JSON records (estimation.records) and the command line's exit status per error
family (in-process, through the same main() as the console script)."""

import json
import warnings
from pathlib import Path

import pytest
from redcal.estimation import errors, records
from redcal.estimation.errors import (
    CalibrationError,
    InputError,
    RankDeficientError,
    RecordError,
    RedcalWarning,
)

from redcal.cli import _flags, main

DATA = Path(__file__).resolve().parents[1] / "data"


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Every JSON file the commands write, from one small tetra2dof data set."""
    d = tmp_path_factory.mktemp("records")
    assert main(["simulate", "--grid", "5", "--seed", "3", "--out", str(d / "cal.csv")]) == 0
    assert main(["simulate", "--grid", "4", "--seed", "4", "--out", str(d / "held.csv")]) == 0
    fix = ["--fix", "l_post"]
    for argv in (
        ["calibrate", d / "cal.csv", *fix, "--json", d / "result.json"],
        ["identify", "--grid", "5", *fix, "--json", d / "identify.json"],
        [
            "design",
            "--n",
            "8",
            "--grid",
            "5",
            *fix,
            "--out",
            d / "p.csv",
            "--json",
            d / "design.json",
        ],
        ["validate", d / "result.json", d / "held.csv", "--json", d / "validation.json"],
        ["compare", d / "cal.csv", "--sets", "base", "--json", d / "comparison.json"],
        ["online", d / "cal.csv", *fix, "--jsonl", "--out", d / "updates.jsonl"],
    ):
        assert main([str(a) for a in argv]) == 0, argv
    return d


@pytest.mark.parametrize(
    "name,kind",
    [
        ("result.json", "result"),
        ("identify.json", "identify"),
        ("design.json", "design"),
        ("validation.json", "validation"),
        ("comparison.json", "comparison"),
    ],
)
def test_every_json_output_names_its_kind_and_version(files, name, kind):
    data = json.loads((files / name).read_text())
    assert data["format"] == f"redcal.{kind}"
    assert data["format_version"] == records.KINDS[kind].version
    assert records.read(files / name, kind) == data


def test_every_online_update_line_is_a_record(files):
    lines = (files / "updates.jsonl").read_text().splitlines()
    assert len(lines) == 25
    for line in lines:
        rec = records.parse(json.loads(line), "update", "updates.jsonl")
        assert rec["format"] == "redcal.update" and "estimate" in rec


def test_dump_keeps_the_payload_keys():
    payload = {"model": "tetra2dof", "rmse": 1.5, "format": "redcal.result"}
    rec = records.dump("validation", payload)
    assert list(rec)[:2] == ["format", "format_version"]
    assert (
        rec["format"] == "redcal.validation" and rec["rmse"] == 1.5 and rec["model"] == "tetra2dof"
    )
    assert set(rec) == {"format", "format_version", "model", "rmse"}


def test_a_comparison_given_to_validate_is_refused_naming_file_and_kind(files, capsys):
    code, _, err = run(capsys, "validate", files / "comparison.json", files / "held.csv")
    assert code == 2 and "Traceback" not in err
    assert f"{files / 'comparison.json'}: this is a model comparison" in err
    assert "not a calibration result" in err and "KeyError" not in err


def test_wrong_kinds_for_report_and_geometry(files, capsys):
    code, _, err = run(capsys, "report", "--identify", files / "design.json", "--out", files / "r")
    assert code == 2 and "this is a pose design" in err and "report --design" in err
    code, _, err = run(capsys, "calibrate", files / "cal.csv", "--geometry", files / "design.json")
    assert code == 2 and "not a geometry or a calibration result" in err


def test_a_newer_format_version_is_refused(files, tmp_path, capsys):
    data = json.loads((files / "result.json").read_text())
    data["format_version"] = 99
    newer = tmp_path / "newer.json"
    newer.write_text(json.dumps(data))
    code, _, err = run(capsys, "validate", newer, files / "held.csv")
    assert code == 2 and f"{newer}: a calibration result of format version 99" in err
    assert "newer redcal" in err
    with pytest.raises(RecordError, match="format version 99"):
        records.read(newer, "result")


@pytest.mark.parametrize(
    "fmt,message",
    [("redcal.hologram", "kind 'hologram' that this redcal does not know"), (3, "not a redcal")],
)
def test_unknown_formats_are_refused(tmp_path, fmt, message):
    path = tmp_path / "x.json"
    path.write_text(json.dumps({"format": fmt, "format_version": 1}))
    with pytest.raises(RecordError, match=message):
        records.read(path, "result")
    path.write_text(json.dumps({"format": "redcal.result", "format_version": "1"}))
    with pytest.raises(RecordError, match="format_version must be a positive integer"):
        records.read(path, "result")


def test_a_file_without_format_still_loads(files, tmp_path, capsys):
    data = json.loads((files / "result.json").read_text())
    del data["format"], data["format_version"]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(data))
    code, _, err = run(capsys, "validate", old, files / "held.csv", "--json", tmp_path / "v.json")
    assert code == 0, err
    assert json.loads((tmp_path / "v.json").read_text())["format"] == "redcal.validation"
    # the shipped truth geometry predates versioned records
    truth = DATA / "tetra2dof_demo_truth.json"
    assert "format" not in json.loads(truth.read_text())
    code, out, err = run(
        capsys, "calibrate", files / "cal.csv", "--fix", "l_post", "--truth", truth
    )
    assert code == 0, err


# exit status per error family --------------------------------------------------------------
def _patch(monkeypatch, exc):
    def boom(args):
        raise exc

    monkeypatch.setattr("redcal.commands.validate.run", boom)


def test_an_internal_bug_exits_3_with_a_traceback(monkeypatch, capsys, tmp_path):
    _patch(monkeypatch, ZeroDivisionError("division by zero"))
    code, _, err = run(capsys, "validate", tmp_path / "r.json", tmp_path / "h.csv")
    assert code == 3
    first = err.splitlines()[0]
    assert first.startswith("redcal validate: error: this is a bug in redcal: ZeroDivisionError")
    assert "Traceback (most recent call last)" in err


def test_a_bare_key_error_is_a_bug_not_bad_input(monkeypatch, capsys, tmp_path):
    _patch(monkeypatch, KeyError("parameters"))
    code, _, err = run(capsys, "validate", tmp_path / "r.json", tmp_path / "h.csv")
    assert code == 3 and "this is a bug in redcal: KeyError" in err


def test_a_calibration_error_exits_1_in_flag_spelling(monkeypatch, capsys, tmp_path):
    exc = RankDeficientError(
        f"not identifiable; fix l_post and h_apex ({errors.fix_hint(['l_post', 'h_apex'])}, or "
        'fix="auto") or give a prior (prior="tolerances").',
        dependent=["l_post", "h_apex"],
    )
    assert exc.dependent == ["l_post", "h_apex"] and isinstance(exc, CalibrationError)
    monkeypatch.setattr("redcal.commands.calibrate.run", lambda args: (_ for _ in ()).throw(exc))
    code, _, err = run(capsys, "calibrate", tmp_path / "m.csv")
    assert code == 1 and "Traceback" not in err
    assert "calibration failed: not identifiable" in err
    assert "(--fix l_post --fix h_apex, or --fix auto) or give a prior (--prior tolerances)" in err


def test_input_errors_exit_2(monkeypatch, capsys, tmp_path):
    _patch(monkeypatch, InputError("x.csv: row 3, column 'qy': bad"))
    code, _, err = run(capsys, "validate", tmp_path / "r.json", tmp_path / "h.csv")
    assert code == 2 and err == "redcal validate: error: x.csv: row 3, column 'qy': bad\n"


def test_flags_rewrites_only_the_commands_options():
    flags = frozenset({"--fix", "--prior", "--grid", "--replicate"})
    msg = 'fix=["a", "b"]; prior="tolerances"; a smaller grid=; replicate=True; sigma_a=; n=5'
    assert _flags(msg, flags) == (
        "--fix a --fix b; --prior tolerances; a smaller --grid; --replicate; sigma_a=; n=5"
    )
    assert _flags("fix=['a']", flags) == "--fix a"
    assert _flags('fix="auto" leaves no free parameter', frozenset()) == (
        'fix="auto" leaves no free parameter'
    )


def test_library_rank_deficiency_speaks_python(tetra):
    import numpy as np
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.simulate import grid, simulate
    from redcal.estimation.transforms import reading_covariance

    S = reading_covariance(tetra, 5e-5, 2e-5)
    q = simulate(tetra, grid(tetra, 5), tetra.true_geometry(), S, seed=1)
    with pytest.raises(RankDeficientError) as err:
        Calibrator(tetra, Sigma_as=S).fit(q)
    msg = str(err.value)
    assert errors.fix_hint(err.value.dependent) in msg and "--" not in msg
    assert 'prior="tolerances"' in msg and np.isin("l_post", err.value.dependent)


def test_excluded_poses_warn_with_their_own_class(tetra):
    from redcal.estimation.calibrate import Calibrator
    from redcal.estimation.simulate import grid, simulate
    from redcal.estimation.transforms import reading_covariance

    S = reading_covariance(tetra, 5e-5, 2e-5)
    q = simulate(tetra, grid(tetra, 5), tetra.true_geometry(), S, seed=15)
    q[7, 2:] += [400.0, -300.0, 900.0]  # a pose whose transforms cannot converge
    with pytest.warns(errors.ExcludedPosesWarning, match="excluded"):
        Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", RedcalWarning)  # one filter silences redcal's warnings
        assert Calibrator(tetra, fix=["l_post"], Sigma_as=S).fit(q).excluded == ["7"]


def test_warning_classes_are_one_family():
    for cls in (
        errors.ExcludedPosesWarning,
        errors.ConvergenceWarning,
        errors.NonlinearityWarning,
        errors.NoiseEstimateWarning,
    ):
        assert issubclass(cls, RedcalWarning) and issubclass(cls, UserWarning)
