"""The EpsSystem core: controller and plant stepped together at Ts inside one component."""

import json
import math

import numpy as np
import pytest
from scipy.signal import butter, sosfilt, sosfreqz

from cosim.base.paper import TABLE_IV
from cosim.models import CONTROLLER, PLANT, SPECS, SYSTEM, ParameterError
from cosim.models.controller import ControllerCore
from cosim.models.driver import DriverCore
from cosim.models.plant import PlantCore
from cosim.models.system import VIBRATION_BAND_HZ, SystemCore, butterworth_band_pass
from cosim.models.tire import TireCore
from cosim.scenarios.metrics import VIBRATION_BAND_HZ as METRICS_BAND
from cosim.scenarios.runner import controller_parameters


def _separate(steps, h, sections, record_every=1):
    """The four cores coupled Gauss-Seidel (driver, tire, controller, plant) at step h."""
    plant, controller = PlantCore(), ControllerCore(**controller_parameters(sections))
    tire, driver = TireCore(mode=1), DriverCore()
    for core in (plant, controller, tire, driver):
        core.initialize(0.0)
    trace = []
    for i in range(steps):
        t = i * h
        driver.theta_1, driver.omega_1 = plant.theta_1, plant.omega_1
        driver.step(t, h)
        tire.theta_2 = plant.theta_2
        tire.step(t, h)
        controller.tau_s = plant.tau_s
        controller.step(t, h)
        plant.tau_h, plant.tau_l, plant.tau_a_ref = driver.tau_h, tire.tau_l, controller.tau_a_ref
        plant.step(t, h)
        trace.append((plant.theta_1, plant.omega_1, plant.theta_2, plant.omega_2, plant.tau_s, plant.tau_a,
                      controller.tau_a_ref))
    return trace


def _with_system(steps, h, sections, **params):
    """EpsSystem, tire and driver coupled Gauss-Seidel at step h."""
    system = SystemCore(**controller_parameters(sections), **params)
    tire, driver = TireCore(mode=1), DriverCore()
    for core in (system, tire, driver):
        core.initialize(0.0)
    trace = []
    for i in range(steps):
        t = i * h
        driver.theta_1, driver.omega_1 = system.theta_1, system.omega_1
        driver.step(t, h)
        tire.theta_2 = system.theta_2
        tire.step(t, h)
        system.tau_h, system.tau_l = driver.tau_h, tire.tau_l
        system.step(t, h)
        trace.append((system.theta_1, system.omega_1, system.theta_2, system.omega_2, system.tau_s,
                      system.tau_a, system.tau_a_ref))
    return trace, system


def test_system_declares_every_plant_and_controller_parameter_unchanged():
    for source in (PLANT, CONTROLLER):
        for var in source.parameters:
            assert SYSTEM[var.name] == var  # name, unit, default, range, description
    assert [v.name for v in SYSTEM.inputs] == ["tau_h", "tau_l", "v_car"]
    assert [v.name for v in SYSTEM.outputs][:7] == [
        "theta_1", "omega_1", "theta_2", "omega_2", "tau_s", "tau_a", "tau_a_ref"]
    assert SPECS["system"] is SYSTEM
    # The plant's outputs are states; the reference takes K_v from the held v_car at the step's first sample.
    assert {v.name: v.depends_on for v in SYSTEM.outputs if v.depends_on} == {"tau_a_ref": ("v_car",)}
    assert all(v.initial_dependencies == () for v in SYSTEM.outputs)


@pytest.mark.parametrize("controller", [2, 4])
def test_system_at_Ts_equals_separate_cores_coupled_gauss_seidel_bit_for_bit(controller):
    steps = 4000  # 0.4 s of parking: the load saturates and the assist works
    separate = _separate(steps, 1e-4, TABLE_IV[controller])
    system, _ = _with_system(steps, 1e-4, TABLE_IV[controller])
    assert system == separate


def test_system_at_1ms_is_ten_internal_Ts_steps_with_the_inputs_held():
    coarse = SystemCore()
    fine = SystemCore()
    for core in (coarse, fine):
        core.tau_h, core.tau_l, core.v_car = 3.0, -1.0, 2.0
        core.initialize(0.0)
    for i in range(50):
        coarse.tau_h = fine.tau_h = 3.0 * math.sin(0.3 * i)
        coarse.step(i * 1e-3, 1e-3)
        for j in range(10):
            fine.step(i * 1e-3 + j * 1e-4, 1e-4)
        assert coarse.get_state() == fine.get_state()


def test_system_with_a_step_that_is_no_multiple_of_Ts_keeps_the_sample_grid():
    # 1.5e-4 s steps: samples stay at k*Ts, the plant integrates the pieces between.
    coarse = SystemCore(tau_h=2.0)
    fine = SystemCore(tau_h=2.0)
    coarse.initialize(0.0)
    fine.initialize(0.0)
    for i in range(400):
        coarse.step(i * 1.5e-4, 1.5e-4)
        for j in range(3):
            fine.step(i * 1.5e-4 + j * 0.5e-4, 0.5e-4)
    assert coarse._controller._sample_count == fine._controller._sample_count == 600
    # Only the plant's RK4 partition differs (pieces of 1e-4 + 0.5e-4 s against 0.5e-4 s).
    for name in ("theta_1", "omega_1", "theta_2", "omega_2", "tau_a", "tau_a_ref"):
        assert getattr(coarse, name) == pytest.approx(getattr(fine, name), rel=1e-4)


def test_system_takes_no_sample_in_a_step_shorter_than_Ts_between_samples():
    system = SystemCore(tau_h=5.0, tau_s0=0.0)
    system.initialize(0.0)
    system.step(0.0, 0.4e-4)  # the sample at 0
    after_first = system.tau_a_ref
    system.step(0.4e-4, 0.4e-4)  # no sample due in [0.4e-4, 0.8e-4)
    assert system.tau_a_ref == after_first
    assert system._controller._sample_count == 1
    system.step(0.8e-4, 0.4e-4)  # the sample at 1e-4
    assert system._controller._sample_count == 2


def test_system_after_a_gap_in_time_takes_the_overdue_samples_and_never_integrates_backwards():
    system = SystemCore(tau_h=4.0, tau_s0=0.0)
    reference = SystemCore(tau_h=4.0, tau_s0=0.0)
    system.initialize(0.0)
    reference.initialize(0.0)
    system.step(0.0, 1e-3)
    reference.step(0.0, 1e-3)
    system.step(5e-3, 1e-3)  # the master skipped [1e-3, 5e-3)
    # samples at 1e-3 .. 5e-3 (41) on one tau_s, then 5.1e-3 .. 5.9e-3 (9)
    assert system._controller._sample_count == 60
    # the plant moved by one step of 1 ms, as the reference's second step moves it (not backwards)
    reference.step(1e-3, 1e-3)
    assert system.theta_1 == pytest.approx(reference.theta_1, rel=0.05)
    assert system.theta_1 > 0.0


def test_system_outputs_do_not_move_when_an_input_is_set_without_a_step():
    system = SystemCore(tau_h=1.0)
    system.initialize(0.0)
    for i in range(20):
        system.step(i * 1e-3, 1e-3)
    before = {v.name: getattr(system, v.name) for v in SYSTEM.outputs}
    system.tau_h, system.tau_l, system.v_car = -7.0, 4.0, 30.0
    assert {v.name: getattr(system, v.name) for v in SYSTEM.outputs} == before


def test_system_state_survives_json_and_continues_identically():
    system = SystemCore(tau_h=2.0, tau_l=0.5)
    system.initialize(0.0)
    for i in range(30):
        system.step(i * 1e-3, 1e-3)
    saved = json.loads(json.dumps(system.get_state()))
    for i in range(30, 40):
        system.step(i * 1e-3, 1e-3)
    expected = system.get_state()
    restored = SystemCore()
    restored.set_state(saved)
    for i in range(30, 40):
        restored.step(i * 1e-3, 1e-3)
    assert restored.get_state() == expected


def test_system_reports_the_controller_s_table_problem_and_a_too_long_Ts():
    with pytest.raises(ParameterError, match="kv_speed_2 .* must be > kv_speed_1"):
        SystemCore(kv_speed_2=0.0).initialize()
    with pytest.raises(ParameterError, match="Ts = 0.01 is too long for tau_s_vib"):
        SystemCore(Ts=1e-2).initialize()
    with pytest.raises(ParameterError, match=r"J1 = 0.0 is out of range"):
        SystemCore(J1=0.0).initialize()


def test_butterworth_band_pass_is_scipy_s_design():
    from cosim.models.system import _BAND_ORDER
    from cosim.scenarios.metrics import BAND_ORDER

    assert VIBRATION_BAND_HZ == METRICS_BAND and _BAND_ORDER == BAND_ORDER
    for ts in (1e-4, 2e-4, 1e-3):
        reference = butter(4, VIBRATION_BAND_HZ, "bandpass", fs=1 / ts, output="sos")
        ours = np.array([[b0, b1, b2, 1.0, a1, a2] for b0, b1, b2, a1, a2 in
                         butterworth_band_pass(4, VIBRATION_BAND_HZ, ts)])
        _, expected = sosfreqz(reference, 2048, fs=1 / ts)
        _, found = sosfreqz(ours, 2048, fs=1 / ts)
        np.testing.assert_allclose(found, expected, rtol=0, atol=1e-10)


def test_tau_s_vib_is_the_rms_of_the_samples_band_passed_twice_from_vib_start():
    sections = TABLE_IV[2]  # controller 2 vibrates
    system = SystemCore(**controller_parameters(sections), vib_start=0.3)
    tire, driver = TireCore(mode=1), DriverCore()
    for core in (system, tire, driver):
        core.initialize(0.0)
    samples = []
    h = 1e-3
    for i in range(900):
        t = i * h
        driver.theta_1, driver.omega_1 = system.theta_1, system.omega_1
        driver.step(t, h)
        tire.theta_2 = system.theta_2
        tire.step(t, h)
        system.tau_h, system.tau_l = driver.tau_h, tire.tau_l
        # The controller samples tau_s at k*Ts inside: collect the same values.
        inner = system._plant
        original = inner.step

        def recording(t_piece, dt, original=original, inner=inner):
            samples.append((t_piece, inner.tau_s))
            original(t_piece, dt)
        inner.step = recording
        system.step(t, h)
        del inner.step
    times = np.array([s[0] for s in samples])
    tau_s = np.array([s[1] for s in samples])
    assert len(samples) == 9000 and np.allclose(times, np.arange(9000) * 1e-4)
    sos = butter(4, VIBRATION_BAND_HZ, "bandpass", fs=1e4, output="sos")
    filtered = sosfilt(sos, sosfilt(sos, tau_s))
    expected = math.sqrt(np.mean(filtered[times >= 0.3 - 1e-9] ** 2))
    assert expected > 0.05  # it does vibrate
    assert system.tau_s_vib == pytest.approx(expected, rel=1e-9)
