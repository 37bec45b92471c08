"""The EPS controller: deadband torque map and lead-lag cascade, sampled.

Torque map (paper eq. 15 made odd-symmetric)::

    tau_a* = sign(tau_s) * K_v(v_car) * max(|tau_s| - tau_s0, 0)

``K_v`` is interpolated linearly in a speed table at ``|v_car|`` (reversing
counts as speed, as in the tire's automatic mode), held constant beyond its
ends.  The map output passes through up to :data:`MAX_SECTIONS` first-order
sections ``G_i(s) = (s/z_i + 1)/(s/p_i + 1)``, each discretised with the
Tustin rule at the sample time ``Ts``, and is limited to ``+-tau_a_max``.

Timing: samples fall at ``start_time + k*Ts``.  ``step(t, h)`` takes every
sample in ``[t, t + h)`` with the inputs as set for ``t`` and holds the last
result, so after ``step(t, h)`` the output is the value to apply over
``[t, t + h]``: direct feedthrough from ``tau_s`` and no extra delay.
"""

from .base import Core
from .variables import ComponentSpec, Variable

__all__ = ["CONTROLLER", "ControllerCore", "MAX_SECTIONS", "KV_TABLE_SIZE", "DEFAULT_SECTIONS"]

MAX_SECTIONS = 4
KV_TABLE_SIZE = 6

#: Paper Table IV, controller 4 (p, z) in rad/s: the paper's optimised design.
DEFAULT_SECTIONS = ((1000.0, 55.3), (6.0, 32.7), (713.0, 80.2))

# Speed table: v_car in m/s (0, 10, 30, 60, 100, 150 km/h) and K_v falling with speed.
_KV_SPEEDS = (0.0, 2.7778, 8.3333, 16.6667, 27.7778, 41.6667)
_KV_GAINS = (35.0, 25.0, 15.0, 8.0, 5.0, 4.0)


# Physical ranges: far outside any EPS controller, but inside them the Tustin
# coefficients 2/(Ts*p) and the torque map stay finite for any finite input
# that the plant can produce.
_FREQUENCY = {"min": 1e-6, "max": 1e8}


def _section_variables():
    found = []
    for i in range(1, MAX_SECTIONS + 1):
        p, z = DEFAULT_SECTIONS[i - 1] if i <= len(DEFAULT_SECTIONS) else (1.0, 1.0)
        found.append(Variable(
            f"p_{i}", "parameter", p, "rad/s",
            f"Pole of lead-lag section {i}, (s/z_{i} + 1)/(s/p_{i} + 1); used when n_sections >= {i}",
            **_FREQUENCY))
        found.append(Variable(
            f"z_{i}", "parameter", z, "rad/s",
            f"Zero of lead-lag section {i}; used when n_sections >= {i}",
            **_FREQUENCY))
    return found


def _table_variables():
    found = []
    for i in range(1, KV_TABLE_SIZE + 1):
        found.append(Variable(
            f"kv_speed_{i}", "parameter", _KV_SPEEDS[i - 1], "m/s",
            f"Vehicle speed of K_v table point {i}; speeds must increase strictly", min=-1e3, max=1e3))
        found.append(Variable(
            f"kv_gain_{i}", "parameter", _KV_GAINS[i - 1], "1",
            f"Torque-map gain K_v at table point {i}", min=0.0, max=1e6))
    return found


CONTROLLER = ComponentSpec(
    model_name="EpsController",
    instance_name="controller",
    description=(
        "EPS controller ECU: odd-symmetric deadband assist torque map with speed-dependent "
        "gain K_v, followed by a cascade of Tustin-discretised lead-lag sections, sampled "
        "at Ts and held, with an output limit (Lee, Kim, Kim, IEEE TCST 2017, eqs. 15-17)."
    ),
    variables=(
        Variable("tau_s0", "parameter", 2.0, "N.m", "Deadband of the torque map", min=0.0, max=1e6),
        Variable("n_sections", "parameter", len(DEFAULT_SECTIONS), "",
                 f"Number of lead-lag sections in use, 0 to {MAX_SECTIONS}", type="Integer",
                 min=0, max=MAX_SECTIONS),
        *_section_variables(),
        Variable("kv_points", "parameter", KV_TABLE_SIZE, "",
                 f"Number of K_v table points in use, 1 to {KV_TABLE_SIZE}", type="Integer",
                 min=1, max=KV_TABLE_SIZE),
        *_table_variables(),
        Variable("Ts", "parameter", 1e-4, "s", "Sample time of the controller, 1e-7 s (10 MHz) to 1 s", min=1e-7, max=1.0),
        Variable("tau_a_max", "parameter", 1000.0, "N.m",
                 "Limit of the assist torque reference; the default is far above the ~50 N.m the "
                 "parking scenario needs, as in the paper, so that an unstable loop shows as divergence",
                 min=0.0, min_exclusive=True, max=1e12),
        Variable("tau_s", "input", 0.0, "N.m", "Measured torque-sensor torque"),
        Variable("v_car", "input", 0.0, "m/s", "Vehicle speed"),
        # Both are 0 after initialisation: the first sample is taken by the first step.
        Variable("tau_a_ref", "output", 0.0, "N.m",
                 "Assist torque reference to the motor, at the column", depends_on=("tau_s", "v_car"),
                 initial_depends_on=()),
        Variable("tau_a_map", "output", 0.0, "N.m",
                 "Torque-map output tau_a* before the compensator", depends_on=("tau_s", "v_car"),
                 initial_depends_on=()),
        Variable("K_v", "output", _KV_GAINS[0], "1", "Torque-map gain in use at the current speed",
                 depends_on=("v_car",)),
    ),
)


def tustin_section(p, z, ts):
    """Tustin coefficients ``(b0, b1, a1)`` of ``(s/z + 1)/(s/p + 1)``.

    The difference equation is ``y_k = b0*u_k + b1*u_{k-1} - a1*y_{k-1}``.
    """
    cz = 2.0 / (ts * z)
    cp = 2.0 / (ts * p)
    a0 = 1.0 + cp
    return (1.0 + cz) / a0, (1.0 - cz) / a0, (1.0 - cp) / a0


class ControllerCore(Core):
    """Time-domain core of :data:`CONTROLLER`; see the module docstring."""

    SPEC = CONTROLLER
    # A step replaces the section memories with a new list (never changes the
    # old one), so that saving the state before a step costs no copy.
    _SAMPLE_TIME = "Ts"
    _STEP_STATE = ("_memory", "_sample_count", "_next_sample")
    _STEP_LISTS = ("_memory",)

    def _extra_problems(self):
        found = []
        speeds = [getattr(self, f"kv_speed_{i}") for i in range(1, self.kv_points + 1)]
        for i in range(1, len(speeds)):
            if not speeds[i] > speeds[i - 1]:
                found.append(
                    f"kv_speed_{i + 1} = {speeds[i]!r} must be > kv_speed_{i} = {speeds[i - 1]!r}: "
                    "the K_v speed table must increase strictly")
        return found

    def _setup(self):
        self._tables()
        # Transposed direct form II: one memory per section.
        self._memory = [0.0] * self.n_sections
        self._sample_count = 0
        self._next_sample = self.start_time
        self._tolerance = 1e-6 * self.Ts
        self.K_v = self._gain_at(abs(self.v_car))
        self.tau_a_map = 0.0
        self.tau_a_ref = 0.0

    def _tables(self):
        """The sections' Tustin coefficients and the K_v table in use, as lists."""
        ts = self.Ts
        self._coefficients = [0.0] * (3 * self.n_sections)
        for i in range(self.n_sections):
            b0, b1, a1 = tustin_section(getattr(self, f"p_{i + 1}"), getattr(self, f"z_{i + 1}"), ts)
            self._coefficients[3 * i] = b0
            self._coefficients[3 * i + 1] = b1
            self._coefficients[3 * i + 2] = a1
        self._speeds = [0.0] * self.kv_points
        self._gains = [0.0] * self.kv_points
        for i in range(self.kv_points):
            self._speeds[i] = getattr(self, f"kv_speed_{i + 1}")
            self._gains[i] = getattr(self, f"kv_gain_{i + 1}")

    @classmethod
    def restored_problem(cls, state):
        count = state["_sample_count"]
        if count < 0 or state["_next_sample"] != state["start_time"] + count * state["Ts"]:
            return "its sample count is not a whole number from 0, or its next sample is not where that count puts it"
        if len(state["_memory"]) != state["n_sections"]:
            return "its filter memory does not have one number per section"
        return None

    def _gain_at(self, v):
        speeds = self._speeds
        gains = self._gains
        if v <= speeds[0]:
            return gains[0]
        last = len(speeds) - 1
        if v >= speeds[last]:
            return gains[last]
        i = 1
        while speeds[i] < v:
            i += 1
        v0 = speeds[i - 1]
        return gains[i - 1] + (gains[i] - gains[i - 1]) * (v - v0) / (speeds[i] - v0)

    def step(self, t, h):
        end = t + h - self._tolerance
        if self._next_sample > end:
            return
        tau_s = self.tau_s
        kv = self._gain_at(abs(self.v_car))
        excess = abs(tau_s) - self.tau_s0
        if excess > 0.0:
            u = kv * excess if tau_s > 0.0 else -kv * excess
        else:
            u = 0.0
        coefficients = self._coefficients
        memory = self._memory[:]
        n = len(memory)
        ts = self.Ts
        start = self.start_time
        k = self._sample_count
        y = u
        while True:
            y = u
            j = 0
            for i in range(n):
                b0 = coefficients[j]
                b1 = coefficients[j + 1]
                a1 = coefficients[j + 2]
                out = b0 * y + memory[i]
                memory[i] = b1 * y - a1 * out
                y = out
                j += 3
            k += 1
            next_sample = start + k * ts
            if next_sample > end:
                break
        self._memory = memory
        self._sample_count = k
        self._next_sample = next_sample
        limit = self.tau_a_max
        if y > limit:
            y = limit
        elif y < -limit:
            y = -limit
        self.K_v = kv
        self.tau_a_map = u
        self.tau_a_ref = y
