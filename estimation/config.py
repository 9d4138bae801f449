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

import numpy as np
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


def package_path(value: object, source: str | Path, key: str) -> Path:
    """A file installed by a Python distribution, given in a model file as
    ``{ package = "example-robot-data", path = "tiago_description/robots/tiago.urdf" }``:
    the one file of the distribution's installed files (``importlib.metadata``) whose path
    ends with ``path``, so that data-only wheels (example-robot-data installs its robots under
    ``cmeel.prefix/share/...``) resolve without a hand-written install path."""
    import importlib.metadata

    check_keys(value, ("package", "path"), (), source, key)
    package, tail = value["package"], value["path"]
    if not all(isinstance(v, str) and v for v in (package, tail)):
        raise InputError(f"{source}: [{key}] package and path must be non-empty strings")
    try:
        files = importlib.metadata.files(package) or []
    except importlib.metadata.PackageNotFoundError:
        raise InputError(
            f"{source}: [{key}] package {package!r} is not installed (pip install {package})"
        ) from None
    tail = tail.strip("/")
    found = [f for f in files if str(f) == tail or str(f).endswith("/" + tail)]
    if len(found) != 1:
        what = "no file" if not found else f"{len(found)} files"
        raise InputError(f"{source}: [{key}] package {package!r} installs {what} {tail!r}")
    return Path(found[0].locate()).resolve()


def model_file_path(value: object, source: str | Path, key: str) -> Path:
    """A file named in a model file: a path relative to the file (``relative_path``) or a
    file of an installed package (``package_path``)."""
    if isinstance(value, dict):
        return package_path(value, source, key)
    return relative_path(value, source, key)


def array_key(config: dict, key: str, shape: tuple, source) -> np.ndarray:
    """The array under ``key`` of the given shape (-1: any length), finite; InputError naming
    the file and the key otherwise."""
    try:
        a = np.asarray(config[key], float)
    except (TypeError, ValueError):
        a = None
    if a is None or (shape[0] != -1 and a.shape != shape) or a.shape[1:] != shape[1:]:
        want = " x ".join("n" if s == -1 else str(s) for s in shape)
        raise InputError(f"{source}: key {key!r} must be an array of {want} numbers")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{source}: key {key!r} must hold finite numbers")
    return a


def number_key(config: dict, key: str, source) -> float:
    """The positive finite number under ``key``; InputError naming the file and the key."""
    v = config[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0 or not np.isfinite(v):
        raise InputError(f"{source}: key {key!r} must be a positive number, got {v!r}")
    return float(v)


def sensor_names_key(config: dict, default: tuple[str, ...], source) -> tuple[str, ...]:
    """The ``sensors`` key (the CSV columns of the sensor readings) or ``default``."""
    if "sensors" not in config:
        return default
    named = config["sensors"]
    if not (
        isinstance(named, list)
        and len(named) == len(default)
        and all(isinstance(s, str) for s in named)
        and len(set(named)) == len(named)
    ):
        raise InputError(f"{source}: key 'sensors' must list {len(default)} distinct column names")
    return tuple(named)


def family_config(
    config: dict, default: dict, optional: Iterable[str], tolerance_keys: Iterable[str], source
) -> dict:
    """The keys of a family's model file over its ``default`` (``kind`` dropped), after
    ``check_keys``; a ``tolerance`` table given in the file updates the default's key by key
    (its keys checked against ``tolerance_keys``)."""
    check_keys(config, (), optional, source)
    cfg = {**default, **{k: v for k, v in config.items() if k != "kind"}}
    if "tolerance" in config:
        check_keys(config["tolerance"], (), tolerance_keys, source, section="tolerance")
        cfg["tolerance"] = {**default["tolerance"], **config["tolerance"]}
    return cfg


def tolerance_keys(cfg: dict, keys: Iterable[str], source) -> dict[str, float]:
    """The positive numbers of the ``tolerance`` table, by key (``number_key``)."""
    return {k: number_key(cfg["tolerance"], k, f"{source}: [tolerance]") for k in keys}


def check_ranges(box: np.ndarray, travel: np.ndarray, source) -> None:
    """InputError unless every ``workspace`` row and the ``travel`` are [low, high] (the
    travel not empty)."""
    if not (np.all(box[:, 0] <= box[:, 1]) and travel[0] < travel[1]):
        raise InputError(f"{source}: 'workspace' and 'travel' need [low, high] with low <= high")


def deviation_key(cfg: dict, parameters) -> dict[str, float]:
    """The scenario's deviation from nominal drawn with the ``deviation_seed`` key: half a
    tolerance standard deviation per parameter, by name."""
    rng = np.random.default_rng(int(cfg["deviation_seed"]))
    tols = np.array([p.tolerance for p in parameters])
    return {
        p.name: float(d)
        for p, d in zip(parameters, 0.5 * tols * rng.standard_normal(len(parameters)), strict=True)
    }
