"""The chain of a URDF robot description: the joints from a base link down to a tip link,
parsed by yourdfpy (without meshes), with their origins, axes, types and limits.

These are the nominal geometry g0 of the serial chain's forward kinematics, the sensor model
f_s of eq. 1 (``chain``); a joint's origin ``Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)`` is read
back into rpy by ``rotations.rpy_of``.

A chain read once is kept in the user's private cache (``cache``), keyed by the URDF's SHA-256,
the two links and redcal's version: a second run skips yourdfpy (~1 s of imports).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation import cache
from redcal.estimation.errors import InputError
from redcal.estimation.rotations import rpy_of

MOVING = ("revolute", "continuous", "prismatic")
JOINT_TYPES = (*MOVING, "fixed")
CACHE_FORMAT = "urdf-chain 1"  # bump when Joint or the parse changes what a chain holds


@dataclass(frozen=True)
class Joint:
    """One URDF joint of the chain: its type, origin (xyz [m], rpy [rad]), unit axis and
    limits (None where the URDF gives none)."""

    name: str
    type: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float | None = None
    upper: float | None = None


def read_chain(path: str | Path, base_link: str, tip_link: str) -> tuple[Joint, ...]:
    """The joints from ``base_link`` down to ``tip_link`` of the URDF at ``path``.

    InputError naming the file for a URDF that does not parse, the links when they are not
    in the file or do not connect, and the joint and its type for a joint of the chain that
    is not revolute, continuous, prismatic or fixed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: URDF file not found")
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: URDF file cannot be read ({exc.strerror})") from None
    entry = cache.key(CACHE_FORMAT, text, base_link, tip_link) + ".json"
    cached = _from_json(cache.read("urdf", entry))
    if cached is not None:
        return cached
    chain = _parse(path, base_link, tip_link)
    cache.write("urdf", entry, json.dumps([dataclasses.asdict(j) for j in chain]).encode())
    return chain


def _from_json(data: bytes | None) -> tuple[Joint, ...] | None:
    """The joints of a cache entry, or None where there is none or it does not read as one."""
    if data is None:
        return None
    try:
        joints = tuple(
            Joint(**{k: tuple(v) if isinstance(v, list) else v for k, v in j.items()})
            for j in json.loads(data)
        )
    except (ValueError, TypeError, AttributeError):
        return None
    return joints if all(j.type in JOINT_TYPES for j in joints) else None


def _parse(path: Path, base_link: str, tip_link: str) -> tuple[Joint, ...]:
    """``read_chain`` without the cache: the URDF parsed by yourdfpy."""
    import yourdfpy
    from lxml import etree

    try:
        etree.parse(str(path), etree.XMLParser(remove_blank_text=True))
        robot = yourdfpy.URDF.load(
            str(path),
            build_scene_graph=False,
            build_collision_scene_graph=False,
            load_meshes=False,
            load_collision_meshes=False,
        ).robot
    except Exception as exc:  # lxml syntax errors, yourdfpy's own on missing elements
        raise InputError(f"{path}: not a URDF that can be read ({exc})") from None
    links = {link.name for link in robot.links}
    for what, name in (("base_link", base_link), ("tip_link", tip_link)):
        if name not in links:
            known = ", ".join(sorted(links)[:30])
            raise InputError(f"{path}: {what} {name!r} is not a link of the URDF; links: {known}")
    above = {j.child: j for j in robot.joints}
    chain, link = [], tip_link
    while link != base_link:
        if link not in above:
            raise InputError(
                f"{path}: links {base_link!r} and {tip_link!r} do not connect: going up from "
                f"{tip_link!r} the chain ends at {link!r} without passing {base_link!r}"
            )
        joint = above[link]
        chain.append(joint)
        link = joint.parent
        if len(chain) > len(robot.joints):
            raise InputError(f"{path}: the joints above {tip_link!r} form a loop")
    out = []
    for j in reversed(chain):
        if j.type not in JOINT_TYPES:
            raise InputError(
                f"{path}: joint {j.name!r} is of type {j.type!r}; a chain can have "
                f"{', '.join(JOINT_TYPES)} joints"
            )
        T = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
        axis = np.array([1.0, 0.0, 0.0] if j.axis is None else j.axis, float)
        if j.type in MOVING:
            norm = np.linalg.norm(axis)
            if not np.isfinite(norm) or norm == 0:
                raise InputError(f"{path}: joint {j.name!r} has a zero axis")
            axis = axis / norm
        limit = j.limit
        lower = None if limit is None or limit.lower is None else float(limit.lower)
        upper = None if limit is None or limit.upper is None else float(limit.upper)
        if j.type == "continuous":
            lower = upper = None
        out.append(
            Joint(
                j.name,
                j.type,
                j.parent,
                j.child,
                tuple(T[:3, 3].tolist()),
                tuple(rpy_of(T[:3, :3]).tolist()),
                tuple(axis.tolist()),
                lower,
                upper,
            )
        )
    return tuple(out)
