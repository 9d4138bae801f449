"""Run a README section's worked example: its Python block, then each ``$ redcal ...`` line of
its console block, checking that every output line the README shows (all but ``...``) is
printed, by the rule of tests/test_readme.py: the words exactly, every number to the digits
quoted, a line ending in `` ...`` for the rest of that line."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def section(title: str) -> str:
    """The README's text from the heading ``### title`` to the next heading."""
    return re.search(rf"### {re.escape(title)}\n(.*?)\n##+ ", README.read_text(), re.S).group(1)


def run_worked_example(title: str, capsys, monkeypatch, tmp_path) -> None:
    import warnings

    from redcal.cli import main

    from .test_readme import _match  # the README's quoted-line rule (numbers to the digits quoted)

    text = section(title)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    python = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    exec(compile(python, "README.md", "exec"), {})  # the project's own README, not data
    console = re.search(r"```console\n(.*?)```", text, re.S).group(1)
    commands = re.split(r"^\$ ", console, flags=re.M)[1:]
    assert commands, f"no commands in the README section {title!r}"
    for command in commands:
        line, *shown = command.rstrip("\n").split("\n")
        argv = shlex.split(line)
        assert argv[0] == "redcal", line
        code = main(argv[1:])
        out, err = capsys.readouterr()
        assert code == 0, (line, err)
        printed = (out + err).splitlines()
        missing = [s for s in shown if s != "..." and all(_match(s, p) for p in printed)]
        assert not missing, (line, missing)
