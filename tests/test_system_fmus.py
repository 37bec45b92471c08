"""The EpsSystem and Vehicle FMUs under fmpy: contract, modelDescription, agreement with the cores, state.

Driven through fmpy's ``FMU2Slave`` (the raw FMI 2.0 calls).  The expectation
is the plain-Python core of the same component (tested on its own in
``test_system_core.py`` and ``test_vehicle_core.py``).  Refusals that end in
an FMI error run in a subprocess whose return code is checked.
"""

import json
import math
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
import zipfile

import pytest
from helpers import Slave, extract_each

from cosim.building.pythonfmu import validate
from cosim.models import CONTROLLER, PLANT, SystemCore, VehicleCore

INSTANCES = ("system", "vehicle")
CORE = {"system": SystemCore, "vehicle": VehicleCore}

# The interface, written out: these names are what a vehicle model connects to.
CONTRACT = {
    "system": {
        "model": "EpsSystem",
        "input": ["tau_h", "tau_l", "v_car"],
        "output": ["theta_1", "omega_1", "theta_2", "omega_2", "tau_s", "tau_a", "tau_a_ref", "tau_s_vib"],
        "units": {"tau_h": "N.m", "tau_l": "N.m", "v_car": "m/s", "theta_1": "rad", "omega_2": "rad/s",
                  "tau_s_vib": "N.m", "vib_start": "s"},
    },
    "vehicle": {
        "model": "Vehicle",
        "input": ["theta_2", "v_car"],
        "output": ["tau_l", "yaw_rate", "a_y", "beta", "delta"],
        "units": {"m": "kg", "I_z": "kg.m2", "a": "m", "b": "m", "C_f": "N/rad", "C_r": "N/rad",
                  "trail": "m", "i_s": "1", "tau_l": "N.m", "yaw_rate": "rad/s", "a_y": "m/s2",
                  "beta": "rad", "delta": "rad", "v_car": "m/s"},
    },
}

PARAMS = {
    "system": {"n_sections": 2, "p_1": 300.0, "z_1": 100.0, "p_2": 5.0, "z_2": 25.0, "Ts": 2e-4,
               "F_c": 1.0, "vib_start": 0.05},
    "vehicle": {"m": 1500.0, "trail": 0.05, "h_max": 5e-4},
}


def _inputs(instance, k):
    if instance == "system":
        return {"tau_h": 4.0 * math.sin(0.05 * k) + 0.5 * math.sin(1.3 * k), "tau_l": 6.0 * math.sin(0.02 * k),
                "v_car": 5.0 + 3.0 * math.sin(0.01 * k)}
    return {"theta_2": 0.6 * math.sin(0.03 * k), "v_car": 14.0 + 4.0 * math.sin(0.004 * k)}


def _steps(n):
    """Communication steps of 1 ms, 2.5 ms and 0.7 ms (no multiple of the system's Ts)."""
    return [(1e-3, 2.5e-3, 7e-4)[k % 3] for k in range(n)]


@pytest.fixture(scope="module")
def extracted(fmu_paths, tmp_path_factory):
    """(unzip directory, model description) of each FMU, extracted once."""
    return extract_each(fmu_paths, INSTANCES, tmp_path_factory)


@pytest.mark.parametrize("instance", INSTANCES)
def test_fmpy_validation_finds_no_problem_in_the_system_and_vehicle_fmus(fmu_paths, instance):
    assert validate(fmu_paths[instance]) == []


@pytest.mark.parametrize("instance", INSTANCES)
def test_system_and_vehicle_interfaces_follow_the_contract(extracted, instance):
    _, md = extracted[instance]
    contract = CONTRACT[instance]
    assert md.modelName == contract["model"]
    by_name = {v.name: v for v in md.modelVariables}
    for causality in ("input", "output"):
        assert [v.name for v in md.modelVariables if v.causality == causality] == contract[causality]
    for name, unit in contract["units"].items():
        assert by_name[name].unit == unit, name
    assert all(v.description for v in md.modelVariables)
    assert float(md.defaultExperiment.stepSize) == 1e-3
    if instance == "system":  # every parameter of the plant and the controller, same names
        parameters = {v.name for v in md.modelVariables if v.causality == "parameter"}
        assert {v.name for v in PLANT.parameters + CONTROLLER.parameters} <= parameters


def _dependencies(fmu_path):
    with zipfile.ZipFile(fmu_path) as archive:
        root = ET.fromstring(archive.read("modelDescription.xml"))
    names = [sv.get("name") for sv in root.find("ModelVariables")]
    return {names[int(u.get("index")) - 1]: sorted(names[int(i) - 1] for i in u.get("dependencies").split())
            for u in root.find("ModelStructure/Outputs")}


def test_system_outputs_feed_through_only_v_car_to_tau_a_ref_and_the_vehicle_load_feeds_through(fmu_paths):
    expected = {name: [] for name in CONTRACT["system"]["output"]}
    expected["tau_a_ref"] = ["v_car"]
    assert _dependencies(fmu_paths["system"]) == expected
    vehicle = _dependencies(fmu_paths["vehicle"])
    assert vehicle == {"tau_l": ["theta_2", "v_car"], "yaw_rate": [], "a_y": ["theta_2", "v_car"],
                       "beta": ["v_car"], "delta": ["theta_2"]}


@pytest.mark.parametrize("instance", INSTANCES)
def test_system_and_vehicle_fmus_equal_their_cores_bit_for_bit(extracted, instance):
    unzipdir, md = extracted[instance]
    outputs = CONTRACT[instance]["output"]
    first = _inputs(instance, 0)
    slave = Slave(unzipdir, md, f"{instance}_vs_core", {**PARAMS[instance], **first})
    core = CORE[instance](**PARAMS[instance], **first)
    core.initialize(0.0)
    try:
        assert slave.get(outputs) == [core.get(o) for o in outputs]
        t = 0.0
        for k, h in enumerate(_steps(300)):
            for name, value in _inputs(instance, k).items():
                slave.set(name, value)
                core.set(name, value)
            slave.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            core.step(t, h)
            t += h
            assert slave.get(outputs) == [core.get(o) for o in outputs], f"step {k}"
        if instance == "system":
            assert core.tau_s_vib > 0.0
    finally:
        slave.free()


@pytest.mark.parametrize("instance", INSTANCES)
def test_system_and_vehicle_fmu_state_restores_and_serialises(extracted, instance):
    unzipdir, md = extracted[instance]
    outputs = CONTRACT[instance]["output"]

    def drive(slave, first, last, flip=1.0):
        t, seen = sum(_steps(first)), []
        for k in range(first, last):
            for name, value in _inputs(instance, k).items():
                slave.set(name, value if name == "v_car" else flip * value)
            h = _steps(k + 1)[k]
            slave.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
            t += h
            seen.append(slave.get(outputs))
        return seen

    a = Slave(unzipdir, md, f"{instance}_a", {**PARAMS[instance], **_inputs(instance, 0)})
    b = Slave(unzipdir, md, f"{instance}_b", _inputs(instance, 0))
    try:
        drive(a, 0, 100)
        state = a.fmu.getFMUstate()
        serialized = a.fmu.serializeFMUstate(state)
        expected = drive(a, 100, 200)
        a.fmu.setFMUstate(state)  # a communication point may go back only through a restored state
        drive(a, 100, 150, flip=-2.0)  # elsewhere
        a.fmu.setFMUstate(state)
        assert drive(a, 100, 200) == expected
        drive(b, 0, 60, flip=-1.0)  # other parameters, another trajectory
        restored = b.fmu.deSerializeFMUstate(serialized)
        b.fmu.setFMUstate(restored)
        assert drive(b, 100, 200) == expected
        a.fmu.freeFMUstate(state)
        b.fmu.freeFMUstate(restored)
    finally:
        a.free()
        b.free()


_REFUSALS = textwrap.dedent("""
    import json, sys
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, defaultCallbacks

    path = sys.argv[1]
    md = read_model_description(path)
    unzipdir = extract(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    report, alive = {}, []

    def run(case, speed_at_start, speed_later):
        messages = []
        def logger(env, instance, status, category, message, messages=messages):
            messages.append([status, message.decode("utf-8", "replace")])
        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = defaultCallbacks.allocateMemory
        callbacks.freeMemory = defaultCallbacks.freeMemory
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=case)
        fmu.instantiate(callbacks=callbacks, loggingOn=True)
        alive.append((fmu, callbacks))
        fmu.setupExperiment(startTime=0.0)
        fmu.setReal([vr["v_car"], vr["theta_2"]], [speed_at_start, 0.2])
        fmu.enterInitializationMode()
        try:
            fmu.exitInitializationMode()
        except Exception as error:
            report[case] = {"outcome": str(error), "messages": messages}
            return
        fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
        before = fmu.getReal([vr["tau_l"], vr["yaw_rate"]])
        fmu.setReal([vr["v_car"]], [speed_later])
        try:
            fmu.doStep(currentCommunicationPoint=1e-3, communicationStepSize=1e-3)
            outcome = "accepted"
        except Exception as error:
            outcome = "doStep: " + str(error)
            after = fmu.getReal([vr["tau_l"], vr["yaw_rate"]])
            outcome += "; unchanged" if after == before else "; changed"
        report[case] = {"outcome": outcome, "messages": messages}

    run("standstill_at_start", 0.0, 10.0)
    run("stops_later", 10.0, 0.3)
    print(json.dumps(report))
""")


def test_vehicle_fmu_refuses_a_speed_below_1_m_s_with_a_logged_message(fmu_paths):
    result = subprocess.run([sys.executable, "-c", _REFUSALS, str(fmu_paths["vehicle"])],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout.strip().splitlines()[-1])
    start = report["standstill_at_start"]
    assert "fmi2ExitInitializationMode failed" in start["outcome"], start
    assert any("v_car = 0.0 m/s is below 1 m/s" in m for s, m in start["messages"]), start["messages"]
    later = report["stops_later"]
    assert later["outcome"].startswith("doStep") and later["outcome"].endswith("; unchanged"), later
    assert any("v_car = 0.3 m/s is below 1 m/s" in m and "(at t = 0.001 s); the step was not taken and the state "
               "is unchanged" in m for s, m in later["messages"]), later["messages"]
