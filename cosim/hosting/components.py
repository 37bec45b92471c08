"""Co-simulation components behind one interface: the interface, cores and signal sources.

The master (:mod:`cosim.master.fixed_step`) sees every component as a :class:`Component`: named variables
with a causality and a type, values set before :meth:`~Component.initialize`, then steps:
:meth:`Component.stage` gives one closure that sets the inputs, steps and reads the outputs.
FMUs are components too: :class:`cosim.hosting.fmu.FmuComponent`.
"""

from dataclasses import dataclass

__all__ = ["VariableInfo", "Component", "CoreComponent", "SignalComponent", "ComponentError"]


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


def _overrides(component, cls, names=("bind_step",)):
    """Whether ``component`` has its own version of any of the methods ``names`` of ``cls`` (a wrapper set
    on the instance, or a subclass's), which a faster path that would go past them must leave to them."""
    return any(name in vars(component) or getattr(type(component), name) is not getattr(cls, name)
               for name in names)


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

        ``values`` is a list or an ``array('d')``, as for :meth:`input_writer`.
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
        fmi2Fatal); :meth:`step_failure` words it.  A wrapper set on an
        instance (``component.bind_step = ...``) is called by the master.
        """
        raise NotImplementedError

    def stage(self, input_names, slots, values, output_names, offset, inputs=None):
        """``advance(t, h)``: set the inputs, step, read the outputs, as one closure.

        The inputs ``input_names`` come from ``inputs[slot]`` (default: ``values``) for
        ``slots``, the outputs go to ``values[offset:offset+len(output_names)]``.
        ``advance`` returns 0 (or None), or the status of a refused step (above
        fmi2Warning; the outputs are then not read), which
        :meth:`raise_stage_failure` turns into a :class:`ComponentError`.
        """
        write = self.input_writer(input_names, values if inputs is None else inputs, slots) if input_names else None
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

    def raise_stage_failure(self, advance, status, t, h):
        """Raise :class:`ComponentError` for ``advance`` (of :meth:`stage`) having returned ``status``."""
        if status > 1:
            self.raise_step_failure(status, t, h)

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
    """A plain-Python core (``cosim.models``) as a component, without FMI."""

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

    def stage(self, input_names, slots, values, output_names, offset, inputs=None):
        if _overrides(self, CoreComponent):
            return super().stage(input_names, slots, values, output_names, offset, inputs)
        core, step = self.core, self.core.step
        source = values if inputs is None else inputs
        taken = tuple(zip(input_names, slots))
        given = tuple((offset + j, name) for j, name in enumerate(output_names))

        def advance(t, h):
            for name, slot in taken:
                setattr(core, name, source[slot])
            step(t, h)
            for slot, name in given:
                values[slot] = getattr(core, name)
        return advance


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
