"""Scenario files: a run of the EPS loop described in TOML.

A scenario file holds what a built-in scenario (:data:`cosim.scenarios.runner.SCENARIOS`)
holds, and what a run adds: the stop time and the step, the coupling
algorithm, the vehicle speed, the driver's manoeuvre, each instance's kind
(a core, the FMU built from this checkout, or an FMU file) and parameters,
and what is recorded.  ``docs/scenarios.md`` describes the keys with an
example for each manoeuvre; in short::

    name = "parking"                  # optional (default: the file's stem)
    description = "..."               # optional
    stop_time = 4.0                   # s
    step = 1e-4                       # s, the communication step
    speed = 0.0                       # m/s, held on controller.v_car and tire.v_car
    algorithm = "gauss-seidel"        # optional: or "jacobi"
    fmi = 2                           # optional: 3 makes the instances of kind "native" FMI 3.0 FMUs

    [manoeuvre]                       # the driver's steering-wheel angle command
    kind = "sine"                     # sine, step, ramp, sine-with-dwell, table
    angle_unit = "deg"                # "deg" or "rad", for every angle and angle rate here
    amplitude = 120.0
    frequency = 0.5                   # Hz

    [instances.tire]                  # plant, controller, tire, driver: each optional
    kind = "core"                     # core, pythonfmu, native, or fmu (then path = "X.fmu")
    parameters = { mode = 1 }

    [outputs]                         # optional
    record = ["plant.tau_s", "driver.theta_ref"]
    interval = 1e-3                   # s, optional (default: every step)

Every key is checked: an unknown key, a wrong type, a missing required key
or a value out of its range is a :class:`ScenarioFileError` whose one-line
message names the file, the key and what would be valid.  Relative paths
(an FMU, a table's CSV file) are relative to the scenario file's folder.

:func:`dumps` writes a scenario back as TOML (with ``tomli_w``), exactly:
floats as their shortest round-tripping repr, angles in degrees only where
the degrees convert back to the same radians, so a built-in scenario shown
as a file runs to the same results.
"""

import csv
import io
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cosim.master.fixed_step import ALGORITHMS
from cosim.models import SPECS
from cosim.models.driver import (
    DRIVER,
    MANOEUVRE_AUTO,
    MANOEUVRE_RAMP,
    MANOEUVRE_SINE,
    MANOEUVRE_SINE_DWELL,
    MANOEUVRE_STEP,
    MANOEUVRE_TABLE,
    MAX_TABLE_ENTRIES,
    parse_angle_table,
    table_problem,
)
from cosim.scenarios.runner import DEFAULT_RECORD, GAUSS_SEIDEL_ORDER, Scenario

__all__ = [
    "ScenarioFileError",
    "ScenarioFile",
    "KINDS",
    "DEFAULT_KINDS",
    "MANOEUVRE_KINDS",
    "load",
    "loads",
    "run",
    "dumps",
    "from_scenario",
    "read_angle_csv",
]

#: What an instance runs as: a plain-Python core, the pythonfmu FMU built
#: from this checkout, or the FMU file given as ``path``.
KINDS = ("core", "pythonfmu", "native", "fmu")

#: Each instance's kind when the file does not say (as ``eps-cosim run`` without options).
DEFAULT_KINDS = {"plant": "pythonfmu", "controller": "pythonfmu", "tire": "core", "vehicle": "core", "driver": "core"}
#: Where the load torque comes from -> the instances a scenario file may configure.
LOAD_INSTANCES = {load: ("plant", "controller", load, "driver") for load in ("tire", "vehicle")}

#: Manoeuvre kind -> (value of the Driver's ``manoeuvre`` parameter, required keys, optional keys).
MANOEUVRE_KINDS = {
    "sine": (MANOEUVRE_SINE, ("amplitude", "frequency"), ("offset", "start")),
    "step": (MANOEUVRE_STEP, ("amplitude", "rise_time"), ("offset", "start")),
    "ramp": (MANOEUVRE_RAMP, ("rate",), ("amplitude", "offset", "start")),
    "sine-with-dwell": (MANOEUVRE_SINE_DWELL, ("amplitude", "frequency", "dwell_time"), ("offset", "start")),
    "table": (MANOEUVRE_TABLE, (), ("file", "points")),
}

#: Manoeuvre key -> (Driver parameter, quantity).
_MANOEUVRE_PARAMETERS = {
    "amplitude": ("amplitude", "angle"),
    "offset": ("offset", "angle"),
    "rate": ("rate", "angle rate"),
    "frequency": ("frequency", "Hz"),
    "start": ("t_start", "s"),
    "rise_time": ("rise_time", "s"),
    "dwell_time": ("dwell_time", "s"),
}

#: The Driver parameters a manoeuvre sets (they are not given under [instances.driver.parameters]).
MANOEUVRE_PARAMETERS = ("manoeuvre", "angle_table") + tuple(p for p, _ in _MANOEUVRE_PARAMETERS.values())

_ANGLE_UNITS = ("deg", "rad")
_TOP_KEYS = ("name", "description", "stop_time", "step", "speed", "algorithm", "fmi", "load", "manoeuvre", "instances",
             "outputs")
_INSTANCE_KEYS = ("kind", "path", "parameters")
_OUTPUT_KEYS = ("record", "interval")

#: Largest scenario file or table CSV file read, bytes.
MAX_FILE_BYTES = 16 * 1024 * 1024


class ScenarioFileError(ValueError):
    """A scenario file cannot be used; the one-line message names the file, the key and what is valid."""


@dataclass(frozen=True)
class ScenarioFile:
    """A scenario file, read and checked.

    Attributes
    ----------
    scenario : Scenario
        Timing, speed, every instance's parameters (the manoeuvre as the
        Driver's) and the recorded outputs.
    algorithm : str
    kinds : dict
        ``{instance: kind}`` for all four instances (see :data:`KINDS`).
    fmu_paths : dict
        ``{instance: Path}`` for the instances of kind ``fmu``.
    output_interval : float or None
    path : Path or None
    fmi_version : int
        2, or 3: the instances of kind ``native`` run as the FMI 3.0 native FMUs.
    """

    scenario: Scenario
    algorithm: str = "gauss-seidel"
    kinds: dict = field(default_factory=lambda: dict(DEFAULT_KINDS))
    fmu_paths: dict = field(default_factory=dict)
    output_interval: float | None = None
    path: Path | None = None
    fmi_version: int = 2

    def with_fmi_version(self, version):
        """This file with ``fmi = version`` (``--fmi`` over the file's)."""
        import dataclasses

        return dataclasses.replace(self, fmi_version=version)

    @property
    def fmus(self):
        """The instances that run as FMUs, in stepping order."""
        order = ("driver", self.scenario.load) + GAUSS_SEIDEL_ORDER[2:]
        return tuple(instance for instance in order if self.kinds.get(instance, "core") != "core")

    def all_fmu_paths(self, overrides=None):
        """``{instance: path}`` of every FMU given by path: the file's kind ``fmu``, the native
        FMUs (built on demand) for kind ``native``, then ``overrides`` (``--fmu INSTANCE=PATH``)."""
        paths = dict(self.fmu_paths)
        if self.fmi_version == 3:
            python = [instance for instance, kind in self.kinds.items() if kind == "pythonfmu"]
            if python:
                raise ScenarioFileError(f"{self.path or '<scenario>'}: fmi = 3: FMI 3.0 is for the native FMUs, "
                                        f"and instances.{python[0]}.kind is 'pythonfmu' (FMI 2.0 only): make it "
                                        "'native'")
        if any(kind == "native" for kind in self.kinds.values()):
            from cosim.building.native import ensure_native_fmus

            native = ensure_native_fmus(self.fmi_version)
            paths.update({instance: native[instance] for instance, kind in self.kinds.items() if kind == "native"})
        return {**paths, **(overrides or {})}


# --- reading ---------------------------------------------------------------------------------------

class _Reader:
    """Checks one file's values; every problem is a ScenarioFileError naming the file and the key."""

    def __init__(self, label, base):
        self.label = label
        self.base = base

    def fail(self, key, message):
        where = f"{self.label}: {key}: " if key else f"{self.label}: "
        raise ScenarioFileError(where + message)

    def table(self, value, key):
        if not isinstance(value, dict):
            self.fail(key, f"is {_describe(value)}; give a table ([{key}] or {key} = {{ ... }})")
        return value

    def keys(self, table, key, allowed, what):
        for name in table:
            if name not in allowed:
                self.fail(f"{key}.{name}" if key else name,
                          f"unknown key; {what} takes: {', '.join(allowed)}")

    def required(self, table, name, key):
        if name not in table:
            self.fail(_join(key, name), "missing; it is required")
        return table[name]

    def number(self, value, key, unit, low=None, strictly=False):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"is {_describe(value)}; give a number ({unit})")
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, f"{value!r} is not finite; give a finite number ({unit})")
        if low is not None and (value <= low if strictly else value < low):
            self.fail(key, f"{value!r} must be {'>' if strictly else '>='} {low:g} ({unit})")
        return value

    def string(self, value, key, choices=None):
        if not isinstance(value, str):
            valid = f"one of {', '.join(map(repr, choices))}" if choices else "a string"
            self.fail(key, f"is {_describe(value)}; give {valid}")
        if choices is not None and value not in choices:
            self.fail(key, f"{value!r} is not one of {', '.join(map(repr, choices))}")
        return value

    def path(self, value, key, what):
        text = self.string(value, key)
        if not text.strip():
            self.fail(key, f"is empty; give the path of the {what}")
        if not text.isprintable():
            self.fail(key, f"{text!r} holds a control character; give the path of the {what}")
        path = Path(text)
        if not path.is_absolute() and self.base is not None:
            path = self.base / path
        try:
            exists, folder = path.exists(), path.is_dir()
        except (OSError, ValueError) as error:  # a NUL in the name, a name too long, ...
            self.fail(key, f"{text!r} is not a usable path ({getattr(error, 'strerror', None) or error}); "
                      f"give the path of the {what}")
        if not exists:
            self.fail(key, f"{path} does not exist; give the path of the {what} (relative to the scenario file)")
        if folder:
            self.fail(key, f"{path} is a folder; give the path of the {what}")
        return path


def _join(key, name):
    return f"{key}.{name}" if key else name


def _describe(value):
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, int):
        return f"the integer {value}"
    if isinstance(value, float):
        return f"the number {value!r}"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return f"a {type(value).__name__}"


def _read_bytes(path, what):
    """The bytes of the file ``path`` (``what``: "a scenario file"), at most MAX_FILE_BYTES, or ScenarioFileError."""
    import stat

    try:
        status = path.stat()
        if not stat.S_ISREG(status.st_mode):  # a device (/dev/zero) or a pipe would be read without end
            raise ScenarioFileError(f"{path}: not a regular file (a device, a pipe or a folder); {what} must be one")
        if status.st_size > MAX_FILE_BYTES:
            raise ScenarioFileError(f"{path}: {status.st_size} bytes; {what} is at most {MAX_FILE_BYTES} bytes")
        with open(path, "rb") as handle:
            data = handle.read(MAX_FILE_BYTES + 1)  # a file that grows meanwhile is cut here too
        if len(data) > MAX_FILE_BYTES:
            raise ScenarioFileError(f"{path}: over {MAX_FILE_BYTES} bytes; {what} is at most {MAX_FILE_BYTES} bytes")
        return data
    except OSError as error:
        raise ScenarioFileError(f"{path}: cannot be read: {error.strerror or error}") from None


def load(path):
    """Read and check the scenario file ``path``.

    Parameters
    ----------
    path : path-like
        A scenario file (TOML); relative paths in it are relative to its folder.

    Returns
    -------
    ScenarioFile
        Its scenario, algorithm, each instance's kind and FMU path, and the
        output interval; run it with :func:`run`.

    Raises
    ------
    ScenarioFileError
        One line naming the file, the key and what would be valid.
    """
    path = Path(path)
    label = str(path)
    try:
        if not path.exists():
            raise ScenarioFileError(f"{label}: no such file; give a scenario file (.toml)")
        if path.is_dir():
            raise ScenarioFileError(f"{label}: is a folder; give a scenario file (.toml)")
    except OSError as error:
        raise ScenarioFileError(f"{label}: cannot be read: {error.strerror or error}") from None
    data = _read_bytes(path, "a scenario file")
    try:
        text = data.decode("utf-8-sig")  # a byte-order mark (some editors write one) is no TOML
    except UnicodeDecodeError as error:
        raise ScenarioFileError(f"{label}: not a UTF-8 text file (byte {error.start} is not UTF-8); "
                                "a scenario file is TOML text") from None
    return loads(text, label=label, base=path.parent, name=path.stem, path=path)


def loads(text, label="<scenario>", base=None, name=None, path=None):
    """Check the scenario file text ``text``; ``label`` names it in messages, ``base`` is its folder."""
    reader = _Reader(label, base)
    if "\x00" in text:
        reader.fail("", "not a text file (it holds NUL bytes); a scenario file is TOML text")
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        reader.fail("", f"not valid TOML: {error}")
    except RecursionError:
        reader.fail("", "not valid TOML here: arrays or tables nested too deeply")
    reader.keys(document, "", _TOP_KEYS, "a scenario file")

    name = reader.string(document.get("name", name or "scenario"), "name")
    if not name.strip():
        reader.fail("name", "is empty; give the scenario a name")
    description = reader.string(document.get("description", f"scenario file {label}"), "description")
    stop_time = reader.number(reader.required(document, "stop_time", ""), "stop_time", "s", low=0.0, strictly=True)
    step = reader.number(reader.required(document, "step", ""), "step", "s", low=0.0, strictly=True)
    from cosim.master.fixed_step import step_count_problem

    too_many = step_count_problem(stop_time, step)
    if too_many is not None:  # as the run would say, but here (--check said "ok" before)
        reader.fail("stop_time", f"{too_many}: give a larger step or a smaller stop_time")
    if step > stop_time:
        reader.fail("step", f"{step!r} s is longer than the run (stop_time {stop_time!r} s): give a step of at "
                            "most the stop time")
    speed = reader.number(reader.required(document, "speed", ""), "speed", "m/s")
    algorithm = reader.string(document.get("algorithm", "gauss-seidel"), "algorithm", ALGORITHMS)
    fmi_version = document.get("fmi", 2)
    if type(fmi_version) is not int or fmi_version not in (2, 3):
        reader.fail("fmi", f"is {_describe(fmi_version)}; it is 2 or 3 (the FMI version of the instances of kind "
                           "'native')")
    load_kind = reader.string(document.get("load", "tire"), "load", tuple(LOAD_INSTANCES))
    allowed = LOAD_INSTANCES[load_kind]

    parameters = {}
    kinds = {instance: DEFAULT_KINDS[instance] for instance in allowed}
    fmu_paths = {}
    instances = reader.table(document.get("instances", {}), "instances")
    for instance, entry in instances.items():
        key = f"instances.{instance}"
        if instance not in allowed:
            reader.fail(key, f"unknown instance; instances: {', '.join(allowed)} (with load = {load_kind!r})")
        entry = reader.table(entry, key)
        reader.keys(entry, key, _INSTANCE_KEYS, "an instance")
        if "path" in entry:
            kind = reader.string(entry.get("kind", "fmu"), f"{key}.kind", KINDS)
            if kind != "fmu":
                reader.fail(f"{key}.path", f"is given for kind {kind!r}; a path is for kind 'fmu' only")
            fmu_paths[instance] = reader.path(entry["path"], f"{key}.path", "FMU file")
        else:
            kind = reader.string(entry.get("kind", DEFAULT_KINDS[instance]), f"{key}.kind", KINDS)
            if kind == "fmu":
                reader.fail(f"{key}.path", "missing; kind 'fmu' needs the path of the FMU file")
        kinds[instance] = kind
        values = _parameters(reader, instance, reader.table(entry.get("parameters", {}), f"{key}.parameters"),
                             f"{key}.parameters")
        if values:
            parameters[instance] = values

    manoeuvre = reader.table(reader.required(document, "manoeuvre", ""), "manoeuvre")
    parameters.setdefault("driver", {}).update(_manoeuvre(reader, manoeuvre))

    outputs = reader.table(document.get("outputs", {}), "outputs")
    reader.keys(outputs, "outputs", _OUTPUT_KEYS, "[outputs]")
    record = _record(reader, outputs.get("record", list(DEFAULT_RECORD)), kinds)
    interval = None
    if "interval" in outputs:
        interval = reader.number(outputs["interval"], "outputs.interval", "s", low=0.0, strictly=True)

    _check_together(reader, parameters)
    scenario = Scenario(name=name, description=description, stop_time=stop_time, step=step, v_car=speed,
                        parameters=parameters, record=record, load=load_kind)
    if fmi_version == 3:
        python = [instance for instance, kind in kinds.items() if kind == "pythonfmu"]
        if python:
            reader.fail("fmi", f"is 3, but instances.{python[0]}.kind is 'pythonfmu': FMI 3.0 is for the native "
                               "FMUs (kind 'native'); the pythonfmu FMUs are FMI 2.0 only")
    return ScenarioFile(scenario=scenario, algorithm=algorithm, kinds=kinds, fmu_paths=fmu_paths,
                        output_interval=interval, path=Path(path) if path is not None else None,
                        fmi_version=fmi_version)


def _parameters(reader, instance, table, key):
    """``{name: value}`` of ``[instances.X.parameters]``, each checked against its declaration."""
    spec = SPECS[instance]
    settable = [v.name for v in spec.parameters if not (instance == "driver" and v.name in MANOEUVRE_PARAMETERS)]
    found = {}
    for name, value in table.items():
        where = f"{key}.{name}"
        if name not in settable:
            if instance == "driver" and name in MANOEUVRE_PARAMETERS:
                reader.fail(where, "is set by [manoeuvre]; the driver's parameters here: " + ", ".join(settable))
            if name in spec and spec[name].causality == "input":
                reader.fail(where, f"is an input ({'the speed sets it' if name == 'v_car' else 'connected in the loop'}); "
                            f"{instance}'s parameters: {', '.join(settable)}")
            reader.fail(where, f"unknown parameter; {instance}'s parameters: {', '.join(settable)}")
        var = spec[name]
        if var.type == "Real":
            converted = reader.number(value, where, var.unit or "1")
        elif var.type == "Integer":
            if isinstance(value, bool) or not isinstance(value, int):
                reader.fail(where, f"is {_describe(value)}; give an integer")
            converted = value
        else:
            converted = reader.string(value, where)
        problem = var.range_problem(converted)
        if problem:
            reader.fail(where, problem.split(" = ", 1)[1] if " = " in problem else problem)
        found[name] = converted
    return found


def _manoeuvre(reader, table):
    """The Driver parameters of ``[manoeuvre]``."""
    kind = reader.string(reader.required(table, "kind", "manoeuvre"), "manoeuvre.kind", tuple(MANOEUVRE_KINDS))
    value, required, optional = MANOEUVRE_KINDS[kind]
    allowed = ("kind", "angle_unit") + required + optional
    reader.keys(table, "manoeuvre", allowed, f"a {kind} manoeuvre")
    unit = None
    if "angle_unit" in table:
        unit = reader.string(table["angle_unit"], "manoeuvre.angle_unit", _ANGLE_UNITS)
    found = {"manoeuvre": value}
    if kind == "table":
        found["angle_table"] = _table(reader, table, unit)
        return found
    for name in required:
        reader.required(table, name, "manoeuvre")
    for name in required + optional:
        if name not in table:
            continue
        key = f"manoeuvre.{name}"
        parameter, quantity = _MANOEUVRE_PARAMETERS[name]
        if quantity in ("angle", "angle rate"):
            if unit is None:
                reader.fail("manoeuvre.angle_unit", f"missing; {key} is an angle: say angle_unit = \"deg\" or \"rad\"")
            shown = unit + ("/s" if quantity == "angle rate" else "")
            number = reader.number(table[name], key, shown)
            converted = math.radians(number) if unit == "deg" else number
        else:
            shown = quantity
            converted = number = reader.number(table[name], key, quantity)
        var = DRIVER[parameter]
        if var.range_problem(converted):
            reader.fail(key, f"{number!r} {shown} is out of range: {_range_in(var, unit if shown != quantity else None)}")
        found[parameter] = converted
    if kind == "ramp" and "amplitude" not in table:
        found["amplitude"] = 0.0  # no hold
    return found


def _range_in(var, unit):
    """The declared range of ``var`` in the file's unit (``deg`` or ``rad``, else the declared one)."""
    scale = math.degrees if unit == "deg" else (lambda x: x)
    suffix = f" {unit}" if unit else f" {var.unit}"
    if unit and var.unit == "rad/s":
        suffix += "/s"
    parts = []
    if var.min is not None:
        parts.append(f"{'>' if var.min_exclusive else '>='} {scale(var.min):.6g}{suffix}")
    if var.max is not None:
        parts.append(f"<= {scale(var.max):.6g}{suffix}")
    return "must be " + " and ".join(parts)


def _table(reader, table, unit):
    """The angle_table string of a table manoeuvre (from ``file`` or ``points``)."""
    if ("file" in table) == ("points" in table):
        reader.fail("manoeuvre", "a table manoeuvre needs either file = \"profile.csv\" or points = [[t, angle], ...]")
    if "points" in table:
        if unit is None:
            reader.fail("manoeuvre.angle_unit", "missing; the points' angles need it: \"deg\" or \"rad\"")
        points = table["points"]
        if not isinstance(points, list) or not points:
            reader.fail("manoeuvre.points", f"is {_describe(points)}; give an array of [time, angle] pairs")
        if len(points) > MAX_TABLE_ENTRIES:
            reader.fail("manoeuvre.points", f"has {len(points)} entries; at most {MAX_TABLE_ENTRIES}")
        times, angles = [], []
        for i, point in enumerate(points):
            key = f"manoeuvre.points[{i}]"
            if not isinstance(point, list) or len(point) != 2:
                reader.fail(key, f"is {_describe(point)}; give [time, angle] (s, {unit})")
            times.append(reader.number(point[0], key + "[0]", "s"))
            angles.append(reader.number(point[1], key + "[1]", unit))
        source = None
    else:
        source = reader.path(table["file"], "manoeuvre.file", "table's CSV file")
        try:
            times, angles, unit, lines = read_angle_csv(source, unit)
        except ScenarioFileError as error:
            raise ScenarioFileError(f"{reader.label}: manoeuvre.file: {error}") from None
    if unit == "deg":
        angles = [math.radians(angle) for angle in angles]
    problem = table_problem(times, angles)
    if problem is not None:
        index, message = problem
        index = min(index, len(times) - 1)
        if unit == "deg" and "angle" in message:
            message += " (the angles converted to rad)"
        message = "the table " + message
        if source is None:
            reader.fail(f"manoeuvre.points[{index}]", message)
        reader.fail("manoeuvre.file", f"{source} line {lines[index]}: {message}")
    return "; ".join(f"{t!r},{a!r}" for t, a in zip(times, angles))


def read_angle_csv(path, unit=None):
    """A steering-wheel angle profile from a CSV file with a header row.

    The time column is ``time`` or ``time_s`` (s); the angle column
    ``angle_deg``, ``angle_rad``, or ``angle`` with ``unit`` given
    (``"deg"``/``"rad"``).  Other columns are not read.

    Returns
    -------
    (times, angles, unit, lines)
        Floats as in the file (angles in ``unit``), and each row's line number.

    Raises
    ------
    ScenarioFileError
        Naming the file, the line and the problem.
    """
    path = Path(path)
    label = str(path)
    data = _read_bytes(path, "a table file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise ScenarioFileError(f"{label}: not a UTF-8 text CSV file (byte {error.start})") from None
    if "\x00" in text:
        raise ScenarioFileError(f"{label}: not a text CSV file (it holds NUL bytes)")
    rows = csv.reader(io.StringIO(text))
    try:
        return _read_rows(rows, label, unit)
    except csv.Error as error:
        raise ScenarioFileError(f"{label} line {rows.line_num}: not readable as CSV: {error}") from None


def _read_rows(rows, label, unit):
    header = None
    for header in rows:
        if any(cell.strip() for cell in header):
            break
    if not header or not any(cell.strip() for cell in header):
        raise ScenarioFileError(f"{label}: empty; give a header row (time,angle_deg) and rows of numbers")
    names = [cell.strip().lower() for cell in header]
    time_columns = [i for i, n in enumerate(names) if n in ("time", "time_s")]
    angle_columns = {n: i for i, n in enumerate(names) if n in ("angle_deg", "angle_rad", "angle")}
    angle_names = sum(n in ("angle_deg", "angle_rad", "angle") for n in names)
    if angle_names > len(angle_columns):  # one name twice
        angle_columns = {}
    if len(time_columns) != 1:
        raise ScenarioFileError(f"{label} line {rows.line_num}: the header needs one time column, 'time' or "
                                f"'time_s' (s); it has {len(time_columns) or 'no'} such column")
    if len(angle_columns) != 1:
        raise ScenarioFileError(f"{label} line {rows.line_num}: the header needs one angle column, 'angle_deg', "
                                "'angle_rad', or 'angle' with angle_unit in [manoeuvre]; it has "
                                f"{'two or more' if angle_names else 'none'}")
    ((angle_name, angle_column),) = angle_columns.items()
    stated = {"angle_deg": "deg", "angle_rad": "rad"}.get(angle_name)
    if stated is None and unit is None:
        raise ScenarioFileError(f"{label} line {rows.line_num}: the column 'angle' has no unit; name it angle_deg "
                                "or angle_rad, or give angle_unit in [manoeuvre]")
    if stated is not None and unit is not None and stated != unit:
        raise ScenarioFileError(f"{label} line {rows.line_num}: the column {angle_name!r} is in {stated}, but "
                                f"angle_unit says {unit!r}; make them agree (or leave angle_unit out)")
    unit = stated or unit
    time_column = time_columns[0]
    times, angles, lines = [], [], []
    for row in rows:
        if not any(cell.strip() for cell in row):
            continue
        line = rows.line_num
        if len(times) >= MAX_TABLE_ENTRIES:
            raise ScenarioFileError(f"{label} line {line}: more than {MAX_TABLE_ENTRIES} rows")
        values = []
        for column, what in ((time_column, "time"), (angle_column, angle_name)):
            if column >= len(row):
                raise ScenarioFileError(f"{label} line {line}: no {what} value (the row has {len(row)} fields)")
            try:
                values.append(float(row[column]))
            except ValueError:
                # The cell is not echoed: a file that is no angle table may hold anything (a password file).
                raise ScenarioFileError(f"{label} line {line}: the {what} value (field {column + 1}) is not a number") from None
        times.append(values[0])
        angles.append(values[1])
        lines.append(line)
    if not times:
        raise ScenarioFileError(f"{label}: no rows after the header; give rows of time,angle")
    return times, angles, unit, lines


def _record(reader, value, kinds):
    if not isinstance(value, list):
        reader.fail("outputs.record", f"is {_describe(value)}; give an array of \"instance.output\" names")
    found = []
    for i, text in enumerate(value):
        key = f"outputs.record[{i}]"
        text = reader.string(text, key)
        instance, _, output = text.partition(".")
        if instance not in SPECS:
            reader.fail(key, f"{text!r} is not INSTANCE.OUTPUT with an instance of: {', '.join(SPECS)}")
        outputs = [v.name for v in SPECS[instance].outputs]
        # An FMU file of the user's may have more outputs: the master checks those.
        if kinds.get(instance) != "fmu" and output not in outputs:
            reader.fail(key, f"{text!r}: {instance} has no output {output!r}; its outputs: {', '.join(outputs)}")
        if text in found:
            reader.fail(key, f"{text!r} is recorded twice")
        found.append(text)
    return tuple(found)


def _check_together(reader, parameters):
    """The cores' checks across parameters (a ramp's sign, a step's rise, ...)."""
    from cosim.models import CORES

    for instance, values in parameters.items():
        core = CORES[instance](**values)
        problems = core.problems()
        if problems:
            key = "manoeuvre" if instance == "driver" else f"instances.{instance}.parameters"
            reader.fail(key, f"{instance}: " + "; ".join(problems))


# --- running ----------------------------------------------------------------------------------------

def run(source, fmu_paths=None, algorithm=None, output_interval=None, **options):
    """Run a scenario file as ``eps-cosim run --scenario-file FILE`` does.

    Parameters
    ----------
    source : path-like or ScenarioFile
        A scenario file (read with :func:`load`), or one already read.
    fmu_paths : dict, optional
        ``{instance: path}``: run these instances as these FMUs, over the
        file's (``--fmu INSTANCE=PATH``).
    algorithm : {"gauss-seidel", "jacobi"}, optional
        Overrides the file's ``algorithm``.
    output_interval : float, optional
        Overrides the file's ``[outputs] interval``.
    **options
        Passed on to :func:`cosim.scenarios.runner.run_scenario`: ``sections``,
        ``controller``, ``params``, ``stop_time``, ``step``, ``out_dir``,
        ``quiet``, ``system``.

    Returns
    -------
    ScenarioResult

    Raises
    ------
    ScenarioFileError
        The file cannot be used (one line naming the file and the key).
    cosim.base.errors.ConfigurationError
        A parameter or an FMU does not fit.
    """
    from cosim.scenarios.runner import run_scenario

    found = source if isinstance(source, ScenarioFile) else load(source)
    fmu_paths = found.all_fmu_paths(fmu_paths)
    fmus = found.fmus + tuple(instance for instance in fmu_paths if instance not in found.fmus)
    return run_scenario(found.scenario, fmus=fmus, fmu_paths=fmu_paths or None,
                        algorithm=algorithm or found.algorithm,
                        output_interval=output_interval if output_interval is not None else found.output_interval,
                        **options)


# --- writing ----------------------------------------------------------------------------------------

def from_scenario(scenario, algorithm="gauss-seidel", kinds=None, fmu_paths=None, output_interval=None):
    """A :class:`ScenarioFile` for a built-in :class:`~cosim.scenarios.runner.Scenario`, to write with :func:`dumps`."""
    defaults = {instance: DEFAULT_KINDS[instance] for instance in LOAD_INSTANCES[scenario.load]}
    return ScenarioFile(scenario=scenario, algorithm=algorithm, kinds={**defaults, **(kinds or {})},
                        fmu_paths=dict(fmu_paths or {}), output_interval=output_interval)


def dumps(source):
    """A :class:`ScenarioFile` (or a :class:`~cosim.scenarios.runner.Scenario`) as scenario-file TOML.

    The file, read with :func:`loads`, gives the same parameters (each float
    written as its exact repr; angles in degrees only when they convert back
    exactly), so it runs to the same results.
    """
    import tomli_w

    if isinstance(source, Scenario):
        source = from_scenario(source)
    scenario = source.scenario
    document = {"name": scenario.name, "description": scenario.description,
                "stop_time": float(scenario.stop_time), "step": float(scenario.step),
                "speed": float(scenario.v_car), "algorithm": source.algorithm}
    if source.fmi_version != 2:
        document["fmi"] = source.fmi_version
    if scenario.load != "tire":  # the default, left out so that the common files stay short
        document["load"] = scenario.load
    driver = dict(scenario.parameters.get("driver", {}))
    document["manoeuvre"] = _manoeuvre_table(driver)
    instances = {}
    for instance in LOAD_INSTANCES[scenario.load]:
        entry = {"kind": source.kinds.get(instance, DEFAULT_KINDS[instance])}
        if instance in source.fmu_paths:
            entry["path"] = str(source.fmu_paths[instance])
        values = {name: value for name, value in scenario.parameters.get(instance, {}).items()
                  if not (instance == "driver" and name in MANOEUVRE_PARAMETERS)}
        if values:
            entry["parameters"] = {name: _plain(SPECS[instance][name], value) for name, value in values.items()}
        instances[instance] = entry
    document["instances"] = instances
    outputs = {"record": list(scenario.record)}
    if source.output_interval is not None:
        outputs["interval"] = float(source.output_interval)
    document["outputs"] = outputs
    header = (f"# eps-cosim scenario file: {scenario.name}\n"
              "# Run it with: eps-cosim run --scenario-file FILE.toml (keys: docs/scenarios.md)\n\n")
    return header + tomli_w.dumps(document)


def _plain(var, value):
    if var.type == "Real":
        return float(value)
    if var.type == "Integer":
        return int(value)
    return str(value)


def _exact_degrees(radians):
    """The shortest decimal degrees that :func:`math.radians` turns back into ``radians`` exactly, or None."""
    degrees = math.degrees(radians)
    for digits in range(0, 16):
        candidate = round(degrees, digits)
        if math.radians(candidate) == radians:
            return candidate
    return degrees if math.radians(degrees) == radians else None


def _manoeuvre_table(driver):
    """The [manoeuvre] table for Driver parameters ``driver`` (missing ones at their defaults)."""
    values = {**DRIVER.defaults(), **driver}
    chosen = values["manoeuvre"]
    if chosen == MANOEUVRE_AUTO:
        chosen = MANOEUVRE_TABLE if str(values["angle_table"]).strip() else MANOEUVRE_SINE
    kind = next(name for name, (value, _, _) in MANOEUVRE_KINDS.items() if value == chosen)
    _, required, optional = MANOEUVRE_KINDS[kind]
    if kind == "table":
        times, angles = parse_angle_table(values["angle_table"])
        degrees = [_exact_degrees(angle) for angle in angles]
        if all(d is not None for d in degrees):
            return {"kind": kind, "angle_unit": "deg", "points": [[t, d] for t, d in zip(times, degrees)]}
        return {"kind": kind, "angle_unit": "rad", "points": [[t, a] for t, a in zip(times, angles)]}
    defaults = DRIVER.defaults()
    # Optional keys left out of a file take the Driver's defaults; a ramp's amplitude, 0 (no hold).
    names = list(required)
    for name in optional:
        parameter = _MANOEUVRE_PARAMETERS[name][0]
        absent = 0.0 if (kind == "ramp" and name == "amplitude") else defaults[parameter]
        if values[parameter] != absent:
            names.append(name)
    angular = [n for n in names if _MANOEUVRE_PARAMETERS[n][1] in ("angle", "angle rate")]
    degrees = {n: _exact_degrees(float(values[_MANOEUVRE_PARAMETERS[n][0]])) for n in angular}
    unit = "deg" if all(d is not None for d in degrees.values()) else "rad"
    table = {"kind": kind}
    if angular:
        table["angle_unit"] = unit
    for name in names:
        value = float(values[_MANOEUVRE_PARAMETERS[name][0]])
        table[name] = degrees[name] if name in degrees and unit == "deg" else value
    return table
