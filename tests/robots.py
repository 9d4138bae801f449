"""Real robot descriptions (example-robot-data, installed with the test extra, no network) and
readings simulated by an independent kinematics library (pinocchio, which parses the URDF
with urdfdom), from a true geometry written into the URDF's XML."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
from lxml import etree
from scipy.spatial.transform import Rotation

ROBOTS = {  # name -> (URDF file in example-robot-data, base link, tip link)
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0"),
    "panda": ("panda_description/urdf/panda.urdf", "panda_link0", "panda_hand_tcp"),
}


def robot_urdf(name: str) -> Path:
    """The installed URDF of a robot of example-robot-data."""
    tail = ROBOTS[name][0]
    for f in importlib.metadata.files("example-robot-data") or ():
        if str(f).endswith(tail):
            return Path(f.locate())
    raise FileNotFoundError(f"example-robot-data ships no {tail}")


def write_truth(src: Path, out: Path, model, g: np.ndarray) -> Path:
    """A copy of the URDF ``src`` whose chain joint origins are those of geometry g (the
    ``full`` level's x..yaw parameters; other joints untouched)."""
    tree = etree.parse(str(src))
    values = dict(zip(model.parameter_names, g, strict=True))
    for joint in tree.getroot().iter("joint"):
        name = joint.get("name")
        if f"{name}.x" not in values:
            continue
        origin = joint.find("origin")
        if origin is None:
            origin = etree.SubElement(joint, "origin")
        origin.set("xyz", " ".join(repr(float(values[f"{name}.{a}"])) for a in "xyz"))
        origin.set(
            "rpy", " ".join(repr(float(values[f"{name}.{a}"])) for a in ("roll", "pitch", "yaw"))
        )
    tree.write(str(out))
    return out


def pin_points(urdf: Path, model, q_a: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, ...]:
    """Pinocchio's forward kinematics of the chain at read joints q_a (K, n_a) and geometry g:
    the joint offsets of g added to the readings, the base of g (scipy rotation) in front,
    the tool points of g behind. Returns the points (K, n_pts, 3) and tip rotations."""
    pm = pin.buildModelFromUrdf(str(urdf))
    data = pm.createData()
    values = dict(zip(model.parameter_names, g, strict=True))
    T_base = np.eye(4)
    if "base.x" in values:
        T_base[:3, :3] = Rotation.from_euler(
            "xyz", [values[f"base.{a}"] for a in ("roll", "pitch", "yaw")]
        ).as_matrix()
        T_base[:3, 3] = [values[f"base.{a}"] for a in "xyz"]
    labels = sorted({n.split(".")[0] for n in values if n.startswith("tool")})
    tools = np.array([[values[f"{lab}.{a}"] for a in "xyz"] for lab in labels])
    base_id, tip_id = pm.getFrameId(model.base_link), pm.getFrameId(model.tip_link)
    points, rotations = [], []
    for row in np.atleast_2d(q_a):
        q = pin.neutral(pm)
        for name, value in zip(model.actuator_names, row, strict=True):
            joint = pm.joints[pm.getJointId(name)]
            q[joint.idx_q] = value + values[f"{name}.offset"]
        pin.framesForwardKinematics(pm, data, q)
        M = (data.oMf[base_id].inverse() * data.oMf[tip_id]).homogeneous
        T = T_base @ M
        points.append(tools @ T[:3, :3].T + T[:3, 3])
        rotations.append(T[:3, :3])
    return np.array(points), np.array(rotations)


def pin_readings(urdf: Path, model, q_a: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Noise-free readings (K, n_q) of the model's sensors, simulated by pinocchio."""
    x, R = pin_points(urdf, model, q_a, g)
    if model.measure == "pose":
        s = np.hstack([x[:, 0], Rotation.from_matrix(R).as_rotvec()])
    else:
        s = x.reshape(len(x), -1)
    return np.hstack([np.atleast_2d(q_a), s])
