"""planar2r: a serial two-link planar arm with a 2-D position sensor on its tip.

The forward type of the paper as a special case: no non-actuated joints (q_c is empty),
and the loop closure is the closed-form forward kinematics. Two actuated revolute joints
(q_1, q_2, rad), links l_1, l_2, base at (x_base, y_base); a camera-like sensor reads the
tip position (u, v) in W. Units: mm and rad.
"""

import sympy as sp
from redcal.estimation.mechanism import Mechanism, Parameter

PARAMETERS = (
    Parameter("l_1", 300.0, "mm", 0.1, "first link length"),
    Parameter("l_2", 250.0, "mm", 0.1, "second link length"),
    Parameter("x_base", 0.0, "mm", 0.2, "base x in W"),
    Parameter("y_base", 0.0, "mm", 0.2, "base y in W"),
    Parameter("off_q1", 0.0, "rad", 1e-3, "zero offset of joint 1"),
    Parameter("off_q2", 0.0, "rad", 1e-3, "zero offset of joint 2"),
)


def build() -> Mechanism:
    x, y = sp.symbols("x y")
    q_1, q_2 = sp.symbols("q_1 q_2")
    g = sp.symbols([par.name for par in PARAMETERS])
    l_1, l_2, x_base, y_base, off_q1, off_q2 = g
    t1 = q_1 + off_q1
    t12 = t1 + q_2 + off_q2
    tip = sp.Matrix(
        [
            x_base + l_1 * sp.cos(t1) + l_2 * sp.cos(t12),
            y_base + l_1 * sp.sin(t1) + l_2 * sp.sin(t12),
        ]
    )
    p = sp.Matrix([x, y])
    return Mechanism(
        name="planar2r",
        p=(x, y),
        q_a=(q_1, q_2),
        q_c=(),
        parameters=PARAMETERS,
        g=tuple(g),
        f_c=p - tip,
        f_s=p,
        actuator_names=("q1", "q2"),
        sensor_names=("u", "v"),
        actuator_ranges=[[-1.0, 1.0], [0.4, 2.2]],
        actuator_limits=[[-3.0, 3.0], [0.05, 3.0]],
        p0=[350.0, 200.0],
        q_c0=[],
        tool=p,
        scenario=dict(
            deviation=dict(
                l_1=0.05, l_2=-0.08, x_base=0.12, y_base=-0.06, off_q1=4e-4, off_q2=-3e-4
            ),
            sigma_a=2e-5,  # rad: a 19-bit encoder
            sigma_s=5e-3,  # mm: a camera or laser tracker
            grid=5,
            seed=2007,
        ),
        description="serial two-link planar arm with a tip position sensor (forward type)",
        reading_units=("rad", "rad", "mm", "mm"),
    )
