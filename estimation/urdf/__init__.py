"""Serial chains from URDF: the paper's forward type (eq. 1) for a robot description.

A model file of ``kind = "urdf"`` names a URDF (parsed by yourdfpy, without meshes), the
chain from ``base_link`` to ``tip_link`` and what is measured: one or several points fixed
in ``tip_link`` (``measure = "point"``: 3 readings each) or the tip frame's pose
(``measure = "pose"``: the position of the tool point and the rotation vector of the tip
frame, 6 readings), in a measurement frame W. Actuator columns are the URDF joint names.

Joint placement (URDF): ``T_origin = Trans(xyz) Rz(yaw) Ry(pitch) Rx(roll)``, then
``Rot(axis, q + offset)`` (revolute, continuous) or ``Trans(axis (q + offset))``
(prismatic); fixed joints add their origin only. With ``base = true`` the robot base sits
in W at ``Trans(base xyz) R(base rpy)`` (6 parameters).

The paper's form. The pose p is the chain's configuration (one coordinate per moving joint),
so that the inverse transform (eq. 3) is defined for any number of joints and measured
coordinates: ``f_c = p - q_a`` (the actuators read the joints), ``f_s = FK(p, g)`` (the
sensors read the forward kinematics). This is the forward type: the ``ml`` forward
transform fits the joints to all readings, which is the same estimation problem as
``f_c = point - FK(q_a', g)`` with the point as pose, but also for a 7-joint arm whose 3
measured coordinates do not determine its joints. Redundancy per pose = the number of
measured coordinates.

Levels: ``joint_offset`` (one zero offset per moving joint) or ``full`` (per moving joint
its origin's x, y, z, roll, pitch, yaw and its offset; fixed joints stay as the URDF says).
Parameters are named after the URDF (``panda_joint3.offset``, ``panda_joint3.y``,
``panda_joint3.pitch``, ``base.x``, ``tool.z`` or ``tool1.z``, ``tool2.z``, ... for several
points), in metres and radians; their nominal values are the URDF's, so that the estimate
of ``panda_joint4.x`` is the calibrated origin's x. No redundancy rule is coded: which
parameters the data identify is for the identifiability analysis to say.

Kinematics and Jacobians are evaluated numerically, vectorised over poses (a symbolic
product of eight or more transforms grows too large to differentiate and compile): every
parameter moves the chain by a twist, ``dx = omega x x + v`` in W, so that the Jacobians of
all measured points and of the tip rotation follow from one pass along the chain. Tests
check them against central differences and the chain against pinocchio.

Modules: ``description`` (the URDF's chain), ``kinematics`` (forward kinematics and twists),
``chain`` (the Mechanism), ``modelfile`` (``kind = "urdf"`` files), ``export`` (the
calibrated URDF). The names below are the family's public face.
"""

from redcal.estimation.urdf.chain import SerialChain, build_chain, registration
from redcal.estimation.urdf.description import Joint, read_chain
from redcal.estimation.urdf.export import calibrated_origins, chain_urdf, export_urdf
from redcal.estimation.urdf.modelfile import from_config

__all__ = [
    "Joint",
    "SerialChain",
    "build_chain",
    "calibrated_origins",
    "chain_urdf",
    "export_urdf",
    "from_config",
    "read_chain",
    "registration",
]
