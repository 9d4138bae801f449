"""docs/ARCHITECTURE.md says where things are: every module file of the package's folders is
named there, and the README links to it."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ARCHITECTURE.md"
FOLDERS = ("estimation", "redcal", "studies", "reports")


def modules() -> list[str]:
    """Every .py file under the package folders, as a path relative to the repository."""
    return sorted(
        p.relative_to(ROOT).as_posix()
        for folder in FOLDERS
        for p in (ROOT / folder).rglob("*.py")
        if "__pycache__" not in p.parts
    )


def named(path: str, text: str) -> bool:
    """The doc names a module by its path (`estimation/io.py`) or, inside a subpackage, by its
    file name on the line (list item) that names the subpackage's folder (`estimation/urdf/`)."""
    if f"`{path}`" in text:
        return True
    folder, _, name = path.rpartition("/")
    items = re.split(r"\n(?=- |\S)", text)  # a list item with its continuation lines
    return any(f"`{folder}/`" in item and f"`{name}`" in item for item in items)


def test_every_module_is_named_in_the_architecture_document():
    text = DOC.read_text()
    found = modules()
    assert len(found) > 40  # the package's folders, not an empty glob
    missing = [m for m in found if not named(m, text)]
    assert not missing, f"docs/ARCHITECTURE.md does not name: {', '.join(missing)}"


def test_naming_rule_needs_the_name():
    text = "- `estimation/urdf/` — chains: `chain.py` (the chain),\n  `export.py` (the URDF).\n"
    assert named("estimation/urdf/export.py", text)
    assert not named("estimation/urdf/model.py", text)
    assert not named("estimation/io.py", text)
    assert named("estimation/io.py", text + "- `estimation/io.py` — files.\n")


def test_readme_links_the_architecture_document():
    assert "](docs/ARCHITECTURE.md)" in (ROOT / "README.md").read_text()


def test_every_module_the_document_names_exists():
    """The other way round: no module named in the document is gone or misspelt."""
    text = DOC.read_text()
    paths = set(re.findall(r"`((?:estimation|redcal|studies|reports)/[\w/]+\.py)`", text))
    for item in re.split(r"\n(?=- |\S)", text):
        for folder in re.findall(r"`((?:estimation|redcal|studies|reports)/[\w/]+)/`", item):
            paths |= {f"{folder}/{n}" for n in re.findall(r"`(\w+\.py)`", item)}
    assert len(paths) > 40
    gone = sorted(p for p in paths if not (ROOT / p).is_file())
    assert not gone, f"docs/ARCHITECTURE.md names modules that do not exist: {', '.join(gone)}"
