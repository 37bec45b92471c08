"""The native FMUs as products: valid, the pythonfmu FMUs' interface, sources, no Python."""

import shutil
import subprocess
import zipfile
from xml.etree import ElementTree as ET

import pytest
from fmpy import read_model_description

from cosim.building.native import NATIVE_MODELS, build_fmu
from cosim.building.pythonfmu import validate

ALL = tuple(NATIVE_MODELS)


def _variables(path):
    description = read_model_description(str(path))
    return [(v.name, v.valueReference, v.type, v.causality, v.variability, v.initial, v.unit, v.start, v.min,
             v.max, v.description) for v in description.modelVariables]


def _structure(path):
    root = ET.fromstring(zipfile.ZipFile(path).read("modelDescription.xml"))
    for node in root.iter():  # layout is not content
        node.text = node.tail = None
    structure = root.find("ModelStructure")
    units = root.find("UnitDefinitions")
    return (ET.tostring(structure), ET.tostring(units), root.get("modelName"), root.get("description"),
            ET.tostring(root.find("DefaultExperiment")), ET.tostring(root.find("LogCategories")))


@pytest.mark.parametrize("instance", ALL)
def test_native_fmu_passes_fmpy_validation(native_fmu_paths, instance):
    assert validate(native_fmu_paths[instance]) == []


@pytest.mark.parametrize("instance", ALL)
def test_native_fmu_has_the_pythonfmu_fmus_variables_and_model_structure(native_fmu_paths, fmu_paths, instance):
    assert _variables(native_fmu_paths[instance]) == _variables(fmu_paths[instance])
    assert _structure(native_fmu_paths[instance]) == _structure(fmu_paths[instance])


@pytest.mark.parametrize("instance", ALL)
def test_native_fmu_is_a_source_code_fmu_without_execution_tool(native_fmu_paths, instance):
    path = native_fmu_paths[instance]
    description = read_model_description(str(path))
    cosim = description.coSimulation
    assert cosim.needsExecutionTool is False
    assert cosim.canGetAndSetFMUstate is True
    assert cosim.canSerializeFMUstate is True
    sources = description.buildConfigurations[0].sourceFileSets[0].sourceFiles
    names = zipfile.ZipFile(path).namelist()
    assert "eps_fmi2.c" in sources
    assert all(f"sources/{name}" in names for name in sources)
    assert "sources/eps_model.h" in names
    assert f"binaries/linux64/{NATIVE_MODELS[instance]}.so" in names
    # The sources ship no FMI typedefs of their own: they include the official headers.
    for name in names:
        if name.startswith("sources/"):
            text = zipfile.ZipFile(path).read(name).decode()
            assert "typedef void* fmi2Component" not in text.replace(" *", "*")
            assert "typedef enum" not in text or "fmi2Status" not in text


def test_native_guid_is_stable_across_builds_and_checked(tmp_path, native_fmu_paths):
    first = build_fmu("TireLoad", tmp_path / "a")
    second = build_fmu("TireLoad", tmp_path / "b")
    guids = {read_model_description(str(p)).guid for p in (first, second, native_fmu_paths["tire"])}
    assert len(guids) == 1
    guid = guids.pop()
    header = zipfile.ZipFile(first).read("sources/eps_model.h").decode()
    assert f'#define EPS_GUID "{guid}"' in header
    # Another model has another GUID.
    assert read_model_description(str(native_fmu_paths["plant"])).guid != guid


def _library(path, tmp_path):
    folder = tmp_path / path.stem
    with zipfile.ZipFile(path) as archive:
        archive.extractall(folder)
    return next((folder / "binaries" / "linux64").glob("*.so"))


@pytest.mark.skipif(shutil.which("readelf") is None or shutil.which("nm") is None, reason="needs binutils")
@pytest.mark.parametrize("instance", ALL)
def test_native_binary_needs_no_python(native_fmu_paths, instance, tmp_path):
    library = _library(native_fmu_paths[instance], tmp_path)
    dynamic = subprocess.run(["readelf", "-d", str(library)], capture_output=True, text=True, check=True).stdout
    needed = [line for line in dynamic.splitlines() if "(NEEDED)" in line]
    assert needed and not any("python" in line.lower() for line in needed), needed
    undefined = subprocess.run(["nm", "-D", "--undefined-only", str(library)], capture_output=True, text=True,
                               check=True).stdout.split()
    assert not [symbol for symbol in undefined if symbol.startswith(("Py", "_Py"))]
    exported = subprocess.run(["nm", "-D", "--defined-only", str(library)], capture_output=True, text=True,
                              check=True).stdout
    assert " T fmi2DoStep" in exported and " T fmi2Instantiate" in exported
    # Only the FMI functions are exported.
    assert all(line.split()[-1].startswith("fmi2") for line in exported.splitlines() if " T " in line)
    if shutil.which("ldd"):
        linked = subprocess.run(["ldd", str(library)], capture_output=True, text=True).stdout
        assert "python" not in linked.lower()


STANDARD_HEADERS = {"float.h", "locale.h", "math.h", "stdarg.h", "stddef.h", "stdio.h", "stdlib.h", "string.h"}


@pytest.mark.parametrize("version", [2, 3])
@pytest.mark.parametrize("instance", ALL)
def test_native_sources_are_strict_c99_with_only_standard_headers(native_fmu_paths, native3_fmu_paths, instance,
                                                                  version, tmp_path):
    """No operating-system call or header: the sources compile for any platform with a C99 compiler."""
    import re

    from cosim.building.native import fmi_include_dir

    with zipfile.ZipFile((native_fmu_paths if version == 2 else native3_fmu_paths)[instance]) as archive:
        names = [n for n in archive.namelist() if n.startswith("sources/")]
        archive.extractall(tmp_path, names)
    sources = tmp_path / "sources"
    for path in sources.iterdir():
        for header in re.findall(r'#include\s*[<"]([^>"]+)[>"]', path.read_text()):
            assert header in STANDARD_HEADERS or header == f"fmi{version}Functions.h" or \
                (header.startswith("eps_") and (sources / header).is_file()), (path.name, header)
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler")
    for path in sources.glob("*.c"):
        subprocess.run([compiler, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off",
                        f"-I{sources}", f"-I{fmi_include_dir()}", "-c", str(path), "-o", str(tmp_path / "x.o")],
                       check=True)
