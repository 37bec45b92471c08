"""The thin FMI adapter shared by the four EPS FMUs.

:class:`CoreSlave` turns a time-domain core (``cosim.models``) into a pythonfmu
``Fmi2Slave``: it registers the core's declared variables with their units
and descriptions, checks parameters at exitInitializationMode, guards
doStep, saves the core's complete state for fmi2GetFMUstate, and writes the
unit definitions and the true output dependencies into the modelDescription.

At build time ``build_fmu.py`` ships this file and the cores under names that
carry the hash of their sources (``eps_fmu_<hash>``, ``eps_core_<hash>``), so
FMUs of different builds, and a host that has ``cosim`` installed, never pick
up each other's modules from ``sys.modules``.
"""

import json
import math
import operator
import os
import sys
import zlib
from itertools import repeat
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Integer, Real, String

from cosim.models.variables import UNITS, ParameterError

__all__ = ["CoreSlave"]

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

#: How many lists of value references an instance keeps the getters and names of (a host asks
#: for a few; more are served as well, looked up on every call).
_KEPT_REFERENCE_LISTS = 64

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



class _ReusedClass(type(Fmi2Slave)):
    """Make a script's slave class once, and give the same class on every later execution.

    pythonfmu 0.7.0's findClass executes the script again on every
    fmi2Instantiate, and keeps (leaks) a list of each new class's MRO, so every
    instance left a class object behind (about 2.5 kB).  pythonfmu then uses
    the class the module got at its first import anyway, so returning that one
    changes nothing else.  The module dict is pinned on every execution (see
    ``_PINNED_MODULE_DICTS``), as pythonfmu releases a reference to it each time.
    """

    _made = {}

    def __new__(mcls, name, bases, namespace, **kwargs):
        module_name = namespace.get("__module__")
        key = (module_name, name, bases, namespace.get("core_class"))
        cls = mcls._made.get(key)
        if cls is None or namespace.get("core_class") is None:
            cls = super().__new__(mcls, name, bases, namespace, **kwargs)
            mcls._made[key] = cls
        else:
            module = sys.modules.get(module_name)
            if module is not None:
                _PINNED_MODULE_DICTS.append(vars(module))
            # A method calling super() made this execution's class cell, which must name the class
            # given (Python raises otherwise, and pythonfmu crashed at fmi2Instantiate).
            if "__classcell__" in namespace:
                namespace["__classcell__"].cell_contents = cls
        return cls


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
    else:  # a parameter is refused once initialised (CoreSlave._set_problem)
        convert = var.convert
        kwargs["setter"] = lambda value: setattr(core, name, convert(value))
    return _CLASSES[var.type](name, extra, **kwargs)


_collisions = {}  # resource folder -> problem or None, once per process
_loaded_sources = {}  # path of a loaded module's file -> its bytes, read once (the file may go later)
_core_files = {}  # loaded core package -> the paths of its module files, listed once


def _loaded_source(path):
    """The content of the loaded module file ``path``, as first read in this process.

    Kept, since the folder an FMU was extracted into may be removed while its
    modules stay loaded (a host that cleans up after each run).
    """
    if path not in _loaded_sources:
        _loaded_sources[path] = path.read_bytes()
    return _loaded_sources[path]


def _module_collision(resources, core_package):
    """Why this FMU's shipped modules are not the ones loaded under their names, or None.

    The modules' names carry the hash of the sources they were built from, so
    FMUs of one build share them; an FMU edited afterwards ships other content
    under the same names, which Python would silently replace by the first
    loaded.  Compares the files in ``resources`` with those of the loaded
    modules.
    """
    if not resources:
        return None
    if resources in _collisions:
        return _collisions[resources]
    from pathlib import Path

    folder = Path(resources)
    problem = None
    pairs = []
    adapter = sys.modules.get(__name__)
    if adapter is not None and getattr(adapter, "__file__", None):
        pairs.append((Path(adapter.__file__), folder / f"{__name__}.py"))
    core = sys.modules.get(core_package)
    if core is not None and getattr(core, "__file__", None):
        if core_package not in _core_files:
            files = sorted(Path(core.__file__).parent.glob("*.py"))
            for path in files:
                _loaded_source(path)
            _core_files[core_package] = files
        pairs.extend((path, folder / core_package / path.name) for path in _core_files[core_package])
    for loaded, shipped in pairs:
        try:
            same = _loaded_source(loaded) == shipped.read_bytes()
        except OSError:
            same = False
        if not same:
            module = shipped.relative_to(folder).as_posix()
            problem = (f"this FMU's {module} differs from the module of that name already loaded in this "
                       f"process from {loaded} (another FMU of the same build, edited?): Python runs only "
                       "one of them, so this FMU is refused; run it in another process, or rebuild it")
            break
    _collisions[resources] = problem
    return problem


def time_tolerance(end):
    """How far a communication point may be from ``end``, where the last step ended (rounding):
    the native FMUs' EPS_TIME_TOLERANCE."""
    return 1e-9 * (abs(end) if abs(end) > 1.0 else 1.0)


_TEMPLATES = {}


def _state_templates(core_class):
    """The core state of a fresh ``core_class`` before and after initialisation: key -> type or list."""
    templates = _TEMPLATES.get(core_class)
    if templates is None:
        core = core_class()
        before = {key: _type_of(value) for key, value in core.get_state().items()}
        core.initialize(0.0)
        after = {key: _type_of(value) for key, value in core.get_state().items()}
        templates = _TEMPLATES[core_class] = (before, after)
    return templates


def _parameters(core_class):
    found = _PARAMETERS.get(core_class)
    if found is None:
        found = _PARAMETERS[core_class] = core_class.SPEC.parameters
    return found


_PARAMETERS = {}


def _range_problem(var, state):
    return var.range_problem(state[var.name])


def _type_of(value):
    return list if isinstance(value, list) else type(value)


def _shape_problem(where, state, template):
    """Whether ``state`` has exactly the keys of ``template`` with values of its types, all finite."""
    missing = sorted(set(template) - set(state))
    extra = sorted(set(state) - set(template))
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + (
            [f"unknown {', '.join(map(str, extra))}"] if extra else [])
        return f"{where}: " + "; ".join(parts)
    for key, kind in template.items():
        value = state[key]
        if kind is float and type(value) is int:
            state[key] = value = float(value)
        if type(value) is not kind:
            return f"{where}: {key} is a {type(value).__name__} ({value!r:.40}), not a {kind.__name__}"
        if kind is float and not math.isfinite(value):
            return f"{where}: {key} = {value!r} is not finite"
        if kind is list:
            for item in value:
                if type(item) is not float or not math.isfinite(item):
                    return f"{where}: {key} holds {item!r:.40}, not a finite float"
    return None


def _derived_keys(core_class):
    """The keys of an initialised ``core_class`` core's state that its ``_setup`` derives from the
    parameters and no step changes: not a variable, not step state, not an inner core."""
    keys = _DERIVED.get(core_class)
    if keys is None:
        _, after = _state_templates(core_class)
        kept = ({var.name for var in core_class.SPEC.variables} | set(core_class._STEP_STATE)
                | {"initialized", "start_time"} | {attribute for attribute, _ in core_class._INNER_CORES})
        keys = _DERIVED[core_class] = [key for key in after if key not in kept]
    return keys


_DERIVED = {}


def _derived_values(core_class, parameters, start_time):
    """What a ``core_class`` core started at ``start_time`` with ``parameters`` (in
    ``SPEC.parameters`` order) derives (``_derived_keys``), or why it cannot start; the last
    few kept, as a host restores the states of one instance again and again."""
    key = (core_class, parameters, start_time)
    made = _DERIVED_VALUES.get(key)
    if made is None:
        fresh = core_class(**{var.name: value for var, value in zip(_parameters(core_class), parameters)})
        try:
            fresh.initialize(start_time)
        except Exception as error:  # noqa: BLE001 - any reason is the state's
            made = str(error)
        else:
            state = fresh.get_state()
            made = tuple(state[name] for name in _derived_keys(core_class))
        if len(_DERIVED_VALUES) >= 16:
            _DERIVED_VALUES.pop(next(iter(_DERIVED_VALUES)))
        _DERIVED_VALUES[key] = made
    return made


_DERIVED_VALUES = {}


def _derived_problem(where, core_class, core_state):
    """Whether an initialised ``core_state`` holds what its parameters give, as the core derives
    it (a core started afresh from them tells), and what it says of its step state holds
    (``Core.restored_problem``); a message or None."""
    keys = _derived_keys(core_class)
    if keys:
        # A tuple of the list, made at its size (a tuple made from a generator is resized into
        # place, and each one freed would stay in the interpreter's free list of tuples).
        parameters = tuple([core_state[var.name] for var in _parameters(core_class)])
        made = _derived_values(core_class, parameters, core_state["start_time"])
        if isinstance(made, str):
            return f"{where}: its parameters and start time cannot start the model: {made}"
        for key, value in zip(keys, made):
            if value != core_state[key]:
                return f"{where}: {key} is not what its parameters give"
    problem = core_class.restored_problem(core_state)
    return None if problem is None else f"{where}: {problem}"


def _core_state_problem(where, core_class, core_state, initialized=None):
    """Why ``core_state`` is not a state of a ``core_class`` core, or None.

    Keys and types against a fresh core's state (before or after
    initialisation, as ``initialized`` says, else as the state says), every
    number finite, an initialised state's parameters in range; and so for
    each inner core (``_INNER_CORES``), which must be initialised with its
    outer core and have its parameters.
    """
    before, after = _state_templates(core_class)
    if initialized is None:
        initialized = core_state.get("initialized") is True
    problem = _shape_problem(where, core_state, after if initialized else before)
    if problem is not None:
        return problem
    if core_state["initialized"] is not initialized:
        return f"{where}: initialized is {core_state['initialized']!r}, not {initialized!r} as its outer core"
    if initialized:
        # The ranges of an initialised state's parameters (the checks across
        # parameters, e.g. the K_v speed order, were made when it was taken).
        found = [problem for problem in map(_range_problem, _parameters(core_class), repeat(core_state))
                 if problem is not None]
        if found:
            return f"{where}: " + "; ".join(found)
        problem = _derived_problem(where, core_class, core_state)
        if problem is not None:
            return problem
        for attribute, kind in core_class._INNER_CORES:
            inner_where = f"{where}, inner {kind.SPEC.model_name} ({attribute})"
            inner = core_state[attribute]
            problem = _core_state_problem(inner_where, kind, inner, initialized=True)
            if problem is not None:
                return problem
            for var in kind.SPEC.parameters:
                if inner[var.name] != core_state[var.name]:
                    return (f"{inner_where}: {var.name} = {inner[var.name]!r} differs from the outer "
                            f"{var.name} = {core_state[var.name]!r}")
    return None


class CoreSlave(Fmi2Slave, metaclass=_ReusedClass):
    """An FMI 2.0 co-simulation slave over one core.

    Subclasses set ``core_class``; everything else comes from its ``SPEC``.
    Instantiation never fails for a healthy host: parameter problems are
    reported at exitInitializationMode.  A subclass may override any method
    (``do_step``, ``get_real``, ``set_real``, ...) and call ``super()``.

    pythonfmu lets Python code produce three statuses only: fmi2OK, fmi2Discard
    (``do_step`` returns false) and fmi2Fatal (any exception, after which
    pythonfmu has released the instance).  So a step that cannot be taken
    returns False with an error-level message and the state unchanged; a call
    that must be refused (out of order, an unknown value reference, a parameter
    set after initialisation, a state not of this model) logs an error-level
    message and changes nothing; the FMU's entry library (``status_guard.c``,
    Linux) makes both fmi2Error.  Without that library (``_refusals_logged``
    false) such a call raises after its message, which pythonfmu makes
    fmi2Fatal.  Invalid parameters at exitInitializationMode always raise.
    See docs/pythonfmu-fmus.md and docs/faults.md.
    """

    core_class = None
    author = "eps-cosim"
    license = "MIT"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=4.0, step_size=1e-4)
    #: Whether the entry library is in front (it turns an error-level message into fmi2Error):
    #: refused calls then log and return instead of raising (set per instance from its files).
    _refusals_logged = False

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
        # Value reference = declaration index.
        self._last_vr = len(spec.variables) - 1
        self._real_names = [v.name if v.type == "Real" else None for v in spec.variables]
        self._settable = {vr: v.name for vr, v in enumerate(spec.variables)
                          if v.type == "Real" and v.causality != "output"}
        self._inputs = {vr: name for vr, name in self._settable.items()
                        if spec.variables[vr].causality == "input"}
        self._real_getters = {}  # tuple of value references -> getter(core), for fmi2GetReal
        self._input_names = {}  # tuple of input value references -> their names, for fmi2SetReal once stepping
        self._step_refusal = getattr(self.core, "step_refusal", None)
        self._snapshot = None  # the core's snapshot after the last step taken (Core.snapshot)
        self._time = 0.0  # the end of the last step taken: a step must not start before it
        self._entered = self._terminated = False
        resources = kwargs.get("resources")
        # The entry library ships pythonfmu's library beside it as <model>.pythonfmu.so.
        binaries = os.path.join(resources or "", os.pardir, "binaries", "linux64")
        self._refusals_logged = bool(resources) and sys.platform.startswith("linux") and any(
            name.endswith(".pythonfmu.so") for name in (os.listdir(binaries) if os.path.isdir(binaries) else ()))
        type(self)._refusals_logged = self._refusals_logged  # for _fmu_state_from_bytes, a class method
        # Another FMU whose shipped modules have these names but other content
        # (an edited copy): Python would run whichever was loaded first.
        # Refused at exitInitializationMode (a failed instantiation crashes some hosts).
        self._load_problem = _module_collision(resources, self.core_class.__module__.split(".")[0])

    def _refuse(self, message):
        """Refuse the current call: an error-level message, then a raise without the entry library."""
        self.log(message, Fmi2Status.error)
        if not self._refusals_logged:
            raise ValueError(message)

    def _out_of_order(self, function, allowed, why):
        if not allowed:
            self._refuse(f"{function}: {why}; nothing was done")
        return not allowed

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        if not self._out_of_order("fmi2SetupExperiment", not (self.core.initialized or self._entered),
                                  "it must come before fmi2EnterInitializationMode (fmi2Reset starts it again)"):
            self._start_time = float(start_time)
            self._time = self._start_time

    def enter_initialization_mode(self):
        if not self._out_of_order("fmi2EnterInitializationMode", not (self.core.initialized or self._entered),
                                  "the instance is in initialization mode already" if self._entered
                                  else "the instance is initialised already (fmi2Reset starts it again)"):
            self._entered = True

    def terminate(self):
        if not self._out_of_order("fmi2Terminate", self.core.initialized and not self._terminated,
                                  "the instance is terminated already" if self._terminated
                                  else "the instance is not initialised: call fmi2ExitInitializationMode first"):
            self._terminated = True

    def exit_initialization_mode(self):
        if self._out_of_order("fmi2ExitInitializationMode", self._entered, "call fmi2EnterInitializationMode first"):
            return
        self._entered = False
        if self._load_problem is not None:
            self.log(self._load_problem, Fmi2Status.error)
            raise RuntimeError(self._load_problem)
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
        self._snapshot = core.snapshot()

    # Set from the parameters at exitInitializationMode (or at the first step
    # of an instance that was given a state instead).
    _span_limit = None
    _sampled = False

    def _set_limits(self):
        core = self.core
        resolution = getattr(core, "h_max", None) or getattr(core, "Ts", None)
        self._span_limit = MAX_INTERNAL_STEPS * resolution if resolution else sys.float_info.max
        self._sampled = hasattr(core, "_next_sample")

    def do_step(self, current_time, step_size):
        """pythonfmu's doStep: every check of the call, then :meth:`_step`."""
        problem = self._call_problem(current_time, step_size)
        if problem is not None:
            self.log(problem, Fmi2Status.error)
            return False
        if self._step(current_time, step_size):
            self._time = current_time + step_size
            return True
        return False

    def _call_problem(self, t, h):
        """Why doStep(t, h) must be refused before it is tried, or None."""
        core = self.core
        if not core.initialized:
            return ("doStep called before exitInitializationMode: call fmi2SetupExperiment, "
                    "fmi2EnterInitializationMode and fmi2ExitInitializationMode first")
        if self._terminated:
            return "fmi2DoStep after fmi2Terminate: only fmi2Reset or fmi2FreeInstance may follow"
        if self._span_limit is None:
            self._set_limits()
        if not 0.0 < h <= self._span_limit or t - t != 0.0 \
                or (self._sampled and t + h - core._next_sample > self._span_limit):
            return self._step_problem(t, h)
        end = self._time
        if abs(t - end) > 1e-9 * (abs(end) if abs(end) > 1.0 else 1.0):  # time_tolerance, inline
            return (f"doStep(t = {t!r}, h = {h!r}): the communication point must be where the last step ended, "
                    f"t = {end!r} (within 1e-09 relative); restore a saved FMU state to go elsewhere")
        refusal = self._step_refusal  # a core that refuses some steps (the Vehicle below its lowest speed)
        problem = refusal(t, h) if refusal is not None else None
        return f"{problem}; the step was not taken and the state is unchanged" if problem else None

    def _step(self, t, h):
        """Take the step; refuse it, with the state unchanged, if its result is not finite.

        The check is one sum over the numbers of ``Core.snapshot`` after the step
        (every output, step state and Real input): finite exactly when they all
        are.  The snapshot before the step is what a refused step puts back.
        """
        core = self.core
        saved = self._snapshot
        try:
            core.step(t, h)
            snapshot = core.snapshot()
            numbers, items = snapshot
            total = sum(numbers, 0.0) + sum(items, 0.0) if items is not None else sum(numbers, 0.0)
            if total - total == 0.0:
                self._snapshot = snapshot
                return True
            error = None
        except (KeyboardInterrupt, Exception) as raised:  # a Ctrl-C in the step refuses it too
            error = raised
        return self._refuse_step(t, h, saved, error)

    def _refuse_step(self, t, h, saved, error):
        """Put the state back after a step that failed (``error``) or whose result is not finite."""
        if error is None:
            message = self._result_problem(t, h)
        elif isinstance(error, KeyboardInterrupt):
            # A Ctrl-C that lands in the FMU's Python code (a Python host shares
            # its interpreter): pythonfmu would make it fmi2Fatal and release
            # the instance.  Refuse the step instead; the message starts with
            # "KeyboardInterrupt" so that a Python master can stop as interrupted.
            message = (f"KeyboardInterrupt (Ctrl-C) during doStep(t = {t!r}, h = {h!r}): "
                       "the step was not completed; the state is unchanged")
        else:
            message = (f"doStep(t = {t!r}, h = {h!r}) failed: {type(error).__name__}: {error}; "
                       "the step was not taken and the state is unchanged")
        if saved is not None:
            self.core.restore_step(saved)
        self.log(message, Fmi2Status.error)
        return False

    def _result_problem(self, t, h):
        """Why the result of the step just taken is refused (called only when it is)."""
        core = self.core
        bad = core.nonfinite_input()
        if bad is not None:
            return (f"input {bad[0]} = {bad[1]!r} at t = {t!r} is not finite; "
                    "the step was not taken and the state is unchanged")
        values = [(name, getattr(core, name)) for name in core._RESTORED + tuple(core._STEP_LISTS)]
        for attribute, kind in core._INNER_CORES:
            inner = getattr(core, attribute)
            values += [(f"{attribute}.{name}", getattr(inner, name))
                       for name in kind._RESTORED + tuple(kind._STEP_LISTS)]
        for name, value in values:
            items = value if isinstance(value, list) else (value,)
            if any(isinstance(x, float) and not math.isfinite(x) for x in items):
                return (f"doStep(t = {t!r}, h = {h!r}): the result is not finite ({name} = {value!r}): "
                        "an input or a parameter is too large for this model; "
                        "the step was not taken and the state is unchanged")
        return (f"doStep(t = {t!r}, h = {h!r}): the result is too large (its values add up beyond "
                f"{sys.float_info.max:g}); the step was not taken and the state is unchanged")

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
        getter = self._real_getters.get(tuple(vrs))
        if getter is not None:
            return getter(self.core)
        getter = self._real_getter(vrs)
        return [math.nan] * len(vrs) if getter is None else getter(self.core)

    def _real_getter(self, vrs):
        """``getter(core) -> list`` of the Reals ``vrs`` (kept for the next call), or None after a refusal."""
        names = self._real_names
        for vr in vrs:
            if not 0 <= vr < len(names) or names[vr] is None:
                self._refuse(f"fmi2GetReal: {self._unknown('Real', vr)}; nothing was read")
                return None
        if len(vrs) == 1:
            name = names[vrs[0]]

            def getter(core):
                return [getattr(core, name)]
        else:
            many = operator.attrgetter(*(names[vr] for vr in vrs))

            def getter(core):
                return list(many(core))
        if len(self._real_getters) < _KEPT_REFERENCE_LISTS:
            self._real_getters[tuple(vrs)] = getter
        return getter

    def _unknown(self, kind, vr):
        return (f"no {kind} variable has value reference {vr} (this FMU's value references are 0 to "
                f"{self._last_vr})")

    def _set_problem(self, function, kind, vrs):
        """Why fmi2Set<kind>(vrs) is refused before anything is set, or None."""
        if self._terminated:
            return f"{function} after fmi2Terminate: only fmi2Reset or fmi2FreeInstance may follow"
        for vr in vrs:
            var = self.vars.get(vr)
            if var is None or type(var).__name__.lstrip("_") != kind:
                return f"{function}: {self._unknown(kind, vr)}; nothing was set"
            if var.causality == Fmi2Causality.output:
                return f"{function}: {var.name} (value reference {vr}) is an output: it cannot be set; nothing was set"
            if var.causality == Fmi2Causality.parameter and self.core.initialized:
                return (f"{function}: {var.name} is a parameter (variability fixed): it cannot change after "
                        "fmi2ExitInitializationMode; nothing was set")
        return None

    def set_real(self, vrs, values):
        names = self._input_names.get(tuple(vrs))
        core = self.core
        if names is not None and core.initialized and not self._terminated:  # the ordinary call of a step
            for name, value in zip(names, values):
                setattr(core, name, value)
            return
        table = self._inputs if core.initialized else self._settable
        if self._terminated or not all(vr in table for vr in vrs):
            self._refuse(self._set_problem("fmi2SetReal", "Real", vrs))
            return
        names = tuple([table[vr] for vr in vrs])
        if core.initialized and len(self._input_names) < _KEPT_REFERENCE_LISTS:
            self._input_names[tuple(vrs)] = names
        for name, value in zip(names, values):
            setattr(core, name, value)

    def _set(self, function, kind, vrs, values):
        problem = self._set_problem(function, kind, vrs)
        if problem is not None:
            self._refuse(problem)
            return
        for vr, value in zip(vrs, values):
            self.vars[vr].setter(value)

    def set_integer(self, vrs, values):
        self._set("fmi2SetInteger", "Integer", vrs, values)

    def set_boolean(self, vrs, values):
        self._set("fmi2SetBoolean", "Boolean", vrs, values)

    def set_string(self, vrs, values):
        self._set("fmi2SetString", "String", vrs, values)

    def _get_fmu_state(self):
        return {"model": self.core_class.SPEC.model_name, "core": self.core.get_state(),
                "start_time": self._start_time, "time": self._time, "terminated": self._terminated}

    def _set_fmu_state(self, state):
        problem = state if isinstance(state, str) else self._state_problem(state)
        if problem is not None:
            self._refuse(f"fmi2SetFMUstate: {problem}; nothing was changed")
            return
        self.core.set_state(state["core"])
        self._start_time = state["start_time"]
        self._time = state["time"]
        self._terminated = state["terminated"]
        self._span_limit = None  # from the restored parameters, at the next step
        if self.core.initialized:
            self._entered = False
            self._snapshot = self.core.snapshot()

    @staticmethod
    def _fmu_state_to_bytes(state):
        """The state's JSON, then its CRC-32 (zlib's): ``<json>\ncrc32 <8 hex digits>``."""
        data = json.dumps(state).encode("utf-8")
        return b"%s\ncrc32 %08x" % (data, zlib.crc32(data))

    @classmethod
    def _fmu_state_from_bytes(cls, data):
        """The state in ``data``; bytes that are no state of this model give the reason, a str,
        which the entry library refuses (without it: raised)."""
        problem = cls._serialized_state_problem(data)
        if problem is None:
            return json.loads(bytes(data).rpartition(b"\ncrc32 ")[0].decode("utf-8"))
        if cls._refusals_logged:
            return problem
        raise ValueError(problem)

    @classmethod
    def _serialized_state_problem(cls, data):
        """Why serialized state bytes cannot be restored into this model, or None."""
        text, mark, crc = bytes(data).rpartition(b"\ncrc32 ")
        if not mark:
            return "the bytes are not a serialized FMU state (no CRC-32 at their end)"
        if crc != b"%08x" % zlib.crc32(text):
            return "the serialized FMU state's CRC-32 does not match its bytes: the state was damaged"
        try:
            state = json.loads(text.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as error:
            return f"the bytes are not a serialized FMU state ({error})"
        return cls._state_problem(state)

    @classmethod
    def _state_problem(cls, state):
        """Why ``state`` (from _get_fmu_state, perhaps via JSON) is not a valid state of this model, or None.

        Checks the model, every key and the type of every value against a
        state of a fresh core (before and after initialisation), that every
        number is finite, and, for an initialised state, the parameter ranges.
        """
        where = "FMU state"
        model = cls.core_class.SPEC.model_name
        if not isinstance(state, dict):
            return f"{where}: not a state of {model} (a {type(state).__name__}, not a dict)"
        if state.get("model") != model:
            return f"{where}: a state of {state.get('model')!r}, not of {model}"
        top = {"model": str, "core": dict, "start_time": float, "time": float, "terminated": bool}
        problem = _shape_problem(where, state, top)
        if problem is not None:
            return problem
        return _core_state_problem(f"{where} of {model}", cls.core_class, state["core"])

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
