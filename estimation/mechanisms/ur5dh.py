"""ur5dh: the UR5 from its standard Denavit-Hartenberg table (``redcal.estimation.dh.DEFAULT``),
built by the same code as a ``kind = "dh"`` model file."""

from pathlib import Path

from redcal.estimation.dh import DEFAULT, from_config
from redcal.estimation.mechanism import Mechanism


def build() -> Mechanism:
    return from_config(DEFAULT, Path(__file__))
