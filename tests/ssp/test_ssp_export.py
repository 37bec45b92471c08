"""Exporting a scenario as an SSP 1.0 file (cosim/ssp/export.py, cosim/ssp/ssd.py)."""

import os
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
from fmpy import read_model_description
from ssp_helpers import OSP, SSC, SSD, STEP, STOP

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.master.fixed_step import parse_connection
from cosim.models import SPECS
from cosim.scenarios.runner import EPS_CONNECTIONS, GAUSS_SEIDEL_ORDER, SCENARIOS, run_scenario
from cosim.ssp import NAMESPACES, read_ssp, run_ssp


def test_export_writes_an_ssp_1_0_archive(parking_ssp, fmu_paths):
    with zipfile.ZipFile(parking_ssp) as archive:
        assert sorted(archive.namelist()) == sorted(
            ["SystemStructure.ssd", "resources/EpsPlant.fmu", "resources/EpsController.fmu",
             "resources/TireLoad.fmu", "resources/Driver.fmu"])
        for instance, model in (("plant", "EpsPlant"), ("controller", "EpsController"),
                                ("tire", "TireLoad"), ("driver", "Driver")):
            assert archive.read(f"resources/{model}.fmu") == fmu_paths[instance].read_bytes()
        text = archive.read("SystemStructure.ssd").decode()
    # libcosim reads the .ssd with fixed prefixes: they must be exactly these
    for prefix, uri in NAMESPACES.items():
        assert f'xmlns:{prefix}="{uri}"' in text
    for tag in ("<ssd:SystemStructureDescription", "<ssd:Component", "<ssc:Real", "<ssv:ParameterSet",
                "<ssv:Real", "<ssd:DefaultExperiment", "<ssc:Annotation", "<osp:FixedStepAlgorithm"):
        assert tag in text

    root = ET.fromstring(text)
    assert root.tag == SSD + "SystemStructureDescription" and root.get("version") == "1.0"
    components = root.findall(f"{SSD}System/{SSD}Elements/{SSD}Component")
    assert [c.get("name") for c in components] == ["plant", "controller", "tire", "driver"]
    for component in components:
        instance = component.get("name")
        assert component.get("type") == "application/x-fmu-sharedlibrary"
        assert component.get("source") == f"resources/{os.path.basename(fmu_paths[instance])}"
        model = read_model_description(str(fmu_paths[instance]))
        # the unconnected constant speed is bound, not a connector (see the fmpy test)
        expected = [(v.name, v.causality) for v in model.modelVariables if v.causality in ("input", "output")
                    and (instance, v.name) not in {("controller", "v_car"), ("tire", "v_car")}]
        connectors = component.findall(f"{SSD}Connectors/{SSD}Connector")
        assert [(c.get("name"), c.get("kind")) for c in connectors] == expected
        assert all(c.find(SSC + "Real") is not None for c in connectors)
    connections = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
                   for c in root.findall(f"{SSD}System/{SSD}Connections/{SSD}Connection")}
    assert connections == {(c.source, c.output, c.target, c.input) for c in map(parse_connection, EPS_CONNECTIONS)}
    experiment = root.find(SSD + "DefaultExperiment")
    assert float(experiment.get("startTime")) == 0.0 and float(experiment.get("stopTime")) == STOP
    fixed = experiment.find(f"{SSD}Annotations/{SSC}Annotation/{OSP}Algorithm/{OSP}FixedStepAlgorithm")
    assert float(fixed.get("baseStepSize")) == SCENARIOS["parking"].step
    # OMSimulator's own annotations: its master's step on the system, its simulation information on the experiment
    oms = NAMESPACES["oms"]
    (master,) = root.findall(f"{SSD}System/{SSD}Annotations/{SSC}Annotation[@type='org.openmodelica']/"
                             f"{{{oms}}}Annotations/{{{oms}}}SimulationInformation/{{{oms}}}FixedStepMaster")
    assert float(master.get("stepSize")) == SCENARIOS["parking"].step and master.get("description") == "oms-ma"
    assert experiment.find(f"{SSD}Annotations/{SSC}Annotation[@type='org.openmodelica']/{{{oms}}}Annotations/"
                           f"{{{oms}}}SimulationInformation") is not None
    # OMSimulator reads only the first ssc:Annotation of an ssd:Annotations; libcosim reads every one
    assert [a.get("type") for a in experiment.find(SSD + "Annotations")] == ["org.openmodelica",
                                                                            "com.opensimulationplatform"]
    assert "angle_table" not in text  # no String binding at the FMU's own (empty) start value

    system = read_ssp(parking_ssp)
    assert system.name == "parking" and system.stop_time == STOP and system.step == STEP
    assert system.inputs == {"controller.v_car": 0.0, "tire.v_car": 0.0}
    # every parameter is bound, at exactly the value the run uses (scenario values, else the declared default),
    # but a String at the FMU's own start value (the driver's empty angle_table: OMSimulator refuses it)
    for instance, spec in ((name, SPECS[name]) for name in GAUSS_SEIDEL_ORDER):
        expected = {**spec.defaults(), **SCENARIOS["parking"].parameters.get(instance, {})}
        expected = {k: v for k, v in expected.items() if not (spec[k].type == "String" and v == spec[k].start)}
        assert system.parameters[instance] == expected
        assert all(type(system.parameters[instance][k]) is type(v) for k, v in expected.items())


def test_export_cli_binds_the_cascade_the_overrides_and_the_speed(fmu_paths, tmp_path, capsys):
    out = tmp_path / "driving.ssp"
    assert main(["export-ssp", "driving", "--out", str(out), "--controller", "3",
                 "--param", "plant.J1=0.05", "--param", "driver.angle_table=0,0; 1,0.5",
                 "--stop-time", "2.5", "--step", "2e-4"]) == 0
    captured = capsys.readouterr()
    assert str(out) in captured.out
    # a String binding is valid SSP, but OMSimulator applies none: said once, on stderr
    assert captured.err.count("eps-cosim: note: driver.angle_table bound as String; OMSimulator 3.0 does not "
                              "apply String bindings") == 1
    system = read_ssp(out)
    assert system.name == "driving" and system.stop_time == 2.5 and system.step == 2e-4
    driving = SCENARIOS["driving"]
    assert system.inputs == {"controller.v_car": driving.v_car, "tire.v_car": driving.v_car}
    controller = system.parameters["controller"]
    assert controller["n_sections"] == 2
    assert [(controller[f"p_{i}"], controller[f"z_{i}"]) for i in (1, 2)] == list(TABLE_IV[3])
    assert system.parameters["plant"]["J1"] == 0.05
    assert system.parameters["tire"]["mode"] == 2
    assert system.parameters["driver"]["angle_table"] == "0,0; 1,0.5"
    # the run of the file (a String binding included) is that of the scenario with the same options
    short = run_ssp(out, stop_time=0.05)
    reference = run_scenario("driving", controller=3, params={"plant": {"J1": 0.05}, "driver": {
        "angle_table": "0,0; 1,0.5"}}, stop_time=0.05, step=2e-4, fmus=GAUSS_SEIDEL_ORDER, fmu_paths=fmu_paths)
    assert short.run.completed and short.run.steps == 250
    for name in reference.data.dtype.names:
        np.testing.assert_array_equal(short.data[name], reference.data[name])

    assert main(["export-ssp", "--out", str(tmp_path / "x.ssp"), "--controller", "2", "--section", "300:100"]) == 2
    assert main(["export-ssp", "--out", str(tmp_path / "x.ssp"), "--param", "plant.J1=-1"]) == 2
    assert main(["export-ssp", "--out", str(tmp_path / "x.ssp"), "--param", "controller.p_9=1"]) == 2
    assert main(["export-ssp", "--out", str(tmp_path / "x.zip")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 4 and all(line.startswith("eps-cosim: error: ") for line in errors)
    assert "J1" in errors[1] and "p_9" in errors[2] and ".ssp" in errors[3]
    assert not (tmp_path / "x.ssp").exists()


def test_the_old_spelling_of_export_ssp_still_works_and_says_what_replaces_it(fmu_paths, tmp_path, capsys):
    new, old = tmp_path / "new.ssp", tmp_path / "old.ssp"
    assert main(["export-ssp", "driving", "--out", str(new), "--controller", "3"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["export-ssp", str(old), "--scenario", "driving", "--controller", "3"]) == 0
    err = capsys.readouterr().err
    assert f"eps-cosim: note: export-ssp {old} is deprecated and will be removed; use export-ssp SCENARIO --out {old}" in err
    assert "export-ssp --scenario NAME is deprecated and will be removed; use export-ssp NAME" in err
    assert read_ssp(new).parameters == read_ssp(old).parameters and read_ssp(old).name == "driving"
    assert main(["export-ssp", "nowhere"]) == 2
    assert capsys.readouterr().err.startswith("eps-cosim: error: export-ssp nowhere: not a scenario; choose from ")
