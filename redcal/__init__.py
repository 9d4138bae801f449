"""redcal: geometry calibration of precision manipulators by the redundancy-matrix method."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("redcal")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+source"
