"""A PNG screenshot of a report page in headless Chromium (when it is installed).

python -m redcal.reports.screenshot REPORT.html OUT.png [--width 1200] [--height 2400]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
)  # fmt: skip


def chromium() -> str | None:
    """The Chromium executable, or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(html: Path, png: Path, width: int = 1200, height: int = 2400) -> None:
    """Render ``html`` offline and write the top ``width`` x ``height`` pixels to ``png``."""
    exe = chromium()
    if exe is None:
        raise FileNotFoundError(
            "screenshots need Chromium, which is not on this machine: apt-get install chromium"
        )
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [exe, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={Path(png).resolve()}",
             f"--window-size={width},{height}", Path(html).resolve().as_uri()],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
    if not Path(png).exists():
        raise RuntimeError(f"chromium wrote no screenshot of {html}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m redcal.reports.screenshot", description=__doc__)
    ap.add_argument("html", type=Path)
    ap.add_argument("png", type=Path)
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--height", type=int, default=2400)
    ap.add_argument("--force", action="store_true", help="overwrite an existing OUT.png")
    args = ap.parse_args(argv)
    problem = (
        f"{args.html}: no such file"
        if not args.html.is_file()
        else f"{args.png}: exists; refusing to overwrite it (--force to replace it)"
        if args.png.exists() and not args.force
        else None
    )
    try:
        if problem:
            raise FileNotFoundError(problem)
        screenshot(args.html, args.png, args.width, args.height)
    except (FileNotFoundError, RuntimeError, subprocess.SubprocessError) as exc:
        print(f"redcal.reports.screenshot: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
