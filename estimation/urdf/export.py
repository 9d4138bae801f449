"""The calibrated URDF: the joint origins of an estimated geometry g (the minimiser of eq.
17) with the zero offsets folded in, written into the robot description it came from,
with links for the measurement frame and the measured points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from redcal.estimation.errors import InputError
from redcal.estimation.rotations import axis_rotation, rpy_matrix, rpy_of
from redcal.estimation.urdf.chain import ORIGIN, SerialChain
from redcal.estimation.urdf.description import MOVING
from redcal.estimation.urdf.kinematics import Kinematics

MEASUREMENT_LINK = "redcal_measurement"  # the measurement frame W, added below base_link
TOOL_LINK = "redcal_tool"  # a measured point, added below tip_link (redcal_tool1, ... for several)


def calibrated_origins(model: SerialChain, g: np.ndarray) -> dict[str, tuple[np.ndarray, ...]]:
    """Joint name -> (xyz, rpy) of the calibrated URDF: the origin of geometry g with the
    zero offset folded in (a revolute offset o becomes ``R_o Rot(axis, o)``, a prismatic
    one the shift ``R_o axis o``), so that the joint variable is the reading."""
    g = np.asarray(g, float)
    out = {}
    for e in model.kinematics.elements:
        if e.type not in MOVING:
            continue
        xyz = Kinematics.values(g[None], e.xyz, e.xyz0)[0].copy()
        rpy = Kinematics.values(g[None], e.rpy, e.rpy0)[0].copy()
        off = g[e.offset]
        R_o = rpy_matrix(rpy)
        if e.type == "prismatic":
            xyz = xyz + R_o @ e.axis * off
        else:
            rpy = rpy_of(R_o @ axis_rotation(e.axis, np.array([off]))[0], near=rpy)
        out[e.name] = (xyz, rpy)
    return out


def chain_urdf(model: SerialChain) -> str:
    """The URDF of a chain's nominal joints (links without geometry), for a chain built from
    no URDF file (a DH table): what ``export_urdf`` edits, readable by any URDF tool."""
    links = [model.joints[0].parent, *(j.child for j in model.joints)]
    lines = [f'<robot name="{model.name}">']
    lines += [f'  <link name="{link}"/>' for link in links]
    for j in model.joints:
        xyz, rpy = (" ".join(repr(float(v)) for v in vals) for vals in (j.xyz, j.rpy))
        lines += [
            f'  <joint name="{j.name}" type="{j.type}">',
            f'    <parent link="{j.parent}"/>',
            f'    <child link="{j.child}"/>',
            f'    <origin xyz="{xyz}" rpy="{rpy}"/>',
        ]
        if j.type != "fixed":
            lines.append(f'    <axis xyz="{" ".join(repr(float(v)) for v in j.axis)}"/>')
        if j.lower is not None and j.upper is not None:
            lines.append(
                f'    <limit lower="{j.lower!r}" upper="{j.upper!r}" effort="0" velocity="0"/>'
            )
        lines.append("  </joint>")
    return "\n".join([*lines, "</robot>"]) + "\n"


def export_urdf(model: SerialChain, g: np.ndarray, out: str | Path) -> Path:
    """Write the calibrated URDF of ``model`` at geometry g to ``out`` (atomically).

    The chain's joint origins get the calibrated values, with the zero offsets folded in
    (``calibrated_origins``); everything else in the file stays as it was (lxml edits the
    parsed tree in place). With an estimated base, a fixed joint ``redcal_measurement_joint``
    hangs a link ``redcal_measurement`` (the measurement frame) below ``base_link``, at the
    inverse of the base pose, so the tree keeps its root; each measured point becomes a link
    ``redcal_tool`` (``redcal_tool1``, ...) on a fixed joint below ``tip_link``. Joint limits
    stay: they apply to the joint variable, which is the reading. A chain that came from no
    URDF file (a DH table) starts from its own nominal joints (``chain_urdf``)."""
    from lxml import etree
    from redcal.estimation.atomic import atomic_write

    g = np.asarray(g, float)
    if model.urdf is None:  # a chain from a table (kind = "dh"): its own URDF
        tree = etree.ElementTree(etree.fromstring(chain_urdf(model).encode()))
    elif not Path(model.urdf).is_file():
        raise InputError(f"{model.urdf}: URDF file not found (the model's source, to edit)")
    else:
        tree = etree.parse(str(model.urdf))
    root = tree.getroot()
    origins = calibrated_origins(model, g)
    for joint in root.findall("joint"):  # the robot's joints (not a transmission's)
        if joint.get("name") not in origins:
            continue
        xyz, rpy = origins[joint.get("name")]
        origin = joint.find("origin")
        if origin is None:
            origin = etree.SubElement(joint, "origin")
        origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
        origin.set("rpy", " ".join(repr(float(v)) for v in rpy))
    names = {el.get("name") for el in root if el.tag in ("link", "joint")}
    added = []
    if "base.x" in model.parameter_names:
        b = g[model.index([f"base.{a}" for a in ORIGIN])]
        R = rpy_matrix(b[3:])
        added.append((MEASUREMENT_LINK, model.base_link, -R.T @ b[:3], rpy_of(R.T)))
    labels = sorted({n.split(".")[0] for n in model.parameter_names if n.startswith("tool")})
    for label in labels:
        link = TOOL_LINK + label.removeprefix("tool")
        point = g[model.index([f"{label}.{a}" for a in "xyz"])]
        added.append((link, model.tip_link, point, np.zeros(3)))
    if added and len(root):
        root[-1].tail = "\n  "
    for n, (link, parent, xyz, rpy) in enumerate(added):
        for name in (link, f"{link}_joint"):
            if name in names:
                raise InputError(f"{model.urdf}: already has a link or joint named {name!r}")
        etree.SubElement(root, "link", name=link).tail = "\n  "
        joint = etree.SubElement(root, "joint", name=f"{link}_joint", type="fixed")
        joint.text = "\n    "
        etree.SubElement(joint, "parent", link=parent).tail = "\n    "
        etree.SubElement(joint, "child", link=link).tail = "\n    "
        etree.SubElement(
            joint,
            "origin",
            xyz=" ".join(repr(float(v)) for v in xyz),
            rpy=" ".join(repr(float(v)) for v in rpy),
        ).tail = "\n  "
        joint.tail = "\n" if n == len(added) - 1 else "\n  "
    with atomic_write(out) as tmp:
        tree.write(str(tmp), xml_declaration=True, encoding="utf-8")
    return Path(out)
