"""tripod: the default 3-PRS tripod (``redcal.estimation.tripod.DEFAULT``), built by the same
code as a ``kind = "tripod"`` model file."""

from pathlib import Path

from redcal.estimation.mechanism import Mechanism
from redcal.estimation.tripod import DEFAULT, from_config


def build() -> Mechanism:
    return from_config(DEFAULT, Path(__file__))
