"""A PNG screenshot of a report page in headless Chromium (when it is installed).

python -m redcal.reports.screenshot REPORT.html OUT.png [--width 1200] [--height 2400]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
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
        raise FileNotFoundError("no chromium on this machine (apt-get install chromium)")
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
    args = ap.parse_args(argv)
    screenshot(args.html, args.png, args.width, args.height)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
