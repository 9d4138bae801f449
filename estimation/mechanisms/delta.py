"""delta: the default Clavel delta robot (``redcal.estimation.delta.DEFAULT``), built by the
same code as a ``kind = "delta"`` model file."""

from pathlib import Path

from redcal.estimation.delta import DEFAULT, from_config
from redcal.estimation.mechanism import Mechanism


def build() -> Mechanism:
    return from_config(DEFAULT, Path(__file__))
