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
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Initial, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Integer, Real, String

from cosim.core.variables import UNITS, ParameterError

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

# pythonfmu 0.7.0's C++ findClass (PySlaveInstance.cpp) re-executes the script
# module's source on every fmi2Instantiate and then Py_DECREFs the module's
# borrowed __dict__.  A script whose module-level code defines no function
# (like ours) loses a reference per instance, and the dict is freed under the
# module: the second instance in one process crashes.  Each execution of the
# script creates its slave class again, so __init_subclass__ pins the dict
# once per execution, ahead of the DECREF that follows it.
_PINNED_MODULE_DICTS = []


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
        kwargs["initial"] = Fmi2Initial.exact
    else:
        convert = var.convert
        kwargs["setter"] = lambda value: setattr(core, name, convert(value))
    return _CLASSES[var.type](name, extra, **kwargs)


class CoreSlave(Fmi2Slave):
    """An FMI 2.0 co-simulation slave over one core.

    Subclasses set ``core_class``; everything else comes from its ``SPEC``.
    Instantiation never fails for a healthy host: parameter problems are
    reported at exitInitializationMode, where pythonfmu turns the exception
    into fmi2Fatal with the message in the FMI log.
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
        self._real_getters = {}

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._start_time = float(start_time)

    def exit_initialization_mode(self):
        try:
            self.core.initialize(self._start_time)
        except ParameterError as error:
            self.log(str(error), Fmi2Status.error)
            raise

    def do_step(self, current_time, step_size):
        core = self.core
        if not core.initialized:
            self.log("doStep called before exitInitializationMode", Fmi2Status.error)
            return False
        if not step_size > 0.0:
            self.log(f"doStep with step size {step_size!r}: it must be > 0", Fmi2Status.error)
            return False
        bad = core.nonfinite_input()
        if bad is not None:
            self.log(f"input {bad[0]} = {bad[1]!r} at t = {current_time!r} is not finite; "
                     "the step was not taken and the state is unchanged", Fmi2Status.error)
            return False
        core.step(current_time, step_size)
        return True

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
        for vr, value in zip(vrs, values):
            name = names[vr] if 0 <= vr < len(names) else None
            if name is None:
                raise TypeError(f"Variable with valueReference={vr} is not a settable Real")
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
        outputs = root.find("ModelStructure/Outputs")
        for unknown in outputs:
            var = spec.variables[int(unknown.get("index")) - 1]
            unknown.set("dependencies", " ".join(str(index[name]) for name in var.depends_on))
        return root
