"""The README tells the truth: its command tables against the argparse of every command and
study, and every fenced code block run as a reader would run it, its quoted output checked.

Conventions for README.md's fenced code blocks (what this test does with each):

- ```python, ```sh, ```bash: run, each in its own fresh folder (Python with ``python -c``,
  shell with ``bash -e -o pipefail``, the ``redcal`` of this environment first on PATH). The
  folder holds what a reader working in a clone of the repository has at hand: the clone's
  ``data/`` folder, plus the files the README's subsection told them to save (below).
- ```text: printed output, not run. It is what the nearest runnable block above it in the same
  subsection prints on standard output, checked line by line: the words exactly (runs of
  spaces are one space), every number to the digits quoted (within one unit of the last
  quoted digit; an integer exactly). A line ``...`` stands for any number of lines, a line
  ending in `` ...`` for the rest of that line.
- ```console: a shell session or output shown for reading, not run; ```toml and any other info
  string: not run.
- An HTML comment on the line right above a fence (invisible in the rendered README) gives
  the test more to know; several are separated by ``;``:
  - ``<!-- test: save as NAME -->``: the block is a file the reader saves; it is written to
    NAME in the folder of every runnable block after it in the same subsection.
  - ``<!-- test: after the block above -->``: the block uses what the runnable block above it
    wrote; it runs after that one, in the same folder.
  - ``<!-- test: needs WHAT -->``: the folder gets what a reader has from outside the README,
    named in SETUPS: ``ur5.urdf`` (example-robot-data's UR5), ``plugin`` (the README's slide
    installed as the plugin of the entry point in the subsection's ```toml block).
  - ``<!-- test: slow -->``: the block takes long; it runs under the ``slow`` marker only.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from importlib import import_module
from pathlib import Path

import pytest

from redcal.cli import build_parser
from redcal.commands.study import STUDIES

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RUN = {"python", "sh", "bash"}
SHOWN = {"text", "console", "toml"}
DIRECTIVES = ("save as ", "after the block above", "needs ", "slow")


# the README's blocks ---------------------------------------------------------------------------
@dataclass
class Block:
    line: int  # of the opening fence, 1-based
    info: str
    code: str
    section: str  # the heading above it
    directives: list[str] = field(default_factory=list)

    @property
    def saves(self) -> str | None:
        return next((d.removeprefix("save as ") for d in self.directives if "save as " in d), None)

    @property
    def runs(self) -> bool:
        return self.info in RUN and self.saves is None

    @property
    def needs(self) -> list[str]:
        return [d.removeprefix("needs ") for d in self.directives if d.startswith("needs ")]


FENCE = re.compile(
    r"^(?:<!-- test: (?P<directives>[^\n]*?) -->\n)?```(?P<info>[^\n`]*)\n(?P<code>.*?)^```[ \t]*$",
    re.S | re.M,
)


def blocks(text: str | None = None) -> list[Block]:
    text = README.read_text() if text is None else text
    # a "# " inside a block is no heading
    prose = FENCE.sub(lambda m: re.sub(r"[^\n]", " ", m[0]), text)
    out = []
    for m in FENCE.finditer(text):
        head = text[: m.start("info")]
        headings = re.findall(r"^#{1,6} (.+)$", prose[: m.start("info")], re.M)
        directives = [d.strip() for d in (m["directives"] or "").split(";") if d.strip()]
        out.append(
            Block(
                line=head.count("\n") + 1,
                info=m["info"].strip(),
                code=m["code"],
                section=headings[-1] if headings else "",
                directives=directives,
            )
        )
    return out


def cases() -> list[list[Block]]:
    """The runnable blocks in chains: a block marked 'after the block above' joins its
    predecessor's chain."""
    chains: list[list[Block]] = []
    for b in blocks():
        if not b.runs:
            continue
        if "after the block above" in b.directives:
            assert chains and chains[-1][-1].section == b.section, (
                f"README.md:{b.line}: 'after the block above' with no runnable block above it in "
                f"'{b.section}'"
            )
            chains[-1].append(b)
        else:
            chains.append([b])
    return chains


def outputs(block: Block) -> list[Block]:
    """The ```text blocks that quote what `block` prints."""
    every = blocks()
    quoted = []
    for b in every:
        if b.info != "text" or b.section != block.section or b.line < block.line:
            continue
        runner = [r for r in every if r.runs and r.section == b.section and r.line < b.line]
        if runner and runner[-1].line == block.line:
            quoted.append(b)
    return quoted


# quoted output against printed output ----------------------------------------------------------
NUMBER = r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?"


def _words(s: str) -> str:
    return r"\s+".join(re.escape(w) for w in re.split(r"\s+", s))


def _unit(quoted: str) -> float:
    """One unit of the last quoted digit (0 for an integer: exact)."""
    mantissa, _, exponent = quoted.lower().partition("e")
    if "." not in mantissa:
        return 0.0 if not exponent else 10.0 ** int(exponent)
    decimals = len(mantissa.split(".")[1])
    return 10.0 ** (int(exponent or 0) - decimals)


def _line(expected: str):
    """(regex of the line's text, the quoted numbers) of one quoted line."""
    rest = expected.rstrip().endswith(" ...")
    body = expected.strip().removesuffix("...").rstrip() if rest else expected.strip()
    numbers = list(re.finditer(NUMBER, body))
    parts, pos = [], 0
    for m in numbers:
        parts += [_words(body[pos : m.start()]), f"({NUMBER})"]
        pos = m.end()
    parts.append(_words(body[pos:]))
    tail = r"\s.*" if rest else ""
    return re.compile(r"\s*" + "".join(parts) + tail + r"\s*$"), [m[0] for m in numbers]


def _match(expected: str, printed: str) -> str | None:
    """None if the printed line says what the quoted line says, else why not."""
    rx, quoted = _line(expected)
    m = rx.match(printed)
    if m is None:
        return "text differs"
    for q, p in zip(quoted, m.groups(), strict=True):
        if abs(float(p) - float(q)) > _unit(q) * (1 + 1e-9) + 1e-300:
            return f"quoted {q}, printed {p}"
    return None


def check_output(quoted: str, printed: str) -> list[str]:
    """The differences between a quoted output and the printed one (empty: it is true)."""
    want = quoted.rstrip("\n").split("\n")
    got = printed.rstrip("\n").split("\n")
    segments: list[list[str]] = [[]]
    for line in want:
        if line.strip() == "...":
            segments.append([])
        else:
            segments[-1].append(line)
    anchored_start, anchored_end = bool(segments[0]), bool(segments[-1])
    segments = [s for s in segments if s]
    problems, at = [], 0
    for i, seg in enumerate(segments):
        first, last = i == 0 and anchored_start, i == len(segments) - 1 and anchored_end
        starts = [0] if first else range(at, len(got) - len(seg) + 1)
        if last:
            starts = [s for s in starts if s == len(got) - len(seg)]
        found, best = None, None
        for s in starts:
            why = [(w, got[s + j], _match(w, got[s + j])) for j, w in enumerate(seg)]
            bad = [x for x in why if x[2]]
            if not bad:
                found = s
                break
            if best is None or len(bad) < len(best):
                best = bad
        if found is None:
            if best is None:
                problems.append(f"printed too few lines for: {seg[0]!r}")
            for w, g, why in best or []:
                problems.append(f"{why}\n    quoted:  {w.strip()}\n    printed: {g.strip()}")
            return problems
        at = found + len(seg)
    return problems


# running a case --------------------------------------------------------------------------------
def _bin() -> Path:
    here = Path(sys.executable).parent
    assert shutil.which("redcal", path=str(here)), f"no redcal executable in {here}"
    return here


def _setup_ur5(folder: Path, section: list[Block]) -> dict:
    from tests.robots import robot_urdf

    shutil.copy(robot_urdf("ur5"), folder / "ur5.urdf")
    return {}


def _setup_plugin(folder: Path, section: list[Block]) -> dict:
    """The README's slide.py as package mymachines, installed as pip would (a dist-info folder
    with the entry points of the subsection's ```toml block), on the path."""
    slide = next(b for b in blocks() if b.saves == "slide.py")
    toml = next(b for b in section if b.info == "toml")
    points = tomllib.loads(toml.code)["project"]["entry-points"]["redcal.mechanisms"]
    package = folder / "site" / "mymachines"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "slide.py").write_text(slide.code)
    info = folder / "site" / "mymachines-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mymachines\nVersion: 0.1\n")
    lines = "".join(f"{k} = {v}\n" for k, v in points.items())
    (info / "entry_points.txt").write_text("[redcal.mechanisms]\n" + lines)
    return {"PYTHONPATH": os.pathsep.join([str(folder / "site"), os.environ.get("PYTHONPATH", "")])}


SETUPS = {"ur5.urdf": _setup_ur5, "plugin": _setup_plugin}


def run_block(
    block: Block, folder: Path, env: dict, before: str = ""
) -> subprocess.CompletedProcess:
    """Run a block in ``folder``; a Python block after the Python blocks ``before`` of its
    chain (a reader continues one session: their names are still defined)."""
    if block.info == "python":
        argv = [sys.executable, "-c", before + block.code]
    else:
        argv = ["bash", "-e", "-o", "pipefail", "-c", block.code]
    return subprocess.run(argv, cwd=folder, env=env, capture_output=True, text=True, timeout=900)


def _case_id(chain: list[Block]) -> str:
    return "README.md:" + "+".join(str(b.line) for b in chain)


def _param(chain: list[Block]):
    slow = any("slow" in b.directives for b in chain)
    return pytest.param(chain, id=_case_id(chain), marks=[pytest.mark.slow] if slow else [])


@pytest.mark.parametrize("chain", [_param(c) for c in cases()])
def test_readme_block_runs_and_prints_what_it_quotes(chain: list[Block], tmp_path: Path):
    section = [b for b in blocks() if b.section == chain[0].section]
    shutil.copytree(ROOT / "data", tmp_path / "data")  # a reader in a clone has data/
    for b in section:
        if b.saves and b.line < chain[0].line:
            (tmp_path / b.saves).write_text(b.code)
    env = dict(os.environ, PATH=str(_bin()) + os.pathsep + os.environ.get("PATH", ""))
    for b in chain:
        for need in b.needs:
            assert need in SETUPS, f"README.md:{b.line}: unknown 'needs {need}'"
            env.update(SETUPS[need](tmp_path, section))
    session = ""
    for b in chain:
        r = run_block(b, tmp_path, env, session if b.info == "python" else "")
        session = session + b.code if b.info == "python" else ""
        assert r.returncode == 0, f"README.md:{b.line} exits {r.returncode}:\n{r.stderr[-3000:]}"
        assert "Traceback" not in r.stderr, f"README.md:{b.line}:\n{r.stderr[-3000:]}"
        for q in outputs(b):
            problems = check_output(q.code, r.stdout)
            assert not problems, (
                f"README.md:{q.line} quotes what README.md:{b.line} does not print:\n"
                + "\n".join(problems)
                + f"\nprinted:\n{r.stdout[-4000:]}"
            )


def test_every_block_is_run_shown_or_saved():
    """No block is silently skipped: every info string and directive is one this test knows,
    and every quoted output has a block that prints it."""
    every = blocks()
    assert every, "no fenced blocks found in README.md"
    for b in every:
        assert b.info in RUN | SHOWN, f"README.md:{b.line}: fence info '{b.info}' is not known"
        for d in b.directives:
            assert d.startswith(DIRECTIVES), f"README.md:{b.line}: unknown directive '{d}'"
    for q in (b for b in every if b.info == "text"):
        assert any(q in outputs(r) for r in every if r.runs), (
            f"README.md:{q.line}: quoted output with no runnable block above it in '{q.section}'"
        )
    ran = [b for chain in cases() for b in chain]
    assert len(ran) >= 10  # the README's examples, not an empty match


def test_readme_has_no_conflict_markers():
    bad = [
        i
        for i, line in enumerate(README.read_text().splitlines(), 1)
        if re.match(r"(<{7}|>{7})( |$)|={7}$", line)
    ]
    assert not bad, f"merge-conflict markers on README.md lines {bad}"


# the quoted-output check itself ---------------------------------------------------------------
def test_output_check_takes_the_quoted_digits_and_no_more():
    printed = "head\nchi2 42.334 on 65 dof, a = -1.2916e-02\nrank 10\ntail"
    assert check_output("...\nchi2 42.33 on 65 dof, a = -1.292e-02\n...", printed) == []
    assert check_output("...\nchi2   42.33 on 65 ...\nrank 10\ntail", printed) == []
    assert check_output("...\nchi2 42.32 on 65 dof, a = -1.292e-02\n...", printed)
    assert check_output("...\nchi2 42.33 on 65 dof, a = -1.294e-02\n...", printed)
    assert check_output("...\nrank 11\n...", printed)
    assert check_output("...\nchi2 42.33 on 66 ...\n...", printed)
    assert check_output("head\nrank 10", printed)  # not the end without a trailing ...
    assert check_output("chi2 42.33 ...\n...", printed)  # not the start without a leading ...
    assert check_output("...\nranks 10\n...", printed)


# the command tables against argparse ----------------------------------------------------------
def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def long_flags(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {
        s: a
        for a in parser._actions
        for s in a.option_strings
        if s.startswith("--") and s != "--help"
    }


FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


def cells(row: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]


def table(header: str) -> list[list[str]]:
    """The rows of the README table whose header row starts with `header`."""
    text = README.read_text()
    start = text.index(header)
    rows = []
    for line in text[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        rows.append(cells(line))
    return rows


def command_rows() -> dict[str, list[str]]:
    rows = {}
    for row in table("| command | what it does |"):
        usage = re.fullmatch(r"`redcal (\S+)(.*)`", row[0])
        assert usage, f"command table: the first cell '{row[0]}' is not `redcal COMMAND ...`"
        assert usage[1] not in rows, f"command table: '{usage[1]}' twice"
        rows[usage[1]] = row
    return rows


def _spans_per_command(cell: str, own: str, commands) -> list[tuple[str, str]]:
    """The code spans of a cell, each with the command whose flags it names: a span that
    starts with a command name (`simulate --poses`) names that one's."""
    out = []
    for span in re.findall(r"`([^`]*)`", cell):
        words = span.removeprefix("redcal ").split()
        out.append((words[0] if words and words[0] in commands else own, span))
    return out


def test_command_table_names_every_command():
    assert set(command_rows()) == set(subparsers())


def test_command_table_flags_are_the_commands_flags():
    """Every flag in a command's usage cell exists and every flag of its parser is there;
    every flag the row's description names exists; a listed set of values is the choices."""
    parsers = subparsers()
    problems = []
    for name, row in command_rows().items():
        flags = long_flags(parsers[name])
        usage = row[0]
        documented = set(FLAG.findall(usage))
        for f in sorted(documented - set(flags)):
            problems.append(f"{name}: the table documents {f}, which the command does not have")
        for f in sorted(set(flags) - documented):
            problems.append(f"{name}: {f} is not in the table's usage cell")
        for f, values in re.findall(r"(--[\w-]+) ([\w.]+(?:\\\|[\w.]+)+)", usage):
            choices = flags[f].choices if f in flags else None
            if choices is not None and set(values.split("\\|")) != {str(c) for c in choices}:
                problems.append(f"{name} {f}: the table lists {values}, the choices are {choices}")
        for command, span in _spans_per_command(row[1], name, parsers):
            for f in FLAG.findall(span):
                if f not in long_flags(parsers[command]):
                    problems.append(f"{name}'s description names `{span}`: {command} has no {f}")
    assert not problems, "\n".join(problems)


def test_readme_prose_names_only_flags_that_exist(monkeypatch):
    """`redcal COMMAND --flag ...` anywhere in the README's prose names a flag of COMMAND
    (of the study, for `redcal study NAME --flag`)."""
    parsers = subparsers()
    text = re.sub(r"^```.*?^```", "", README.read_text(), flags=re.S | re.M)  # blocks run
    problems = []
    for span in re.findall(r"`redcal ([a-z]+)([^`]*)`", text):
        command, rest = span
        if command not in parsers:
            problems.append(f"`redcal {command}{rest}`: no command {command}")
            continue
        flags = long_flags(parsers[command])
        if command == "study":
            name = rest.split()[0] if rest.split() else ""
            if name not in STUDIES:
                continue  # `redcal study NAME`: no study named
            command, flags = f"study {name}", long_flags(study_parser(name, monkeypatch))
        problems += [
            f"`redcal {command}{rest}`: {command} has no {f}"
            for f in FLAG.findall(rest)
            if f not in flags
        ]
    assert not problems, "\n".join(problems)


def test_model_flag_is_on_the_commands_the_readme_says():
    said = re.search(r"`--model` \(on (.*?);", README.read_text(), re.S)
    assert said, "README: the sentence saying which commands take --model is gone"
    named = set(re.findall(r"`(\w+)`", said[1]))
    having = {name for name, p in subparsers().items() if "--model" in long_flags(p)}
    assert named == having


def test_every_command_has_help_with_an_example_and_there_is_a_version():
    for name, p in subparsers().items():
        assert p.epilog and "example:" in p.epilog, f"redcal {name} --help has no example"
    assert "--version" in long_flags(build_parser())


class _Parsed(SystemExit):  # not an error: a signal out of main(), past its except clauses
    """Raised in place of parsing: carries a study's parser out of its main()."""


def study_parser(name: str, monkeypatch) -> argparse.ArgumentParser:
    """The argument parser a study's main() builds, without running the study."""

    def capture(self, *args, **kwargs):
        raise _Parsed(self)

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", capture)
        m.setattr(argparse.ArgumentParser, "parse_known_args", capture)
        with pytest.raises(_Parsed) as got:
            import_module(f"redcal.studies.{name}").main([])
    return got.value.args[0]


def test_studies_table_flags_are_the_studies_flags(monkeypatch):
    rows = {re.fullmatch(r"`(\w+)`", r[0])[1]: r for r in table("| study | what it measures |")}
    assert set(rows) == set(STUDIES)
    study_row = command_rows()["study"]
    assert set(re.findall(r"`(\w+)`", study_row[1].split(";")[0])) == set(STUDIES)
    problems = []
    for name, row in rows.items():
        flags = long_flags(study_parser(name, monkeypatch))
        documented = set(FLAG.findall(row[2]))
        for f in sorted(documented - set(flags)):
            problems.append(f"study {name}: the table documents {f}, which it does not have")
        for f in sorted(set(flags) - documented):
            problems.append(f"study {name}: {f} is not in the table's flags cell")
        for f in FLAG.findall(row[1]):
            if f not in flags:
                problems.append(f"study {name}: its description names {f}, which it lacks")
    assert not problems, "\n".join(problems)
