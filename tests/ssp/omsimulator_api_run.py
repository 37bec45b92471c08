"""Run an SSP with OMSimulator's Python API, in a process of its own (tests/ssp/test_omsimulator.py).

``python omsimulator_api_run.py FILE.ssp RESULT.mat``, with OMSimulator's Python package on
``PYTHONPATH``.  The step is the file's own, from its ``oms:FixedStepMaster`` annotation:
OMSimulator 3.0's Python API reads no step from an SSP whose components are co-simulation FMUs
(it runs at its default 1e-3 s unless told), so it is handed over with ``setFixedStepSize``.
The stop time is the one the API reads from the file's ``DefaultExperiment``.
"""

import sys
import zipfile
from xml.etree import ElementTree as ET

OMS = "{https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd}"


def file_step(path):
    """The stepSize of the file's oms:FixedStepMaster annotation."""
    with zipfile.ZipFile(path) as archive:
        root = ET.fromstring(archive.read("SystemStructure.ssd"))
    (master,) = root.iter(f"{OMS}FixedStepMaster")
    return float(master.get("stepSize"))


def main(path, result):
    from OMSimulator import SSP

    ssp = SSP(path)  # kept while the model runs: its folder holds the extracted FMUs until it is deleted
    model = ssp.instantiate()
    model.setFixedStepSize(file_step(path))
    model.setResultFile(result)
    model.initialize()
    model.simulate()
    model.terminate()
    model.delete()


if __name__ == "__main__":
    main(*sys.argv[1:])
