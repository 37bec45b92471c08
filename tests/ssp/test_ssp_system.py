"""export-ssp --system: EpsSystem + TireLoad + Driver as an SSP, run by libcosim at 1 ms.

libcosim is a Jacobi-type master (every FMU reads the outputs of the last
communication point), so its result is compared with our master run with
``algorithm="jacobi"`` on the same file: to floating-point noise at the
file's 1 ms step, and bit for bit when our master is handed libcosim's
time points (its clock counts nanoseconds).
"""

import zipfile

import numpy as np
import pytest
import ssp_helpers

from cosim.cli.main import main
from cosim.models import SYSTEM
from cosim.scenarios.metrics import vibration_index
from cosim.scenarios.runner import SCENARIOS, layout, run_scenario
from cosim.ssp import export_ssp, read_ssp, run_ssp, run_ssp_with_libcosim

STOP = 4.0
STEP = 1e-3
RECORD = ["system.tau_s", "system.tau_s_vib", "tire.tau_l", "driver.tau_h"]


@pytest.fixture(scope="module")
def system_ssp(fmu_paths, tmp_path_factory):
    return export_ssp(tmp_path_factory.mktemp("ssp") / "parking-system.ssp", "parking", controller=3,
                      system=True, step=STEP, fmu_paths=fmu_paths)


@pytest.fixture(scope="module")
def libcosim_run(system_ssp):
    return run_ssp_with_libcosim(system_ssp, record=RECORD, timeout=600)


def _jacobi(path, time_grid_ns=None):
    return ssp_helpers._jacobi(path, time_grid_ns, record=RECORD, step_size=STEP)


def test_export_ssp_with_system_holds_eps_system_tire_and_driver_at_1ms(system_ssp):
    with zipfile.ZipFile(system_ssp) as archive:
        assert sorted(archive.namelist()) == sorted(
            ["SystemStructure.ssd", "resources/TireLoad.fmu", "resources/Driver.fmu", "resources/EpsSystem.fmu"])
    system = read_ssp(system_ssp)
    try:
        assert set(system.components) == {"driver", "tire", "system"}
        assert system.stop_time == STOP and system.step == STEP
        assert system.inputs == {"system.v_car": 0.0, "tire.v_car": 0.0}
        assert sorted(map(str, system.connections)) == sorted(layout(SCENARIOS["parking"], True).connections)
        bound = system.parameters["system"]
        assert bound["vib_start"] == STOP / 3
        assert (bound["n_sections"], bound["p_1"], bound["z_1"], bound["p_2"], bound["z_2"]) == (
            2, 300.0, 100.0, 5.0, 25.0)
        assert set(bound) == {v.name for v in SYSTEM.parameters}
    finally:
        system.close()


def test_our_master_runs_the_system_ssp_as_run_system_does(system_ssp, fmu_paths):
    ours = run_ssp(system_ssp)
    scenario = run_scenario("parking", controller=3, step=STEP, system=True, fmu_paths=fmu_paths)
    assert ours.run.completed and ours.summary()["components"] == ["driver", "tire", "system"]
    for name in ("system.tau_s", "system.tau_s_vib", "tire.tau_l"):
        assert np.array_equal(ours.data[name], scenario.data[name]), name
    assert ours.summary()["controller"] == 3 and ours.tau_s_vib == scenario.tau_s_vib
    assert ours.summary()["vib_start"] == scenario.summary()["vib_start"] == STOP / 3


@pytest.mark.needs_libcosim
def test_libcosim_runs_the_system_ssp_at_1ms_as_our_jacobi_master(libcosim_run, system_ssp):
    lib, ours = libcosim_run, _jacobi(system_ssp)
    assert ours.completed and len(lib) == len(ours.data) == round(STOP / STEP) + 1
    np.testing.assert_array_equal(lib["time"], np.arange(len(lib)) * 1_000_000 / 1e9)
    scale = np.max(np.abs(ours.data["system.tau_s"]))
    assert scale > 1.0
    assert np.max(np.abs(lib["system.tau_s"] - ours.data["system.tau_s"])) <= 1e-9 * scale
    vi_lib = vibration_index(lib["time"], lib["system.tau_s"], STOP)
    vi_ours = vibration_index(ours.data["time"], ours.data["system.tau_s"], STOP)
    assert vi_ours > 0.05 and abs(vi_lib / vi_ours - 1.0) < 0.01  # controller 3 vibrates
    assert lib["system.tau_s_vib"][-1] == pytest.approx(ours.data["system.tau_s_vib"][-1], rel=1e-9)


@pytest.mark.needs_libcosim
def test_libcosim_equals_our_jacobi_master_on_the_system_ssp_bit_for_bit_on_its_time_grid(libcosim_run, system_ssp):
    run = _jacobi(system_ssp, time_grid_ns=1_000_000)
    for name in RECORD:
        np.testing.assert_array_equal(run.data[name], libcosim_run[name])


def test_export_ssp_cli_with_system(fmu_paths, tmp_path, capsys):
    out = tmp_path / "sys.ssp"
    assert main(["export-ssp", "driving-vehicle", "--out", str(out), "--system"]) == 0
    assert "(driver, system, vehicle)" in capsys.readouterr().out
    system = read_ssp(out)
    try:
        assert set(system.components) == {"driver", "vehicle", "system"} and system.step == 1e-3
        assert system.inputs == {"system.v_car": 16.6667, "vehicle.v_car": 16.6667}
    finally:
        system.close()
    import zipfile
    from xml.etree import ElementTree as ET

    with zipfile.ZipFile(out) as archive:
        root = ET.fromstring(archive.read("SystemStructure.ssd"))
    # The description states the step the SSP really takes first (it said the separate loop's 1e-4 s only),
    # then quotes the scenario's, which names the step of 'eps-cosim run driving-vehicle'.
    description = root.find("{http://ssp-standard.org/SSP1/SystemStructureDescription}System").get("description")
    assert description.startswith("As exported: 5 s in communication steps of 0.001 s (EpsSystem"), description
    assert "The scenario, as 'eps-cosim run driving-vehicle' runs it: Driving at 60 km/h" in description
    # OMSimulator takes the SSD's name for its model's, an identifier: no '-'
    assert root.get("name") == "driving_vehicle"
