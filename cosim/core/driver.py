"""An angle-driven driver: PD tracking of a steering-wheel angle command.

``tau_h = Kp*(theta_ref - theta_1) + Kd*(theta_ref' - omega_1)``
(spec section 5).  The command is ``offset + amplitude*sin(2*pi*frequency*t)``,
or, when ``angle_table`` is not empty, linear interpolation in a table of
``time,angle`` pairs separated by ``;`` (s, rad), held beyond its ends, e.g.
``"0,0; 1,0.5; 3,0.5; 4,0"``.

``step(t, h)`` evaluates the law at ``t`` with the inputs set for ``t``; the
output then applies over ``[t, t + h]``.
"""

import math

from .base import Core
from .variables import ComponentSpec, Variable

__all__ = ["DRIVER", "DriverCore", "parse_angle_table"]

DRIVER = ComponentSpec(
    model_name="Driver",
    instance_name="driver",
    description=(
        "Angle-driven driver: a PD law on the steering-wheel angle tracks a sine or a "
        "tabulated angle command and produces the driver torque."
    ),
    variables=(
        Variable("Kp", "parameter", 20.0, "N.m/rad", "Proportional gain of the driver's angle tracking", min=0.0),
        Variable("Kd", "parameter", 1.0, "N.m.s/rad", "Derivative gain of the driver's angle tracking", min=0.0),
        Variable("amplitude", "parameter", math.radians(120.0), "rad", "Amplitude of the sine angle command"),
        Variable("frequency", "parameter", 0.5, "Hz", "Frequency of the sine angle command", min=0.0),
        Variable("offset", "parameter", 0.0, "rad", "Constant added to the sine angle command"),
        Variable("angle_table", "parameter", "", "",
                 "Angle command as 'time,angle; time,angle; ...' (s, rad), times increasing; "
                 "empty for the sine command", type="String"),
        Variable("theta_1", "input", 0.0, "rad", "Steering-wheel angle"),
        Variable("omega_1", "input", 0.0, "rad/s", "Steering-wheel angular velocity"),
        Variable("tau_h", "output", 0.0, "N.m", "Driver torque on the steering wheel",
                 depends_on=("theta_1", "omega_1")),
        Variable("theta_ref", "output", 0.0, "rad", "Steering-wheel angle command"),
    ),
)


def parse_angle_table(text):
    """Parse ``"t,angle; t,angle; ..."`` into two lists of floats.

    Raises
    ------
    ValueError
        Naming the malformed entry, or the first time that does not increase.
    """
    times, angles = [], []
    for number, entry in enumerate(part for part in text.split(";") if part.strip()):
        fields = entry.split(",")
        if len(fields) != 2:
            raise ValueError(f"angle_table entry {number + 1} {entry.strip()!r} is not 'time,angle'")
        try:
            t, angle = float(fields[0]), float(fields[1])
        except ValueError:
            raise ValueError(f"angle_table entry {number + 1} {entry.strip()!r} is not numeric") from None
        if not (math.isfinite(t) and math.isfinite(angle)):
            raise ValueError(f"angle_table entry {number + 1} {entry.strip()!r} is not finite")
        if times and not t > times[-1]:
            raise ValueError(f"angle_table times must increase: entry {number + 1} has {t!r} after {times[-1]!r}")
        times.append(t)
        angles.append(angle)
    if not times:
        raise ValueError("angle_table has no 'time,angle' entries")
    return times, angles


class DriverCore(Core):
    """Time-domain core of :data:`DRIVER`; see the module docstring."""

    SPEC = DRIVER

    def _extra_problems(self):
        if self.angle_table.strip():
            try:
                parse_angle_table(self.angle_table)
            except ValueError as error:
                return [str(error)]
        return []

    def _setup(self):
        if self.angle_table.strip():
            self._times, self._angles = parse_angle_table(self.angle_table)
        else:
            self._times, self._angles = [], []
        self._omega = 2.0 * math.pi * self.frequency
        self._update(self.start_time)

    def command(self, t):
        """The angle command and its time derivative at ``t``."""
        times = self._times
        if not times:
            phase = self._omega * t
            return (self.offset + self.amplitude * math.sin(phase),
                    self.amplitude * self._omega * math.cos(phase))
        angles = self._angles
        if t <= times[0]:
            return angles[0], 0.0
        last = len(times) - 1
        if t >= times[last]:
            return angles[last], 0.0
        i = 1
        while times[i] < t:
            i += 1
        slope = (angles[i] - angles[i - 1]) / (times[i] - times[i - 1])
        return angles[i - 1] + slope * (t - times[i - 1]), slope

    def _update(self, t):
        ref, rate = self.command(t)
        self.theta_ref = ref
        self.tau_h = self.Kp * (ref - self.theta_1) + self.Kd * (rate - self.omega_1)

    def step(self, t, h):
        self._update(t)
