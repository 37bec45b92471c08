"""Declarations of a component's variables: the single source of truth.

Every component (plant, controller, tire, driver) declares its parameters,
inputs and outputs once, as a :class:`ComponentSpec`.  The same declaration
builds the FMU's modelDescription, fills the CLI's ``--param`` checks and
gives the analysis its defaults, so a default changed here changes everywhere.

This module is shipped inside the FMUs: it must import nothing but the
standard library.
"""

import math
from dataclasses import dataclass, field

__all__ = [
    "Variable",
    "ComponentSpec",
    "ParameterError",
    "UNITS",
]

#: Unit name -> SI base-unit exponents, as FMI 2.0 ``<BaseUnit>`` attributes.
UNITS = {
    "1": {},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "s": {"s": 1},
    "Hz": {"s": -1},
    "m/s": {"m": 1, "s": -1},
    "A": {"A": 1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "kg.m2": {"kg": 1, "m": 2},
    "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
    "kg": {"kg": 1},
    "m": {"m": 1},
    "m/s2": {"m": 1, "s": -2},
    "N/rad": {"kg": 1, "m": 1, "s": -2, "rad": -1},
}

_TYPES = {"Real": float, "Integer": int, "String": str}
_CAUSALITIES = ("parameter", "input", "output")


class ParameterError(ValueError):
    """A parameter value is outside its allowed range.

    The message names every offending parameter and what would be allowed.
    """


@dataclass(frozen=True)
class Variable:
    """One scalar variable of a component.

    Parameters
    ----------
    name : str
        Name in the FMU interface and attribute name on the core.
    causality : {"parameter", "input", "output"}
    start : float, int or str
        Default value (parameters), value before the first set (inputs), or
        the value at initialisation before any step (outputs).
    unit : str
        A key of :data:`UNITS` for Real variables; ``""`` for Integer/String.
    description : str
        What the variable is, for humans and for the modelDescription.
    type : {"Real", "Integer", "String"}
    min, max : float, optional
        Allowed range, inclusive unless ``min_exclusive``.
    min_exclusive : bool
        ``True`` when the value must be strictly above ``min`` (inertias,
        stiffness, time constants).  FMI 2.0 cannot say "strictly", so such a
        bound is checked by the core but not written as ``min`` to XML.
    depends_on : tuple of str
        For outputs: the inputs that reach this output without delay (direct
        feedthrough).  Empty means the output depends on the state only.
    initial_depends_on : tuple of str, optional
        For outputs: the inputs the value after initialisation depends on
        (besides the parameters); by default the same as ``depends_on``.
    """

    name: str
    causality: str
    start: object
    unit: str = ""
    description: str = ""
    type: str = "Real"
    min: float | None = None
    max: float | None = None
    min_exclusive: bool = False
    depends_on: tuple = ()
    initial_depends_on: tuple | None = None

    @property
    def initial_dependencies(self):
        """The inputs the output depends on right after initialisation."""
        return self.depends_on if self.initial_depends_on is None else self.initial_depends_on

    def __post_init__(self):
        if self.causality not in _CAUSALITIES:
            raise ValueError(f"{self.name}: unknown causality {self.causality!r}")
        if self.type not in _TYPES:
            raise ValueError(f"{self.name}: unknown type {self.type!r}")
        if self.type == "Real" and self.unit not in UNITS:
            raise ValueError(f"{self.name}: unit {self.unit!r} is not in UNITS")
        if not self.description:
            raise ValueError(f"{self.name}: a description is required")

    def convert(self, value):
        """Return ``value`` as this variable's Python type, or raise ValueError."""
        if self.type == "Real":
            if isinstance(value, str):
                value = value.strip()
            result = float(value)
        elif self.type == "Integer":
            if isinstance(value, float):
                if not value.is_integer():
                    raise ValueError(f"{self.name} takes an integer, got {value!r}")
                return int(value)
            result = int(value)
        else:
            result = str(value)
        return result

    def range_problem(self, value):
        """Return a message if ``value`` is outside the allowed range, else None."""
        if self.type == "String":
            return None
        if isinstance(value, float) and not math.isfinite(value):
            return f"{self.name} = {value!r} is not finite"
        low, high = self.min, self.max
        if low is not None and (value <= low if self.min_exclusive else value < low):
            return f"{self.name} = {value!r} is out of range: {self._range_text()}"
        if high is not None and value > high:
            return f"{self.name} = {value!r} is out of range: {self._range_text()}"
        return None

    def _range_text(self):
        parts = []
        if self.min is not None:
            parts.append(f"> {self.min:g}" if self.min_exclusive else f">= {self.min:g}")
        if self.max is not None:
            parts.append(f"<= {self.max:g}")
        return "must be " + " and ".join(parts)

    def range_text(self):
        """The allowed range as a phrase, or ``""`` when unrestricted."""
        return self._range_text() if self.min is not None or self.max is not None else ""


@dataclass(frozen=True)
class ComponentSpec:
    """The declared interface of one component.

    Parameters
    ----------
    model_name : str
        FMU model name and identifier, e.g. ``"EpsPlant"``.
    instance_name : str
        The instance name scenarios use for it, e.g. ``"plant"``.
    description : str
    variables : tuple of Variable
    """

    model_name: str
    instance_name: str
    description: str
    variables: tuple
    _by_name: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        by_name = {}
        for var in self.variables:
            if var.name in by_name:
                raise ValueError(f"{self.model_name}: {var.name} declared twice")
            by_name[var.name] = var
        for var in self.variables:
            for dep in (*var.depends_on, *(var.initial_depends_on or ())):
                if dep not in by_name or by_name[dep].causality != "input":
                    raise ValueError(f"{self.model_name}.{var.name}: depends_on {dep!r} is no input")
        object.__setattr__(self, "_by_name", by_name)

    def __getitem__(self, name):
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(
                f"{self.instance_name} has no variable {name!r}; it has: "
                + ", ".join(self._by_name)
            ) from None

    def __contains__(self, name):
        return name in self._by_name

    def of_causality(self, causality):
        """The variables of one causality, in declaration order."""
        return tuple(v for v in self.variables if v.causality == causality)

    @property
    def parameters(self):
        return self.of_causality("parameter")

    @property
    def inputs(self):
        return self.of_causality("input")

    @property
    def outputs(self):
        return self.of_causality("output")

    def defaults(self, causality="parameter"):
        """``{name: start}`` for the variables of one causality."""
        return {v.name: v.start for v in self.of_causality(causality)}
