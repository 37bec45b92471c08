"""The life cycle shared by every time-domain core.

A core holds each declared variable as a plain attribute (a Python float,
int or str), so that ``step`` reads and writes attributes without any
indirection.  Its life cycle mirrors FMI co-simulation, without FMI:

1. construct, optionally with parameter overrides;
2. set parameters and inputs as attributes (or with :meth:`Core.set`);
3. :meth:`Core.initialize` checks the parameters and computes the outputs;
4. :meth:`Core.step` ``(t, h)`` advances from ``t`` to ``t + h`` with the
   inputs as they are set, holding them constant over the step.

:meth:`Core.get_state` / :meth:`Core.set_state` save and restore everything,
internal memories included, as plain JSON-compatible data.
"""

import math
import operator

from .variables import ParameterError

__all__ = ["Core"]


class Core:
    """Base class of the plant, controller, tire and driver cores.

    Subclasses set ``SPEC`` and implement ``_setup`` (derived constants and
    internal state from the parameters, then the initial outputs) and
    ``step``.  They may extend ``_extra_problems`` with checks that span
    several parameters.
    """

    SPEC = None
    _REAL_INPUTS = ()
    #: Attributes besides the outputs that ``step`` changes (floats, ints, or a
    #: list that ``step`` replaces rather than changes in place): with the
    #: outputs, what :meth:`snapshot` keeps and :meth:`restore_step` puts back.
    _STEP_STATE = ()
    #: Of ``_STEP_STATE``, the list of floats (at most one): summed too.
    _STEP_LISTS = ()
    #: Cores inside this one, as ``(attribute, core class)`` pairs (set up by
    #: ``_setup``), whose step this core's ``step`` takes: their outputs, step
    #: state and Real inputs (which this core's step sets) are part of its
    #: snapshot, after its own numbers, and their lists after its own list.
    _INNER_CORES = ()
    #: The parameter that is this core's sample time, for a core that samples on a grid of
    #: times from its start (``start + k * Ts``), else None.
    _SAMPLE_TIME = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if cls.SPEC is not None:
            cls._REAL_INPUTS = tuple(v.name for v in cls.SPEC.inputs if v.type == "Real")
            # One C call for all inputs; it gives a tuple only for two or more.
            getter = operator.attrgetter(*cls._REAL_INPUTS) if cls._REAL_INPUTS else None
            if len(cls._REAL_INPUTS) == 1:
                cls._input_sum = staticmethod(getter)
            elif getter is not None:
                cls._input_sum = staticmethod(lambda core, _get=getter: sum(_get(core)))
            lists = tuple(cls._STEP_LISTS)
            if len(lists) > 1:
                raise TypeError(f"{cls.__name__}: at most one list in _STEP_LISTS")
            cls._RESTORED = tuple(v.name for v in cls.SPEC.outputs) + tuple(
                name for name in cls._STEP_STATE if name not in lists)
            # Every number a step changes, then the Real inputs: one C call, one tuple.
            names = cls._RESTORED + cls._REAL_INPUTS
            # attrgetter gives a tuple for two or more names (an output and an input at least).
            cls._numbers = staticmethod(operator.attrgetter(*names) if len(names) > 1
                                        else lambda core, _name=names[0]: (getattr(core, _name),))
            cls._step_list = staticmethod(operator.attrgetter(lists[0])) if lists else None
            cls._OWN_NUMBERS = len(names)
            if cls._INNER_CORES:
                cls._compose_snapshot()

    @classmethod
    def _compose_snapshot(cls):
        """``_numbers`` and ``_step_list`` of a core with inner cores: its own, then each inner one's.

        The list is a new one (the concatenation), so a step may change the
        lists in place.  One level only: an inner core has no inner cores.
        """
        own_numbers = cls._numbers
        own_list = cls._step_list
        parts = []
        lists = [own_list] if own_list is not None else []
        for attribute, kind in cls._INNER_CORES:
            if kind._INNER_CORES:
                raise TypeError(f"{cls.__name__}: inner core {kind.__name__} has inner cores itself")
            get = operator.attrgetter(attribute)
            parts.append((get, kind._numbers))
            if kind._step_list is not None:
                lists.append(lambda core, _get=get, _list=kind._step_list: _list(_get(core)))
        parts = tuple(parts)

        def numbers(core):
            values = own_numbers(core)
            for get, inner_numbers in parts:
                values += inner_numbers(get(core))
            return values

        def step_list(core):
            values = []
            for get in lists:
                values += get(core)
            return values

        cls._numbers = staticmethod(numbers)
        cls._step_list = staticmethod(step_list) if lists else None

    def __init__(self, **values):
        for var in self.SPEC.variables:
            setattr(self, var.name, var.start)
        self.initialized = False
        for name, value in values.items():
            self.set(name, value)

    def set(self, name, value):
        """Set a declared variable by name, converting to its declared type.

        Raises
        ------
        KeyError
            If ``name`` is not declared; the message lists what is.
        ValueError
            If ``value`` cannot be converted to the variable's type.
        """
        var = self.SPEC[name]
        setattr(self, name, var.convert(value))

    def get(self, name):
        """Return the value of a declared variable."""
        self.SPEC[name]
        return getattr(self, name)

    def problems(self):
        """Every parameter problem, and every non-finite input, as messages (empty when valid).

        Inputs count at initialisation: the initial outputs and internal
        states (e.g. the tire's hysteresis) are computed from them.
        """
        found = []
        for var in self.SPEC.parameters:
            message = var.range_problem(getattr(self, var.name))
            if message:
                found.append(message)
        for name in self._REAL_INPUTS:
            value = getattr(self, name)
            if value - value != 0.0:
                found.append(f"input {name} = {value!r} is not finite")
        if not found:
            found.extend(self._extra_problems())
        return found

    def _extra_problems(self):
        return []

    def initialize(self, start_time=0.0):
        """Check the parameters, set up internal state and compute the outputs.

        Raises
        ------
        ParameterError
            Naming each invalid parameter and its allowed range, and each
            non-finite input.
        """
        found = self.problems()
        start = float(start_time)
        if not found and self._SAMPLE_TIME is not None:
            found = self._start_time_problem(start, getattr(self, self._SAMPLE_TIME))
        if found:
            raise ParameterError(f"{self.SPEC.model_name}: " + "; ".join(found))
        self.start_time = start
        self._setup()
        self.initialized = True

    def _start_time_problem(self, start, sample):
        """Why a core sampling every ``sample`` s cannot start at ``start``, as a list.

        Far from zero, doubles are far apart: where they are more than half a
        sample apart, the times of the samples (``start + k * sample``) can no
        longer be told apart, and a step would never reach its next sample.
        """
        at = abs(start)
        if start - start != 0.0 or (at + sample) - at >= 0.5 * sample:
            return []
        return [f"the start time {start!r} s is too far from zero for the sample time {self._SAMPLE_TIME} = "
                f"{sample!r} s: doubles there are {math.ulp(at):.3g} s apart, so its samples cannot be told apart"]

    def _setup(self):
        raise NotImplementedError

    def step(self, t, h):
        """Advance from ``t`` to ``t + h`` with the inputs held constant."""
        raise NotImplementedError

    @staticmethod
    def _input_sum(core):
        return 0.0

    def nonfinite_input(self):
        """Name and value of the first non-finite input, or ``None``."""
        total = self._input_sum(self)
        if total - total == 0.0:  # all finite (NaN or +-inf would make it NaN)
            return None
        for name in self._REAL_INPUTS:
            value = getattr(self, name)
            if value - value != 0.0:  # NaN or +-inf; cheaper than math.isfinite per input
                return name, value
        return None

    def snapshot(self):
        """What ``step`` changes, and the Real inputs: ``(numbers, list or None)``.

        The numbers are the outputs and the step state (``_RESTORED``) followed
        by the Real inputs; a step state that is a list comes apart (a step
        replaces it, never changes it in place, so the reference is a copy).
        """
        return self._numbers(self), (self._step_list(self) if self._step_list is not None else None)

    @staticmethod
    def snapshot_total(snapshot):
        """The sum of every number in a :meth:`snapshot`: finite exactly when all of them are.

        (Barring an overflow of the sum itself, beyond 1.8e308, which counts as
        not finite too.)  The check the FMU adapter makes after each step (it
        sums the same numbers inline, in its checked step).
        """
        numbers, values = snapshot
        total = sum(numbers)
        return total + sum(values) if values is not None else total

    def restore_step(self, snapshot):
        """Undo a ``step``: put back the outputs and step state of a :meth:`snapshot` (not the inputs)."""
        numbers, values = snapshot
        if self._INNER_CORES:
            self._restore_composite(numbers, values)
            return
        for name, value in zip(self._RESTORED, numbers):
            setattr(self, name, value)
        if values is not None:
            setattr(self, self._STEP_LISTS[0], values)

    def _restore_composite(self, numbers, values):
        """``restore_step`` of a core with inner cores: its own part, then each inner core's,
        inputs included (this core's step sets them: they are its state)."""
        for name, value in zip(self._RESTORED, numbers):
            setattr(self, name, value)
        start = 0
        if self._STEP_LISTS:
            name = self._STEP_LISTS[0]
            start = len(getattr(self, name))
            setattr(self, name, values[:start])
        i = self._OWN_NUMBERS
        for attribute, kind in self._INNER_CORES:
            inner = getattr(self, attribute)
            names = kind._RESTORED + kind._REAL_INPUTS
            for name, value in zip(names, numbers[i:i + len(names)]):
                setattr(inner, name, value)
            i += len(names)
            if kind._STEP_LISTS:
                name = kind._STEP_LISTS[0]
                end = start + len(getattr(inner, name))
                setattr(inner, name, values[start:end])
                start = end

    def get_state(self):
        """A deep, JSON-compatible copy of the complete state."""
        return {
            key: (list(value) if isinstance(value, (list, tuple)) else value)
            for key, value in self.__dict__.items()
        }

    @classmethod
    def restored_problem(cls, state):
        """Why an initialised ``state`` (of :meth:`get_state`, checked for keys, types and
        finiteness) is not one a step can have left, or None: for a core to say of its step state."""
        return None

    def set_state(self, state):
        """Restore a state taken with :meth:`get_state` (possibly via JSON)."""
        for key, value in state.items():
            setattr(self, key, list(value) if isinstance(value, (list, tuple)) else value)
