"""Start-up: how long whole commands take, each in a fresh interpreter (issue 17, item 4).

Every case runs as a subprocess of this study (``sys.executable``), ``--repeats`` times,
with ``REDCAL_KERNEL=numpy`` and with the default (``auto``) side by side; the table gives
the medians (and the minimum) of the wall time from start to exit. Where a cache matters
(the URDF chain, the compiled model, the kernel's blocks), the first run starts from an
empty private cache folder (``XDG_CACHE_HOME`` a fresh temporary folder, each repeat) and
the second run from the folder the first one filled. Beside the wall times, the second run's
median CPU time (user + system of the command, to exit): on a shared machine the steadier
figure.

Cases: ``import redcal.estimation.calibrate``; ``redcal --help``; ``redcal calibrate`` of
the shared TIAGo session (37 poses, URDF from example-robot-data, ``--fix auto``) and of the
tetra2dof demo file (a sympy-defined built-in); ``redcal online -`` on a pipe, the whole
stream written at once, timed from start to the first estimate line (``--jsonl``), on the
tetra2dof demo (``l_post`` fixed) and on the TIAGo session (tolerance prior, so that it
estimates from the first pose). One more run of each second-run command under
``python -X importtime`` lists which of the heavy modules (sympy, pandas, scipy.stats,
scipy.linalg, scipy.special, scipy.spatial, gtsam, matplotlib, yourdfpy, symengine) it
imported.

    python -m redcal.studies.startup [--out DIR] [--repeats N] [--quiet]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from redcal.estimation import records

DATA = Path(__file__).resolve().parents[1] / "data"
TIAGO = DATA / "tiago"
TIAGO_CSV = TIAGO / "qualisys_2021-11-30_static_postures.csv"
# the session's columns tiago.toml does not read (other markers, bookkeeping)
TIAGO_IGNORED = (
    *(f"{a}{i}" for i in (2, 3, 4) for a in "xyz"),
    "shipped_row",
    "t_start_robot",
    "t_end_robot",
    "marker_std_mm",
)
TIAGO_READ = (
    "torso_lift_joint",
    *(f"arm_{i}_joint" for i in range(1, 8)),
    "x1",
    "y1",
    "z1",
)
HEAVY = (  # each costs a command 0.1-1 s where imported
    *("sympy", "pandas", "scipy.stats", "scipy.linalg", "scipy.special", "scipy.spatial"),
    *("gtsam", "matplotlib", "yourdfpy", "symengine"),
)
KERNELS = ("numpy", "auto")
REDCAL = (sys.executable, "-m", "redcal.cli")
_IMPORT = "import redcal.estimation.calibrate"


@dataclass(frozen=True)
class Case:
    """One command: its argv, whether a cache makes a second run differ, and the text fed
    on standard input (an online stream: then the time is to the first output line)."""

    name: str
    argv: tuple[str, ...]
    cached: bool = False
    stream: str | None = None


def _tiago_stream() -> str:
    """The TIAGo session as CSV lines with only the columns the model reads."""
    lines = TIAGO_CSV.read_text().splitlines()
    header = lines[0].split(",")
    keep = [header.index(c) for c in TIAGO_READ]
    rows = [",".join(line.split(",")[i] for i in keep) for line in lines if line]
    return "\n".join(rows) + "\n"


def cases(out: Path) -> list[Case]:
    """The commands timed (``out``: where the calibrations write their JSON)."""
    tiago = (
        *REDCAL,
        "calibrate",
        str(TIAGO_CSV),
        "--model",
        str(TIAGO / "tiago.toml"),
        "--fix",
        "auto",
        "--ignore-columns",
        *TIAGO_IGNORED,
        "--json",
        str(out / "tiago.json"),
        "--force",
    )
    tetra = (*REDCAL, "calibrate", str(DATA / "tetra2dof_demo.csv"), "--model", "tetra2dof")
    tetra += ("--fix", "l_post", "--json", str(out / "tetra.json"), "--force")
    online = (*REDCAL, "online", "-", "--jsonl")
    return [
        Case("import redcal.estimation.calibrate", (sys.executable, "-c", _IMPORT)),
        Case("redcal --help", (*REDCAL, "--help")),
        Case("redcal calibrate TIAGo (URDF)", tiago, cached=True),
        Case("redcal calibrate tetra2dof demo", tetra, cached=True),
        Case(
            "redcal online - tetra2dof: first estimate",
            (*online, "--model", "tetra2dof", "--fix", "l_post"),
            cached=True,
            stream=(DATA / "tetra2dof_demo.csv").read_text(),
        ),
        Case(
            "redcal online - TIAGo: first estimate",
            (*online, "--model", str(TIAGO / "tiago.toml"), "--prior", "tolerances"),
            cached=True,
            stream=_tiago_stream(),
        ),
    ]


def _env(kernel: str, cache: Path) -> dict[str, str]:
    env = dict(os.environ, REDCAL_KERNEL=kernel, XDG_CACHE_HOME=str(cache))
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def _children_cpu() -> float:
    """User + system CPU time [s] of this process's waited-for children so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_once(case: Case, env: dict[str, str], importtime: bool = False) -> tuple[float, float, str]:
    """Wall time [s] of one run (to exit, or to the first output line of a stream), its CPU
    time (user + system, to exit: on a shared machine the steadier figure, as other
    processes' load lengthens the wall time but not the command's own work) and its
    standard error; a failed command raises RuntimeError with its message."""
    argv = list(case.argv)
    if importtime:
        argv[1:1] = ["-X", "importtime"]
    with tempfile.TemporaryFile("w+") as errfile:  # a file: stderr never blocks the child
        cpu0 = _children_cpu()
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.PIPE if case.stream is not None else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=errfile,
            env=env,
            text=True,
        )
        first = None
        if case.stream is not None:
            proc.stdin.write(case.stream)  # the whole stream at once: there from the start
            proc.stdin.close()
            proc.stdin = None  # written and closed: communicate() only reads
            if proc.stdout.readline():
                first = time.perf_counter() - t0
        proc.communicate(timeout=600)
        wall = time.perf_counter() - t0
        cpu = _children_cpu() - cpu0
        errfile.seek(0)
        err = errfile.read()
    if proc.returncode != 0 or (case.stream is not None and first is None):
        raise RuntimeError(f"{case.name}: exit {proc.returncode}: {err.strip()[-2000:]}")
    return (wall if first is None else first), cpu, err


def imported(stderr: str) -> list[str]:
    """The heavy modules (HEAVY) that ``-X importtime`` output shows imported."""
    names = set()
    for line in stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip())
    return [h for h in HEAVY if h in names]


def _stats(runs: list[tuple[float, float, str]]) -> dict:
    wall, cpu = [r[0] for r in runs], [r[1] for r in runs]
    return dict(
        median_s=statistics.median(wall),
        min_s=min(wall),
        cpu_median_s=statistics.median(cpu),
        runs=len(runs),
    )


def measure(case: Case, kernel: str, repeats: int, out: Path) -> dict:
    """Median wall times of ``case`` on ``kernel``: first and second run where a cache
    matters (a fresh cache folder per first run), one figure where it does not."""
    row: dict = dict(case=case.name, kernel=kernel)
    with tempfile.TemporaryDirectory(dir=out) as warm:
        warm = Path(warm)
        if case.cached:
            first = []
            for _ in range(repeats):
                with tempfile.TemporaryDirectory(dir=out) as cold:
                    first.append(run_once(case, _env(kernel, Path(cold))))
            row["first"] = _stats(first)
            run_once(case, _env(kernel, warm))  # fill the warm cache
        row["second" if case.cached else "run"] = _stats(
            [run_once(case, _env(kernel, warm)) for _ in range(repeats)]
        )
        row["imports"] = imported(run_once(case, _env(kernel, warm), importtime=True)[2])
    return row


def run(repeats: int = 3, log=print) -> dict:
    """Every case on both kernels; the summary of the study."""
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="redcal-startup-") as tmp:
        out = Path(tmp)
        for case in cases(out):
            for kernel in KERNELS:
                rows.append(measure(case, kernel, repeats, out))
                log(_line(rows[-1]), flush=True)
    return dict(
        study="startup",
        python=sys.version.split()[0],
        cpus=os.cpu_count(),
        repeats=repeats,
        rows=rows,
        total_s=time.perf_counter() - t0,
    )


def _fmt(stats: dict | None) -> str:
    return "" if stats is None else f"{stats['median_s']:.2f} ({stats['min_s']:.2f})"


def _line(r: dict) -> str:
    first = _fmt(r.get("first"))
    second = r.get("second") or r.get("run")
    cpu = f"{second['cpu_median_s']:.2f}"
    return f"{r['case']:<44} {r['kernel']:<7} {first:>13} {_fmt(second):>13} {cpu:>5}  " + " ".join(
        r["imports"]
    )


def table(summary: dict) -> str:
    """The summary as a text table: median (min) wall seconds of the first and second run,
    the second run's median CPU seconds."""
    head = (
        f"{'case':<44} {'kernel':<7} {'first run':>13} {'second run':>13} {'CPU':>5}  "
        "imports (second run)"
    )
    lines = [
        f"start-up, medians (min) over {summary['repeats']} runs [s], "
        f"total {summary['total_s']:.0f} s",
        head,
        "-" * len(head),
    ]
    lines += [_line(r) for r in summary["rows"]]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m redcal.studies.startup",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=None, help="folder for startup.json")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (median)")
    ap.add_argument("--quiet", action="store_true", help="print nothing")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    log = (lambda *a, **k: None) if args.quiet else print
    summary = run(args.repeats, log)
    log(table(summary))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        records.write(args.out / "startup.json", "summary", summary)
        log(f"wrote {args.out / 'startup.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
