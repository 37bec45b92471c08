"""EpsSystem: the controller and the plant in one component, for coarse masters.

The torque loop is closed inside, the controller sampling at its own ``Ts`` whatever the
communication step, so a vehicle master can couple at 1 ms or coarser.

The details: ``docs/models.md``, "EpsSystem: timing and tau_s_vib".
"""

import dataclasses
import math

from .base import Core
from .controller import CONTROLLER, ControllerCore
from .plant import PLANT, PlantCore
from .variables import ComponentSpec, Variable

__all__ = ["SYSTEM", "SystemCore", "VIBRATION_BAND_HZ", "butterworth_band_pass", "band_pass_design"]

#: Pass band of the vibration index (Hz); ``cosim.scenarios.metrics.VIBRATION_BAND_HZ`` is the same.
VIBRATION_BAND_HZ = (15.0, 100.0)
_BAND_ORDER = 4


def _tau_a_ref():
    # The separate controller's tau_a_ref feeds through from tau_s and v_car:
    # the step samples the values set for its start.  Here tau_s is internal
    # (a state), but the held v_car still sets K_v at the step's first sample,
    # which falls at its start when the step begins on the sample grid: the
    # reference after the step depends on v_car without passing through a
    # state, however short the step.  After initialisation it is 0.
    var = CONTROLLER["tau_a_ref"]
    return dataclasses.replace(
        var, depends_on=("v_car",), initial_depends_on=(),
        description=var.description + "; the value in force at the end of the step (held since the last sample)")


SYSTEM = ComponentSpec(
    model_name="EpsSystem",
    instance_name="system",
    description=(
        "EPS controller and steering plant in one component, their torque loop closed inside at the "
        "controller's sample time Ts whatever the communication step; the driver torque, load torque "
        "and speed are held over each communication step. Parameters, inputs and outputs as "
        f"{PLANT.model_name} and {CONTROLLER.model_name}, same names."
    ),
    variables=(
        *PLANT.parameters,
        *CONTROLLER.parameters,
        Variable("vib_start", "parameter", 0.0, "s",
                 "Start of the tau_s_vib window: the RMS counts the controller samples taken at t >= vib_start"),
        PLANT["tau_h"],
        PLANT["tau_l"],
        CONTROLLER["v_car"],
        *PLANT.outputs,
        _tau_a_ref(),
        Variable("tau_s_vib", "output", 0.0, "N.m",
                 "Vibration of tau_s: RMS over the samples t >= vib_start of the controller's tau_s samples "
                 "band-passed 15-100 Hz (4th-order Butterworth, applied twice causally, the power response "
                 "of the vibration index's zero-phase filter); 0 before the first sample in the window"),
    ),
)


def butterworth_band_pass(order, band, sample_time):
    """Second-order sections of the digital Butterworth band-pass, stdlib only.

    The same filter as ``scipy.signal.butter(order, band, "bandpass",
    fs=1/sample_time)``.  Each section is ``(b0, b1, b2, a1, a2)`` of
    ``(b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)``; there are
    ``order`` of them, each with one zero at ``z = 1`` and one at ``z = -1``
    (designed by :func:`band_pass_design`).
    """
    b0 = [0.0] * order
    a1 = [0.0] * order
    a2 = [0.0] * order
    if band_pass_design(order, band[0], band[1], sample_time, b0, a1, a2) != order:
        raise ValueError(f"band {band} Hz at {sample_time:g} s gives real poles; it has no {order} pole pairs")
    return [(b0[i], 0.0, -b0[i], a1[i], a2[i]) for i in range(order)]


def band_pass_design(order: int, low_hz: float, high_hz: float, sample_time: float, b0: list, a1: list,
                     a2: list) -> int:
    """The Butterworth band-pass's ``b0``, ``a1``, ``a2`` of each section into the lists given
    (``order`` long); returns the number of pole pairs (``order`` unless the band is past Nyquist).

    The analog prototype's poles, the low-pass to band-pass transform at the
    pre-warped band edges, then the bilinear transform, in real arithmetic
    (complex numbers as pairs) with only sin, cos, tan, sqrt and pow: the
    native FMU's C is translated from it.
    """
    fs2 = 2.0 / sample_time
    low = fs2 * math.tan(math.pi * low_hz * sample_time)
    high = fs2 * math.tan(math.pi * high_hz * sample_time)
    width = high - low
    centre2 = low * high
    found = 0  # pole pairs in the upper half plane
    den_re = 1.0  # the product of (fs2 - p) over every pole p
    den_im = 0.0
    for m in range(-order + 1, order, 2):
        angle = math.pi * m / (2 * order)
        # half = p_prototype*width/2 with p_prototype = -exp(j*angle)
        half_re = -math.cos(angle) * width / 2.0
        half_im = -math.sin(angle) * width / 2.0
        # root = sqrt(half^2 - centre2), principal branch
        arg_re = half_re * half_re - half_im * half_im - centre2
        arg_im = 2.0 * half_re * half_im
        modulus = math.sqrt(arg_re * arg_re + arg_im * arg_im)
        root_re = math.sqrt((modulus + arg_re) / 2.0)
        root_im = math.sqrt((modulus - arg_re) / 2.0)
        if arg_im < 0.0:
            root_im = -root_im
        for k in range(2):  # the poles half + root and half - root
            if k == 0:
                x = half_re + root_re
                y = half_im + root_im
            else:
                x = half_re - root_re
                y = half_im - root_im
            d_re = fs2 - x
            product_re = den_re * d_re + den_im * y
            den_im = den_im * d_re - den_re * y
            den_re = product_re
            if y > 0.0:
                if found < order:
                    # z = (fs2 + p)/(fs2 - p); the section's denominator is 1 - 2 Re(z) z^-1 + |z|^2 z^-2
                    q = d_re * d_re + y * y
                    z_re = ((fs2 + x) * d_re - y * y) / q
                    a1[found] = -2.0 * z_re
                    a2[found] = ((fs2 + x) * (fs2 + x) + y * y) / q
                found += 1
    if found != order:
        return found
    # scipy's bilinear gain: k * prod(fs2 - zeros) / prod(fs2 - poles), order zeros at s = 0.
    gain = math.pow(width * fs2, order) / den_re
    scale = math.pow(abs(gain), 1.0 / order)
    for i in range(order):
        b0[i] = scale if i or gain > 0.0 else -scale
    return found


class SystemCore(Core):
    """Time-domain core of :data:`SYSTEM`; see the module docstring."""

    SPEC = SYSTEM
    # What a step changes besides the outputs: the vibration filter (changed in
    # place: the snapshot's list is a copy) and sums, and the inner cores.
    _SAMPLE_TIME = "Ts"
    _STEP_STATE = ("_vib_memory", "_vib_sum", "_vib_count")
    _STEP_LISTS = ("_vib_memory",)
    _INNER_CORES = (("_plant", PlantCore), ("_controller", ControllerCore))

    def _inner_cores(self):
        plant = PlantCore()
        for var in PLANT.parameters:
            setattr(plant, var.name, getattr(self, var.name))
        controller = ControllerCore()
        for var in CONTROLLER.parameters:
            setattr(controller, var.name, getattr(self, var.name))
        plant.tau_h = self.tau_h
        plant.tau_l = self.tau_l
        controller.v_car = self.v_car
        return plant, controller

    def _extra_problems(self):
        found = []
        for core in self._inner_cores():
            found.extend(core._extra_problems())
        nyquist = 0.5 / self.Ts
        if not VIBRATION_BAND_HZ[1] < nyquist:
            found.append(f"Ts = {self.Ts!r} is too long for tau_s_vib's {VIBRATION_BAND_HZ[0]:g}-"
                         f"{VIBRATION_BAND_HZ[1]:g} Hz band: it must be < {0.5 / VIBRATION_BAND_HZ[1]:g} s")
        return found

    @classmethod
    def restored_problem(cls, state):
        if state["_vib_sum"] < 0.0 or state["_vib_count"] < 0:
            return "its vibration sums are not a sum of squares from 0 and a count from 0"
        return None

    def _setup(self):
        self._inner_setup()
        self._tolerance = self._controller._tolerance
        self._vib_memory = [0.0] * (2 * len(self._vib_coefficients) // 3)
        self._vib_sum = 0.0
        self._vib_count = 0
        self._outputs_from_inner()
        self.tau_s_vib = 0.0

    def _inner_setup(self):
        """The inner cores from the parameters, set up, and the band-pass's coefficients (in the
        native FMU's C by hand, ``eps_system_checks.c``: it sets struct fields by name)."""
        plant, controller = self._inner_cores()
        plant.initialize(self.start_time)
        controller.initialize(self.start_time)
        self._plant = plant
        self._controller = controller
        sections = butterworth_band_pass(_BAND_ORDER, VIBRATION_BAND_HZ, self.Ts)
        # Twice the band-pass: eight sections, (b0, a1, a2) each (b1 = 0, b2 = -b0).
        self._vib_coefficients = [c for section in sections + sections
                                  for c in (section[0], section[3], section[4])]

    def _outputs_from_inner(self):
        plant = self._plant
        self.theta_1 = plant.theta_1
        self.omega_1 = plant.omega_1
        self.theta_2 = plant.theta_2
        self.omega_2 = plant.omega_2
        self.tau_s = plant.tau_s
        self.tau_a = plant.tau_a
        self.tau_a_ref = self._controller.tau_a_ref

    def step(self, t, h):
        plant = self._plant
        controller = self._controller
        plant.tau_h = self.tau_h
        plant.tau_l = self.tau_l
        controller.v_car = self.v_car
        ts = self.Ts
        tol = self._tolerance
        vib_start = self.vib_start - tol
        coefficients = self._vib_coefficients
        memory = self._vib_memory
        vib_sum = self._vib_sum
        vib_count = self._vib_count
        done = 0.0
        while True:
            now = t + done
            sample = controller._next_sample
            if sample <= now + tol:
                tau_s = plant.tau_s
                controller.tau_s = tau_s
                # Every sample due by now: one, unless the master skipped time (then the
                # overdue ones take this tau_s, as the separate controller takes them).
                controller.step(sample, now - sample + 2.0 * tol)
                plant.tau_a_ref = controller.tau_a_ref
                # The vibration filter: eight sections, transposed direct form II.
                y = tau_s
                j = 0
                m = 0
                for _ in range(8):
                    b0 = coefficients[j]
                    a1 = coefficients[j + 1]
                    a2 = coefficients[j + 2]
                    out = b0 * y + memory[m]
                    memory[m] = memory[m + 1] - a1 * out
                    memory[m + 1] = -b0 * y - a2 * out
                    y = out
                    j += 3
                    m += 2
                if sample >= vib_start:
                    vib_sum += y * y
                    vib_count += 1
            remaining = h - done
            piece = controller._next_sample - now
            last = piece >= remaining - tol
            if last:
                # Exactly h when the step is one piece (h = Ts: the separate plant's step).
                piece = remaining
                if done > 0.0 and -tol <= piece - ts <= tol:
                    piece = ts
            elif -tol <= piece - ts <= tol:
                piece = ts
            plant.step(now, piece)
            if last:
                break
            done += piece
        self._vib_sum = vib_sum
        self._vib_count = vib_count
        self._outputs_from_inner()
        if vib_count:
            self.tau_s_vib = math.sqrt(vib_sum / vib_count)

    def get_state(self):
        state = {key: value for key, value in self.__dict__.items() if key not in ("_plant", "_controller")}
        state = {key: (list(value) if isinstance(value, (list, tuple)) else value) for key, value in state.items()}
        if "_plant" in self.__dict__:
            state["_plant"] = self._plant.get_state()
            state["_controller"] = self._controller.get_state()
        return state

    def set_state(self, state):
        state = dict(state)
        inner = state.pop("_plant", None), state.pop("_controller", None)
        super().set_state(state)
        if inner[0] is not None:
            self._plant = PlantCore()
            self._plant.set_state(inner[0])
            self._controller = ControllerCore()
            self._controller.set_state(inner[1])
