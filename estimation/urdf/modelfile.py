"""The model file of ``kind = "urdf"``: its keys checked and turned into a SerialChain
(``chain.build_chain``), the loop closure and sensor model of eq. 1 for the robot the file
names, with the reading noise (M_as = Sigma_as^-1 of eq. 17) from ``sigma_a`` and ``sigma_s``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from redcal.estimation.config import check_keys, model_file_path
from redcal.estimation.errors import InputError
from redcal.estimation.urdf.chain import LEVELS, MEASURES, SerialChain, build_chain
from redcal.estimation.urdf.description import MOVING, read_chain

KEYS_REQUIRED = ("urdf", "base_link", "tip_link")
KEYS_OPTIONAL = (
    "level",
    "base",
    "base_guess",
    "tool",
    "sensors",
    "sigma_a",
    "sigma_s",
    "measure",
    "tolerances",
)


def _number(value, what: str, source, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise InputError(f"{source}: {what} must be a number, got {value!r}")
    if positive and value <= 0:
        raise InputError(f"{source}: {what} must be positive, got {value!r}")
    return float(value)


def _vector(value, n: int, what: str, source) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise InputError(f"{source}: {what} must be a list of {n} numbers, got {value!r}")
    return np.array([_number(v, what, source) for v in value])


def _points(value, source) -> np.ndarray:
    """``tool``: one point [x, y, z] or a list of points, in tip_link [m]."""
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        return np.array([_vector(v, 3, "tool", source) for v in value])
    return _vector(value, 3, "tool", source)[None, :]


def _strings(value, what: str, source) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise InputError(f"{source}: {what} must be a list of names, got {value!r}")
    return list(value)


def from_config(config: dict, source: Path) -> SerialChain:
    """The SerialChain a ``kind = "urdf"`` model file describes (keys in the module
    docstring and the README); relative paths are relative to the file's folder, and
    ``urdf = { package = ..., path = ... }`` names a file an installed package ships."""
    source = Path(source)
    check_keys(config, KEYS_REQUIRED, KEYS_OPTIONAL, source)
    for key in ("base_link", "tip_link"):
        if not isinstance(config[key], str) or not config[key]:
            raise InputError(f"{source}: {key} must be a non-empty string")
    level = config.get("level", "joint_offset")
    if level not in LEVELS:
        raise InputError(f"{source}: level {level!r} is not one of {', '.join(LEVELS)}")
    measure = config.get("measure", "point")
    if measure not in MEASURES:
        raise InputError(f"{source}: measure {measure!r} is not one of {', '.join(MEASURES)}")
    base = config.get("base", False)
    if not isinstance(base, bool):
        raise InputError(f"{source}: base must be true or false, got {base!r}")
    guess = None
    if "base_guess" in config:
        if not base:
            raise InputError(f"{source}: base_guess needs base = true")
        guess = _vector(config["base_guess"], 6, "base_guess", source)
    tool = _points(config.get("tool", [0.0, 0.0, 0.0]), source)
    if measure == "pose" and len(tool) != 1:
        raise InputError(f'{source}: measure = "pose" takes one tool point, got {len(tool)}')
    urdf = model_file_path(config["urdf"], source, "urdf")
    joints = read_chain(urdf, config["base_link"], config["tip_link"])
    moving = [j for j in joints if j.type in MOVING]
    if not moving:
        raise InputError(
            f"{urdf}: the chain from {config['base_link']!r} to {config['tip_link']!r} "
            "has no moving joint"
        )
    n_s = 6 if measure == "pose" else 3 * len(tool)
    if "sensors" in config:
        sensors = _strings(config["sensors"], "sensors", source)
    elif measure == "pose":
        sensors = ["x", "y", "z", "rx", "ry", "rz"]
    else:
        sensors = (
            ["x", "y", "z"]
            if len(tool) == 1
            else [f"{a}{i + 1}" for i in range(len(tool)) for a in "xyz"]
        )
    if len(sensors) != n_s:
        raise InputError(
            f"{source}: sensors names {len(sensors)} columns, the measurement has {n_s} "
            f"({'position and rotation vector' if measure == 'pose' else '3 per tool point'})"
        )
    names = [j.name for j in moving] + sensors
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{source}: reading name {dup!r} appears twice (joints and sensors)")
    sigma_a = _number(config.get("sigma_a", 1e-4), "sigma_a", source, positive=True)
    sigma_s = _number(config.get("sigma_s", 1e-4), "sigma_s", source, positive=True)
    tolerances = config.get("tolerances", {})
    if not isinstance(tolerances, dict):
        raise InputError(f"{source}: tolerances must be a table (kind or parameter = std)")
    return build_chain(
        joints,
        level=level,
        base=base,
        base_guess=guess,
        tool=tool,
        measure=measure,
        sensors=sensors,
        sigma_a=sigma_a,
        sigma_s=sigma_s,
        tolerances={k: _number(v, f"tolerances.{k}", source, True) for k, v in tolerances.items()},
        name=source.stem,
        urdf=urdf,
        base_link=config["base_link"],
        tip_link=config["tip_link"],
        source=source,
    )
