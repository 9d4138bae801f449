"""The library's exceptions (a light module: the command line imports it first)."""


class InputError(ValueError):
    """Bad user input: the message names the file, row and column (or the name)."""


class CalibrationError(RuntimeError):
    """The calibration could not be carried out; the message says why and what to do."""


class RankDeficientError(CalibrationError):
    """The free parameters are not identifiable from the poses; ``dependent`` names the
    parameters whose fixing makes them identifiable."""

    def __init__(self, message, *, dependent=()):
        super().__init__(message)
        self.dependent = list(dependent)
