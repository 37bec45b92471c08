"""SSP 1.0 files of the EPS loop: export, import, and running them with our master or libcosim.

An SSP (System Structure and Parameterization, 1.0) file is a zip archive
with the system's FMUs under ``resources/`` and a ``SystemStructure.ssd``
that names the component instances, their connectors, the connections,
the parameter values and a default experiment.  :func:`export_ssp` writes
one for a scenario of :mod:`cosim.scenarios`:

* the components ``plant``, ``controller``, ``tire`` and ``driver``
  (``type="application/x-fmu-sharedlibrary"``, ``source="resources/X.fmu"``)
  with every input and output as a connector;
* the connections of :data:`cosim.scenarios.EPS_CONNECTIONS`;
* one parameter binding per component, with inline ``ssv:ParameterValues``:
  every parameter of the FMU at its value for the run (the scenario's,
  the cascade's and the overrides; the FMU's default otherwise), and the
  unconnected inputs (``controller.v_car``, ``tire.v_car``) at their
  constant value.  Binding an input is allowed by SSP and by libcosim,
  which sets the value before initialisation and never touches it again;
* a ``ssd:DefaultExperiment`` with ``startTime``, ``stopTime`` and the
  communication step as the Open Simulation Platform annotation
  (``osp:FixedStepAlgorithm baseStepSize``) that libcosim reads.

libcosim parses the .ssd with fixed element prefixes, so the file uses
exactly ``ssd:``, ``ssc:``, ``ssv:`` and ``osp:``.  :func:`read_ssp`
parses namespaces properly and accepts any prefixes.

:func:`read_ssp` loads an SSP (ours or one a user edited; a ``.ssp``
archive, an unpacked folder, or a ``.ssd`` file) and checks it against
the FMUs it contains; :func:`build_ssp_master` and :func:`run_ssp` run it
with :class:`cosim.master.Master`, every component as an FMU;
:func:`run_ssp_with_libcosim` runs it with libcosim (PyPI ``libcosimpy``),
the Open Simulation Platform's engine, as a third-party master.

Differences from libcosim's reading, all on the strict side: a binding of
an unknown variable, or a connector the FMU does not have, is an error
here (libcosim warns and ignores a bad binding); every parameter binding
of a component applies, in order (libcosim applies only the first);
bindings with a ``prefix`` and sources outside the SSP are rejected.
"""

import math
import os
import posixpath
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from .master import ConfigurationError, Connection, Master

__all__ = [
    "NAMESPACES",
    "FMU_TYPE",
    "OSP_ANNOTATION_TYPE",
    "SSD_NAME",
    "LibcosimError",
    "SspComponent",
    "SspSystem",
    "SspResult",
    "export_ssp",
    "write_ssd",
    "read_ssp",
    "build_ssp_master",
    "run_ssp",
    "run_ssp_with_libcosim",
]

#: The SSP 1.0 namespaces, and the OSP annotations', by the prefix libcosim expects.
NAMESPACES = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}

#: MIME type of an FMU component in SSP 1.0.
FMU_TYPE = "application/x-fmu-sharedlibrary"

#: Annotation type under which libcosim reads its algorithm and step.
OSP_ANNOTATION_TYPE = "com.opensimulationplatform"

#: The name of the system structure inside an SSP archive.
SSD_NAME = "SystemStructure.ssd"

_SSD, _SSC, _SSV, _OSP = (NAMESPACES[p] for p in ("ssd", "ssc", "ssv", "osp"))
_TYPES = ("Real", "Integer", "Boolean", "String")


class LibcosimError(RuntimeError):
    """libcosim is missing, could not load the SSP, failed, or crashed."""


def _q(namespace, tag):
    return f"{{{namespace}}}{tag}"


# ----------------------------------------------------------------------------- export


def _format_value(type_, value):
    if type_ == "Real":
        value = float(value)
        if not math.isfinite(value):
            raise ConfigurationError(f"value {value!r} is not finite")
        return repr(value)
    if type_ == "Integer":
        return str(int(value))
    if type_ == "Boolean":
        return "true" if value else "false"
    return str(value)


def _model_variables(path):
    from fmpy import read_model_description

    try:
        description = read_model_description(str(path), validate=False)
    except Exception as error:
        raise ConfigurationError(f"{path} is not a readable FMU: {error}") from None
    return description


def _start_value(variable):
    start = variable.start
    if start is None:
        return None
    if variable.type == "Real":
        return float(start)
    if variable.type in ("Integer", "Enumeration"):
        return int(start)
    if variable.type == "Boolean":
        return start in (True, "true", "1", 1)
    return str(start)


def write_ssd(components, connections, bindings, name, stop_time, step, start_time=0.0, description=""):
    """The ``SystemStructure.ssd`` text of a system of FMU components.

    Parameters
    ----------
    components : dict
        ``{instance: (source, fmpy ModelDescription)}``; ``source`` is the
        FMU's path inside the SSP, e.g. ``"resources/EpsPlant.fmu"``.
    connections : sequence of str or Connection
        ``"source.output -> target.input"``.
    bindings : dict
        ``{instance: {name: value}}``: the parameter and input values to bind.
    name : str
        The SSD's name (we use the scenario's).
    stop_time, step, start_time : float
        Seconds; the step goes into the OSP annotation.
    description : str
        Of the system.

    Returns
    -------
    str
        The XML document.
    """
    from .core.variables import UNITS
    from .master import parse_connection

    for prefix, uri in NAMESPACES.items():
        ET.register_namespace(prefix, uri)
    root = ET.Element(_q(_SSD, "SystemStructureDescription"),
                      {"version": "1.0", "name": name, "generationTool": "eps-cosim"})
    system = ET.SubElement(root, _q(_SSD, "System"), {"name": "eps"})
    if description:
        system.set("description", description)
    elements = ET.SubElement(system, _q(_SSD, "Elements"))
    used_units = set()
    for instance, (source, model) in components.items():
        element = ET.SubElement(elements, _q(_SSD, "Component"),
                                {"name": instance, "type": FMU_TYPE, "source": source,
                                 "implementation": "CoSimulation"})
        connectors = ET.SubElement(element, _q(_SSD, "Connectors"))
        by_name = {v.name: v for v in model.modelVariables}
        for var in model.modelVariables:
            if var.causality not in ("input", "output"):
                continue
            connector = ET.SubElement(connectors, _q(_SSD, "Connector"),
                                      {"name": var.name, "kind": var.causality})
            if var.description:
                connector.set("description", var.description)
            typed = ET.SubElement(connector, _q(_SSC, var.type if var.type in _TYPES else "Real"))
            if var.type == "Real" and var.unit:
                typed.set("unit", var.unit)
                used_units.add(var.unit)
        values = bindings.get(instance, {})
        if values:
            unknown = [n for n in values if n not in by_name or by_name[n].causality not in ("parameter", "input")]
            if unknown:
                raise ConfigurationError(f"{instance} ({model.modelName}) has no parameter or input "
                                         f"{', '.join(map(repr, unknown))}")
            parameter_bindings = ET.SubElement(element, _q(_SSD, "ParameterBindings"))
            binding = ET.SubElement(parameter_bindings, _q(_SSD, "ParameterBinding"))
            holder = ET.SubElement(binding, _q(_SSD, "ParameterValues"))
            parameter_set = ET.SubElement(holder, _q(_SSV, "ParameterSet"), {"version": "1.0", "name": name})
            parameters = ET.SubElement(parameter_set, _q(_SSV, "Parameters"))
            for pname, value in values.items():
                var = by_name[pname]
                try:
                    text = _format_value(var.type, value)
                except (ConfigurationError, TypeError, ValueError) as error:
                    raise ConfigurationError(f"{instance}.{pname}: {error}") from None
                parameter = ET.SubElement(parameters, _q(_SSV, "Parameter"), {"name": pname})
                typed = ET.SubElement(parameter, _q(_SSV, var.type), {"value": text})
                if var.type == "Real" and var.unit:
                    typed.set("unit", var.unit)
                    used_units.add(var.unit)
    links = ET.SubElement(system, _q(_SSD, "Connections"))
    for text in connections:
        c = parse_connection(text)
        ET.SubElement(links, _q(_SSD, "Connection"),
                      {"startElement": c.source, "startConnector": c.output,
                       "endElement": c.target, "endConnector": c.input})
    if used_units:
        units = ET.SubElement(root, _q(_SSD, "Units"))
        for unit_name in sorted(used_units):
            unit = ET.SubElement(units, _q(_SSC, "Unit"), {"name": unit_name})
            ET.SubElement(unit, _q(_SSC, "BaseUnit"),
                          {key: str(value) for key, value in UNITS.get(unit_name, {}).items()})
    experiment = ET.SubElement(root, _q(_SSD, "DefaultExperiment"),
                               {"startTime": repr(float(start_time)), "stopTime": repr(float(stop_time))})
    annotations = ET.SubElement(experiment, _q(_SSD, "Annotations"))
    annotation = ET.SubElement(annotations, _q(_SSC, "Annotation"), {"type": OSP_ANNOTATION_TYPE})
    algorithm = ET.SubElement(annotation, _q(_OSP, "Algorithm"))
    ET.SubElement(algorithm, _q(_OSP, "FixedStepAlgorithm"), {"baseStepSize": repr(float(step))})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def export_ssp(path, scenario="parking", sections=None, controller=None, params=None, stop_time=None,
               step=None, fmu_paths=None):
    """Write a scenario of the EPS loop as an SSP 1.0 file.

    Parameters
    ----------
    path : path-like
        The ``.ssp`` file to write (replaced if it exists).
    scenario : str
        A key of :data:`cosim.scenarios.SCENARIOS`.
    sections : list of (p, z), optional
        The lead-lag cascade (rad/s); exclusive with ``controller``.
    controller : int, optional
        A Table IV controller (1-4).  With neither, the controller FMU's
        defaults (Table IV controller 4).
    params : dict, optional
        ``{instance: {name: value}}`` overrides of parameters or of input
        values, applied last.
    stop_time, step : float, optional
        Override the scenario's, for the DefaultExperiment.
    fmu_paths : dict, optional
        FMU by instance; default: :func:`cosim.build.ensure_fmus`.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ConfigurationError
        For an unknown scenario or controller, or invalid parameters.
    """
    from .build import FMU_MODELS
    from .core import SPECS
    from .paper import TABLE_IV
    from .scenarios import EPS_CONNECTIONS, SCENARIOS, check_parameters, resolve_parameters

    if scenario not in SCENARIOS:
        raise ConfigurationError(f"unknown scenario {scenario!r}; scenarios: {', '.join(SCENARIOS)}")
    if sections is not None and controller is not None:
        raise ConfigurationError("give a Table IV controller or sections, not both")
    if controller is not None:
        if controller not in TABLE_IV:
            raise ConfigurationError(f"controller {controller!r} is not in Table IV ({', '.join(map(str, TABLE_IV))})")
        sections = TABLE_IV[controller]
    preset = SCENARIOS[scenario]
    stop_time = preset.stop_time if stop_time is None else float(stop_time)
    step = preset.step if step is None else float(step)
    if not (step > 0 and math.isfinite(step)):
        raise ConfigurationError(f"step {step!r} must be a finite number > 0 (s)")
    if not (stop_time > 0 and math.isfinite(stop_time)):
        raise ConfigurationError(f"stop time {stop_time!r} must be a finite number > 0 (s)")
    resolved = resolve_parameters(preset, sections, params)
    check_parameters(resolved)
    if fmu_paths is None:
        from .build import ensure_fmus

        fmu_paths = ensure_fmus()

    connected = set(_targets(EPS_CONNECTIONS))
    components, bindings = {}, {}
    for instance, model_name in FMU_MODELS.items():
        model = _model_variables(fmu_paths[instance])
        components[instance] = (f"resources/{model_name}.fmu", model)
        # The declarations' defaults, not the modelDescription's start values: those are
        # decimal text that need not round-trip to the very double the core starts from.
        defaults = {**SPECS[instance].defaults("input"), **SPECS[instance].defaults()}
        overrides = resolved.get(instance, {})
        values = {}
        for var in model.modelVariables:
            if var.causality == "parameter":
                values[var.name] = overrides.get(var.name, defaults.get(var.name, _start_value(var)))
            elif var.causality == "input" and (instance, var.name) not in connected:
                # the scenario's speed, unless an override gives the input a value
                default = preset.v_car if var.name == "v_car" else defaults.get(var.name, _start_value(var))
                values[var.name] = overrides.get(var.name, default)
        bindings[instance] = values
    text = write_ssd(components, EPS_CONNECTIONS, bindings, name=scenario, stop_time=stop_time, step=step,
                     description=preset.description)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(handle)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            archive.writestr(SSD_NAME, text)
            for instance, (source, _) in components.items():
                archive.write(fmu_paths[instance], source)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _targets(connections):
    from .master import parse_connection

    for text in connections:
        c = parse_connection(text)
        yield (c.target, c.input)


# ----------------------------------------------------------------------------- import


@dataclass
class SspComponent:
    """One FMU component of an SSP.

    Attributes
    ----------
    name : str
        Instance name.
    source : str
        The FMU's path inside the SSP, as written in the .ssd.
    fmu : pathlib.Path
        Where the FMU file is on disk (extracted from the archive).
    model : fmpy ModelDescription
    connectors : dict
        ``{name: (kind, type)}`` as declared in the .ssd.
    """

    name: str
    source: str
    fmu: Path
    model: object
    connectors: dict = field(default_factory=dict)

    @property
    def variables(self):
        """``{name: fmpy ModelVariable}``."""
        return {v.name: v for v in self.model.modelVariables}


@dataclass
class SspSystem:
    """An SSP as read by :func:`read_ssp`, checked against its FMUs.

    Attributes
    ----------
    path : pathlib.Path
        The SSP that was read.
    name : str
        The SSD's ``name`` (ours: the scenario's name).
    components : dict
        ``{instance: SspComponent}`` in document order.
    connections : list of Connection
    parameters : dict
        ``{instance: {name: value}}``: bound parameters, and bound inputs
        that are also connected (their start values).
    inputs : dict
        ``{"instance.input": value}``: bound inputs that are not connected,
        held constant.
    start_time : float
    stop_time, step : float or None
        From the DefaultExperiment and its OSP annotation, when present.
    """

    path: Path
    name: str
    components: dict
    connections: list
    parameters: dict
    inputs: dict
    start_time: float = 0.0
    stop_time: float | None = None
    step: float | None = None
    _tmp: object = field(default=None, repr=False)

    def close(self):
        """Remove the FMUs extracted from the archive (also done when garbage-collected)."""
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def values(self, instance):
        """Every parameter and input value of ``instance`` for a run: FMU start values, then bindings."""
        component = self.components[instance]
        found = {v.name: _start_value(v) for v in component.model.modelVariables
                 if v.causality in ("parameter", "input")}
        found.update(self.parameters.get(instance, {}))
        prefix = f"{instance}."
        found.update({k[len(prefix):]: v for k, v in self.inputs.items() if k.startswith(prefix)})
        return found


def _fail(where, message):
    raise ConfigurationError(f"{where}: {message}")


def _parse_value(node, where):
    """``<ssv:Real value="..."/>`` (or Integer, Boolean, String) -> (type, value)."""
    tag = node.tag
    for type_ in _TYPES:
        if tag == _q(_SSV, type_):
            break
    else:
        local = tag.split("}")[-1]
        _fail(where, f"value element {local!r} is not supported (use ssv:Real, ssv:Integer, ssv:Boolean "
                     f"or ssv:String)")
    text = node.get("value")
    if text is None:
        _fail(where, f"ssv:{type_} has no value attribute")
    try:
        if type_ == "Real":
            value = float(text)
            if not math.isfinite(value):
                raise ValueError
        elif type_ == "Integer":
            value = int(text.strip())
        elif type_ == "Boolean":
            if text.strip() not in ("true", "false", "1", "0"):
                raise ValueError
            value = text.strip() in ("true", "1")
        else:
            value = text
    except ValueError:
        _fail(where, f"{text!r} is not a valid ssv:{type_} value")
    return type_, value


def _parameter_set(node, where):
    if node.tag != _q(_SSV, "ParameterSet"):
        _fail(where, f"expected ssv:ParameterSet, found {node.tag.split('}')[-1]!r}")
    found = []
    parameters = node.find(_q(_SSV, "Parameters"))
    for parameter in (parameters if parameters is not None else []):
        if parameter.tag != _q(_SSV, "Parameter"):
            continue
        name = parameter.get("name")
        if not name:
            _fail(where, "an ssv:Parameter has no name")
        children = [child for child in parameter if child.tag != _q(_SSC, "Annotations")
                    and child.tag != _q(_SSV, "Annotations")]
        if len(children) != 1:
            _fail(f"{where}, parameter {name!r}", "needs exactly one value element (e.g. ssv:Real)")
        found.append((name, *_parse_value(children[0], f"{where}, parameter {name!r}")))
    return found


def _parse_xml(path, what):
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as error:
        raise ConfigurationError(f"{what} is not well-formed XML: {error}") from None


def _check_binding(component, name, type_, value, where):
    var = component.variables.get(name)
    if var is None or var.causality not in ("parameter", "input"):
        settable = ", ".join(v.name for v in component.model.modelVariables if v.causality in ("parameter", "input"))
        found = f"no variable {name!r}" if var is None else f"{name!r} as {var.causality}, not as parameter or input"
        _fail(where, f"{component.source} has {found}; its parameters and inputs: {settable}")
    if type_ == var.type:
        return value
    if type_ == "Integer" and var.type == "Real":
        return float(value)
    _fail(where, f"{component.name}.{name} is {var.type}, the binding gives ssv:{type_}")


def read_ssp(path):
    """Read an SSP 1.0 file and check it against the FMUs it contains.

    Parameters
    ----------
    path : path-like
        A ``.ssp`` archive, a folder holding ``SystemStructure.ssd``, or a
        ``.ssd`` file; FMU sources are relative to the .ssd.

    Returns
    -------
    SspSystem
        Holding the FMUs extracted to a temporary folder until it is closed
        or garbage-collected.

    Raises
    ------
    ConfigurationError
        With one line naming the problem: not an SSP, no or malformed .ssd,
        a component that is not an FMU or whose FMU is missing, a connector
        or a bound variable the FMU does not have, a connection to an
        unknown element or connector, an input connected twice.
    """
    path = Path(path)
    label = str(path)
    tmp = None
    if path.is_dir():
        ssd_path = path / SSD_NAME
        if not ssd_path.is_file():
            raise ConfigurationError(f"{label}: no {SSD_NAME} in the folder")
        base = path
    elif path.is_file() and path.suffix.lower() == ".ssd":
        ssd_path, base = path, path.parent
    elif path.is_file():
        if not zipfile.is_zipfile(path):
            raise ConfigurationError(f"{label} is not an SSP file (not a zip archive)")
        tmp = tempfile.TemporaryDirectory(prefix="eps_ssp_")
        base = Path(tmp.name)
        try:
            with zipfile.ZipFile(path) as archive:
                names = set(archive.namelist())
                if SSD_NAME not in names:
                    raise ConfigurationError(f"{label}: the archive has no {SSD_NAME}")
                for member in archive.infolist():
                    target = posixpath.normpath(member.filename)
                    if target.startswith("../") or target.startswith("/") or target == "..":
                        raise ConfigurationError(f"{label}: archive member {member.filename!r} points outside it")
                archive.extractall(base)
        except zipfile.BadZipFile as error:
            tmp.cleanup()
            raise ConfigurationError(f"{label} is not a readable SSP archive: {error}") from None
        except ConfigurationError:
            tmp.cleanup()
            raise
        ssd_path = base / SSD_NAME
    else:
        raise ConfigurationError(f"{label}: no such SSP file")
    try:
        return _read_ssd(path, ssd_path, base, tmp)
    except BaseException:
        if tmp is not None:
            tmp.cleanup()
        raise


def _read_ssd(path, ssd_path, base, tmp):
    where = f"{path}: {SSD_NAME}" if ssd_path.name == SSD_NAME and path != ssd_path else str(ssd_path)
    root = _parse_xml(ssd_path, where)
    if root.tag != _q(_SSD, "SystemStructureDescription"):
        _fail(where, f"the root element is {root.tag!r}, not ssd:SystemStructureDescription in the SSP 1.0 "
                     f"namespace {_SSD}")
    name = root.get("name") or path.stem
    system = root.find(_q(_SSD, "System"))
    if system is None:
        _fail(where, "no ssd:System element")
    elements = system.find(_q(_SSD, "Elements"))
    if elements is None or len(elements) == 0:
        _fail(where, "the ssd:System has no ssd:Elements")

    components = {}
    for element in elements:
        local = element.tag.split("}")[-1]
        instance = element.get("name")
        if element.tag != _q(_SSD, "Component"):
            _fail(where, f"element {instance or local!r} is an ssd:{local}; only ssd:Component FMUs are supported")
        if not instance:
            _fail(where, "an ssd:Component has no name")
        if instance in components:
            _fail(where, f"two components are named {instance!r}")
        kind = element.get("type", FMU_TYPE)
        if kind != FMU_TYPE:
            _fail(where, f"component {instance!r} has type {kind!r}; only {FMU_TYPE} is supported")
        source = element.get("source")
        if not source:
            _fail(where, f"component {instance!r} has no source")
        if ":" in source.split("/")[0] or source.startswith("/"):
            _fail(where, f"component {instance!r}: source {source!r} is not a path inside the SSP")
        relative = posixpath.normpath(source)
        if relative.startswith("../") or relative == "..":
            _fail(where, f"component {instance!r}: source {source!r} points outside the SSP")
        fmu = base / relative
        if not fmu.is_file():
            _fail(where, f"component {instance!r}: its FMU {source!r} is not in the SSP")
        model = _model_variables_for(fmu, where, instance, source)
        component = SspComponent(instance, source, fmu, model)
        variables = component.variables
        connectors = element.find(_q(_SSD, "Connectors"))
        for connector in (connectors if connectors is not None else []):
            if connector.tag != _q(_SSD, "Connector"):
                continue
            cname, ckind = connector.get("name"), connector.get("kind")
            if not cname or not ckind:
                _fail(where, f"component {instance!r}: a connector lacks its name or kind")
            types = [child.tag.split("}")[-1] for child in connector if child.tag.startswith(f"{{{_SSC}}}")
                     and child.tag.split("}")[-1] in _TYPES + ("Enumeration", "Binary")]
            var = variables.get(cname)
            if var is None:
                ports = ", ".join(n for n, v in variables.items() if v.causality in ("input", "output"))
                _fail(where, f"component {instance!r}: connector {cname!r} is not a variable of {source}; its "
                             f"inputs and outputs: {ports}")
            if ckind in ("input", "output", "parameter", "calculatedParameter") and ckind != var.causality:
                _fail(where, f"component {instance!r}: connector {cname!r} is declared {ckind}, "
                             f"but {source} has it as {var.causality}")
            if types and types[0] != var.type:
                _fail(where, f"component {instance!r}: connector {cname!r} is declared ssc:{types[0]}, "
                             f"but {source} has it as {var.type}")
            component.connectors[cname] = (ckind, var.type)
        components[instance] = component

    connections, fed = [], {}
    links = system.find(_q(_SSD, "Connections"))
    for link in (links if links is not None else []):
        if link.tag != _q(_SSD, "Connection"):
            continue
        ends = [link.get(a) for a in ("startElement", "startConnector", "endElement", "endConnector")]
        text = f"{ends[0]}.{ends[1]} -> {ends[2]}.{ends[3]}"
        if not all(ends):
            _fail(where, f"connection {text}: connections to the system's own connectors are not supported; "
                         "give startElement, startConnector, endElement and endConnector")
        for element_name, connector_name, kinds in ((ends[0], ends[1], ("output",)),
                                                    (ends[2], ends[3], ("input",))):
            if element_name not in components:
                _fail(where, f"connection {text}: no component {element_name!r}; components: {', '.join(components)}")
            component = components[element_name]
            if connector_name not in component.connectors:
                _fail(where, f"connection {text}: {element_name} has no connector {connector_name!r}; its "
                             f"connectors: {', '.join(component.connectors) or 'none'}")
            kind = component.variables[connector_name].causality
            if kind not in kinds:
                _fail(where, f"connection {text}: {element_name}.{connector_name} is an {kind}, not an {kinds[0]}")
        if any(child.tag.endswith("Transformation") for child in link):
            _fail(where, f"connection {text}: transformations are not supported")
        if (ends[2], ends[3]) in fed:
            _fail(where, f"{ends[2]}.{ends[3]} is connected twice ({fed[(ends[2], ends[3])]} and {text})")
        connection = Connection(*ends)
        fed[(ends[2], ends[3])] = connection
        connections.append(connection)

    parameters, inputs = {}, {}
    for element in elements:
        instance = element.get("name")
        component = components[instance]
        holder = element.find(_q(_SSD, "ParameterBindings"))
        for binding in (holder if holder is not None else []):
            if binding.tag != _q(_SSD, "ParameterBinding"):
                continue
            bwhere = f"{where}: component {instance!r} parameter binding"
            if binding.get("prefix"):
                _fail(bwhere, "a prefix is not supported")
            source = binding.get("source")
            if source:
                relative = posixpath.normpath(source)
                if ":" in source.split("/")[0] or source.startswith("/") or relative.startswith("../"):
                    _fail(bwhere, f"source {source!r} is not a path inside the SSP")
                ssv_path = ssd_path.parent / relative
                if not ssv_path.is_file():
                    _fail(bwhere, f"its source {source!r} is not in the SSP")
                set_node = _parse_xml(ssv_path, f"{path}: {source}")
                entries = _parameter_set(set_node, f"{bwhere} {source!r}")
            else:
                values = binding.find(_q(_SSD, "ParameterValues"))
                if values is None:
                    _fail(bwhere, "has neither a source nor ssd:ParameterValues")
                sets = [child for child in values if child.tag == _q(_SSV, "ParameterSet")]
                if len(sets) != 1:
                    _fail(bwhere, "ssd:ParameterValues needs one ssv:ParameterSet")
                entries = _parameter_set(sets[0], bwhere)
            for pname, type_, value in entries:
                value = _check_binding(component, pname, type_, value, f"{bwhere}, parameter {pname!r}")
                var = component.variables[pname]
                if var.causality == "input" and (instance, pname) not in fed:
                    inputs[f"{instance}.{pname}"] = value
                else:
                    parameters.setdefault(instance, {})[pname] = value

    start_time, stop_time, step = 0.0, None, None
    experiment = root.find(_q(_SSD, "DefaultExperiment"))
    if experiment is not None:
        try:
            start_time = float(experiment.get("startTime", "0"))
            stop_time = float(experiment.get("stopTime")) if experiment.get("stopTime") is not None else None
        except ValueError:
            _fail(where, "ssd:DefaultExperiment startTime/stopTime is not a number")
        for annotation in experiment.iter(_q(_SSC, "Annotation")):
            if annotation.get("type") != OSP_ANNOTATION_TYPE:
                continue
            for fixed in annotation.iter(_q(_OSP, "FixedStepAlgorithm")):
                try:
                    step = float(fixed.get("baseStepSize"))
                except (TypeError, ValueError):
                    _fail(where, "osp:FixedStepAlgorithm has no numeric baseStepSize")
        if stop_time is not None and not (math.isfinite(stop_time) and stop_time > start_time):
            _fail(where, f"ssd:DefaultExperiment stopTime {stop_time!r} must be finite and after startTime")
        if step is not None and not (math.isfinite(step) and step > 0):
            _fail(where, f"osp:FixedStepAlgorithm baseStepSize {step!r} must be a finite number > 0")
    return SspSystem(path=path, name=name, components=components, connections=connections,
                     parameters=parameters, inputs=inputs, start_time=start_time, stop_time=stop_time,
                     step=step, _tmp=tmp)


def _model_variables_for(fmu, where, instance, source):
    try:
        model = _model_variables(fmu)
    except ConfigurationError:
        _fail(where, f"component {instance!r}: {source} is not a readable FMU")
    if model.coSimulation is None:
        _fail(where, f"component {instance!r}: {source} has no co-simulation interface")
    from .components import missing_slave_script

    # pythonfmu 0.7.0's fmi2Instantiate crashes the process (in any importer) when the
    # slave script it names is missing from the FMU: say so instead.
    script = missing_slave_script(fmu)
    if script is not None:
        _fail(where, f"component {instance!r}: {source} is a pythonfmu FMU without its slave script "
                     f"{script}; instantiating it would crash")
    return model


# ----------------------------------------------------------------------------- running


def _check_core_parameters(system, params):
    """Range checks of the cores for components that are our FMUs under their default names."""
    from .build import FMU_MODELS
    from .scenarios import check_parameters

    values = {}
    for instance, component in system.components.items():
        if FMU_MODELS.get(instance) == component.model.modelName:
            bound = dict(system.parameters.get(instance, {}))
            bound.update((params or {}).get(instance, {}))
            variables = component.variables
            values[instance] = {k: v for k, v in bound.items()
                                if k in variables and variables[k].causality == "parameter"}
    check_parameters(values)


def _split_overrides(system, params):
    parameters = {k: dict(v) for k, v in system.parameters.items()}
    inputs = dict(system.inputs)
    fed = {(c.target, c.input) for c in system.connections}
    for instance, values in (params or {}).items():
        if instance not in system.components:
            raise ConfigurationError(f"override for unknown instance {instance!r}; instances: "
                                     f"{', '.join(system.components)}")
        variables = system.components[instance].variables
        for name, value in values.items():
            var = variables.get(name)
            if var is not None and var.causality == "input" and (instance, name) not in fed:
                inputs[f"{instance}.{name}"] = value
            else:
                parameters.setdefault(instance, {})[name] = value
    return parameters, inputs


def build_ssp_master(system, algorithm="gauss-seidel", params=None):
    """A :class:`~cosim.master.Master` of an SSP, every component an FMU from the SSP.

    Parameters
    ----------
    system : SspSystem or path-like
        As from :func:`read_ssp`.
    algorithm : {"gauss-seidel", "jacobi"}
        Gauss-Seidel steps the EPS instances in
        :data:`cosim.scenarios.GAUSS_SEIDEL_ORDER`; a system with other
        instance names in document order.
    params : dict, optional
        ``{instance: {name: value}}`` overriding the SSP's bindings.

    Raises
    ------
    ConfigurationError
        Naming every wiring problem (e.g. an input neither connected nor bound).
    """
    from .components import ComponentError, FmuComponent
    from .scenarios import GAUSS_SEIDEL_ORDER

    if not isinstance(system, SspSystem):
        system = read_ssp(system)
    _check_core_parameters(system, params)
    parameters, inputs = _split_overrides(system, params)
    order = list(GAUSS_SEIDEL_ORDER) if set(system.components) == set(GAUSS_SEIDEL_ORDER) else list(system.components)
    components = {}
    try:
        for instance in order:
            component = system.components[instance]
            try:
                components[instance] = FmuComponent(instance, component.fmu)
            except ComponentError as error:
                message = str(error).replace(str(component.fmu), component.source)
                raise ConfigurationError(f"{system.path}: {message}") from None
        return Master(components, system.connections, inputs=inputs, parameters=parameters, order=order,
                      algorithm=algorithm)
    except BaseException:
        for component in components.values():
            component.terminate()
        raise


def _sections(system, params):
    from .scenarios import controller_sections

    if "controller" not in system.components:
        return []
    values = system.values("controller")
    values.update((params or {}).get("controller", {}))
    return controller_sections(values)


@dataclass
class SspResult:
    """A run of an SSP with our master: like :class:`cosim.scenarios.ScenarioResult`, plus the file."""

    ssp: Path
    result: object

    def __getattr__(self, name):
        if name in ("ssp", "result"):
            raise AttributeError(name)
        return getattr(self.result, name)

    def summary(self):
        """The JSON-ready summary: that of ``run SCENARIO`` plus ``"ssp"``."""
        found = self.result.summary()
        found["ssp"] = str(self.ssp)
        return found


def run_ssp(path, algorithm="gauss-seidel", params=None, stop_time=None, step=None, out_dir=None,
            output_interval=None, quiet=True, progress=None):
    """Run an SSP with our master, every component as an FMU, and compute the metrics.

    Parameters
    ----------
    path : path-like or SspSystem
        An :class:`SspSystem` is closed after the run.
    algorithm : {"gauss-seidel", "jacobi"}
    params : dict, optional
        ``{instance: {name: value}}`` overriding the SSP's bindings.
    stop_time, step : float, optional
        Override the DefaultExperiment's stop time and OSP step.
    out_dir, output_interval, quiet, progress
        As for :func:`cosim.scenarios.run_scenario`.

    Returns
    -------
    SspResult
        ``.summary()`` as ``eps-cosim run SCENARIO`` reports it, with the
        SSD's name as the scenario, the controller as its Table IV number
        when the bound cascade is one of Table IV (else ``"custom"``), and
        ``"ssp"``: the file.

    Raises
    ------
    ConfigurationError
        For a malformed SSP, missing FMU, unknown connector, bad binding, or
        no stop time or step (in the file or given).
    """
    from .paper import TABLE_IV
    from .scenarios import (DEFAULT_RECORD, DIVERGENCE_LIMIT, ScenarioResult, _ProgressBar, prepare_output,
                            tau_s_metrics, write_outputs)

    system = path if isinstance(path, SspSystem) else read_ssp(path)
    try:
        stop_time = system.stop_time if stop_time is None else float(stop_time)
        step = system.step if step is None else float(step)
        if stop_time is None:
            raise ConfigurationError(f"{system.path}: no stopTime in ssd:DefaultExperiment; give a stop time")
        if step is None:
            raise ConfigurationError(f"{system.path}: no step (osp:FixedStepAlgorithm baseStepSize in "
                                     "ssd:DefaultExperiment); give a step")
        sections = _sections(system, params)
        label = next((number for number, cascade in TABLE_IV.items()
                      if [tuple(map(float, s)) for s in cascade] == sections), "custom")
        outputs = {f"{i}.{n}" for i, c in system.components.items() for n, v in c.variables.items()
                   if v.causality == "output" and v.type == "Real"}
        record = [name for name in DEFAULT_RECORD if name in outputs]
        limits = {"plant.tau_s": DIVERGENCE_LIMIT} if "plant.tau_s" in outputs else {}

        if progress is None and not quiet:
            progress = _ProgressBar(f"{system.name} (SSP)")
        master = build_ssp_master(system, algorithm=algorithm, params=params)
        files = prepare_output(out_dir, master)  # only once the system is wired and checked
        csv_path = files.get("csv")
        run = master.run(stop_time, step, start_time=system.start_time, record=record,
                         output_interval=output_interval, limits=limits, csv_path=csv_path, progress=progress)
    finally:
        system.close()
    index, max_abs, note = tau_s_metrics(run, stop_time, system.start_time)
    result = SspResult(ssp=Path(system.path), result=ScenarioResult(
        scenario=system.name, controller=label, sections=sections, run=run, vibration_index=index,
        max_abs_tau_s=max_abs, files=files, note=note))
    write_outputs(result, f"{system.name} (SSP), controller {label}")
    return result


# ----------------------------------------------------------------------------- libcosim


def _import_libcosim():
    try:
        from libcosimpy.CosimExecution import CosimExecution  # noqa: F401
    except ImportError as error:
        raise LibcosimError(
            f"libcosim is not available ({error}): install libcosimpy, e.g. pip install libcosimpy "
            "(it comes with eps-cosim's test extra: pip install -e '.[test]')") from None


def run_ssp_with_libcosim(path, step=None, stop_time=None, record=("plant.tau_s",), isolate=True, timeout=None):
    """Run an SSP with libcosim (the Open Simulation Platform's engine) and return the recorded outputs.

    libcosim (its ``fixed_step_algorithm``) sets the bound values in the
    instantiated state, then, in initialisation mode, transfers outputs to
    inputs a few times, leaves initialisation mode and transfers once more.
    Each step is Jacobi: every component gets the inputs transferred after
    the previous step (the outputs at ``t``), all step over ``[t, t+h]`` (in
    a thread pool), then every output is read and transferred.  That is
    exactly our master's ``algorithm="jacobi"``.  Its clock counts integer
    nanoseconds: the FMUs get ``t = k*h_ns/1e9`` and ``h = t_(k+1) - t_k``
    as doubles, which differ from a floating-point master's ``k*h`` and
    ``h`` by an ulp now and then; that is the only difference (fed these
    times, our Jacobi master reproduces libcosim bit for bit).

    Parameters
    ----------
    path : path-like
        A ``.ssp`` archive (or a folder with ``SystemStructure.ssd``).
    step : float, optional
        Communication step, s; a whole number of nanoseconds.  Default: the
        file's (libcosim then reads it from the OSP annotation itself).
    stop_time : float, optional
        Default: the DefaultExperiment's; a whole number of steps after its start.
    record : sequence of str
        ``"instance.output"`` Real outputs to record at every step.
    isolate : bool
        Run libcosim in a child Python process (default), so that a crash
        of libcosim or of an FMU raises :class:`LibcosimError` instead of
        killing the caller.  (pythonfmu 0.7.0's fmi2Instantiate segfaults
        when the FMU's slave script is missing, in any importer;
        :func:`read_ssp` checks for that case.)  ``False`` runs libcosim in
        this process: its worker threads then call the Python FMUs, which
        take this interpreter's GIL in turn.
    timeout : float, optional
        Seconds, with ``isolate``.

    Returns
    -------
    numpy structured array
        ``time`` (libcosim's time points, s) and each recorded output, one
        row per step from the start time (after initialisation) on.

    Raises
    ------
    LibcosimError
        libcosimpy is not installed, libcosim rejected the SSP, a step
        failed, or the child process crashed or timed out.
    ConfigurationError
        For a malformed SSP, an unknown recorded variable, or no step or
        stop time.
    """
    _import_libcosim()
    path = Path(path).resolve()
    record = list(record)
    if path.is_file() and path.suffix.lower() not in (".ssp", ".ssd"):
        raise ConfigurationError(f"{path}: libcosim reads an SSP archive only when its name ends in .ssp")
    system = read_ssp(path)
    try:
        file_step = system.step
        stop_time = system.stop_time if stop_time is None else float(stop_time)
        chosen_step = file_step if step is None else float(step)
        start_time = system.start_time
        if stop_time is None:
            raise ConfigurationError(f"{path}: no stopTime in ssd:DefaultExperiment; give a stop time")
        if chosen_step is None:
            raise ConfigurationError(f"{path}: no osp:FixedStepAlgorithm baseStepSize; give a step")
        references = []
        for text in record:
            instance, _, name = text.partition(".")
            component = system.components.get(instance)
            var = component.variables.get(name) if component is not None else None
            if var is None or var.causality != "output" or var.type != "Real":
                raise ConfigurationError(f"recorded variable {text!r} is not a Real output of the SSP's components")
            references.append((instance, var.valueReference))
    finally:
        system.close()
    step_ns = round(chosen_step * 1e9)
    if step_ns < 1 or abs(step_ns - chosen_step * 1e9) > 1e-6 * max(1.0, chosen_step * 1e9):
        raise ConfigurationError(f"step {chosen_step!r} s is not a whole number of nanoseconds (libcosim's time unit)")
    start_ns = round(start_time * 1e9)
    span = stop_time - start_time
    n_steps = round(span / chosen_step)
    if n_steps < 1 or abs(n_steps * chosen_step - span) > 1e-9 * max(1.0, span):
        raise ConfigurationError(f"stop time {stop_time!r} s is not a whole number of {chosen_step!r} s steps after "
                                 f"{start_time!r} s (libcosim takes whole steps)")
    if not isolate:
        return _libcosim_run(path, None if step is None else step_ns, start_ns + n_steps * step_ns, n_steps,
                             record, references)
    return _libcosim_in_child(path, step, stop_time, record, timeout)


def _libcosim_run(path, step_ns, stop_ns, n_steps, record, references):
    import ctypes

    from libcosimpy._internal import get_last_error_message, libcosimc, wrap_function
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    try:
        if step_ns is None:
            execution = CosimExecution.from_ssp_file(str(path))
        else:
            execution = CosimExecution.from_ssp_file(str(path), step_size=step_ns)
    except AssertionError:
        message = " ".join(get_last_error_message().split())
        raise LibcosimError(f"libcosim could not load {path}: {message}") from None
    observer = CosimObserver.create_time_series(buffer_size=n_steps + 1)
    if not execution.add_observer(observer):
        raise LibcosimError(f"libcosim: adding an observer failed: {get_last_error_message()}")
    indices = {}
    for (instance, reference), text in zip(references, record):
        index = execution.slave_index_from_instance_name(instance)
        if index is None:
            raise LibcosimError(f"libcosim has no instance {instance!r} in {path}")
        indices[text] = index
        if not observer.start_time_series(index, reference, CosimVariableType.REAL):
            raise LibcosimError(f"libcosim: observing {text} failed: {get_last_error_message()}")
    if not execution.simulate_until(stop_ns):
        raise LibcosimError(f"libcosim: the run failed at t = {execution.status().current_time * 1e-9:.6g} s: "
                            f"{get_last_error_message()}")
    # libcosimpy 0.0.6's time_series_real_samples drops a sample (it trims by counting step
    # numbers equal to 0, which the initial sample has), so call libcosimc directly.
    get_samples = wrap_function(
        lib=libcosimc(), funcname="cosim_observer_slave_get_real_samples",
        argtypes=[ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32, ctypes.c_int64, ctypes.c_size_t,
                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int64), ctypes.POINTER(ctypes.c_int64)],
        restype=ctypes.c_int64)
    count = n_steps + 1
    data = np.zeros(count, dtype=[("time", "f8")] + [(text, "f8") for text in record])
    observer_ptr = ctypes.cast(observer.ptr(), ctypes.c_void_p)
    times_ns = None
    for (instance, reference), text in zip(references, record):
        values = np.zeros(count, dtype=np.float64)
        steps = np.zeros(count, dtype=np.int64)
        times = np.zeros(count, dtype=np.int64)
        got = get_samples(observer_ptr, indices[text], reference, 0, count,
                          values.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                          steps.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                          times.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)))
        if got != count or not np.array_equal(steps, np.arange(count)):
            raise LibcosimError(f"libcosim returned {got} samples of {text}, expected {count} (steps 0..{n_steps})")
        if times_ns is None:
            times_ns = times
        data[text] = values
    data["time"] = times_ns.astype(np.float64) / 1e9 if times_ns is not None else 0.0
    del execution, observer
    return data


#: Prefix of the line in which the child process reports its error.
_CHILD_ERROR = "eps-cosim-libcosim-error: "


def _child_command(path, out, step, stop_time, record):
    """The child process that runs libcosim for :func:`run_ssp_with_libcosim` (``isolate=True``)."""
    command = [sys.executable, "-m", "cosim.ssp", "libcosim", str(path), str(out), "--stop-time", repr(stop_time)]
    if step is not None:
        command += ["--step", repr(float(step))]
    for text in record:
        command += ["--record", text]
    return command


def _libcosim_in_child(path, step, stop_time, record, timeout):
    with tempfile.TemporaryDirectory(prefix="eps_libcosim_") as tmp:
        out = Path(tmp) / "result.npy"
        command = _child_command(path, out, step, stop_time, record)
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise LibcosimError(f"libcosim did not finish {path} within {timeout:g} s") from None
        if done.returncode == 0 and out.is_file():
            return np.load(out)
        lines = [line.strip() for line in done.stderr.splitlines() if line.strip()]
        reported = [line[len(_CHILD_ERROR):] for line in lines if line.startswith(_CHILD_ERROR)]
        if reported:
            kind, _, message = reported[-1].partition(": ")
            raise (ConfigurationError if kind == "ConfigurationError" else LibcosimError)(message)
        if done.returncode < 0:
            import signal

            try:
                name = signal.Signals(-done.returncode).name
            except ValueError:
                name = f"signal {-done.returncode}"
            tail = f"; its last output: {lines[-1]}" if lines else ""
            raise LibcosimError(f"libcosim crashed ({name}) running {path}{tail}")
        tail = f": {lines[-1]}" if lines else ""
        raise LibcosimError(f"the libcosim process for {path} failed (exit status {done.returncode}){tail}")


def _main(argv=None):
    """``python -m cosim.ssp libcosim SSP OUT.npy [--step S] [--stop-time T] [--record X ...]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m cosim.ssp")
    parser.add_argument("mode", choices=["libcosim"])
    parser.add_argument("ssp")
    parser.add_argument("out")
    parser.add_argument("--step", type=float)
    parser.add_argument("--stop-time", type=float)
    parser.add_argument("--record", action="append", default=[])
    args = parser.parse_args(argv)
    try:
        data = run_ssp_with_libcosim(args.ssp, step=args.step, stop_time=args.stop_time,
                                     record=args.record or ["plant.tau_s"], isolate=False)
    except (ConfigurationError, LibcosimError) as error:
        message = " ".join(str(error).split())
        print(f"{_CHILD_ERROR}{type(error).__name__}: {message}", file=sys.stderr)
        return 1
    np.save(args.out, data)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
