"""Assertions and FMU drivers several test files share (``from helpers import ...``: pytest puts this folder on
the path)."""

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
