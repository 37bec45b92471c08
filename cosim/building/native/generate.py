"""The modelDescription, the C variable table and the C core of a native FMU, from the Python core.

The modelDescription comes through the same code that writes the pythonfmu
FMUs' (``fmu_src/eps_fmu.py``'s ``CoreSlave.to_xml``), changed only where a
native FMU differs (no execution tool, source files, GUID); the C table
(``eps_model.h``) lists the same variables with the same value references;
the core's struct comes from its declarations and its C functions are
translated from its Python (:mod:`.translate`).
"""

import functools
import hashlib
import importlib.util
import re
import sys
from dataclasses import dataclass
from xml.etree import ElementTree as ET

from cosim.building.native.translate import Field, c_name, translate
from cosim.models import CONTROLLER, DRIVER, PLANT, TIRE
from cosim.models.controller import KV_TABLE_SIZE, MAX_SECTIONS, ControllerCore
from cosim.models.driver import (
    MANOEUVRE_AUTO,
    MANOEUVRE_RAMP,
    MANOEUVRE_SINE,
    MANOEUVRE_SINE_DWELL,
    MANOEUVRE_STEP,
    MANOEUVRE_TABLE,
    DriverCore,
)
from cosim.models.plant import PlantCore
from cosim.models.system import _BAND_ORDER as BAND_ORDER
from cosim.models.system import SYSTEM, VIBRATION_BAND_HZ, SystemCore
from cosim.models.tire import TireCore
from cosim.models.vehicle import MIN_SPEED, VEHICLE, VehicleCore

__all__ = ["NativeModel", "MODELS", "model_description", "model_header", "core_sources", "guid_of", "C_FLAGS",
           "SHARED_SOURCES", "ENTRY_SOURCES", "FMI_VERSIONS", "prefix_header", "build_description"]

#: Flags the sources need (besides the FMI 2.0 headers on the include path and
#: linking libm): C99, and no fused multiply-add or fast-math, so that the
#: results equal the Python cores' bit for bit.
C_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off")

#: The FMI-independent layer shared by every native FMU (the instance, checks, states, messages).
SHARED_SOURCES = ("eps_format.h", "eps_format.c", "eps_instance.h", "eps_instance.c")

#: The FMI versions a native FMU is built for, and the entry file (a thin layer over
#: ``eps_instance.c``) of each.
FMI_VERSIONS = (2, 3)
ENTRY_SOURCES = {2: "eps_fmi2.c", 3: "eps_fmi3.c"}

# Same capability flags as the pythonfmu FMUs, and no execution tool.
_OPTIONS = {
    "needsExecutionTool": False,
    "canHandleVariableCommunicationStepSize": True,
    "canInterpolateInputs": False,
    "canBeInstantiatedOnlyOncePerProcess": False,
    "canGetAndSetFMUstate": True,
    "canSerializeFMUstate": True,
}


@dataclass(frozen=True)
class NativeModel:
    """How one component's C core is generated and plugs into the shared FMI layer.

    The struct holds the declared variables, ``start_time`` and ``state`` (attribute ->
    :class:`Field`); the core's ``_setup`` and ``step`` are translated with what they call,
    and ``functions`` (module functions the hand-written C calls) too; ``external`` are the
    core's methods written by hand in C, and ``hand`` the C sources of what is no equation
    (messages, parsing, state checks).  ``hooks`` are C expressions over ``c`` (a pointer to
    the core struct), ``t``, ``h``, ``start``, ``buf`` and ``n``.
    """

    spec: object
    core_class: type
    core_type: str
    prefix: str
    state: dict
    hand: tuple
    hooks: dict
    inner: tuple = ()
    functions: tuple = ()
    external: tuple = ()

    @property
    def sources(self):
        """The C sources of the core: its generated header and source, then the hand-written ones."""
        inner = tuple(name for model in self.inner for name in MODELS[model].sources)
        return (f"{self.prefix}.h", f"{self.prefix}.c", *self.hand, *inner)

    def fields(self):
        """Every struct field of the core by Python attribute name."""
        ctype = {"Real": "double", "Integer": "int", "String": "char *"}
        found = {var.name: Field(ctype[var.type]) for var in self.spec.variables}
        found["start_time"] = Field("double")
        found.update(self.state)
        return found


def _hooks(prefix, **given):
    hooks = {
        "check": "0",
        "release": "(void)0",
        "rederive": "0",
        "scrub": "(void)0",
        "refusal": "0",
        "resolution": "0.0",
        "sampled": "0",
        "next_sample": "0.0",
        "sample_time": "0.0",
        "state_check": "0",
    }
    hooks.update(given)
    hooks.setdefault("setup", f"{prefix}_setup(c, start)")
    hooks.setdefault("step", f"{prefix}_step(c, t, h)")
    return hooks


_MEMORY = Field("double", length="self->n_sections", capacity="EPS_CONTROLLER_MAX_SECTIONS")
_TABLE = {"length": "self->kv_points", "capacity": "EPS_CONTROLLER_KV_TABLE_SIZE"}

MODELS = {
    "EpsPlant": NativeModel(
        PLANT, PlantCore, "EpsPlant", "eps_plant", {}, (), _hooks("eps_plant", resolution="(c)->h_max")),
    "EpsController": NativeModel(
        CONTROLLER, ControllerCore, "EpsController", "eps_controller",
        {"_coefficients": Field("double", "3 * self->n_sections", "3 * EPS_CONTROLLER_MAX_SECTIONS"),
         "_memory": _MEMORY, "_speeds": Field("double", **_TABLE), "_gains": Field("double", **_TABLE),
         "_sample_count": Field("double"), "_next_sample": Field("double"), "_tolerance": Field("double")},
        ("eps_controller_checks.c", "eps_format.h"),
        _hooks("eps_controller", check="eps_controller_check(c, buf, n)", resolution="(c)->Ts", sampled="1",
               next_sample="(c)->next_sample", sample_time="(c)->Ts",
               state_check="eps_controller_state_check(c, buf, n)"),
        functions=("tustin_section",)),
    "TireLoad": NativeModel(TIRE, TireCore, "EpsTire", "eps_tire", {}, (), _hooks("eps_tire")),
    "Driver": NativeModel(
        DRIVER, DriverCore, "EpsDriver", "eps_driver",
        {"_kind": Field("int"), "_k": Field("int"), "_omega": Field("double"),
         "_times": Field("double *", length="self->n_points"), "_angles": Field("double *", length="self->n_points"),
         "n_points": Field("int"), "ready": Field("int")},
        ("eps_driver_checks.c", "eps_format.h"),
        _hooks("eps_driver", check="eps_driver_check(c, buf, n)", release="eps_driver_release(c)",
               rederive="eps_driver_rederive(c)", scrub="((c)->times = (c)->angles = NULL)"),
        external=("_load",)),
    "EpsSystem": NativeModel(
        SYSTEM, SystemCore, "EpsSystem", "eps_system",
        {"_plant": Field("EpsPlant", core=PlantCore, prefix="eps_plant"),
         "_controller": Field("EpsController", core=ControllerCore, prefix="eps_controller"),
         "_tolerance": Field("double"),
         "_vib_coefficients": Field("double", "3 * EPS_SYSTEM_VIB_SECTIONS", "3 * EPS_SYSTEM_VIB_SECTIONS"),
         "_vib_memory": Field("double", "2 * EPS_SYSTEM_VIB_SECTIONS", "2 * EPS_SYSTEM_VIB_SECTIONS"),
         "_vib_sum": Field("double"), "_vib_count": Field("double")},
        ("eps_system_checks.c", "eps_format.h"),
        _hooks("eps_system", check="eps_system_check(c, buf, n)", resolution="(c)->h_max", sample_time="(c)->Ts",
               state_check="eps_system_state_check(c, buf, n)"),
        inner=("EpsPlant", "EpsController"), external=("_inner_setup",), functions=("band_pass_design",)),
    "Vehicle": NativeModel(
        VEHICLE, VehicleCore, "EpsVehicle", "eps_vehicle", {"_v_y": Field("double")},
        ("eps_vehicle_checks.c", "eps_format.h"),
        _hooks("eps_vehicle", check="eps_vehicle_check(c, buf, n)", refusal="eps_vehicle_refusal(c, t, buf, n)",
               resolution="(c)->h_max")),
}

#: What a generated header declares of the hand-written C: (before the struct, after it).
_HEADER_EXTRA = {
    "EpsController": (
        [f"#define EPS_CONTROLLER_MAX_SECTIONS {MAX_SECTIONS}", f"#define EPS_CONTROLLER_KV_TABLE_SIZE {KV_TABLE_SIZE}"],
        ["/* The first speed-table problem as a message into buf (size n); 0 if none. */",
         "int eps_controller_check(const EpsController *c, char *buf, unsigned long n);",
         "/* Whether a restored state is one this controller can have reached (why into buf; 0 if it is). */",
         "int eps_controller_state_check(const EpsController *c, char *buf, unsigned long n);"]),
    "Driver": (
        [f"#define EPS_DRIVER_{name.upper()} {value}" for name, value in
         (("auto", MANOEUVRE_AUTO), ("sine", MANOEUVRE_SINE), ("step", MANOEUVRE_STEP), ("ramp", MANOEUVRE_RAMP),
          ("sine_dwell", MANOEUVRE_SINE_DWELL), ("table", MANOEUVRE_TABLE))],
        ["/* Why the parameters cannot make a command (as the core's _extra_problems), into buf; 0 if they can. */",
         "int eps_driver_check(const EpsDriver *c, char *buf, unsigned long n);",
         "/* Free what setup allocated (not angle_table). */",
         "void eps_driver_release(EpsDriver *c);",
         "/* After the fields were copied from a saved state: allocate the table again; 1 if out of memory. */",
         "int eps_driver_rederive(EpsDriver *c);"]),
    "EpsSystem": (
        ['#include "eps_controller.h"', '#include "eps_plant.h"', "", f"#define EPS_SYSTEM_BAND_ORDER {BAND_ORDER}",
         f"#define EPS_SYSTEM_BAND_LOW {VIBRATION_BAND_HZ[0]!r}", f"#define EPS_SYSTEM_BAND_HIGH {VIBRATION_BAND_HZ[1]!r}",
         f"#define EPS_SYSTEM_VIB_SECTIONS {2 * BAND_ORDER}"],
        ["/* The first problem spanning several parameters, into buf; 0 if none. */",
         "int eps_system_check(const EpsSystem *c, char *buf, unsigned long n);",
         "/* Whether a restored state is one this EpsSystem can have reached (why into buf; 0 if it is). */",
         "int eps_system_state_check(const EpsSystem *c, char *buf, unsigned long n);"]),
    "Vehicle": (
        [f"#define EPS_VEHICLE_MIN_SPEED {MIN_SPEED!r}"],
        ["/* The speed problem at initialisation, into buf; 0 if none. */",
         "int eps_vehicle_check(const EpsVehicle *c, char *buf, unsigned long n);",
         "/* Why a step at t cannot be taken (the speed), into buf; 0 if it can. */",
         "int eps_vehicle_refusal(const EpsVehicle *c, double t, char *buf, unsigned long n);"]),
}


def _struct_line(name, field):
    if field.capacity is not None:
        return f"    {field.ctype} {c_name(name)}[{field.capacity}];"
    star = "" if field.ctype.endswith("*") else " "
    return f"    {field.ctype}{star}{c_name(name)};"


def core_sources(model, sources=None):
    """``{name: text}`` of the generated C core of ``model``: its header (the struct, from the
    declarations) and its source, the core's ``_setup`` and ``step`` translated from Python
    (:mod:`.translate`; ``sources`` may replace a method's source text)."""
    if sources is None:
        return dict(_translated(model))
    return _core_sources(model, sources)


@functools.lru_cache(maxsize=None)
def _translated(model):
    """The cores' C, translated once a process (the cores' source does not change while it runs)."""
    return tuple(_core_sources(model, None).items())


def _core_sources(model, sources):
    native = MODELS[model]
    prefix, struct = native.prefix, native.core_type
    fields = native.fields()
    guard = prefix.upper() + "_H"
    before, after = _HEADER_EXTRA.get(model, ([], []))
    entries = {"_setup": (), "step": ("t", "h")}
    inner_fields = {MODELS[name].core_class: MODELS[name].fields() for name in native.inner}
    text, names, public = translate(native.core_class, struct, prefix, fields, entries, inner_fields, sources=sources,
                                    external=native.external, functions=native.functions)
    header = [
        f"/* {model}: generated by eps-cosim from cosim/models ({native.core_class.__name__}); do not edit. */",
        f"#ifndef {guard}", f"#define {guard}", "", '#include "eps_prefix.h"', "", *before, "",
        f"typedef struct {struct} {{",
        *[_struct_line(name, field) for name, field in fields.items()],
        f"}} {struct};", "",
        "/* Check the parameters first; the outputs from them and the start inputs: 0, or 2 if one would be",
        " * non-finite. */",
        f"int {prefix}_setup({struct} *c, double start_time);",
        "/* Advance from t by h with the inputs held: 0, or 1 if an output or a step state would be",
        " * non-finite (then nothing is changed). */",
        f"int {prefix}_step({struct} *c, double t, double h);",
        f"int {names['_setup']}({struct} *self);",
        f"int {names['step']}({struct} *self, double t, double h);",
        *[f"int {prefix}_{name.lstrip('_')}({struct} *self); /* hand-written: nonzero if it failed */"
          for name in native.external],
        *public, *after, "", "#endif", ""]
    checked = []
    core = native.core_class
    watched = [("c->", name, fields[name]) for name in tuple(v.name for v in core.SPEC.outputs) + core._STEP_STATE]
    for attribute, kind in core._INNER_CORES:
        inner = MODELS[next(m for m in native.inner if MODELS[m].core_class is kind)].fields()
        watched += [(f"c->{c_name(attribute)}.", name, inner[name])
                    for name in tuple(v.name for v in kind.SPEC.outputs) + kind._STEP_STATE]
    for at, name, field in watched:
        if field.ctype != "double":
            continue
        if field.length is not None:
            length = field.length.replace("self->", at)
            checked.append(f"    for (i = 0; i < {length}; i++)")
            checked.append(f"        check += {at}{c_name(name)}[i] - {at}{c_name(name)}[i];")
        else:
            checked.append(f"    check += {at}{c_name(name)} - {at}{c_name(name)};")
    copies, signature = _inner_copies(native)
    if signature:
        header.insert(header.index("#endif"), signature + ";")
    # Every function the header declares carries the FMU's prefix (eps_prefix.h): several FMUs'
    # sources then link into one program.
    declared = [match.group(1) for line in header for match in [_PROTOTYPE.match(line)] if match]
    at = header.index('#include "eps_prefix.h"') + 1
    header[at:at] = [f"#define {name} EPS_NAME({name})" for name in declared]
    source = [
        f"/* {model}: generated by eps-cosim from cosim/models ({native.core_class.__name__}); do not edit.",
        " * Compile with -ffp-contract=off and without -ffast-math. */",
        "#include <math.h>", "#include <string.h>", "", f'#include "{prefix}.h"', "",
        text, "",
        "/* The outputs and step state finite (what the pythonfmu FMU's checked step sums). */",
        f"static int all_finite(const {struct} *c)", "{", "    double check = 0.0;",
        *(["    long long i;"] if any("for (i" in line for line in checked) else []),
        *checked, "    return check == 0.0;", "}", "",
        f"int {prefix}_setup({struct} *c, double start_time)", "{", "    c->start_time = start_time;",
        f"    if ({names['_setup']}(c) || !all_finite(c))", "        return 2;", "    return 0;", "}", "",
        f"int {prefix}_step({struct} *c, double t, double h)", "{", f"    {struct} saved = *c;",
        f"    if ({names['step']}(c, t, h) || !all_finite(c)) {{", "        *c = saved;", "        return 1;",
        "    }", "    return 0;", "}", "", *copies]
    return {f"{prefix}.h": "\n".join(header), f"{prefix}.c": "\n".join(source)}


_PROTOTYPE = re.compile(r"^(?!static |typedef |#)[A-Za-z_][\w \*]*?\b([a-z_]\w*)\(")


def prefix_header(prefix):
    """The C text of ``eps_prefix.h``: ``EPS_NAME(x)`` is ``<prefix>x``, the name of ``x`` in one FMU.

    Every C function of a native FMU's sources other than the FMI functions is static or named
    through it (a ``#define x EPS_NAME(x)`` beside its declaration), so that several FMUs' sources
    compile and link into one program (with ``FMI3_FUNCTION_PREFIX`` for the FMI 3.0 functions).
    """
    return "\n".join([
        "/* Generated by eps-cosim; do not edit.  The prefix of this FMU's C names other than the FMI functions. */",
        "#ifndef EPS_PREFIX_H", "#define EPS_PREFIX_H", "",
        "#define EPS_PASTE_(a, b) a##b", "#define EPS_PASTE(a, b) EPS_PASTE_(a, b)",
        f"#define EPS_NAME(name) EPS_PASTE({prefix}, name)", "", "#endif", ""])


def _inner_copies(native):
    """C of ``<prefix>_inner_cores``: the inner cores cleared and given this core's parameters and
    inputs of their names (what the core's ``_inner_cores`` does), from the declarations."""
    if not native.inner:
        return [], None
    names = {var.name for var in native.spec.variables}
    pointers = [(MODELS[m], c_name(attribute)) for m, (attribute, _) in zip(native.inner, native.core_class._INNER_CORES)]
    signature = (f"void {native.prefix}_inner_cores(const {native.core_type} *c, "
                 + ", ".join(f"{inner.core_type} *{name}" for inner, name in pointers) + ")")
    lines = [signature, "{"]
    for inner, name in pointers:
        lines.append(f"    memset({name}, 0, sizeof *{name});")
        for var in inner.spec.variables:
            if var.causality in ("parameter", "input") and var.name in names:
                lines.append(f"    {name}->{var.name} = c->{var.name};")
    return lines + ["}", ""], signature


def _adapter():
    """``fmu_src/eps_fmu.py``, the pythonfmu adapter whose XML writer is reused."""
    from cosim.building.pythonfmu import _FMU_SRC

    name = "_eps_fmu_for_native"
    module = sys.modules.get(name)
    if module is None:
        path = _FMU_SRC / "eps_fmu.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[name] = module
    return module


def _slave_class(model):
    """The pythonfmu FMU's slave class of ``model``, from its script ``fmu_src/<model>.py``."""
    from cosim.building.pythonfmu import _FMU_SRC

    name = f"_eps_fmu_script_{model}"
    module = sys.modules.get(name)
    if module is None:
        adapter = _adapter()
        saved = sys.modules.get("eps_fmu")
        sys.modules["eps_fmu"] = adapter  # what the script imports CoreSlave from
        try:
            spec = importlib.util.spec_from_file_location(name, _FMU_SRC / f"{model}.py")
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        finally:
            if saved is None:
                del sys.modules["eps_fmu"]
            else:
                sys.modules["eps_fmu"] = saved
        sys.modules[name] = module
    slave_class = getattr(module, model)
    if slave_class.core_class is not MODELS[model].core_class:
        raise ValueError(f"fmu_src/{model}.py runs {slave_class.core_class.__name__}, not "
                         f"{MODELS[model].core_class.__name__}")
    return slave_class


def guid_of(text):
    """A GUID made of the SHA-256 of ``text``: the same text, the same GUID."""
    digest = hashlib.sha256(text.encode()).hexdigest()
    return "{%s-%s-%s-%s-%s}" % (digest[:8], digest[8:12], digest[12:16], digest[16:20], digest[20:32])


def _xml_text(root):
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def model_description(model, source_names, source_digest, fmi_version=2):
    """``(xml_text, guid)`` of the native FMU of ``model`` (e.g. ``"EpsPlant"``) for FMI ``fmi_version``.

    ``source_digest`` (a hash of the C sources) enters the GUID (FMI 3.0: the instantiation
    token) with the description itself, so a binary of other sources is told apart.  The FMI 3.0
    description is the FMI 2.0 one in FMI 3.0's terms (:func:`_fmi3_description`): the same
    variables, units, ranges, descriptions and dependencies.
    """
    slave = _slave_class(model)(instance_name=model, resources=None)
    root = slave.to_xml(model_options=_OPTIONS)
    if model == "EpsController":
        # As the pythonfmu build does (cosim/building/pythonfmu.py): the description states the default step limit.
        from cosim.control.sampled import default_step_limit_statement

        root.set("description", f"{root.get('description')} {default_step_limit_statement('its default compensator')}")
    root.attrib.pop("generationDateAndTime", None)
    root.set("generationTool", "eps-cosim native C")
    cosim = root.find("CoSimulation")
    cosim.set("modelIdentifier", model)
    files = ET.SubElement(cosim, "SourceFiles")
    for name in source_names:
        if name.endswith(".c"):
            ET.SubElement(files, "File", {"name": name})
    key = "guid"
    if fmi_version == 3:
        root, key = _fmi3_description(root), "instantiationToken"
    root.set(key, "")
    guid = guid_of(_xml_text(root) + source_digest)
    root.set(key, guid)
    return _xml_text(root), guid


#: FMI 2.0 CoSimulation attributes as FMI 3.0 names them (the others have no FMI 3.0 counterpart:
#: canInterpolateInputs is false, the memory callbacks are gone).
_FMI3_COSIMULATION = {"modelIdentifier": "modelIdentifier", "needsExecutionTool": "needsExecutionTool",
                      "canBeInstantiatedOnlyOncePerProcess": "canBeInstantiatedOnlyOncePerProcess",
                      "canGetAndSetFMUstate": "canGetAndSetFMUState", "canSerializeFMUstate": "canSerializeFMUState",
                      "canHandleVariableCommunicationStepSize": "canHandleVariableCommunicationStepSize"}
_FMI3_TYPES = {"Real": "Float64", "Integer": "Int32", "String": "String"}


def _fmi3_description(root):
    """The FMI 3.0 modelDescription of a native FMU from its FMI 2.0 one (an element tree).

    Each ScalarVariable becomes a Float64, Int32 or String with the same name, value
    reference, description, causality, variability, unit, range and start; the ModelStructure
    lists the same outputs and initial unknowns with their dependencies as value references.
    The source files are listed by ``sources/buildDescription.xml`` (:func:`build_description`).
    """
    fmi3 = ET.Element("fmiModelDescription", {"fmiVersion": "3.0"})
    for key, value in root.attrib.items():
        if key not in ("fmiVersion", "guid", "numberOfEventIndicators"):
            fmi3.set(key, value)
    cosim = root.find("CoSimulation")
    ET.SubElement(fmi3, "CoSimulation", {new: cosim.get(old) for old, new in _FMI3_COSIMULATION.items()
                                         if cosim.get(old) is not None})
    for name in ("UnitDefinitions", "TypeDefinitions"):
        if root.find(name) is not None:
            fmi3.append(root.find(name))
    categories = root.find("LogCategories")
    if categories is not None:
        for category in categories:
            category.set("description", category.get("description").replace("fmi2", "fmi3"))
        fmi3.append(categories)
    if root.find("DefaultExperiment") is not None:
        fmi3.append(root.find("DefaultExperiment"))
    variables = ET.SubElement(fmi3, "ModelVariables")
    references = []
    for scalar in root.find("ModelVariables"):
        typed = scalar[0]
        variable = ET.SubElement(variables, _FMI3_TYPES[typed.tag], scalar.attrib)
        references.append(scalar.get("valueReference"))
        start = typed.attrib.pop("start", None)
        for key, value in typed.attrib.items():
            variable.set(key, value)
        if start is not None:
            if typed.tag == "String":
                ET.SubElement(variable, "Start", {"value": start})
            else:
                variable.set("start", start)
    # FMI 3.0 wants the independent variable declared: time, after the declared variables (their
    # value references unchanged); fmi3GetFloat64 gives the current communication point.
    ET.SubElement(variables, "Float64", {"name": "time", "valueReference": str(len(references)),
                                         "description": "Simulation time", "causality": "independent",
                                         "variability": "continuous", "unit": "s"})
    units = fmi3.find("UnitDefinitions")
    if units is None:
        units = ET.Element("UnitDefinitions")
        fmi3.insert(list(fmi3).index(fmi3.find("CoSimulation")) + 1, units)
    if not any(unit.get("name") == "s" for unit in units):
        second = ET.Element("Unit", {"name": "s"})
        ET.SubElement(second, "BaseUnit", {"s": "1"})
        at = next((i for i, unit in enumerate(units) if unit.get("name") > "s"), len(units))
        units.insert(at, second)
    structure = ET.SubElement(fmi3, "ModelStructure")
    for group, tag in (("Outputs", "Output"), ("InitialUnknowns", "InitialUnknown")):
        for unknown in root.find("ModelStructure").iterfind(group + "/Unknown"):
            attributes = {"valueReference": references[int(unknown.get("index")) - 1]}
            if unknown.get("dependencies") is not None:
                attributes["dependencies"] = " ".join(references[int(index) - 1]
                                                      for index in unknown.get("dependencies").split())
            ET.SubElement(structure, tag, attributes)
    return fmi3


def build_description(model, source_names):
    """The text of an FMI 3.0 source FMU's ``sources/buildDescription.xml``: its C files, C99."""
    root = ET.Element("fmiBuildDescription", {"fmiVersion": "3.0"})
    configuration = ET.SubElement(root, "BuildConfiguration", {"modelIdentifier": model})
    files = ET.SubElement(configuration, "SourceFileSet", {"language": "C99", "compilerOptions": " ".join(C_FLAGS)})
    for name in source_names:
        if name.endswith(".c"):
            ET.SubElement(files, "SourceFile", {"name": name})
    return _xml_text(root)


def _c_string(text):
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'


def _c_real(value):
    value = float(value)
    return value.hex() if value != 0.0 else "0.0"


_TYPE = {"Real": "EPS_REAL", "Integer": "EPS_INTEGER", "String": "EPS_STRING"}
_CAUSALITY = {"parameter": "EPS_PARAMETER", "input": "EPS_INPUT", "output": "EPS_OUTPUT"}


_VARIABLE_TYPE = [
    "#ifndef EPS_VARIABLE_DEFINED",
    "#define EPS_VARIABLE_DEFINED",
    "enum { EPS_REAL, EPS_INTEGER, EPS_BOOLEAN, EPS_STRING };",
    "enum { EPS_PARAMETER, EPS_INPUT, EPS_OUTPUT };",
    "",
    "typedef struct EpsVariable {",
    "    const char *name;",
    "    int type, causality;",
    "    size_t offset; /* of the value in the core struct */",
    "    double start_real;",
    "    int start_integer;",
    "    const char *start_string;",
    "    int has_min, min_exclusive, has_max;",
    "    double min, max;",
    "    const char *range_text;",
    "} EpsVariable;",
    "#endif",
    "",
]


def variable_table(model, symbol):
    """C lines: ``static const EpsVariable symbol[]``, the declared variables of ``model`` by value reference."""
    native = MODELS[model]
    lines = [f"/* {model}: indexed by value reference. */",
             f"static const EpsVariable {symbol}[{len(native.spec.variables)}] = {{"]
    for vr, var in enumerate(native.spec.variables):
        start_real = _c_real(var.start) if var.type == "Real" else "0.0"
        start_int = str(int(var.start)) if var.type == "Integer" else "0"
        start_text = _c_string(var.start) if var.type == "String" else "NULL"
        lines.append(
            f"    /* {vr} */ {{{_c_string(var.name)}, {_TYPE[var.type]}, {_CAUSALITY[var.causality]}, "
            f"offsetof({native.core_type}, {var.name}), {start_real}, {start_int}, {start_text}, "
            f"{int(var.min is not None)}, {int(bool(var.min_exclusive))}, {int(var.max is not None)}, "
            f"{_c_real(var.min or 0.0)}, {_c_real(var.max or 0.0)}, {_c_string(var.range_text())}}},")
    return lines + ["};", ""]


def model_header(model, guid):
    """The C text of ``eps_model.h`` for ``model``: identity, variable table, core hooks."""
    native = MODELS[model]
    spec = native.spec
    hooks = native.hooks
    real_inputs = [str(vr) for vr, v in enumerate(spec.variables) if v.causality == "input" and v.type == "Real"]
    lines = [
        f"/* {model}: generated by eps-cosim from the variable declarations of cosim/models; do not edit. */",
        "#ifndef EPS_MODEL_H",
        "#define EPS_MODEL_H",
        "",
        "#include <stddef.h>",
        "",
        f'#include "{native.sources[0]}"',
        "",
        f"#define EPS_MODEL_NAME {_c_string(model)}",
        f"#define EPS_GUID {_c_string(guid)}",
        f"typedef {native.core_type} EpsCore;",
        "",
        *_VARIABLE_TYPE,
        f"#define EPS_N_VARIABLES {len(spec.variables)}",
        "",
        *variable_table(model, "eps_variables"),
        "/* The value references of the Real inputs, checked before every step. */",
        f"#define EPS_N_REAL_INPUTS {len(real_inputs)}",
        f"static const int eps_real_inputs[{max(1, len(real_inputs))}] = {{{', '.join(real_inputs) or '0'}}};",
        "",
        f"#define EPS_CORE_SETUP(c, start) {hooks['setup']}",
        f"#define EPS_CORE_STEP(c, t, h) {hooks['step']}",
        f"#define EPS_CORE_CHECK(c, buf, n) {hooks['check']}",
        f"#define EPS_CORE_RELEASE(c) {hooks['release']}",
        f"#define EPS_CORE_REDERIVE(c) {hooks['rederive']}",
        f"#define EPS_CORE_SCRUB(c) {hooks['scrub']}",
        f"#define EPS_CORE_REFUSAL(c, t, buf, n) {hooks['refusal']}",
        f"#define EPS_CORE_RESOLUTION(c) {hooks['resolution']}",
        f"#define EPS_CORE_SAMPLED {hooks['sampled']}",
        f"#define EPS_CORE_NEXT_SAMPLE(c) {hooks['next_sample']}",
        f"#define EPS_CORE_SAMPLE_TIME(c) {hooks['sample_time']}",
        f"#define EPS_CORE_STATE_CHECK(c, buf, n) {hooks['state_check']}",
        "",
        "#endif",
        "",
    ]
    return "\n".join(lines)


def tables_header(models):
    """The C text of the variable tables of several models (``eps_<core>_variables``), for a plain-C loop."""
    lines = ["/* Generated by eps-cosim from the variable declarations of cosim/models; do not edit. */",
             "#ifndef EPS_TABLES_H", "#define EPS_TABLES_H", "", "#include <stddef.h>", ""]
    lines += [f'#include "{MODELS[model].sources[0]}"' for model in models] + [""]
    lines += _VARIABLE_TYPE
    for model in models:
        symbol = MODELS[model].sources[0][:-2] + "_variables"
        lines += [f"#define {symbol.upper()}_COUNT {len(MODELS[model].spec.variables)}"]
        lines += variable_table(model, symbol)
    return "\n".join(lines + ["#endif", ""])
