"""The native FMUs give the Python cores' results bit for bit.

Every comparison is ``==`` (``np.array_equal``) over every recorded value:
the C step functions must make the same floating-point operations in the
same order as the cores.
"""

import random

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from cosim.models import CORES, SPECS
from cosim.scenarios.runner import run_scenario

ALL = ("plant", "controller", "tire", "driver")


def assert_runs_equal(cores, native):
    assert cores.data.dtype.names == native.data.dtype.names
    assert len(cores.data) == len(native.data)
    for name in cores.data.dtype.names:
        assert np.array_equal(cores.data[name], native.data[name]), name


@pytest.mark.parametrize("controller", [1, 2, 3, 4])
def test_native_parking_equals_the_cores_bit_for_bit(native_fmu_paths, controller):
    cores = run_scenario("parking", controller=controller, fmus=(), stop_time=1.5)
    native = run_scenario("parking", controller=controller, fmus=ALL, fmu_paths=native_fmu_paths, stop_time=1.5)
    assert_runs_equal(cores, native)
    assert cores.run.steps > 1000


@pytest.mark.parametrize("algorithm", ["gauss-seidel", "jacobi"])
def test_native_driving_equals_the_cores_bit_for_bit_with_either_coupling(native_fmu_paths, algorithm):
    cores = run_scenario("driving", fmus=(), stop_time=1.0, algorithm=algorithm)
    native = run_scenario("driving", fmus=ALL, fmu_paths=native_fmu_paths, stop_time=1.0, algorithm=algorithm)
    assert_runs_equal(cores, native)


def test_native_parking_jacobi_equals_the_cores_bit_for_bit(native_fmu_paths):
    cores = run_scenario("parking", controller=2, fmus=(), stop_time=0.5, algorithm="jacobi")
    native = run_scenario("parking", controller=2, fmus=ALL, fmu_paths=native_fmu_paths, stop_time=0.5,
                          algorithm="jacobi")
    assert_runs_equal(cores, native)


def test_native_mixed_with_cores_equals_the_cores(native_fmu_paths):
    cores = run_scenario("parking", controller=3, fmus=(), stop_time=0.5)
    mixed = run_scenario("parking", controller=3, fmus=("plant", "tire"), fmu_paths=native_fmu_paths, stop_time=0.5)
    assert_runs_equal(cores, mixed)


def random_parameters(rng):
    return {
        "plant": {"J1": rng.uniform(0.02, 0.08), "C1": rng.uniform(0.0, 0.5), "J2": rng.uniform(0.05, 0.2),
                  "C2": rng.uniform(0.5, 2.0), "K": rng.uniform(80.0, 200.0), "F_c": rng.uniform(0.0, 3.0),
                  "omega_eps": rng.uniform(0.005, 0.05), "h_max": rng.choice([5e-5, 1e-4, 3e-4]),
                  "theta_1_start": rng.uniform(-0.1, 0.1)},
        "controller": {"tau_s0": rng.uniform(0.0, 3.0), "n_sections": 2, "p_1": rng.uniform(500, 1500),
                       "z_1": rng.uniform(30, 80), "p_2": rng.uniform(3, 10), "z_2": rng.uniform(20, 40),
                       "Ts": rng.choice([1e-4, 2e-4, 3e-4]), "kv_gain_1": rng.uniform(20, 40),
                       "tau_a_max": rng.uniform(20.0, 60.0)},
        "tire": {"K_tire_park": rng.uniform(50, 150), "theta_max": rng.uniform(0.2, 0.8)},
        "driver": {"Kp": rng.uniform(10, 30), "Kd": rng.uniform(0.5, 2.0), "amplitude": rng.uniform(0.5, 2.0),
                   "frequency": rng.uniform(0.2, 1.0), "offset": rng.uniform(-0.2, 0.2)},
    }


@pytest.mark.parametrize("seed", [1, 2])
def test_native_random_parameter_set_equals_the_cores_bit_for_bit(native_fmu_paths, seed):
    params = random_parameters(random.Random(seed))
    cores = run_scenario("parking", params=params, fmus=(), stop_time=0.6, step=2.5e-4)
    native = run_scenario("parking", params=params, fmus=ALL, fmu_paths=native_fmu_paths, stop_time=0.6,
                          step=2.5e-4)
    assert_runs_equal(cores, native)


def test_native_angle_table_driver_equals_the_core(native_fmu_paths):
    params = {"driver": {"angle_table": " 0,0; 0.2, 0.5;0.35,0.5 ; 0.5,-0.25;"}}
    cores = run_scenario("parking", params=params, fmus=(), stop_time=0.6)
    native = run_scenario("parking", params=params, fmus=ALL, fmu_paths=native_fmu_paths, stop_time=0.6)
    assert_runs_equal(cores, native)
    assert np.any(native.data["driver.theta_ref"] == 0.5)


def _fmu(path, name):
    description = read_model_description(str(path))
    fmu = FMU2Slave(guid=description.guid, unzipDirectory=extract(str(path)),
                    modelIdentifier=description.coSimulation.modelIdentifier, instanceName=name)
    fmu.instantiate()
    refs = {v.name: v.valueReference for v in description.modelVariables}
    return fmu, refs


def _set(fmu, refs, spec, name, value):
    var = spec[name]
    if var.type == "Real":
        fmu.setReal([refs[name]], [value])
    elif var.type == "Integer":
        fmu.setInteger([refs[name]], [value])
    else:
        fmu.setString([refs[name]], [value])


def _through_a_restore(fmu, refs, core, spec, input_names, inputs, times, steps):
    """The FMU and its core driven with the same inputs, step ``k`` from ``times[k]`` over ``steps[k]``.

    The FMU's state is saved halfway; after the second half it is restored and
    the second half run again.  Returns ``(fmu rows, core rows, rows again)``,
    a row being every output.
    """
    in_refs = [refs[name] for name in input_names]
    out_refs = [refs[v.name] for v in spec.outputs]

    def run(first, last):
        got = []
        for k in range(first, last):
            fmu.setReal(in_refs, list(inputs[k]))
            fmu.doStep(times[k], steps[k])
            got.append(list(fmu.getReal(out_refs)))
        return got

    expected = []
    for k, row in enumerate(inputs):
        for name, value in zip(input_names, row):
            setattr(core, name, value)
        core.step(times[k], steps[k])
        expected.append([getattr(core, v.name) for v in spec.outputs])
    half = len(inputs) // 2
    first = run(0, half)
    state = fmu.getFMUstate()
    second = run(half, len(inputs))
    fmu.setFMUstate(state)
    fmu.freeFMUstate(state)
    return first + second, expected, run(half, len(inputs))


INPUT_RANGE = {"plant": 5.0, "controller": 6.0, "tire": 1.5, "driver": 1.0}


@pytest.mark.parametrize("instance", ALL)
def test_native_fmu_state_saved_and_restored_mid_run_repeats_the_core(native_fmu_paths, instance):
    """Random inputs into one FMU and its core; save at step 150, run on, restore, run again: all equal."""
    spec = SPECS[instance]
    rng = random.Random(instance)
    h = 2.7e-4
    inputs = [{v.name: rng.uniform(-INPUT_RANGE[instance], INPUT_RANGE[instance]) for v in spec.inputs}
              for _ in range(300)]
    if instance in ("controller", "tire"):
        for row in inputs:  # speed through the parking, gain-table and driving ranges
            row["v_car"] = abs(row["v_car"]) * 8.0
    outputs = [v.name for v in spec.outputs]

    core = CORES[instance]()
    core.initialize(0.0)
    expected = []
    for k, row in enumerate(inputs):
        for name, value in row.items():
            setattr(core, name, value)
        core.step(k * h, h)
        expected.append([getattr(core, name) for name in outputs])

    fmu, refs = _fmu(native_fmu_paths[instance], instance)
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        out_refs = [refs[name] for name in outputs]
        in_refs = [refs[v.name] for v in spec.inputs]

        def run(first, last):
            got = []
            for k in range(first, last):
                fmu.setReal(in_refs, [inputs[k][v.name] for v in spec.inputs])
                fmu.doStep(k * h, h)
                got.append(list(fmu.getReal(out_refs)))
            return got

        before = run(0, 150)
        state = fmu.getFMUstate()
        serialised = fmu.serializeFMUstate(state)
        after = run(150, 300)
        fmu.setFMUstate(state)
        again = run(150, 300)
        restored = fmu.deSerializeFMUstate(serialised)
        fmu.setFMUstate(restored)
        once_more = run(150, 300)
        fmu.freeFMUstate(state)
        fmu.freeFMUstate(restored)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert before + after == expected
    assert again == expected[150:]
    assert once_more == expected[150:]


def test_native_controller_with_parameters_equals_the_core_through_a_restore(native_fmu_paths):
    """Integer and table parameters reach the C core: 4 sections, 3 K_v points, Ts of 3 communication steps."""
    params = {"n_sections": 4, "p_1": 900.0, "z_1": 40.0, "p_2": 7.0, "z_2": 30.0, "p_3": 600.0, "z_3": 90.0,
              "p_4": 50.0, "z_4": 25.0, "kv_points": 3, "kv_speed_2": 5.0, "kv_gain_2": 18.0,
              "kv_speed_3": 12.0, "kv_gain_3": 9.0, "Ts": 3e-4, "tau_s0": 1.0}
    spec = SPECS["controller"]
    core = CORES["controller"](**params)
    core.v_car = 3.0
    core.initialize(0.5)
    fmu, refs = _fmu(native_fmu_paths["controller"], "controller")
    try:
        fmu.setupExperiment(startTime=0.5)
        fmu.enterInitializationMode()
        for name, value in params.items():
            _set(fmu, refs, spec, name, value)
        fmu.setReal([refs["v_car"]], [3.0])
        fmu.exitInitializationMode()
        outputs = [refs[v.name] for v in spec.outputs]
        assert list(fmu.getReal(outputs)) == [getattr(core, v.name) for v in spec.outputs]
        rng = random.Random(7)
        t = 0.5
        for k in range(400):
            tau_s, v = rng.uniform(-8, 8), rng.uniform(0, 15)
            core.tau_s, core.v_car = tau_s, v
            fmu.setReal([refs["tau_s"], refs["v_car"]], [tau_s, v])
            core.step(t, 1e-4)
            fmu.doStep(t, 1e-4)
            t += 1e-4
            assert list(fmu.getReal(outputs)) == [getattr(core, v.name) for v in spec.outputs], k
    finally:
        fmu.terminate()
        fmu.freeInstance()


MANOEUVRES = {
    "sine": {"manoeuvre": 1, "t_start": 0.013, "offset": 0.1},
    "step": {"manoeuvre": 2, "t_start": 0.02, "rise_time": 0.03, "amplitude": 1.5},
    "ideal step": {"manoeuvre": 2, "t_start": 0.02, "rise_time": 0.0, "amplitude": -1.0},
    "ramp with hold": {"manoeuvre": 3, "t_start": 0.01, "rate": -20.0, "amplitude": -0.9},
    "ramp": {"manoeuvre": 3, "rate": 3.0, "amplitude": 0.0},
    "sine with dwell": {"manoeuvre": 4, "frequency": 7.0, "dwell_time": 0.02, "amplitude": 2.0},
    "table": {"manoeuvre": 5, "angle_table": "0,0; 0.01,0.3; 0.011,0.31; 0.05,-0.5; 0.06,-0.5; 0.09,0.2"},
    "auto table": {"angle_table": ";0,0.1;0.02,0.2;;0.04,-0.1 ; "},
}


@pytest.mark.parametrize("name", list(MANOEUVRES))
def test_native_driver_manoeuvres_equal_the_core_through_a_restore(native_fmu_paths, name):
    """Every manoeuvre, with the table search's kept interval saved and restored mid-run."""
    params = MANOEUVRES[name]
    spec = SPECS["driver"]
    core = CORES["driver"](**params)
    core.initialize(0.0)
    fmu, refs = _fmu(native_fmu_paths["driver"], "driver")
    outputs = [refs[v.name] for v in spec.outputs]
    rng = random.Random(name)
    inputs = [(rng.uniform(-1, 1), rng.uniform(-5, 5)) for _ in range(500)]
    h = 2.1e-4
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        for key, value in params.items():
            _set(fmu, refs, spec, key, value)
        fmu.exitInitializationMode()
        assert list(fmu.getReal(outputs)) == [core.tau_h, core.theta_ref]
        got, expected, again = _through_a_restore(fmu, refs, core, spec, ("theta_1", "omega_1"), inputs,
                                                  [k * h for k in range(len(inputs))], [h] * len(inputs))
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert got == expected
    assert again == expected[250:]
    assert len({row[1] for row in expected}) >= 2  # the command moves


@pytest.mark.parametrize("step, controller", [(1e-3, 4), (3.3e-4, 3), (5e-5, 1)])
def test_native_eps_system_run_equals_the_cores_bit_for_bit(native_fmu_paths, step, controller):
    kw = dict(system=True, stop_time=0.6, step=step, controller=controller)
    cores = run_scenario("parking", fmus=(), **kw)
    native = run_scenario("parking", fmus=("system", "tire", "driver"), fmu_paths=native_fmu_paths, **kw)
    assert_runs_equal(cores, native)


def test_native_eps_system_with_irregular_steps_equals_the_core_through_a_restore(native_fmu_paths):
    """Steps shorter and longer than Ts, off its grid; tau_s_vib from a window start; state saved mid-run."""
    spec = SPECS["system"]
    params = {"vib_start": 0.01, "Ts": 2e-4, "n_sections": 2, "kv_gain_1": 30.0}
    core = CORES["system"](**params)
    core.initialize(0.0)
    fmu, refs = _fmu(native_fmu_paths["system"], "system")
    rng = random.Random(11)
    steps = [rng.choice([5e-5, 1.3e-4, 2e-4, 7.7e-4, 1e-3]) for _ in range(300)]
    inputs = [(rng.uniform(-3, 3), rng.uniform(-5, 5), rng.uniform(0, 20)) for _ in steps]
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        for key, value in params.items():
            _set(fmu, refs, spec, key, value)
        fmu.exitInitializationMode()
        times = [sum(steps[:k]) for k in range(len(steps))]  # the times a master adding up its steps takes
        got, expected, again = _through_a_restore(fmu, refs, core, spec, ("tau_h", "tau_l", "v_car"), inputs,
                                                  times, steps)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert got == expected
    assert again == expected[150:]
    assert expected[-1][spec.outputs.index(spec["tau_s_vib"])] > 0.0


@pytest.mark.parametrize("system, step", [(False, 1e-4), (True, 1e-3)])
def test_native_vehicle_run_equals_the_cores_bit_for_bit(native_fmu_paths, system, step):
    kw = dict(system=system, stop_time=0.8, step=step)
    fmus = ("system", "vehicle", "driver") if system else ("plant", "controller", "vehicle", "driver")
    cores = run_scenario("driving-vehicle", fmus=(), **kw)
    native = run_scenario("driving-vehicle", fmus=fmus, fmu_paths=native_fmu_paths, **kw)
    assert_runs_equal(cores, native)
    assert cores.run.status == "completed"


def test_native_vehicle_through_a_restore_and_refusing_standstill(native_fmu_paths):
    spec = SPECS["vehicle"]
    core = CORES["vehicle"](v_car=12.0)
    core.initialize(0.0)
    fmu, refs = _fmu(native_fmu_paths["vehicle"], "vehicle")
    outputs = [refs[v.name] for v in spec.outputs]
    rng = random.Random(5)
    inputs = [(rng.uniform(-2, 2), rng.uniform(3, 30)) for _ in range(200)]
    h = 2.3e-3
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([refs["v_car"]], [12.0])
        fmu.exitInitializationMode()
        assert list(fmu.getReal(outputs)) == [getattr(core, v.name) for v in spec.outputs]
        got, expected, again = _through_a_restore(fmu, refs, core, spec, ("theta_2", "v_car"), inputs,
                                                  [k * h for k in range(len(inputs))], [h] * len(inputs))
        fmu.setReal([refs["v_car"]], [0.5])
        status = fmu.dll.fmi2DoStep(fmu.component, 200 * h, h, 1)
        assert status == 3
        assert list(fmu.getReal(outputs)) == again[-1]
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert got == expected
    assert again == expected[100:]
