"""Parking with EpsSystem (controller and plant in one FMU) at a vehicle master's steps.

The reference is the separate controller and plant FMUs at the scenario's
1e-4 s, the run the paper's figures come from.
"""

import json

import numpy as np
import pytest

from cosim.cli.main import main
from cosim.scenarios.runner import SCENARIOS, run_scenario

STOP = SCENARIOS["parking"].stop_time


@pytest.fixture(scope="module")
def fine(fmu_paths):
    """The separate FMUs at 1e-4 s, controllers 1-4."""
    return {c: run_scenario("parking", controller=c, fmu_paths=fmu_paths) for c in (1, 2, 3, 4)}


@pytest.fixture(scope="module")
def with_system(fmu_paths):
    """EpsSystem + tire + driver at 1 ms and at 10 ms, controllers 1-4."""
    return {(c, h): run_scenario("parking", controller=c, step=h, system=True, fmu_paths=fmu_paths)
            for c in (1, 2, 3, 4) for h in (1e-3, 1e-2)}


def _relative_rms(coarse, fine, name_coarse="system.tau_s", name_fine="plant.tau_s"):
    """RMS of the difference at the coarse run's communication points, t >= T/3, over the fine RMS."""
    t = coarse.data["time"]
    window = t >= STOP / 3
    reference = np.interp(t, fine.data["time"], fine.data[name_fine])[window]
    return float(np.sqrt(np.mean((coarse.data[name_coarse][window] - reference) ** 2))
                 / np.sqrt(np.mean(reference ** 2)))


@pytest.mark.parametrize("step", [1e-3, 1e-2])
def test_parking_with_eps_system_diverges_for_controller_1_only(fine, with_system, step):
    assert fine[1].diverged and with_system[(1, step)].diverged
    for c in (2, 3, 4):
        assert not fine[c].diverged
        run = with_system[(c, step)]
        assert run.run.completed and run.max_abs_tau_s < 10.0, (c, step)


def test_parking_with_eps_system_at_1ms_keeps_the_vibration_index_of_the_fine_separate_run(fine, with_system):
    for c in (2, 3, 4):
        coarse = with_system[(c, 1e-3)]
        assert coarse.vibration_index == pytest.approx(fine[c].vibration_index, rel=0.15), c
        # measured: within 2 %; and tau_s itself follows the fine run
        assert _relative_rms(coarse, fine[c]) < 0.02, c


def test_parking_with_eps_system_at_10ms_follows_tau_s_and_reports_no_vibration_index(fine, with_system):
    for c in (2, 3, 4):
        coarse = with_system[(c, 1e-2)]
        assert _relative_rms(coarse, fine[c]) < 0.10, c
        summary = coarse.summary()
        assert summary["vibration_index"] is None
        assert "too coarse for the 15-100 Hz band" in summary["note"]
        # EpsSystem's own measure stands in; the 10 ms hold of the driver's and the tire's torques
        # itself changes the vibration (controller 2: +15 %), so the tolerance is wider than at 1 ms.
        assert summary["tau_s_vib"] == pytest.approx(fine[c].vibration_index, rel=0.2), c
        assert summary["vibrates"] == (fine[c].vibration_index >= 0.05)


@pytest.mark.parametrize("step", [1e-4, 1e-3])
def test_tau_s_vib_agrees_with_the_vibration_index_of_the_same_run(fmu_paths, with_system, step):
    runs = {c: (with_system[(c, step)] if step == 1e-3 else
                run_scenario("parking", controller=c, step=step, system=True, fmu_paths=fmu_paths))
            for c in (2, 3, 4)}
    for c, run in runs.items():
        assert run.tau_s_vib == pytest.approx(run.vibration_index, rel=0.05), c


def test_eps_system_at_1e_4_equals_the_separate_fmus_gauss_seidel_bit_for_bit(fmu_paths):
    for c in (2, 4):
        separate = run_scenario("parking", controller=c, stop_time=1.0, fmu_paths=fmu_paths)
        system = run_scenario("parking", controller=c, stop_time=1.0, step=1e-4, system=True, fmu_paths=fmu_paths)
        assert system.run.steps == separate.run.steps == 10000
        for name in ("tau_s", "theta_1", "theta_2", "omega_2", "tau_a"):
            assert np.array_equal(system.data[f"system.{name}"], separate.data[f"plant.{name}"]), name
        assert np.array_equal(system.data["system.tau_a_ref"], separate.data["controller.tau_a_ref"])
        assert np.array_equal(system.data["tire.tau_l"], separate.data["tire.tau_l"])


def test_separate_fmus_at_1ms_diverge_where_eps_system_does_not(fmu_paths, with_system):
    separate = run_scenario("parking", controller=4, step=1e-3, stop_time=1.0, fmu_paths=fmu_paths)
    assert separate.diverged
    assert with_system[(4, 1e-3)].run.completed


def test_plant_and_controller_parameters_go_to_eps_system(fmu_paths):
    common = dict(stop_time=0.2, system=True, fmu_paths=fmu_paths)
    by_plant = run_scenario("parking", params={"plant": {"J1": 0.06}, "controller": {"tau_s0": 1.0}}, **common)
    by_system = run_scenario("parking", params={"system": {"J1": 0.06, "tau_s0": 1.0}}, **common)
    default = run_scenario("parking", **common)
    assert np.array_equal(by_plant.data["system.tau_s"], by_system.data["system.tau_s"])
    assert not np.array_equal(by_plant.data["system.tau_s"], default.data["system.tau_s"])


def test_run_cli_with_system_at_10ms_says_why_it_has_no_vibration_index(fmu_paths, tmp_path, capsys):
    assert main(["run", "parking", "--system", "--step", "1e-2", "--controller", "3", "--quiet",
                 "--out", str(tmp_path / "out")]) == 0
    text = capsys.readouterr().out
    assert "no vibration index: the sample time 0.01 s is too coarse for the 15-100 Hz band" in text
    assert "tau_s_vib" in text
    assert "vibration index 0." not in text  # no number from a trace that cannot carry the band
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["components"] == ["driver", "tire", "system"] and summary["step"] == 1e-2
    assert summary["tau_s_vib"] > 0.0 and summary["vib_start"] == STOP / 3
    assert f"tau_s_vib {summary['tau_s_vib']:.4f} N.m (RMS of tau_s, 15-100 Hz, t >= 1.33 s)" in text


def test_run_cli_reports_the_vib_start_it_was_given(fmu_paths, tmp_path, capsys):
    assert main(["run", "parking", "--system", "--step", "1e-2", "--stop-time", "1.5", "--quiet",
                 "--param", "system.vib_start=1.0", "--out", str(tmp_path / "out")]) == 0
    assert "15-100 Hz, t >= 1 s)" in capsys.readouterr().out


def test_run_cli_default_step_with_system_is_1ms(fmu_paths, tmp_path, capsys):
    assert main(["run", "parking", "--system", "--stop-time", "0.1", "--quiet", "--json",
                 "--out", str(tmp_path / "out")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["step"] == 1e-3 and summary["steps"] == 100


@pytest.mark.parametrize("argv, message", [
    (["--param", "system.J1=0.05"], "system: no such instance in this run of parking"),
    (["--system", "--fmu", "plant=x.fmu"], "EpsSystem (instance system) takes the place of the plant"),
    (["--fmu", "system=x.fmu"], "runs only with --system"),
    (["--system", "--param", "vehicle.m=1000"], "vehicle: no such instance in this run of parking"),
])
def test_run_cli_refuses_instances_the_run_does_not_have(argv, message, tmp_path, capsys):
    assert main(["run", "parking", "--stop-time", "0.01", "--quiet", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err
