"""Start-up: importing the calibrator leaves the heavy libraries a command may never need
unimported (checked in a fresh interpreter, since the test process has them all)."""

import json
import subprocess
import sys

LAZY = ("scipy.stats", "pandas", "matplotlib", "sympy", "yourdfpy")


def test_import_calibrate_leaves_heavy_libraries_unimported():
    code = (
        "import json, sys; import redcal.estimation.calibrate; "
        f"print(json.dumps([m for m in {list(LAZY)!r} if m in sys.modules]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == []
