"""hexapod: the default 6-6 Gough-Stewart platform (``redcal.estimation.hexapod.DEFAULT``),
built by the same code as a ``kind = "hexapod"`` model file."""

from pathlib import Path

from redcal.estimation.hexapod import DEFAULT, from_config
from redcal.estimation.mechanism import Mechanism


def build() -> Mechanism:
    return from_config(DEFAULT, Path(__file__))
