"""The paper's parking scenario end to end, with the controller and plant FMUs."""

import json
import subprocess
import sys

import numpy as np
import pytest
from fmpy.util import read_csv

from cosim.base.paper import TABLE_IV
from cosim.cli.main import main
from cosim.models.controller import tustin_section
from cosim.scenarios.metrics import vibration_index
from cosim.scenarios.monolithic import simulate_monolithic
from cosim.scenarios.runner import VIBRATION_THRESHOLD, run_scenario


@pytest.fixture(scope="module")
def parking_runs(fmu_paths, tmp_path_factory):
    """Table IV controllers 1-4 in the parking scenario, plant and controller as FMUs."""
    runs = {}
    for number in TABLE_IV:
        out = tmp_path_factory.mktemp(f"parking{number}")
        runs[number] = run_scenario("parking", controller=number, fmu_paths=fmu_paths, out_dir=out)
    return runs


def test_paper_figs_11_to_14_are_reproduced(parking_runs):
    # Fig. 11: controller 1 (GM, PM < 0) diverges.
    first = parking_runs[1]
    assert first.diverged and first.vibration_index is None
    assert first.run.diverged_at < 2.0
    # Figs. 12-14: 2 and 3 vibrate, 4 does not, and vibration grows with ||T_zw||.
    index = {n: parking_runs[n].vibration_index for n in (2, 3, 4)}
    assert all(not parking_runs[n].diverged for n in (2, 3, 4))
    assert index[2] > index[3] > index[4]
    assert index[2] >= VIBRATION_THRESHOLD and index[3] >= VIBRATION_THRESHOLD
    assert index[4] < VIBRATION_THRESHOLD
    assert index[2] > 2 * index[3]


def test_result_files(parking_runs):
    run = parking_runs[4]
    files = run.files
    data = read_csv(str(files["csv"]))
    assert len(data) == 40001 and data["time"][-1] == pytest.approx(4.0)
    for name in ("plant.tau_s", "plant.theta_1", "driver.theta_ref", "controller.tau_a_ref"):
        np.testing.assert_array_equal(data[name], run.data[name])
    assert files["plot"].stat().st_size > 10_000
    summary = json.loads(files["summary"].read_text())
    assert summary["vibration_index"] == run.vibration_index
    # the index recomputed from the CSV, by the definition of the vibration index
    assert vibration_index(data["time"], data["plant.tau_s"], 4.0) == pytest.approx(run.vibration_index, rel=1e-9)
    diverged = json.loads(parking_runs[1].files["summary"].read_text())
    assert diverged["diverged"] is True and diverged["vibration_index"] is None
    assert len(read_csv(str(parking_runs[1].files["csv"]))) == parking_runs[1].run.steps + 1


def test_cosimulation_equals_the_monolithic_loop(parking_runs):
    """The FMU co-simulation and the one-loop simulation of the same cores agree bit for bit.

    "Closely" is exactly here: both run the same Python floating-point operations
    in the same order (Gauss-Seidel: driver, tire, controller, then plant), and
    the FMI boundary carries IEEE doubles unchanged, so any difference at all
    would be a coupling or timing error of the master.
    """
    for number in (2, 4):
        mono = simulate_monolithic("parking", sections=TABLE_IV[number])
        time, tau_s = parking_runs[number].run.traces["plant.tau_s"]
        np.testing.assert_array_equal(tau_s, mono["tau_s"])
        np.testing.assert_array_equal(time, mono["time"])
        assert vibration_index(mono["time"], mono["tau_s"], 4.0) == parking_runs[number].vibration_index
    mono = simulate_monolithic("parking", sections=TABLE_IV[1])
    assert mono["diverged_at"] == pytest.approx(parking_runs[1].run.diverged_at)


def discrete_cascade(u, sections, ts):
    """The Tustin cascade applied offline to a recorded map output."""
    from scipy.signal import lfilter

    y = np.asarray(u, dtype=float)
    for p, z in sections:
        b0, b1, a1 = tustin_section(p, z, ts)
        y = lfilter([b0, b1], [1.0, a1], y)
    return y


def test_sections_reach_the_controller_fmu_unchanged(fmu_paths, tmp_path):
    sections = [(812.5, 61.25), (7.5, 29.0), (640.0, 90.5)]
    result = run_scenario("parking", sections=sections, fmu_paths=fmu_paths, stop_time=0.6)
    data = result.data
    # row k holds the output applied over [t_k - h, t_k]: the map output and the
    # compensated reference of the same sample.
    expected = discrete_cascade(data["controller.tau_a_map"][1:], sections, 1e-4)
    np.testing.assert_allclose(data["controller.tau_a_ref"][1:], expected, rtol=1e-9, atol=1e-9)
    assert result.summary()["sections"] == [list(s) for s in sections]


def test_cli_run_json_and_exit_codes(fmu_paths, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "parking", "--controller", "3", "--stop-time", "0.5", "--out", str(out), "--json",
                 "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for key in ("scenario", "controller", "diverged", "diverged_at", "vibration_index", "max_abs_tau_s",
                "stop_time", "step", "steps", "wall_time_s", "result_csv"):
        assert key in summary
    assert summary["controller"] == 3 and summary["steps"] == 5000 and summary["diverged"] is False
    assert (out / "result.csv").exists() and (out / "tau_s.png").exists()

    assert main(["run", "parking", "--controller", "1", "--out", str(tmp_path / "d"), "--json", "--quiet"]) == 0
    diverged = json.loads(capsys.readouterr().out)
    assert diverged["diverged"] is True and diverged["diverged_at"] > 0 and diverged["vibration_index"] is None

    for bad, message in [
        (["--section", "300"], "is not P:Z"),
        (["--section=-3:100"], "must be a finite number > 0"),
        (["--controller", "2", "--section", "300:100"], "not both"),
        (["--param", "plant.J1=abc"], "'abc' is not a valid Real"),
        (["--param", "wheel.J1=1"], "unknown instance 'wheel'"),
        (["--param", "plant.J1=-1"], "J1 = -1.0 is out of range"),
        (["--param", "controller.kv_speed_2=0"], "the K_v speed table must increase strictly"),
        (["--step", "0"], "must be a finite number > 0"),
    ]:
        code = main(["run", "parking", "--stop-time", "0.01", "--out", str(tmp_path / "bad"), *bad])
        err = capsys.readouterr().err
        assert code == 2, bad
        assert message in err and err.count("\n") == 1 and "Traceback" not in err, err


def test_console_script_runs(fmu_paths, tmp_path):
    completed = subprocess.run(
        [sys.executable, "-m", "cosim", "run", "driving", "--stop-time", "0.3", "--out", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    summary = json.loads(completed.stdout)
    assert summary["scenario"] == "driving" and summary["controller"] == 4  # the default cascade is Table IV's controller 4
    assert summary["vibration_index"] is not None
