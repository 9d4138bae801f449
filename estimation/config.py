"""The keys of a model file (``kind = "hexapod"``, ``kind = "urdf"``, ...): the checks every
machine family's ``from_config`` shares.

A model file is the TOML description of a machine from which a family builds its Mechanism,
the loop closure f_c and sensor model f_s of eq. 1 with the geometry g. These helpers
name the file and the key in every error, and resolve the paths a file gives relative to
itself. They live apart from ``models`` (which loads the files and dispatches on ``kind``)
so that no family imports its own loader back.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from redcal.estimation.errors import InputError


def check_keys(
    config: dict,
    required: Iterable[str],
    optional: Iterable[str],
    source: str | Path,
    section: str = "",
) -> None:
    """InputError naming the file and the key when ``config`` lacks a required key or has
    one that is neither required nor optional (``kind`` is always allowed: it chose the
    family). ``section`` names a sub-table in the message, e.g. ``measure``."""
    where = f"{source}: " + (f"[{section}] " if section else "")
    if not isinstance(config, dict):
        raise InputError(f"{where}expected a table of keys")
    required, optional = list(required), list(optional)
    missing = [k for k in required if k not in config]
    if missing:
        raise InputError(f"{where}missing key {', '.join(map(repr, missing))}")
    known = {*required, *optional} | (set() if section else {"kind"})
    unknown = [k for k in config if k not in known]
    if unknown:
        raise InputError(
            f"{where}unknown key {', '.join(map(repr, unknown))} "
            f"(known keys: {', '.join(sorted(known))})"
        )


def relative_path(value: object, source: str | Path, key: str) -> Path:
    """A path given in a model file, relative to that file (absolute paths stay)."""
    if not isinstance(value, str) or not value:
        raise InputError(f"{source}: key {key!r} must be a file path (a string)")
    path = Path(value).expanduser()
    return path if path.is_absolute() else Path(source).resolve().parent / path


def sensor_names(config: dict, default: tuple[str, ...], source: str | Path) -> tuple[str, ...]:
    """The ``sensors`` key (the CSV columns of the sensor readings), checked to list as many
    distinct names as ``default``, which it replaces; ``default`` when not given."""
    if "sensors" not in config:
        return tuple(default)
    named = config["sensors"]
    if not (
        isinstance(named, list)
        and len(named) == len(default)
        and all(isinstance(s, str) for s in named)
        and len(set(named)) == len(named)
    ):
        raise InputError(f"{source}: key 'sensors' must list {len(default)} distinct column names")
    return tuple(named)
