"""The SSD model of an SSP 1.0 file, and writing and reading ``SystemStructure.ssd``.

libcosim parses the .ssd with fixed element prefixes, so :func:`write_ssd`
uses exactly ``ssd:``, ``ssc:``, ``ssv:`` and ``osp:``; :func:`read_ssp`
parses namespaces properly and accepts any prefixes.  :func:`read_ssp` is
stricter than libcosim: a binding of an unknown variable, or a connector
the FMU does not have, is an error (libcosim warns and ignores a bad
binding); every parameter binding of a component applies, in order
(libcosim applies only the first); bindings with a ``prefix`` and sources
outside the SSP are rejected.
"""

import math
import posixpath
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.etree import ElementTree as ET

from cosim.base.errors import ConfigurationError
from cosim.master.fixed_step import Connection

#: The SSP 1.0 namespaces, and the OSP annotations', by the prefix libcosim expects.
NAMESPACES = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
    "oms": "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd",
}
#: Annotation type under which OMSimulator reads its master algorithm and step.
OMS_ANNOTATION_TYPE = "org.openmodelica"

#: MIME type of an FMU component in SSP 1.0.
FMU_TYPE = "application/x-fmu-sharedlibrary"

#: Annotation type under which libcosim reads its algorithm and step.
OSP_ANNOTATION_TYPE = "com.opensimulationplatform"

#: The name of the system structure inside an SSP archive.
SSD_NAME = "SystemStructure.ssd"

#: At most this many bytes are extracted from an SSP archive (its .ssd, FMUs and parameter sets).
MAX_EXTRACTED_BYTES = 512 * 1024 * 1024

_SSD, _SSC, _SSV, _OSP, _OMS = (NAMESPACES[p] for p in ("ssd", "ssc", "ssv", "osp", "oms"))
_TYPES = ("Real", "Integer", "Boolean", "String")


def _q(namespace, tag):
    return f"{{{namespace}}}{tag}"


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


#: FMI 3.0's variable types by the SSP 1.0 (FMI 2.0) name of each.
_FMI3_TYPES = {"Float64": "Real", "Int32": "Integer"}


def _model_variables(path):
    from fmpy import read_model_description

    try:
        description = read_model_description(str(path), validate=False)
    except Exception as error:
        raise ConfigurationError(f"{path} is not a readable FMU: {error}") from None
    for variable in description.modelVariables:  # an FMI 3.0 FMU's types as SSP 1.0 names them
        variable.type = _FMI3_TYPES.get(variable.type, variable.type)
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


def _component_element(elements, instance, source, model, values, name, unconnected, used_units):
    """The ssd:Component of one FMU instance: its connectors and its parameter bindings; the units it
    uses go into ``used_units``."""
    element = ET.SubElement(elements, _q(_SSD, "Component"),
                            {"name": instance, "type": FMU_TYPE, "source": source,
                             "implementation": "CoSimulation"})
    connectors = ET.SubElement(element, _q(_SSD, "Connectors"))
    by_name = {v.name: v for v in model.modelVariables}
    for var in model.modelVariables:
        if var.causality not in ("input", "output") or (instance, var.name) in unconnected:
            continue
        connector = ET.SubElement(connectors, _q(_SSD, "Connector"),
                                  {"name": var.name, "kind": var.causality})
        if var.description:
            connector.set("description", var.description)
        typed = ET.SubElement(connector, _q(_SSC, var.type if var.type in _TYPES else "Real"))
        if var.type == "Real" and var.unit:
            typed.set("unit", var.unit)
            used_units.add(var.unit)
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
            if var.type == "String" and value == (var.start or ""):
                # The FMU's own start value: a binding would say nothing, and OMSimulator's Python API
                # fails on an empty String binding (ctypes.ArgumentError in setString).
                continue
            try:
                text = _format_value(var.type, value)
            except (ConfigurationError, TypeError, ValueError) as error:
                raise ConfigurationError(f"{instance}.{pname}: {error}") from None
            parameter = ET.SubElement(parameters, _q(_SSV, "Parameter"), {"name": pname})
            typed = ET.SubElement(parameter, _q(_SSV, var.type), {"value": text})
            if var.type == "Real" and var.unit:
                typed.set("unit", var.unit)
                used_units.add(var.unit)


def write_ssd(components, connections, bindings, name, stop_time, step, start_time=0.0, description="",
              unconnected=()):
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
    unconnected : collection of (instance, input)
        Inputs with no connection, left out of the connectors (their value
        is bound).  A host that reads connectors and not bindings (fmpy's
        ``simulate_ssp``) then leaves them at the FMU's start value instead
        of feeding them from another input's source.

    Returns
    -------
    str
        The XML document.
    """
    from cosim.master.fixed_step import parse_connection
    from cosim.models.variables import UNITS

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
        _component_element(elements, instance, source, model, bindings.get(instance, {}), name, unconnected,
                           used_units)
    links = ET.SubElement(system, _q(_SSD, "Connections"))
    for text in connections:
        c = parse_connection(text)
        ET.SubElement(links, _q(_SSD, "Connection"),
                      {"startElement": c.source, "startConnector": c.output,
                       "endElement": c.target, "endConnector": c.input})
    # OMSimulator reads its step from its own annotation of the system (and ignores the OSP one).
    system_annotations = ET.SubElement(system, _q(_SSD, "Annotations"))
    oms = ET.SubElement(system_annotations, _q(_SSC, "Annotation"), {"type": OMS_ANNOTATION_TYPE})
    information = ET.SubElement(ET.SubElement(oms, _q(_OMS, "Annotations")), _q(_OMS, "SimulationInformation"))
    ET.SubElement(information, _q(_OMS, "FixedStepMaster"), {"description": "oms-ma", "stepSize": repr(float(step))})
    if used_units:
        units = ET.SubElement(root, _q(_SSD, "Units"))
        for unit_name in sorted(used_units):
            unit = ET.SubElement(units, _q(_SSC, "Unit"), {"name": unit_name})
            ET.SubElement(unit, _q(_SSC, "BaseUnit"),
                          {key: str(value) for key, value in UNITS.get(unit_name, {}).items()})
    experiment = ET.SubElement(root, _q(_SSD, "DefaultExperiment"),
                               {"startTime": repr(float(start_time)), "stopTime": repr(float(stop_time))})
    annotations = ET.SubElement(experiment, _q(_SSD, "Annotations"))
    # OMSimulator's first: it reads only the first ssc:Annotation of an ssd:Annotations (libcosim reads them all).
    oms = ET.SubElement(annotations, _q(_SSC, "Annotation"), {"type": OMS_ANNOTATION_TYPE})
    ET.SubElement(ET.SubElement(oms, _q(_OMS, "Annotations")), _q(_OMS, "SimulationInformation"),
                  {"resultFile": f"{name}_res.mat", "loggingInterval": "0.0", "bufferSize": "10"})
    annotation = ET.SubElement(annotations, _q(_SSC, "Annotation"), {"type": OSP_ANNOTATION_TYPE})
    algorithm = ET.SubElement(annotation, _q(_OSP, "Algorithm"))
    ET.SubElement(algorithm, _q(_OSP, "FixedStepAlgorithm"), {"baseStepSize": repr(float(step))})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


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
            archive = zipfile.ZipFile(path)
        except zipfile.BadZipFile as error:
            tmp.cleanup()
            raise ConfigurationError(f"{label} is not a readable SSP archive: {error}") from None
        try:
            extractor = _Extractor(archive, base, label)
            if SSD_NAME not in extractor.members:
                raise ConfigurationError(f"{label}: the archive has no {SSD_NAME}")
            extractor(SSD_NAME)
            ssd_path = base / SSD_NAME
            return _read_ssd(path, ssd_path, base, tmp, extractor)
        except BaseException:
            tmp.cleanup()
            raise
        finally:
            archive.close()
    else:
        raise ConfigurationError(f"{label}: no such SSP file")
    try:
        return _read_ssd(path, ssd_path, base, tmp)
    except BaseException:
        if tmp is not None:
            tmp.cleanup()
        raise


class _Extractor:
    """Extracts the members of an SSP archive that the .ssd references, one at a time, when asked.

    Only those are written (not the whole archive, which may hold anything),
    within :data:`MAX_EXTRACTED_BYTES` in all, counted as they are
    decompressed (the sizes an archive declares may lie).
    """

    def __init__(self, archive, base, label):
        self.archive, self.base, self.label = archive, base, label
        self.members = {}
        for member in archive.infolist():
            target = posixpath.normpath(member.filename)
            if target.startswith("../") or target.startswith("/") or target == "..":
                raise ConfigurationError(f"{label}: archive member {member.filename!r} points outside it")
            self.members[target] = member
        self.extracted = 0

    def __call__(self, relative):
        """Extract member ``relative`` (normalised) if the archive has it; True when it is now on disk."""
        import shutil
        import stat
        import zlib

        member = self.members.get(relative)
        if member is None or member.is_dir():
            return False
        target = self.base / relative
        if target.is_file():
            return True
        name = member.filename
        if stat.S_ISLNK(member.external_attr >> 16):
            raise ConfigurationError(f"{self.label}: archive member {name!r} is a symbolic link; the members of an "
                                     "SSP must be plain files")
        if self.extracted + member.file_size > MAX_EXTRACTED_BYTES:
            raise ConfigurationError(f"{self.label}: archive member {name!r} declares {member.file_size} bytes; "
                                     f"at most {MAX_EXTRACTED_BYTES} bytes are extracted from an SSP")
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(target.name + ".part")
        try:
            with self.archive.open(member) as source, open(partial, "wb") as sink:
                while True:
                    chunk = source.read(1 << 20)
                    if not chunk:
                        break
                    self.extracted += len(chunk)
                    if self.extracted > MAX_EXTRACTED_BYTES:
                        raise ConfigurationError(f"{self.label}: archive member {name!r} holds more than "
                                                 f"{MAX_EXTRACTED_BYTES} bytes, the most extracted from an SSP")
                    sink.write(chunk)
        except (zipfile.BadZipFile, zlib.error, EOFError) as error:
            partial.unlink(missing_ok=True)
            raise ConfigurationError(f"{self.label}: archive member {name!r} is corrupt ({error})") from None
        except NotImplementedError as error:
            partial.unlink(missing_ok=True)
            raise ConfigurationError(f"{self.label}: archive member {name!r} cannot be read ({error})") from None
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
        shutil.move(partial, target)
        return True


def _present(base, relative, extract):
    """Whether ``base / relative`` is a file, extracting it from the archive first when there is one."""
    if extract is not None:
        return extract(relative)
    return (base / relative).is_file()


def _read_components(elements, where, base, extract):
    """The ssd:Components, each an FMU in the SSP with its connectors checked against its variables."""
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
        if not _present(base, relative, extract):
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
    return components


def _read_connections(system, components, where):
    """The ssd:Connections, output to input, each input fed once; and ``{(instance, input): connection}``."""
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
    return connections, fed


def _read_bindings(elements, components, fed, where, path, ssd_path, base, extract):
    """The parameter bindings (inline or from an .ssv): parameters, and values of inputs that no connection feeds."""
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
                if not _present(base, posixpath.normpath(posixpath.join(
                        posixpath.dirname(posixpath.relpath(str(ssd_path), str(base))), relative)), extract):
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
    return parameters, inputs


def _read_experiment(root, where):
    """The ssd:DefaultExperiment's start and stop time and its OSP base step (None where absent)."""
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
        if not math.isfinite(start_time):
            _fail(where, f"ssd:DefaultExperiment startTime {start_time!r} must be finite")
        if stop_time is not None and not (math.isfinite(stop_time) and stop_time > start_time):
            _fail(where, f"ssd:DefaultExperiment stopTime {stop_time!r} must be finite and after startTime")
        if step is not None and not (math.isfinite(step) and step > 0):
            _fail(where, f"osp:FixedStepAlgorithm baseStepSize {step!r} must be a finite number > 0")
    return start_time, stop_time, step


def _read_ssd(path, ssd_path, base, tmp, extract=None):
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

    components = _read_components(elements, where, base, extract)
    connections, fed = _read_connections(system, components, where)
    parameters, inputs = _read_bindings(elements, components, fed, where, path, ssd_path, base, extract)
    start_time, stop_time, step = _read_experiment(root, where)
    return SspSystem(path=path, name=name, components=components, connections=connections,
                     parameters=parameters, inputs=inputs, start_time=start_time, stop_time=stop_time,
                     step=step, _tmp=tmp)


def _fmi_version(fmu):
    """The fmiVersion of an FMU's modelDescription.xml, or None when it cannot be read."""
    try:
        with zipfile.ZipFile(fmu) as archive:
            with archive.open("modelDescription.xml") as file:
                for _, node in ET.iterparse(file, events=("start",)):
                    return node.get("fmiVersion")
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return None
    return None


def _model_variables_for(fmu, where, instance, source):
    version = _fmi_version(fmu)
    if version is not None and version not in ("2.0", "3.0"):
        _fail(where, f"component {instance!r}: {source} is an FMI {version} FMU; only FMI 2.0 and FMI 3.0 "
                     "co-simulation FMUs are supported")
    try:
        model = _model_variables(fmu)
    except ConfigurationError:
        _fail(where, f"component {instance!r}: {source} is not a readable FMU")
    if model.coSimulation is None:
        _fail(where, f"component {instance!r}: {source} has no co-simulation interface")
    from cosim.hosting.fmu import missing_slave_script

    # pythonfmu 0.7.0's fmi2Instantiate crashes the process (in any importer) when the
    # slave script it names is missing from the FMU: say so instead.
    script = missing_slave_script(fmu)
    if script is not None:
        _fail(where, f"component {instance!r}: {source} is a pythonfmu FMU without its slave script "
                     f"{script}; instantiating it would crash")
    return model
