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


def _imports(path: Path) -> set[str]:
    """The redcal modules a source file imports, at any depth (lazy imports count too)."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("redcal"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("redcal"))
    return out


def test_library_layering_is_one_way():
    """No import circle inside redcal.estimation, and the library never imports the studies,
    the reports or the command line."""
    folder = ROOT / "estimation"
    modules = {
        "redcal.estimation." + ".".join(p.relative_to(folder).with_suffix("").parts): p
        for p in folder.rglob("*.py")
    }
    modules = {k.removesuffix(".__init__"): v for k, v in modules.items()}
    graph = {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}
    for m, p in modules.items():
        upward = {i for i in _imports(p) if i.split(".")[1] in ("studies", "reports", "commands")}
        assert not upward, f"{m} imports {upward}"
        assert "redcal.cli" not in _imports(p)

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    # the package root is allowed to be imported by its members (the registry of built-in
    # mechanisms no longer: the model-file helpers live in config, not in models)
    roots = {"redcal.estimation"}
    circles = [m for m in graph if m not in roots and m in reach(m) - roots]
    assert not circles, f"import circles through {circles}"


def test_every_package_folder_is_listed_for_the_wheel():
    """pyproject's explicit ``packages`` list names every folder with an ``__init__.py``
    (a sub-package left out would be missing from the wheel, not from an editable install)."""
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(tool["packages"])
    for name, folder in tool["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            assert ".".join((name, *parts)) in listed, f"{init.parent} is not in packages"
