"""Packaging: the distribution installs one import name, ``redcal``, and its parts run as
``python -m redcal.…``."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_has_the_single_top_level_name_redcal(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("redcal-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"redcal"}
    for module in ("estimation/calibrate.py", "studies/paper.py", "reports/html.py", "cli.py"):
        assert f"redcal/{module}" in names


def test_studies_run_as_redcal_modules():
    out = subprocess.run(
        [sys.executable, "-m", "redcal.studies.paper", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "python -m redcal.studies.paper" in out.stdout


def test_no_generic_top_level_modules_importable():
    """``estimation``, ``studies`` and ``reports`` are not importable on their own."""
    code = (
        "import importlib.util, sys; sys.path = [p for p in sys.path if p not in ('', '.')]; "
        "print([m for m in ('estimation', 'studies', 'reports') "
        "if importlib.util.find_spec(m) is not None])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd="/", timeout=60
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
