"""Reading an SSP and running it with our master (cosim/ssp/ssd.py, cosim/ssp/simulation.py)."""

import json
import re
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from fmpy.util import read_csv
from helpers import usage_error
from ssp_helpers import SSD, SSV, _edit

from cosim.base.errors import ConfigurationError
from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.scenarios.runner import controller_parameters, run_scenario
from cosim.ssp import NAMESPACES, read_ssp, run_ssp


def test_run_ssp_reports_like_run_scenario_and_matches_it(parking_ssp, tmp_path, capsys):
    assert main(["run", "--ssp", str(parking_ssp), "--stop-time", "0.3", "--json", "--quiet",
                 "--out", str(tmp_path / "ssp")]) == 0
    ours = json.loads(capsys.readouterr().out)
    assert main(["run", "parking", "--controller", "4", "--stop-time", "0.3", "--json", "--quiet",
                 "--out", str(tmp_path / "scn")]) == 0
    reference = json.loads(capsys.readouterr().out)
    assert set(ours) == set(reference) | {"ssp"} and ours["ssp"] == str(parking_ssp)
    for key in ("scenario", "controller", "sections", "status", "vibration_index", "vibrates", "max_abs_tau_s",
                "stop_time", "step", "steps", "algorithm"):
        assert ours[key] == reference[key], key
    assert ours["controller"] == 4 and ours["scenario"] == "parking"
    # the exported bindings reproduce the scenario bit for bit
    a, b = read_csv(ours["result_csv"]), read_csv(reference["result_csv"])
    assert a.dtype.names == b.dtype.names and len(a) == 3001
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name])
    assert json.loads((tmp_path / "ssp" / "summary.json").read_text())["ssp"] == str(parking_ssp)


def test_an_edited_unpacked_ssp_with_other_prefixes_runs(parking_ssp, fmu_paths, tmp_path):
    """A user's edit: controller 3 instead of 4, stop time 0.2 s, rewritten by a tool with its own prefixes."""
    folder = tmp_path / "edited"
    with zipfile.ZipFile(parking_ssp) as archive:
        archive.extractall(folder)
    tree = ET.parse(folder / "SystemStructure.ssd")
    for prefix, uri in zip(("a", "b", "c", "d"), NAMESPACES.values()):
        ET.register_namespace(prefix, uri)
    new = {"n_sections": "2", "p_1": "300", "z_1": "100", "p_2": "5", "z_2": "25"}
    for component in tree.getroot().iter(SSD + "Component"):
        if component.get("name") == "controller":
            for parameter in component.iter(SSV + "Parameter"):
                if parameter.get("name") in new:
                    parameter[0].set("value", new[parameter.get("name")])
    tree.getroot().find(SSD + "DefaultExperiment").set("stopTime", "0.2")
    tree.write(folder / "SystemStructure.ssd", xml_declaration=True, encoding="UTF-8")
    for prefix, uri in NAMESPACES.items():
        ET.register_namespace(prefix, uri)
    assert "<a:SystemStructureDescription" in (folder / "SystemStructure.ssd").read_text()

    result = run_ssp(folder)
    summary = result.summary()
    assert summary["controller"] == 3 and summary["sections"] == [list(s) for s in TABLE_IV[3]]
    assert summary["stop_time"] == 0.2 and summary["steps"] == 2000
    reference = run_scenario("parking", controller=3, stop_time=0.2, fmu_paths=fmu_paths)
    np.testing.assert_array_equal(result.run.traces["plant.tau_s"][1], reference.run.traces["plant.tau_s"][1])
    assert result.vibration_index == reference.vibration_index


MALFORMED = [  # (case, edit of the .ssd text, members dropped, expected in the message)
    ("no-ssd", None, ("SystemStructure.ssd",), "has no SystemStructure.ssd"),
    ("truncated", lambda t: t[: len(t) // 2], (), "not well-formed XML"),
    ("ssp2", lambda t: t.replace("http://ssp-standard.org/SSP1/SystemStructureDescription", "urn:other"), (),
     "not ssd:SystemStructureDescription"),
    ("missing-fmu", None, ("resources/Driver.fmu",),
     "component 'driver': its FMU 'resources/Driver.fmu' is not in the SSP"),
    ("unknown-element", lambda t: t.replace('startElement="plant"', 'startElement="plnt"', 1), (),
     "no component 'plnt'"),
    ("unknown-connector", lambda t: t.replace('endConnector="tau_s"', 'endConnector="tau_x"'), (),
     "controller has no connector 'tau_x'"),
    ("connector-not-in-fmu", lambda t: t.replace('name="tau_l" kind="input"', 'name="tau_load" kind="input"'), (),
     "connector 'tau_load' is not a variable of resources/EpsPlant.fmu"),
    ("wrong-kind", lambda t: t.replace('name="tau_l" kind="input"', 'name="tau_l" kind="output"'), (),
     "connector 'tau_l' is declared output"),
    ("unknown-parameter", lambda t: t.replace('<ssv:Parameter name="J1">', '<ssv:Parameter name="J9">'), (),
     "has no variable 'J9'"),
    ("bad-value", lambda t: t.replace('value="0.044"', 'value="abc"'), (), "'abc' is not a valid ssv:Real value"),
    ("output-bound", lambda t: t.replace('<ssv:Parameter name="J1">', '<ssv:Parameter name="tau_s">'), (),
     "'tau_s' as output"),
    ("twice-connected", lambda t: t.replace('startElement="tire" startConnector="tau_l" endElement="plant" '
                                            'endConnector="tau_l"', 'startElement="driver" startConnector="tau_h" '
                                            'endElement="plant" endConnector="tau_h"'), (), "connected twice"),
]


@pytest.mark.parametrize("edit, drop, expected", [case[1:] for case in MALFORMED],
                         ids=[case[0] for case in MALFORMED])
def test_a_malformed_ssp_is_a_one_line_error(parking_ssp, tmp_path, edit, drop, expected):
    broken = _edit(parking_ssp, tmp_path / "broken.ssp", edit, drop)
    with pytest.raises(ConfigurationError) as error:
        read_ssp(broken)
    assert expected in str(error.value) and "\n" not in str(error.value)


def test_run_ssp_cli_errors(parking_ssp, tmp_path, capsys):
    not_zip = tmp_path / "text.ssp"
    not_zip.write_text("hello")
    no_fmu = _edit(parking_ssp, tmp_path / "no_fmu.ssp", drop=("resources/TireLoad.fmu",))
    negative = _edit(parking_ssp, tmp_path / "negative.ssp", lambda t: t.replace('value="0.044"', 'value="-1.0"'))
    unbound = _edit(parking_ssp, tmp_path / "unbound.ssp",  # the controller's v_car binding removed
                    lambda t: re.sub(r'<ssv:Parameter name="v_car">.*?</ssv:Parameter>', "", t, count=1, flags=re.S))
    # pythonfmu's fmi2Instantiate crashes the process when the slave script is missing from the FMU
    scriptless = _edit(parking_ssp, tmp_path / "scriptless.ssp",
                       fmu_edit=lambda name, data, module: None if name == f"resources/{module}.py" else data)
    cases = [
        (["run"], "give a scenario"),
        (["run", "parking", "--ssp", str(parking_ssp)], "not both"),
        (["run", "--ssp", str(parking_ssp), "--controller", "2"], "does not apply to --ssp"),
        (["run", "--ssp", str(parking_ssp), "--fmu-all"], "does not apply to --ssp"),
        (["run", "--ssp", str(tmp_path / "absent.ssp")], "no such SSP file"),
        (["run", "--ssp", str(not_zip)], "not an SSP file"),
        (["run", "--ssp", str(no_fmu)], "'resources/TireLoad.fmu' is not in the SSP"),
        (["run", "--ssp", str(negative)], "plant"),
        (["run", "--ssp", str(unbound)], "controller.v_car is not connected and has no value"),
        (["run", "--ssp", str(scriptless)], "without its slave script"),
        (["run", "--ssp", str(parking_ssp), "--param", "plant.J1=0"], "J1"),
    ]
    for argv, expected in cases:
        assert expected in usage_error(capsys, argv + ["--out", str(tmp_path / "out")]), argv


def test_controller_sections_read_from_parameter_values():
    """The cascade a run reports, from an SSP's (possibly hand-edited) controller values."""
    from cosim.base.paper import TABLE_IV
    from cosim.scenarios.runner import controller_sections

    assert controller_sections({}) == [tuple(map(float, s)) for s in TABLE_IV[4]]  # the defaults
    assert controller_sections({"n_sections": 1, "p_1": "5", "z_1": 2}) == [(5.0, 2.0)]
    assert controller_sections({"n_sections": 0}) == []
    assert controller_sections({"n_sections": "two"}) == []
    assert controller_sections({"n_sections": 2, "p_2": "pole"}) == []


def test_fmpy_simulate_ssp_reads_the_exported_parking_system_as_our_master_does(parking_ssp, tmp_path):
    """fmpy's own SSP runner (a Jacobi loop that reads connectors and no bindings) on the exported file.

    With the constant speed declared as an unconnected input connector, fmpy fed controller.v_car
    from another input's source (K_v fell from 35 towards 15 as the column turned).
    """
    from fmpy.ssp.simulation import simulate_ssp

    stop, step = 0.3, 1e-4
    theirs = simulate_ssp(str(parking_ssp), stop_time=stop, step_size=step)
    ours = run_ssp(parking_ssp, stop_time=stop, step=step, algorithm="jacobi", quiet=True).result.run.data
    assert np.all(theirs["controller.K_v"] == 35.0)  # the parking gain at 0 m/s, throughout
    assert "controller.v_car" not in theirs.dtype.names and "tire.v_car" not in theirs.dtype.names
    assert len(theirs) == len(ours)
    n = len(theirs)
    # fmpy counts time by adding the step (so its count of rows depends on the rounding: the same as
    # ours here, one fewer over 4 s; docs/interop.md) and labels a row with the time before its step:
    # the traces agree to 0.2 % of the peak, against 13 % with the speed misread.
    peak = np.max(np.abs(ours["plant.tau_s"]))
    assert np.max(np.abs(theirs["plant.tau_s"][:n] - ours["plant.tau_s"][:n])) < 2e-3 * peak


def test_run_ssp_warns_beyond_the_step_limit_as_run_does(parking_ssp, tmp_path, capsys):
    coarse = ["--step", "1e-3", "--stop-time", "0.05", "--json", "--quiet"]
    assert main(["run", "--ssp", str(parking_ssp), *coarse, "--out", str(tmp_path / "ssp")]) == 0
    ours, err = capsys.readouterr()
    assert main(["run", "parking", "--controller", "4", *coarse, "--out", str(tmp_path / "scn")]) == 0
    reference, reference_err = capsys.readouterr()
    (warning,) = json.loads(ours)["warnings"]
    assert warning == json.loads(reference)["warnings"][0] and "exceeds the step limit" in warning
    assert f"eps-cosim: warning: {warning}" in err and err == reference_err
    fine = run_ssp(parking_ssp, stop_time=0.01, out_dir=tmp_path / "fine", quiet=True)  # its own 1e-4 s
    assert fine.summary()["warnings"] == []
    # the SSP's bindings decide: controller 2's cascade makes a limit below the file's step
    slow = run_ssp(parking_ssp, stop_time=0.01, step=3e-4, out_dir=tmp_path / "c2", quiet=True,
                   params={"controller": controller_parameters(TABLE_IV[2])})
    assert len(slow.summary()["warnings"]) == 1
    assert run_ssp(parking_ssp, stop_time=0.01, step=3e-4, out_dir=tmp_path / "c4",
                   quiet=True).summary()["warnings"] == []  # controller 4's limit is 5.8e-4 s
