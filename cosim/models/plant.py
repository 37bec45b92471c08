"""The two-mass steering plant with motor lag and Coulomb friction.

Equations (paper eqs. 1, 6, 8, 10)::

    J1*th1'' + C1*th1' + K*(th1 - th2) = tau_h
    J2*th2'' + C2*th2' + K*(th2 - th1) = tau_a - tau_l - F_c*tanh(th2'/omega_eps)
    tau_a' = omega_m*(tau_a_ref - tau_a)
    tau_s  = K*(th1 - th2)

Integrated by classical fixed-step RK4.  A communication step ``h`` is split
into ``ceil(h / h_max)`` equal sub-steps, so a long step stays as accurate as
a short one.  Outputs are states: none depends on an input without delay.
"""

import math

from .base import Core
from .variables import ComponentSpec, Variable

__all__ = ["PLANT", "PlantCore"]

# Physical ranges.  Each bound is far outside any steering system (a steering
# wheel is about 0.03-0.05 kg.m2, a torsion bar 100-2000 N.m/rad, a column
# turns a few revolutions) but keeps the RK4 arithmetic finite: with
# inertias above 1e-6 kg.m2 and stiffnesses below 1e7 N.m/rad, no finite
# parameter set divides by almost zero or overflows within a step.
_INERTIA = {"min": 1e-6, "max": 1e3}
_DAMPING = {"min": 0.0, "max": 1e5}
_ANGLE = {"min": -1e4, "max": 1e4}

PLANT = ComponentSpec(
    model_name="EpsPlant",
    instance_name="plant",
    description=(
        "Column-type EPS steering plant: steering wheel and lumped column/motor/rack "
        "coupled by the torque-sensor torsion bar, first-order motor lag and "
        "regularised Coulomb friction (Lee, Kim, Kim, IEEE TCST 2017, eqs. 1, 6, 8, 10)."
    ),
    variables=(
        Variable("J1", "parameter", 0.044, "kg.m2", "Moment of inertia of the steering wheel", **_INERTIA),
        Variable("C1", "parameter", 0.25, "N.m.s/rad", "Damping coefficient of the steering wheel", **_DAMPING),
        Variable("J2", "parameter", 0.11, "kg.m2",
                 "Equivalent moment of inertia of column, motor and rack, at the column", **_INERTIA),
        Variable("C2", "parameter", 1.35, "N.m.s/rad",
                 "Equivalent damping coefficient of column, motor and rack, at the column", **_DAMPING),
        Variable("K", "parameter", 143.24, "N.m/rad", "Torsional stiffness of the torque sensor (bounded: a stiffer bar would need RK4 steps below 1e-6 s)",
                 min=1e-3, max=1e7),
        Variable("omega_m", "parameter", 2 * math.pi * 100, "rad/s",
                 "Cut-off frequency of the motor torque lag G_m(s) = omega_m/(s + omega_m)", min=1e-3, max=1e7),
        Variable("F_c", "parameter", 2.0, "N.m", "Coulomb friction torque at the column", min=0.0, max=1e5),
        Variable("omega_eps", "parameter", 0.01, "rad/s",
                 "Velocity scale of the friction regularisation tanh(omega_2/omega_eps)", min=1e-9, max=1e3),
        Variable("h_max", "parameter", 1e-4, "s",
                 "Largest internal RK4 step; a longer communication step is sub-stepped", min=1e-9, max=1.0),
        Variable("theta_1_start", "parameter", 0.0, "rad", "Steering-wheel angle at the start time", **_ANGLE),
        Variable("theta_2_start", "parameter", 0.0, "rad", "Column angle at the start time", **_ANGLE),
        Variable("tau_h", "input", 0.0, "N.m", "Driver torque on the steering wheel"),
        Variable("tau_a_ref", "input", 0.0, "N.m", "Assist torque reference from the controller, at the column"),
        Variable("tau_l", "input", 0.0, "N.m", "Load torque from tire and road, at the column"),
        Variable("theta_1", "output", 0.0, "rad", "Steering-wheel angle"),
        Variable("omega_1", "output", 0.0, "rad/s", "Steering-wheel angular velocity"),
        Variable("theta_2", "output", 0.0, "rad", "Column angle"),
        Variable("omega_2", "output", 0.0, "rad/s", "Column angular velocity"),
        Variable("tau_s", "output", 0.0, "N.m", "Torque-sensor torque K*(theta_1 - theta_2)"),
        Variable("tau_a", "output", 0.0, "N.m", "Assist torque delivered by the motor, at the column"),
    ),
)


class PlantCore(Core):
    """Time-domain core of :data:`PLANT`; see the module docstring."""

    SPEC = PLANT

    def _setup(self):
        self.theta_1 = float(self.theta_1_start)
        self.theta_2 = float(self.theta_2_start)
        self.omega_1 = 0.0
        self.omega_2 = 0.0
        self.tau_a = 0.0
        self.tau_s = self.K * (self.theta_1 - self.theta_2)

    def step(self, t, h):
        n = math.ceil(h / self.h_max - 1e-9)
        if n < 1:
            n = 1
        dt = h / n
        half = 0.5 * dt
        sixth = dt / 6.0

        inv_j1 = 1.0 / self.J1
        inv_j2 = 1.0 / self.J2
        c1 = self.C1
        c2 = self.C2
        k = self.K
        wm = self.omega_m
        fc = self.F_c
        inv_eps = 1.0 / self.omega_eps
        tanh = math.tanh
        # Inputs are held over the step; fold the constant ones once.
        tau_h = self.tau_h
        ext2 = -self.tau_l
        ref = self.tau_a_ref

        x1 = self.theta_1
        w1 = self.omega_1
        x2 = self.theta_2
        w2 = self.omega_2
        ta = self.tau_a

        for _ in range(n):
            spring = k * (x1 - x2)
            a1 = (tau_h - c1 * w1 - spring) * inv_j1
            a2 = (ta + ext2 - c2 * w2 + spring - fc * tanh(w2 * inv_eps)) * inv_j2
            d1 = wm * (ref - ta)

            y1 = x1 + half * w1
            v1 = w1 + half * a1
            y2 = x2 + half * w2
            v2 = w2 + half * a2
            tb = ta + half * d1
            spring = k * (y1 - y2)
            b1 = (tau_h - c1 * v1 - spring) * inv_j1
            b2 = (tb + ext2 - c2 * v2 + spring - fc * tanh(v2 * inv_eps)) * inv_j2
            e1 = wm * (ref - tb)

            z1 = x1 + half * v1
            u1 = w1 + half * b1
            z2 = x2 + half * v2
            u2 = w2 + half * b2
            tc = ta + half * e1
            spring = k * (z1 - z2)
            c1a = (tau_h - c1 * u1 - spring) * inv_j1
            c2a = (tc + ext2 - c2 * u2 + spring - fc * tanh(u2 * inv_eps)) * inv_j2
            f1 = wm * (ref - tc)

            q1 = x1 + dt * u1
            r1 = w1 + dt * c1a
            q2 = x2 + dt * u2
            r2 = w2 + dt * c2a
            td = ta + dt * f1
            spring = k * (q1 - q2)
            g1 = (tau_h - c1 * r1 - spring) * inv_j1
            g2 = (td + ext2 - c2 * r2 + spring - fc * tanh(r2 * inv_eps)) * inv_j2
            h1 = wm * (ref - td)

            x1 += sixth * (w1 + 2.0 * (v1 + u1) + r1)
            x2 += sixth * (w2 + 2.0 * (v2 + u2) + r2)
            w1 += sixth * (a1 + 2.0 * (b1 + c1a) + g1)
            w2 += sixth * (a2 + 2.0 * (b2 + c2a) + g2)
            ta += sixth * (d1 + 2.0 * (e1 + f1) + h1)

        self.theta_1 = x1
        self.omega_1 = w1
        self.theta_2 = x2
        self.omega_2 = w2
        self.tau_a = ta
        self.tau_s = k * (x1 - x2)
