"""A linear single-track (bicycle) vehicle giving the steering load.

Constant forward speed, lateral velocity and yaw rate as states, the aligning torque at the
column as the load the plant takes; for driving with a vehicle instead of the tire spring.

The details: ``docs/models.md``, "Vehicle: the single-track load".
"""

import math

from .base import Core
from .variables import ComponentSpec, Variable

__all__ = ["VEHICLE", "VehicleCore", "MIN_SPEED", "VehicleSpeedError"]

#: The lowest speed (m/s) at which the single-track model is used.
MIN_SPEED = 1.0

_POSITIVE = {"min": 0.0, "min_exclusive": True}
_FEEDS = ("theta_2", "v_car")

VEHICLE = ComponentSpec(
    model_name="Vehicle",
    instance_name="vehicle",
    description=(
        "Linear single-track (bicycle) vehicle at constant forward speed, lateral velocity and yaw "
        "rate as states, linear axle tire forces; gives the aligning torque at the steering column "
        "and the lateral motion. Needs v_car >= 1 m/s."
    ),
    variables=(
        Variable("m", "parameter", 1300.0, "kg", "Vehicle mass", **_POSITIVE),
        Variable("I_z", "parameter", 2000.0, "kg.m2", "Yaw moment of inertia", **_POSITIVE),
        Variable("a", "parameter", 1.05, "m", "Distance from the centre of gravity to the front axle", **_POSITIVE),
        Variable("b", "parameter", 1.60, "m", "Distance from the centre of gravity to the rear axle", **_POSITIVE),
        Variable("C_f", "parameter", 90000.0, "N/rad", "Cornering stiffness of the front axle", **_POSITIVE),
        Variable("C_r", "parameter", 110000.0, "N/rad", "Cornering stiffness of the rear axle", **_POSITIVE),
        Variable("trail", "parameter", 0.04, "m",
                 "Total trail (pneumatic plus mechanical): the front lateral force's lever about the "
                 "steering axis", min=0.0),
        Variable("i_s", "parameter", 16.0, "1", "Steering ratio: column angle per road-wheel angle", **_POSITIVE),
        Variable("h_max", "parameter", 1e-3, "s",
                 "Largest internal RK4 step; a longer communication step is sub-stepped", **_POSITIVE),
        Variable("theta_2", "input", 0.0, "rad", "Column angle"),
        Variable("v_car", "input", MIN_SPEED, "m/s", f"Vehicle forward speed, at least {MIN_SPEED:g} m/s"),
        Variable("tau_l", "output", 0.0, "N.m",
                 "Aligning (load) torque at the steering column, trail*F_yf/i_s", depends_on=_FEEDS),
        Variable("yaw_rate", "output", 0.0, "rad/s", "Yaw rate r"),
        Variable("a_y", "output", 0.0, "m/s2", "Lateral acceleration at the centre of gravity, v_y' + v*r",
                 depends_on=_FEEDS),
        Variable("beta", "output", 0.0, "rad", "Side-slip angle at the centre of gravity, atan(v_y/v)",
                 depends_on=("v_car",), initial_depends_on=()),
        Variable("delta", "output", 0.0, "rad", "Road-wheel steering angle theta_2/i_s",
                 depends_on=("theta_2",)),
    ),
)


class VehicleSpeedError(ValueError):
    """The speed is below :data:`MIN_SPEED`, where the slip angles are undefined."""


def _speed_problem(v):
    return (f"v_car = {v!r} m/s is below {MIN_SPEED:g} m/s: the single-track Vehicle's slip angles are "
            "undefined at standstill; use the tire load (TireLoad) for parking")


class VehicleCore(Core):
    """Time-domain core of :data:`VEHICLE`; see the module docstring."""

    SPEC = VEHICLE
    _STEP_STATE = ("_v_y",)  # the lateral velocity, a state that is no output

    def _extra_problems(self):
        return [] if self.v_car >= MIN_SPEED else [_speed_problem(self.v_car)]

    def _setup(self):
        self._v_y = 0.0
        self.yaw_rate = 0.0
        self._outputs(self.v_car)

    def _outputs(self, v):
        c_f = self.C_f
        c_r = self.C_r
        a = self.a
        b = self.b
        vy = self._v_y
        r = self.yaw_rate
        i_s = self.i_s
        delta = self.theta_2 / i_s
        f_f = c_f * (delta - (vy + a * r) / v)
        f_r = -c_r * (vy - b * r) / v
        self.delta = delta
        self.tau_l = self.trail * f_f / i_s
        self.a_y = (f_f + f_r) / self.m
        self.beta = math.atan(vy / v)

    def step_refusal(self, t, h):
        """Why ``step(t, h)`` cannot be taken (the speed), or None; the FMU asks before stepping."""
        v = self.v_car
        return None if v >= MIN_SPEED else _speed_problem(v) + f" (at t = {t!r} s)"

    def step(self, t, h):
        v = self.v_car
        if not v >= MIN_SPEED:
            raise VehicleSpeedError(self.step_refusal(t, h))
        n = math.ceil(h / self.h_max - 1e-9)
        if n < 1:
            n = 1
        dt = h / n
        half = 0.5 * dt
        sixth = dt / 6.0

        inv_m = 1.0 / self.m
        inv_iz = 1.0 / self.I_z
        a = self.a
        b = self.b
        c_f = self.C_f
        c_r = self.C_r
        inv_v = 1.0 / v
        delta = self.theta_2 / self.i_s

        vy = self._v_y
        r = self.yaw_rate
        for _ in range(n):
            f_f = c_f * (delta - (vy + a * r) * inv_v)
            f_r = -c_r * (vy - b * r) * inv_v
            k1 = (f_f + f_r) * inv_m - v * r
            l1 = (a * f_f - b * f_r) * inv_iz

            y = vy + half * k1
            s = r + half * l1
            f_f = c_f * (delta - (y + a * s) * inv_v)
            f_r = -c_r * (y - b * s) * inv_v
            k2 = (f_f + f_r) * inv_m - v * s
            l2 = (a * f_f - b * f_r) * inv_iz

            y = vy + half * k2
            s = r + half * l2
            f_f = c_f * (delta - (y + a * s) * inv_v)
            f_r = -c_r * (y - b * s) * inv_v
            k3 = (f_f + f_r) * inv_m - v * s
            l3 = (a * f_f - b * f_r) * inv_iz

            y = vy + dt * k3
            s = r + dt * l3
            f_f = c_f * (delta - (y + a * s) * inv_v)
            f_r = -c_r * (y - b * s) * inv_v
            k4 = (f_f + f_r) * inv_m - v * s
            l4 = (a * f_f - b * f_r) * inv_iz

            vy += sixth * (k1 + 2.0 * (k2 + k3) + k4)
            r += sixth * (l1 + 2.0 * (l2 + l3) + l4)

        self._v_y = vy
        self.yaw_rate = r
        self._outputs(v)
