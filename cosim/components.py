"""Co-simulation components behind one interface: the interface, cores and signal sources.

The master (:mod:`cosim.master`) sees every component as a
:class:`Component`: named variables with a causality and a type, values
set before :meth:`~Component.initialize`, then steps.  A component offers
its step three ways, each built on the one below:

* :meth:`Component.step_code`: its part of a communication step as lines
  of Python, which the master compiles, with every component's, into one
  loop over its flat array of signal values (no calls between components);
* :meth:`Component.stage`: one closure that sets the inputs, steps and
  reads the outputs, for loops that drive one component by hand;
* :meth:`Component.bind_step`, with :meth:`Component.input_writer` and
  :meth:`Component.output_reader`: the closures that the generic versions
  of the two above call.

FMUs are components too: :class:`cosim.fmi.FmuComponent`.
"""

import keyword
from dataclasses import dataclass, field

__all__ = ["VariableInfo", "StepCode", "Component", "CoreComponent", "SignalComponent", "ComponentError"]

class ComponentError(RuntimeError):
    """A component failed: an FMU call returned an error, or a core raised."""


@dataclass(frozen=True)
class VariableInfo:
    """What the master needs to know of one variable."""

    name: str
    causality: str  # parameter, input, output (FMUs may also report local, ...)
    type: str  # Real, Integer, Boolean, String
    unit: str = ""
    description: str = ""
    value_reference: int = -1


@dataclass
class StepCode:
    """One component's part of a communication step, as Python source for the master's loop.

    The lines run inside the master's loop with these local names:
    ``values`` (the signal values, an ``array("d")``), ``t`` and
    ``h`` (floats), ``t_c`` and ``h_c`` (the same as ``ctypes.c_double``,
    when ``uses_ctypes_times``) and ``status`` (free to use).  Every other name they use is in
    ``namespace``, prefixed by the component's prefix.

    Attributes
    ----------
    set_inputs, step, get_outputs : list of str
        Lines, each part complete on its own: a Gauss-Seidel master runs the
        three parts of a component one after another, a Jacobi master all
        components' ``set_inputs``, then all ``step``, then all ``get_outputs``.
        A failed step raises :class:`ComponentError`.
    whole : list of str or None
        The three parts in one, when the component has a shorter way to do
        them together (a Gauss-Seidel master then takes it).
    namespace : dict
        The objects the lines use, by name.
    uses_ctypes_times : bool
    c_op : tuple or None
        The same work as an op of the master's loop in C (:mod:`cosim.fmi.fmi_stage`'s
        ``Loop``): ``("core", core, step, input_names, input_slots, output_names, offset)``
        for a core whose lines are just those, ``("stage", stage, failed)`` for an FMU
        whose ``whole`` is its Stage's ``advance``; None when there is no such op.
    """

    set_inputs: list = field(default_factory=list)
    step: list = field(default_factory=list)
    get_outputs: list = field(default_factory=list)
    whole: list | None = None
    namespace: dict = field(default_factory=dict)
    uses_ctypes_times: bool = False
    c_op: tuple | None = None


def _is_attribute_name(name):
    # ASCII only: Python normalises other identifiers in source code (NFKC),
    # so a name such as "\ufb01" would set another attribute.
    return name.isascii() and name.isidentifier() and not keyword.iskeyword(name) and name != "__debug__"


def _overrides_bind_step(component, cls):
    """Whether ``component`` has its own ``bind_step`` (a wrapper), which its step code must call."""
    return "bind_step" in vars(component) or type(component).bind_step is not cls.bind_step


class Component:
    """Interface of a co-simulation component (see the module docstring)."""

    name = ""
    kind = ""
    variables = {}
    #: True once the component can no longer run (an FMU instance freed by :meth:`terminate`).
    freed = False

    def set(self, name, value):
        """Set a parameter or an input's start value, before :meth:`initialize`."""
        raise NotImplementedError

    def initialize(self, start_time, stop_time):
        """Initialise at ``start_time`` (``stop_time`` may be None) with the values given to :meth:`set`."""
        raise NotImplementedError

    def output_reader(self, names, values, offset):
        """A closure that copies outputs ``names`` into ``values[offset:offset+len(names)]``.

        ``values`` is a list or an ``array('d')``, as for :meth:`input_writer`
        (:meth:`step_code` takes the master's ``array('d')`` only).
        """
        raise NotImplementedError

    def input_writer(self, names, values, slots):
        """A closure that sets inputs ``names`` from ``values[slot]``, slot by slot."""
        raise NotImplementedError

    def bind_step(self):
        """A function ``step(t, h)`` that advances the component from ``t`` by ``h``.

        It uses the inputs last written and returns a status instead of
        raising for a refused step: 0 or None when the step went well, 1 for
        a warning, above 1 for a failure (FMI's fmi2Discard, fmi2Error,
        fmi2Fatal); :meth:`step_failure` words it.  The generic
        :meth:`stage` and :meth:`step_code` call it; a wrapper set on an
        instance (``component.bind_step = ...``) is called by the master.
        """
        raise NotImplementedError

    def stage(self, input_names, slots, values, output_names, offset):
        """``advance(t, h)``: set the inputs, step, read the outputs, as one closure.

        For a loop that drives one component by hand (the identification
        runner); the master compiles :meth:`step_code` instead.  The same as
        :meth:`input_writer`, :meth:`bind_step`'s step and
        :meth:`output_reader` one after another (subclasses fuse them into
        one closure, which saves the calls in between).  ``advance`` returns
        the step's status when it is above fmi2Warning (the outputs are then
        not read), else 0.
        """
        write = self.input_writer(input_names, values, slots) if input_names else None
        read = self.output_reader(output_names, values, offset) if output_names else None
        step = self.bind_step()

        def advance(t, h):
            if write is not None:
                write()
            code = step(t, h)
            if code and code > 1:
                return code
            if read is not None:
                read()
            return 0
        return advance

    def step_code(self, prefix, values, input_names, slots, output_names, offset):
        """This component's part of a communication step for the master's compiled loop.

        Inputs ``input_names`` come from ``values[slot]`` for ``slots``;
        outputs ``output_names`` go to ``values[offset:offset+len(output_names)]``,
        ``values`` being the master's ``array('d')`` of signals.
        This generic version calls the closures :meth:`input_writer`,
        :meth:`bind_step` and :meth:`output_reader`; subclasses write the
        work itself into the lines.

        Returns
        -------
        StepCode
        """
        code = StepCode()
        code.namespace[prefix + "step"] = self.bind_step()
        code.namespace[prefix + "step_failed"] = self.raise_step_failure
        code.step = [f"status = {prefix}step(t, h)",
                     "if status and status > 1:",
                     f"    {prefix}step_failed(status, t, h)"]
        if input_names:
            code.namespace[prefix + "write"] = self.input_writer(input_names, values, slots)
            code.set_inputs = [f"{prefix}write()"]
        if output_names:
            code.namespace[prefix + "read"] = self.output_reader(output_names, values, offset)
            code.get_outputs = [f"{prefix}read()"]
        return code

    def step_failure(self, status, t, h):
        """The message for a step that returned ``status`` (above fmi2Warning)."""
        return f"{self.name}: step(t={t:.6g}, h={h:.6g}) returned status {status}"

    def raise_step_failure(self, status, t, h):
        """Raise :class:`ComponentError` with :meth:`step_failure`'s message."""
        raise ComponentError(self.step_failure(status, t, h))

    def terminate(self):
        """End the run and release what the component holds (the master calls it when a run ends)."""

    def describe_variables(self, causality=None):
        """Names of the variables of one causality (all when None), for messages."""
        return [v.name for v in self.variables.values() if causality is None or v.causality == causality]


class CoreComponent(Component):
    """A plain-Python core (``cosim.core``) as a component, without FMI."""

    kind = "core"

    def __init__(self, name, core_class):
        self.name = name
        self.core = core_class()
        self.variables = {
            v.name: VariableInfo(v.name, v.causality, v.type, v.unit, v.description)
            for v in core_class.SPEC.variables
        }

    def set(self, name, value):
        self.core.set(name, value)

    def initialize(self, start_time, stop_time):
        self.core.initialize(start_time)

    def output_reader(self, names, values, offset):
        core = self.core
        pairs = tuple((offset + j, name) for j, name in enumerate(names))

        def read():
            for slot, name in pairs:
                values[slot] = getattr(core, name)
        return read

    def input_writer(self, names, values, slots):
        core = self.core
        pairs = tuple(zip(names, slots))
        if len(pairs) == 1:
            ((name, slot),) = pairs

            def write():
                setattr(core, name, values[slot])
        else:
            def write():
                for name, slot in pairs:
                    setattr(core, name, values[slot])
        return write

    def bind_step(self):
        """The core's bound ``step`` (it returns None, and raises when the core fails)."""
        return self.core.step

    def step_code(self, prefix, values, input_names, slots, output_names, offset):
        if _overrides_bind_step(self, CoreComponent) or not all(
                _is_attribute_name(name) for name in (*input_names, *output_names)):
            return super().step_code(prefix, values, input_names, slots, output_names, offset)
        core = prefix + "core"
        step = self.core.step
        return StepCode(
            set_inputs=[f"{core}.{name} = values[{slot}]" for name, slot in zip(input_names, slots)],
            step=[f"{prefix}step(t, h)"],
            get_outputs=[f"values[{offset + j}] = {core}.{name}" for j, name in enumerate(output_names)],
            namespace={core: self.core, prefix + "step": step},
            c_op=("core", self.core, step, list(input_names), list(slots), list(output_names), offset),
        )


class SignalComponent(Component):
    """A source of signals given as functions of time, e.g. a test rig's excitation.

    Parameters
    ----------
    name : str
    signals : dict
        ``{output name: function of t}``.  Like the other components, the
        value is evaluated at ``t`` in the step from ``t`` to ``t + h`` and
        holds over the step.
    """

    kind = "signal"

    def __init__(self, name, signals):
        self.name = name
        self.signals = dict(signals)
        self.values = {key: 0.0 for key in self.signals}
        self.variables = {key: VariableInfo(key, "output", "Real", description="signal source")
                          for key in self.signals}

    def set(self, name, value):
        raise KeyError(f"{self.name} has no parameters; it has the outputs {', '.join(self.signals)}")

    def initialize(self, start_time, stop_time):
        for key, function in self.signals.items():
            self.values[key] = float(function(start_time))

    def output_reader(self, names, values, offset):
        current = self.values
        pairs = tuple((offset + i, name) for i, name in enumerate(names))

        def read():
            for slot, name in pairs:
                values[slot] = current[name]
        return read

    def input_writer(self, names, values, slots):
        raise KeyError(f"{self.name} has no inputs")

    def bind_step(self):
        current, signals = self.values, self.signals

        def step(t, h):
            for key, function in signals.items():
                current[key] = function(t)
        return step
