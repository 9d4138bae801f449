"""redcal: geometry calibration of precision manipulators by the redundancy-matrix method."""

from __future__ import annotations


def __getattr__(name: str) -> str:
    """``__version__``, read from the installed distribution where first asked for (the
    command line, a result's provenance): importing the library through this package does
    not import importlib.metadata (~0.03 s)."""
    if name != "__version__":
        raise AttributeError(f"module 'redcal' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("redcal")
    except PackageNotFoundError:  # running from a source tree without installing
        value = "0.0.0+source"
    globals()["__version__"] = value
    return value
