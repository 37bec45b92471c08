"""The thin FMI adapter shared by the four EPS FMUs.

:class:`CoreSlave` turns a time-domain core (``cosim.core``) into a pythonfmu
``Fmi2Slave``: it registers the core's declared variables with their units
and descriptions, checks parameters at exitInitializationMode, guards
doStep, saves the core's complete state for fmi2GetFMUstate, and writes the
unit definitions and the true output dependencies into the modelDescription.

At build time ``build_fmu.py`` ships this file and the cores under names that
carry the hash of their sources (``eps_fmu_<hash>``, ``eps_core_<hash>``), so
FMUs of different builds, and a host that has ``cosim`` installed, never pick
up each other's modules from ``sys.modules``.
"""

import operator
import sys
import threading
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Integer, Real, String

from cosim.core.variables import UNITS, ParameterError

__all__ = ["CoreSlave", "claim_latest_slave"]

_CAUSALITY = {
    "parameter": Fmi2Causality.parameter,
    "input": Fmi2Causality.input,
    "output": Fmi2Causality.output,
}


class _Attributes:
    """Mixin adding extra attributes (unit, min, max) to the type element."""

    def __init__(self, name, extra, **kwargs):
        super().__init__(name, **kwargs)
        self._extra = extra

    def to_xml(self):
        node = super().to_xml()
        typed = node[0]
        for key, value in self._extra.items():
            typed.set(key, value)
        return node


class _Real(_Attributes, Real):
    pass


class _Integer(_Attributes, Integer):
    pass


class _String(_Attributes, String):
    pass


_CLASSES = {"Real": _Real, "Integer": _Integer, "String": _String}

#: A doStep that would need more internal steps than this (plant RK4
#: sub-steps of h_max, controller samples of Ts) is refused instead of
#: running for hours: 1000 s of simulated time at the default 1e-4 s.
MAX_INTERNAL_STEPS = 10_000_000

# pythonfmu 0.7.0's C++ findClass (PySlaveInstance.cpp) re-executes the script
# module's source on every fmi2Instantiate and then Py_DECREFs the module's
# borrowed __dict__.  A script whose module-level code defines no function
# (like ours) loses a reference per instance, and the dict is freed under the
# module: the second instance in one process crashes.  Each execution of the
# script creates its slave class again, so __init_subclass__ pins the dict
# once per execution, ahead of the DECREF that follows it.
_PINNED_MODULE_DICTS = []

# The slave made last in each thread: the FMU's entry library (status_guard.c)
# claims it right after pythonfmu has made it, to reach its core directly.
_made = threading.local()


def claim_latest_slave():
    """The CoreSlave made last in this thread, once (None if there is none)."""
    slave = getattr(_made, "slave", None)
    _made.slave = None
    return slave


def _fmi_variable(var, core):
    """The pythonfmu variable for declaration ``var``, bound to ``core``."""
    extra = {}
    if var.type == "Real" and var.unit:
        extra["unit"] = var.unit
    if var.type != "String":
        if var.min is not None and not var.min_exclusive:
            extra["min"] = f"{var.min:.16g}" if var.type == "Real" else str(int(var.min))
        if var.max is not None:
            extra["max"] = f"{var.max:.16g}" if var.type == "Real" else str(int(var.max))
    name = var.name
    kwargs = dict(
        causality=_CAUSALITY[var.causality],
        description=var.description,
        getter=lambda: getattr(core, name),
    )
    if var.causality == "parameter":
        kwargs["variability"] = Fmi2Variability.fixed
    else:
        kwargs["variability"] = (Fmi2Variability.continuous if var.type == "Real"
                                 else Fmi2Variability.discrete)
    if var.causality == "output":
        # Calculated, not exact: after initialisation an output depends on the
        # parameters and start inputs (theta_1 = theta_1_start, K_v = K_v(v_car)),
        # so a start value in the XML would be a promise the FMU cannot keep.
        kwargs["initial"] = Fmi2Initial.calculated
    elif var.causality == "parameter":
        convert = var.convert

        def set_parameter(value):
            if core.initialized:
                _refuse_parameter(name)
            setattr(core, name, convert(value))
        kwargs["setter"] = set_parameter
    else:
        convert = var.convert
        kwargs["setter"] = lambda value: setattr(core, name, convert(value))
    return _CLASSES[var.type](name, extra, **kwargs)


def _refuse_parameter(name):
    # pythonfmu turns the exception into fmi2Fatal (the entry library: fmi2Error);
    # the entry library's short way refuses such a set itself and keeps the instance.
    raise ValueError(f"{name} is a parameter (variability fixed): it cannot change after "
                     "fmi2ExitInitializationMode")


class CoreSlave(Fmi2Slave):
    """An FMI 2.0 co-simulation slave over one core.

    Subclasses set ``core_class``; everything else comes from its ``SPEC``.
    Instantiation never fails for a healthy host: parameter problems are
    reported at exitInitializationMode.

    **Statuses.**  pythonfmu 0.7.0 (``src/pythonfmu/fmi2.cpp``,
    ``PySlaveInstance.cpp``) lets Python code produce only three statuses:

    * ``do_step`` returning a true value gives fmi2OK, a false value
      fmi2Discard;
    * a Python exception in *any* callback gives fmi2Fatal, and pythonfmu
      has then already released the Python instance (``cleanPyObject``), so
      that fmi2FreeInstance would release it again;
    * fmi2Error comes only from a C++ exception other than pythonfmu's
      ``fatal_error``, which Python code cannot raise; the return value of
      every callback but ``do_step`` is ignored.

    So a step that cannot be taken (non-finite input, non-finite time, a
    step size that is not finite and > 0 or that would need more than
    :data:`MAX_INTERNAL_STEPS` internal steps, doStep before
    exitInitializationMode, an exception inside the core, a Ctrl-C) returns
    False with an error-level message in the FMI log, and the instance
    stays usable: for the checks made before the step, its state is
    unchanged, so a master may retry, or restore a saved state
    (fmi2SetFMUstate) and retry.  Invalid parameters (or a non-finite start
    time) make exitInitializationMode raise, after an error-level message
    naming each parameter and its allowed range.  On Linux the FMU's entry
    library (``status_guard.c``) turns these into the statuses FMI 2.0
    means: the refused step into **fmi2Error**, the raise into
    **fmi2Error** with every later call on that instance refused but
    fmi2FreeInstance.  pythonfmu passes messages to the logger callback
    only when the FMU was instantiated with loggingOn = fmi2True (and,
    after fmi2SetDebugLogging with categories, only those; ours use
    ``logStatusError``); nothing is printed.
    """

    core_class = None
    author = "eps-cosim"
    license = "MIT"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=4.0, step_size=1e-4)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        module = sys.modules.get(cls.__module__)
        if module is not None:
            _PINNED_MODULE_DICTS.append(vars(module))

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        spec = self.core_class.SPEC
        self.description = spec.description
        self.core = self.core_class()
        self._start_time = 0.0
        for var in spec.variables:
            self.register_variable(_fmi_variable(var, self.core))
        # Value reference = declaration index.  get_real/set_real run on every
        # communication step: they look names up here instead of going through
        # pythonfmu's per-variable isinstance checks and closures.
        self._real_names = [v.name if v.type == "Real" else None for v in spec.variables]
        self._settable_real_names = [v.name if v.type == "Real" and v.causality != "output" else None
                                     for v in spec.variables]
        # The variables that are fixed once initialised (all types), for the entry library.
        self._parameter_names = [v.name if v.causality == "parameter" else None for v in spec.variables]
        self._real_getters = {}
        _made.slave = self

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._start_time = float(start_time)

    def exit_initialization_mode(self):
        start = self._start_time
        if start - start != 0.0:
            self.log(f"start time {start!r} (fmi2SetupExperiment) is not finite", Fmi2Status.error)
            raise ValueError(f"start time {start!r} is not finite")
        core = self.core
        try:
            core.initialize(start)
        except Exception as error:
            # The message must be logged here: pythonfmu's own fatal message
            # loses the exception's text when the log queue is not empty.
            text = str(error) if isinstance(error, ParameterError) else f"{type(error).__name__}: {error}"
            self.log(text, Fmi2Status.error)
            raise
        self._set_limits()

    # Set from the parameters at exitInitializationMode (or at the first step
    # of an instance that was given a state instead).
    _span_limit = None
    _sampled = False
    _refusal = None  # the core's step_refusal(t, h), if it has one

    def _set_limits(self):
        core = self.core
        resolution = getattr(core, "h_max", None) or getattr(core, "Ts", None)
        self._span_limit = MAX_INTERNAL_STEPS * resolution if resolution else sys.float_info.max
        self._sampled = hasattr(core, "_next_sample")
        self._refusal = getattr(core, "step_refusal", None)

    def do_step(self, current_time, step_size):
        core = self.core
        try:
            if not core.initialized:
                self.log("doStep called before exitInitializationMode: call fmi2SetupExperiment, "
                         "fmi2EnterInitializationMode and fmi2ExitInitializationMode first", Fmi2Status.error)
                return False
            if self._span_limit is None:
                self._set_limits()
            if not 0.0 < step_size <= self._span_limit or current_time - current_time != 0.0 \
                    or (self._sampled and current_time + step_size - core._next_sample > self._span_limit):
                self.log(self._step_problem(current_time, step_size), Fmi2Status.error)
                return False
            bad = core.nonfinite_input()
            if bad is not None:
                self.log(f"input {bad[0]} = {bad[1]!r} at t = {current_time!r} is not finite; "
                         "the step was not taken and the state is unchanged", Fmi2Status.error)
                return False
            refusal = self._refusal
            if refusal is not None:
                problem = refusal(current_time, step_size)
                if problem:
                    self.log(f"{problem}; the step was not taken and the state is unchanged", Fmi2Status.error)
                    return False
            core.step(current_time, step_size)
            return True
        except KeyboardInterrupt:
            # A Ctrl-C that lands in the FMU's Python code (a Python host shares
            # its interpreter): pythonfmu would make it fmi2Fatal and release
            # the instance.  Refuse the step instead; the message starts with
            # "KeyboardInterrupt" so that a Python master can stop as interrupted.
            self.log(f"KeyboardInterrupt (Ctrl-C) during doStep(t = {current_time!r}, h = {step_size!r}): "
                     "the step was not completed", Fmi2Status.error)
            return False
        except Exception as error:
            self.log(f"doStep(t = {current_time!r}, h = {step_size!r}) failed: {type(error).__name__}: {error}; "
                     "the state may be partly updated: restore a saved FMU state before retrying",
                     Fmi2Status.error)
            return False

    def _step_problem(self, t, h):
        """Why doStep(t, h) is refused (called only when it is)."""
        if not (h > 0.0 and h - h == 0.0):
            return f"doStep(t = {t!r}, h = {h!r}): the step size must be finite and > 0 s"
        if t - t != 0.0:
            return f"doStep(t = {t!r}, h = {h!r}): the current time must be finite"
        core = self.core
        resolution = getattr(core, "h_max", None) or getattr(core, "Ts", None)
        if self._sampled and h <= self._span_limit:
            return (f"doStep(t = {t!r}, h = {h!r}): the next sample is due at t = {core._next_sample!r}, "
                    f"so this step would take {(t + h - core._next_sample) / resolution:.3g} samples of "
                    f"{resolution:g} s, more than {MAX_INTERNAL_STEPS}; the current time must continue "
                    "from the previous step (or from a restored state)")
        return (f"doStep(t = {t!r}, h = {h!r}): the step would take {h / resolution:.3g} internal steps of "
                f"{resolution:g} s, more than {MAX_INTERNAL_STEPS}; take shorter communication steps")

    def get_real(self, vrs):
        key = tuple(vrs)
        getter = self._real_getters.get(key)
        if getter is None:
            getter = self._real_getter(key)
        return getter()

    def _real_getter(self, key):
        names = []
        for vr in key:
            name = self._real_names[vr] if 0 <= vr < len(self._real_names) else None
            if name is None:
                raise TypeError(f"Variable with valueReference={vr} is not of type Real!")
            names.append(name)
        core = self.core
        if len(names) == 1:
            (name,) = names

            def getter():
                return [getattr(core, name)]
        else:
            many = operator.attrgetter(*names)

            def getter():
                return list(many(core))
        self._real_getters[key] = getter
        return getter

    def set_real(self, vrs, values):
        core = self.core
        names = self._settable_real_names
        fixed = self._parameter_names if core.initialized else ()
        for vr, value in zip(vrs, values):
            name = names[vr] if 0 <= vr < len(names) else None
            if name is None:
                raise TypeError(f"Variable with valueReference={vr} is not a settable Real")
            if fixed and fixed[vr] is not None:
                self.log(f"fmi2SetReal: {name} is a parameter (variability fixed): it cannot change after "
                         "fmi2ExitInitializationMode", Fmi2Status.error)
                _refuse_parameter(name)
            setattr(core, name, value)

    def _get_fmu_state(self):
        return {"core": self.core.get_state(), "start_time": self._start_time}

    def _set_fmu_state(self, state):
        self.core.set_state(state["core"])
        self._start_time = state["start_time"]

    def to_xml(self, model_options=dict()):
        root = super().to_xml(model_options)
        spec = self.core_class.SPEC
        used = sorted({v.unit for v in spec.variables if v.type == "Real" and v.unit})
        units = Element("UnitDefinitions")
        for name in used:
            unit = SubElement(units, "Unit", {"name": name})
            # Always a BaseUnit: an empty one declares "1" dimensionless; without it
            # the unit would have no SI definition at all.
            SubElement(unit, "BaseUnit", {key: str(value) for key, value in UNITS[name].items()})
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, units)

        index = {var.name: i + 1 for i, var in enumerate(spec.variables)}
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        for unknown in outputs:
            var = spec.variables[int(unknown.get("index")) - 1]
            unknown.set("dependencies", " ".join(str(index[name]) for name in var.depends_on))
        # Every calculated output is an initial unknown.  At initialisation it
        # depends on the parameters (initial="exact"; the cores do not say which,
        # so all of them) and on the inputs its declaration names (by default
        # those of a step; the plant's outputs and the controller's torques on
        # none), so an importer sees no loop in initialization mode.
        parameters = [str(index[var.name]) for var in spec.variables if var.causality == "parameter"]
        initial = SubElement(structure, "InitialUnknowns")
        for unknown in outputs:
            var = spec.variables[int(unknown.get("index")) - 1]
            depends = sorted(parameters + [str(index[name]) for name in var.initial_dependencies], key=int)
            SubElement(initial, "Unknown", {"index": unknown.get("index"), "dependencies": " ".join(depends)})
        return root
