"""Every exception and warning class of redcal (a light module: the command line imports it
first).

Three families of errors, which the command line maps to its exit status:

- ``InputError`` (a ``ValueError``): bad input; the message names the file, row and column,
  or the parameter. Exit 2.
- ``CalibrationError`` (a ``RuntimeError``): the data cannot be calibrated (not identifiable,
  no convergence); the message says why and what to do. Exit 1.
- anything else escaping a command is a bug in redcal. Exit 3.

The warnings derive from ``RedcalWarning`` (a ``UserWarning``), so that one filter, e.g.
``warnings.simplefilter("ignore", RedcalWarning)``, silences them all.

Library messages speak Python (``fix=["l_post"]``, ``prior="tolerances"``); the command line
rewrites those spellings into its flags.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


class RedcalError(Exception):
    """Base of the errors redcal raises on purpose."""


# bad input (exit 2) -----------------------------------------------------------------------
class InputError(RedcalError, ValueError):
    """Bad user input: the message names the file, row and column (or the name)."""


class UnknownNameError(InputError, KeyError):
    """An unknown model, parameter or sensor name; a ``KeyError`` too."""

    def __str__(self) -> str:  # KeyError's str() would quote the message
        return str(self.args[0]) if self.args else ""


class RecordError(InputError):
    """A JSON record that cannot be read here: not JSON, another kind, or a newer format."""


class StateError(InputError):
    """A state file that cannot be resumed here: not a state, a newer format, another
    model or other options."""


class UnreachableError(InputError):
    """Actuator settings outside the travel limits, or where the kinematics fail; ``rows``
    are the offending rows."""

    def __init__(self, message: str, rows: np.ndarray):
        super().__init__(message)
        self.rows = rows


class DuplicatePoseError(InputError):
    """A pose id that is already folded into the estimate."""


class DesignError(InputError):
    """The design problem cannot be set up or solved; the message says why."""


class _Dependent:
    """Mixin: ``dependent`` names the parameters whose fixing (or a prior on them) makes the
    problem identifiable; the command line spells them as flags."""

    def __init__(self, message: str, *, dependent: Sequence[str] = ()):
        super().__init__(message)
        self.dependent = list(dependent)


class UnidentifiableDesignError(_Dependent, DesignError):
    """No pose set from the candidates identifies the parameters."""


# data that cannot be calibrated (exit 1) ---------------------------------------------------
class CalibrationError(RedcalError, RuntimeError):
    """The calibration could not be carried out; the message says why and what to do."""


class RankDeficientError(_Dependent, CalibrationError):
    """The free parameters are not identifiable from the poses."""


# neither (a failure inside a parallel trial) ---------------------------------------------
class TrialError(RedcalError, RuntimeError):
    """A trial raised: the message names the task and the original error."""


# warnings ---------------------------------------------------------------------------------
class RedcalWarning(UserWarning):
    """Base of redcal's warnings."""


class ExcludedPosesWarning(RedcalWarning):
    """Poses left out of a fit because their transforms did not converge."""


class ConvergenceWarning(RedcalWarning):
    """An iteration (optimizer, noise estimation) that stopped before converging."""


class NonlinearityWarning(RedcalWarning):
    """The linear covariance disagrees with Monte Carlo (or another non-linear) uncertainty."""


class NoiseEstimateWarning(RedcalWarning):
    """A reading-noise estimate to be read with care (a bound reached, few redundant readings)."""


def fix_hint(names: Sequence[str]) -> str:
    """The Python spelling ``fix=["a", "b"]`` of fixing ``names``, as messages give it."""
    return "fix=" + json.dumps(list(names))
