"""fivebar: the default planar 5R five-bar (``redcal.estimation.fivebar.DEFAULT``), built by
the same code as a ``kind = "fivebar"`` model file."""

from pathlib import Path

from redcal.estimation.fivebar import DEFAULT, from_config
from redcal.estimation.mechanism import Mechanism


def build() -> Mechanism:
    return from_config(DEFAULT, Path(__file__))
