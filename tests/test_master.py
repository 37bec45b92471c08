"""The co-simulation master: wiring checks, coupling algorithms, recording, divergence."""

import math
from array import array

import numpy as np
import pytest
from fmpy.util import read_csv

from cosim.base.errors import ConfigurationError
from cosim.hosting.components import CoreComponent
from cosim.master.fixed_step import Master, parse_connection
from cosim.models import CORES, ControllerCore, DriverCore, PlantCore, TireCore
from cosim.scenarios.runner import EPS_CONNECTIONS, GAUSS_SEIDEL_ORDER, SCENARIOS, build_master, resolve_parameters


def core_components():
    return {name: CoreComponent(name, CORES[name]) for name in GAUSS_SEIDEL_ORDER}


SPEED = {"controller.v_car": 0.0, "tire.v_car": 0.0}


def test_connection_syntax():
    c = parse_connection(" plant.tau_s ->controller.tau_s ")
    assert (c.source, c.output, c.target, c.input) == ("plant", "tau_s", "controller", "tau_s")
    for bad in ("plant.tau_s controller.tau_s", "plant -> controller.tau_s", "a.b -> c.d -> e.f"):
        with pytest.raises(ConfigurationError):
            parse_connection(bad)


@pytest.mark.parametrize("connection, expected", [
    ("plant.tau_z -> controller.tau_s", "plant has no variable 'tau_z'; its output variables: theta_1"),
    ("plnt.tau_s -> controller.tau_s", "unknown instance 'plnt'; instances: driver, tire, controller, plant"),
    ("plant.tau_h -> controller.tau_s", "plant has 'tau_h' as input, not as output"),
    ("plant.tau_s -> controller.tau_a_ref", "controller has 'tau_a_ref' as output, not as input"),
])
def test_bad_connections_name_what_exists(connection, expected):
    connections = [c for c in EPS_CONNECTIONS if not c.endswith("controller.tau_s")] + [connection]
    with pytest.raises(ConfigurationError) as error:
        Master(core_components(), connections, inputs=SPEED)
    assert expected in str(error.value)


def test_unconnected_and_doubly_connected_inputs_are_errors():
    connections = [c for c in EPS_CONNECTIONS if not c.endswith("plant.tau_l")]
    with pytest.raises(ConfigurationError, match="input plant.tau_l is not connected and has no value"):
        Master(core_components(), connections, inputs=SPEED)
    with pytest.raises(ConfigurationError, match="tire.v_car is not connected and has no value"):
        Master(core_components(), EPS_CONNECTIONS, inputs={"controller.v_car": 0.0})
    with pytest.raises(ConfigurationError, match="connected twice"):
        Master(core_components(), list(EPS_CONNECTIONS) + ["driver.tau_h -> plant.tau_l"], inputs=SPEED)
    with pytest.raises(ConfigurationError, match="both connected and given a value"):
        Master(core_components(), EPS_CONNECTIONS, inputs={**SPEED, "plant.tau_h": 1.0})


def test_bad_parameters_and_records_name_the_problem():
    with pytest.raises(ConfigurationError, match="plant has no variable 'J7'"):
        Master(core_components(), EPS_CONNECTIONS, inputs=SPEED, parameters={"plant": {"J7": 1.0}})
    master = Master(core_components(), EPS_CONNECTIONS, inputs=SPEED, order=GAUSS_SEIDEL_ORDER)
    with pytest.raises(ConfigurationError, match="recorded variable 'plant.tau_x'"):
        master.run(0.01, 1e-4, record=["plant.tau_x"])
    bad = Master(core_components(), EPS_CONNECTIONS, inputs=SPEED, order=GAUSS_SEIDEL_ORDER,
                 parameters={"plant": {"J1": -1.0}})
    with pytest.raises(ConfigurationError, match="J1 = -1.0 is out of range: must be >= 1e-06"):
        bad.run(0.01, 1e-4)


def hand_loop(n_steps, h, jacobi):
    """The parking loop written out by hand: the expectation for the master's coupling."""
    scenario = SCENARIOS["parking"]
    p = resolve_parameters(scenario)
    plant, controller, tire, driver = PlantCore(), ControllerCore(), TireCore(**p["tire"]), DriverCore(**p["driver"])
    for core in (plant, controller, tire, driver):
        core.initialize(0.0)
    trace = [plant.tau_s]
    for i in range(n_steps):
        t = i * h
        if jacobi:
            # everybody's inputs from the outputs at t, then everybody steps
            driver.theta_1, driver.omega_1 = plant.theta_1, plant.omega_1
            tire.theta_2 = plant.theta_2
            controller.tau_s = plant.tau_s
            plant.tau_h, plant.tau_l, plant.tau_a_ref = driver.tau_h, tire.tau_l, controller.tau_a_ref
            for core in (driver, tire, controller, plant):
                core.step(t, h)
        else:
            driver.theta_1, driver.omega_1 = plant.theta_1, plant.omega_1
            driver.step(t, h)
            tire.theta_2 = plant.theta_2
            tire.step(t, h)
            controller.tau_s = plant.tau_s
            controller.step(t, h)
            plant.tau_h, plant.tau_l, plant.tau_a_ref = driver.tau_h, tire.tau_l, controller.tau_a_ref
            plant.step(t, h)
        trace.append(plant.tau_s)
    return np.array(trace)


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_coupling_algorithms_match_a_hand_written_loop(algorithm):
    n, h = 3000, 1e-4
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=(), algorithm=algorithm)
    result = master.run(n * h, h, record=["plant.tau_s"], limits={"plant.tau_s": 50.0})
    expected = hand_loop(n, h, jacobi=algorithm == "jacobi")
    assert result.completed
    np.testing.assert_array_equal(result.traces["plant.tau_s"][1], expected)
    np.testing.assert_array_equal(result.data["plant.tau_s"], expected)


def test_jacobi_adds_one_step_of_delay_in_the_torque_loop():
    gauss = hand_loop(2000, 1e-4, jacobi=False)
    jacobi = hand_loop(2000, 1e-4, jacobi=True)
    assert np.max(np.abs(gauss - jacobi)) > 1e-3


def test_recording_interval_and_csv(tmp_path):
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    csv = tmp_path / "r.csv"
    result = master.run(0.1, 1e-4, record=["plant.tau_s", "plant.theta_1"], output_interval=1e-3, csv_path=csv)
    data = result.data
    assert data.dtype.names == ("time", "plant.tau_s", "plant.theta_1")
    np.testing.assert_allclose(data["time"], np.arange(101) * 1e-3, atol=1e-12)
    assert result.steps == 1000
    back = read_csv(str(csv))
    assert back.dtype.names == data.dtype.names
    for name in data.dtype.names:
        np.testing.assert_array_equal(back[name], data[name])


def test_last_step_lands_on_the_stop_time():
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    result = master.run(0.00105, 1e-4, record=["plant.tau_s"])
    assert result.steps == 11
    assert result.data["time"][-1] == pytest.approx(0.00105, abs=1e-15)


def test_divergence_stops_at_once_and_keeps_the_record(tmp_path):
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario, sections=[(150.0, 100.0)])
    master = build_master(scenario, parameters, fmus=())
    csv = tmp_path / "r.csv"
    result = master.run(4.0, 1e-4, record=["plant.tau_s"], limits={"plant.tau_s": 50.0}, csv_path=csv,
                        output_interval=1e-3)
    assert result.diverged and result.status == "diverged"
    assert 0.1 < result.diverged_at < 2.0
    assert result.steps == round(result.diverged_at / 1e-4)
    # the last recorded row is the step that crossed the limit
    assert abs(result.data["plant.tau_s"][-1]) > 50.0
    assert result.data["time"][-1] == pytest.approx(result.diverged_at)
    assert np.all(np.abs(result.data["plant.tau_s"][:-1]) <= 50.0)
    back = read_csv(str(csv))
    assert len(back) == len(result.data)


@pytest.mark.parametrize("fmus", [(), ("plant", "controller")], ids=["cores", "fmus"])
def test_nonfinite_signal_is_divergence(fmus, fmu_paths):
    """Whether the check after the step finds it, or the plant FMU refuses it as an input."""
    scenario = SCENARIOS["parking"]
    parameters = resolve_parameters(scenario)
    master = build_master(scenario, parameters, fmus=fmus, fmu_paths=fmu_paths)
    driver = master.components["driver"].core

    def step_to_nan(t, h):  # a driver whose torque turns non-finite from t = 5e-4 on
        driver.tau_h = math.nan if t >= 4.5e-4 else 0.0

    driver.step = step_to_nan
    result = master.run(0.01, 1e-4, record=["plant.tau_s"])
    assert result.diverged and result.status == "diverged"
    assert "driver.tau_h" in result.reason and "not finite" in result.reason
    assert result.steps == 6  # the step from t = 5e-4 is the sixth
    assert result.diverged_at == pytest.approx(6e-4)


def test_a_given_speed_replaces_the_scenarios_constant_input():
    from cosim.scenarios.runner import run_scenario

    result = run_scenario("parking", params={"controller": {"v_car": 16.6667}}, fmus=(), stop_time=0.3)
    data = result.data
    active = np.abs(data["plant.tau_s"][:-1]) > 2.5
    # row k+1 holds the map output of the sample taken with row k's tau_s
    gain = np.abs(data["controller.tau_a_map"][1:][active]) / (np.abs(data["plant.tau_s"][:-1][active]) - 2.0)
    np.testing.assert_allclose(gain, 8.0, rtol=1e-4)  # K_v at 60 km/h from the speed table


def test_a_core_that_raises_fails_the_run_and_keeps_its_record(tmp_path):
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    tire = master.components["tire"].core

    def broken(t, h):
        if t >= 0.01:
            raise ZeroDivisionError("boom")

    tire.step = broken
    csv = tmp_path / "r.csv"
    result = master.run(0.1, 1e-4, record=["plant.tau_s"], csv_path=csv)
    assert result.status == "failed" and "ZeroDivisionError" in result.reason and "boom" in result.reason
    assert result.steps == 100 and len(read_csv(str(csv))) == 101


def test_a_component_that_cannot_be_read_after_initialisation_is_a_clear_error():
    """Reading the start outputs and compiling the loop come after initialisation: all are freed."""
    from cosim.hosting.components import ComponentError

    terminated = []

    class Unreadable(CoreComponent):
        def output_reader(self, names, values, offset):
            raise ComponentError(f"{self.name}: fmi2GetReal failed")

        def terminate(self):
            terminated.append(self.name)

    components = core_components()
    components["plant"] = Unreadable("plant", PlantCore)
    for name in ("controller", "tire", "driver"):
        components[name].terminate = lambda name=name: terminated.append(name)
    master = Master(components, EPS_CONNECTIONS, inputs=SPEED, order=GAUSS_SEIDEL_ORDER)
    with pytest.raises(ConfigurationError, match="plant: fmi2GetReal failed"):
        master.run(0.01, 1e-4, record=["plant.tau_s"])
    assert sorted(terminated) == sorted(GAUSS_SEIDEL_ORDER)


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_each_step_sets_inputs_steps_and_reads_outputs_in_the_algorithms_order(algorithm):
    """Gauss-Seidel: driver, tire, controller, plant, the plant stepping with the controller's
    output of the same step; Jacobi: with the one of the step before."""
    calls = []
    components = core_components()
    for name, component in components.items():
        core, original = component.core, component.core.step

        def step(t, h, name=name, core=core, original=original):
            calls.append((name, core.tau_a_ref if name == "plant" else None))
            original(t, h)
            if name == "controller":
                calls.append(("controller output", core.tau_a_ref))
        core.step = step
    master = Master(components, EPS_CONNECTIONS, inputs=SPEED, order=GAUSS_SEIDEL_ORDER, algorithm=algorithm)
    assert master.run(0.05, 1e-4, record=["plant.tau_s"]).completed and master.loop == "python"
    names = [name for name, _ in calls if name != "controller output"]
    assert names == list(GAUSS_SEIDEL_ORDER) * 500
    given = [value for name, value in calls if name == "controller output"]
    seen = [value for name, value in calls if name == "plant"]
    assert any(given)
    assert seen == (given if algorithm == "gauss-seidel" else [0.0] + given[:-1])


def test_ctrl_c_between_steps_interrupts_cleanly(tmp_path):
    import os
    import signal

    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    driver = master.components["driver"].core
    original = driver.step

    def step_and_signal(t, h):
        original(t, h)
        if abs(t - 0.005) < 1e-9:
            os.kill(os.getpid(), signal.SIGINT)  # as a user's Ctrl-C, in the middle of the loop

    driver.step = step_and_signal
    result = master.run(0.1, 1e-4, record=["plant.tau_s"], csv_path=tmp_path / "r.csv")
    assert result.status == "interrupted"
    assert 50 <= result.steps <= 50 + 64
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_configuration_error_leaves_earlier_results_alone(tmp_path, capsys):
    from cosim.cli.main import main

    out = tmp_path / "run"
    assert main(["run", "parking", "--cores", "--stop-time", "0.05", "--out", str(out), "--quiet"]) == 0
    before = (out / "result.csv").read_bytes()
    assert main(["run", "parking", "--fmu", "plant=/nonexistent/EpsPlant.fmu", "--stop-time", "0.05",
                 "--out", str(out), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert (out / "result.csv").read_bytes() == before
    file = tmp_path / "a_file"
    file.write_text("x")
    assert main(["run", "parking", "--cores", "--stop-time", "0.05", "--out", str(file), "--quiet"]) == 2
    assert "is a file" in capsys.readouterr().err


@pytest.mark.parametrize("record, whole", [
    (["plant.tau_s"], False),
    (["plant.tau_s", "plant.theta_1", "plant.omega_1", "plant.theta_2", "controller.tau_a_ref",
      "tire.tau_l", "driver.tau_h"], True),
])
def test_a_row_holds_the_recorded_signals_or_all_when_they_are_most(record, whole, monkeypatch):
    import cosim.master.fixed_step

    plans = []
    loop = cosim.master.fixed_step.python_loop
    monkeypatch.setattr(cosim.master.fixed_step, "python_loop", lambda plan: plans.append(plan) or loop(plan))
    scenario = SCENARIOS["parking"]
    master = build_master(scenario, resolve_parameters(scenario), fmus=())
    result = master.run(0.01, 1e-4, record=record)
    assert (plans[0].record_slots is None) == whole
    expected = hand_loop(100, 1e-4, jacobi=False)
    np.testing.assert_array_equal(result.data["plant.tau_s"], expected)
    assert result.data.dtype.names == ("time", *record)


# ----------------------------------------------------------------- a step's events and interruptions


def _parking_run(fmu_paths=None, fmus=("plant", "controller"), stop_time=0.3, record=None, output_interval=None,
                 change=None):
    from cosim.scenarios.runner import DEFAULT_RECORD

    preset = SCENARIOS["parking"]
    master = build_master(preset, resolve_parameters(preset), fmus=fmus, fmu_paths=fmu_paths)
    if change is not None:
        change(master)
    return master.run(stop_time, 1e-4, record=DEFAULT_RECORD if record is None else record,
                      limits={"plant.tau_s": 50.0}, output_interval=output_interval)


def test_a_non_finite_core_output_and_the_fmus_refusal_of_it_are_divergence(fmu_paths):
    def nan_driver(master):
        driver = master.components["driver"].core

        def step(t, h):
            driver.tau_h = math.nan if t >= 4.5e-4 else 0.0
        driver.step = step

    result = _parking_run(fmu_paths=fmu_paths, change=nan_driver, stop_time=0.01)
    assert result.diverged and "driver.tau_h" in result.reason and result.steps == 6
    # a core alone: the master's check of the values finds it
    cores = _parking_run(fmus=(), change=nan_driver, stop_time=0.01)
    assert cores.diverged and cores.reason.startswith("driver.tau_h, plant.theta_1") and cores.steps == 6


def test_a_core_with_its_own_setattr_gets_its_inputs_through_it():
    seen = []

    def watched_tire(master):
        tire = master.components["tire"].core
        base = type(tire)

        def watched_setattr(core, name, value):
            seen.append(name)
            base.__setattr__(core, name, value)
        tire.__class__ = type("WatchedTire", (base,), {"__setattr__": watched_setattr})

    watched = _parking_run(fmus=(), change=watched_tire, stop_time=0.05)
    assert watched.completed and seen.count("theta_2") == 500
    assert watched.data.tobytes() == _parking_run(fmus=(), stop_time=0.05).data.tobytes()


def test_a_core_that_raises_fails_the_run_at_its_step_with_the_rows_before_it():
    def failing_tire(master):
        tire = master.components["tire"].core
        original = tire.step

        def step(t, h):
            if t >= 0.0123 - 1e-12:
                raise ZeroDivisionError("a bad tire")
            original(t, h)
        tire.step = step

    result = _parking_run(fmus=(), change=failing_tire, stop_time=0.05)
    assert result.status == "failed" and "a bad tire" in result.reason, result.reason
    assert result.steps == 123 and len(result.data) == 124  # the initial row and the 123 steps before


@pytest.mark.parametrize("record, interval", [(None, None), (["plant.tau_s"], 5e-4)], ids=["every-step", "some"])
def test_an_interruption_after_a_steps_row_went_in_leaves_the_rows_and_traces_of_the_steps_before(
        monkeypatch, record, interval):
    # A second Ctrl-C could land after a step appended its trace or its row: the
    # run counted the steps before it but kept that step's row too (one row more than the steps).
    import cosim.master.fixed_step

    class Rows(array):
        rows = 0

        def extend(self, values):
            super().extend(values)
            Rows.rows += 1
            if Rows.rows == 25:  # just after the 24th step's row went in (the first is the initial row)
                raise KeyboardInterrupt

    init = cosim.master.fixed_step.Recorder.__init__

    def with_rows(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.rows = Rows("d")

    monkeypatch.setattr(cosim.master.fixed_step.Recorder, "__init__", with_rows)
    result = _parking_run(fmus=(), stop_time=0.05, record=record, output_interval=interval)
    every = 1 if interval is None else 5
    assert result.status == "interrupted"
    assert result.steps == 24 * every - 1 and len(result.data) == 24  # the initial row and the steps before
    assert all(len(values) == result.steps + 1 for _, values in result.traces.values())


def test_a_second_ctrl_c_as_a_block_of_steps_returns_counts_that_block(monkeypatch):
    # The handler raised as advance returned, its rows handed over: the run counted one block
    # of steps fewer than its rows (4801 rows for 4700 steps in a CI run).
    import cosim.master.fixed_step

    python_loop = cosim.master.fixed_step.python_loop

    def interrupted_after_the_seventh(plan):
        advance = python_loop(plan)
        calls = []

        def returned_then_interrupted(first, last):
            event = advance(first, last)
            calls.append(last)
            if len(calls) == 7:
                raise KeyboardInterrupt
            return event
        return returned_then_interrupted

    monkeypatch.setattr(cosim.master.fixed_step, "python_loop", interrupted_after_the_seventh)
    result = _parking_run(fmus=(), stop_time=0.2)
    assert result.status == "interrupted"
    assert result.steps == 700 and len(result.data) == 701
    assert all(len(values) == 701 for _, values in result.traces.values())
