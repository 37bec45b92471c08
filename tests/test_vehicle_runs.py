"""driving-vehicle: EpsSystem + Vehicle + Driver at 1 ms, against the separate FMUs at 1e-4 s.

Agreement tolerance: 1 % relative RMS (over t >= T/3, at the 1 ms points).
Both couplings step the torque loop at the controller's Ts = 1e-4 s; the
1 ms coupling only holds the driver's torque and the vehicle's load torque
over 1 ms instead of 0.1 ms, a zero-order hold that lags them by about
0.5 ms on average.  Against the 0.4 Hz command and the vehicle's yaw mode
(about 1.5 Hz) that is a phase error of well under 1 %; measured: 0.1 % to
0.3 % for tau_s, theta_2, yaw rate, lateral acceleration and load torque.
"""

import math

import numpy as np
import pytest

from cosim.scenarios.runner import SCENARIOS, run_scenario

SCENARIO = SCENARIOS["driving-vehicle"]
SIGNALS = [("plant.tau_s", "system.tau_s"), ("plant.theta_2", "system.theta_2"),
           ("vehicle.yaw_rate", "vehicle.yaw_rate"), ("vehicle.a_y", "vehicle.a_y"),
           ("vehicle.tau_l", "vehicle.tau_l"), ("vehicle.beta", "vehicle.beta")]


@pytest.fixture(scope="module")
def couplings(fmu_paths):
    fmus = ("plant", "controller", "vehicle")
    return {
        "system_1ms": run_scenario("driving-vehicle", system=True, fmus=fmus, fmu_paths=fmu_paths),
        "separate_1e-4": run_scenario("driving-vehicle", fmus=fmus, fmu_paths=fmu_paths),
    }


def test_driving_vehicle_is_60_kmh_with_the_driving_command_and_a_vehicle_load():
    assert SCENARIO.v_car == pytest.approx(60 / 3.6, rel=1e-4)
    assert SCENARIO.parameters["driver"] == SCENARIOS["driving"].parameters["driver"]
    assert SCENARIO.load == "vehicle" and SCENARIO.step == 1e-4 and SCENARIO.system_step == 1e-3


def test_driving_vehicle_loop_with_eps_system_is_stable_at_1ms(couplings):
    run = couplings["system_1ms"]
    assert run.run.completed and run.run.step == 1e-3 and run.run.steps == 5000
    assert run.summary()["components"] == ["driver", "vehicle", "system"]
    assert run.max_abs_tau_s < 5.0
    assert run.vibration_index < 0.01  # no torque-loop vibration
    # the vehicle turns: about 0.25 rad/s peak yaw rate for the 60 deg steering-wheel sine
    assert 0.15 < np.max(np.abs(run.data["vehicle.yaw_rate"])) < 0.4


def test_driving_vehicle_couplings_agree_within_1_percent(couplings):
    coarse, fine = couplings["system_1ms"], couplings["separate_1e-4"]
    assert fine.run.completed and fine.run.steps == 50000
    t = coarse.data["time"]
    window = t >= SCENARIO.stop_time / 3
    for name_fine, name_coarse in SIGNALS:
        reference = np.interp(t, fine.data["time"], fine.data[name_fine])[window]
        error = np.sqrt(np.mean((coarse.data[name_coarse][window] - reference) ** 2))
        assert error < 0.01 * np.sqrt(np.mean(reference ** 2)), name_fine


def test_separate_fmus_with_the_vehicle_diverge_at_1ms(fmu_paths):
    run = run_scenario("driving-vehicle", step=1e-3, stop_time=2.0, fmu_paths=fmu_paths)
    assert run.diverged


def test_coupled_steady_state_yaw_gain_is_the_single_track_closed_form(fmu_paths):
    # Ramp the steering wheel to 0.5 rad in 1 s and hold: the loop settles, and the vehicle's
    # yaw rate per column angle is v / (i_s (L + K_us v^2)) with the spec's defaults.
    run = run_scenario("driving-vehicle", system=True, stop_time=8.0, fmu_paths=fmu_paths,
                       params={"driver": {"angle_table": "0,0; 1,0.5; 8,0.5"}})
    assert run.run.completed
    v, m, a, b, c_f, c_r, i_s = SCENARIO.v_car, 1300.0, 1.05, 1.60, 90000.0, 110000.0, 16.0
    length = a + b
    k_us = (m / length) * (b / c_f - a / c_r)
    expected = v / (i_s * (length + k_us * v * v))
    end = run.data[-1]
    assert 0.3 < end["system.theta_2"] < 0.5  # the driver's PD law holds the wheel short of 0.5 rad
    assert end["vehicle.yaw_rate"] / end["system.theta_2"] == pytest.approx(expected, rel=1e-4)
    assert end["vehicle.a_y"] == pytest.approx(v * end["vehicle.yaw_rate"], rel=1e-4)
    assert math.isclose(end["vehicle.delta"], end["system.theta_2"] / i_s, rel_tol=1e-3)


def test_vehicle_refuses_a_run_at_standstill(fmu_paths):
    from cosim.base.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match=r"v_car = 0.0 m/s is below 1 m/s"):
        run_scenario("driving-vehicle", system=True, stop_time=0.1, fmu_paths=fmu_paths,
                     params={"vehicle": {"v_car": 0.0}})
