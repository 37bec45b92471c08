"""Assertions and FMU drivers several test files share (``from helpers import ...``: pytest puts this folder on
the path)."""

import zipfile

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cosim.cli.main import main


def usage_error(capsys, argv):
    """Run the CLI on ``argv``; assert exit 2, nothing on stdout and one ``eps-cosim: error:`` line; return it."""
    status = main([str(arg) for arg in argv])
    out, err = capsys.readouterr()
    assert status == 2, (argv, out, err)
    assert "Traceback" not in out + err
    assert out == "", (argv, out)
    lines = err.strip().splitlines()
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith("eps-cosim: error: "), lines[0]
    return lines[0]


def extract_each(fmu_paths, instances, tmp_path_factory):
    """``{instance: (unzip directory, model description)}`` of the FMUs of ``instances``, each extracted once."""
    found = {}
    for instance in instances:
        target = tmp_path_factory.mktemp(instance)
        found[instance] = (extract(str(fmu_paths[instance]), unzipdir=str(target)),
                           read_model_description(str(fmu_paths[instance])))
    return found


class Slave:
    """An FMU instance through fmpy's FMU2Slave, with values by name, initialised with ``params``."""

    def __init__(self, unzipdir, md, name, params=None, start_time=0.0):
        self.md = md
        self.vars = {v.name: v for v in md.modelVariables}
        self.fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                             modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.fmu.instantiate()
        self.fmu.setupExperiment(startTime=start_time)
        for key, value in (params or {}).items():
            self.set(key, value)
        self.fmu.enterInitializationMode()
        self.fmu.exitInitializationMode()

    def set(self, name, value):
        var = self.vars[name]
        {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger,
         "String": self.fmu.setString}[var.type]([var.valueReference], [value])

    def get(self, names):
        return self.fmu.getReal([self.vars[n].valueReference for n in names])

    def free(self):
        self.fmu.terminate()
        self.fmu.freeInstance()


def comma_locale(folder):
    """``LOCPATH`` for a de_DE.UTF-8 locale (its decimal point a comma) made in ``folder`` by localedef.

    Skips the test where localedef or the de_DE locale source is missing.
    """
    import shutil
    import subprocess
    from pathlib import Path

    import pytest

    localedef = shutil.which("localedef")
    if localedef is None or not Path("/usr/share/i18n/locales/de_DE").is_file():
        pytest.skip("no localedef or no de_DE locale source here to make a comma-decimal locale")
    folder = Path(folder)
    folder.mkdir(exist_ok=True)
    made = subprocess.run([localedef, "-i", "de_DE", "-f", "UTF-8", str(folder / "de_DE.UTF-8")],
                          capture_output=True, text=True)
    if not (folder / "de_DE.UTF-8").exists():
        pytest.skip(f"localedef could not make de_DE.UTF-8: {made.stderr.strip()[:200]}")
    return str(folder)


def words_printed_by(program):
    """The words a new interpreter prints running ``program`` (``python -c``), which must succeed."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, check=True).stdout.split()


def unpack(path, folder, binaries="linux64", windows=False):
    """``(library, resource URI, GUID, {name: value reference}, {name: type})`` of an FMU unzipped into
    ``folder``, its library that of ``binaries/<binaries>/``; with ``windows``, the library's path and the URI
    as a Windows program under wine sees them (drive Z: is /)."""
    with zipfile.ZipFile(path) as archive:
        archive.extractall(folder)
    description = read_model_description(str(path))
    suffix = ".dll" if binaries in ("win64", "x86_64-windows") else ".so"
    library = folder / "binaries" / binaries / f"{description.coSimulation.modelIdentifier}{suffix}"
    uri = (folder / "resources").as_uri()
    if windows:
        library, uri = "Z:" + str(library).replace("/", "\\"), "file:///Z:" + uri[len("file://"):]
    refs = {v.name: v.valueReference for v in description.modelVariables}
    types = {v.name: v.type for v in description.modelVariables}
    return library, uri, description.guid, refs, types


def host_arguments(paths, folder, stop, step, record=("plant", "tau_s"), scenario="parking", system=False,
                   binaries="linux64", windows=False):
    """A scenario of the eps-cosim master (its instances, order, parameters, inputs, connections), as
    arguments of tests/c_host/native_host.c, over the libraries in ``binaries/<binaries>/`` (:func:`unpack`)."""
    from cosim.scenarios.runner import SCENARIOS, layout, resolve_parameters

    scenario = SCENARIOS[scenario]
    wiring = layout(scenario, system)
    parameters = resolve_parameters(scenario, system=system)
    if system:
        parameters.setdefault("system", {}).setdefault("vib_start", stop / 3.0)  # as run_scenario sets it
    inputs = {f"{instance}.v_car": scenario.v_car for instance in wiring.speed_inputs}
    args, refs, types = [], {}, {}
    for instance in wiring.order:
        library, uri, guid, refs[instance], types[instance] = unpack(paths[instance], folder / f"{instance} ü",
                                                                     binaries, windows)
        args += ["--fmu", instance, str(library), uri, guid]
    for instance, values in parameters.items():
        for name, value in values.items():
            kind = "--real" if types[instance][name] == "Real" else "--integer"
            args += [kind, instance, str(refs[instance][name]), repr(value)]
    for text, value in inputs.items():
        instance, name = text.split(".")
        args += ["--real", instance, str(refs[instance][name]), repr(value)]
    for connection in wiring.connections:
        left, right = (part.strip() for part in connection.split("->"))
        (source, output), (target, input_) = left.split("."), right.split(".")
        args += ["--connect", source, str(refs[source][output]), target, str(refs[target][input_])]
    args += ["--record", record[0], str(refs[record[0]][record[1]]), "--stop", repr(stop), "--step", repr(step)]
    return args
