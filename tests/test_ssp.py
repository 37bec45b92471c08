"""SSP export and import, and libcosim as a third-party master on the exported file (issue 7, items 1-2).

What is compared with libcosim: the parking scenario (Table IV controller 4,
the FMUs' defaults) exported with a stop time of 1 s instead of 4 s to keep
the test short; libcosim runs it with the file's own step (it reads the OSP
annotation itself) and our master runs it with ``algorithm="jacobi"`` and
the same step.  tau_s is compared at every one of the 10001 time points, and
the vibration index of both traces (RMS of the 15-100 Hz band, over
t >= stop_time/3 = 0.33 s) to 1 %.
"""

import io
import json
import os
import re
import signal
import subprocess
import sys
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.util import read_csv

import cosim.ssp
from cosim.cli import main
from cosim.core import SPECS
from cosim.master import ConfigurationError, parse_connection
from cosim.metrics import vibration_index
from cosim.paper import TABLE_IV
from cosim.scenarios import EPS_CONNECTIONS, GAUSS_SEIDEL_ORDER, SCENARIOS, run_scenario
from cosim.ssp import (NAMESPACES, LibcosimError, build_ssp_master, export_ssp, read_ssp, run_ssp,
                       run_ssp_with_libcosim)

STOP = 1.0
STEP = 1e-4
RECORD = ["plant.tau_s", "driver.theta_ref"]
SSD = "{%s}" % NAMESPACES["ssd"]
SSC = "{%s}" % NAMESPACES["ssc"]
SSV = "{%s}" % NAMESPACES["ssv"]
OSP = "{%s}" % NAMESPACES["osp"]


@pytest.fixture(scope="module")
def parking_ssp(fmu_paths, tmp_path_factory):
    return export_ssp(tmp_path_factory.mktemp("ssp") / "parking.ssp", "parking", stop_time=STOP,
                      fmu_paths=fmu_paths)


@pytest.fixture(scope="module")
def libcosim_run(parking_ssp):
    """libcosim on the file, in a child process; step and stop time from the file."""
    return run_ssp_with_libcosim(parking_ssp, record=RECORD, timeout=600)


def _jacobi(parking_ssp, time_grid_ns=None):
    system = read_ssp(parking_ssp)
    master = build_ssp_master(system, algorithm="jacobi")
    if time_grid_ns is not None:
        # Hand every FMU libcosim's times: t_k = k*h_ns/1e9 and h = t_(k+1) - t_k.
        for component in master.components.values():
            def bind(inner=component.bind_step):
                step = inner()

                def on_grid(t, h):
                    k = round(t / STEP)
                    t0, t1 = k * time_grid_ns / 1e9, (k + 1) * time_grid_ns / 1e9
                    return step(t0, t1 - t0)
                return on_grid
            component.bind_step = bind  # the master then calls it (Component.step_code)
    return master.run(system.stop_time, system.step, record=RECORD)


@pytest.fixture(scope="module")
def jacobi_run(parking_ssp):
    return _jacobi(parking_ssp)


def _edit(ssp, out, edit=None, drop=(), fmu_edit=None):
    """A copy of ``ssp`` with its .ssd text edited, members dropped, or the Driver FMU's files edited."""
    with zipfile.ZipFile(ssp) as src, zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            if info.filename in drop:
                continue
            data = src.read(info)
            if info.filename == "SystemStructure.ssd" and edit is not None:
                data = edit(data.decode()).encode()
            if info.filename == "resources/Driver.fmu" and fmu_edit is not None:
                fmu, buffer = zipfile.ZipFile(io.BytesIO(data)), io.BytesIO()
                module = fmu.read("resources/slavemodule.txt").decode().strip()
                with zipfile.ZipFile(buffer, "w") as new:
                    for member in fmu.infolist():
                        content = fmu_edit(member.filename, fmu.read(member), module)
                        if content is not None:
                            new.writestr(member, content)
                data = buffer.getvalue()
            dst.writestr(info, data)
    return out


# ----------------------------------------------------------------------------- export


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
        expected = [(v.name, v.causality) for v in model.modelVariables if v.causality in ("input", "output")]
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

    system = read_ssp(parking_ssp)
    assert system.name == "parking" and system.stop_time == STOP and system.step == STEP
    assert system.inputs == {"controller.v_car": 0.0, "tire.v_car": 0.0}
    # every parameter is bound, at exactly the value the run uses (scenario values, else the declared default)
    for instance, spec in ((name, SPECS[name]) for name in GAUSS_SEIDEL_ORDER):
        expected = {**spec.defaults(), **SCENARIOS["parking"].parameters.get(instance, {})}
        assert system.parameters[instance] == expected
        assert all(type(system.parameters[instance][k]) is type(v) for k, v in expected.items())


def test_export_cli_binds_the_cascade_the_overrides_and_the_speed(fmu_paths, tmp_path, capsys):
    out = tmp_path / "driving.ssp"
    assert main(["export-ssp", str(out), "--scenario", "driving", "--controller", "3",
                 "--param", "plant.J1=0.05", "--param", "driver.angle_table=0,0; 1,0.5",
                 "--stop-time", "2.5", "--step", "2e-4"]) == 0
    assert str(out) in capsys.readouterr().out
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

    assert main(["export-ssp", str(tmp_path / "x.ssp"), "--controller", "2", "--section", "300:100"]) == 2
    assert main(["export-ssp", str(tmp_path / "x.ssp"), "--param", "plant.J1=-1"]) == 2
    assert main(["export-ssp", str(tmp_path / "x.ssp"), "--param", "controller.p_9=1"]) == 2
    assert main(["export-ssp", str(tmp_path / "x.zip")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 4 and all(line.startswith("eps-cosim: error: ") for line in errors)
    assert "J1" in errors[1] and "p_9" in errors[2] and ".ssp" in errors[3]
    assert not (tmp_path / "x.ssp").exists()


# ----------------------------------------------------------------------------- our master on an SSP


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
        assert main(argv + ["--out", str(tmp_path / "out")]) == 2, argv
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("eps-cosim: error: ") and expected in lines[0], (argv, lines)


# ----------------------------------------------------------------------------- libcosim


def test_libcosim_matches_our_jacobi_master_to_floating_point_noise(libcosim_run, jacobi_run, parking_ssp):
    lib, ours = libcosim_run, jacobi_run.data
    assert jacobi_run.completed and len(lib) == len(ours) == round(STOP / STEP) + 1
    # libcosim took the file's step: its clock counts nanoseconds, t_k = k * 100000 ns
    np.testing.assert_array_equal(lib["time"], np.arange(len(lib)) * 100000 / 1e9)
    assert np.max(np.abs(lib["time"] - ours["time"])) <= 4 * np.finfo(float).eps * STOP
    tau_lib, tau_ours = lib["plant.tau_s"], ours["plant.tau_s"]
    scale = np.max(np.abs(tau_ours))
    assert scale > 1.0  # a real steering run, not zeros
    noise = np.max(np.abs(tau_lib - tau_ours))
    assert noise <= 1e-9 * scale, noise
    vi_lib = vibration_index(lib["time"], tau_lib, STOP)
    vi_ours = vibration_index(ours["time"], tau_ours, STOP)
    assert vi_ours > 0.0 and abs(vi_lib / vi_ours - 1.0) < 0.01

    # The tolerance tells couplings apart: Gauss-Seidel on the same file is far outside it.
    system = read_ssp(parking_ssp)
    gauss_seidel = build_ssp_master(system, algorithm="gauss-seidel").run(0.3, STEP, record=["plant.tau_s"])
    n = len(gauss_seidel.data)
    assert np.max(np.abs(gauss_seidel.data["plant.tau_s"] - tau_lib[:n])) > 1e4 * 1e-9 * scale


def test_libcosim_equals_our_jacobi_master_bit_for_bit_on_its_time_grid(libcosim_run, parking_ssp):
    """The only difference is time: fed libcosim's t and h, our Jacobi master gives the same doubles."""
    run = _jacobi(parking_ssp, time_grid_ns=100000)
    for name in RECORD:
        np.testing.assert_array_equal(run.data[name], libcosim_run[name])


def test_libcosim_errors_are_exceptions(parking_ssp, tmp_path, monkeypatch):
    # an FMU whose slave class fails: libcosim reports it, the child exits, we raise
    failing = _edit(parking_ssp, tmp_path / "failing.ssp",
                    fmu_edit=lambda name, data, module: data + b"\nraise RuntimeError('boom in the driver')\n"
                    if name == f"resources/{module}.py" else data)
    with pytest.raises(LibcosimError, match="boom in the driver"):
        run_ssp_with_libcosim(failing, stop_time=0.01, timeout=300)
    # our master says so too; in a child process, because a pythonfmu FMU that fails to instantiate
    # can crash a process that has already loaded another build of the same model
    done = subprocess.run([sys.executable, "-m", "cosim", "run", "--ssp", str(failing), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "could not instantiate" in done.stderr and "boom in the driver" in done.stderr
    with pytest.raises(ConfigurationError, match="not a Real output"):
        run_ssp_with_libcosim(parking_ssp, record=["plant.J1"])
    with pytest.raises(ConfigurationError, match="whole number of"):
        run_ssp_with_libcosim(parking_ssp, stop_time=0.00015)
    # a crash of the child (libcosim segfaults on some FMU failures) is an error, not a dead caller
    monkeypatch.setattr(cosim.ssp, "_child_command", lambda *args: [
        sys.executable, "-c", f"import os; os.kill(os.getpid(), {int(signal.SIGSEGV)})"])
    with pytest.raises(LibcosimError, match=r"crashed \(SIGSEGV\)"):
        run_ssp_with_libcosim(parking_ssp, stop_time=0.01)


def test_libcosimpy_missing_is_a_clear_error(parking_ssp, monkeypatch):
    monkeypatch.setitem(sys.modules, "libcosimpy", None)
    monkeypatch.setitem(sys.modules, "libcosimpy.CosimExecution", None)
    with pytest.raises(LibcosimError, match="pip install libcosimpy"):
        run_ssp_with_libcosim(parking_ssp)


def test_controller_sections_read_from_parameter_values():
    """The cascade a run reports, from an SSP's (possibly hand-edited) controller values."""
    from cosim.paper import TABLE_IV
    from cosim.scenarios import controller_sections

    assert controller_sections({}) == [tuple(map(float, s)) for s in TABLE_IV[4]]  # the defaults
    assert controller_sections({"n_sections": 1, "p_1": "5", "z_1": 2}) == [(5.0, 2.0)]
    assert controller_sections({"n_sections": 0}) == []
    assert controller_sections({"n_sections": "two"}) == []
    assert controller_sections({"n_sections": 2, "p_2": "pole"}) == []
