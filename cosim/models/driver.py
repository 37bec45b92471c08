"""An angle-driven driver: PD tracking of a steering-wheel angle command.

``tau_h = Kp*(theta_ref - theta_1) + Kd*(theta_ref' - omega_1)``, the command ``theta_ref(t)``
one of five manoeuvres (sine, step steer, ramp, sine with dwell, table) chosen by ``manoeuvre``.

The details: ``docs/models.md``, "Driver: manoeuvres, timing, bounds".
"""

import math

from .base import Core
from .variables import ComponentSpec, Variable

__all__ = [
    "DRIVER", "DriverCore", "parse_angle_table", "table_problem",
    "MANOEUVRE_AUTO", "MANOEUVRE_SINE", "MANOEUVRE_STEP", "MANOEUVRE_RAMP", "MANOEUVRE_SINE_DWELL",
    "MANOEUVRE_TABLE", "MANOEUVRES", "MAX_ANGLE", "MAX_RATE", "MAX_FREQUENCY", "MAX_TABLE_ENTRIES",
]

MANOEUVRE_AUTO = 0
MANOEUVRE_SINE = 1
MANOEUVRE_STEP = 2
MANOEUVRE_RAMP = 3
MANOEUVRE_SINE_DWELL = 4
MANOEUVRE_TABLE = 5

#: Manoeuvre name -> value of the ``manoeuvre`` parameter.
MANOEUVRES = {"auto": MANOEUVRE_AUTO, "sine": MANOEUVRE_SINE, "step": MANOEUVRE_STEP, "ramp": MANOEUVRE_RAMP,
              "sine-with-dwell": MANOEUVRE_SINE_DWELL, "table": MANOEUVRE_TABLE}

#: Largest steering-wheel angle of a command, rad (720 deg).
MAX_ANGLE = 4.0 * math.pi
#: Largest rate of a command (ramp rate, step rise, table slope), rad/s (about 5730 deg/s).
MAX_RATE = 100.0
#: Highest sine frequency, Hz.
MAX_FREQUENCY = 100.0
#: Most entries of an angle table.
MAX_TABLE_ENTRIES = 100_000

DRIVER = ComponentSpec(
    model_name="Driver",
    instance_name="driver",
    description=(
        "Angle-driven driver: a PD law on the steering-wheel angle tracks an angle command (sine, "
        "step steer, ramp, sine with dwell or a table) and produces the driver torque."
    ),
    variables=(
        Variable("manoeuvre", "parameter", MANOEUVRE_AUTO, "",
                 "Angle command: 0 = table if angle_table is given, else sine; 1 = sine; 2 = step steer; "
                 "3 = ramp; 4 = sine with dwell; 5 = table", type="Integer", min=0, max=5),
        Variable("Kp", "parameter", 20.0, "N.m/rad", "Proportional gain of the driver's angle tracking",
                 min=0.0, max=1e4),
        Variable("Kd", "parameter", 1.0, "N.m.s/rad", "Derivative gain of the driver's angle tracking",
                 min=0.0, max=1e3),
        Variable("amplitude", "parameter", math.radians(120.0), "rad",
                 "Sine and sine-with-dwell amplitude; step size of the step steer; ramp: the change at "
                 "which it holds (0: no hold)", min=-MAX_ANGLE, max=MAX_ANGLE),
        Variable("frequency", "parameter", 0.5, "Hz", "Frequency of the sine and of the sine with dwell",
                 min=0.0, max=MAX_FREQUENCY),
        Variable("offset", "parameter", 0.0, "rad",
                 "Angle before the manoeuvre starts, added to it (not to the table)",
                 min=-MAX_ANGLE, max=MAX_ANGLE),
        Variable("t_start", "parameter", 0.0, "s",
                 "Time at which the sine, step steer, ramp or sine with dwell starts", min=0.0),
        Variable("rise_time", "parameter", 0.2, "s",
                 "Step steer: time of the linear rise to the full step (0: an ideal step)", min=0.0),
        Variable("rate", "parameter", 0.5, "rad/s", "Ramp: rate of the steering-wheel angle",
                 min=-MAX_RATE, max=MAX_RATE),
        Variable("dwell_time", "parameter", 0.5, "s",
                 "Sine with dwell: how long the second peak is held", min=0.0),
        Variable("angle_table", "parameter", "", "",
                 "Angle command as 'time,angle; time,angle; ...' (s, rad), times increasing, at most "
                 f"{MAX_TABLE_ENTRIES} entries; used by manoeuvre 5, and by 0 when not empty", type="String"),
        Variable("theta_1", "input", 0.0, "rad", "Steering-wheel angle"),
        Variable("omega_1", "input", 0.0, "rad/s", "Steering-wheel angular velocity"),
        Variable("tau_h", "output", 0.0, "N.m", "Driver torque on the steering wheel over the step that "
                 "starts: the PD law at its start", depends_on=("theta_1", "omega_1")),
        Variable("theta_ref", "output", 0.0, "rad", "Steering-wheel angle command at the current time"),
    ),
)


def table_problem(times, angles):
    """The first problem of a table given as two lists, as ``(index, message)``, or ``None``.

    ``index`` is the 0-based entry at fault; ``message`` names it as
    "entry N" (1-based).  The rules: at most :data:`MAX_TABLE_ENTRIES`
    entries (at least one), all finite, angles within :data:`MAX_ANGLE`,
    times strictly increasing, and no slope beyond :data:`MAX_RATE`.
    """
    if not times:
        return 0, "has no 'time,angle' entries"
    if len(times) > MAX_TABLE_ENTRIES:
        return MAX_TABLE_ENTRIES, f"has more than {MAX_TABLE_ENTRIES} entries"
    for i, (t, angle) in enumerate(zip(times, angles)):
        if not (math.isfinite(t) and math.isfinite(angle)):
            return i, f"entry {i + 1} ({t!r}, {angle!r}) is not finite"
        if abs(angle) > MAX_ANGLE:
            return i, f"entry {i + 1}: the angle {angle!r} rad is beyond +-{MAX_ANGLE:.6g} rad (720 deg)"
        if i and not t > times[i - 1]:
            return i, f"times must increase: entry {i + 1} has {t!r} after {times[i - 1]!r}"
        if i and abs(angle - angles[i - 1]) > MAX_RATE * (t - times[i - 1]):
            return i, (f"entry {i + 1}: the angle changes faster than {MAX_RATE:g} rad/s since the entry before "
                       f"({angles[i - 1]!r} rad at {times[i - 1]!r} s, {angle!r} rad at {t!r} s)")
    return None


def parse_angle_table(text):
    """Parse ``"t,angle; t,angle; ..."`` into two lists of floats.

    Raises
    ------
    ValueError
        Naming the malformed entry, or the first problem of
        :func:`table_problem` (non-finite, out of bounds, times not
        increasing, too steep, too many entries).
    """
    entries = [part for part in text.split(";") if part.strip()]
    if len(entries) > MAX_TABLE_ENTRIES:
        raise ValueError(f"angle_table has more than {MAX_TABLE_ENTRIES} entries")
    times, angles = [], []
    for number, entry in enumerate(entries):
        fields = entry.split(",")
        if len(fields) != 2:
            raise ValueError(f"angle_table entry {number + 1} {entry.strip()!r} is not 'time,angle'")
        try:
            t, angle = float(fields[0]), float(fields[1])
        except ValueError:
            raise ValueError(f"angle_table entry {number + 1} {entry.strip()!r} is not numeric") from None
        times.append(t)
        angles.append(angle)
    problem = table_problem(times, angles)
    if problem is not None:
        raise ValueError(f"angle_table {problem[1]}")
    return times, angles


class DriverCore(Core):
    """Time-domain core of :data:`DRIVER`; see the module docstring."""

    SPEC = DRIVER
    # The table search's interval: a step moves it, so a refused step puts it back.
    _STEP_STATE = ("_k",)

    def _extra_problems(self):
        kind = self._chosen()
        if kind == MANOEUVRE_TABLE or self.angle_table.strip():
            if kind == MANOEUVRE_TABLE and not self.angle_table.strip():
                return ["manoeuvre 5 (table) needs an angle_table"]
            if kind != MANOEUVRE_TABLE:
                return [f"angle_table is given but manoeuvre {self.manoeuvre} does not use it; "
                        "use manoeuvre 5 (or 0) for the table, or leave angle_table empty"]
            try:
                parse_angle_table(self.angle_table)
            except ValueError as error:
                return [str(error)]
        if kind == MANOEUVRE_STEP and self.rise_time > 0.0 and abs(self.amplitude) > MAX_RATE * self.rise_time:
            return [f"step steer: amplitude {self.amplitude!r} rad over rise_time {self.rise_time!r} s rises "
                    f"faster than {MAX_RATE:g} rad/s; make rise_time >= {abs(self.amplitude) / MAX_RATE:.3g} s "
                    "(or 0 for an ideal step)"]
        if kind == MANOEUVRE_RAMP:
            if self.rate == 0.0:
                return ["ramp: rate must not be 0"]
            if self.amplitude != 0.0 and (self.amplitude > 0.0) != (self.rate > 0.0):
                return [f"ramp: rate {self.rate!r} rad/s moves away from the hold at amplitude "
                        f"{self.amplitude!r} rad; give them the same sign (or amplitude 0 for no hold)"]
        if kind == MANOEUVRE_SINE_DWELL and not self.frequency > 0.0:
            return ["sine with dwell: frequency must be > 0 Hz"]
        return []

    def _chosen(self):
        """The manoeuvre that runs (``manoeuvre`` 0 resolved to the table or the sine)."""
        if self.manoeuvre != MANOEUVRE_AUTO:
            return self.manoeuvre
        return MANOEUVRE_TABLE if self.angle_table.strip() else MANOEUVRE_SINE

    def _setup(self):
        self._load()
        self._k = 1
        self._omega = 2.0 * math.pi * self.frequency
        ref, rate = self.command(self.start_time)
        self.theta_ref = ref
        self.tau_h = self.Kp * (ref - self.theta_1) + self.Kd * (rate - self.omega_1)

    def _load(self):
        """The manoeuvre that runs and its table, parsed from ``angle_table`` (in the native FMU's
        C by hand, ``eps_driver_checks.c``: it parses text)."""
        self._kind = self._chosen()
        if self._kind == MANOEUVRE_TABLE:
            self._times, self._angles = parse_angle_table(self.angle_table)
        else:
            self._times, self._angles = [], []

    def command(self, t):
        """The angle command and its time derivative at ``t``."""
        kind = self._kind
        if kind == MANOEUVRE_TABLE:
            ref, rate = self._table(t)
            return ref, rate
        s = t - self.t_start
        if s < 0.0:
            return self.offset, 0.0
        if kind == MANOEUVRE_SINE:
            phase = self._omega * s
            return (self.offset + self.amplitude * math.sin(phase),
                    self.amplitude * self._omega * math.cos(phase))
        if kind == MANOEUVRE_STEP:
            rise = self.rise_time
            if s >= rise:
                return self.offset + self.amplitude, 0.0
            slope = self.amplitude / rise
            return self.offset + slope * s, slope
        if kind == MANOEUVRE_RAMP:
            rate = self.rate
            if self.amplitude != 0.0 and s >= self.amplitude / rate:
                return self.offset + self.amplitude, 0.0
            return self.offset + rate * s, rate
        # MANOEUVRE_SINE_DWELL
        frequency = self.frequency
        dwell = self.dwell_time
        q = 0.75 / frequency
        if s < q:
            phase = self._omega * s
        elif s < q + dwell:
            return self.offset - self.amplitude, 0.0
        elif s < 1.0 / frequency + dwell:
            phase = self._omega * (s - dwell)
        else:
            return self.offset, 0.0
        return (self.offset + self.amplitude * math.sin(phase),
                self.amplitude * self._omega * math.cos(phase))

    def _table(self, t):
        times = self._times
        angles = self._angles
        if t <= times[0]:
            return angles[0], 0.0
        last = len(times) - 1
        if t >= times[last]:
            return angles[last], 0.0
        k = self._k
        if not (times[k - 1] < t <= times[k]):
            if k < last and times[k] < t <= times[k + 1]:
                k += 1
            else:  # bisect_left(times, t, 1, last)
                lo = 1
                hi = last
                while lo < hi:
                    mid = (lo + hi) // 2
                    if times[mid] < t:
                        lo = mid + 1
                    else:
                        hi = mid
                k = lo
            self._k = k
        slope = (angles[k] - angles[k - 1]) / (times[k] - times[k - 1])
        return angles[k - 1] + slope * (t - times[k - 1]), slope

    def step(self, t, h):
        ref, rate = self.command(t)
        self.tau_h = self.Kp * (ref - self.theta_1) + self.Kd * (rate - self.omega_1)
        ref, rate = self.command(t + h)
        self.theta_ref = ref
